"""``metrics.json``: what a run achieved, as a contract that scripts and later tools read.

Top level: ``scenario``, ``law``, ``T``, ``dt``, ``duration``, ``max_formation_error_0``,
``max_formation_error_T``, ``max_containment_error_0``, ``max_containment_error_T`` (max over leaders /
followers of ‖ξ_i‖ at t = 0 and t = T, eqs. 3–4), ``followers_inside_hull_T``, ``min_agent_separation``, and
``agents`` (per agent ``id``, ``name``, ``role``, ``xi_0``, ``zeta_0``, ``xi_T``, ``zeta_T``, and for
followers ``hull_distance_T``). Extra fields (never changing the meaning of these): ``acceleration_feedback``,
``relative_error_T`` (max ‖ξ(T)‖ over all agents / max ‖ξ(0)‖), ``settling_time_2pct`` (the time after
which max ‖ξ‖ stays within 2 % of its initial value, ``null`` if it never does), ``peak_command``
(max ‖u_i‖ [m/s²]), ``reached_T`` and ``interrupted``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from fcswarm.geometry import hull_distance, min_pairwise_distance
from fcswarm.scenario import Scenario
from fcswarm.trajectory import Trajectory

INSIDE_TOLERANCE = 1e-6
"""A follower this close to the leaders' hull [m] counts as inside (numerical round-off)."""


def settling_time(t: np.ndarray, error: np.ndarray, band: float) -> float | None:
    """The first time after which ``error`` (K,) stays ≤ ``band`` to the end; ``None`` if it never does."""
    outside = np.flatnonzero(error > band)
    if len(outside) == 0:
        return float(t[0])
    last = int(outside[-1])
    return None if last + 1 >= len(t) else float(t[last + 1])


def compute(s: Scenario, tr: Trajectory) -> dict[str, Any]:
    """The metrics of one run (see the module docstring)."""
    c = s.controller
    k0 = 0
    kT = tr.index_at(c.T)
    err = np.linalg.norm(tr.xi, axis=2)  # (K, N)
    leaders, followers = tr.leaders, tr.followers

    def worst(k: int, mask: np.ndarray) -> float | None:
        return float(err[k, mask].max()) if mask.any() else None

    hull_T = tr.p[kT, leaders]
    agents = []
    distances = []
    for i, a in enumerate(s.agents):
        entry: dict[str, Any] = {
            "id": a.id,
            "name": a.name,
            "role": a.role,
            "xi_0": tr.xi[k0, i].tolist(),
            "zeta_0": tr.zeta[k0, i].tolist(),
            "xi_T": tr.xi[kT, i].tolist(),
            "zeta_T": tr.zeta[kT, i].tolist(),
        }
        if a.role == "follower":
            d = hull_distance(hull_T, tr.p[kT, i])
            entry["hull_distance_T"] = d
            distances.append(d)
        agents.append(entry)
    worst_all = err.max(axis=1)
    e0 = float(worst_all[0])
    return {
        "scenario": s.name,
        "law": c.law,
        "acceleration_feedback": c.acceleration_feedback,
        "T": c.T,
        "dt": s.bodies.dt,
        "duration": float(tr.t[-1]),
        "max_formation_error_0": worst(k0, leaders),
        "max_formation_error_T": worst(kT, leaders),
        "max_containment_error_0": worst(k0, followers),
        "max_containment_error_T": worst(kT, followers),
        "followers_inside_hull_T": all(d <= INSIDE_TOLERANCE for d in distances),
        "min_agent_separation": min_pairwise_distance(tr.p),
        "relative_error_T": float(worst_all[kT] / e0) if e0 > 0 else 0.0,
        "settling_time_2pct": settling_time(tr.t, worst_all, 0.02 * e0),
        "peak_command": float(np.linalg.norm(tr.u, axis=2).max()),
        "reached_T": bool(tr.t[-1] >= c.T - 1e-9),
        "interrupted": tr.interrupted,
        "agents": agents,
    }
