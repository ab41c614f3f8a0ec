"""No label of a figure runs into another: Fig. 9's time labels, Fig. 11's mode labels and their
legends, and the 3-D axes' offset text. Checked on the rendered figures, with events crowded closer than
any label is wide so that the placement has work to do."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from matplotlib.backends.backend_agg import FigureCanvasAgg

from fcswarm.config.scenario import load
from fcswarm.results import plots
from fcswarm.results.trajectory import Trajectory
from simworld.reference import ReferenceRunner


@pytest.fixture(scope="module")
def crowded() -> tuple[Trajectory, list[tuple[np.ndarray, np.ndarray]], np.ndarray]:
    s = load("experiment1", ["run.duration=12"])
    tr = ReferenceRunner(s).run()
    modes = ["avoid", "choke-stop", "shrink", "pass", "restore", "seek", "escape", "avoid"]
    events = [tr.events[0]] + [{"t": 6.0 + 0.05 * k, "mode": m, "note": ""} for k, m in enumerate(modes)]
    boxes = [(np.array(o.min), np.array(o.max)) for o in s.obstacles]
    return dataclasses.replace(tr, events=events), boxes, np.array(s.goal.position)


def _renderer(fig):  # type: ignore[no-untyped-def]
    """A renderer for a saved (closed) figure: the layout it was saved with, drawn again."""
    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    return canvas.get_renderer()


def _annotation_boxes(fig, ax):  # type: ignore[no-untyped-def]
    renderer = _renderer(fig)
    return [t.get_window_extent(renderer) for t in ax.texts]


def _assert_apart(boxes, legend=None):  # type: ignore[no-untyped-def]
    for i, a in enumerate(boxes):
        for b in boxes[i + 1 :]:
            assert not a.overlaps(b), (a, b)
        if legend is not None:
            assert not a.overlaps(legend), (a, legend)


def test_fig9_time_labels_never_overlap_each_other_or_the_legend(crowded, tmp_path):
    tr, boxes, goal = crowded
    fig = plots.fig9(tr, boxes, goal, "t", tmp_path / "fig9.png")
    (ax,) = fig.axes
    labels = _annotation_boxes(fig, ax)
    assert len(labels) >= 5  # start, the crowded mode changes (rounded to 0.1 s), end
    _assert_apart(labels, ax.get_legend().get_window_extent(_renderer(fig)))


def test_fig11_mode_labels_never_overlap_and_legends_sit_beside_the_panels(crowded, tmp_path):
    tr, _, _ = crowded
    fig = plots.fig11(tr, "t", tmp_path / "fig11.png")
    renderer = _renderer(fig)
    labels = _annotation_boxes(fig, fig.axes[0])
    assert len(labels) == 8
    _assert_apart(labels)
    for ax in fig.axes:
        legend = ax.get_legend().get_window_extent(renderer)
        assert legend.x0 >= ax.get_window_extent(renderer).x1 - 1  # outside the plotting area
        for box in labels:
            assert not box.overlaps(legend)


def test_3d_axes_carry_no_offset_text_over_their_labels(crowded, tmp_path):
    tr, boxes, goal = crowded
    shifted = dataclasses.replace(tr, p=tr.p + 1000.0, p_v=tr.p_v + 1000.0)  # values that ask for an offset
    for fig in (
        plots.fig5(shifted, 2.0, "t", tmp_path / "fig5.png"),
        plots.view3d(shifted, boxes, goal + 1000.0, "t", tmp_path / "view3d.png"),
    ):
        for ax in fig.axes:
            for axis in (ax.xaxis, ax.yaxis, ax.zaxis):
                assert axis.get_offset_text().get_text() == ""
