"""Simulated bodies: eq. (1), ṗ = v, v̇ = a, with the inner loop as a first-order lag ȧ = (u − a)/τ.

With τ = 0 the body is the paper's double integrator (a = u). Commands are held over a tick (zero-order
hold), and each step is the exact solution over the tick (:func:`fcswarm.protocol.forecast.hold_step`,
the step the agents forecast their bodies with), so no integration error enters the sampled loop however
large the gains.

:class:`Bodies` is the one body model of every simulated world: the world process, the reference runner
and the emulated Crazyflie all hold their bodies in it, step them with :meth:`Bodies.step` and read what
their positioning system reports with :meth:`Bodies.measure` (:mod:`simworld.positioning`), so a
distributed run draws the same estimation errors as the reference runner, draw for draw.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from fcswarm.protocol.forecast import hold_step
from simworld.positioning import Estimator


def cap_speed(v: np.ndarray, v_max: float) -> np.ndarray:
    """Scale each row of v down to ‖v_i‖ ≤ v_max (the vehicle's own velocity limit)."""
    if not math.isfinite(v_max):
        return v
    speed = np.linalg.norm(v, axis=-1, keepdims=True)
    capped: np.ndarray = v * np.minimum(1.0, v_max / np.maximum(speed, 1e-300))
    return capped


@dataclass
class Bodies:
    """N bodies: their true state (p, v, a), each (N, 3), the inner-loop lag τ, and the positioning
    system that estimates them (:class:`simworld.positioning.Estimator`; ``None``: the agents get the
    truth)."""

    p: np.ndarray
    v: np.ndarray
    a: np.ndarray
    lag: float = 0.0
    estimator: Estimator | None = None
    noise: tuple[np.ndarray, np.ndarray] = field(init=False)
    """The estimate's (position, velocity) error at the last :meth:`measure` (zero before the first)."""

    def __post_init__(self) -> None:
        self.p, self.v, self.a = (np.array(x, float) for x in (self.p, self.v, self.a))
        self.noise = (np.zeros_like(self.p), np.zeros_like(self.p))
        if self.estimator is not None and self.estimator.exact:
            self.estimator = None

    @classmethod
    def of(cls, s: Any, names: list[str] | None = None) -> Bodies:
        """The bodies of scenario ``s`` (of the agents ``names``, default all) at their starts, with the
        scenario's positioning system."""
        agents = [a for a in s.agents if names is None or a.name in names]
        p = np.array([a.position for a in agents], float).reshape(-1, 3)
        v = np.array([a.velocity for a in agents], float).reshape(-1, 3)
        estimator = Estimator(s.positioning, [a.id for a in agents], s.bodies.dt)
        return cls(p, v, np.zeros_like(p), s.bodies.acceleration_lag, estimator)

    @property
    def exact(self) -> bool:
        """The agents get the truth."""
        return self.estimator is None

    def measure(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """What the bodies' positioning system reports now: (p̂, v̂, â). Call it once per tick: the model
        draws this tick's errors and keeps its state (bias, drift, delay line)."""
        if self.estimator is None:
            return self.p, self.v, self.a
        p_hat, v_hat, a_hat = self.estimator.estimate(self.p, self.v, self.a)
        self.noise = (p_hat - self.p, v_hat - self.v)
        return p_hat, v_hat, a_hat

    def step(self, u: np.ndarray, dt: float, lag: float | None = None) -> None:
        """Advance every body by ``dt`` under the commands ``u`` (N, 3), held (:func:`hold_step`);
        ``lag``: another inner-loop lag for this step (0: the command acts at once, as gravity on a
        body whose motors are off)."""
        self.p, self.v, self.a = hold_step(self.p, self.v, self.a, u, dt, self.lag if lag is None else lag)
