"""The planner's memory of obstacles: points the leaders' beams hit, binned into cells, forgotten after a
while. It holds nothing but what some leader saw."""

from __future__ import annotations

import numpy as np


class ObstacleMap:
    """Obstacle points in world coordinates, one per ``cell`` [m] cube, each kept ``expiry`` [s] after it
    was last seen."""

    def __init__(self, cell: float, expiry: float) -> None:
        self.cell = cell
        self.expiry = expiry
        self._points: dict[tuple[int, int, int], tuple[np.ndarray, float]] = {}

    def add(self, points: np.ndarray, t: float) -> None:
        """Record detections ``points`` (n, 3) seen at time ``t``."""
        for p in np.asarray(points, float).reshape(-1, 3):
            key = tuple(int(k) for k in np.floor(p / self.cell))
            self._points[key] = (p.copy(), t)  # type: ignore[index]

    def points(self, t: float) -> np.ndarray:
        """The points still remembered at time ``t`` (m, 3); expired ones are dropped."""
        stale = [k for k, (_, seen) in self._points.items() if t - seen > self.expiry]
        for k in stale:
            del self._points[k]
        if not self._points:
            return np.zeros((0, 3))
        return np.array([p for p, _ in self._points.values()])

    def __len__(self) -> int:
        return len(self._points)
