"""Real link cuts: every process of a mesh run in its own network namespace (veth pairs on a private
bridge this test's launcher makes and removes), and one graph link cut by blackhole routes between two
namespaces. Skipped, with the reason, where namespaces cannot be made (no root, no iproute2)."""

from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest

from fcswarm.config.scenario import load
from fcswarm.launcher.launch import LaunchOptions, launch
from fcswarm.launcher.netns import available
from fcswarm.runtime.node import read_records

WHY = available()


def test_a_cut_needs_namespaces(tmp_path, fcswarm):
    path = tmp_path / "faults.toml"
    path.write_text('[[faults]]\nkind = "cut"\nsrc = "L1"\ndst = "L2"\nstart = 1.0\nend = 2.0\n')
    r = fcswarm("launch", "paper-sim", "--clock", "wall", "--faults", str(path), "--out", str(tmp_path / "r"))
    assert r.code == 2 and "a 'cut' fault cuts a real link and needs --netns" in r.err
    path.write_text('[[faults]]\nkind = "cut"\nsrc = "L1"\ndst = "F3"\nstart = 1.0\nend = 2.0\n')
    r = fcswarm("launch", "paper-sim", "--clock", "wall", "--faults", str(path), "--netns")
    assert r.code == 2 and "a cut needs two agents joined by an edge, and an end" in r.err


@pytest.mark.slow
@pytest.mark.netns
@pytest.mark.skipif(WHY is not None, reason=f"no network namespaces here: {WHY}")
def test_cutting_the_real_link_between_two_namespaces_degrades_exactly_its_ends(tmp_path):
    faults = tmp_path / "faults.toml"
    faults.write_text('[[faults]]\nkind = "cut"\nsrc = "L1"\ndst = "L2"\nstart = 4.0\nend = 8.0\n')
    # 25 Hz, as the fault matrix runs paper-sim: its 18 processes at 50 Hz need about all of a 2-core
    # machine, and a row must not fail because the machine is busy (docs/runtime.md §5.3)
    s = load(
        "paper-sim", ["run.duration=14", "controller.T=2.5", "controller.law=prescribed", "bodies.dt=0.04"]
    )
    code, folder = launch(
        s, str(tmp_path / "run"), LaunchOptions(clock="wall", faults=str(faults), netns=True)
    )
    missed = json.loads((folder / "metrics.json").read_text())["distributed"]["missed_tick_fraction"] or 0.0
    if missed > 0.3:  # the host did not keep the clock (tests/faults/test_matrix.py, MAX_MISSED)
        pytest.skip(f"the host did not keep the wall clock: {missed:.0%} of the world's ticks missed")
    assert code == 0
    plan = json.loads((folder / "plan.json").read_text())
    hosts = {e.split("/")[1].rsplit(":", 1)[0] for e in plan["endpoints"].values()}
    assert len(hosts) == len(plan["processes"]) and all(h.startswith("10.213.") for h in hosts)
    (event,) = json.loads((folder / "faults.json").read_text())
    assert event["kind"] == "cut" and event["restored_t"] >= 8.0

    def modes(name):
        records = read_records(folder / "records" / f"agent-{name}.msgpack")
        return [(r["k"] * s.bodies.dt, r["mode"]) for r in records if "k" in r], [
            r["health"] for r in records if "health" in r
        ]

    for end, other in (("L1", "L2"), ("L2", "L1")):
        timeline, tables = modes(end)
        degraded = [t for t, m in timeline if m == "degraded"]
        assert degraded, f"{end} never ran degraded"
        seen = degraded[0] - event["t"]
        back = next(t for t, m in timeline if t > degraded[-1]) - event["restored_t"]
        print(f"{end}: degraded {1e3 * seen:.0f} ms after the cut, normal {back:.2f} s after the restore")
        assert 0.2 <= seen <= 1.5  # stale after 0.25 s, before the lease of 1 s has run out
        assert back <= 8.0  # the dialing side reconnects (0.2 s to 4.3 s seen: Zenoh's retry back-off)
        during = [r for tab in tables if 5.5 <= tab["t"] <= 7.5 for r in tab["links"] if r["source"] == other]
        assert during and all(r["state"] == "lost" and not r["alive"] for r in during)
    for name in ("L3", "L5", "F1"):  # everyone else keeps every link
        timeline, _ = modes(name)
        assert {m for _, m in timeline} == {"normal"}, name
    xi = np.load(folder / "trajectory.npz")["xi"]
    assert np.linalg.norm(xi[-25:], axis=2).max() < 0.05  # the last second
    left = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    assert "fcs" not in left  # every namespace made for the run is gone
