"""The world process: integrates the bodies and casts the leaders' beams; it takes no part in control.

It holds the bodies in :class:`simworld.bodies.Bodies`, the reference runner's model: each body's state
goes out as its positioning system would report it (with the scenario's measurement noise, drawn as the
reference runner draws it), the beams are cast from the truth, and the truth is what it records.

``lockstep``: it publishes every body's state for tick k (and, at sensor ticks, each leader's beam
readings), waits for every agent's command for tick k, holds each command for one tick (exact step of
eq. 1) and moves on. A command that does not arrive within the timeout is counted and the previous one
held.

``wall``: the same, paced by its own timer at 1/dt in real time: at the end of each period it applies
the newest command of each agent, whatever has arrived; a command older than the tick it should answer
counts as a missed tick, and a body whose agent has been quiet for 0.5 s brakes to a stop. It records
the sense-to-act latency: from publishing a body's state for tick k to receiving that agent's command
for tick k.
"""

from __future__ import annotations

import time
from functools import partial

import numpy as np

from fcswarm.protocol.limits import accepted
from fcswarm.runtime import relative
from fcswarm.runtime.node import Node
from simworld.bodies import Bodies
from simworld.sensors import MultiRanger
from simworld.world import World

FIRST_TIMEOUT = 60.0
TIMEOUT = 10.0
WATCHDOG = 0.5
"""Wall clock: a command older than this [s of mission time] is no longer obeyed; the body brakes."""


def run(node: Node) -> int:
    s = node.scenario
    dt = s.bodies.dt
    keys = node.keys
    wall = node.options.clock == "wall"
    names = [a.name for a in s.agents]
    leader_idx = [k for k, a in enumerate(s.agents) if a.role == "leader"]
    ranger = MultiRanger(s.sensors, World.from_obstacles(s.obstacles), dt) if s.goal is not None else None
    nearby = relative.Sensor(node) if s.safety.avoidance else None
    cmd_keys = [keys.agent_command(n) for n in names]
    for agent, key in zip(s.agents, cmd_keys, strict=True):
        node.subscribe(key, "agent_command", sender=agent.id)
    node.announce()
    bodies = Bodies.of(s)
    u = np.zeros_like(bodies.p)
    box = node.mail.by_tick
    ticks = round(s.run.duration / dt)
    u_max = s.controller.u_max  # a bound on every command applied, whoever sent it

    def arrived(k: int) -> bool:
        with node.mail.cond:  # re-entrant: also called from inside node.wait_for
            return all(k in box[key] for key in cmd_keys)

    def missing(k: int) -> str | None:
        """The first agent's command of tick k not yet here (none: all are, or the run's agents have
        ended before its last tick's came)."""
        if k == ticks and _agents_gone(node):
            return None
        return next((key for key in cmd_keys if k not in box[key]), None)

    missed = 0
    start = time.monotonic()
    for k in range(ticks + 1):
        t = k * dt
        published = time.monotonic()
        p, v = bodies.p, bodies.v  # the truth: beams are cast from it, and it is recorded
        measured = bodies.measure()  # what each body's positioning system reports: what agents hear
        out = {
            n: [node.encoder.state(keys.body_state(n), t, *(x[i] for x in measured))]
            for i, n in enumerate(names)
        }
        if nearby is not None:
            for name, frames in nearby.frames(t, k, names, measured[0], measured[1], names).items():
                out[name] += frames
        if ranger is not None and ranger.due(k):
            readings = ranger.read(p[leader_idx])
            for i, ranges in zip(leader_idx, readings, strict=True):
                key = keys.body_range(names[i])
                out[names[i]] += [
                    node.encoder.range(key, t, b, r, s.sensors.range) for b, r in ranges.items()
                ]
        for name, frames in out.items():  # one sample per agent: its state, relative sensor and beams
            node.publish(keys.body_state(name), *frames)
        node.publish(keys.tick, node.encoder.tick(keys.tick, t, k))
        if wall:
            late = start + (k + 1) * dt - time.monotonic()
            if late > 0:
                node.stop.wait(late)
            if node.stop.is_set():
                break
        elif not node.wait_for(partial(missing, k), FIRST_TIMEOUT if k == 0 else TIMEOUT) or not arrived(k):
            if node.stop.is_set():
                break
            missed += 1
            gone = [p for p in node.options.peers if not node.is_alive(p)]
            if k == ticks:  # the last tick's commands are only recorded, never applied: not a failure
                node.log.info(
                    "tick %d (the last): %s ended before their commands arrived", k, ", ".join(gone)
                )
            elif gone:  # a process of the swarm has left: the lockstep run cannot go on
                node.log.error("tick %d: %s gone; stopping", k, ", ".join(gone))
                node.records.write({**node.summary(), "missed_ticks": missed})
                return 3
            else:
                node.log.warning("tick %d: commands missing, holding the last ones", k)
        latency = []
        with node.mail.cond:
            for i, key in enumerate(cmd_keys):
                newest = node.mail.latest.get(key)
                if wall:
                    if newest is None or round(newest.t / dt) < k:
                        missed += 1
                    if k in node.mail.arrival[key]:
                        latency.append(node.mail.arrival[key][k] - published)
                    if newest is not None and t - newest.t <= WATCHDOG:
                        u[i] = accepted(newest.u, u_max)
                    elif newest is not None:  # the agent has gone quiet: brake, as a setpoint watchdog does
                        u[i] = -2.0 * v[i]
                elif k in box[key]:
                    u[i] = accepted(box[key][k].u, u_max)
        entry = {"k": k, "p": p.tolist(), "v": v.tolist(), "u": u.tolist(), "wall": time.monotonic()}
        if wall:
            entry["latency"] = latency
        node.records.write(entry)
        if k == ticks:
            break
        bodies.step(u, dt)
        if k % 100 == 0:
            node.mail.forget_before(k - 2)
    node.records.write({**node.summary(), "missed_ticks": missed})
    return 0


def _agents_gone(node: Node) -> bool:
    """Every agent of the run has ended (its liveliness token is gone)."""
    return not any(node.is_alive(p) for p in node.options.peers if p.startswith("agent-"))
