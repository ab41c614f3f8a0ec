"""Generated scenarios that scale: leaders on a sphere, followers inside it (for benchmarks and tests)."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from fcswarm.config.scenario import (
    Agent,
    Bodies,
    Checks,
    Controller,
    Edge,
    Run,
    Scenario,
    VirtualLeader,
    validate,
)


def _vec(x: np.ndarray) -> tuple[float, float, float]:
    return float(x[0]), float(x[1]), float(x[2])


def fibonacci_sphere(n: int, radius: float) -> np.ndarray:
    """``n`` nearly uniform points on a sphere of ``radius`` (n, 3)."""
    k = np.arange(n) + 0.5
    polar = np.arccos(1 - 2 * k / n)
    azimuth = np.pi * (1 + 5**0.5) * k
    points: np.ndarray = radius * np.column_stack(
        [np.cos(azimuth) * np.sin(polar), np.sin(azimuth) * np.sin(polar), np.cos(polar)]
    )
    return points


def sphere_swarm(
    n_agents: int,
    neighbours: int = 4,
    leader_fraction: float = 0.5,
    spacing: float = 0.5,
    seed: int = 0,
    controller: Controller | None = None,
    duration: float = 2.0,
    dt: float = 0.01,
) -> Scenario:
    """A swarm of ``n_agents``: leaders on a sphere (formation offsets, about ``spacing`` m apart), followers
    scattered inside. Each leader shares state both ways with its ``neighbours`` nearest leaders; every
    64th leader hears V; each follower hears its ``neighbours`` nearest leaders and its nearest follower.
    Start positions are the targets plus uniform noise of ±1 m. Satisfies Assumption 1 for neighbours ≥ 3.
    """
    rng = np.random.default_rng(seed)
    n_lead = max(1, round(n_agents * leader_fraction))
    n_foll = n_agents - n_lead
    radius = spacing * np.sqrt(n_lead / (4 * np.pi)) * 1.8 + spacing
    offsets = fibonacci_sphere(n_lead, radius)
    inside = rng.normal(size=(n_foll, 3))
    inside *= (radius * 0.8 * rng.uniform(0, 1, (n_foll, 1)) ** (1 / 3)) / np.linalg.norm(
        inside, axis=1, keepdims=True
    )
    agents = [
        Agent(
            name=f"L{k + 1}",
            id=k + 1,
            role="leader",
            offset=_vec(offsets[k]),
            position=_vec(offsets[k] + rng.uniform(-1, 1, 3)),
        )
        for k in range(n_lead)
    ]
    agents += [
        Agent(
            name=f"F{k + 1}",
            id=n_lead + k + 1,
            role="follower",
            position=_vec(inside[k] + rng.uniform(-1, 1, 3)),
        )
        for k in range(n_foll)
    ]
    edges: list[Edge] = [Edge("V", f"L{k + 1}") for k in range(0, n_lead, 64)]
    tree = cKDTree(offsets)
    pairs: set[tuple[int, int]] = set()
    _, near = tree.query(offsets, k=min(neighbours + 1, n_lead))
    for i, row in enumerate(np.atleast_2d(near)):
        for j in row[1:]:
            pairs.add((min(i, int(j)), max(i, int(j))))
    edges += [Edge(f"L{i + 1}", f"L{j + 1}", mutual=True) for i, j in sorted(pairs)]
    if n_foll:
        _, near_l = tree.query(inside, k=min(neighbours, n_lead))
        for f, row in enumerate(np.atleast_2d(near_l).reshape(n_foll, -1)):
            edges += [Edge(f"L{int(j) + 1}", f"F{f + 1}") for j in row]
        if n_foll > 1:
            _, near_f = cKDTree(inside).query(inside, k=2)
            edges += [Edge(f"F{int(row[1]) + 1}", f"F{f + 1}") for f, row in enumerate(near_f)]
    s = Scenario(
        schema=1,
        name=f"sphere-{n_agents}",
        description=f"generated: {n_lead} leaders on a sphere, {n_foll} followers inside",
        run=Run(duration),
        agents=tuple(agents),
        edges=tuple(edges),
        controller=controller or Controller(),
        virtual_leader=VirtualLeader((0.0, 0.0, 0.0), (0.2, 0.0, 0.0)),
        bodies=Bodies(dt=dt),
        checks=Checks(min_target_spacing=0.0),  # benchmark swarms: followers may share a target
    )
    validate(s)
    return s
