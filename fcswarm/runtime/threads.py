"""Where a process's CPU went, by thread: its main thread, Zenoh's threads by kind, and the rest.

Read from ``/proc/self/task/*/stat`` (Linux): each thread's name (``comm``) and its user and system time
in clock ticks. Zenoh's runtime names its threads by pool: ``rx-N`` receive from links and run the sample
callbacks (so fcswarm's decode-and-store), ``tx-N`` send, ``net-N``, ``acc-N`` and ``app-N`` do the rest
(:data:`ZENOH_POOLS`). The main thread is the one whose id is the process id; every other thread (Python's
own: timers, the progress bar, the heartbeat) counts as ``other``. Where there is no ``/proc`` the split is
empty.
"""

from __future__ import annotations

import contextlib
import cProfile
import os
from collections.abc import Iterator
from pathlib import Path

ZENOH_POOLS = ("rx", "tx", "net", "acc", "app")
"""The name prefixes of Zenoh's runtime threads (``<pool>-<n>``)."""


def cpu_by_thread() -> dict[str, float]:
    """CPU seconds (user + system) this process has spent so far: ``main``, one entry per Zenoh pool
    that has a thread, and ``other``."""
    tick = os.sysconf("SC_CLK_TCK")
    out: dict[str, float] = {}
    for stat in Path("/proc/self/task").glob("*/stat"):
        try:
            text = stat.read_text()
        except OSError:
            continue  # the thread ended meanwhile
        name = text[text.index("(") + 1 : text.rindex(")")]
        fields = text[text.rindex(")") + 2 :].split()
        seconds = (int(fields[11]) + int(fields[12])) / tick  # utime, stime
        pool = name.split("-", 1)[0]
        if stat.parent.name == str(os.getpid()):
            group = "main"
        elif pool in ZENOH_POOLS and name[len(pool) + 1 :].isdigit():
            group = pool
        else:
            group = "other"
        out[group] = out.get(group, 0.0) + seconds
    return out


PROFILE = "FCSWARM_PROFILE"
"""An environment variable naming a folder: each process then profiles its main thread with cProfile and
writes ``<folder>/<process>.pstats`` when its loop ends (``fcswarm bench --distributed`` sets it for the
profile of the tick's own Python; cProfile slows that Python about twofold, so profiled runs are not
timed)."""


@contextlib.contextmanager
def profiled(process: str) -> Iterator[None]:
    """Profile what runs inside on this thread when $FCSWARM_PROFILE names a folder; else nothing."""
    folder = os.environ.get(PROFILE)
    if not folder:
        yield
        return
    profile = cProfile.Profile()
    profile.enable()
    try:
        yield
    finally:
        profile.disable()
        with contextlib.suppress(OSError):  # a profile is a measurement aid: never an error of the run
            Path(folder).mkdir(parents=True, exist_ok=True)
            profile.dump_stats(str(Path(folder) / f"{process}.pstats"))
