"""No process outlives its launcher (fcswarm/runtime/lifetime.py): a real ``fcswarm launch`` killed with SIGKILL
leaves nothing running, one sent SIGTERM or SIGHUP stops its run as Ctrl-C does, a standalone router
leaves once its swarm has gone, and a process started by hand is tied to nothing.

Processes of a run are found by scanning /proc for command lines that name the test's own run folder or
the run's swarm (unique: the launcher's pid and a random suffix); every test kills what it finds on
every path.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from fcswarm.runtime import bus
from fcswarm.runtime.lifetime import ENV, ORPHAN_GRACE, SWARM_GRACE

SCENARIO = "experiment1"
UP_TIMEOUT = 60.0
"""How long the swarm may take to start ticking (about 10 s on an idle two-core machine)."""
GONE_WITHIN = ORPHAN_GRACE + 5.0
"""How soon after its launcher's end no process of a run may be left: a child stops within
ORPHAN_GRACE or exits hard at its end (a Zenoh close that hangs once the router has gone too), and a
loaded machine may take a few seconds more to schedule that exit and reap it. The graceful stop usually
takes 0.1-1 s; the log line "not stopped within" says when the hard exit was needed."""

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="scans /proc")

FAKE_LAUNCHER = """
import subprocess, sys, time
from fcswarm.runtime.lifetime import child_options
subprocess.Popen(sys.argv[1:], start_new_session=True, **child_options())
time.sleep(120)
"""
TIED_CHILD = """
import os, sys, time
from fcswarm.runtime.lifetime import ENV, tie
if sys.argv[2] == "no-pipe":  # the parent-death signal alone
    os.close(int(os.environ[ENV].split(":")[1]))
tie()
open(sys.argv[1], "w").write(str(os.getpid()))
time.sleep(120)
"""


def _alive(pid: int) -> bool:
    """Whether ``pid`` runs (a zombie awaiting its reaper does not)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rpartition(")")[2].split()[0] != "Z"


