"""The route layer above Algorithms 1 and 2: where V should head next, planned over what the leaders'
level beams have shown (docs/planner.md §7).

An evidence grid in the horizontal plane at V's height holds, per cell, how often a beam ended there (an
obstacle) against how often a beam passed through it (free space). Cells no beam has touched are unknown
and are planned through as if free: a route into the unknown is how the team explores, and each beam that
ends on it teaches the map where the walls are. Cells nearer an obstacle than the shrunk formation's
half-width are impassable; cells nearer than the full formation's cost more, so a route keeps to the middle
of a passage and meets a doorway square on. A Dijkstra search from the goal gives every cell its cost to
go; V aims at the farthest point of its route, within ``route_lookahead``, that it can see in a straight
line. When no passable cell connects V to the goal, there is no route.

Pure numpy, and scipy for the search (imported there): no I/O, no clock of its own.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

HIT = 1.0
"""Evidence a beam ending in a cell adds for "obstacle"."""
MISS = 0.25
"""Evidence a beam passing through a cell adds for "free"; a hit outweighs four passes, so a wall seen by a
noisy leader stays a wall when a beam flown along it grazes its face."""
CLAMP = (-4.0, 4.0)
"""Evidence is clamped, so a cell can change its mind after a few contrary readings."""
NEAR_COST = 4.0
"""Extra cost per metre of a cell at the impassable edge, falling linearly to 0 at the full formation's
clearance."""
AIM_PERIOD = 0.1
"""Seconds between two workings-out of V's aim (V moves about 2 cm in that time at the cruise speed)."""
NEIGHBOURS = ((0, 1), (1, 0), (1, 1), (1, -1))
"""Half of the 8-connected steps; the graph is undirected."""


@dataclass(frozen=True)
class Aim:
    """Where V heads: ``point`` (3,) at V's height, or the goal itself on the last leg (``final``)."""

    point: np.ndarray
    final: bool


