"""Bodies (eq. 1 with an inner-loop lag) step exactly; hull distances are right on solid and flat hulls."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from fcswarm.graph.geometry import hull_distance, min_pairwise_distance
from fcswarm.protocol.forecast import hold_step
from simworld.bodies import cap_speed


@pytest.mark.parametrize("lag", [0.0, 0.05, 0.3])
def test_hold_step_is_the_exact_solution_under_a_held_command(lag):
    p, v, a, u = (
        np.array([0.1, -0.2, 1.0]),
        np.array([0.3, 0.0, -0.1]),
        np.array([0.0, 0.2, 0.0]),
        np.array([1.0, -0.5, 0.2]),
    )
    dt = 0.37

    def rhs(t, y):
        acc = y[6:] if lag > 0 else u
        dacc = (u - y[6:]) / lag if lag > 0 else np.zeros(3)
        return np.concatenate([y[3:6], acc, dacc])

    ref = solve_ivp(rhs, (0, dt), np.concatenate([p, v, a]), rtol=1e-12, atol=1e-14).y[:, -1]
    p1, v1, a1 = hold_step(p, v, a, u, dt, lag)
    np.testing.assert_allclose(np.concatenate([p1, v1]), ref[:6], atol=1e-10)
    np.testing.assert_allclose(a1, ref[6:] if lag > 0 else u, atol=1e-10)


def test_cap_speed():
    v = np.array([[3.0, 4.0, 0.0], [0.1, 0.0, 0.0]])
    np.testing.assert_allclose(cap_speed(v, 1.0), [[0.6, 0.8, 0.0], [0.1, 0.0, 0.0]])


def test_hull_distance_solid_and_flat():
    cube = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float)
    assert hull_distance(cube, [0.5, 0.5, 0.5]) == pytest.approx(0.0, abs=1e-9)
    assert hull_distance(cube, [2.0, 0.5, 0.5]) == pytest.approx(1.0, abs=1e-7)
    assert hull_distance(cube, [2.0, 2.0, 0.5]) == pytest.approx(2**0.5, abs=1e-7)
    diamond = np.array([[1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0]], float)
    assert hull_distance(diamond, [0.2, 0.1, 0.0]) == pytest.approx(0.0, abs=1e-9)
    assert hull_distance(diamond, [0.2, 0.1, 0.3]) == pytest.approx(0.3, abs=1e-7)
    assert hull_distance(diamond, [1.0, 1.0, 0.0]) == pytest.approx(0.5**0.5, abs=1e-7)


def test_min_pairwise_distance_over_time():
    traj = np.zeros((2, 3, 3))
    traj[0] = [[0, 0, 0], [1, 0, 0], [0, 2, 0]]
    traj[1] = [[0, 0, 0], [0.25, 0, 0], [0, 2, 0]]
    assert min_pairwise_distance(traj) == pytest.approx(0.25)
