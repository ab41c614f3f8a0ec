"""The planner's fields (eqs. 30–38) and Algorithms 1 and 2, flown with a perfectly tracking formation
so that only the planner is under test. It learns obstacles only from simulated leader beams."""

from __future__ import annotations

import ast
import pathlib

import numpy as np
import pytest

from fcswarm.config.scenario import BEAM_DIRECTIONS, Obstacle, load
from planner import potentials
from planner.planner import Planner
from planner.virtual_leader import LeaderReport
from simworld.sensors import MultiRanger
from simworld.world import World

GOAL = np.array([5.0, 0.0, 0.8])


def _fd_gradient(f, p, h=1e-6):
    return np.array([(f(p + h * e) - f(p - h * e)) / (2 * h) for e in np.eye(3)])


@pytest.mark.parametrize("p", [[0.2, 0.1, 0.0], [3.0, -1.0, 0.5], [0.9, 0.0, 0.0]])
def test_eq31_is_the_gradient_of_eq30(p):
    p = np.array(p)
    goal = np.zeros(3)
    fd = _fd_gradient(lambda q: potentials.attractive_potential(q, goal, 0.4, 0.5), p)
    np.testing.assert_allclose(potentials.attractive_gradient(p, goal, 0.4, 0.5), fd, atol=1e-7)


def test_eq34_is_the_gradient_of_eq33():
    rng = np.random.default_rng(3)
    points = rng.uniform(-1, 1, (6, 3))
    for p in rng.uniform(-1, 1, (10, 3)):
        fd = _fd_gradient(lambda q: potentials.repulsive_potential(q, points, 0.3, 1.2), p)
        np.testing.assert_allclose(
            potentials.repulsive_gradient(p, points, 0.3, 1.2), fd, rtol=1e-5, atol=1e-7
        )


def test_repulsion_pushes_away_and_vanishes_beyond_Q():
    p = np.zeros(3)
    push = -potentials.repulsive_gradient(p, np.array([[0.5, 0.0, 0.0]]), 0.3, 1.2)
    assert push[0] < 0 and abs(push[1]) < 1e-12
    assert not potentials.repulsive_gradient(p, np.array([[1.3, 0.0, 0.0]]), 0.3, 1.2).any()


@pytest.mark.parametrize("side", [+1, -1])
def test_eq38_turns_the_team_away_from_the_obstacle_for_both_signs_of_rho(side):
    p = np.zeros(3)
    goal = np.array([5.0, 0.0, 0.0])
    obstacle = np.array([[0.8, 0.05 * side, 0.0]])  # slightly left (+1) or right (-1) of the path
    grad_b = potentials.repulsive_gradient(p, obstacle, 0.3, 1.2)
    rho = potentials.signed_angle_xy(goal - p, grad_b)
    assert np.sign(rho) == side
    v = -potentials.attractive_gradient(p, goal, 0.4, 0.5) - potentials.rotation(rho) @ grad_b
    assert np.sign(v[1]) == -side  # it passes on the side away from the obstacle


class PerfectTeam:
    """Leaders that sit exactly at V + s∘h and report what their beams see: the planner's closed loop."""

    def __init__(self, scenario, obstacles):
        self.scenario = scenario.replace(obstacles=tuple(obstacles))
        self.planner = Planner(self.scenario)
        self.ranger = MultiRanger(self.scenario.sensors, World.from_obstacles(tuple(obstacles)), 0.01)
        self.leaders = [(a.name, np.array(a.offset)) for a in self.scenario.leaders]
        self.seen: list[np.ndarray] = []
        self.min_scale = np.ones(3)

    def fly(self, duration, dt=0.01):
        track = []
        for k in range(round(duration / dt)):
            t = k * dt
            reports = None
            if self.ranger.due(k):
                p = self.planner.reference.p
                pos = np.array([p + self.planner.scale * h for _, h in self.leaders])
                readings = self.ranger.read(pos)
                reports = [
                    LeaderReport(n, q, r, 0.0)
                    for (n, _), q, r in zip(self.leaders, pos, readings, strict=True)
                ]
                for rep in reports:
                    for beam, rng in rep.ranges.items():
                        if rng is not None:
                            self.seen.append(rep.position + rng * np.array(BEAM_DIRECTIONS[beam]))
            self.planner.step(t, dt, reports)
            self.min_scale = np.minimum(self.min_scale, self.planner.scale)
            track.append(self.planner.reference.p.copy())
        return np.array(track)


@pytest.fixture
def exp1():
    return load("experiment1")


HEAD_ON = Obstacle("pillar", (1.85, -0.15, 0.0), (2.15, 0.15, 2.0))


