"""The interaction graph of Sec. II-A: Laplacian, the partition of eq. (2), Assumption 1, Lemma 1 and
the containment weights.

Agents are indexed 0..N−1 in scenario order; index N is the virtual leader V (node N+1 of the paper).
The adjacency ``A`` is N × (N+1): ``A[i, j] = a_ij > 0`` when j is an in-neighbour of i (edge e_ji). The
Laplacian rows of the agents are ``L = diag(γ) − A`` with γ_i = Σ_j a_ij (the in-degree of eqs. 15, 23);
V's row is zero. Partitioned as in eq. (2)::

    L = [[L_ff, L_fl, 0   ],
         [0,    L_ll, L_lv],
         [0,    0,    0   ]]

Lemma 1 reads −L_ll⁻¹ L_lv = 1. The followers' containment targets are p_F* = (W ⊗ I₃) p_L with
W = −L_ff⁻¹ L_fl ≥ 0 and W 1 = 1 (``docs/theory.md`` §3.3).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from functools import cached_property
from typing import TYPE_CHECKING

import numpy as np

from fcswarm.config.scenario import MAX_AGENTS, VIRTUAL_LEADER, Scenario
from fcswarm.errors import ScenarioError, TopologyError

if TYPE_CHECKING:  # scipy loads where a sparse matrix is built, never in a role process's start-up
    import scipy.sparse as sp


@dataclass(frozen=True, eq=False)
class Topology:
    """A weighted digraph over N agents plus the virtual leader (index N)."""

    names: tuple[str, ...]
    is_leader: tuple[bool, ...]
    edges: tuple[tuple[int, int, float], ...]
    """(src, dst, a_ij) with src = N for the virtual leader."""

    @classmethod
    def from_scenario(cls, s: Scenario) -> Topology:
        index = {a.name: k for k, a in enumerate(s.agents)}
        index[VIRTUAL_LEADER] = len(s.agents)
        edges = tuple((index[src], index[dst], w) for src, dst, w in s.directed_edges())
        return cls(
            names=tuple(a.name for a in s.agents),
            is_leader=tuple(a.role == "leader" for a in s.agents),
            edges=edges,
        )

    @property
    def n(self) -> int:
        """N, the number of agents (the virtual leader not counted)."""
        return len(self.names)

    def name(self, k: int) -> str:
        return VIRTUAL_LEADER if k == self.n else self.names[k]

    @cached_property
    def adjacency(self) -> sp.csr_matrix:
        """A (N × (N+1), sparse): a_ij of edge j → i; column N is the virtual leader."""
        import scipy.sparse as sp

        n = self.n
        if not self.edges:
            return sp.csr_matrix((n, n + 1))
        src, dst, w = zip(*self.edges, strict=True)
        return sp.csr_matrix((np.array(w, float), (np.array(dst), np.array(src))), shape=(n, n + 1))

    @cached_property
    def in_degree(self) -> np.ndarray:
        """γ_i = Σ_j a_ij, shape (N,)."""
        return np.asarray(self.adjacency.sum(axis=1)).ravel()

    @cached_property
    def laplacian(self) -> sp.csr_matrix:
        """The agents' rows of the Laplacian, N × (N+1): diag(γ) − A (V's own row, all zero, omitted)."""
        import scipy.sparse as sp

        n = self.n
        diag = sp.diags(self.in_degree, 0, shape=(n, n + 1))
        return sp.csr_matrix(diag - self.adjacency)

    @cached_property
    def leader_laplacian(self) -> sp.csr_matrix:
        """The Laplacian's rows of the leaders only (the followers' rows zero): the rows offsets enter."""
        import scipy.sparse as sp

        keep = sp.diags(np.array(self.is_leader, float))
        return sp.csr_matrix(keep @ self.laplacian)

    def errors(
        self,
        p: np.ndarray,
        v: np.ndarray,
        h_hat: np.ndarray,
        h_hat_dot: np.ndarray | None = None,
        shared: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """(ξ, ζ), each (N, 3), of eqs. (3)–(6) over the whole graph.

        ``p``, ``v``: (N+1, 3) with the virtual leader last; ``h_hat``: (N+1, 3) scaled offsets ĥ with
        zero rows for followers and the virtual leader. ``h_hat_dot``: their rate ṡ ∘ h while s changes;
        it enters ζ as Σ a_ij (v_i − v_j − δ̂̇_ij), the term the paper omits (docs/theory.md §3.4, item 4).
        ``shared``: the (p_j, v_j), (N+1, 3), each agent hears of its in-neighbours when that is not
        their own state (the forecasts of lockstep's pipelined tick, docs/theory.md §9): then
        ξ_i = γ_i p_i − Σ_j a_ij p_j − (ĥ terms), and so for ζ_i.
        """
        if shared is None:
            xi, zeta = self.laplacian @ p, self.laplacian @ v
        else:
            gamma = self.in_degree[:, None]
            xi = gamma * p[: self.n] - self.adjacency @ shared[0]
            zeta = gamma * v[: self.n] - self.adjacency @ shared[1]
        xi = xi - self.leader_laplacian @ h_hat
        if h_hat_dot is not None:
            zeta = zeta - self.leader_laplacian @ h_hat_dot
        return xi, zeta

    def in_neighbours(self, i: int) -> list[tuple[int, float]]:
        """N_i as (j, a_ij) pairs, j = N for the virtual leader."""
        weight: dict[int, float] = {}
        for src, dst, w in self.edges:  # the row of A, built without scipy (an agent needs only its own)
            if dst == i:
                weight[src] = weight.get(src, 0.0) + w
        return sorted(weight.items())

    @cached_property
    def leader_index(self) -> np.ndarray:
        return np.flatnonzero(np.array(self.is_leader, bool))

    @cached_property
    def follower_index(self) -> np.ndarray:
        return np.flatnonzero(~np.array(self.is_leader, bool))

    def partition(self) -> Partition:
        """The blocks of eq. (2) (dense)."""
        L = self.laplacian.toarray()
        f, ld, v = self.follower_index, self.leader_index, self.n
        return Partition(
            L_ff=L[np.ix_(f, f)],
            L_fl=L[np.ix_(f, ld)],
            L_fv=L[f, v],
            L_lf=L[np.ix_(ld, f)],
            L_ll=L[np.ix_(ld, ld)],
            L_lv=L[ld, v],
        )

    def reachable_from(self, roots: list[int]) -> set[int]:
        """Nodes with a directed path from any of ``roots`` (the roots included)."""
        out: dict[int, list[int]] = {}
        for src, dst, _ in self.edges:
            out.setdefault(src, []).append(dst)
        seen = set(roots)
        queue = deque(roots)
        while queue:
            k = queue.popleft()
            for nxt in out.get(k, []):
                if nxt not in seen:
                    seen.add(nxt)
                    queue.append(nxt)
        return seen


@dataclass(frozen=True)
class Partition:
    """The Laplacian blocks of eq. (2); ``L_fv`` and ``L_lf`` must be zero under Assumption 1."""

    L_ff: np.ndarray
    L_fl: np.ndarray
    L_fv: np.ndarray
    L_lf: np.ndarray
    L_ll: np.ndarray
    L_lv: np.ndarray


def assumption1_violations(topo: Topology) -> list[str]:
    """Every way the graph breaks Assumption 1, one line each, in clause order:

    1. a directed spanning tree rooted at the virtual leader (every leader reachable from V);
    2. each leader's in-neighbours are only V and leaders; followers do not hear V (L_fv = 0 in eq. 2);
    3. every follower is reachable from at least one leader.
    """
    lines: list[str] = []
    n = topo.n
    from_v = topo.reachable_from([n])
    for k in topo.leader_index:
        if k not in from_v:
            lines.append(
                f"Assumption 1 (spanning tree): leader {topo.names[k]} is not reachable from the "
                "virtual leader V"
            )
    for src, dst, _ in topo.edges:
        if topo.is_leader[dst] and src < n and not topo.is_leader[src]:
            lines.append(
                f"Assumption 1 (leader in-neighbours): leader {topo.names[dst]} hears follower "
                f"{topo.names[src]} (edge {topo.names[src]} -> {topo.names[dst]}); a leader may hear "
                "only V and leaders"
            )
        if not topo.is_leader[dst] and src == n:
            lines.append(
                f"Assumption 1 (eq. 2, L_fv = 0): follower {topo.names[dst]} hears the virtual leader "
                f"(edge V -> {topo.names[dst]}); followers hear only leaders and followers"
            )
    from_leaders = topo.reachable_from([int(k) for k in topo.leader_index])
    for k in topo.follower_index:
        if k not in from_leaders:
            lines.append(
                f"Assumption 1 (containment): follower {topo.names[k]} is not reachable from any leader"
            )
    return lines


@dataclass(frozen=True)
class Analysis:
    """What ``fcswarm check`` reports about a graph that satisfies Assumption 1."""

    partition: Partition
    lemma1: np.ndarray
    """−L_ll⁻¹ L_lv, which Lemma 1 says is the all-ones vector."""
    W: np.ndarray
    """Containment weights W = −L_ff⁻¹ L_fl, shape (M, N−M)."""
    follower_targets: np.ndarray
    """Each follower's target relative to V once the leaders are in formation: Σ_j W_kj h_j, (M, 3)."""
    min_target_spacing: float
    """Smallest distance between any two formation targets (leaders' h_i and followers' targets)."""
    closest_pair: tuple[str, str]


def analyse(s: Scenario, tol: float = 1e-9) -> Analysis:
    """Check Assumption 1, the non-singularity of L_ll and L_ff, Lemma 1, W ≥ 0 with unit row sums and
    the spacing of the formation targets. Raises :class:`TopologyError` listing every violation.

    Cheap checks come first: the number of agents (a :class:`~fcswarm.errors.ScenarioError` beyond
    :data:`~fcswarm.config.scenario.MAX_AGENTS`, whoever built the scenario), then Assumption 1 (graph
    searches, O(N + E)); only a graph that passes both reaches the dense O(N³) condition numbers and
    solves."""
    if len(s.agents) > MAX_AGENTS:
        raise ScenarioError(
            f"agents: {len(s.agents)} agents, more than the {MAX_AGENTS} whose graph can be checked "
            "(dense O(N^3) factorisations)"
        )
    topo = Topology.from_scenario(s)
    violations = assumption1_violations(topo)
    if violations:
        raise TopologyError(violations)
    part = topo.partition()
    problems: list[str] = []
    for block, label in ((part.L_ll, "L_ll"), (part.L_ff, "L_ff")):
        cond = np.linalg.cond(block) if block.size else 1.0
        if not cond <= 1e12:  # NaN too
            problems.append(f"{label} is singular (condition number {cond:.3g})")
    if problems:
        raise TopologyError(problems)
    lemma1 = -np.linalg.solve(part.L_ll, part.L_lv)
    if not np.allclose(lemma1, 1.0, atol=1e-9):
        worst = int(np.argmax(np.abs(lemma1 - 1)))
        problems.append(
            f"Lemma 1: -L_ll^-1 L_lv is {lemma1[worst]:.6g} for leader "
            f"{topo.names[topo.leader_index[worst]]}, not 1"
        )
    n_f = len(topo.follower_index)
    W = -np.linalg.solve(part.L_ff, part.L_fl) if n_f else np.zeros((0, len(topo.leader_index)))
    for r, k in enumerate(topo.follower_index):
        if W.size and W[r].min() < -tol:
            problems.append(f"containment weights: W has a negative entry for follower {topo.names[k]}")
        if W.size and abs(W[r].sum() - 1) > 1e-9:
            problems.append(
                f"containment weights: W row of follower {topo.names[k]} sums to {W[r].sum():.6g}, not 1"
            )
    offsets = np.array([a.offset for a in s.leaders], float)
    targets = W @ offsets if n_f else np.zeros((0, 3))
    points = np.vstack([offsets, targets])
    labels = [a.name for a in s.leaders] + [a.name for a in s.followers]
    spacing, pair = _closest_pair(points, labels)
    if spacing < s.checks.min_target_spacing:
        problems.append(
            f"target spacing: {pair[0]} and {pair[1]} would be {spacing:.3f} m apart in formation, "
            f"less than checks.min_target_spacing = {s.checks.min_target_spacing} m"
        )
    if problems:
        raise TopologyError(problems)
    return Analysis(part, lemma1, W, targets, spacing, pair)


def _closest_pair(points: np.ndarray, labels: list[str]) -> tuple[float, tuple[str, str]]:
    if len(points) < 2:
        return float("inf"), ("", "")
    d = np.linalg.norm(points[:, None, :] - points[None, :, :], axis=-1)
    d[np.diag_indices_from(d)] = np.inf
    a, b = np.unravel_index(int(np.argmin(d)), d.shape)
    return float(d[a, b]), (labels[a], labels[b])
