"""Simulated bodies: eq. (1), ṗ = v, v̇ = a, with the inner loop as a first-order lag ȧ = (u − a)/τ.

With τ = 0 the body is the paper's double integrator (a = u). Commands are held over a tick (zero-order
hold), and the step below is the exact solution over the tick, so no integration error enters the
sampled loop however large the gains.
"""

from __future__ import annotations

import math

import numpy as np


def hold_step(
    p: np.ndarray, v: np.ndarray, a: np.ndarray, u: np.ndarray, dt: float, lag: float = 0.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Advance (p, v, a) by ``dt`` under a command ``u`` held constant, exactly.

    ``lag`` is τ [s] of ȧ = (u − a)/τ; 0 means a = u at once. Arrays are (…, 3).
    """
    if lag <= 0.0:
        return p + v * dt + 0.5 * u * dt * dt, v + u * dt, np.array(u, float, copy=True)
    e = math.exp(-dt / lag)
    gap = a - u
    a_next = u + gap * e
    v_next = v + u * dt + gap * lag * (1.0 - e)
    p_next = p + v * dt + 0.5 * u * dt * dt + gap * lag * (dt - lag * (1.0 - e))
    return p_next, v_next, a_next


def cap_speed(v: np.ndarray, v_max: float) -> np.ndarray:
    """Scale each row of v down to ‖v_i‖ ≤ v_max (the vehicle's own velocity limit)."""
    if not math.isfinite(v_max):
        return v
    speed = np.linalg.norm(v, axis=-1, keepdims=True)
    capped: np.ndarray = v * np.minimum(1.0, v_max / np.maximum(speed, 1e-300))
    return capped
