"""The planner's memory of obstacles: points the leaders' beams hit, binned into cells, forgotten after a
while. It holds nothing but what some leader saw."""

from __future__ import annotations

import numpy as np


class ObstacleMap:
    """Obstacle points in world coordinates, one per ``cell`` [m] cube, each kept ``expiry`` [s] after it
    was last seen, with whether a level (horizontal) beam saw it."""

    def __init__(self, cell: float, expiry: float) -> None:
        self.cell = cell
        self.expiry = expiry
        self._points: dict[tuple[int, int, int], tuple[np.ndarray, float, bool]] = {}

    def add(self, points: np.ndarray, t: float, level: np.ndarray | None = None) -> None:
        """Record detections ``points`` (n, 3) seen at time ``t``; ``level`` (n,): seen by a level beam
        (front, back, left, right; default all)."""
        points = np.asarray(points, float).reshape(-1, 3)
        flags = np.ones(len(points), bool) if level is None else np.asarray(level, bool)
        for p, flat in zip(points, flags, strict=True):
            key = tuple(int(k) for k in np.floor(p / self.cell))
            self._points[key] = (p.copy(), t, bool(flat))  # type: ignore[index]

    def points(self, t: float, around: np.ndarray | None = None) -> np.ndarray:
        """The points still remembered at time ``t`` (m, 3); expired ones are dropped. Seen ``around`` a
        position, a level beam's point is put at that position's height: a level beam measures how far
        an obstacle is, not how tall it is, so its point pushes only sideways. At the leader's height it
        would also push up or down whenever a leader flies above or below the virtual leader, and the
        team following that push stays off V's height, so the push grows (:mod:`planner.planner`)."""
        stale = [k for k, (_, seen, _) in self._points.items() if t - seen > self.expiry]
        for k in stale:
            del self._points[k]
        if not self._points:
            return np.zeros((0, 3))
        out = np.array([p for p, _, _ in self._points.values()])
        if around is not None:
            level = np.array([flat for _, _, flat in self._points.values()])
            out[level, 2] = float(around[2])
        return out

    def __len__(self) -> int:
        return len(self._points)
