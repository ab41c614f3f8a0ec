"""The agent process: one UAV's outer loop, hearing only its in-neighbours (Sec. III, DESIGN §3).

Each tick k of the lockstep clock:

1. its body's state for tick k arrives (p_i, v_i, a_i); the agent publishes it as its shared state, and a
   leader sends the planner its report (position, beam readings at sensor ticks, ‖ξ_i‖ of tick k−1);
2. it waits for the shared states of its in-neighbours for tick k, and, as needed, the virtual leader's
   reference (if V is an in-neighbour) and the scaling vector s (leaders);
3. it computes ξ_i, ζ_i (eqs. 3–6) and u_i (eq. 15/23 or the prescribed-time law) with the neighbours'
   accelerations of tick k (their bodies' measured accelerations: one sample late, Remark 2) and sends
   u_i to its body.

The window of the fixed-time law re-arms, for a leader, whenever s changes (its offsets jump). A follower
has no offsets and does not re-arm for s. Any agent re-arms its own window when it joins late (a restart)
or its body samples resume after a gap of more than LATE_JOIN (a freeze, or a stalled machine): it has
then fallen behind and converges again within the window. The agent cannot tell a simulated body from a
Crazyflie.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import numpy as np

from agent.gains import GainSchedule, delay_clip
from agent.protocol import fence_command, limit_command, local_command, local_errors
from fcswarm import health
from fcswarm.keys import AGENT, PLANNER
from fcswarm.node import Node
from fcswarm.scenario import VIRTUAL_LEADER
from fcswarm.topology import Topology
from planner.virtual_leader import UNKNOWN_ERROR

TIMEOUT = 30.0
"""How long a lockstep tick may wait for its inputs [s] before the agent gives up."""
LATENCY_TAU = 1.0
"""Time constant [s] of the agent's running mean of its neighbours' sample age (for the gain clip)."""
LATE_JOIN = 1.0
"""An agent whose first full set of inputs comes after this mission time [s] has joined late; one whose
body samples resume after a gap this long (a frozen process) is back: either re-arms its own window."""


def run(node: Node, name: str) -> int:
    s = node.scenario
    c = s.controller
    dt = s.bodies.dt
    keys = node.keys
    topo = Topology.from_scenario(s)
    me = topo.names.index(name)
    agent = s.agents[me]
    leader = agent.role == "leader"
    neighbours = topo.in_neighbours(me)
    names = [topo.name(j) for j, _ in neighbours]
    weights = np.array([w for _, w in neighbours])
    hears_v = VIRTUAL_LEADER in names
    offsets = {a.name: np.array(a.offset if a.offset is not None else (0.0, 0.0, 0.0)) for a in s.agents}
    offsets[VIRTUAL_LEADER] = np.zeros(3)
    schedule = GainSchedule.from_controller(c, dt, s.planner.rearm_T)
    fence = s.safety.geofence_min, s.safety.geofence_max

    def fenced(u: np.ndarray, body: Any, mode: str) -> tuple[np.ndarray, str]:
        """Safety limits in every mode: the geofence, then the bounds on |u| and |v|."""
        u, acted = fence_command(u, body.p, body.v, *fence, c.kp_after, c.kv_after)
        mode = "geofence" if acted else mode
        return limit_command(u, body.v, dt, c.u_max, c.v_max), mode

    sensing = leader and s.goal is not None
    beams = len(s.sensors.beams)
    sensor_every = max(1, round(1.0 / (s.sensors.rate * dt)))

    body_key, range_key = keys.body_state(name), keys.body_range(name)
    node.subscribe(body_key, "body_state")
    if sensing:
        node.subscribe(range_key, "body_range", multi=True)
    nb_keys = {n: keys.agent_state(n) for n in names if n != VIRTUAL_LEADER}
    for n, key in nb_keys.items():
        node.subscribe(key, "agent_state", source=n)
    if hears_v:
        node.subscribe(keys.reference, "reference", source=VIRTUAL_LEADER)
    if leader:
        node.subscribe(keys.scale, "scale")
    node.announce()

    sources = {n: (key, AGENT.format(n)) for n, key in nb_keys.items()}
    if hears_v:
        sources[VIRTUAL_LEADER] = (keys.reference, PLANNER)
    node.watch_heartbeats({process for _, process in sources.values()})
    alarms = Alarms(node, s.safety.min_separation)

    def publish_health(t: float, mode: str) -> None:
        if node.health_due():
            record = health.table(name, t, mode, node.link_rows(sources, t), alarms.active())
            node.publish_record(keys.agent_health(name), record)
            node.records.write({"health": record})

    ticks = round(s.run.duration / dt)
    wall = node.options.clock == "wall"
    t0, rearmed = 0.0, False
    scale = np.ones(3)
    last_error = UNKNOWN_ERROR
    box, latest = node.mail.by_tick, node.mail.latest
    k = -1
    started = False  # every input heard at least once (wall clock)
    hold: np.ndarray | None = None  # where the agent hovers while no in-neighbour is live
    latency = 0.0  # the age of the neighbour samples used, smoothed over LATENCY_TAU
    while k < ticks:
        if wall:  # answer the newest body sample, whatever came before it
            if not _next_body_sample(node, body_key, k, lambda mode, k=k: publish_health(k * dt, mode)):
                return _stopped(node, k)
            previous = k
            with node.mail.cond:
                k = node.mail.tick_of(latest[body_key].t)
            if started and (k - previous) * dt > LATE_JOIN:  # back after a freeze: re-arm its own window
                t0, rearmed = k * dt, True
                node.log.warning(
                    "t = %.2f s: back after %.2f s; the fixed-time window re-arms", t0, (k - previous) * dt
                )
        else:
            k += 1
        t = k * dt
        sensor_tick = sensing and k % sensor_every == 0
        if not wall and not node.wait(
            lambda k=k, st=sensor_tick: (
                k in box[body_key] and (not st or len(box[range_key].get(k, [])) >= beams)
            ),
            TIMEOUT,
        ):
            return _stopped(node, k)
        with node.mail.cond:
            body = box[body_key][k]
            sample = box[range_key].get(k, []) if sensor_tick else []
            readings = {r.beam: r.distance for r in sample} if sensor_tick and len(sample) >= beams else None
        state_key = keys.agent_state(name)
        node.publish(state_key, node.encoder.state(state_key, t, body.p, body.v, body.a))
        if leader:
            report_key = keys.leader_report(name)
            node.publish(report_key, node.encoder.report(report_key, t, k, body.p, readings, last_error))
        got = _inputs(
            node, k, wall, nb_keys, keys.reference if hears_v else None, keys.scale if leader else None
        )
        if got is None:  # lockstep: the tick's inputs did not arrive
            return _stopped(node, k)
        states, ref, sc = got
        if not started:  # wall clock: wait until every input has been heard once
            if (
                any(x is None for x in states.values())
                or (hears_v and ref is None)
                or (leader and sc is None)
            ):
                continue  # the body holds its last command
            started = True
            if t > LATE_JOIN:  # a late joiner or a restarted process: its own window re-arms now
                t0, rearmed = t, True
                node.log.info("t = %.2f s: joined late; the fixed-time window re-arms", t)
        if sc is not None:
            if not np.array_equal(sc.scale, scale):
                scale = sc.scale
                t0, rearmed = t, True
            rate = sc.rate
        else:
            rate = np.zeros(3)
        # link health (wall clock): leave out in-neighbours whose newest state is stale (eqs. 3-6 over the
        # live ones, gamma_i renormalised); the virtual leader is extrapolated for a while first
        live = [j for j, n in enumerate(names) if _fresh(n, states, ref, t, s.links)]
        alarms.check(t, {names[j]: states[names[j]].p for j in live if names[j] != VIRTUAL_LEADER}, body.p)
        # the planner is lost when its scaling vector (every leader hears it) or, for a leader it anchors,
        # the virtual leader's reference is older than the extrapolation allows: hold, do not drift
        planner_lost = any(
            x is not None and t - x.t > s.links.planner_timeout + 1e-9 for x in (sc, ref if hears_v else None)
        )
        if not live or planner_lost:  # hover where it is (DESIGN: degraded modes)
            why = "planner-lost" if planner_lost else "hold"
            if hold is None:
                hold = body.p.copy()
                node.log.warning(
                    "t = %.2f s: %s; holding position",
                    t,
                    "the planner is lost" if planner_lost else "no live in-neighbour",
                )
            u, mode = fenced(-c.kp_after * (body.p - hold) - c.kv_after * body.v, body, why)
            cmd_key = keys.agent_command(name)
            node.publish(cmd_key, node.encoder.command(cmd_key, t, u, node.encoder.sysid))
            node.records.write(
                {"k": k, "xi": [0.0] * 3, "zeta": [0.0] * 3, "u": u.tolist(), "age": [], "mode": mode}
            )
            publish_health(t, mode)
            continue
        hold = None
        use = [names[j] for j in live]
        received = [ref if n == VIRTUAL_LEADER else states[n] for n in use]
        age_s = [t - x.t for x in received]  # of what arrived, before the reference is extrapolated
        used = [_extrapolated(x, t) if n == VIRTUAL_LEADER else x for n, x in zip(use, received, strict=True)]
        p_nb = np.array([x.p for x in used])
        v_nb = np.array([x.v for x in used])
        a_nb = np.array([x.a for x in used])
        w = weights[live]
        if leader:
            delta = np.array([scale * (offsets[name] - offsets[n]) for n in use])
            delta_dot = np.array([rate * (offsets[name] - offsets[n]) for n in use]) if np.any(rate) else None
        else:
            delta, delta_dot = None, None
        xi, zeta = local_errors(body.p, body.v, p_nb, v_nb, w, delta, delta_dot)
        k1, k2 = schedule.gains(t, t0, rearmed)
        if wall:  # the neighbours' information is this old on top of the tick: clip for it
            age = float(np.mean(age_s))
            latency += min(1.0, dt / LATENCY_TAU) * (age - latency)
            k1, k2 = delay_clip(k1, k2, dt, latency)
        mode = "normal" if len(live) == len(names) else "degraded"
        u, mode = fenced(local_command(xi, zeta, w, a_nb, k1, k2), body, mode)
        cmd_key = keys.agent_command(name)
        node.publish(cmd_key, node.encoder.command(cmd_key, t, u, node.encoder.sysid))
        last_error = float(np.linalg.norm(xi))
        ages = [round(a / dt) for a in age_s]
        node.records.write(
            {"k": k, "xi": xi.tolist(), "zeta": zeta.tolist(), "u": u.tolist(), "age": ages, "mode": mode}
        )
        publish_health(t, mode)
        if k % 100 == 0:
            node.mail.forget_before(k - 2)
    node.records.write(node.summary())
    return 0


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


def _inputs(
    node: Node, k: int, wall: bool, nb_keys: dict[str, str], ref_key: str | None, scale_key: str | None
) -> tuple[dict[str, Any], Any, Any] | None:
    """The in-neighbours' states, the reference and s for tick k: in lockstep those of tick k (waited
    for; ``None`` if they did not arrive); on the wall clock the newest that have arrived (``None`` for
    what has not arrived yet)."""
    box, latest = node.mail.by_tick, node.mail.latest
    needed = [*nb_keys.values(), *(key for key in (ref_key, scale_key) if key is not None)]
    if wall:
        with node.mail.cond:
            pick = {key: latest.get(key) for key in needed}
    else:
        if not node.wait(lambda: all(k in box[key] for key in needed), TIMEOUT):
            return None
        with node.mail.cond:
            pick = {key: box[key][k] for key in needed}
    states = {n: pick[key] for n, key in nb_keys.items()}
    return states, pick.get(ref_key) if ref_key else None, pick.get(scale_key) if scale_key else None


def _stopped(node: Node, k: int) -> int:
    node.records.write(node.summary())
    if node.stop.is_set():
        node.log.info("stopped at tick %d", k)
        return 0
    node.log.error("tick %d: inputs did not arrive within %g s", k, TIMEOUT)
    return 3
