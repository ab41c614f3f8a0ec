"""The distributed formation-containment protocol: errors of eqs. (3)–(6) and commands of eqs. (15)/(23).

Two forms of the same maths, tested equal on random inputs:

- :func:`local_errors` and :func:`local_command` are what one agent computes from its own state and its
  in-neighbours' shared states (what an agent process calls every tick);
- :class:`SwarmOperator` evaluates all agents at once with the sparse Laplacian (what the reference runner
  calls), and can solve the algebraic loop of the acceleration feed-forward exactly.

Symbols (all 3-vectors per agent, world frame ENU, SI units):

- p_i, v_i [m, m/s]: position and velocity of agent i; p_{N+1}, v_{N+1}: the virtual leader's;
- ĥ_i = s ∘ h_i [m]: leader i's formation offset scaled by s (eq. 39); δ̂_ij = ĥ_i − ĥ_j (eq. 8), with
  ĥ_{N+1} = 0. Followers have no offset and use δ = 0 (eq. 4);
- ξ_i = Σ_j a_ij (p_i − p_j − δ̂_ij) (eqs. 3, 4), ζ_i = Σ_j a_ij (v_i − v_j) (eqs. 5, 6);
- u_i = (1/γ_i) (−k1 ξ_i − k2 ζ_i + Σ_j a_ij v̇_j) (eq. 15 with k1 = kp, k2 = kv; eq. 23 with
  k1 = k2 = α + βμ̇/μ), γ_i = Σ_j a_ij.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import TYPE_CHECKING, Any

import numpy as np

from fcswarm.graph.topology import Topology
from fcswarm.protocol.limits import saturate

if TYPE_CHECKING:  # the whole-swarm operator loads scipy when it is built; an agent process never does
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla


def local_errors(
    p_i: np.ndarray,
    v_i: np.ndarray,
    p_nb: np.ndarray,
    v_nb: np.ndarray,
    weights: np.ndarray,
    delta: np.ndarray | None = None,
    delta_dot: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """ξ_i and ζ_i of eqs. (3)–(6) for one agent.

    ``p_nb``, ``v_nb``: (n, 3) states of the n in-neighbours; ``weights``: (n,) a_ij; ``delta``: (n, 3)
    the scaled offsets δ̂_ij = ĥ_i − ĥ_j for a leader, ``None`` (zero) for a follower; ``delta_dot``
    their rate while the scale changes (``None``: constant). Returns two 3-vectors [m, m/s].
    """
    w = np.asarray(weights, float)[:, None]
    rel = p_i[None, :] - p_nb
    if delta is not None:
        rel = rel - delta
    vrel = v_i[None, :] - v_nb
    if delta_dot is not None:
        vrel = vrel - delta_dot
    return (w * rel).sum(axis=0), (w * vrel).sum(axis=0)


def local_command(
    xi: np.ndarray,
    zeta: np.ndarray,
    weights: np.ndarray,
    a_nb: np.ndarray,
    k1: float,
    k2: float,
) -> np.ndarray:
    """u_i of eq. (15)/(23): (1/γ_i)(−k1 ξ_i − k2 ζ_i + Σ_j a_ij v̇_j) [m/s²].

    ``a_nb``: (n, 3) the in-neighbours' accelerations v̇_j (for the virtual leader, its reference
    acceleration), ``weights``: (n,) a_ij.
    """
    w = np.asarray(weights, float)
    feedforward = (w[:, None] * a_nb).sum(axis=0)
    u: np.ndarray = (-k1 * xi - k2 * zeta + feedforward) / w.sum()
    return u


def limit_command(u: np.ndarray, v: np.ndarray, dt: float, u_max: float, v_max: float) -> np.ndarray:
    """Saturate commands: ‖u_i‖ ≤ u_max (direction kept), then keep ‖v_i + u_i dt‖ ≤ v_max.

    ``u_max`` is a hard bound: the speed clamp's correction, (v_cap − v)/dt, can be far larger when the
    velocity is already above v_max (a bad estimate), and is saturated again, so it brakes at u_max.
    Works on one agent ((3,) arrays) or many ((N, 3)).
    """

    def bounded(u: np.ndarray) -> np.ndarray:
        return saturate(u, u_max) if np.isfinite(u_max) else u

    u = bounded(np.asarray(u, float))
    if u.shape == (3,) and math.isfinite(v_max):  # one agent: the same steps in float arithmetic
        v_next = v + u * dt
        x, y, z = v_next.tolist()
        speed = math.sqrt(x * x + y * y + z * z)
        return bounded((v_next * (v_max / max(speed, 1e-300)) - v) / dt) if speed > v_max else u
    if np.isfinite(v_max):
        v_next = v + u * dt
        speed = np.linalg.norm(v_next, axis=-1, keepdims=True)
        over = speed > v_max
        if np.any(over):
            capped = v_next * (v_max / np.maximum(speed, 1e-300))
            u = bounded(np.where(over, (capped - v) / dt, u))
    return u


def fence_command(
    u: np.ndarray, p: np.ndarray, v: np.ndarray, low: Any, high: Any, kp: float, kv: float
) -> tuple[np.ndarray, bool]:
    """The geofence (scenario ``[safety]``): outside the box [low, high] the command u is replaced by a
    brake back towards the nearest point inside, -kp (p - clip(p)) - kv v; inside (or with no fence) u is
    kept. Returns (command, whether the fence acted). Apply :func:`limit_command` after it."""
    if low is None or high is None:
        return u, False
    if all(lo <= c <= hi for c, lo, hi in zip(p.tolist(), low, high, strict=True)):  # inside: no numpy
        return u, False
    inside = np.clip(p, low, high)
    if np.array_equal(inside, p):
        return u, False
    return -kp * (p - inside) - kv * v, True


def scaled_offsets(h: np.ndarray, s: np.ndarray) -> np.ndarray:
    """ĥ = s ∘ h of eq. (39) for offsets h (…, 3) and scaling vector s = [s_x, s_y, s_z]."""
    return np.asarray(h, float) * np.asarray(s, float)  # type: ignore[no-any-return]


@dataclass(frozen=True, eq=False)
class SwarmOperator:
    """All agents' errors and commands at once, from the sparse Laplacian of a :class:`Topology`.

    States are stacked as (N+1, 3) arrays whose last row is the virtual leader (node N+1).
    """

    topology: Topology

    @cached_property
    def _L(self) -> sp.csr_matrix:
        return self.topology.laplacian

    @cached_property
    def _A(self) -> sp.csr_matrix:
        return self.topology.adjacency

    @cached_property
    def _gamma(self) -> np.ndarray:
        return self.topology.in_degree[:, None]

    @cached_property
    def _lu(self) -> spla.SuperLU:
        import scipy.sparse as sp
        import scipy.sparse.linalg as spla

        n = self.topology.n
        # L_NN is a non-singular M-matrix (Assumption 1), so diagonal pivots are stable; a symmetric
        # fill-reducing order on its nearly symmetric pattern halves the factor's size.
        return spla.splu(
            sp.csc_matrix(self._L[:, :n]),
            permc_spec="MMD_AT_PLUS_A",
            diag_pivot_thresh=0.0,
            options={"SymmetricMode": True},
        )

    def errors(
        self,
        p: np.ndarray,
        v: np.ndarray,
        h_hat: np.ndarray,
        h_hat_dot: np.ndarray | None = None,
        shared: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """(ξ, ζ), each (N, 3), of eqs. (3)–(6): :meth:`fcswarm.graph.topology.Topology.errors`."""
        return self.topology.errors(p, v, h_hat, h_hat_dot, shared)

    def commands(
        self, xi: np.ndarray, zeta: np.ndarray, accel: np.ndarray, k1: float, k2: float
    ) -> np.ndarray:
        """u (N, 3) of eq. (15)/(23) with given neighbour accelerations ``accel`` (N+1, 3), e.g. the
        previous tick's (``delayed`` feedback)."""
        u: np.ndarray = (-k1 * xi - k2 * zeta + self._A @ accel) / self._gamma
        return u

    def commands_solved(
        self, xi: np.ndarray, zeta: np.ndarray, a_virtual: np.ndarray, k1: float, k2: float
    ) -> np.ndarray:
        """u (N, 3) of eq. (15)/(23) with the feed-forward v̇_j = u_j of the same instant: the algebraic
        loop γ_i u_i − Σ_j a_ij u_j = −k1 ξ_i − k2 ζ_i + a_{i,N+1} v̇_{N+1}, i.e. L_NN u = rhs, solved
        exactly (docs/theory.md §3.4; L_NN is the agents' block of eq. (2), non-singular under Assumption 1).
        """
        n = self.topology.n
        rhs = -k1 * xi - k2 * zeta + self._A[:, n].toarray() * np.asarray(a_virtual)[None, :]
        return np.asarray(self._lu.solve(np.ascontiguousarray(rhs)))


class SettlingError:
    """The formation error a leader reports to the planner: ξ_i through a first-order low-pass of time
    constant ``tau`` [s], ‖ξ̄_i‖, so the planner's settled gate (Algorithm 2) sees the tracking error
    and not one tick's measurement noise. White noise of std σ per axis leaves about σ·√(dt/2τ) in ξ̄
    instead of σ (docs/sensing.md §3). ``tau`` = 0: the raw ‖ξ_i‖. Works on one agent's (3,) or a
    swarm's (N, 3) errors."""

    def __init__(self, dt: float, tau: float) -> None:
        self.alpha = 1.0 if tau <= 0 else 1.0 - math.exp(-dt / tau)
        self.mean: np.ndarray | None = None

    def update(self, xi: np.ndarray) -> np.ndarray:
        """Take this tick's ξ; returns ‖ξ̄‖ (a 0-d array for one agent, (N,) for a swarm)."""
        xi = np.asarray(xi, float)
        self.mean = xi.copy() if self.mean is None else self.mean + self.alpha * (xi - self.mean)
        return np.asarray(np.linalg.norm(self.mean, axis=-1))
