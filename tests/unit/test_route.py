"""The route layer (planner/route.py, docs/planner.md §7): what the beams put into the evidence grid, and
where the search leads, each checked on walls drawn by beams as the leaders' decks would see them."""

from __future__ import annotations

import numpy as np
import pytest

from planner.route import EvidenceGrid, Route

GOAL = np.array([5.0, 0.0, 0.8])
START = np.array([-1.5, 0.0, 0.8])
PASSABLE = 0.25  # the shrunk diamond of experiment1: 0.3 * 0.5 + 0.05 + half a cell
COMFORTABLE = 0.6  # r_s


def route(**changes: float) -> Route:
    kw = dict(cell=0.1, margin=2.0, passable=PASSABLE, comfortable=COMFORTABLE, lookahead=1.0, period=0.0)
    kw.update(changes)
    return Route(GOAL, START, **kw)  # type: ignore[arg-type]


def wall_across_x(r: Route, x: float, gaps: list[tuple[float, float]], seen: bool = True) -> None:
    """A wall at ``x`` across the whole grid, as +x beams from x = 0 see it every 2 cm in y: they read the
    wall's distance, and through each gap nothing (if ``seen``; otherwise no beam is cast there)."""
    ys = np.arange(-2.0, 2.0, 0.02)
    in_gap = np.array([any(lo < y < hi for lo, hi in gaps) for y in ys])
    if not seen:
        ys, in_gap = ys[~in_gap], in_gap[~in_gap]
    origins = np.stack([np.zeros_like(ys), ys, np.full_like(ys, 0.8)], axis=1)
    readings = [None if g else x for g in in_gap]
    r.observe(origins, np.tile([1.0, 0.0, 0.0], (len(ys), 1)), readings, 4.0)


def crosses(path: np.ndarray, x: float) -> np.ndarray:
    """The y of each path point within half a cell of x."""
    return path[np.abs(path[:, 0] - x) < 0.05, 1]


def test_a_beam_marks_where_it_ended_an_obstacle_and_the_way_there_free():
    g = EvidenceGrid(np.array([-1.0, -1.0]), np.array([5.0, 1.0]), 0.1)
    g.add_beams(np.array([[0.0, 0.05]]), np.array([[1.0, 0.0]]), np.array([1.0]), np.array([True]))
    row = g.evidence[:, 10]  # y from 0.0 to 0.1
    x = g.lo[0] + (np.arange(len(row)) + 0.5) * g.cell
    assert row[(x > 1.0) & (x < 1.1)] > 0  # the cell just beyond the surface it met
    assert np.all(row[(x > 0.0) & (x < 0.9)] < 0)  # free all the way there
    assert np.all(row[x > 1.1] == 0) and np.all(row[x < 0.0] == 0)  # nothing known beyond or behind
    g.add_beams(np.array([[0.0, 0.55]]), np.array([[1.0, 0.0]]), np.array([4.0]), np.array([False]))
    assert not g.occupied[:, 15].any() and np.all(g.evidence[(x > 0.0) & (x < 3.9), 15] < 0)


def test_a_beam_flown_along_a_walls_face_does_not_erase_it():
    """A wall face at y = 1 seen by +y beams whose readings straddle it by 5 mm, then grazed 100 times by
    +x beams 3 cm in front of it (a leader flying along the wall): the wall stays."""
    g = EvidenceGrid(np.array([-1.0, -1.0]), np.array([5.0, 2.0]), 0.1)
    xs = np.arange(0.0, 3.0, 0.05)
    for k in range(3):
        lengths = 1.0 + np.where(np.arange(len(xs)) % 2 == k % 2, -0.005, 0.005)
        origins = np.stack([xs, np.zeros_like(xs)], axis=1)
        g.add_beams(origins, np.tile([0.0, 1.0], (len(xs), 1)), lengths, np.ones(len(xs), bool))
    wall = g.occupied.copy()
    assert wall[:, 20].sum() >= 28  # the cells from y = 1.0 to 1.1 along x from 0 to 3 m
    for _ in range(100):
        g.add_beams(np.array([[-0.5, 0.97]]), np.array([[1.0, 0.0]]), np.array([4.0]), np.array([False]))
    assert np.array_equal(g.occupied, wall)


