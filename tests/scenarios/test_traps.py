"""The route layer (docs/planner.md §7) on layouts where Algorithms 1 and 2 alone are trapped: the shipped
room, U-trap and dead end, a variant of each (other offsets and widths), and a closed box around the
team; and on pillars. Each is flown in the reference runner, two at a time, with the sampled loop the agent
processes fly (neighbour accelerations a tick old, Remark 2: ``delayed``), which also keeps the suite short."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from fcswarm.config.scenario import Obstacle, load, validate
from fcswarm.results import metrics
from simworld.reference import simulate
from tests.flights import two_at_a_time

pytestmark = pytest.mark.slow


def box(name: str, x0: float, y0: float, x1: float, y1: float) -> Obstacle:
    """A wall or block 2 m tall over the rectangle (x0, y0)–(x1, y1)."""
    return Obstacle(name=name, min=(x0, y0, 0.0), max=(x1, y1, 2.0))


def room_walls() -> list[Obstacle]:
    """The shipped room's outer walls: 10 m × 6 m inside."""
    return [
        box("wall-west", -3.2, -3.2, -3.0, 3.2),
        box("wall-east", 7.0, -3.2, 7.2, 3.2),
        box("wall-south", -3.0, -3.2, 7.0, -3.0),
        box("wall-north", -3.0, 3.0, 7.0, 3.2),
    ]


VARIANTS: dict[str, tuple[str, list[Obstacle]]] = {
    # the room mirrored: the doorway 0.7 m wide near the north wall, the second partition from the south
    "room, mirrored": (
        "room",
        [
            *room_walls(),
            box("partition-1-south", 0.9, -3.0, 1.1, 1.9),
            box("partition-1-north", 0.9, 2.6, 1.1, 3.0),
            box("partition-2", 3.9, -3.0, 4.1, 1.0),
        ],
    ),
    # a wider, shallower cup, 0.3 m off the line to the goal
    "u-trap, wider and off the line": (
        "u-trap",
        [
            box("far-wall", 4.0, -1.3, 4.2, 1.9),
            box("arm-north", 2.0, 1.7, 4.0, 1.9),
            box("arm-south", 2.0, -1.3, 4.0, -1.1),
        ],
    ),
    # a corridor 1.8 m wide (the formation's 1 m + 0.8 m), its mouth 0.5 m further in
    "dead-end, narrower and shorter": (
        "dead-end",
        [
            box("side-north", 0.5, 0.9, 4.0, 1.1),
            box("side-south", 0.5, -1.1, 4.0, -0.9),
            box("end-wall", 4.0, -1.1, 4.2, 1.1),
        ],
    ),
}
CLOSED_BOX = [
    box("west", -3.2, -2.0, -3.0, 2.0),
    box("east", 0.2, -2.0, 0.4, 2.0),
    box("south", -3.0, -2.0, 0.2, -1.8),
    box("north", -3.0, 1.8, 0.2, 2.0),
]
"""A closed box 3.2 m × 3.6 m around the team: no way out."""

HOLD_WITHIN = 30.0
"""Seconds by which the team in the closed box must hold: the leaders' beams sweep its walls while the
route leads to each gap still unseen between their hits, and each gap is closed once seen."""


def _fly(ref: str, obstacles: list[Obstacle] | None, overrides: list[str]) -> dict[str, Any]:
    s = load(ref, ["controller.acceleration_feedback=delayed", *overrides])
    if obstacles is not None:
        s = s.replace(obstacles=tuple(obstacles))
        validate(s)
    tr = simulate(s)
    m = metrics.compute(s, tr)
    last = tr.t >= tr.t[-1] - 10.0
    return {
        "m": m,
        "radius": s.bodies.radius,
        "events": tr.events,
        "v_drift": float(np.linalg.norm(tr.p_v[last][-1] - tr.p_v[last][0])),
    }


RUNS: dict[str, tuple[str, list[Obstacle] | None, list[str]]] = {
    **{f"{name} (shipped)": (name, None, []) for name in ("room", "u-trap", "dead-end", "pillars")},
    **{name: (ref, walls, []) for name, (ref, walls) in VARIANTS.items()},
    # Algorithms 1 and 2 alone, without the avoidance filter: the claim is the planner's, and it saves time
    **{
        f"{name}, paper": (name, None, ["planner.mode=paper", "safety.avoidance=false"])
        for name in ("room", "u-trap", "dead-end")
    },
    "closed box": ("room", CLOSED_BOX, ["run.duration=40"]),
}


@pytest.fixture(scope="module")
def flown() -> dict[str, dict[str, Any]]:
    return two_at_a_time(_fly, RUNS)


ROUTED = [name for name in RUNS if not name.endswith(", paper") and name != "closed box"]


@pytest.mark.parametrize("name", ROUTED)
def test_the_route_layer_reaches_the_goal_without_a_contact(flown, name):
    run = flown[name]
    m = run["m"]
    assert m["goal_reached"], [(e["t"], e["mode"]) for e in run["events"]]
    assert m["collisions"] == 0
    assert m["min_obstacle_clearance"] > run["radius"]
    assert m["min_agent_separation"] > 2 * run["radius"]
    assert "hold" not in [e["mode"] for e in run["events"]]


@pytest.mark.parametrize("name", ["room", "u-trap", "dead-end"])
def test_algorithms_1_and_2_alone_are_trapped_there(flown, name):
    """The same layout in planner.mode = "paper" does not reach the goal in the same time."""
    run = flown[f"{name}, paper"]
    assert not run["m"]["goal_reached"]
    assert flown[f"{name} (shipped)"]["m"]["goal_reached"]


def test_a_closed_box_ends_in_no_route_and_a_hold(flown):
    run = flown["closed box"]
    holds = [e for e in run["events"] if e["mode"] == "hold"]
    assert holds and holds[0]["t"] <= HOLD_WITHIN, [(e["t"], e["mode"]) for e in run["events"]]
    assert "no route" in str(holds[0]["note"])
    assert run["events"][-1]["mode"] == "hold"  # and it stays so
    assert run["v_drift"] < 0.05  # V stands still for the last 10 s
    assert run["m"]["collisions"] == 0 and not run["m"]["goal_reached"]
