"""Beams see the nearest box face within range and nothing beyond; only leaders carry them."""

from __future__ import annotations

import numpy as np
import pytest

from fcswarm.config.scenario import Obstacle, Sensors, load
from simworld.reference import ReferenceRunner
from simworld.sensors import MultiRanger
from simworld.world import World

BOXES = (
    Obstacle("near", (1.0, -0.5, 0.0), (1.2, 0.5, 2.0)),
    Obstacle("far", (2.0, -0.5, 0.0), (2.2, 0.5, 2.0)),
)


def test_a_beam_reports_the_nearest_face_within_range():
    ranger = MultiRanger(
        Sensors(beams=("front", "back", "left", "up", "down")), World.from_obstacles(BOXES), 0.01
    )
    (reading,) = ranger.read(np.array([[0.0, 0.0, 1.0]]))
    assert reading["front"] == pytest.approx(1.0)
    assert reading["back"] is None and reading["left"] is None and reading["up"] is None
    (inside_gap,) = ranger.read(np.array([[1.5, 0.0, 1.0]]))
    assert inside_gap["front"] == pytest.approx(0.5) and inside_gap["back"] == pytest.approx(0.3)
    (low,) = ranger.read(np.array([[-0.5, 0.0, 0.5]]))
    assert low["down"] is None  # no floor in this world


def test_nothing_beyond_range():
    ranger = MultiRanger(Sensors(range=0.9), World.from_obstacles(BOXES), 0.01)
    assert ranger.read(np.array([[0.0, 0.0, 1.0]]))[0]["front"] is None
    assert ranger.read(np.array([[0.2, 0.0, 1.0]]))[0]["front"] == pytest.approx(0.8)


def test_beams_miss_what_is_not_in_their_line():
    ranger = MultiRanger(Sensors(), World.from_obstacles(BOXES), 0.01)
    assert ranger.read(np.array([[0.0, 0.6, 1.0]]))[0]["front"] is None  # passes beside the boxes


def test_sensor_rate_and_noise():
    ranger = MultiRanger(Sensors(rate=10.0, noise=0.01, seed=1), World.from_obstacles(BOXES), 0.01)
    assert [k for k in range(30) if ranger.due(k)] == [0, 10, 20]
    readings = np.array([ranger.read(np.array([[0.0, 0.0, 1.0]]))[0]["front"] for _ in range(400)])
    assert abs(readings.mean() - 1.0) < 0.003 and 0.007 < readings.std() < 0.013


def test_only_leaders_report_and_followers_never_receive_detections():
    s = load("experiment1", ["run.duration=12"])
    runner = ReferenceRunner(s)
    received = []
    step = runner.virtual.step

    def spy(t, dt, reports=None):
        if reports is not None:
            received.append({r.name for r in reports})
        step(t, dt, reports)

    runner.virtual.step = spy
    runner.run()
    assert received and all(names == {"L1", "L2", "L3", "L4"} for names in received)
