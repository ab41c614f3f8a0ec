"""The inter-agent avoidance filter (agent/avoidance.py, docs/theory.md §8): its guarantee on a head-on pair
and on a crossing of four agents at full speed, that it leaves a command alone when nobody is near, and that
it is the smallest change that satisfies every pair."""

from __future__ import annotations

import numpy as np
import pytest

from agent.avoidance import Avoidance, Walls, command, constraints, filtered, swarm
from agent.protocol import limit_command
from fcswarm.config.scenario import Safety

AV = Avoidance(distance=0.2, radius=1.0, braking=0.5, gain=2.0)
AV_WALL = Avoidance(distance=0.2, radius=1.0, braking=0.5, gain=2.0, wall=0.1)
DT, U_MAX, V_MAX = 0.01, 1.0, 0.5


def fly(p0, goals, v0, on: bool, seconds: float = 25.0, v_max: float = V_MAX) -> tuple[float, float]:
    """Double integrators with commands held for a tick, each driven at its goal by a PD law (which heads
    straight through the others), limited, then filtered: (closest approach [m], worst final goal error
    [m])."""
    p, v, goals = (np.array(x, float) for x in (p0, v0, goals))
    closest = np.inf
    for _ in range(round(seconds / DT)):
        u = limit_command(-2.0 * (p - goals) - 2.0 * v, v, DT, U_MAX, v_max)
        if on:
            u, _ = swarm(u, p, v, AV, DT, U_MAX, v_max)
            assert np.all(np.linalg.norm(u, axis=1) <= U_MAX + 1e-6)
        p, v = p + v * DT + 0.5 * u * DT * DT, v + u * DT
        gaps = np.linalg.norm(p[:, None] - p[None], axis=-1)
        np.fill_diagonal(gaps, np.inf)
        closest = min(closest, float(gaps.min()))
    return closest, float(np.linalg.norm(p - goals, axis=1).max())


@pytest.mark.parametrize("offset", [0.0, 0.01, 0.05])
def test_a_head_on_pair_at_full_speed_never_comes_closer_than_the_distance(offset):
    start = [[-2.0, offset, 1.0], [2.0, 0.0, 1.0]]
    goals = [[2.0, 0.0, 1.0], [-2.0, 0.0, 1.0]]
    v0 = [[V_MAX, 0.0, 0.0], [-V_MAX, 0.0, 0.0]]
    assert fly(start, goals, v0, on=False)[0] < 0.05  # the law alone drives them through each other
    closest, error = fly(start, goals, v0, on=True)
    assert closest >= AV.distance
    if offset > 0:  # off the exact line they pass each other and arrive (exactly on it, they stop apart)
        assert error < 0.01


@pytest.mark.parametrize("v_max", [1.0, 1.5])
def test_faster_agents_are_seen_from_farther_away_and_still_stop_apart(v_max):
    """The radius of 1 m leaves a pair closing at 2 m/s no room to stop; the filter looks out to
    D + 2 v dt + v²/a (docs/theory.md §8)."""
    start = [[-4.0, 0.01, 1.0], [4.0, 0.0, 1.0]]
    goals = [[4.0, 0.0, 1.0], [-4.0, 0.0, 1.0]]
    v0 = [[v_max, 0.0, 0.0], [-v_max, 0.0, 0.0]]
    closest, _ = fly(start, goals, v0, on=True, v_max=v_max)
    assert closest >= AV.distance


@pytest.mark.parametrize("height", [0.0, 0.3])
def test_four_agents_crossing_at_full_speed_keep_the_distance_and_arrive(height):
    corners = np.array([[-2.0, -2.0, 1.0], [2.0, -2.0, 1.0], [2.0, 2.0, 1.0], [-2.0, 2.0, 1.0]])
    corners[:2, 2] += height  # two adjacent corners higher: no pair exactly head-on
    goals = corners * [-1.0, -1.0, 1.0]
    v0 = (goals - corners) / np.linalg.norm(goals - corners, axis=1, keepdims=True) * V_MAX
    assert fly(corners, goals, v0, on=False)[0] < 0.1
    closest, error = fly(corners, goals, v0, on=True, seconds=40.0)
    assert closest >= AV.distance
    assert error < 0.01


