"""Inter-agent collision avoidance: a reciprocal control-barrier-function filter on u_i (docs/theory.md §8).

Beyond the paper: its laws (eqs. 15, 23) have no inter-agent term, and agents cross one another on the way
to their targets. The filter changes u_i as little as possible so that every pair of agents can still stop
before they come closer than ``distance``, on the double integrator of eq. (1) with the bounds ‖u_i‖ ≤
u_max and ‖v_i‖ ≤ v_max. For agent i and another agent j it hears of (within ``radius``), with
d = ‖p_i − p_j‖, n = (p_i − p_j)/d, Δv = v_i − v_j and closing speed c = −n·Δv:

    h_ij = √(4 a (d − D)) − c                                    (the barrier)

is non-negative exactly when the pair, each braking at ``braking`` = a along n, stops before d = D. The
condition ḣ_ij ≥ −κ h_ij (``gain`` = κ) is linear in the two commands,

    n·(u_i − u_j) ≥ b_ij = −κ h_ij + 2 a c / √(4 a (d − D)) − (‖Δv‖² − c²)/d,

and each agent takes half of it: n·u_i ≥ b_ij / 2 (agent j, whose n is −n, takes the other half). On the
boundary h_ij = 0 the demand is b_ij/2 ≤ a, so a pair alone is always feasible when a ≤ u_max. D is the
scenario's distance plus the distance the pair closes in one tick at full speed (2 v dt, with v = v_max, or
the fastest agent's speed without a speed bound): a command is held for a whole tick. The barrier only
protects a pair that comes into view still able to stop, so agents are considered out to
max(``radius``, D + v²/a): two agents closing at 2v from there have h ≥ 0.

The filter is the projection of the limited command onto {n_k·u ≥ β_k for every pair} ∩ {‖u‖ ≤ u_max} ∩
{‖v + u dt‖ ≤ v_max}: the projection onto a single missed half-space when that lies in every other set,
else Dykstra's alternating projections. A command that already satisfies every pair's
half-space is returned unchanged, so with nobody near the trajectory is that of the law alone. When the
sets do not intersect (squeezed between several agents), the speed bound is dropped first; if that is
still empty, the agent pushes away from the pairs that demand most at u_max.

Pure numpy, no I/O: the reference runner calls :func:`swarm` for all agents at once, an agent process
:func:`filtered` for itself.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from fcswarm.config.scenario import BEAM_DIRECTIONS, Safety
from fcswarm.graph import proximity

ITERATIONS = 200
"""Dykstra iterations at most (they stop earlier once the command moves less than 1e-12 m/s²)."""
TOLERANCE = 1e-6
"""How far [m/s²] a projected command may miss a bound and still count as inside it."""


@dataclass(frozen=True)
class Avoidance:
    """The filter's parameters (scenario ``[safety]``, ``avoid_*``)."""

    distance: float
    """D [m]: the closest two agents' centres may come."""
    radius: float
    """Agents farther than this [m] are not considered."""
    braking: float
    """a [m/s²]: the deceleration each agent of a pair keeps in reserve for the other."""
    gain: float
    """κ [1/s] of ḣ ≥ −κ h: how fast the filter lets a pair approach its boundary."""
    wall: float = 0.0
    """D_w [m]: the closest a leader's centre may come to a surface its own beams see (0: no walls)."""

    @classmethod
    def of(cls, safety: Safety) -> Avoidance | None:
        """The filter a scenario's ``[safety]`` section asks for, ``None`` when it is off."""
        if not safety.avoidance:
            return None
        return cls(
            safety.avoid_distance,
            safety.avoid_radius,
            safety.avoid_braking,
            safety.avoid_gain,
            safety.avoid_wall,
        )


_NONE = (np.zeros((0, 3)), np.zeros(0))
"""No half-space: (normals (0, 3), bounds (0,))."""


