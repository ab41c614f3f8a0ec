"""The agent process: one UAV's outer loop, hearing only its in-neighbours (Sec. III, docs/design.md §3).

Each tick k of the lockstep clock (docs/theory.md §9):

1. its body's sample for tick k arrives (p_i, v_i, a_i; with the relative sensor and, at sensor ticks,
   the beams); a leader builds its report (position, beam readings, ‖ξ_i‖ of tick k−1);
2. it takes the shared states of its in-neighbours for tick k (each one's forecast, sent with its
   command of tick k−1; at tick 0 their samples), and, as needed, the virtual leader's reference (if V
   is an in-neighbour) and the scaling vector s (leaders), which the planner computed from the reports
   of tick k−1: all usually there already;
3. it computes ξ_i, ζ_i (eqs. 3–6) and u_i (eq. 15/23 or the prescribed-time law) with the neighbours'
   accelerations of tick k (their bodies' accelerations: one sample late, Remark 2) and sends, together,
   u_i to its body, its report, and its forecast state for tick k+1 (eq. (1) over the tick).

On the wall clock an agent uses the newest samples it has, clips its gains for their age, and once its
in-neighbour agents' samples are on average over DELAYED_LINK ticks old feeds none of their
accelerations forward (docs/theory.md §3.4, item 5).

The window of the fixed-time law re-arms, for a leader, when s jumps (its offsets move faster than the
planner's shrink and restore rates allow) and when a change of s ends; during a smooth change the δ̂̇
feed-forward follows the moving offsets under the running window. A follower has no offsets and does not
re-arm for s. Any agent re-arms its own window when it joins late (a restart) or its body samples resume
after a gap of more than LATE_JOIN (a freeze, or a stalled machine): it has then fallen behind and
converges again within the window. The agent cannot tell a simulated body from a Crazyflie.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from agent import avoidance
from agent.gains import GainSchedule, ScaleWatch, delay_clip
from agent.protocol import SettlingError, fence_command, limit_command, local_command, local_errors
from fcswarm.config.scenario import VIRTUAL_LEADER
from fcswarm.errors import FcswarmError
from fcswarm.graph import proximity
from fcswarm.graph.topology import Topology
from fcswarm.protocol.forecast import forecast
from fcswarm.protocol.keys import AGENT, PLANNER, PLANNER_SYSID, WORLD_SYSID
from fcswarm.protocol.wire import UNKNOWN_ERROR
from fcswarm.runtime import health
from fcswarm.runtime.bus import Inbox
from fcswarm.runtime.node import Node

TIMEOUT = 30.0
"""How long a lockstep tick may wait for its inputs [s] before the agent gives up."""
LATENCY_TAU = 1.0
"""Time constant [s] of the agent's running mean of its neighbours' sample age (for the gain clip)."""
DELAYED_LINK = 1.5
"""Mean age of the in-neighbour agents' samples [ticks] above which an agent's links count as delayed
(the virtual leader's reference, carried forward on its own, does not count): it then feeds none of
its in-neighbour agents' accelerations forward (the virtual leader's still), because feeding forward
accelerations that left their senders a link delay ago closes a loop around the graph's cycles that
rings instead of converging. Below it the samples are at most about one tick old, the lag of Remark 2's
one-sample-late loop, which converges (docs/theory.md §3.4, items 2 and 5); an idle wall-clock run's
mean is 0.7-0.9 tick. Whatever makes the samples old counts: a link delay, heavy loss (50 % loss adds
about a tick), or a host too busy to deliver them in time. The mean runs over LATENCY_TAU and starts at
0, so under a delay from the start the rule takes about a second to act."""
LATE_JOIN = 1.0
"""An agent whose first full set of inputs comes after this mission time [s] has joined late; one whose
body samples resume after a gap this long (a frozen process) is back: either re-arms its own window."""


@dataclass(frozen=True)
class Wiring:
    """What an agent knows before its first tick: its place in the graph, its gains and its keys."""

    name: str
    leader: bool
    names: list[str]
    """Its in-neighbours, the virtual leader among them when it anchors this agent."""
    weights: np.ndarray
    offsets: dict[str, np.ndarray]
    schedule: GainSchedule
    sensing: bool
    """A leader of a mission with a goal: it reports its beam readings to the planner."""
    beams: int
    sensor_every: int
    body: str
    range: str
    nearby: str | None
    """The body's relative sensor (the agents near it), when the avoidance filter is on."""
    state: str
    report: str
    command: str
    neighbours: dict[str, str]
    """The state key of each in-neighbour agent."""
    reference: str | None
    scale: str | None

    @classmethod
    def of(cls, node: Node, name: str) -> Wiring:
        s, keys = node.scenario, node.keys
        topo = Topology.from_scenario(s)
        me = topo.names.index(name)
        leader = s.agents[me].role == "leader"
        neighbours = topo.in_neighbours(me)
        names = [topo.name(j) for j, _ in neighbours]
        offsets = {a.name: np.array(a.offset if a.offset is not None else (0.0, 0.0, 0.0)) for a in s.agents}
        offsets[VIRTUAL_LEADER] = np.zeros(3)
        return cls(
            name=name,
            leader=leader,
            names=names,
            weights=np.array([w for _, w in neighbours]),
            offsets=offsets,
            schedule=GainSchedule.from_controller(s.controller, s.bodies.dt, s.planner.rearm_T),
            sensing=leader and s.goal is not None,
            beams=len(s.sensors.beams),
            sensor_every=max(1, round(1.0 / (s.sensors.rate * s.bodies.dt))),
            body=keys.body_state(name),
            range=keys.body_range(name),
            nearby=keys.body_nearby(name) if s.safety.avoidance else None,
            state=keys.agent_state(name),
            report=keys.leader_report(name),
            command=keys.agent_command(name),
            neighbours={n: keys.agent_state(n) for n in names if n != VIRTUAL_LEADER},
            reference=keys.reference if VIRTUAL_LEADER in names else None,
            scale=keys.scale if leader else None,
        )

    @property
    def sources(self) -> dict[str, tuple[str, str]]:
        """Each input's (key, publishing process), for the link table."""
        out = {n: (key, AGENT.format(n)) for n, key in self.neighbours.items()}
        if self.reference is not None:
            out[VIRTUAL_LEADER] = (self.reference, PLANNER)
        return out


