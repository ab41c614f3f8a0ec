"""How long a process of a run lives: no child of ``fcswarm launch`` outlives it, the launcher stops its
run on SIGTERM and SIGHUP as on Ctrl-C, and a router leaves once its swarm has gone.

Launcher side: :func:`child_options` are the ``subprocess.Popen`` arguments of every child; they pass
``$FCSWARM_LAUNCHER`` (the launcher's pid and the number of an inherited fd) and the read end of a pipe
whose write end only the launcher holds. :func:`interrupt_on_signals` makes SIGTERM and SIGHUP raise
:class:`Terminated`, a ``KeyboardInterrupt``, so the launcher's Ctrl-C path handles them.

Child side: each role process (agent, planner, world, hwbridge, router, cfemu) calls :func:`tie` first
thing. Started by hand (deploy/spawn.sh, docker compose: no ``$FCSWARM_LAUNCHER``) it does nothing.
Started by a launcher, two independent mechanisms notice the launcher's death, however it dies (SIGKILL
included):

* Linux: ``prctl(PR_SET_PDEATHSIG, SIGTERM)``, set in the child itself (no ``preexec_fn``, which is not
  thread-safe), then ``getppid()`` is checked against the launcher's pid, for a launcher that died
  before the call. The kernel sends the signal when the *thread* that forked the child ends, so the
  launcher spawns from the thread that runs the whole launch and stops every child before it returns.
  A dying launcher's other threads end one after the other, each sending it again: at exit (atexit,
  before Python restores the default handlers) the child clears it, so that a late one cannot kill a
  process that has already stopped cleanly.
* Everywhere: a daemon thread blocks reading the inherited pipe; EOF means every copy of its write end
  is closed, i.e. the launcher has gone.

Either way the process gets SIGTERM (its ordinary clean stop: records flushed, session closed); if it is
still running :data:`ORPHAN_GRACE` seconds later it exits at once.

:class:`SwarmWatch`: a router told its swarm (``fcswarm router --swarm``) exits once every process of
the swarm it has seen (their ``alive/*`` liveliness tokens) has been gone for :data:`SWARM_GRACE` s.
"""

from __future__ import annotations

import atexit
import contextlib
import ctypes
import os
import signal
import stat
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING, Any

from fcswarm.protocol.keys import ROUTER, Keys

if TYPE_CHECKING:
    import zenoh

ENV = "FCSWARM_LAUNCHER"
"""``PID:FD``: the launcher that started this process, and the fd of the read end of its pipe."""
ORPHAN_GRACE = 10.0
"""How long an orphan may take to stop after its SIGTERM before it exits hard (the launcher's grace)."""
SWARM_GRACE = 10.0
"""How long a router waits, once the last process of its swarm has gone, before it exits."""
PR_SET_PDEATHSIG = 1
EXIT_ORPHANED = 143
"""An orphan's exit status when it did not stop in time: 128 + SIGTERM, as if the signal had killed it."""

_lock = threading.Lock()
_pipe: tuple[int, int, int] | None = None  # (creator pid, read end, write end)
_gone = threading.Event()
_tied: tuple[int, int] | None = None  # (the launcher's pid, this process's parent when tied)
_told = threading.Event()
_exiting = threading.Event()


# -- launcher side ----------------------------------------------------------------------------------


def child_options() -> dict[str, Any]:
    """``subprocess.Popen`` keyword arguments (``env``, ``pass_fds``) that tie a child to this process:
    it stops when this process ends, however it ends. One pipe per process, made on first use; only
    this process holds its write end (non-inheritable, and never passed on)."""
    global _pipe
    with _lock:
        if _pipe is None or _pipe[0] != os.getpid():  # a forked copy of a launcher needs its own
            read, write = os.pipe()  # both non-inheritable: a child gets only the read end, by pass_fds
            _pipe = (os.getpid(), read, write)
        read = _pipe[1]
    return {"env": {**os.environ, ENV: f"{os.getpid()}:{read}"}, "pass_fds": (read,)}


