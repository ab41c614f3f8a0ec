"""The one-dimensional closed loop every agent obeys: ξ̈ = −k1(t) ξ − k2(t) ξ̇ (eqs. 18, 24).

With exact acceleration feed-forward each ξ_i of the swarm follows this scalar ODE, whatever the graph
(``docs/theory.md`` §3.4), so the swarm's fixed-time claims reduce to it. This module integrates it
to high accuracy (stiff Radau, pieces that shrink toward the window's end T) as the reference that tests
and the Fig. 4 comparison hold the swarm simulations against.
"""

from __future__ import annotations

import itertools

import numpy as np
from scipy.integrate import solve_ivp

from agent.gains import GainSchedule


def breakpoints(schedule: GainSchedule, t_end: float) -> list[float]:
    """Integration pieces: geometric toward T (T − T·10^-k), then T itself, then t_end."""
    points = [0.0]
    if schedule.fixed_time and t_end > schedule.T:
        T = schedule.T
        points += [T * (1 - 10.0**-k) for k in (0.5, 1, 1.5, 2, 2.5, 3, 3.5, 4, 5, 6, 7, 8)]
        points.append(T)
    points.append(t_end)
    return sorted(set(p for p in points if 0 <= p <= t_end))


def response(
    schedule: GainSchedule,
    t_eval: np.ndarray,
    xi0: float = 1.0,
    zeta0: float = 0.0,
    rtol: float = 1e-10,
    atol: float = 1e-13,
) -> tuple[np.ndarray, np.ndarray]:
    """ξ(t) and ξ̇(t) at the sorted times ``t_eval`` (from t = 0) of the scalar loop under ``schedule``.

    Where the solution blows up beyond what the integrator can follow (the ``paper-printed`` law), the
    remaining samples are NaN.
    """
    t_eval = np.asarray(t_eval, float)
    t_end = float(t_eval[-1])
    xi = np.empty_like(t_eval)
    zeta = np.empty_like(t_eval)
    state = np.array([xi0, zeta0], float)
    pieces = breakpoints(schedule, t_end)

    def rhs(t: float, y: np.ndarray) -> np.ndarray:
        k1, k2 = schedule.gains(t)
        return np.array([y[1], -k1 * y[0] - k2 * y[1]])

    def jac(t: float, y: np.ndarray) -> np.ndarray:
        k1, k2 = schedule.gains(t)
        return np.array([[0.0, 1.0], [-k1, -k2]])

    at_start = t_eval == 0.0
    xi[at_start], zeta[at_start] = xi0, zeta0
    for a, b in itertools.pairwise(pieces):
        inside = (t_eval > a) & (t_eval < b)
        sol = solve_ivp(
            rhs,
            (a, b),
            state,
            method="Radau",
            jac=jac,
            t_eval=np.append(t_eval[inside], b),
            rtol=rtol,
            atol=atol,
            max_step=(b - a) / 200,
        )
        if not sol.success:  # the solution blew up (``paper-printed`` diverges): NaN from here on
            later = t_eval > a
            xi[later], zeta[later] = np.nan, np.nan
            break
        if inside.any():
            xi[inside], zeta[inside] = sol.y[0][:-1], sol.y[1][:-1]
        state = sol.y[:, -1]
        at_end = t_eval == b
        xi[at_end], zeta[at_end] = state
    return xi, zeta


def transition(schedule: GainSchedule, t: float) -> np.ndarray:
    """Φ(t, 0), the 2×2 state-transition matrix of (ξ, ξ̇): columns are the responses to (1, 0) and (0, 1)."""
    cols = [response(schedule, np.array([0.0, t]), *start) for start in ((1.0, 0.0), (0.0, 1.0))]
    return np.array([[c[0][-1] for c in cols], [c[1][-1] for c in cols]])
