"""The virtual leader's reference motion: ṗ_{N+1} = v_ref (Sec. III-D), as a pure function of time."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fcswarm.scenario import VirtualLeader


@dataclass(frozen=True)
class ConstantVelocity:
    """p_{N+1}(t) = p0 + v_ref t, v̇_{N+1} = 0: the reference of the simulation study (Sec. IV)."""

    position: np.ndarray
    velocity: np.ndarray

    @classmethod
    def from_scenario(cls, vl: VirtualLeader) -> ConstantVelocity:
        return cls(np.array(vl.position, float), np.array(vl.velocity, float))

    def state(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(p, v, a) of the virtual leader at time t [m, m/s, m/s²]."""
        return self.position + self.velocity * t, self.velocity.copy(), np.zeros(3)
