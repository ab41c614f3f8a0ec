"""Obstacles, goal, planner and sensor settings are checked at load, each with a one-line error."""

from __future__ import annotations

import pytest

BAD_WORLD = {
    "overlapping boxes": (
        ["obstacles.obstacle.min=[1.3, 0.4, 0.0]", "obstacles.obstacle.max=[1.6, 0.6, 2.0]"],
        "obstacles[2] (obstacle): overlaps obstacles[0] (choke-left)",
    ),
    "degenerate box": (
        ["obstacles.obstacle.max=[3.35, 0.25, 2.0]"],
        "obstacles[2] (obstacle): degenerate box",
    ),
    "goal inside an obstacle": (
        ["goal.position=[3.5, 0.1, 0.8]"],
        "goal.position: [3.5, 0.1, 0.8] lies inside obstacle obstacle",
    ),
    "Q* <= r_s": (
        ["planner.Q=0.5"],
        "planner.Q: the repulsion range Q* = 0.5 m must exceed the safe radius r_s = 0.6 m",
    ),
    "agent starts inside an obstacle": (
        ["agents.L1.position=[3.5, 0.1, 0.8]"],
        "agents (L1): starts at [3.5, 0.1, 0.8], inside obstacle obstacle",
    ),
    "safe radius smaller than the formation": (
        ["planner.r_s=0.3", "planner.Q=0.6"],
        "planner.r_s: the safe radius 0.3 m must cover the formation",
    ),
    "unknown beam": (['sensors.beams=["front", "sideways"]'], "sensors.beams[1]: expected one of"),
    "s_min out of range": (["planner.s_min=1.5"], "planner.s_min: must be in (0, 1]"),
    "unknown planner mode": (['planner.mode="graph"'], "planner.mode: expected one of"),
    "route repulsion beyond Q*": (
        ["planner.mode=route", "planner.route_repulsion=1.5"],
        "planner.route_repulsion: must lie in (r_s, Q*] = (0.6, 1.2] m, got 1.5",
    ),
    "route layer with no leader near V's height": (
        [
            "planner.mode=route",
            "agents.L1.offset=[0.4, 0.0, 0.3]",
            "agents.L2.offset=[0.0, 0.4, 0.3]",
            "agents.L3.offset=[-0.4, 0.0, 0.3]",
            "agents.L4.offset=[0.0, -0.4, 0.3]",
        ],
        "planner.mode: the route layer maps the level beams of leaders within route_band",
    ),
    "route grid too large to search": (
        ["planner.mode=route", "planner.route_cell=0.005"],
        "planner.route_cell: a route grid of 0.005 m cells over the start, the goal and route_margin",
    ),
}


@pytest.mark.parametrize("case", sorted(BAD_WORLD))
def test_bad_world_is_a_clear_error_at_load(case, fcswarm, tmp_path):
    overrides, expected = BAD_WORLD[case]
    args = ["simulate", "experiment1", "--out", str(tmp_path / "run")]
    for item in overrides:
        args += ["--set", item]
    r = fcswarm(*args)
    assert r.code == 2
    lines = r.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("fcswarm: error: experiment1.toml: "), r.err
    assert expected in lines[0]
    assert not (tmp_path / "run").exists()


def test_touching_boxes_are_allowed(fcswarm):
    r = fcswarm("check", "experiment2")  # the cave's floor and ceiling touch its walls
    assert r.code == 0, r.err