def test_plain_apf_is_trapped_by_a_symmetric_head_on_obstacle(exp1):
    """Algorithm 1 without eq. (38): −∇U_a − ∇U_b from the same beam detections stops before the pillar."""
    team = PerfectTeam(exp1, [HEAD_ON])
    p = np.array(exp1.virtual_leader.position)
    for _ in range(4000):
        pos = np.array([p + h for _, h in team.leaders])
        pts = np.array(
            [
                q + r * np.array([1.0, 0, 0])
                for q, rd in zip(pos, team.ranger.read(pos), strict=True)
                if (r := rd["front"]) is not None
            ]
        ).reshape(-1, 3)
        v = -potentials.attractive_gradient(p, GOAL, 0.4, 0.5) - potentials.repulsive_gradient(
            p, pts, 0.3, 1.2
        )
        p = p + 0.01 * v
    assert p[0] < 1.85 - 0.3  # stuck in front of the pillar after 40 s
    assert np.linalg.norm(v) < 0.01


def test_rotated_field_escapes_the_head_on_trap_without_chattering(exp1):
    team = PerfectTeam(exp1, [HEAD_ON])
    track = team.fly(50.0)
    modes = [e["mode"] for e in team.planner.events]
    assert "escape" in modes
    assert track[-1][0] > 4.0  # well past the pillar
    assert team.planner.switches <= 6, modes


def test_algorithm2_is_not_triggered_by_a_single_wall(exp1):
    wall = Obstacle("wall", (2.0, -2.0, 0.0), (2.3, 2.0, 2.0))
    team = PerfectTeam(exp1, [wall])
    team.fly(40.0)
    modes = {e["mode"] for e in team.planner.events}
    assert not modes & {"choke-stop", "shrink"}
    assert np.all(team.planner.scale == 1.0)


def test_algorithm2_shrinks_only_the_blocked_axis_and_restores_it(exp1):
    team = PerfectTeam(exp1, list(exp1.obstacles[:2]))  # the two walls of the choke point
    track = team.fly(60.0)
    modes = [e["mode"] for e in team.planner.events]
    assert modes[:4] == ["seek", "choke-stop", "shrink", "pass"], modes
    assert track[-1][0] > 4.0
    assert team.min_scale[1] < 0.7  # s_y shrunk ...
    assert team.min_scale[0] == 1.0 and team.min_scale[2] == 1.0  # ... s_x and s_z never touched
    assert "restore" in modes and np.allclose(team.planner.scale, 1.0)


def test_planner_map_holds_only_points_some_leader_saw(exp1):
    team = PerfectTeam(exp1, list(exp1.obstacles))
    team.fly(20.0)
    seen = np.array(team.seen)
    remembered = team.planner.map.points(20.0)
    assert len(remembered) > 0
    for q in remembered:
        assert np.min(np.linalg.norm(seen - q, axis=1)) < 1e-12


ROOT = pathlib.Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("package", ["planner", "agent"])
def test_roles_never_import_the_world_or_the_hardware(package):
    """The planner learns obstacles from leader reports only; an agent cannot tell a simulated body from
    a Crazyflie: neither imports simworld or hwbridge."""
    files = list((ROOT / package).glob("*.py"))
    assert len(files) >= 3
    for path in files:
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom | ast.Import):
                names = (
                    [node.module or ""] if isinstance(node, ast.ImportFrom) else [a.name for a in node.names]
                )
                assert not any(n.startswith(("simworld", "hwbridge")) for n in names), (path, names)


def test_a_level_beam_pushes_the_virtual_leader_only_sideways_whatever_the_leaders_height(exp1):
    """A leader 0.3 m above V sees a wall 0.5 m to its left: V is pushed right, not down. Taken at the
    leader's height, the point would push V down, the team following V would stay above it, and the push
    would grow (a whole team driven to the floor through the bridge, docs/planner.md §1.3)."""
    planner = Planner(exp1)
    p0 = planner.reference.p.copy()
    above = p0 + np.array([0.0, 0.0, 0.3])
    reports = [LeaderReport(n, above, {"left": 0.5 if n == "L1" else None}, 0.0) for n in planner.offsets]
    for k in range(20):
        planner.step(0.02 * k, 0.02, reports)
    v = planner.reference.v
    assert v[1] < -1e-3 and v[2] == 0.0, v
    seen = planner.map.points(0.4, around=planner.reference.p)
    assert np.allclose(seen[:, 2], planner.reference.p[2]) and np.allclose(
        planner.map.points(0.4)[:, 2], above[2]
    )
    up = LeaderReport("L1", p0, {"up": 0.5}, 0.0)  # an up or down beam's point keeps its height
    planner.step(0.4, 0.02, [up])
    assert np.isclose(planner.map.points(0.42, around=planner.reference.p)[:, 2].max(), p0[2] + 0.5)
