"""PNG plots of a run: the Fig. 4 analogue (‖ξ_i‖ against time) and the Fig. 5 analogue (3-D positions
at t = 0 and t = T with the leaders' hull drawn). matplotlib runs headless (Agg)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.axes import Axes
from scipy.spatial import ConvexHull, QhullError

from fcswarm.trajectory import Trajectory


def error_norms(ax: Axes, tr: Trajectory, mask: np.ndarray, title: str, T: float) -> None:
    """‖ξ_i(t)‖ of the agents in ``mask`` on a log axis, with t = T marked."""
    err = np.linalg.norm(tr.xi[:, mask], axis=2)
    names = [n for n, m in zip(tr.names, mask, strict=True) if m]
    floor = 1e-12
    for k, name in enumerate(names):
        ax.semilogy(tr.t, np.maximum(err[:, k], floor), lw=1.0, label=name)
    ax.axvline(T, color="k", ls="--", lw=0.8)
    ax.set_title(title, fontsize=9)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("‖ξ‖ [m]")
    ax.grid(True, which="major", alpha=0.3)
    if len(names) <= 10:
        ax.legend(fontsize=6, ncol=2)


def fig4(tr: Trajectory, T: float, title: str, path: Path) -> None:
    """Fig. 4 analogue: formation errors of the leaders and containment errors of the followers."""
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6), sharey=True)
    error_norms(axes[0], tr, tr.leaders, "formation error ‖ξ_i‖, leaders (eq. 3)", T)
    if tr.followers.any():
        error_norms(axes[1], tr, tr.followers, "containment error ‖ξ_k‖, followers (eq. 4)", T)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _hull_edges(points: np.ndarray) -> list[tuple[int, int]]:
    """Edges of the convex hull of ``points`` for drawing (a polygon when the points are coplanar)."""
    if len(points) < 3:
        return [(0, 1)] if len(points) == 2 else []
    try:
        hull = ConvexHull(points)
        edges = set()
        for simplex in hull.simplices:
            for a in range(3):
                i, j = sorted((int(simplex[a]), int(simplex[(a + 1) % 3])))
                edges.add((i, j))
        # drop the diagonals of (nearly) coplanar facets: keep an edge only where the hull folds
        return _feature_edges(hull, edges)
    except QhullError:
        centred = points - points.mean(axis=0)
        _, _, vt = np.linalg.svd(centred)
        flat = centred @ vt[:2].T
        try:
            order = ConvexHull(flat).vertices
        except QhullError:
            order = np.argsort(flat[:, 0])
        return [(int(order[k]), int(order[(k + 1) % len(order)])) for k in range(len(order))]


def _feature_edges(hull: ConvexHull, edges: set[tuple[int, int]]) -> list[tuple[int, int]]:
    facets: dict[tuple[int, int], list[int]] = {}
    for f, simplex in enumerate(hull.simplices):
        for a in range(3):
            key = tuple(sorted((int(simplex[a]), int(simplex[(a + 1) % 3]))))
            facets.setdefault(key, []).append(f)  # type: ignore[arg-type]
    keep = []
    for e in edges:
        fs = facets.get(e, [])
        normals = hull.equations[fs, :3] if len(fs) == 2 else None
        if normals is not None and float(normals[0] @ normals[1]) > 0.99:  # within about 8 degrees
            continue
        keep.append(e)
    return keep


def fig5(tr: Trajectory, T: float, title: str, path: Path) -> None:
    """Fig. 5 analogue: positions at t = 0 and at t = T; leaders' hull dashed, virtual leader a star."""
    fig = plt.figure(figsize=(10, 4.6))
    for col, time in enumerate((0.0, T)):
        k = tr.index_at(time)
        ax = fig.add_subplot(1, 2, col + 1, projection="3d")
        lead = tr.p[k, tr.leaders]
        foll = tr.p[k, tr.followers]
        for i, j in _hull_edges(lead):
            ax.plot(*np.stack([lead[i], lead[j]]).T, "k--", lw=0.7)
        ax.scatter(*lead.T, marker="^", c="tab:blue", s=28, label="leaders")
        if len(foll):
            ax.scatter(*foll.T, marker="o", c="tab:red", s=20, label="followers")
        ax.scatter(*tr.p_v[k], marker="*", c="red", s=80, label="virtual leader")
        ax.set_title(f"t = {tr.t[k]:.2f} s", fontsize=9)
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_zlabel("z [m]")
        if col == 0:
            ax.legend(fontsize=7, loc="upper left")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def comparison(runs: dict[str, Trajectory], T: float, path: Path) -> None:
    """Fig. 4 side by side for several laws: one row per law, leaders left, followers right."""
    fig, axes = plt.subplots(len(runs), 2, figsize=(10, 2.6 * len(runs)), squeeze=False)
    for row, (law, tr) in enumerate(runs.items()):
        error_norms(axes[row, 0], tr, tr.leaders, f"{law}: leaders ‖ξ_i‖", T)
        if tr.followers.any():
            error_norms(axes[row, 1], tr, tr.followers, f"{law}: followers ‖ξ_k‖", T)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
