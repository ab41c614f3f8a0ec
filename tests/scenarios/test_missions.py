"""Experiments 1 and 2 (Sec. V) and a layout beyond the paper's, flown in the reference runner: the
claims of the planner issue, each a number that a broken planner, sensor or law would miss."""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pytest

from fcswarm.config.scenario import load
from fcswarm.results import metrics
from simworld.reference import simulate
from tests.flights import two_at_a_time

pytestmark = pytest.mark.slow

MISSIONS = [
    ("experiment1", "prescribed", (1,)),
    ("experiment1", "paper", (1,)),
    ("experiment2", "prescribed", (1, 2)),
    ("experiment2", "paper", (1, 2)),
    ("pillars", "prescribed", (1,)),
    ("pillars", "paper", (1,)),
]


def _fly(name: str, law: str) -> dict[str, Any]:
    s = load(name, [f"controller.law={law}", "planner.mode=paper"])
    tr = simulate(s)
    return {"m": metrics.compute(s, tr), "radius": s.bodies.radius, "final_scale": tr.scale[-1]}


@pytest.fixture(scope="module")
def flown() -> dict[tuple[str, str], dict[str, Any]]:
    return two_at_a_time(_fly, {(name, law): (name, law) for name, law, _ in MISSIONS})


@pytest.mark.parametrize(("name", "law", "choked"), MISSIONS)
def test_mission_reaches_the_goal_safely_and_squeezes_only_the_blocked_axes(flown, name, law, choked):
    """Algorithm 2's sequence at each layout's choke point, with Algorithms 1 and 2 alone (pillars, whose
    default is the route layer, as its figure in docs/planner.md §5 is; with the route layer:
    tests/scenarios/test_traps.py)."""
    m, radius = flown[name, law]["m"], flown[name, law]["radius"]
    assert m["goal_reached"], m["modes"]
    assert m["collisions"] == 0
    assert m["min_obstacle_clearance"] > radius
    assert m["min_agent_separation"] > 2 * radius
    assert m["fraction_followers_inside_hull_after_T"] >= 0.99
    for axis in range(3):
        if axis in choked:
            assert m["min_scale"][axis] < 1.0  # shrunk at the choke point ...
        else:
            assert m["min_scale"][axis] == 1.0
    np.testing.assert_allclose(flown[name, law]["final_scale"], 1.0)  # ... and restored afterwards
    modes = [e["mode"] for e in m["modes"]]
    for expected in ("choke-stop", "shrink", "pass", "restore", "arrived"):
        assert expected in modes, modes
    assert modes.index("choke-stop") < modes.index("shrink") < modes.index("pass") < modes.index("arrived")


def test_experiment1_timeline_resembles_the_papers(tmp_path, fcswarm):
    """Fig. 10: formation, choke point detected, shrunk, obstacle, clear, goal."""
    out = tmp_path / "e1"
    r = fcswarm("simulate", "experiment1", "--out", str(out))
    assert r.code == 0, r.err
    assert "mission: goal reached" in r.out and "collisions 0" in r.out
    events = json.loads((out / "events.json").read_text())
    first = {e["mode"]: e["t"] for e in reversed(events)}
    assert first["choke-stop"] < first["shrink"] < first["pass"] < first["arrived"] <= 60.0
    m = json.loads((out / "metrics.json").read_text())
    assert m["max_formation_error_T"] < 1e-3  # formation by T = 5 s, before the choke point
    assert m["time_to_goal"] is not None and m["time_to_goal"] < 60.0
    for png in ("fig9_trajectories.png", "fig11_errors.png", "view3d.png"):
        assert (out / png).stat().st_size > 0