def test_the_route_takes_a_gap_the_shrunk_formation_fits():
    r = route()
    wall_across_x(r, 2.0, [(1.0, 1.7)])
    aim = r.aim(0.0, START)
    assert aim is not None
    path, final = r.path(START)
    assert final and np.allclose(path[-1], GOAL[:2])
    ys = crosses(path, 2.05)
    assert len(ys) and np.all((ys > 1.0) & (ys < 1.7)), ys


@pytest.mark.parametrize("width", [0.3, 0.45])
def test_a_gap_narrower_than_the_shrunk_formation_is_no_route(width):
    r = route()
    wall_across_x(r, 2.0, [(1.0, 1.0 + width)])
    assert r.aim(0.0, START) is None
    assert len(r.path(START)[0]) == 0


def test_an_unseen_gap_between_a_walls_hits_counts_as_wall_unless_it_is_wide():
    """No beam crossed the gaps: a gap of 1.0 m leaves no cell r_s from both sides, so it stays shut; one
    of 1.6 m is planned through; and the same 1.0 m gap once a beam has crossed it is open."""
    narrow = route()
    wall_across_x(narrow, 2.0, [(0.5, 1.5)], seen=False)
    assert narrow.aim(0.0, START) is None
    wide = route()
    wall_across_x(wide, 2.0, [(-0.3, 1.3)], seen=False)
    assert wide.aim(0.0, START) is not None
    seen = route()
    wall_across_x(seen, 2.0, [(0.5, 1.5)], seen=True)
    assert seen.aim(0.0, START) is not None


def test_a_box_seen_all_round_is_no_route():
    r = route()
    ring = np.linspace(0.0, 2 * np.pi, 720, endpoint=False)
    dirs = np.stack([np.cos(ring), np.sin(ring), np.zeros_like(ring)], axis=1)
    r.observe(np.tile(START, (len(ring), 1)), dirs, [1.2] * len(ring), 4.0)  # a wall 1.2 m all round
    assert r.aim(0.0, START) is None
    door = route()  # the same box with a 30° doorway (0.63 m at 1.2 m) its beams see through
    door.observe(np.tile(START, (len(ring), 1)), dirs, [None] * 60 + [1.2] * (len(ring) - 60), 4.0)
    assert door.aim(0.0, START) is not None


def test_in_the_open_v_aims_one_lookahead_along_the_route_then_at_the_goal():
    r = route()
    aim = r.aim(0.0, START)
    assert aim is not None and not aim.final
    assert np.linalg.norm(aim.point[:2] - START[:2]) == pytest.approx(1.0, abs=0.11)
    assert aim.point[1] == pytest.approx(0.0, abs=0.11) and aim.point[2] == START[2]
    near = GOAL + np.array([-0.8, 0.1, 0.0])
    last = r.aim(1.0, near)
    assert last is not None and last.final and np.array_equal(last.point, GOAL)


def test_the_aim_is_kept_between_workings_out():
    r = route()
    first = r.aim(0.0, START)
    moved = START + np.array([0.5, 0.0, 0.0])
    assert r.aim(0.05, moved) is first  # within AIM_PERIOD
    again = r.aim(0.1, moved)
    assert again is not first and again is not None and again.point[0] > first.point[0] + 0.3


def test_a_beam_that_sees_through_a_gap_opens_the_route_again():
    """No route while the 1 m gap is unseen; once beams look through it (reading nothing), the next
    search finds the way: a team holding for want of a route leaves the hold."""
    r = route(period=0.5)
    wall_across_x(r, 2.0, [(0.5, 1.5)], seen=False)
    assert r.aim(0.0, START) is None
    ys = np.arange(0.6, 1.4, 0.02)
    origins = np.stack([np.zeros_like(ys), ys, np.full_like(ys, 0.8)], axis=1)
    r.observe(origins, np.tile([1.0, 0.0, 0.0], (len(ys), 1)), [None] * len(ys), 4.0)
    assert r.aim(0.2, START) is None  # not yet: route_period
    again = r.aim(0.5, START)
    assert again is not None
    path, final = r.path(START)
    assert final and np.all((crosses(path, 2.05) > 0.5) & (crosses(path, 2.05) < 1.5))
