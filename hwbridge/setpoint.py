"""An agent's acceleration command u_i as a full-state setpoint. Pure numpy.

The position and velocity references are the double integrator of eq. (1) driven by u_i, started from the
measured state at hand-over: p_ref ← p_ref + v_ref dt + u dt²/2, v_ref ← v_ref + u dt. The setpoint
carries (p_ref, v_ref, u_i) so that the on-board controller (Mellinger or Lee) applies u_i as acceleration
feed-forward and corrects model mismatch with its own PD on the references. ``max_lead`` keeps p_ref
within a leash of the measured position, so a vehicle that cannot follow (saturation, a wall) does not
wind the reference up.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

INT16_LIMIT = 32.767
"""cflib packs positions, velocities, accelerations and rates as int16 thousandths (mm, mm/s, ...)."""
IDENTITY = (0.0, 0.0, 0.0, 1.0)
"""Yaw 0: the quaternion [qx, qy, qz, qw] of the full-state setpoint."""


@dataclass
class Track:
    """The setpoint's position and velocity references (p_ref, v_ref) of one vehicle: the double
    integrator the agent's u_i drives, on a leash to the measured position."""

    p: np.ndarray
    v: np.ndarray

    @classmethod
    def start(cls, p: np.ndarray, v: np.ndarray) -> Track:
        return cls(np.array(p, float), np.array(v, float))

    def advance(
        self, u: np.ndarray, dt: float, measured: np.ndarray, max_lead: float, max_speed: float = np.inf
    ) -> None:
        """One exact step of the double integrator under u held over dt, then the leash (and
        ‖v_ref‖ ≤ max_speed)."""
        u = np.asarray(u, float)
        self.p = self.p + self.v * dt + 0.5 * u * dt * dt
        self.v = self.v + u * dt
        speed = float(np.linalg.norm(self.v))
        if speed > max_speed:
            self.v = self.v * (max_speed / speed)
        lead = self.p - measured
        norm = float(np.linalg.norm(lead))
        if norm > max_lead:
            self.p = measured + lead * (max_lead / norm)


def clamp16(x: np.ndarray) -> list[float]:
    """Components inside what cflib's int16 packing can carry (else ``struct.error``)."""
    return [float(c) for c in np.clip(np.asarray(x, float), -INT16_LIMIT, INT16_LIMIT)]


def full_state(ref: Track, u: np.ndarray) -> tuple[list[float], list[float], list[float], tuple[float, ...]]:
    """The arguments (pos, vel, acc, orientation) of cflib's ``send_full_state_setpoint``; rates are 0."""
    return clamp16(ref.p), clamp16(ref.v), clamp16(u), IDENTITY