class Terminated(KeyboardInterrupt):
    """SIGTERM or SIGHUP, raised in the main thread as Ctrl-C raises ``KeyboardInterrupt``."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def interrupt_on_signals(signals: tuple[int, ...] = (signal.SIGTERM, signal.SIGHUP)) -> Callable[[], None]:
    """Make these signals raise :class:`Terminated` in the main thread, once: further ones are ignored
    while the first is handled (the run is being stopped). Returns the function that puts the previous
    handlers back. Outside the main thread (where Python cannot set handlers) nothing changes."""
    if threading.current_thread() is not threading.main_thread():
        return lambda: None
    raised: list[int] = []

    def on_signal(signum: int, frame: FrameType | None) -> None:
        if not raised:
            raised.append(signum)
            raise Terminated(signum)

    previous = {s: signal.signal(s, on_signal) for s in signals}

    def restore() -> None:
        for s, handler in previous.items():
            signal.signal(s, handler)

    return restore


# -- child side -------------------------------------------------------------------------------------


def tie() -> None:
    """If a launcher started this process (``$FCSWARM_LAUNCHER``), stop it when the launcher ends (see
    the module). The variable is removed, so that processes this one starts are not tied to it."""
    global _tied
    value = os.environ.pop(ENV, None)
    if not value:
        return  # started by hand: lives on its own
    try:
        pid_text, fd_text = value.split(":")
        launcher, fd = int(pid_text), int(fd_text)
    except ValueError:
        print(f"fcswarm: ${ENV}={value!r}: expected PID:FD; not tied to a launcher", file=sys.stderr)
        return
    _parent_death_signal(signal.SIGTERM)
    if os.getppid() != launcher and not _running(launcher):  # it died before the prctl call
        _launcher_gone(launcher)
        return
    _tied = (launcher, os.getppid())
    atexit.register(_at_exit)
    if _is_pipe(fd):
        os.set_inheritable(fd, False)
        threading.Thread(target=_watch, args=(fd, launcher), name="fcswarm-lifetime", daemon=True).start()


def _parent_death_signal(signum: int) -> None:
    """Linux: ``signum`` to this process when its parent ends (0: none), ``prctl(PR_SET_PDEATHSIG)``.
    The kernel sends it again each time the parent's next thread ends (the child passes to another
    thread of the dying launcher first)."""
    if not sys.platform.startswith("linux"):
        return
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, ctypes.c_ulong(signum), 0, 0, 0)
    except (OSError, AttributeError):  # no libc prctl (another libc): the pipe watch remains
        pass


def _running(pid: int) -> bool:
    """Whether ``pid`` runs; on Linux, not once its main thread has ended (a dying launcher whose other
    threads are still ending)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()[0]
    except (OSError, IndexError):
        return True  # no /proc here
    return state not in ("Z", "X")


def _is_pipe(fd: int) -> bool:
    """Whether ``fd`` is an open pipe here (not closed by a wrapper on the way, nor reused)."""
    try:
        return stat.S_ISFIFO(os.fstat(fd).st_mode)
    except OSError:
        return False


def _watch(fd: int, launcher: int) -> None:
    """Block on the launcher's pipe; EOF (or an error) means the launcher has gone."""
    try:
        while os.read(fd, 64):  # the launcher never writes; data would be no news of its death
            pass
    except OSError:
        pass
    finally:
        os.close(fd)
    _launcher_gone(launcher)


def _launcher_gone(launcher: int) -> None:
    """Stop as on SIGTERM; exit at once if still running :data:`ORPHAN_GRACE` s later."""
    if _gone.is_set():
        return
    _gone.set()
    _tell(f"fcswarm: the launcher (pid {launcher}) has gone; stopping")
    if _exiting.is_set():
        return  # stopping already, and past the handlers: a signal now would only kill the interpreter
    timer = threading.Timer(ORPHAN_GRACE, _hard_exit)
    timer.daemon = True
    timer.start()
    main = threading.main_thread()
    if hasattr(signal, "pthread_kill") and main.ident is not None and main.is_alive():
        signal.pthread_kill(main.ident, signal.SIGTERM)  # at the main thread: its wait wakes (EINTR)
    else:
        os.kill(os.getpid(), signal.SIGTERM)


