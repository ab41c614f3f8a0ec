"""Hypothesis strategies for random interaction graphs."""

from __future__ import annotations

from hypothesis import strategies as st

from fcswarm.config.scenario import Agent, Checks, Edge, Run, Scenario, validate


def make(agents: list[Agent], edges: list[Edge]) -> Scenario:
    s = Scenario(
        schema=1,
        name="random",
        run=Run(1.0),
        agents=tuple(agents),
        edges=tuple(edges),
        checks=Checks(min_target_spacing=0.0),
    )
    validate(s)
    return s


@st.composite
def assumption1_graphs(draw: st.DrawFn) -> Scenario:
    """Random weighted digraphs that satisfy Assumption 1 by construction."""
    n_l = draw(st.integers(1, 6))
    n_f = draw(st.integers(0, 6))
    weight = st.floats(0.1, 3.0)
    leaders = [f"L{k}" for k in range(n_l)]
    followers = [f"F{k}" for k in range(n_f)]
    edges: dict[tuple[str, str], float] = {}
    for k, name in enumerate(leaders):  # a spanning tree: each leader's parent is V or an earlier leader
        parent = draw(st.sampled_from(["V", *leaders[:k]]))
        edges[(parent, name)] = draw(weight)
    for k, name in enumerate(followers):  # each follower reached from a leader or an earlier follower
        parent = draw(st.sampled_from([*leaders, *followers[:k]]))
        edges[(parent, name)] = draw(weight)
    for _ in range(draw(st.integers(0, 12))):  # extra edges that keep the clauses
        dst = draw(st.sampled_from(leaders + followers))
        pool = ["V", *leaders] if dst in leaders else [*leaders, *followers]
        src = draw(st.sampled_from([p for p in pool if p != dst]))
        edges[(src, dst)] = draw(weight)
    offsets = draw(st.lists(st.tuples(*[st.floats(-1, 1)] * 3), min_size=n_l, max_size=n_l))
    agents = [
        Agent(n, k + 1, "leader", offset=offsets[k], position=(0.0, 0.0, 0.0)) for k, n in enumerate(leaders)
    ]
    agents += [Agent(n, n_l + k + 1, "follower", position=(0.0, 0.0, 0.0)) for k, n in enumerate(followers)]
    order = draw(st.permutations(agents))
    return make(list(order), [Edge(s, d, w) for (s, d), w in edges.items()])
