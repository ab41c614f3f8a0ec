"""The missions under a real positioning system (docs/sensing.md): experiment1 and experiment2 reach the
goal with no contact of any kind when the agents fly on a Lighthouse-like estimate 30 ms late, for
several seeds of the estimation errors. The distributed run of the same conditions is
tests/integration/test_distributed.py; the success rates over many seeds and under `uwb` come from
``fcswarm sweep`` (docs/results.md §7)."""

from __future__ import annotations

from typing import Any

import pytest

from simworld.sweep import fly
from tests.flights import two_at_a_time

pytestmark = pytest.mark.slow

NAMES = ["experiment1", "experiment2"]
SEEDS = [0, 2]


def _fly(name: str, seed: int) -> dict[str, Any]:
    sets = ["positioning.preset=lighthouse", "positioning.delay=0.03"]
    row, s, tr, _ = fly(name, [*sets, f"positioning.seed={seed}", f"sensors.seed={seed}"])
    assert not s.positioning.exact and s.positioning.delay == 0.03
    return {"row": row, "radius": s.bodies.radius, "events": [(e["t"], e["mode"]) for e in tr.events]}


@pytest.fixture(scope="module")
def flown() -> dict[tuple[str, int], dict[str, Any]]:
    return two_at_a_time(_fly, {(name, seed): (name, seed) for name in NAMES for seed in SEEDS})


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("name", NAMES)
def test_the_mission_succeeds_on_a_lighthouse_estimate_30_ms_late(flown, name, seed):
    run = flown[name, seed]
    row = run["row"]
    assert row["goal_reached"], run["events"]
    assert row["collisions"] == 0 and row["success"]
    assert row["min_agent_separation"] > 2 * run["radius"]