class Walls:
    """What one leader's beams last saw, for the wall barriers: per beam, the reading and where the
    leader was. Between sensor samples a surface is taken to be a plane across the beam, so the distance
    along beam b from position p is r − b·(p − p_seen). Pure numpy, fed the readings its owner hears."""

    def __init__(self, beams: tuple[str, ...]) -> None:
        self.beams = beams
        self.directions = np.array([BEAM_DIRECTIONS[b] for b in beams], float).reshape(-1, 3)
        self.reading = np.full(len(beams), np.inf)
        self.origin = np.zeros((len(beams), 3))

    def see(self, p: np.ndarray, readings: dict[str, float | None]) -> None:
        """A sensor sample: ``readings`` (beam → distance [m], ``None``: nothing in range) taken at p."""
        for j, b in enumerate(self.beams):
            r = readings.get(b)
            self.reading[j] = np.inf if r is None else r
            self.origin[j] = p

    def constraints(
        self, p: np.ndarray, v: np.ndarray, av: Avoidance, fastest: float, dt: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """The half-spaces n·u ≥ β keeping the leader at p, v able to stop D_w (plus a tick at full speed)
        short of every surface seen within reach: with r the distance along beam b, c = b·v the closing
        speed and a the braking reserve (all of it: a wall does not brake), h = √(2a(r − D_w)) − c and
        ḣ ≥ −κh give (−b)·u ≥ a c/√(2a(r − D_w)) − κ h."""
        if av.wall <= 0:
            return _NONE
        margin = fastest * dt
        reach = av.wall + margin + fastest * fastest / (2.0 * av.braking) + av.radius
        r = self.reading - ((p[None, :] - self.origin) * self.directions).sum(axis=1)
        seen = r < reach
        if not seen.any():
            return _NONE
        b, r = self.directions[seen], r[seen]
        c = (b * v[None, :]).sum(axis=1)
        gap = r - (av.wall + margin)
        root = np.sqrt(2.0 * av.braking * np.maximum(gap, 1e-12))
        bound = av.braking * c / root - av.gain * (root - c)
        return -b, np.where(gap > 0.0, bound, av.braking)  # inside D_w already: back off at the reserve


def _half_spaces(
    rel: np.ndarray, dv: np.ndarray, av: Avoidance, margin: float
) -> tuple[np.ndarray, np.ndarray]:
    """For pairs with relative positions ``rel`` = p_i − p_j and velocities ``dv`` = v_i − v_j (…, 3):
    the normals n (…, 3) and bounds β = b_ij / 2 (…) of agent i's half-spaces n·u_i ≥ β."""
    d = np.linalg.norm(rel, axis=-1)
    n = rel / np.maximum(d, 1e-9)[..., None]
    c = -(n * dv).sum(axis=-1)
    gap = d - (av.distance + margin)
    root = np.sqrt(4.0 * av.braking * np.maximum(gap, 1e-12))
    h = root - c
    tangential = np.maximum((dv * dv).sum(axis=-1) - c * c, 0.0) / np.maximum(d, 1e-9)
    b = -av.gain * h + 2.0 * av.braking * c / root - tangential
    # inside D already: push apart as hard as the reserve allows
    return n, np.where(gap > 0.0, 0.5 * b, av.braking)


def reach(av: Avoidance, fastest: float, dt: float) -> tuple[float, float]:
    """:func:`fcswarm.graph.proximity.reach` of the filter ``av``: (how far other agents are considered
    [m], the margin added to D [m]) when no agent is faster than ``fastest`` [m/s]."""
    return proximity.reach(av.distance, av.radius, av.braking, fastest, dt)


def constraints(
    p: np.ndarray,
    v: np.ndarray,
    p_others: np.ndarray,
    v_others: np.ndarray,
    av: Avoidance,
    fastest: float,
    dt: float,
) -> tuple[np.ndarray, np.ndarray]:
    """The half-spaces n_k·u ≥ β_k agent i's command must lie in, one per other agent within
    :func:`reach`: (normals (m, 3), bounds (m,)). ``fastest``: a bound on every agent's speed [m/s]."""
    radius, margin = reach(av, fastest, dt)
    rel = p[None, :] - np.asarray(p_others, float).reshape(-1, 3)
    near = np.linalg.norm(rel, axis=1) < radius
    dv = v[None, :] - np.asarray(v_others, float).reshape(-1, 3)
    return _half_spaces(rel[near], dv[near], av, margin)


Ball = tuple[np.ndarray, float]
"""A ball ‖x − centre‖ ≤ radius: (centre, radius)."""


def _project(u: np.ndarray, normals: np.ndarray, bounds: np.ndarray, balls: list[Ball]) -> np.ndarray:
    """Dykstra's projection of u onto the intersection of the half-spaces n_k·x ≥ β_k and the balls
    ‖x − centre‖ ≤ radius (plain floats: a few sets of 3-vectors, where numpy's per-call cost dominates)."""
    halves = [(tuple(map(float, n)), float(b)) for n, b in zip(normals, bounds, strict=True)]
    spheres = [(tuple(map(float, c)), float(r)) for c, r in balls]
    x0, x1, x2 = (float(c) for c in u)
    incr = [[0.0, 0.0, 0.0] for _ in range(len(halves) + len(spheres))]
    for _ in range(ITERATIONS):
        b0, b1, b2 = x0, x1, x2
        for s, inc in enumerate(incr):
            y0, y1, y2 = x0 + inc[0], x1 + inc[1], x2 + inc[2]
            if s < len(halves):
                (n0, n1, n2), beta = halves[s]
                short = beta - (n0 * y0 + n1 * y1 + n2 * y2)
                z0, z1, z2 = (
                    (y0 + short * n0, y1 + short * n1, y2 + short * n2) if short > 0 else (y0, y1, y2)
                )
            else:
                (c0, c1, c2), radius = spheres[s - len(halves)]
                o0, o1, o2 = y0 - c0, y1 - c1, y2 - c2
                norm = math.sqrt(o0 * o0 + o1 * o1 + o2 * o2)
                if norm > radius:
                    f = radius / norm
                    z0, z1, z2 = c0 + o0 * f, c1 + o1 * f, c2 + o2 * f
                else:
                    z0, z1, z2 = y0, y1, y2
            inc[0], inc[1], inc[2] = y0 - z0, y1 - z1, y2 - z2
            x0, x1, x2 = z0, z1, z2
        if max(abs(x0 - b0), abs(x1 - b1), abs(x2 - b2)) < 1e-12:
            break
    return np.array([x0, x1, x2])


def _inside(x: np.ndarray, normals: np.ndarray, bounds: np.ndarray, balls: list[Ball]) -> bool:
    if len(bounds) and float((normals @ x - bounds).min()) < -TOLERANCE:
        return False
    # relative to a ball's radius where that is larger: the speed bound is a ball of radius v_max/dt
    return all(float(np.linalg.norm(x - c)) <= r + max(TOLERANCE, TOLERANCE * r) for c, r in balls)


def filtered(
    u: np.ndarray,
    v: np.ndarray,
    normals: np.ndarray,
    bounds: np.ndarray,
    dt: float,
    u_max: float,
    v_max: float,
) -> tuple[np.ndarray, bool]:
    """The command closest to ``u`` (already limited) inside every pair's half-space and the bounds on
    ‖u‖ and ‖v + u dt‖; returns (command, whether the filter changed it)."""
    if len(bounds) == 0 or float((normals @ u - bounds).min()) >= 0.0:
        return u, False
    command_ball = [(np.zeros(3), u_max)] if math.isfinite(u_max) else []
    speed_ball = [(-v / dt, v_max / dt)] if math.isfinite(v_max) else []
    missed = np.flatnonzero(normals @ u < bounds)
    for balls in (command_ball + speed_ball, command_ball):
        # the projection onto one missed half-space, when it lies in every other set, is the projection
        # onto the intersection (the closest point of a superset that lies in the set): the usual case
        for k in missed:
            x = u + (bounds[k] - float(normals[k] @ u)) * normals[k]
            if _inside(x, normals, bounds, balls):
                return x, True
        x = _project(u, normals, bounds, balls)
        if _inside(x, normals, bounds, balls):
            return x, True
    # no command satisfies every pair: push away from the most demanding ones as hard as allowed
    short = np.maximum(bounds - normals @ u, 0.0)
    away = (short[:, None] * normals).sum(axis=0)
    size = float(np.linalg.norm(away))
    push = u_max if math.isfinite(u_max) else float(short.max())
    return (away / size * push if size > 0 else u), True


def swarm(
    u: np.ndarray,
    p: np.ndarray,
    v: np.ndarray,
    av: Avoidance,
    dt: float,
    u_max: float,
    v_max: float,
    walls: Sequence[Walls | None] = (),
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`filtered` for every agent, each hearing all others at their states ``p``, ``v`` (N, 3), and
    each leader with ``walls`` also kept off the surfaces its beams saw: returns (commands (N, 3), which
    agents' commands the filter changed (N,)). The half-spaces of all pairs are evaluated at once; each
    agent with another or a wall near then goes through :func:`filtered` with its pairs' half-spaces
    first and its walls' after, as :func:`command` orders them in an agent process, bit for bit; it
    projects only a command that leaves one of them."""
    out = np.array(u, float, copy=True)
    acted = np.zeros(len(p), bool)
    fastest = v_max if math.isfinite(v_max) else float(np.linalg.norm(v, axis=1).max(initial=0.0))
    radius, margin = reach(av, fastest, dt)
    rel = p[:, None, :] - p[None, :, :]
    near = np.linalg.norm(rel, axis=-1) < radius
    np.fill_diagonal(near, False)
    pairs = _half_spaces(rel, v[:, None, :] - v[None, :, :], av, margin) if near.any() else None
    for i in range(len(p)):
        mine = walls[i] if i < len(walls) else None
        n_w, b_w = mine.constraints(p[i], v[i], av, fastest, dt) if mine is not None else _NONE
        n_p, b_p = (pairs[0][i, near[i]], pairs[1][i, near[i]]) if pairs is not None else _NONE
        if len(b_p) or len(b_w):
            n_i, b_i = np.concatenate([n_p, n_w]), np.concatenate([b_p, b_w])
            out[i], acted[i] = filtered(out[i], v[i], n_i, b_i, dt, u_max, v_max)
    return out, acted


def command(
    u: np.ndarray,
    p: np.ndarray,
    v: np.ndarray,
    p_others: np.ndarray,
    v_others: np.ndarray,
    walls: Walls | None,
    av: Avoidance,
    dt: float,
    u_max: float,
    v_max: float,
) -> tuple[np.ndarray, bool]:
    """One agent's filtered command (an agent process; ``v_max`` finite): the other agents it hears at
    ``p_others``, ``v_others`` (m, 3) and, for a leader, the surfaces its beams saw (``walls``)."""
    normals, bounds = constraints(p, v, p_others, v_others, av, v_max, dt)
    if walls is not None:
        n_w, b_w = walls.constraints(p, v, av, v_max, dt)
        normals, bounds = np.concatenate([normals, n_w]), np.concatenate([bounds, b_w])
    return filtered(u, v, normals, bounds, dt, u_max, v_max)