_flushers: list[Callable[[], None]] = []


def on_hard_exit(flush: Callable[[], None]) -> None:
    """Call ``flush`` (write buffered records to disk) before a hard exit, so what a process recorded is
    not lost when its stop hangs. Each gets at most :data:`FLUSH_WITHIN` s, on a thread of its own: a flush
    that blocks (the main thread stuck inside a write) cannot hold the exit back."""
    _flushers.append(flush)


FLUSH_WITHIN = 1.0


def _hard_exit() -> None:
    _told.clear()
    _tell(f"fcswarm: not stopped within {ORPHAN_GRACE:g} s of the launcher's end; exiting")
    for flush in list(_flushers):
        worker = threading.Thread(target=_quietly, args=(flush,), daemon=True)
        worker.start()
        worker.join(FLUSH_WITHIN)
    os._exit(EXIT_ORPHANED)


def _quietly(flush: Callable[[], None]) -> None:
    with contextlib.suppress(Exception):  # a closed or broken file: nothing more to save; the exit goes on
        flush()


def _at_exit() -> None:
    """The process is ending (its work done, records flushed): no more SIGTERM, from the kernel or the
    watch, since Python puts the default handlers back after this; and the reason, if it is the
    launcher's end (the watch's own line is often lost: the parent-death signal comes first)."""
    _exiting.set()
    _parent_death_signal(0)
    if _tied is not None and (_gone.is_set() or os.getppid() != _tied[1] or not _running(_tied[0])):
        _tell(f"fcswarm: stopped: the launcher (pid {_tied[0]}) has gone")


def _tell(line: str) -> None:
    """One line on stderr (the process's log), once."""
    with _lock:
        if _told.is_set():
            return
        _told.set()
    with contextlib.suppress(OSError, ValueError):  # stderr closed
        print(line, file=sys.stderr, flush=True)


# -- router side ------------------------------------------------------------------------------------


class SwarmWatch:
    """The processes of ``swarm`` seen through their liveliness tokens (but this process's own, named
    ``me``), and since when none is left: a router's reason to exit (:meth:`expired`)."""

    def __init__(
        self, session: zenoh.Session, swarm: str, me: str = ROUTER, grace: float = SWARM_GRACE
    ) -> None:
        from fcswarm.runtime.bus import token_change

        self.swarm = swarm
        self.grace = grace
        self._me = me
        self._token_change = token_change
        self._cond = threading.Condition()
        self.seen: set[str] = set()
        self._alive: set[str] = set()
        self._empty_since: float | None = None
        self._subscriber = session.liveliness().declare_subscriber(
            Keys(swarm).alive_all, self._on_token, history=True
        )

    def _on_token(self, sample: zenoh.Sample) -> None:
        name, put = self._token_change(sample)
        if name == self._me:
            return
        with self._cond:
            if put:
                self.seen.add(name)
                self._alive.add(name)
                self._empty_since = None
            else:
                self._alive.discard(name)
                if self.seen and not self._alive:
                    self._empty_since = time.monotonic()
            self._cond.notify_all()

    def expired(self) -> str | None:
        """Why to exit now (every process seen gone for the grace period), else ``None``; never before
        a first process has been seen."""
        with self._cond:
            since = self._empty_since
            if since is None or time.monotonic() - since < self.grace:
                return None
            seen = ", ".join(sorted(self.seen))
            return f"every process of swarm {self.swarm} seen ({seen}) has been gone for {self.grace:g} s"

    def wait(self, stop: threading.Event, poll: float = 0.25) -> str | None:
        """Until ``stop`` is set (``None``) or :meth:`expired` (its reason)."""
        while not stop.wait(poll):
            why = self.expired()
            if why is not None:
                return why
        return None