def test_with_nobody_near_the_command_is_returned_unchanged():
    rng = np.random.default_rng(4)
    p = rng.uniform(-10, 10, (12, 3)) * [1, 1, 0] + np.arange(12)[:, None] * [0, 0, 1.5]  # >= 1.5 m apart
    v = rng.uniform(-0.3, 0.3, (12, 3))
    u = rng.uniform(-1, 1, (12, 3))
    out, acted = swarm(u, p, v, AV, DT, U_MAX, V_MAX)
    assert out is not u and np.array_equal(out, u) and not acted.any()


def test_the_filter_is_the_smallest_change_inside_every_half_space():
    p, v = np.array([0.0, 0.0, 1.0]), np.array([0.4, 0.0, 0.0])
    others, v_others = (
        np.array([[0.6, 0.05, 1.0], [0.5, -0.4, 1.0]]),
        np.array([[-0.4, 0.0, 0.0], [0.0, 0.3, 0.0]]),
    )
    normals, bounds = constraints(p, v, others, v_others, AV, V_MAX, DT)
    u = np.array([0.3, 0.1, 0.0])
    assert (normals @ u < bounds).any()  # the command as it is would close in too fast
    out, acted = filtered(u, v, normals, bounds, DT, U_MAX, V_MAX)
    assert acted and (normals @ out >= bounds - 1e-6).all() and np.linalg.norm(out) <= U_MAX + 1e-6
    rng = np.random.default_rng(0)
    for _ in range(2000):  # no feasible command is closer to u
        x = out + rng.normal(0, 0.2, 3)
        if (
            (normals @ x >= bounds).all()
            and np.linalg.norm(x) <= U_MAX
            and np.linalg.norm(v + x * DT) <= V_MAX
        ):
            assert np.linalg.norm(x - u) >= np.linalg.norm(out - u) - 1e-9


@pytest.mark.parametrize("v_max", [0.5, 1.0])
def test_a_leader_driven_at_a_wall_at_full_speed_stops_short_of_it_on_its_own_beam(v_max):
    """The wall barrier (agent/avoidance.py Walls): the law heads for a goal behind a wall at x = 2 m; the
    front beam reads the wall in whole centimetres at 10 Hz, and between readings the leader carries the
    distance by its own displacement. It keeps its centre avoid_wall from the wall."""
    av = Avoidance.of(Safety(avoidance=True))  # the defaults: D_w = 0.08 m, a = 0.5 m/s², κ = 2/s
    assert av is not None and av.wall == 0.08
    wall_x, goal = 2.0, np.array([4.0, 0.0, 1.0])

    def fly(barrier: bool) -> float:
        walls = Walls(("front", "left"))
        p, v = np.array([0.0, 0.0, 1.0]), np.array([v_max, 0.0, 0.0])
        closest = np.inf
        for k in range(round(20.0 / DT)):
            if k % 10 == 0:  # a sensor sample: nothing to the left within 4 m
                walls.see(p, {"front": round((wall_x - p[0]) * 100) / 100, "left": None})
            u = limit_command(-2.0 * (p - goal) - 2.0 * v, v, DT, U_MAX, v_max)
            if barrier:
                u, _ = command(u, p, v, np.zeros((0, 3)), np.zeros((0, 3)), walls, av, DT, U_MAX, v_max)
            p, v = p + v * DT + 0.5 * u * DT * DT, v + u * DT
            closest = min(closest, wall_x - float(p[0]))
        return closest

    assert fly(barrier=False) < 0  # the law alone flies through it
    assert fly(barrier=True) >= av.wall - 0.005  # within the centimetre of the readings


def test_a_wall_no_beam_sees_leaves_the_command_alone():
    walls = Walls(("front", "back"))
    walls.see(np.zeros(3), {"front": None, "back": 3.5})
    u = np.array([1.0, 0.0, 0.0])
    out, acted = command(
        u,
        np.zeros(3),
        np.array([0.5, 0, 0]),
        np.zeros((0, 3)),
        np.zeros((0, 3)),
        walls,
        AV_WALL,
        DT,
        U_MAX,
        V_MAX,
    )
    assert not acted and out is u