def _matching(marks: list[str]) -> list[int]:
    """Live processes but this one whose command line contains one of ``marks``."""
    found = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit() or int(entry) == os.getpid():
            continue
        try:
            cmdline = (
                Path(f"/proc/{entry}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            )
        except OSError:
            continue
        if any(m in cmdline for m in marks) and _alive(int(entry)):
            found.append(int(entry))
    return found


def _until(condition: Callable[[], object], timeout: float, step: float = 0.1) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(step)
    return bool(condition())


class Reaper:
    """What a test started: killed (SIGKILL) on teardown, with every process matching its marks."""

    def __init__(self) -> None:
        self.marks: list[str] = []
        self.popens: list[subprocess.Popen[bytes]] = []
        self.pids: list[int] = []

    def popen(self, argv: list[str], **kwargs: Any) -> subprocess.Popen[bytes]:
        p: subprocess.Popen[bytes] = subprocess.Popen(argv, start_new_session=True, **kwargs)
        self.popens.append(p)
        return p

    def kill_all(self) -> None:
        for p in self.popens:
            if p.poll() is None:
                p.kill()
            p.wait()
        for pid in [*self.pids, *(_matching(self.marks) if self.marks else [])]:
            if _alive(pid):
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGKILL)


@pytest.fixture
def reaper() -> Iterator[Reaper]:
    r = Reaper()
    try:
        yield r
    finally:
        r.kill_all()


def _start_run(reaper: Reaper, out: Path, profile: str) -> tuple[subprocess.Popen[bytes], list[str]]:
    """A real launcher (lockstep, long enough to be killed mid-mission), once its swarm ticks; returns
    it and the marks of its processes."""
    argv = [sys.executable, "-m", "fcswarm", "launch", SCENARIO, "--set", "run.duration=300"]
    with (out.parent / f"{out.name}-launcher.log").open("wb") as log:  # the launcher keeps its copy
        launcher = reaper.popen([*argv, "--profile", profile, "--out", str(out)], stdout=log, stderr=log)
    reaper.marks.append(f"{out}/")  # every child names a file of the run folder (scenario.toml)
    assert _until(lambda: (out / "plan.json").exists() or launcher.poll() is not None, UP_TIMEOUT)
    plan = json.loads((out / "plan.json").read_text())
    reaper.marks.append(plan["swarm"])
    marks = [f"{out}/", plan["swarm"]]
    children = len(plan["processes"]) - 1  # but the launcher

    def ticking() -> bool:
        world = out / "records" / "world.msgpack"
        up = len(_matching(marks)) >= children and world.exists() and world.stat().st_size > 0
        return up or launcher.poll() is not None

    assert _until(ticking, UP_TIMEOUT), f"the swarm did not start: {_matching(marks)}"
    assert launcher.poll() is None, (out.parent / f"{out.name}-launcher.log").read_text()
    assert launcher.pid not in _matching(marks)
    return launcher, marks


@pytest.mark.slow
@pytest.mark.parametrize("profile", ["mesh", "router"])
def test_a_killed_launcher_leaves_no_process_behind(tmp_path, reaper, fcswarm, profile):
    """SIGKILL cannot be handled: the children see their launcher go (parent-death signal, EOF on its
    pipe) and stop by themselves, flushing their records, so 'fcswarm collect' can write the folder."""
    out = tmp_path / "run"
    launcher, marks = _start_run(reaper, out, profile)
    launcher.kill()
    assert launcher.wait(5) == -signal.SIGKILL
    t0 = time.monotonic()
    assert _until(lambda: not _matching(marks), GONE_WITHIN), f"left running: {_matching(marks)}"
    print(f"{profile}: every child gone {time.monotonic() - t0:.1f} s after the launcher's SIGKILL")
    assert not (out / "metrics.json").exists()
    logs = [p.read_text(errors="replace") for p in (out / "logs").glob("*.log")]
    assert all("the launcher (pid" in text for text in logs)  # each says why it stopped
    r = fcswarm("collect", str(out))
    assert r.code == 1, r.err  # as for any run that has not reached its goal: collect knows no signal
    m = json.loads((out / "metrics.json").read_text())
    assert m["interrupted"] is True and not m["goal_reached"]  # a partial run
    assert (out / "links.json").exists()


@pytest.mark.slow
@pytest.mark.parametrize(
    ("profile", "signum"),
    [("mesh", signal.SIGTERM), ("router", signal.SIGTERM), ("mesh", signal.SIGHUP)],
    ids=["mesh-SIGTERM", "router-SIGTERM", "mesh-SIGHUP"],
)
def test_sigterm_stops_the_run_as_ctrl_c_does(tmp_path, reaper, fcswarm, profile, signum):
    """SIGTERM and SIGHUP: the launcher stops its children, writes the run folder marked interrupted and
    exits 130, as on Ctrl-C."""
    out = tmp_path / "run"
    launcher, marks = _start_run(reaper, out, profile)
    launcher.send_signal(signum)
    assert launcher.wait(40) == 130, (out.parent / f"{out.name}-launcher.log").read_text()
    assert not _matching(marks)  # stopped by the launcher itself, before it exits
    log = (out.parent / f"{out.name}-launcher.log").read_text()
    assert f"fcswarm: {signal.Signals(signum).name}: stopping the run" in log
    m = json.loads((out / "metrics.json").read_text())  # written by the launcher
    assert m["interrupted"] is True
    codes = m["distributed"]["exit_codes"]
    assert -signal.SIGKILL not in codes.values(), codes  # each child stopped within its grace
    r = fcswarm("collect", str(out))
    assert r.code == 1, r.err  # collect: a partial run that has not reached its goal
    assert json.loads((out / "metrics.json").read_text())["interrupted"] is True


@pytest.mark.slow
def test_a_standalone_router_leaves_once_its_swarm_has_gone(reaper):
    """A router told its swarm stays while a process of it is alive and exits SWARM_GRACE s after the
    last one has gone, saying why."""
    import zenoh

    from fcswarm.protocol.keys import Keys

    endpoint = bus.endpoint(bus.free_port())
    swarm = f"orphans-{os.getpid()}"
    router = reaper.popen(
        [sys.executable, "-m", "fcswarm", "router", "--no-acl", "--swarm", swarm, "-l", endpoint],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )
    assert router.stdout is not None
    assert b"listening" in router.stdout.readline()
    with zenoh.open(bus.config([], [endpoint], mode="client")) as session:
        token = session.liveliness().declare_token(Keys(swarm).alive("agent-L1"))  # kept: a dropped
        time.sleep(SWARM_GRACE + 1.5)  # token is undeclared
        assert router.poll() is None  # a live process keeps it
        token.undeclare()  # type: ignore[no-untyped-call]
    left = time.monotonic()
    router.wait(SWARM_GRACE + 10)
    after = time.monotonic() - left
    assert router.returncode == 0
    assert SWARM_GRACE - 0.5 <= after <= SWARM_GRACE + 5, after
    out = router.stdout.read().decode()
    assert f"every process of swarm {swarm} seen (agent-L1) has been gone for {SWARM_GRACE:g} s" in out


def test_a_router_started_by_hand_outlives_its_parent(reaper):
    """No $FCSWARM_LAUNCHER, no tie: a parent's death ends nothing (deploy/spawn.sh, compose), and a
    router not told its swarm never leaves by itself."""
    endpoint = bus.endpoint(bus.free_port())
    parent = reaper.popen(
        [
            sys.executable,
            "-c",
            "import subprocess, sys, time; subprocess.Popen(sys.argv[1:]); time.sleep(120)",
            *[sys.executable, "-m", "fcswarm", "router", "--no-acl", "-l", endpoint],
        ],
        env={k: v for k, v in os.environ.items() if k != ENV},
    )
    reaper.marks.append(endpoint)
    assert _until(lambda: len(_matching([endpoint])) == 2, 30)  # the parent and its router
    router = next(p for p in _matching([endpoint]) if p != parent.pid)
    parent.kill()
    parent.wait()
    time.sleep(3)
    assert _alive(router)


@pytest.mark.parametrize("mechanism", ["both", "no-pipe"])
def test_a_tied_child_stops_when_its_launcher_is_killed(tmp_path, reaper, mechanism):
    """Each mechanism on its own: the parent-death signal (``no-pipe``: the child closed its end of the
    launcher's pipe), and with it the pipe."""
    pidfile = tmp_path / "child.pid"
    fake = reaper.popen(
        [sys.executable, "-c", FAKE_LAUNCHER, sys.executable, "-c", TIED_CHILD, str(pidfile), mechanism]
    )
    assert _until(lambda: pidfile.exists() and pidfile.read_text(), 30)
    child = int(pidfile.read_text())
    reaper.pids.append(child)
    assert _alive(child)
    fake.kill()
    fake.wait()
    assert _until(lambda: not _alive(child), 5)


def test_the_pipe_alone_stops_a_child_behind_a_wrapper(tmp_path, reaper):
    """A wrapper between launcher and child (a shell here) takes the parent-death signal's place; the
    inherited pipe still tells the child that the launcher has gone."""
    pidfile = tmp_path / "child.pid"
    inner = f"{sys.executable} -c '{TIED_CHILD}' {pidfile} both; :"  # ':' keeps the shell as the parent
    fake = reaper.popen([sys.executable, "-c", FAKE_LAUNCHER, "sh", "-c", inner])
    assert _until(lambda: pidfile.exists() and pidfile.read_text(), 30)
    child = int(pidfile.read_text())
    reaper.pids.append(child)
    parent = int(Path(f"/proc/{child}/stat").read_text().rpartition(")")[2].split()[1])
    assert parent != fake.pid  # the shell's child, not the launcher's
    fake.kill()
    fake.wait()
    assert _until(lambda: not _alive(child), 5)


def test_a_child_whose_launcher_died_before_it_was_tied_stops_at_once(tmp_path):
    """The race that the parent-death signal leaves open: the launcher ends between fork and prctl."""
    gone = subprocess.Popen(["true"])
    gone.wait()
    read, write = os.pipe()
    try:
        env = {**os.environ, ENV: f"{gone.pid}:{read}"}
        code = "from fcswarm.runtime.lifetime import tie; tie(); import time; time.sleep(30)"
        child = subprocess.run(
            [sys.executable, "-c", code], env=env, pass_fds=(read,), timeout=20, capture_output=True
        )
    finally:
        os.close(read)
        os.close(write)
    assert child.returncode == -signal.SIGTERM
    assert f"the launcher (pid {gone.pid}) has gone".encode() in child.stderr


HUNG_CHILD = """
import os, sys, time
from fcswarm.runtime import lifetime
lifetime.ORPHAN_GRACE = 1.0  # the hard exit comes after 1 s instead of 10
buffered = open(sys.argv[1], "w")
buffered.write("recorded before the hang")  # still in the file object's buffer
lifetime.on_hard_exit(buffered.flush)
lifetime.interrupt_on_signals()  # as a role process does: SIGTERM becomes the Ctrl-C path
lifetime.tie()
open(sys.argv[2], "w").write(str(os.getpid()))
while True:  # a stop that hangs: the SIGTERM of the launcher's end is swallowed
    try:
        time.sleep(120)
    except BaseException:
        pass
"""


def test_an_orphan_whose_stop_hangs_exits_hard_and_keeps_what_it_recorded(tmp_path, reaper):
    records, pidfile = tmp_path / "records.txt", tmp_path / "child.pid"
    fake = reaper.popen(
        [sys.executable, "-c", FAKE_LAUNCHER, sys.executable, "-c", HUNG_CHILD, str(records), str(pidfile)]
    )
    assert _until(lambda: pidfile.exists() and pidfile.read_text(), 30)
    child = int(pidfile.read_text())
    reaper.pids.append(child)
    assert records.read_text() == ""  # nothing flushed while it runs
    fake.kill()
    fake.wait()
    assert _until(lambda: not _alive(child), 10)
    assert records.read_text() == "recorded before the hang"
