"""The obstacle world: axis-aligned boxes, distances to them, ray casts and collisions. Pure numpy.

Only simworld (the "physics") knows these boxes. The planner never sees them: it learns obstacles only
from the points the leaders' range beams report (:mod:`simworld.sensors`, :mod:`planner.obstacle_map`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fcswarm.config.scenario import Obstacle
from fcswarm.graph.geometry import box_distances


@dataclass(frozen=True, eq=False)
class World:
    """Boxes stacked as ``lo`` and ``hi`` (B, 3) arrays."""

    names: tuple[str, ...]
    lo: np.ndarray
    hi: np.ndarray

    @classmethod
    def from_obstacles(cls, obstacles: tuple[Obstacle, ...]) -> World:
        lo = np.array([o.min for o in obstacles], float).reshape(-1, 3)
        hi = np.array([o.max for o in obstacles], float).reshape(-1, 3)
        return cls(tuple(o.name for o in obstacles), lo, hi)

    @property
    def empty(self) -> bool:
        return len(self.names) == 0

    def distances(self, points: np.ndarray) -> np.ndarray:
        """Euclidean distance from each point (…, 3) to each box, (…, B); 0 inside a box."""
        return box_distances(points, self.lo, self.hi)

    def clearance(self, points: np.ndarray) -> np.ndarray:
        """Distance from each point (…, 3) to the nearest box (…); +inf in an empty world."""
        if self.empty:
            return np.full(np.shape(points)[:-1], np.inf)
        return np.asarray(self.distances(points).min(axis=-1))

    def cast(self, origins: np.ndarray, directions: np.ndarray, max_range: float) -> np.ndarray:
        """Range along each ray to the first box face (slab method), inf when nothing is within
        ``max_range``. ``origins`` and unit ``directions`` are (R, 3); returns (R,)."""
        o = np.asarray(origins, float)[:, None, :]
        d = np.asarray(directions, float)[:, None, :]
        out = np.full(len(origins), np.inf)
        if self.empty:
            return out
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / d
            t1 = (self.lo - o) * inv
            t2 = (self.hi - o) * inv
        # a ray parallel to a slab: inside it → (−inf, inf), outside → empty
        parallel = d == 0
        inside = (o >= self.lo) & (o <= self.hi)
        t_lo = np.where(parallel, np.where(inside, -np.inf, np.inf), np.minimum(t1, t2))
        t_hi = np.where(parallel, np.where(inside, np.inf, -np.inf), np.maximum(t1, t2))
        enter = t_lo.max(axis=-1)
        leave = t_hi.min(axis=-1)
        hit = (leave >= np.maximum(enter, 0.0)) & (enter <= max_range)
        ranges = np.where(hit, np.maximum(enter, 0.0), np.inf)
        out = ranges.min(axis=-1)
        out[out > max_range] = np.inf
        return np.asarray(out)