@dataclass
class Inputs:
    """What one tick's law uses: the body's sample, the in-neighbours' states, V's reference and s
    (``None`` for what has not arrived, on the wall clock)."""

    body: Any
    states: dict[str, Any]
    reference: Any
    scale: Any


def run(node: Node, name: str) -> int:
    return Agent(node, name).run()


class Agent:
    """One agent's loop. Each tick is the same sequence of named steps: :meth:`_body` → :meth:`_share`
    → :meth:`_inputs` → :meth:`_rearm` → :meth:`_degraded` → :meth:`_law` (or :meth:`_held`) →
    :meth:`_limits` → :meth:`_avoid` (with the avoidance filter on) → :meth:`_send`."""

    def __init__(self, node: Node, name: str) -> None:
        why = proximity.needs_finite_speed(node.scenario)
        if why is not None:
            raise FcswarmError(why)
        self.node = node
        self.s = node.scenario
        self.dt = self.s.bodies.dt
        self.wall = node.options.clock == "wall"
        self.w = Wiring.of(node, name)
        # across ticks
        self.t0, self.rearmed = 0.0, False  # the fixed-time window: its start, and whether re-armed
        self.watch = ScaleWatch(max(self.s.planner.shrink_rate, self.s.planner.restore_rate))  # s of eq. (39)
        self.last_error = UNKNOWN_ERROR  # what a leader reports: ‖ξ̄_i‖ of the tick before
        self.settling = SettlingError(self.dt, self.s.planner.settle_filter)
        self.started = False  # wall clock: every input heard at least once
        self.hold: np.ndarray | None = None  # where the agent hovers while no in-neighbour is live
        self.latency = 0.0  # the age of the neighbour samples used, smoothed over LATENCY_TAU
        self.agent_latency = 0.0  # the same over the in-neighbour agents only (not V's reference)
        self.delayed = False  # the wall clock: agent_latency is over DELAYED_LINK ticks
        self.alarms = Alarms(node, self.s.safety.min_separation)
        self.avoidance = avoidance.Avoidance.of(self.s.safety)
        # a leader's wall barriers, from its own beams (docs/theory.md §8)
        sensing = self.avoidance is not None and self.w.sensing
        self.walls = avoidance.Walls(self.s.sensors.beams) if sensing else None
        self.walls_tick = -1  # the newest sensor sample the wall barriers have seen
        self.blind = False  # the wall clock: the relative sensor has been silent for links.stale_after
        self.report: bytes | None = None  # lockstep: a leader's report of this tick, sent with its command
        self.ticks = round(self.s.run.duration / self.dt)

    def _subscribe(self) -> None:
        node, w = self.node, self.w
        carried = [  # in the body's samples (wire.CARRIES): the agent wakes once for them all
            *([Inbox(w.range, "body_range", multi=True, sender=WORLD_SYSID)] if w.sensing else []),
            *([Inbox(w.nearby, "body_nearby", multi=True, sender=WORLD_SYSID)] if w.nearby else []),
        ]
        node.subscribe(w.body, "body_state", sender=WORLD_SYSID, carried=carried)  # the world or a bridge
        for n, key in w.neighbours.items():
            node.subscribe(key, "agent_state", source=n)
        if w.reference is not None:
            node.subscribe(w.reference, "reference", source=VIRTUAL_LEADER)
        if w.scale is not None:
            node.subscribe(w.scale, "scale", sender=PLANNER_SYSID)

    def run(self) -> int:
        node, dt = self.node, self.dt
        self._subscribe()
        node.announce()
        node.watch_heartbeats({process for _, process in self.w.sources.values()})
        ticks = self.ticks
        k = -1
        while k < ticks:
            following = self._next_tick(k)
            if following is None:
                return _stopped(node, k)
            k, t = following, following * dt
            sample = self._body(k)
            if sample is None:  # lockstep: the body's sample did not arrive
                return _stopped(node, k)
            self._share(k, *sample)
            if self.walls is not None:
                self._see_walls(k, sample[0])
            got = self._inputs(k, sample[0])
            if got is None:  # lockstep: the in-neighbours' inputs did not arrive
                return _stopped(node, k)
            if not self._ready(t, got):
                continue  # the body holds its last command
            rate = self._rearm(t, got)
            live, planner_lost = self._degraded(t, got)
            if not live or planner_lost:  # hover where it is (docs/runtime.md §4.2)
                u, mode = self._held(t, got.body, "planner-lost" if planner_lost else "hold")
                record = {"k": k, "xi": [0.0] * 3, "zeta": [0.0] * 3, "age": []}
            else:
                self.hold = None
                xi, zeta, u, mode, ages = self._law(t, got, live, rate)
                u, mode = self._limits(u, got.body, mode)
                self.last_error = float(self.settling.update(xi))
                record = {"k": k, "xi": xi.tolist(), "zeta": zeta.tolist(), "age": ages}
            if self.avoidance is not None:
                avoided = self._avoid(k, u, got.body)
                if avoided is None:  # lockstep: the relative sensor's frames did not arrive
                    return _stopped(node, k)
                u, acted = avoided
                mode = "avoid" if acted and mode == "normal" else mode  # a degraded mode stays visible
                record["avoided"] = acted
            self._send(k, u, got.body, {**record, "u": u.tolist(), "mode": mode}, mode)
            if k % 100 == 0:
                node.mail.forget_before(k - 2)
        node.records.write(node.summary())
        return 0

    # -- the steps of a tick ---------------------------------------------------------------------------

    def _next_tick(self, previous: int) -> int | None:
        """Lockstep: the next tick. Wall clock: the tick of the newest body sample, whatever came before
        it; a body back after a freeze re-arms the agent's own window. ``None`` on stop or timeout."""
        if not self.wall:
            return previous + 1
        node, dt = self.node, self.dt
        if not _next_body_sample(node, self.w.body, previous, lambda mode: self._health(previous * dt, mode)):
            return None
        with node.mail.cond:
            k = node.mail.tick_of(node.mail.latest[self.w.body].t)
        if self.started and (k - previous) * dt > LATE_JOIN:
            self.t0, self.rearmed = k * dt, True
            node.log.warning(
                "t = %.2f s: back after %.2f s; the fixed-time window re-arms", self.t0, (k - previous) * dt
            )
        return k

    def _body(self, k: int) -> tuple[Any, dict[str, float | None] | None] | None:
        """The body's sample of tick k and, at sensor ticks, its beam readings (lockstep: waited for;
        ``None`` if they did not arrive)."""
        node, w = self.node, self.w
        box = node.mail.by_tick
        sensor_tick = w.sensing and k % w.sensor_every == 0
        if not self.wall and not node.wait_for(
            lambda: (
                None
                if k in box[w.body] and (not sensor_tick or len(box[w.range].get(k, [])) >= w.beams)
                else w.body
            ),
            TIMEOUT,
        ):
            return None
        with node.mail.cond:
            body = box[w.body][k]
            sample = box[w.range].get(k, []) if sensor_tick else []
            readings = (
                {r.beam: r.distance for r in sample} if sensor_tick and len(sample) >= w.beams else None
            )
        return body, readings

    def _see_walls(self, k: int, body: Any) -> None:
        """Give the wall barriers the newest complete sensor sample of a tick up to k not yet seen, with
        the body's position of that tick (where the beams were read). In lockstep that is tick k's own at
        a sensor tick; on the wall clock a sample whose frames came after its body sample is taken on a
        later tick, not lost."""
        node, w = self.node, self.w
        assert self.walls is not None
        with node.mail.cond:
            ranges = node.mail.by_tick[w.range]
            done = [j for j, got in ranges.items() if self.walls_tick < j <= k and len(got) >= w.beams]
            if not done:
                return
            j = max(done)
            readings = {r.beam: r.distance for r in ranges[j]}
            at = node.mail.by_tick[w.body].get(j, body)
        self.walls.see(at.p, readings)
        self.walls_tick = j

    def _share(self, k: int, body: Any, readings: dict[str, float | None] | None) -> None:
        """A leader's report to the planner (position, readings, ‖ξ̄_i‖ of the tick before) and, on the
        wall clock or at tick 0, the body's sample as this agent's shared state, before waiting for the
        neighbours. In lockstep the report waits for the command, to go out with it (the planner uses it
        for the tick after), and the state of a later tick went out with the command before it
        (:meth:`_forecast`)."""
        node, w, t = self.node, self.w, k * self.dt
        if self.wall or k == 0:
            node.publish(w.state, node.encoder.state(w.state, t, body.p, body.v, body.a))
        if w.leader:
            report = node.encoder.report(w.report, t, k, body.p, readings, self.last_error)
            if self.wall:
                node.publish(w.report, report)
            else:  # sent with the command: one burst of samples a tick (docs/runtime.md §5.3)
                self.report = report

    def _inputs(self, k: int, body: Any) -> Inputs | None:
        """The in-neighbours' states, V's reference and s for tick k: in lockstep those of tick k (waited
        for; ``None`` if they did not arrive), on the wall clock the newest that have arrived."""
        node, w = self.node, self.w
        box, latest = node.mail.by_tick, node.mail.latest
        needed = [*w.neighbours.values(), *(key for key in (w.reference, w.scale) if key is not None)]
        if self.wall:
            with node.mail.cond:
                pick = {key: latest.get(key) for key in needed}
        else:
            if not node.wait_for(lambda: next((key for key in needed if k not in box[key]), None), TIMEOUT):
                return None
            with node.mail.cond:
                pick = {key: box[key][k] for key in needed}
        return Inputs(
            body=body,
            states={n: pick[key] for n, key in w.neighbours.items()},
            reference=pick[w.reference] if w.reference else None,
            scale=pick[w.scale] if w.scale else None,
        )

    def _ready(self, t: float, got: Inputs) -> bool:
        """Wall clock: whether every input has been heard once (a late joiner then re-arms its window)."""
        if self.started:
            return True
        w = self.w
        if (
            any(x is None for x in got.states.values())
            or (w.reference is not None and got.reference is None)
            or (w.scale is not None and got.scale is None)
        ):
            return False
        self.started = True
        if t > LATE_JOIN:  # a late joiner or a restarted process: its own window re-arms now
            self.t0, self.rearmed = t, True
            self.node.log.info("t = %.2f s: joined late; the fixed-time window re-arms", t)
        return True

    def _rearm(self, t: float, got: Inputs) -> np.ndarray:
        """Take s; a jump of s or the end of a change re-arms the fixed-time window (a leader's offsets
        move), the ticks of a smooth change do not (:class:`agent.gains.ScaleWatch`); returns ds/dt."""
        sc = got.scale
        if sc is None:
            return np.zeros(3)
        if self.watch.take(sc.t, sc.scale, sc.rate):
            self.t0, self.rearmed = t, True
        return sc.rate  # type: ignore[no-any-return]

    def _degraded(self, t: float, got: Inputs) -> tuple[list[int], bool]:
        """Link health (wall clock): the in-neighbours whose newest state is fresh (eqs. 3-6 then run over
        the live ones, γ_i renormalised; V is extrapolated for a while first), and whether the planner is
        lost: its s (every leader hears it) or, for a leader it anchors, V's reference is older than the
        extrapolation allows. Also checks the separation alarm."""
        w, links = self.w, self.s.links
        live = [j for j, n in enumerate(w.names) if _fresh(n, got.states, got.reference, t, links)]
        nearby = {w.names[j]: got.states[w.names[j]].p for j in live if w.names[j] != VIRTUAL_LEADER}
        self.alarms.check(t, nearby, got.body.p)
        planner_lost = any(
            x is not None and t - x.t > links.planner_timeout + 1e-9
            for x in (got.scale, got.reference if w.reference is not None else None)
        )
        return live, planner_lost

    def _held(self, t: float, body: Any, why: str) -> tuple[np.ndarray, str]:
        """Hover where the agent was when it lost its inputs."""
        c = self.s.controller
        if self.hold is None:
            self.hold = body.p.copy()
            self.node.log.warning(
                "t = %.2f s: %s; holding position",
                t,
                "the planner is lost" if why == "planner-lost" else "no live in-neighbour",
            )
        return self._limits(-c.kp_after * (body.p - self.hold) - c.kv_after * body.v, body, why)

    def _law(
        self, t: float, got: Inputs, live: list[int], rate: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, str, list[int]]:
        """ξ_i, ζ_i (eqs. 3-6) and u_i (eq. 15/23 or the prescribed-time law) over the live in-neighbours,
        with their accelerations fed forward (Remark 2); on the wall clock the gains clipped for the
        neighbours' sample age, and no agent's acceleration fed forward over delayed links
        (:data:`DELAYED_LINK`). Returns (ξ, ζ, u, mode, ages in ticks)."""
        w, body, dt = self.w, got.body, self.dt
        use = [w.names[j] for j in live]
        received = [got.reference if n == VIRTUAL_LEADER else got.states[n] for n in use]
        age_s = [t - x.t for x in received]  # of what arrived, before the reference is extrapolated
        agent = np.array([n != VIRTUAL_LEADER for n in use], dtype=bool)  # the in-neighbours that are agents
        if self.wall:  # the neighbours' information is this old on top of the tick
            step = min(1.0, dt / LATENCY_TAU)
            ages = np.array(age_s)
            self.latency += step * (float(ages.mean()) - self.latency)
            if agent.any():
                self.agent_latency += step * (float(ages[agent].mean()) - self.agent_latency)
        used = [_extrapolated(x, t) if n == VIRTUAL_LEADER else x for n, x in zip(use, received, strict=True)]
        p_nb = np.array([x.p for x in used])
        v_nb = np.array([x.v for x in used])
        a_nb = np.array([x.a for x in used])
        self._delayed_links(t, self.agent_latency > DELAYED_LINK * dt)
        if self.delayed:  # no agent's delayed acceleration fed forward
            a_nb[agent] = 0.0
        weights = w.weights[live]
        if w.leader:
            delta = np.array([self.watch.scale * (w.offsets[w.name] - w.offsets[n]) for n in use])
            delta_dot = (
                np.array([rate * (w.offsets[w.name] - w.offsets[n]) for n in use]) if np.any(rate) else None
            )
        else:
            delta, delta_dot = None, None
        xi, zeta = local_errors(body.p, body.v, p_nb, v_nb, weights, delta, delta_dot)
        k1, k2 = w.schedule.gains(t, self.t0, self.rearmed)
        if self.wall:  # clip the gains for the neighbours' sample age
            k1, k2 = delay_clip(k1, k2, dt, self.latency)
        mode = "normal" if len(live) == len(w.names) else "degraded"
        u = local_command(xi, zeta, weights, a_nb, k1, k2)
        return xi, zeta, u, mode, [round(a / dt) for a in age_s]

    def _delayed_links(self, t: float, delayed: bool) -> None:
        """Say (log, record) when the links start and stop counting as delayed (:data:`DELAYED_LINK`)."""
        if delayed == self.delayed:
            return
        self.delayed = delayed
        age = 1e3 * self.agent_latency
        if delayed:
            self.node.log.warning(
                "t = %.2f s: in-neighbours' samples %.0f ms old on average: their accelerations are no "
                "longer fed forward",
                t,
                age,
            )
        else:
            self.node.log.info("t = %.2f s: in-neighbours' samples timely again (%.0f ms)", t, age)
        self.node.records.write({"event": "links-delayed" if delayed else "links-timely", "t": t})

    def _limits(self, u: np.ndarray, body: Any, mode: str) -> tuple[np.ndarray, str]:
        """Safety limits in every mode: the geofence, then the bounds on |u| and |v|."""
        c, safety = self.s.controller, self.s.safety
        u, acted = fence_command(
            u, body.p, body.v, safety.geofence_min, safety.geofence_max, c.kp_after, c.kv_after
        )
        return limit_command(u, body.v, self.dt, c.u_max, c.v_max), "geofence" if acted else mode

    def _avoid(self, k: int, u: np.ndarray, body: Any) -> tuple[np.ndarray, bool] | None:
        """The avoidance filter (docs/theory.md §8) on the limited command, in every mode: the smallest
        change of u_i that keeps every agent the relative sensor reports able to stop apart, and a leader
        off the surfaces its beams saw (:class:`agent.avoidance.Walls`); returns
        (command, whether the filter changed it). Lockstep: the sensor's frames of tick k (waited for;
        ``None`` if they did not arrive); wall clock: the newest complete tick no older than
        ``links.stale_after``, carried forward to this tick at the reported velocities. A sensor silent
        for longer is said once (log, record, the health table's alarms): the filter cannot act."""
        node, w, c = self.node, self.w, self.s.controller
        assert self.avoidance is not None and w.nearby is not None
        box = node.mail.by_tick[w.nearby]
        if not self.wall and not node.wait_for(lambda: None if _complete(box.get(k)) else w.nearby, TIMEOUT):
            return None
        with node.mail.cond:
            oldest = k - round(self.s.links.stale_after / self.dt)  # the wall clock: older is forgotten
            complete = (j for j in box if oldest <= j <= k and _complete(box[j]))
            tick = k if not self.wall else max(complete, default=None)
            frames = sorted(box[tick], key=lambda f: f.first) if tick is not None else []
        if (tick is None) != self.blind:
            self.blind = tick is None
            said = "silent: the avoidance filter cannot act" if self.blind else "back"
            (node.log.warning if self.blind else node.log.info)(
                "t = %.2f s: relative sensor %s", k * self.dt, said
            )
            node.records.write({"event": "nearby-silent" if self.blind else "nearby-back", "tick": k})
        p = np.vstack([f.p for f in frames]) if frames else np.zeros((0, 3))
        v = np.vstack([f.v for f in frames]) if frames else np.zeros((0, 3))
        if tick is not None and tick != k:
            p = p + v * ((k - tick) * self.dt)
        av, dt = self.avoidance, self.dt
        return avoidance.command(u, body.p, body.v, p, v, self.walls, av, dt, c.u_max, c.v_max)

    def _send(self, k: int, u: np.ndarray, body: Any, record: dict[str, Any], mode: str) -> None:
        """u_i to the body and, in lockstep, the report and the forecast with it (one burst of sends);
        then the tick's record, and the link table when it is due."""
        node, w, t = self.node, self.w, k * self.dt
        node.publish(w.command, node.encoder.command(w.command, t, u, node.encoder.sysid))
        if self.report is not None:  # lockstep: this tick's report, built before the law ran
            node.publish(w.report, self.report)
            self.report = None
        if not self.wall and k < self.ticks:
            self._forecast(k, body, u)
        node.records.write(record)
        self._health(t, mode)

    def _forecast(self, k: int, body: Any, u: np.ndarray) -> None:
        """Lockstep: the shared state of tick k + 1, forecast from the body's sample of tick k and the
        command just sent (eq. (1) over the tick, :func:`fcswarm.protocol.forecast.forecast`), so the
        out-neighbours have it when their tick k + 1 begins and nobody waits on another agent within a
        tick (docs/theory.md §9)."""
        node, w, dt = self.node, self.w, self.dt
        p, v, a = forecast(body.p, body.v, body.a, u, dt, self.s.bodies.acceleration_lag)
        node.publish(w.state, node.encoder.state(w.state, (k + 1) * dt, p, v, a))

    def _health(self, t: float, mode: str) -> None:
        node = self.node
        if node.health_due():
            rows = node.link_rows(self.w.sources, t)
            alarms = self.alarms.active() + (["relative sensor silent"] if self.blind else [])
            record = health.table(self.w.name, t, mode, rows, alarms)
            node.publish_record(node.keys.agent_health(self.w.name), record)
            node.records.write({"health": record})