class EvidenceGrid:
    """Obstacle evidence over the rectangle ``lo``–``hi`` (xy) [m] in cells of ``cell`` [m]. Positive
    evidence: an obstacle; negative: seen free; zero: unknown."""

    def __init__(self, lo: np.ndarray, hi: np.ndarray, cell: float) -> None:
        self.cell = cell
        self.lo = np.asarray(lo, float)[:2]
        self.shape = tuple(max(1, int(k)) for k in np.ceil((np.asarray(hi, float)[:2] - self.lo) / cell))
        self.evidence = np.zeros(self.shape)

    def index(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Cell indices (i, j) of points ``xy`` (n, 2), and which points fall inside the grid."""
        ij = np.floor((np.asarray(xy, float).reshape(-1, 2) - self.lo) / self.cell).astype(int)
        inside = (ij >= 0).all(axis=1) & (ij[:, 0] < self.shape[0]) & (ij[:, 1] < self.shape[1])
        return ij[:, 0], ij[:, 1], inside

    def centre(self, i: np.ndarray, j: np.ndarray) -> np.ndarray:
        """Cell centres (n, 2) [m]."""
        centres: np.ndarray = self.lo + (np.stack([i, j], axis=-1) + 0.5) * self.cell
        return centres

    def add_beams(
        self, origins: np.ndarray, directions: np.ndarray, lengths: np.ndarray, hit: np.ndarray
    ) -> bool:
        """Beams from ``origins`` (n, 2) along unit ``directions`` (n, 2), ``lengths`` (n,) [m]; ``hit``
        (n,): the beam ended on an obstacle (otherwise it read nothing within its range). Returns whether
        any cell changed between obstacle, unknown and seen free (each can open or shut a passage)."""
        before = np.sign(self.evidence)
        step = 0.5 * self.cell
        n = len(lengths)
        counts = np.maximum(np.ceil((np.asarray(lengths, float) - step) / step), 0).astype(int)
        beam = np.repeat(np.arange(n), counts)
        along = (np.arange(int(counts.sum())) - np.repeat(np.cumsum(counts) - counts, counts)) * step
        fi, fj, inside = self.index(origins[beam] + along[:, None] * directions[beam])
        flat = fi * self.shape[1] + fj
        # each beam counts once per cell it crosses; the cell it ended in is not crossed
        ends = origins + (lengths + 0.25 * self.cell)[:, None] * directions  # just inside the surface
        hi, hj, hin = self.index(ends)
        struck = np.asarray(hit, bool) & hin
        end_flat = np.where(struck, hi * self.shape[1] + hj, -1)
        keep = inside & (flat != end_flat[beam])
        pairs = np.unique(beam[keep] * self.evidence.size + flat[keep])
        np.subtract.at(self.evidence.reshape(-1), pairs % self.evidence.size, MISS)
        np.add.at(self.evidence.reshape(-1), end_flat[struck], HIT)
        np.clip(self.evidence, *CLAMP, out=self.evidence)
        return bool(np.any(before != np.sign(self.evidence)))

    @property
    def occupied(self) -> np.ndarray:
        return self.evidence > 0


class Route:
    """The route layer for one mission: feed it beams with :meth:`observe`, ask :meth:`aim` every tick.

    ``goal`` and ``start`` (3,) [m]: the grid spans their bounding box plus ``margin`` [m] on every side
    (the planner knows nothing beyond). ``passable`` [m]: the least clearance V needs, the shrunk
    formation's half-width plus a body; ``comfortable`` [m]: the full formation's. ``lookahead`` [m],
    ``period`` [s]: how far along the route V aims, and the least time between two searches.
    """

    def __init__(
        self,
        goal: np.ndarray,
        start: np.ndarray,
        *,
        cell: float,
        margin: float,
        passable: float,
        comfortable: float,
        lookahead: float,
        period: float,
    ) -> None:
        self.goal = np.asarray(goal, float)
        start = np.asarray(start, float)
        self.grid = EvidenceGrid(
            np.minimum(goal, start)[:2] - margin, np.maximum(goal, start)[:2] + margin, cell
        )
        self.passable = passable
        self.comfortable = max(comfortable, passable + cell)
        self.lookahead = lookahead
        self.period = period
        self._dirty = True
        self._planned_at = -np.inf
        self._to_go = np.full(self.grid.shape, np.inf)
        self._next = np.full(self.grid.shape, -1)
        self._open = np.ones(self.grid.shape, bool)
        centres = self.grid.centre(*np.indices(self.grid.shape))
        self._near_goal = np.linalg.norm(centres - self.goal[:2], axis=-1) <= self.comfortable
        self._aim: Aim | None = None
        self._aimed_at = -np.inf

    # -- the map -----------------------------------------------------------------------------------------

    def observe(
        self, origins: np.ndarray, directions: np.ndarray, readings: list[float | None], reach: float
    ) -> None:
        """Level beams from ``origins`` (n, 3) along ``directions`` (n, 3); a reading ``None`` saw nothing
        within ``reach`` [m]."""
        if not len(readings):
            return
        hit = np.array([r is not None for r in readings])
        lengths = np.array([reach if r is None else r for r in readings], float)
        d = np.asarray(directions, float)[:, :2]
        self._dirty |= self.grid.add_beams(np.asarray(origins, float)[:, :2], d, lengths, hit)

    # -- the search --------------------------------------------------------------------------------------

    def _search(self) -> None:
        # scipy is imported here: a planner process maps it only when it flies a route (docs/runtime.md §1)
        from scipy import ndimage
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import dijkstra

        g = self.grid
        clearance = ndimage.distance_transform_edt(~g.occupied) * g.cell if g.occupied.any() else None
        if clearance is None:
            clearance = np.full(g.shape, np.inf)
        # a cell no beam has crossed is planned through only as far from every wall as the full formation
        # needs: an unseen gap between a wall's hits is most likely more wall, and the field would hold V
        # off it before its beams could tell
        # (the goal's own neighbourhood excepted: a goal may stand near a wall)
        seen_free = g.evidence < 0
        self._open = (clearance > self.passable) & (
            seen_free | self._near_goal | (clearance > self.comfortable)
        )
        near = np.clip((self.comfortable - clearance) / (self.comfortable - self.passable), 0.0, 1.0)
        cost = 1.0 + NEAR_COST * near
        ids = np.arange(g.evidence.size).reshape(g.shape)
        rows, cols, weights = [], [], []
        n, m = g.shape
        for di, dj in NEIGHBOURS:
            a = (slice(0, n - di), slice(max(0, -dj), m - max(0, dj)))
            b = (slice(di, n), slice(max(0, dj), m - max(0, -dj)))
            both = self._open[a] & self._open[b]
            rows.append(ids[a][both])
            cols.append(ids[b][both])
            weights.append(np.hypot(di, dj) * g.cell * 0.5 * (cost[a][both] + cost[b][both]))
        graph = coo_matrix(
            (np.concatenate(weights), (np.concatenate(rows), np.concatenate(cols))),
            shape=(ids.size, ids.size),
        ).tocsr()
        gi, gj, inside = g.index(self.goal[:2])
        self._to_go = np.full(g.shape, np.inf)
        self._next = np.full(g.shape, -1)
        if inside[0] and self._open[gi[0], gj[0]]:
            to_go, pred = dijkstra(
                graph, directed=False, indices=int(ids[gi[0], gj[0]]), return_predecessors=True
            )
            self._to_go = to_go.reshape(g.shape)
            self._next = pred.reshape(g.shape)
        self._dirty = False

    def _start(self, p: np.ndarray) -> tuple[int, int] | None:
        """V's cell, or the nearest cell with a route within the comfortable clearance of V (V may stand
        nearer a wall than ``passable`` while it passes a choke)."""
        g = self.grid
        i, j, inside = g.index(p[:2])
        if not inside[0]:
            return None
        i0, j0 = int(i[0]), int(j[0])
        if np.isfinite(self._to_go[i0, j0]):
            return i0, j0
        k = int(np.ceil(self.comfortable / g.cell))
        window = (slice(max(0, i0 - k), i0 + k + 1), slice(max(0, j0 - k), j0 + k + 1))
        wi, wj = np.nonzero(np.isfinite(self._to_go[window]))
        if not len(wi):
            return None
        wi, wj = wi + window[0].start, wj + window[1].start
        best = int(np.argmin((wi - i0) ** 2 + (wj - j0) ** 2))
        return int(wi[best]), int(wj[best])

    def _visible(self, a: np.ndarray, b: np.ndarray) -> bool:
        """The segment a–b (xy) crosses only passable cells (beyond V's own cell)."""
        g = self.grid
        length = float(np.linalg.norm(b - a))
        if length <= g.cell:
            return True
        along = np.arange(g.cell, length, 0.5 * g.cell)
        i, j, inside = g.index(a + np.outer(along / length, b - a))
        return bool(inside.all() and self._open[i, j].all())

    def aim(self, t: float, p: np.ndarray) -> Aim | None:
        """Where V at ``p`` heads at time ``t``, or ``None``: no passable cell links V to the goal. The aim
        is worked out afresh after each search and every ``AIM_PERIOD``, and kept in between."""
        if self._dirty and t - self._planned_at >= self.period - 1e-9:
            self._search()
            self._planned_at = t
            self._aimed_at = -np.inf
        if t - self._aimed_at >= AIM_PERIOD - 1e-9:
            self._aim = self._work_out_aim(p)
            self._aimed_at = t
        return self._aim

    def path(self, p: np.ndarray, length: float = np.inf) -> tuple[np.ndarray, bool]:
        """The route from V at ``p`` as points (n, 2) [m], cell by cell, for about ``length`` [m] (all of it
        by default), and whether it reaches the goal (its last point is then the goal). Empty when there
        is no route. Uses the last search (:meth:`aim` searches)."""
        start = self._start(p)
        if start is None:
            return np.zeros((0, 2)), False
        g = self.grid
        cells = [start]
        width = g.shape[1]
        reach = np.inf if not np.isfinite(length) else int(np.ceil(length / g.cell)) + 2
        while len(cells) < reach:
            nxt = int(self._next[cells[-1]])
            if nxt < 0:
                break
            cells.append((nxt // width, nxt % width))
        points = g.centre(np.array([c[0] for c in cells]), np.array([c[1] for c in cells]))
        final = int(self._next[cells[-1]]) < 0  # the walk ended at the goal's cell
        return (np.vstack([points, self.goal[:2]]) if final else points), final

    def _work_out_aim(self, p: np.ndarray) -> Aim | None:
        points, final = self.path(p, 2 * self.lookahead)
        if not len(points):
            return None
        g = self.grid
        here = p[:2]
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
        far = int(np.searchsorted(arc, self.lookahead, side="right")) - 1
        # the farthest point in sight; none (V stands in a choke's narrowest cells): two cells' length on
        k = next((k for k in range(far, 0, -1) if self._visible(here, points[k])), -1)
        if k < 0:
            k = int(np.searchsorted(arc, 2 * g.cell, side="right")) - 1
        chosen, is_goal = points[k], final and k == len(points) - 1
        return Aim(np.array([chosen[0], chosen[1], p[2]]) if not is_goal else self.goal.copy(), is_goal)
