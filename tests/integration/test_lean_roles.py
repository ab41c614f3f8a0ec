"""Role processes stay lean: no agent, planner, world or bridge loads scipy or matplotlib, at start-up or
while it runs. Those belong to the launcher, the analysis and the plots; a role process on a small
companion computer pays for every library it maps (docs/runtime.md §1). The one exception: a planner
flying the route layer maps scipy for its search.

The live test reads ``/proc/<pid>/maps`` of every role process of a real run while it runs: any scipy
or matplotlib import maps at least one of their compiled extension modules, so a single one there fails
the test."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

HEAVY = ("scipy", "matplotlib", "cryptography")
"""cryptography (about 9 MB resident) only signs and checks the operator's signature on a served scenario
(fcswarm/security/operator.py): no role process of a launch needs it, since the launcher serves it."""
ROLES = ("agent", "planner", "world")


def _children() -> dict[int, int]:
    """pid -> parent pid of every process on the machine."""
    out = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            out[int(entry.name)] = int(stat.rsplit(")", 1)[1].split()[1])
    return out


def _descendants(root: int) -> list[int]:
    parent = _children()
    found, frontier = [], [root]
    while frontier:
        p = frontier.pop()
        kids = [c for c, pp in parent.items() if pp == p]
        found += kids
        frontier += kids
    return found


def _role(pid: int) -> str | None:
    try:
        argv = (Path(f"/proc/{pid}") / "cmdline").read_bytes().split(b"\0")
    except OSError:
        return None
    words = [a.decode() for a in argv]
    if words[1:3] == ["-m", "fcswarm"] and len(words) > 3 and words[3] in ROLES:
        return words[3]
    return None


def _heavy_maps(pid: int) -> set[str]:
    try:
        maps = (Path(f"/proc/{pid}") / "maps").read_text()
    except OSError:
        return set()
    return {
        line.split()[-1]
        for line in maps.splitlines()
        if any(f"/{lib}/" in line or f"/{lib}.libs/" in line for lib in HEAVY)
    }


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/maps").exists(), reason="needs /proc")
@pytest.mark.parametrize("mode", ["paper", "route"])
def test_no_role_process_maps_scipy_or_matplotlib(tmp_path, mode):
    env = {**os.environ, "PYTHONPATH": os.getcwd()}
    out = str(tmp_path / "run")
    launcher = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "fcswarm",
            "launch",
            "experiment1",
            "--set",
            "run.duration=3",
            "--set",
            f"planner.mode={mode}",
            "--no-plots",
            "--out",
            out,
        ],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )
    seen: dict[int, str] = {}
    reads: dict[int, int] = {}
    heavy: dict[str, set[str]] = {}
    try:
        while launcher.poll() is None:
            for pid in _descendants(launcher.pid):
                role = _role(pid)
                if role is None:
                    continue
                seen[pid] = role
                reads[pid] = reads.get(pid, 0) + 1
                found = _heavy_maps(pid)
                if found:
                    heavy.setdefault(f"{role} (pid {pid})", set()).update(found)
            time.sleep(0.2)
        output = launcher.stdout.read().decode() if launcher.stdout else ""
    finally:
        if launcher.poll() is None:
            launcher.kill()
        launcher.wait()
    # 3 s is too short for experiment1's goal (exit 1, mission not completed); the run itself completed
    assert launcher.returncode in (0, 1) and (tmp_path / "run" / "trajectory.npz").exists(), output
    assert sorted(set(seen.values())) == sorted(ROLES), seen
    assert min(reads.values()) >= 3, reads  # each one read again and again, through start-up and the run
    if mode == "route":  # the planner's search maps scipy, nothing else maps anything heavy
        planner = {name for name in heavy if name.startswith("planner ")}
        assert planner and all("/scipy" in path for name in planner for path in heavy[name]), heavy
        heavy = {name: paths for name, paths in heavy.items() if name not in planner}
    assert not heavy, heavy


def test_hwbridge_imports_no_scipy_or_matplotlib():
    """The bridge's whole import graph, as ``python -m hwbridge`` loads it before it opens a radio, and
    the motion-capture adapter's with Qualisys's SDK."""
    code = (
        "import sys, hwbridge.process, hwbridge.vehicle, hwbridge.bridge, hwbridge.mocap, qtm_rt\n"
        f"print(','.join(m for m in {HEAVY!r} if m in sys.modules))\n"
    )
    env = {**os.environ, "PYTHONPATH": os.getcwd()}
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "", f"hwbridge loads {r.stdout.strip()}"
