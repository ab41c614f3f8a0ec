"""Each process of a mesh run in its own Linux network namespace, so that fault injection can cut real
links (``fcswarm launch --netns``; needs root and ``ip`` from iproute2).

Layout, all made here and removed on close (deleting a namespace deletes its veth ends):

* a hub namespace ``fcsNN-hub`` holding a bridge;
* one namespace ``fcsNN-K`` per process, with loopback up and a veth pair whose inner end has the
  address 10.213.NN.(K+1)/24 and whose outer end is a port of the bridge;
* one veth pair from the launcher's own namespace into the bridge, address 10.213.NN.254/24, so the
  launcher (which stays where it was started) can watch the run.

No traffic leaves these namespaces: the subnet exists only on their interfaces. A link is cut by a
blackhole route for the other end's address in each of the two namespaces (``cut``); the TCP connection
between the two processes then stops carrying anything, Zenoh's lease closes it, and the dialing side's
retries fail until ``restore`` removes the routes.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from collections.abc import Sequence

from fcswarm.errors import FcswarmError


def available() -> str | None:
    """``None`` if namespaces can be made here, else why not (one line)."""
    if os.name != "posix" or not hasattr(os, "geteuid"):
        return "network namespaces need Linux"
    if os.geteuid() != 0:
        return "network namespaces need root (run as root, or without --netns)"
    if shutil.which("ip") is None:
        return "network namespaces need the 'ip' command (iproute2)"
    probe = f"fcsprobe{os.getpid()}"
    made = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True)
    if made.returncode != 0:
        return f"cannot make a network namespace: {made.stderr.strip() or 'ip netns add failed'}"
    subprocess.run(["ip", "netns", "del", probe], capture_output=True)
    return None


def _free_tag() -> int:
    """A run tag (20..219) whose hub namespace does not exist yet, starting from one drawn from the pid
    (another run's, or one a killed launcher left, is never reused)."""
    listed = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    taken = {line.split()[0] for line in listed.splitlines() if line.strip()}
    start = os.getpid() % 200
    for k in range(200):
        tag = (start + k) % 200 + 20
        if f"fcs{tag}-hub" not in taken:
            return tag
    raise FcswarmError("--netns: every namespace tag fcs20..fcs219 is in use (ip netns list)")


def _ip(*args: str, ns: str | None = None) -> None:
    cmd = ["ip", *(["-n", ns] if ns else []), *args]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        raise FcswarmError(f"{' '.join(cmd)}: {r.stderr.strip() or 'failed'}")


class Namespaces:
    """The namespaces of one run's processes (see the module docstring)."""

    def __init__(self, processes: Sequence[str], outside: str, tag: int | None = None) -> None:
        """The layout for ``processes`` (each gets a namespace; ``outside``, the launcher, stays in the
        current one); :meth:`open` makes it."""
        self.tag = _free_tag() if tag is None else tag
        self.hub = f"fcs{self.tag}-hub"
        self.names = {p: f"fcs{self.tag}-{k}" for k, p in enumerate(p for p in processes if p != outside)}
        self.hosts = {p: f"10.213.{self.tag}.{k + 1}" for k, p in enumerate(self.names)}
        self.hosts[outside] = f"10.213.{self.tag}.254"
        self._cuts: set[frozenset[str]] = set()
        self._made: list[str] = []
        self._outer = f"fcs{self.tag}o"
        self._outer_made = False

    def open(self) -> None:
        """Make the namespaces, the bridge and the veth pairs; on any failure remove what was made."""
        why = available()
        if why is not None:
            raise FcswarmError(f"--netns: {why}")
        try:
            self._build()
        except BaseException:
            self.close()
            raise

    def _build(self) -> None:
        _ip("netns", "add", self.hub)
        self._made.append(self.hub)
        _ip("link", "add", "br0", "type", "bridge", ns=self.hub)
        _ip("link", "set", "br0", "up", ns=self.hub)
        for k, (process, ns) in enumerate(self.names.items()):
            _ip("netns", "add", ns)
            self._made.append(ns)
            _ip("link", "set", "lo", "up", ns=ns)
            _ip("link", "add", "eth0", "type", "veth", "peer", "name", f"p{k}", "netns", self.hub, ns=ns)
            _ip("addr", "add", f"{self.hosts[process]}/24", "dev", "eth0", ns=ns)
            _ip("link", "set", "eth0", "up", ns=ns)
            _ip("link", "set", f"p{k}", "master", "br0", ns=self.hub)
            _ip("link", "set", f"p{k}", "up", ns=self.hub)
        _ip("link", "add", self._outer, "type", "veth", "peer", "name", "up0", "netns", self.hub)
        self._outer_made = True
        outside = next(p for p in self.hosts if p not in self.names)
        _ip("addr", "add", f"{self.hosts[outside]}/24", "dev", self._outer)
        _ip("link", "set", self._outer, "up")
        _ip("link", "set", "up0", "master", "br0", ns=self.hub)
        _ip("link", "set", "up0", "up", ns=self.hub)

    def prefix(self, process: str) -> list[str]:
        """What to put before a process's command line to run it in its namespace."""
        return ["ip", "netns", "exec", self.names[process]] if process in self.names else []

    def cut(self, a: str, b: str) -> None:
        """Drop every packet between processes a and b (both directions)."""
        for here, there in ((a, b), (b, a)):
            if here in self.names:
                _ip("route", "add", "blackhole", f"{self.hosts[there]}/32", ns=self.names[here])
        self._cuts.add(frozenset((a, b)))

    def restore(self, a: str, b: str) -> None:
        for here, there in ((a, b), (b, a)):
            if here in self.names:
                _ip("route", "del", "blackhole", f"{self.hosts[there]}/32", ns=self.names[here])
        self._cuts.discard(frozenset((a, b)))

    def close(self) -> None:
        """Delete every namespace made (and with them their interfaces and routes)."""
        if self._outer_made:  # only our own: another run may use the same name
            subprocess.run(["ip", "link", "del", self._outer], capture_output=True)
            self._outer_made = False
        for ns in reversed(self._made):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)
        self._made.clear()

    def __enter__(self) -> Namespaces:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