class Alarms:
    """The minimum-separation alarm over the neighbours an agent hears: raised (logged, recorded) when a
    neighbour comes closer than ``min_separation``, cleared when it moves away again."""

    def __init__(self, node: Node, min_separation: float) -> None:
        self.node = node
        self.min_separation = min_separation
        self._close: dict[str, float] = {}

    def check(self, t: float, positions: dict[str, np.ndarray], p: np.ndarray) -> None:
        if self.min_separation <= 0:
            return
        for n, q in positions.items():
            d = float(np.linalg.norm(q - p))
            if d < self.min_separation and n not in self._close:
                self.node.log.warning("t = %.2f s: separation alarm: %s at %.3f m", t, n, d)
                self.node.records.write({"alarm": "separation", "t": t, "with": n, "distance": d})
            if d < self.min_separation:
                self._close[n] = d
            else:
                self._close.pop(n, None)

    def active(self) -> list[str]:
        return [f"separation {n} {d:.2f} m" for n, d in sorted(self._close.items())]


def _next_body_sample(node: Node, body_key: str, previous: int, report: Any) -> bool:
    """Wall clock: wait for a body sample newer than tick ``previous``. A body silent for longer than
    ``links.lost_after`` is lost: the agent stops commanding (it has nothing to answer), says so once and
    keeps waiting, up to TIMEOUT, for the body to come back. False on stop or timeout."""
    latest, lost = node.mail.latest, node.scenario.links.lost_after
    start = time.monotonic()
    said = False
    while not node.wait(
        lambda: body_key in latest and node.mail.tick_of(latest[body_key].t) > previous, lost
    ):
        if node.stop.is_set() or time.monotonic() - start > TIMEOUT:
            return False
        if previous < 0:
            continue  # start-up: no body sample yet
        if not said:
            node.log.warning("the body has been silent for %.1f s: lost; not commanding", lost)
            node.records.write({"event": "body-lost", "after_tick": previous})
            said = True
        report("body-lost")
    return True


