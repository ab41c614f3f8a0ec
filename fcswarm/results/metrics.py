"""``metrics.json``: what a run achieved, as a contract that scripts and later tools read.

Top level: ``scenario``, ``law``, ``T``, ``dt``, ``duration``, ``max_formation_error_0``,
``max_formation_error_T``, ``max_containment_error_0``, ``max_containment_error_T`` (max over leaders /
followers of ‖ξ_i‖ at t = 0 and t = T, eqs. 3–4), ``followers_inside_hull_T``, ``min_agent_separation``, and
``agents`` (per agent ``id``, ``name``, ``role``, ``xi_0``, ``zeta_0``, ``xi_T``, ``zeta_T``, and for
followers ``hull_distance_T``). Extra fields (never changing the meaning of these): ``acceleration_feedback``,
``relative_error_T`` (max ‖ξ(T)‖ over all agents / max ‖ξ(0)‖), ``settling_time_2pct`` (the time after
which max ‖ξ‖ stays within 2 % of its initial value, ``null`` if it never does), ``peak_command``
(max ‖u_i‖ [m/s²]), ``reached_T`` and ``interrupted``.

Mission fields (the planner's scenarios; ``null`` where a scenario has no goal or no obstacles):
``goal_reached`` (every agent within ``goal.radius`` of the goal at the end), ``time_to_goal`` (the time
after which they all stay there), ``collisions`` (contacts starting: agent–obstacle closer than the body
radius, agent–agent closer than two), ``agent_obstacle_contacts``, ``agent_agent_contacts``,
``min_obstacle_clearance`` (smallest distance from an agent's centre to a box [m]),
``fraction_followers_inside_hull_after_T`` (sampled at 5 Hz; inside means within one body radius of
the leaders' hull), ``min_scale`` (per axis, eq. 39) and ``modes`` (the planner's timeline).

Followers count as inside the hull within one body radius (``bodies.radius``): a planar formation's hull
is flat, and a follower a few millimetres off its plane is still guarded.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from fcswarm.config.scenario import Scenario
from fcswarm.errors import FcswarmError
from fcswarm.graph.geometry import box_distances, contact_events, hull_distance, min_pairwise_distance
from fcswarm.results.trajectory import Trajectory


def settling_time(t: np.ndarray, error: np.ndarray, band: float) -> float | None:
    """The first time after which ``error`` (K,) stays ≤ ``band`` to the end; ``None`` if it never does."""
    outside = np.flatnonzero(error > band)
    if len(outside) == 0:
        return float(t[0])
    last = int(outside[-1])
    return None if last + 1 >= len(t) else float(t[last + 1])


def compute(s: Scenario, tr: Trajectory) -> dict[str, Any]:
    """The metrics of one run (see the module docstring)."""
    if len(tr.t) == 0:
        raise FcswarmError("no tick was recorded, so there is nothing to measure")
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
        "followers_inside_hull_T": all(d <= s.bodies.radius + 1e-9 for d in distances),
        "min_agent_separation": min_pairwise_distance(tr.p),
        "relative_error_T": float(worst_all[kT] / e0) if e0 > 0 else 0.0,
        "settling_time_2pct": settling_time(tr.t, worst_all, 0.02 * e0),
        "peak_command": float(np.linalg.norm(tr.u, axis=2).max()),
        "reached_T": bool(tr.t[-1] >= c.T - 1e-9),
        "interrupted": tr.interrupted,
        **mission(s, tr),
        "agents": agents,
    }


def mission(s: Scenario, tr: Trajectory) -> dict[str, Any]:
    """The mission fields of metrics.json (see the module docstring)."""
    out: dict[str, Any] = {"goal_reached": None, "time_to_goal": None}
    if s.goal is not None:
        to_goal = np.linalg.norm(tr.p - np.array(s.goal.position), axis=2).max(axis=1)
        out["goal_reached"] = bool(to_goal[-1] <= s.goal.radius)
        out["time_to_goal"] = settling_time(tr.t, to_goal, s.goal.radius) if out["goal_reached"] else None
    obstacle_contacts, agent_contacts, clearance = contacts(s, tr.p)
    out["min_obstacle_clearance"] = clearance
    out["agent_obstacle_contacts"] = obstacle_contacts
    out["agent_agent_contacts"] = agent_contacts
    out["collisions"] = obstacle_contacts + agent_contacts
    out["fraction_followers_inside_hull_after_T"] = _hull_fraction(s, tr)
    out["min_scale"] = tr.scale.min(axis=0).tolist()
    out["modes"] = tr.events
    return out


def contacts(s: Scenario, p: np.ndarray) -> tuple[int, int, float | None]:
    """Contacts starting in positions p (K, N, 3): (agent-obstacle, agent-agent, min obstacle clearance
    or ``None`` without obstacles)."""
    r = s.bodies.radius
    obstacle_contacts, clearance = 0, None
    if s.obstacles:
        lo = np.array([o.min for o in s.obstacles])
        hi = np.array([o.max for o in s.obstacles])
        distances = box_distances(p, lo, hi)  # (K, N, B)
        obstacle_contacts = contact_events(distances < r)
        clearance = float(distances.min())
    i, j = np.triu_indices(p.shape[1], 1)
    agent_contacts = contact_events(np.linalg.norm(p[:, i] - p[:, j], axis=-1) < 2 * r)
    return obstacle_contacts, agent_contacts, clearance


def _hull_fraction(s: Scenario, tr: Trajectory) -> float | None:
    """Fraction of the samples after T (at 5 Hz) at which every follower is within a body radius of the
    leaders' hull."""
    if not tr.followers.any():
        return None
    step = max(1, round(0.2 / s.bodies.dt))
    after = np.flatnonzero(tr.t >= s.controller.T - 1e-9)[::step]
    if len(after) == 0:
        return None
    inside = [
        all(
            hull_distance(tr.p[k, tr.leaders], tr.p[k, f]) <= s.bodies.radius
            for f in np.flatnonzero(tr.followers)
        )
        for k in after
    ]
    return float(np.mean(inside))
