"""The planner's vector fields, eqs. (30)–(38): pure functions of the virtual leader's position.

``p`` is p_{N+1} [m], ``goal`` is p_g, ``points`` (n, 3) are obstacle points p_o the leaders reported.
Velocities are in m/s (the planner sets v_ref = −∇U, eqs. 32, 35, 38).
"""

from __future__ import annotations

import math

import numpy as np

R_CLOCKWISE = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
"""R of eq. (37) for ρ < 0."""
R_COUNTERCLOCKWISE = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
"""R of eq. (37) for ρ ≥ 0."""


def attractive_potential(p: np.ndarray, goal: np.ndarray, k_a: float, d_goal: float) -> float:
    """U_a of eq. (30): quadratic within d_goal of the goal, conic beyond."""
    d = float(np.linalg.norm(p - goal))
    if d <= d_goal:
        return 0.5 * k_a * d * d
    return d_goal * k_a * d - 0.5 * k_a * d_goal**2


def attractive_gradient(p: np.ndarray, goal: np.ndarray, k_a: float, d_goal: float) -> np.ndarray:
    """∇U_a of eq. (31); −∇U_a has speed k_a·d far away and k_a·d_goal (the cruise) beyond d_goal."""
    diff: np.ndarray = np.asarray(p, float) - goal
    d = float(np.linalg.norm(diff))
    scale = k_a if d <= d_goal else d_goal * k_a / d
    gradient: np.ndarray = scale * diff
    return gradient


def repulsive_potential(p: np.ndarray, points: np.ndarray, k_b: float, Q: float) -> float:
    """Σ over obstacle points of U_b, eq. (33): (k_b/2)(1/D − 1/Q*)² for D ≤ Q*, else 0."""
    D = np.linalg.norm(np.asarray(points, float).reshape(-1, 3) - p, axis=1)
    near = (D <= Q) & (D > 0)
    return float(0.5 * k_b * ((1.0 / D[near] - 1.0 / Q) ** 2).sum())


def repulsive_gradients(p: np.ndarray, points: np.ndarray, k_b: float, Q: float) -> np.ndarray:
    """∇U_b of eq. (34) for each obstacle point (n, 3): f k_b ∇D / D², f = 1/Q* − 1/D, ∇D = (p − p_o)/D;
    zero beyond Q*. f < 0 inside Q*, so ∇U_b points at the obstacle and −∇U_b pushes away
    (docs/theory.md §4.1)."""
    diff = np.asarray(p, float) - np.asarray(points, float).reshape(-1, 3)
    D = np.linalg.norm(diff, axis=1, keepdims=True)
    near = (D <= Q) & (D > 1e-9)
    safe = np.where(near, D, 1.0)
    grads: np.ndarray = np.where(near, (1.0 / Q - 1.0 / safe) * k_b * (diff / safe) / safe**2, 0.0)
    return grads


def repulsive_gradient(p: np.ndarray, points: np.ndarray, k_b: float, Q: float) -> np.ndarray:
    """Σ over obstacle points of ∇U_b, eq. (34) (see :func:`repulsive_gradients`)."""
    total: np.ndarray = repulsive_gradients(p, points, k_b, Q).sum(axis=0)
    return total


def signed_angle_xy(a: np.ndarray, b: np.ndarray) -> float:
    """ρ: the signed angle in the xy-plane from direction ``a`` to direction ``b``, counter-clockwise
    positive, in (−π, π]. fcswarm's reading of the ρ of eq. (37), which the paper leaves undefined."""
    return math.atan2(a[0] * b[1] - a[1] * b[0], a[0] * b[0] + a[1] * b[1])


def rotation(rho: float) -> np.ndarray:
    """R of eq. (37): clockwise for ρ < 0, counter-clockwise for ρ ≥ 0 (a ±90° turn about z)."""
    return R_CLOCKWISE if rho < 0 else R_COUNTERCLOCKWISE
