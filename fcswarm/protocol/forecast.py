"""Eq. (1) over one tick, exactly: the step every simulated body takes, and the forecast an agent shares.

A body holds its command over a tick (zero-order hold) and its inner loop is a first-order lag
ȧ = (u − a)/τ (τ = 0: the paper's double integrator, a = u). :func:`hold_step` is the exact solution
over the tick, so the simulated bodies step with it (:class:`simworld.bodies.Bodies`) and no
integration error enters the sampled loop however large the gains.

In lockstep an agent shares, with its command of tick k, its state for tick k + 1 as this step
forecasts it from its body's sample of tick k and the command as the body applies it (float32 on the
wire): the pipelined tick of docs/theory.md §9. On simulated bodies that is the next sample itself, up to
the estimator's fresh error.
"""

from __future__ import annotations

import math

import numpy as np

from fcswarm.protocol.wire import quantise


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


def forecast(
    p: np.ndarray, v: np.ndarray, a: np.ndarray, u: np.ndarray, dt: float, lag: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The state one tick after the sample (p, v, a) under the command ``u`` as a body receives it
    (float32, :func:`fcswarm.protocol.wire.quantise`), as an agent shares it for the next tick."""
    return hold_step(p, v, a, quantise(u), dt, lag)
