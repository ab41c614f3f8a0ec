"""The motion planner of Sec. III-D: Algorithm 2 (choke points), then Algorithm 1 (goal seeking and group
obstacle avoidance), driving the virtual leader from the leaders' range readings only.

fcswarm's readings of the paper's gaps (``docs/planner.md``, docs/design.md §8):

- ρ of eq. (37) is the signed xy-angle from the goal direction to the obstacle direction (the direction
  of ∇U_b, which points at the obstacles), counter-clockwise positive.
- The ``else`` of Algorithm 1 belongs to the outer ``if D ≤ Q*``: beyond Q* the planner seeks (eq. 32).
- The rotated field of eq. (38) is latched once the plain field (35) is trapped, with the rotation
  chosen at entry, and released only when the obstacle point ahead that pushed hardest at entry is
  behind the virtual leader, or nothing is within Q*, so the modes do not chatter. Obstacles behind
  push the team on and never count as a trap. While the rotated field acts and an obstacle is closer
  than r_s, the plain repulsion is added back so the safe region stays clear. Trapped means
  ‖v_ref‖ ≤ P* (the paper's test) or, for traps where the field circles instead of stopping, less than
  ``stall_progress`` toward the goal in the last ``stall_time`` seconds.
- Algorithm 2 runs first. A choke point is detected when, along a lateral axis, leaders on both sides of
  the virtual leader see an obstacle ahead within Q* while the front leader's forward beam reads beyond
  ``d_clear``. The team then stops (v_ref = 0), s of eq. (39) shrinks along the choked axes only while
  every leader's formation error is settled, until no blocked leader sees the obstruction, and then by
  ``margin`` more. The team passes; once the obstruction is behind the formation and the leaders'
  lateral beams are clear and no obstacle point is within Q*, s grows back to 1.
- Distances to obstacle points are measured in the formation's scaled frame, (p_o − p)/s, so the safe
  radius r_s of Assumption 2 scales with s and a shrunk formation meets the choke's walls as a full-size
  one would meet walls 1/s further away.
- A level beam (front, back, left, right) measures how far an obstacle is, not how tall: its point is
  taken at V's height, so it pushes V only sideways (:class:`planner.obstacle_map.ObstacleMap`). Taken
  at the leader's height, it pushes V down whenever the leaders fly above V, and the team follows V
  down. In a run through the emulated Crazyflies where the leaders swung 0.2 m above and below V, V sank
  from 0.8 m to 0.3 m in the choke. Up and down beams keep their points.
- ‖v_ref‖ is capped at ``v_max`` and its change rate-limited to ``a_max``; a_ref = dv_ref/dt is what the
  leaders feed forward.

Beyond the paper, ``planner.mode = "route"`` (the default; docs/planner.md §7) puts
:class:`planner.route.Route` above both algorithms: they head for its aim instead of the goal, the
repulsion reaches ``route_repulsion`` instead of Q*, the rotated field is not used, and with no route the
planner holds (mode ``hold``). ``"paper"`` keeps Algorithms 1 and 2 alone.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from fcswarm.config.scenario import BEAM_DIRECTIONS, Scenario
from planner import potentials
from planner.obstacle_map import ObstacleMap
from planner.route import Route
from planner.virtual_leader import LeaderReport, Reference

BEAMS = BEAM_DIRECTIONS

LATERAL_BEAMS = {0: ("front", "back"), 1: ("left", "right"), 2: ("up", "down")}


def detections(report: LeaderReport) -> tuple[np.ndarray, np.ndarray]:
    """World points p_i + r·e_beam of a leader's readings (n, 3), and which came from a level beam (front,
    back, left, right: not up or down); beams that saw nothing give none."""
    seen = [(beam, r) for beam, r in report.ranges.items() if r is not None]
    pts = [report.position + r * np.array(BEAMS[beam]) for beam, r in seen]
    return np.array(pts).reshape(-1, 3), np.array([BEAMS[beam][2] == 0.0 for beam, _ in seen], bool)


class Planner:
    """The virtual leader (node N+1). Call :meth:`step` every control tick; pass the leaders' reports when
    a new sensor sample is in. Read :attr:`reference`, :attr:`scale`, :attr:`scale_rate`, :attr:`mode`."""

    def __init__(self, s: Scenario) -> None:
        if s.goal is None:
            raise ValueError("the planner needs a goal")
        self.cfg = s.planner
        self.goal = np.array(s.goal.position, float)
        self.radius = s.bodies.radius
        p0 = np.array(s.virtual_leader.position, float)
        self.reference = Reference(0.0, p0, np.array(s.virtual_leader.velocity, float), np.zeros(3))
        self.scale = np.ones(3)
        self.scale_rate = np.zeros(3)
        self.map = ObstacleMap(self.cfg.map_cell, self.cfg.map_expiry)
        self.offsets = {a.name: np.array(a.offset, float) for a in s.leaders if a.offset is not None}
        self._max_offset = np.max(np.abs(np.array(list(self.offsets.values()))), axis=0)
        self.sensor_range = s.sensors.range
        self._level_beams = [b for b in ("front", "back", "left", "right") if b in s.sensors.beams]
        self._level_directions = np.array([BEAMS[b] for b in self._level_beams]).reshape(-1, 3)
        self.route = self._route(s, p0) if self.cfg.mode == "route" else None
        self.aim = self.goal  # where Algorithm 1 heads: the goal, or the route's next point
        self._aim_final = True
        self.mode = "seek"
        self.events: list[dict[str, object]] = [{"t": 0.0, "mode": "seek", "note": "start"}]
        self._reports: dict[str, LeaderReport] = {}
        self._rotation: np.ndarray | None = None
        self._escape_point = np.zeros(3)
        self._axes: tuple[int, ...] = ()
        self._blocked: set[str] = set()
        self._choke_points = np.zeros((0, 3))
        self._shrink_target = np.full(3, self.cfg.s_min)
        self._cleared = False
        self._passing = False
        self._suppress_until = -np.inf
        self._progress: deque[tuple[float, float]] = deque()
        self._gate_open = False
        self._gate_relaxed = False
        self._shut_since: float | None = None
        self.switches = 0

    def _route(self, s: Scenario, p0: np.ndarray) -> Route:
        """The route layer: V needs the shrunk formation's half-width plus a body (and half a cell, for
        the grid) of clearance to pass at all, and keeps r_s (Assumption 2) where it can
        (docs/planner.md §7.2)."""
        cfg = self.cfg
        half = float(self._max_offset[:2].max())
        return Route(
            self.goal,
            p0,
            cell=cfg.route_cell,
            margin=cfg.route_margin,
            passable=cfg.s_min * half + self.radius + 0.5 * cfg.route_cell,
            comfortable=cfg.r_s,
            lookahead=cfg.route_lookahead,
            period=cfg.route_period,
        )

    # -- geometry helpers --------------------------------------------------------------------------------

    def _direction(self, p: np.ndarray) -> np.ndarray:
        d = self.aim - p
        d[2] = 0.0
        n = float(np.linalg.norm(d))
        return d / n if n > 1e-9 else np.array([1.0, 0.0, 0.0])

    def _forward_beam(self, d: np.ndarray) -> str:
        return max(("front", "back", "left", "right"), key=lambda b: float(np.dot(BEAMS[b], d)))

    def _front_leader(self, d: np.ndarray) -> str:
        return max(self.offsets, key=lambda n: float(np.dot(self.offsets[n], d)))

    def _worst(self) -> tuple[str, float]:
        """The leader with the largest reported (low-passed) formation error, and that error."""
        name = max(self._reports, key=lambda n: self._reports[n].formation_error)
        return name, self._reports[name].formation_error

    def _settled(self) -> bool:
        """Every leader's reported error is below settle_error (twice that once the gate has timed out),
        and once open the gate stays open until an error exceeds the limit by ``settle_hysteresis``."""
        if not self._reports:
            return False
        cfg = self.cfg
        limit = cfg.settle_error * (2.0 if self._gate_relaxed else 1.0)
        if self._gate_open:
            limit *= 1.0 + cfg.settle_hysteresis
        self._gate_open = self._worst()[1] < limit
        return self._gate_open

    def _watch_gate(self, t: float) -> None:
        """While the team waits on the settled gate (choke-stop, shrink): a gate shut for longer than
        ``settle_timeout`` is reported in the events with its cause, and opens at twice settle_error from
        then on, until the next choke point is detected (the restore after this one waits on the same
        gate, and the same noise floor would hold it shut)."""
        if self._gate_open or not self._reports:
            self._shut_since = None
            return
        if self._shut_since is None:
            self._shut_since = t
        waited = t - self._shut_since
        if waited > self.cfg.settle_timeout and not self._gate_relaxed:
            name, error = self._worst()
            self._gate_relaxed = True
            self.events.append(
                {
                    "t": round(t, 6),
                    "mode": self.mode,
                    "note": (
                        f"stalled {waited:.1f} s: {name}'s formation error {error:.3f} m stays above "
                        f"settle_error {self.cfg.settle_error} m; the gate opens at "
                        f"{2 * self.cfg.settle_error:g} m from now on"
                    ),
                    "stall": True,
                }
            )

    def _reading(self, name: str, beam: str) -> float | None:
        report = self._reports.get(name)
        return None if report is None else report.ranges.get(beam)

    # -- Algorithm 2 ------------------------------------------------------------------------------------

    def _detect_choke(self, t: float, p: np.ndarray) -> bool:
        """Leaders on both sides of V along a lateral axis see an obstruction ahead; the front leader's
        way is clear."""
        if not self._reports or t < self._suppress_until:
            return False
        d = self._direction(p)
        fwd = self._forward_beam(d)
        front = self._front_leader(d)
        ahead = self._reading(front, fwd)
        if ahead is not None and ahead <= self.cfg.d_clear:
            return False
        blocked = {
            n
            for n in self.offsets
            if n != front and (r := self._reading(n, fwd)) is not None and r <= self.cfg.Q
        }
        axes = []
        for axis in (0, 1, 2):
            if abs(d[axis]) > 0.7:  # the travel axis is not squeezed
                continue
            side = 0.25 * self._max_offset[axis]
            plus = any(self.offsets[n][axis] > side for n in blocked)
            minus = any(self.offsets[n][axis] < -side for n in blocked)
            if side > 0 and plus and minus:
                axes.append(axis)
        if not axes:
            return False
        self._axes = tuple(axes)
        self._blocked = blocked
        self._choke_points = np.array(
            [
                self._reports[n].position + (self._reading(n, fwd) or 0.0) * np.array(BEAMS[fwd])
                for n in blocked
            ]
        )
        self._shrink_target = np.full(3, self.cfg.s_min)
        self._cleared = False
        self._gate_relaxed, self._shut_since = False, None  # a new choke point: the gate's own timer
        return True

    def _shrink(self, t: float, dt: float, p: np.ndarray) -> None:
        """One tick of the shrink phase: s falls along the choked axes while errors are settled."""
        fwd = self._forward_beam(self._direction(p))
        still = {n for n in self._blocked if (r := self._reading(n, fwd)) is not None and r <= self.cfg.Q}
        axes = list(self._axes)
        if not still and not self._cleared:
            self._cleared = True  # the obstruction is out of every blocked beam: now the extra margin
            for a in axes:
                self._shrink_target[a] = max(
                    self.cfg.s_min, self.scale[a] - self.cfg.margin / self._max_offset[a]
                )
        self.scale_rate = np.zeros(3)
        if self._cleared and all(self.scale[a] <= self._shrink_target[a] + 1e-12 for a in axes):
            self._passing = True
            self._set_mode(t, "pass", f"s = {np.round(self.scale, 3).tolist()}")
            return
        if not self._cleared and all(self.scale[a] <= self.cfg.s_min + 1e-12 for a in axes):
            self._suppress_until = t + 10.0
            self._set_mode(t, "seek", f"choke narrower than s_min = {self.cfg.s_min}; giving up on it")
            return
        if self._settled():
            for a in axes:
                new = max(self._shrink_target[a], self.scale[a] - self.cfg.shrink_rate * dt)
                self.scale_rate[a] = (new - self.scale[a]) / dt
                self.scale[a] = new

    def _choke_behind(self, p: np.ndarray) -> bool:
        d = self._direction(p)
        reach = max(abs(float(np.dot(h * self.scale, d))) for h in self.offsets.values())
        behind = (self._choke_points - p) @ d < -(reach + self.radius + self.cfg.margin)
        return bool(np.all(behind))

    def _restore(self, dt: float, p: np.ndarray, points: np.ndarray) -> bool:
        """Grow s back toward 1 while no choke is being passed, the lateral beams are clear, no remembered
        obstacle point is within Q* of V (the formation must not widen into an obstacle it is passing)
        and the formation errors are settled. Returns whether s grew."""
        if self._passing or not np.any(self.scale < 1.0) or not self._lateral_clear() or not self._settled():
            return False
        if (
            len(points)
            and np.linalg.norm((points - p) / np.maximum(self.scale, 1e-6), axis=1).min() <= self.cfg.Q
        ):
            return False
        new = np.minimum(1.0, self.scale + self.cfg.restore_rate * dt)
        self.scale_rate = (new - self.scale) / dt
        self.scale = new
        return True

    def _lateral_clear(self) -> bool:
        axes = self._axes or (1, 2)
        beams = [b for a in axes for b in LATERAL_BEAMS[a]]
        readings = [rep.ranges.get(b) for rep in self._reports.values() for b in beams]
        return all(r is None or r > self.cfg.Q for r in readings)

    # -- Algorithm 1 ------------------------------------------------------------------------------------

    def _algorithm1(self, p: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, str]:
        cfg = self.cfg
        attraction = self._attraction(p)
        s = np.maximum(self.scale, 1e-6)
        points = self._nearest_per_sector(p, points)
        if len(points):
            rel = (points - p) / s
            dist = np.linalg.norm(rel, axis=1)
            D = float(dist.min())
            D_world = float(np.linalg.norm(points - p, axis=1).min())
        else:
            D = D_world = np.inf
        Q = cfg.Q if self.route is None else cfg.route_repulsion
        if D > Q:  # outer if of Algorithm 1 fails: eq. (32)
            self._rotation = None
            return -attraction, "seek"
        grads = potentials.repulsive_gradients(p / s, points / s, cfg.k_b, Q) / s
        if self._passing:
            grads = self._corridor(p, points, grads)
        repulsion = grads.sum(axis=0)
        v35 = -attraction - repulsion
        if self._rotation is not None:
            if float(np.dot(self._escape_point - p, self.aim - p)) < 0:  # the trap is behind: release
                self._rotation = None
                self._progress.clear()
            else:
                return self._escape(attraction, repulsion, min(D, D_world)), "escape"
        if self.route is not None:  # the route leads around what traps the field: no rotated field
            return v35, "avoid"
        ahead = (points - p) @ (self.aim - p) > 0
        if ahead.any() and (np.linalg.norm(v35) <= cfg.P or self._stalled()):  # trapped: eqs. (36)-(38)
            rho = potentials.signed_angle_xy(self.aim - p, repulsion)
            self._rotation = potentials.rotation(rho)
            push = np.where(ahead, np.linalg.norm(grads, axis=1), -1.0)
            self._escape_point = points[int(np.argmax(push))].copy()
            return self._escape(attraction, repulsion, min(D, D_world)), "escape"
        return v35, "avoid"

    def _attraction(self, p: np.ndarray) -> np.ndarray:
        """∇U_a of eq. (31) toward the aim. A route point short of the goal is pulled toward at the cruise
        speed k_a·d_goal, as the goal itself is from beyond d_goal: how near the next route point lies says
        nothing about how far the goal is."""
        cfg = self.cfg
        aim = self.aim
        if self.route is not None and not self._aim_final:
            d = aim - p
            n = float(np.linalg.norm(d))
            if n > 1e-9:
                aim = p + d * (max(n, 2 * cfg.d_goal) / n)
        return potentials.attractive_gradient(p, aim, cfg.k_a, cfg.d_goal)

    def _escape(self, attraction: np.ndarray, repulsion: np.ndarray, D: float) -> np.ndarray:
        """Eq. (38), v_ref = −∇U_a − R∇U_b; inside the safe radius r_s (in the world frame or the scaled
        one, whichever is nearer, so a shrunk formation keeps an absolute margin) the plain repulsion
        −∇U_b is added back. Eq. (38) alone rotates away the push that keeps the safe region clear, and
        sliding along a wall the attraction then draws the formation into it."""
        assert self._rotation is not None
        v: np.ndarray = -attraction - self._rotation @ repulsion
        if self.cfg.r_s > D:
            v = v - repulsion
        return v

    def _nearest_per_sector(self, p: np.ndarray, points: np.ndarray) -> np.ndarray:
        """The nearest map point in each of 16 azimuth × 3 elevation sectors around V (scaled frame).

        Eqs. (33)–(35) sum over obstacles; a beam-sampled wall gives one point per map cell, so summing
        over raw points would make the push grow with how densely a wall was seen. One point per
        direction keeps a wall worth about as much as a pillar seen from the same distance.
        """
        if len(points) == 0:
            return points
        rel = (points - p) / np.maximum(self.scale, 1e-6)
        dist = np.linalg.norm(rel, axis=1)
        azimuth = np.floor((np.arctan2(rel[:, 1], rel[:, 0]) + np.pi) / (2 * np.pi) * 16).astype(int) % 16
        elevation = np.digitize(np.arctan2(rel[:, 2], np.hypot(rel[:, 0], rel[:, 1])), [-0.5, 0.5])
        sector = azimuth * 3 + elevation
        order = np.lexsort((dist, sector))
        first = np.ones(len(order), bool)
        first[1:] = sector[order][1:] != sector[order][:-1]
        return points[order[first]]

    def _corridor(self, p: np.ndarray, points: np.ndarray, grads: np.ndarray) -> np.ndarray:
        """While passing a choke point, the walls beside the formation's path only push sideways: the
        along-track part of a point's gradient is dropped when, in the scaled frame, the point lies off
        the path beyond the formation's reach on some lateral axis (its largest offset on that side plus
        a body radius). Algorithm 2 classified these as the sides of a clear pathway; summed along a
        densely seen wall, their along-track push would hold the team at the entrance."""
        d = self._direction(p)
        s = np.maximum(self.scale, 1e-6)
        rel = (points - p) / s
        offsets = np.array(list(self.offsets.values()))
        beside = np.zeros(len(points), bool)
        for axis in range(3):
            if abs(d[axis]) > 0.7:
                continue
            pad = self.radius / s[axis]
            beside |= rel[:, axis] > max(offsets[:, axis].max(), 0.0) + pad
            beside |= rel[:, axis] < min(offsets[:, axis].min(), 0.0) - pad
        out = grads.copy()
        out[beside] -= np.outer(out[beside] @ d, d)
        return out

    def _stalled(self) -> bool:
        """The team has made less than ``stall_progress`` toward the goal in the last ``stall_time``:
        a trap that P* alone misses, where the plain field (35) circles rather than stops."""
        if not self._progress or self._progress[-1][0] - self._progress[0][0] < self.cfg.stall_time:
            return False
        return self._progress[0][1] - self._progress[-1][1] < self.cfg.stall_progress

    def _track_progress(self, t: float, p: np.ndarray) -> None:
        self._progress.append((t, float(np.linalg.norm(self.goal - p))))
        while self._progress and self._progress[-1][0] - self._progress[0][0] > self.cfg.stall_time:
            self._progress.popleft()

    # -- the tick ---------------------------------------------------------------------------------------

    def _set_mode(self, t: float, mode: str, note: str = "") -> None:
        if mode != self.mode:
            if mode in ("escape", "choke-stop", "shrink", "pass"):
                self._progress.clear()  # a new manoeuvre: judge its progress afresh
            self.mode = mode
            self.switches += 1
            self.events.append({"t": round(t, 6), "mode": mode, "note": note})

    def _follow_route(self, t: float, p: np.ndarray, reports: list[LeaderReport] | None) -> bool:
        """Route mode: feed the route layer the level beams of leaders near V's height and take its aim.
        Returns False when there is no route (paper mode: always True, the aim is the goal)."""
        if self.route is None:
            return True
        level = self._level_beams
        for r in reports or ():
            if abs(float(r.position[2] - p[2])) > self.cfg.route_band or not level:
                continue
            self.route.observe(
                np.tile(r.position, (len(level), 1)),
                self._level_directions,
                [r.ranges.get(b) for b in level],
                self.sensor_range,
            )
        aim = self.route.aim(t, p)
        if aim is None:
            return False
        self.aim, self._aim_final = aim.point, aim.final
        return True

    def step(self, t: float, dt: float, reports: list[LeaderReport] | None = None) -> None:
        """Advance the virtual leader from t to t + dt."""
        cfg = self.cfg
        if reports is not None:
            self._reports = {r.name: r for r in reports}
            for r in reports:
                points, level = detections(r)
                self.map.add(points, t, level)
        p, v, _ = self.reference.at(t)
        points = self.map.points(t, around=p)
        routed = self._follow_route(t, p, reports)
        self._track_progress(t, p)
        self.scale_rate = np.zeros(3)
        target = np.zeros(3)
        if self.mode == "arrived":
            self._restore(dt, p, points)  # the formation regains its full size at the goal
        elif float(np.linalg.norm(p - self.goal)) <= cfg.arrive_tolerance:
            self._passing = False  # a choke just before the goal: the formation regains its size there
            self._set_mode(t, "arrived", f"at {np.round(p, 3).tolist()}")
        elif not routed and not self._passing and self.mode not in ("choke-stop", "shrink"):
            # (a choke being passed is Algorithm 2's to finish: its narrowest cells may read shut a while)
            self._set_mode(t, "hold", "no route: no opening the leaders have seen leads to the goal")
        elif self.mode in ("choke-stop", "shrink"):
            if self.mode == "choke-stop" and float(np.linalg.norm(v)) < 1e-3 and self._settled():
                self._set_mode(t, "shrink", f"axes {[('xyz')[a] for a in self._axes]}")
            elif self.mode == "shrink":
                self._shrink(t, dt, p)
            if self.mode in ("choke-stop", "shrink") and float(np.linalg.norm(v)) < 1e-3:
                self._watch_gate(t)
        elif not self._passing and self._detect_choke(t, p):
            blocked = ", ".join(sorted(self._blocked))
            self._set_mode(t, "choke-stop", f"choke point: {blocked} blocked, front clear")
        else:
            note = ""
            if self._passing and self._choke_behind(p):
                self._passing = False
                note = "choke point behind the formation"
            restoring = self._restore(dt, p, points)
            target, label = self._algorithm1(p, points)
            speed = float(np.linalg.norm(target))
            if speed > cfg.v_max:
                target = target * (cfg.v_max / speed)
            if self._passing:
                label = "pass"
            elif label != "escape" and (restoring or (self.mode == "restore" and np.any(self.scale < 1.0))):
                label = "restore"
            self._set_mode(t, label, note)
        change = target - v
        limit = cfg.a_max * dt
        norm = float(np.linalg.norm(change))
        if norm > limit:
            change *= limit / norm
        self.reference = Reference(t, p, v, change / dt)
