"""The virtual leader's reference motion, ṗ_{N+1} = v_ref (Sec. III-D), and the interface the runners
use: a source of :class:`Reference` states, the scaling vector s of eq. (39), and a mode."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from fcswarm.config.scenario import VirtualLeader


@dataclass(frozen=True)
class Reference:
    """The virtual leader's state at time ``t``: position, velocity v_ref and acceleration a_ref, which
    stays constant until the next update. :meth:`at` extrapolates within that interval."""

    t: float
    p: np.ndarray
    v: np.ndarray
    a: np.ndarray

    def at(self, tau: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(p, v, a) at time ``tau`` ≥ t [m, m/s, m/s²]."""
        dt = tau - self.t
        return self.p + self.v * dt + 0.5 * self.a * dt * dt, self.v + self.a * dt, self.a


@dataclass(frozen=True)
class LeaderReport:
    """What a leader tells the planner each sensor sample: where it is, what its beams read (metres, or
    ``None`` for nothing in range) and the size of its formation error ‖ξ_i‖ (eq. 3) [m]."""

    name: str
    position: np.ndarray
    ranges: dict[str, float | None]
    formation_error: float


@dataclass
class ConstantVelocity:
    """p_{N+1}(t) = p0 + v_ref t, v̇_{N+1} = 0: the reference of the simulation study (Sec. IV)."""

    reference: Reference
    scale: np.ndarray = field(default_factory=lambda: np.ones(3))
    scale_rate: np.ndarray = field(default_factory=lambda: np.zeros(3))
    mode: str = "constant"

    @classmethod
    def from_scenario(cls, vl: VirtualLeader) -> ConstantVelocity:
        p, v = np.array(vl.position, float), np.array(vl.velocity, float)
        return cls(Reference(0.0, p, v, np.zeros(3)))

    def step(self, t: float, dt: float, reports: list[LeaderReport] | None) -> None:
        """Nothing to plan: the reference is exact for all t."""
