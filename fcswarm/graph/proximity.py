"""The relative sensor a body server gives each agent when ``safety.avoidance`` is on (docs/theory.md §8).

The avoidance filter (:mod:`agent.avoidance`) needs every agent near an agent, not only its graph
neighbours. Like an on-board sensor, the world, or each hardware bridge from its vehicles' estimates and
its peer bridges', tells an agent on its ``body/<name>/nearby`` key which agents are within
:func:`reach` of it and where their positioning systems put them. What is within reach is decided here,
once, for the reference runner, the world and the bridges alike. Pure numpy, no I/O.
"""

from __future__ import annotations

import math

import numpy as np

from fcswarm.config.scenario import Scenario


def reach(distance: float, radius: float, braking: float, fastest: float, dt: float) -> tuple[float, float]:
    """(how far other agents are considered [m], the margin added to the distance D [m]) when no agent
    is faster than ``fastest`` [m/s]: the margin is what a pair closes in one tick, 2·fastest·dt, and the
    reach is at least D + margin + fastest²/a (a = ``braking``), from where a pair closing at 2·fastest
    can still stop before D."""
    margin = 2.0 * fastest * dt
    return max(radius, distance + margin + fastest * fastest / braking), margin


def sensing_range(s: Scenario) -> float:
    """The relative sensor's range in a distributed run [m]: :func:`reach` at ``controller.v_max``, which
    must be finite there (checked by the launcher and the agent)."""
    f, c = s.safety, s.controller
    return reach(f.avoid_distance, f.avoid_radius, f.avoid_braking, c.v_max, s.bodies.dt)[0]


def within(p: np.ndarray, radius: float) -> list[np.ndarray]:
    """For each point i of ``p`` (N, 3), the indices j ≠ i with ‖p_i − p_j‖ < ``radius``, ascending."""
    p = np.asarray(p, float)
    close = np.linalg.norm(p[:, None, :] - p[None, :, :], axis=-1) < radius
    np.fill_diagonal(close, False)
    return [np.flatnonzero(row) for row in close]


def needs_finite_speed(s: Scenario) -> str | None:
    """Why a distributed run cannot give ``s`` its relative sensor, or ``None``."""
    if s.safety.avoidance and not math.isfinite(s.controller.v_max):
        return (
            "safety.avoidance: a distributed run needs a finite controller.v_max, from which each agent's "
            "relative sensor takes its range (docs/theory.md §8); set controller.v_max"
        )
    return None
