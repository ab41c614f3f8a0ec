"""The per-agent protocol (what an agent process computes) equals the vectorised one (the reference)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from agent.protocol import (
    SwarmOperator,
    limit_command,
    local_command,
    local_errors,
    scaled_offsets,
)
from fcswarm.graph.topology import Topology
from tests.graphs import assumption1_graphs


def _local_all(topo, p, v, a, h_hat, k1, k2):
    """Every agent's ξ, ζ, u from the per-agent functions, as N independent agents would."""
    n = topo.n
    xis, zetas, us = [], [], []
    for i in range(n):
        nbs = topo.in_neighbours(i)
        idx = np.array([j for j, _ in nbs])
        w = np.array([wt for _, wt in nbs])
        delta = (h_hat[i][None, :] - h_hat[idx]) if topo.is_leader[i] else None
        xi, zeta = local_errors(p[i], v[i], p[idx], v[idx], w, delta)
        xis.append(xi)
        zetas.append(zeta)
        us.append(local_command(xi, zeta, w, a[idx], k1, k2))
    return np.array(xis), np.array(zetas), np.array(us)


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(assumption1_graphs(), st.integers(0, 2**32 - 1), st.floats(0.01, 50), st.floats(0.01, 50))
def test_local_protocol_equals_vectorised_on_random_inputs(s, seed, k1, k2):
    topo = Topology.from_scenario(s)
    rng = np.random.default_rng(seed)
    n = topo.n
    p, v, a = (rng.normal(size=(n + 1, 3)) for _ in range(3))
    offsets = np.zeros((n + 1, 3))
    for k, agent in enumerate(s.agents):
        if agent.offset is not None:
            offsets[k] = agent.offset
    h_hat = scaled_offsets(offsets, rng.uniform(0.3, 1.0, 3))
    op = SwarmOperator(topo)
    xi, zeta = op.errors(p, v, h_hat)
    u = op.commands(xi, zeta, a, k1, k2)
    xi_l, zeta_l, u_l = _local_all(topo, p, v, a, h_hat, k1, k2)
    np.testing.assert_allclose(xi, xi_l, atol=1e-12)
    np.testing.assert_allclose(zeta, zeta_l, atol=1e-12)
    np.testing.assert_allclose(u, u_l, atol=1e-10)


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(assumption1_graphs(), st.integers(0, 2**32 - 1))
def test_solved_commands_are_a_fixed_point_of_the_local_law(s, seed):
    """docs/theory.md §3.4: with v̇_j = u_j of the same instant, every agent's eq. (23) holds at once."""
    topo = Topology.from_scenario(s)
    rng = np.random.default_rng(seed)
    n = topo.n
    p, v = rng.normal(size=(n + 1, 3)), rng.normal(size=(n + 1, 3))
    a_virtual = rng.normal(size=3)
    op = SwarmOperator(topo)
    xi, zeta = op.errors(p, v, np.zeros((n + 1, 3)))
    u = op.commands_solved(xi, zeta, a_virtual, 0.7, 1.3)
    _, _, u_again = _local_all(topo, p, v, np.vstack([u, a_virtual]), np.zeros((n + 1, 3)), 0.7, 1.3)
    np.testing.assert_allclose(u, u_again, atol=1e-9)


def test_eq3_leader_error_vanishes_exactly_in_formation(paper_sim):
    topo = Topology.from_scenario(paper_sim)
    p_v = np.array([1.0, 2.0, 3.0])
    h = np.zeros((topo.n + 1, 3))
    for k, agent in enumerate(paper_sim.agents):
        if agent.offset is not None:
            h[k] = agent.offset
    p = np.vstack([p_v + h[:-1], p_v])
    xi, _ = SwarmOperator(topo).errors(p, np.zeros_like(p), h)
    assert np.abs(xi[topo.leader_index]).max() < 1e-12
    assert np.abs(xi[topo.follower_index]).max() > 0.1  # followers have not moved to their targets


def test_eq39_scales_each_axis():
    h = np.array([[0.5, -0.5, 0.2]])
    np.testing.assert_allclose(scaled_offsets(h, [1.0, 0.4, 0.5]), [[0.5, -0.2, 0.1]])


def test_command_saturation_keeps_direction_and_speed_limit():
    u = np.array([[3.0, 4.0, 0.0]])
    np.testing.assert_allclose(limit_command(u, np.zeros((1, 3)), 0.01, 1.0, np.inf), [[0.6, 0.8, 0.0]])
    v = np.array([[0.5, 0.0, 0.0]])
    limited = limit_command(np.array([[10.0, 0.0, 0.0]]), v, 0.01, np.inf, 0.5)
    assert np.linalg.norm(v + limited * 0.01) == pytest.approx(0.5)
    braking = limit_command(np.array([[-10.0, 0.0, 0.0]]), v, 0.01, np.inf, 0.5)
    np.testing.assert_allclose(braking, [[-10.0, 0.0, 0.0]])  # slowing down is never limited
