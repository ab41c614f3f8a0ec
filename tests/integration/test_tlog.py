"""A run's ``run.tlog`` read by stock ``mavlogdump.py --dialect fcswarm`` (after ``fcswarm dialect
install``): every agent's shared state equals what the run recorded, and fcswarm's own messages decode."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fcswarm.config.scenario import load
from fcswarm.launcher.launch import LaunchOptions, launch

pytestmark = pytest.mark.slow

MAVLOGDUMP = Path(sys.executable).parent / "mavlogdump.py"


def _dump(tlog: Path, kind: str) -> list[dict]:  # type: ignore[type-arg]
    args = ["--dialect", "fcswarm", "--types", kind, "--format", "json", "--show-source", str(tlog)]
    r = subprocess.run(
        [sys.executable, str(MAVLOGDUMP), *args],
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "PYTHONPATH": os.getcwd()},
    )
    assert r.returncode == 0, r.stderr[-2000:]
    return [json.loads(line.replace("NaN", "null")) for line in r.stdout.splitlines() if line.startswith("{")]


def test_mavlogdump_decodes_the_run_tlog_into_the_recorded_states(tmp_path, fcswarm):
    s = load("experiment1", ["run.duration=3"])
    # 3 s: too short for the goal, long enough for 150 ticks; no figures (--no-plots): data only
    _, folder = launch(s, str(tmp_path / "run"), LaunchOptions(plots=False))
    assert (folder / "trajectory.npz").exists() and (folder / "run.mcap").exists()
    assert not list(folder.glob("*.png"))
    r = fcswarm("dialect", "install")
    assert r.code == 0 and r.out.strip().endswith("fcswarm.py")
    tr = np.load(folder / "trajectory.npz")
    names = [str(n) for n in tr["names"]]
    ids = {a.id: a.name for a in s.agents}
    dt = s.bodies.dt

    states = [
        e for e in _dump(folder / "run.tlog", "LOCAL_POSITION_NED_COV") if e["meta"]["srcSystem"] in ids
    ]
    ticks = len(tr["t"])
    assert len(states) >= len(ids) * (ticks - 1)  # each agent, every tick
    worst = 0.0
    for e in states:
        k = round(e["data"]["time_usec"] / 1e6 / dt)
        if k >= ticks:
            continue
        east, north, up = tr["p"][k, names.index(ids[e["meta"]["srcSystem"]])]
        d = e["data"]
        worst = max(worst, abs(d["x"] - north), abs(d["y"] - east), abs(d["z"] + up))
    print(f"run.tlog: {len(states)} agent states, worst gap to the trajectory {worst:.2e} m")
    assert worst <= 1e-5  # float32

    scales = _dump(folder / "run.tlog", "FCSWARM_SCALE")  # the project's own message, from the planner
    assert len(scales) >= ticks - 1 and {e["meta"]["srcSystem"] for e in scales} == {251}
    for e in scales:
        k = e["data"]["tick"]
        if k < ticks:
            sy, sx, sz = e["data"]["scale"]  # NED axis order: x and y swapped
            assert np.allclose([sx, sy, sz], tr["scale"][k], atol=1e-6)
