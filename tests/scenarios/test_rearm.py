"""The fixed-time law stays the law through a formation change: a smooth change of s is fed forward
through ds/dt (the offset-rate term of eqs. 3-6) and does not re-arm the window; only a jump of s does
(agent.gains.scale_jumped, used alike by the agents and the reference runner)."""

from __future__ import annotations

import numpy as np
import pytest

import simworld.reference as reference
from agent.gains import SCALE_JUMP, scale_jumped
from fcswarm.config.scenario import load
from simworld.reference import ReferenceRunner


def test_a_step_at_the_announced_rate_is_smooth_and_anything_more_is_a_jump():
    s0, rate, dt = np.array([1.0, 0.9, 1.0]), np.array([0.0, -0.1, 0.0]), 0.01
    assert not scale_jumped(s0, s0 + rate * dt, rate, dt)
    assert not scale_jumped(s0, s0 + rate * 3 * dt, rate, 3 * dt)  # two samples lost on the way
    assert scale_jumped(s0, s0 + np.array([0.0, -0.2, 0.0]), rate, dt)  # the offsets step
    assert scale_jumped(s0, s0 + np.array([0.0, 0.0, 2 * SCALE_JUMP]), np.zeros(3), dt)


def _shrink_error(tr, s) -> float:
    """The largest leader formation error while s is below 1 (the shrink, the pass, the restore)."""
    during = np.any(tr.scale < 1.0 - 1e-9, axis=1)
    leaders = np.array(tr.is_leader)
    return float(np.linalg.norm(tr.xi[during][:, leaders], axis=-1).max())


@pytest.mark.slow
def test_during_experiment1s_shrink_the_leaders_gains_are_the_laws(monkeypatch):
    s = load("experiment1")
    runner = ReferenceRunner(s, wire=True)
    seen = []
    gains = runner._gains

    def spy(t):
        k = gains(t)
        seen.append((t, runner.rearmed, runner.virtual.mode))
        return k

    monkeypatch.setattr(runner, "_gains", spy)
    tr = runner.run()
    assert tr.scale[:, 1].min() < 0.5  # the formation did shrink
    shrinking = [x for x in seen if x[2] == "shrink"]
    assert len(shrinking) > 100
    assert not any(rearmed for _, rearmed, _ in seen)  # never re-armed: the law's own gains throughout
    t = shrinking[len(shrinking) // 2][0]
    assert runner.schedule.gains(t) == runner.schedule.gains(t, 0.0, False)
    new = _shrink_error(tr, s)
    # the rule before: every change of s re-armed the window
    monkeypatch.setattr(reference, "scale_jumped", lambda *a: True)
    old = _shrink_error(ReferenceRunner(s, wire=True).run(), s)
    print(f"experiment1: max leader error while s < 1: {new:.4f} m (re-arm on every change: {old:.4f} m)")
    assert new <= old * 1.05 + 1e-3


def test_a_jump_of_s_rearms_the_leaders_window():
    s = load("experiment1")
    runner = ReferenceRunner(s, wire=True)
    runner.virtual.scale = np.array([1.0, 0.98, 1.0])  # smooth only at 2 /s, announced 0
    runner.virtual.scale_rate = np.zeros(3)
    runner._follow_scale(1.0)
    assert runner.rearmed and runner.t0 == 1.0
    smooth = ReferenceRunner(s, wire=True)
    smooth.virtual.scale = np.array([1.0, 0.999, 1.0])
    smooth.virtual.scale_rate = np.array([0.0, -0.1, 0.0])
    smooth._follow_scale(0.01)
    assert not smooth.rearmed
