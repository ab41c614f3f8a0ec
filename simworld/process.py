"""The world process: integrates the bodies and casts the leaders' beams; it takes no part in control.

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

import numpy as np

from fcswarm.node import Node
from simworld.bodies import hold_step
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
    cmd_keys = [keys.agent_command(n) for n in names]
    for key in cmd_keys:
        node.subscribe(key, "agent_command")
    node.announce()
    p = np.array([a.position for a in s.agents], float)
    v = np.array([a.velocity for a in s.agents], float)
    a = np.zeros_like(p)
    u = np.zeros_like(p)
    box = node.mail.by_tick
    ticks = round(s.run.duration / dt)

    def arrived(k: int) -> bool:
        with node.mail.cond:  # re-entrant: also called from inside node.wait
            return all(k in box[key] for key in cmd_keys)

    missed = 0
    start = time.monotonic()
    for k in range(ticks + 1):
        t = k * dt
        published = time.monotonic()
        for i, name in enumerate(names):
            key = keys.body_state(name)
            node.publish(key, node.encoder.state(key, t, p[i], v[i], a[i]))
        if ranger is not None and ranger.due(k):
            readings = ranger.read(p[leader_idx])
            for i, ranges in zip(leader_idx, readings, strict=True):
                key = keys.body_range(names[i])
                for beam, distance in ranges.items():
                    node.publish(key, node.encoder.range(key, t, beam, distance, s.sensors.range))
        node.publish(keys.tick, node.encoder.tick(keys.tick, t, k))
        if wall:
            late = start + (k + 1) * dt - time.monotonic()
            if late > 0:
                node.stop.wait(late)
            if node.stop.is_set():
                break
        elif not node.wait(
            lambda k=k: arrived(k) or (k == ticks and _agents_gone(node)),
            FIRST_TIMEOUT if k == 0 else TIMEOUT,
        ) or not arrived(k):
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
                        u[i] = newest.u
                    elif newest is not None:  # the agent has gone quiet: brake, as a setpoint watchdog does
                        u[i] = -2.0 * v[i]
                elif k in box[key]:
                    u[i] = box[key][k].u
        entry = {"k": k, "p": p.tolist(), "v": v.tolist(), "u": u.tolist(), "wall": time.monotonic()}
        if wall:
            entry["latency"] = latency
        node.records.write(entry)
        if k == ticks:
            break
        p, v, a = hold_step(p, v, a, u, dt, s.bodies.acceleration_lag)
        if k % 100 == 0:
            node.mail.forget_before(k - 2)
    node.records.write({**node.summary(), "missed_ticks": missed})
    return 0


def _agents_gone(node: Node) -> bool:
    """Every agent of the run has ended (its liveliness token is gone)."""
    return not any(node.is_alive(p) for p in node.options.peers if p.startswith("agent-"))
