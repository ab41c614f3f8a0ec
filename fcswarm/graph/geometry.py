"""Convex-hull geometry for the containment claims (Definition 2)."""

from __future__ import annotations

import numpy as np


def hull_distance(vertices: np.ndarray, q: np.ndarray) -> float:
    """Euclidean distance from point ``q`` (3,) to the convex hull of ``vertices`` (n, 3); 0 inside.

    Solves min_w ‖Vᵀw − q‖ subject to w ≥ 0, Σw = 1 (a small QP), so flat or degenerate hulls (a planar
    diamond of leaders) work as well as solid ones.
    """
    V = np.asarray(vertices, float)
    q = np.asarray(q, float)
    n = len(V)
    if n == 1:
        return float(np.linalg.norm(q - V[0]))
    scale = max(float(np.abs(V - q).max()), 1e-12)
    Vs, qs = (V - q) / scale, np.zeros(3)

    def f(w: np.ndarray) -> tuple[float, np.ndarray]:
        r = Vs.T @ w - qs
        return float(r @ r), 2.0 * Vs @ r

    from scipy.optimize import minimize  # here, not at import: role processes never load scipy

    res = minimize(
        f,
        np.full(n, 1.0 / n),
        jac=True,
        method="SLSQP",
        bounds=[(0.0, 1.0)] * n,
        constraints=[{"type": "eq", "fun": lambda w: w.sum() - 1.0, "jac": lambda w: np.ones(n)}],
        options={"ftol": 1e-16, "maxiter": 500},
    )
    w = np.clip(res.x, 0.0, None)
    w /= w.sum()
    return float(np.linalg.norm(Vs.T @ w) * scale)


def min_pairwise_distance(points: np.ndarray) -> float:
    """The smallest distance between any two of ``points`` (…, n, 3), over all leading axes."""
    P = np.asarray(points, float)
    n = P.shape[-2]
    if n < 2:
        return float("inf")
    i, j = np.triu_indices(n, 1)
    return float(np.linalg.norm(P[..., i, :] - P[..., j, :], axis=-1).min())


def box_distances(points: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Euclidean distance from each point (…, 3) to each axis-aligned box [lo_b, hi_b] (B, 3): (…, B);
    0 inside a box."""
    p = np.asarray(points, float)[..., None, :]
    gap = np.maximum(np.asarray(lo) - p, 0.0) + np.maximum(p - np.asarray(hi), 0.0)
    return np.asarray(np.linalg.norm(gap, axis=-1))


def contact_events(touching: np.ndarray) -> int:
    """How many times any column of ``touching`` (K, M) turns from False to True (a contact starting),
    counting a contact already present at the first sample."""
    t = np.asarray(touching, bool).reshape(len(touching), -1)
    if t.size == 0:
        return 0
    starts = t[0].sum() + (t[1:] & ~t[:-1]).sum()
    return int(starts)
