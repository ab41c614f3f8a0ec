"""Assumption 1, eq. (2), Lemma 1 and the containment weights on the shipped and on random graphs."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings

from fcswarm.config.scenario import Agent, Checks, Edge, Scenario
from fcswarm.errors import TopologyError
from fcswarm.graph.topology import Topology, analyse, assumption1_violations
from tests.graphs import assumption1_graphs, make


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(assumption1_graphs())
def test_graphs_satisfying_assumption1_pass_check_with_stochastic_W(s):
    result = analyse(s)
    assert np.all(result.W >= -1e-12)
    np.testing.assert_allclose(result.W.sum(axis=1), 1.0, atol=1e-9)
    np.testing.assert_allclose(result.lemma1, 1.0, atol=1e-9)


def _add(s: Scenario, agents: list[Agent] = (), edges: list[Edge] = ()) -> Scenario:
    return make([*s.agents, *agents], [*s.edges, *edges])


@settings(max_examples=60, deadline=None)
@given(assumption1_graphs())
def test_unreachable_leader_breaks_the_spanning_tree_clause(s):
    broken = _add(s, [Agent("Lx", 200, "leader", offset=(0.0, 0.0, 0.0), position=(0.0, 0.0, 0.0))])
    lines = assumption1_violations(Topology.from_scenario(broken))
    assert lines == ["Assumption 1 (spanning tree): leader Lx is not reachable from the virtual leader V"]


@settings(max_examples=60, deadline=None)
@given(assumption1_graphs())
def test_leader_hearing_a_follower_breaks_the_leader_clause(s):
    f = Agent("Fx", 201, "follower", position=(0.0, 0.0, 0.0))
    leader = s.leaders[0].name
    broken = _add(s, [f], [Edge(leader, "Fx"), Edge("Fx", leader)])
    lines = assumption1_violations(Topology.from_scenario(broken))
    assert len(lines) == 1
    assert lines[0].startswith(f"Assumption 1 (leader in-neighbours): leader {leader} hears follower Fx")


@settings(max_examples=60, deadline=None)
@given(assumption1_graphs())
def test_unreachable_follower_breaks_the_containment_clause(s):
    broken = _add(
        s,
        [
            Agent("Fx", 201, "follower", position=(0.0, 0.0, 0.0)),
            Agent("Fy", 202, "follower", position=(0.0, 0.0, 0.0)),
        ],
        [Edge("Fx", "Fy")],  # Fy hears Fx, but no leader reaches either
    )
    lines = assumption1_violations(Topology.from_scenario(broken))
    assert lines == [
        "Assumption 1 (containment): follower Fx is not reachable from any leader",
        "Assumption 1 (containment): follower Fy is not reachable from any leader",
    ]


def test_follower_hearing_the_virtual_leader_breaks_eq2():
    s = make(
        [
            Agent("L1", 1, "leader", offset=(0.0, 0.0, 0.0), position=(0, 0, 0)),
            Agent("F1", 2, "follower", position=(0, 0, 0)),
        ],
        [Edge("V", "L1"), Edge("L1", "F1"), Edge("V", "F1")],
    )
    with pytest.raises(TopologyError, match=r"eq. 2, L_fv = 0\): follower F1 hears the virtual leader"):
        analyse(s)


def test_paper_sim_partition_W_and_targets(paper_sim):
    result = analyse(paper_sim)
    assert result.partition.L_ll.shape == (8, 8) and result.partition.L_fl.shape == (8, 8)
    assert not result.partition.L_lf.any() and not result.partition.L_fv.any()
    # F_k <- 2 L_k + 1 L_opp(k): target h_k / 3, an inner cube 1/3 m across (docs/theory.md §3.3)
    h = np.array([a.offset for a in paper_sim.leaders])
    np.testing.assert_allclose(result.follower_targets, h / 3, atol=1e-12)
    assert result.min_target_spacing == pytest.approx(1 / 3)
    assert np.linalg.eigvals(result.partition.L_ll).real.min() == pytest.approx(0.186, abs=1e-3)


def test_target_spacing_below_the_threshold_is_reported(paper_sim):
    s = paper_sim.replace(checks=Checks(min_target_spacing=0.4))
    with pytest.raises(TopologyError, match=r"target spacing: F1 and F2 would be 0.333 m apart"):
        analyse(s)


def test_check_command_prints_partition_W_and_targets(fcswarm):
    r = fcswarm("check", "paper-sim")
    assert r.code == 0, r.err
    assert "partition of eq. (2): F = {F1, F2, F3, F4, F5, F6, F7, F8}" in r.out
    assert "W = -L_ff^-1 L_fl" in r.out
    assert "F1  [+0.167, +0.167, -0.167]" in r.out
    assert "check passed" in r.out


def test_check_command_lists_every_violation_one_line_each(fcswarm, tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text(
        'schema = 1\nname = "bad"\nedges = ["L2 -> L1", "F1 -> L1"]\n[run]\nduration = 1.0\n'
        '[[agents]]\nname = "L1"\nid = 1\nrole = "leader"\noffset = [0, 0, 0]\nposition = [0, 0, 0]\n'
        '[[agents]]\nname = "L2"\nid = 2\nrole = "leader"\noffset = [1, 0, 0]\nposition = [0, 0, 0]\n'
        '[[agents]]\nname = "F1"\nid = 3\nrole = "follower"\nposition = [0, 0, 0]\n'
    )
    r = fcswarm("check", str(path))
    assert r.code == 1
    lines = r.err.strip().splitlines()
    assert lines == [
        "fcswarm: error: Assumption 1 (spanning tree): leader L1 is not reachable from the virtual leader V",
        "fcswarm: error: Assumption 1 (spanning tree): leader L2 is not reachable from the virtual leader V",
        "fcswarm: error: Assumption 1 (leader in-neighbours): leader L1 hears follower F1 (edge F1 -> L1); "
        "a leader may hear only V and leaders",
        "fcswarm: error: Assumption 1 (containment): follower F1 is not reachable from any leader",
    ]
