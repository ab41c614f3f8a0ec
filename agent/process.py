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
has no offsets and never re-arms. The agent cannot tell a simulated body from a Crazyflie.
"""

from __future__ import annotations

import numpy as np

from agent.gains import GainSchedule
from agent.protocol import limit_command, local_command, local_errors
from fcswarm.node import Node
from fcswarm.scenario import VIRTUAL_LEADER
from fcswarm.topology import Topology
from planner.virtual_leader import UNKNOWN_ERROR

TIMEOUT = 30.0
"""How long a lockstep tick may wait for its inputs [s] before the agent gives up."""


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
    sensing = leader and s.goal is not None
    beams = len(s.sensors.beams)
    sensor_every = max(1, round(1.0 / (s.sensors.rate * dt)))

    body_key, range_key = keys.body_state(name), keys.body_range(name)
    node.subscribe(body_key, "body_state")
    if sensing:
        node.subscribe(range_key, "body_range", multi=True)
    nb_keys = {n: keys.agent_state(n) for n in names if n != VIRTUAL_LEADER}
    for key in nb_keys.values():
        node.subscribe(key, "agent_state")
    if hears_v:
        node.subscribe(keys.reference, "reference")
    if leader:
        node.subscribe(keys.scale, "scale")
    node.announce()

    ticks = round(s.run.duration / dt)
    t0, rearmed = 0.0, False
    scale = np.ones(3)
    last_error = UNKNOWN_ERROR
    box = node.mail.by_tick
    for k in range(ticks + 1):
        t = k * dt
        sensor_tick = sensing and k % sensor_every == 0
        if not node.wait(
            lambda k=k, st=sensor_tick: (
                k in box[body_key] and (not st or len(box[range_key].get(k, [])) >= beams)
            ),
            TIMEOUT,
        ):
            return _stopped(node, k)
        with node.mail.cond:
            body = box[body_key][k]
            readings = {r.beam: r.distance for r in box[range_key].get(k, [])} if sensor_tick else None
        node.publish(
            keys.agent_state(name), node.encoder.state(keys.agent_state(name), t, body.p, body.v, body.a)
        )
        if leader:
            report_key = keys.leader_report(name)
            node.publish(report_key, node.encoder.report(report_key, t, k, body.p, readings, last_error))

        def inputs_ready(k: int = k) -> bool:
            return (
                all(k in box[key] for key in nb_keys.values())
                and (not hears_v or k in box[keys.reference])
                and (not leader or k in box[keys.scale])
            )

        if not node.wait(inputs_ready, TIMEOUT):
            return _stopped(node, k)
        with node.mail.cond:
            states = {n: box[key][k] for n, key in nb_keys.items()}
            ref = box[keys.reference][k] if hears_v else None
            sc = box[keys.scale][k] if leader else None
        if sc is not None:
            if not np.array_equal(sc.scale, scale):
                scale = sc.scale
                t0, rearmed = t, True
            rate = sc.rate
        else:
            rate = np.zeros(3)
        p_nb = np.array([ref.p if n == VIRTUAL_LEADER else states[n].p for n in names])  # type: ignore[union-attr]
        v_nb = np.array([ref.v if n == VIRTUAL_LEADER else states[n].v for n in names])  # type: ignore[union-attr]
        a_nb = np.array([ref.a if n == VIRTUAL_LEADER else states[n].a for n in names])  # type: ignore[union-attr]
        if leader:
            delta = np.array([scale * (offsets[name] - offsets[n]) for n in names])
            delta_dot = (
                np.array([rate * (offsets[name] - offsets[n]) for n in names]) if np.any(rate) else None
            )
        else:
            delta, delta_dot = None, None
        xi, zeta = local_errors(body.p, body.v, p_nb, v_nb, weights, delta, delta_dot)
        k1, k2 = schedule.gains(t, t0, rearmed)
        u = limit_command(local_command(xi, zeta, weights, a_nb, k1, k2), body.v, dt, c.u_max, c.v_max)
        cmd_key = keys.agent_command(name)
        node.publish(cmd_key, node.encoder.command(cmd_key, t, u, node.encoder.sysid))
        last_error = float(np.linalg.norm(xi))
        node.records.write({"k": k, "xi": xi.tolist(), "zeta": zeta.tolist(), "u": u.tolist()})
        if k % 100 == 0:
            node.mail.forget_before(k - 2)
    node.records.write(node.summary())
    return 0


def _stopped(node: Node, k: int) -> int:
    node.records.write(node.summary())
    if node.stop.is_set():
        node.log.info("stopped at tick %d", k)
        return 0
    node.log.error("tick %d: inputs did not arrive within %g s", k, TIMEOUT)
    return 3