def _complete(frames: list[Any] | None) -> bool:
    """Whether a tick's relative-sensor frames are all there (every one says how many agents in all)."""
    if not frames:
        return False
    return sum(len(f.ids) for f in frames) >= int(frames[0].count)


def _fresh(n: str, states: dict[str, Any], ref: Any, t: float, links: Any) -> bool:
    sample = ref if n == VIRTUAL_LEADER else states.get(n)
    limit = links.planner_timeout if n == VIRTUAL_LEADER else links.stale_after
    return sample is not None and t - sample.t <= limit + 1e-9


def _extrapolated(ref: Any, t: float) -> Any:
    """The virtual leader's reference carried forward to t at its last velocity and acceleration."""
    gap = t - ref.t
    if gap <= 1e-6:  # the reference of this very tick (its time went through whole milliseconds)
        return ref
    return dataclasses.replace(
        ref, t=t, p=ref.p + ref.v * gap + 0.5 * ref.a * gap * gap, v=ref.v + ref.a * gap
    )


def _stopped(node: Node, k: int) -> int:
    node.records.write(node.summary())
    if node.stop.is_set():
        node.log.info("stopped at tick %d", k)
        return 0
    node.log.error("tick %d: inputs did not arrive within %g s", k, TIMEOUT)
    return 3
