"""The planner process: hosts the virtual leader (node N+1) and hears only the leaders.

Each lockstep tick it waits for every leader's report (position, beam readings at sensor ticks, formation
error), advances Algorithms 1 and 2 (or the constant-velocity reference of Sec. IV) and publishes the
virtual leader's reference and the scaling vector s. It never sees a follower's state, nor the world.
"""

from __future__ import annotations

from fcswarm.node import Node
from planner.planner import Planner
from planner.virtual_leader import ConstantVelocity, LeaderReport

TIMEOUT = 30.0


def run(node: Node) -> int:
    s = node.scenario
    dt = s.bodies.dt
    keys = node.keys
    virtual = Planner(s) if s.goal is not None else ConstantVelocity.from_scenario(s.virtual_leader)
    leaders = [a.name for a in s.leaders]
    report_keys = {n: keys.leader_report(n) for n in leaders}
    for key in report_keys.values():
        node.subscribe(key, "leader_report")
    node.announce()
    box = node.mail.by_tick
    ticks = round(s.run.duration / dt)
    for k in range(ticks + 1):
        t = k * dt
        if not node.wait(lambda k=k: all(k in box[key] for key in report_keys.values()), TIMEOUT):
            node.records.write(node.summary())
            return 0 if node.stop.is_set() else 3
        with node.mail.cond:
            got = {n: box[key][k] for n, key in report_keys.items()}
        sensed = all(r.ranges is not None for r in got.values())
        reports = (
            [LeaderReport(n, got[n].position, got[n].ranges or {}, got[n].formation_error) for n in leaders]
            if sensed
            else None
        )
        virtual.step(t, dt, reports)
        p, v, a = virtual.reference.at(t)
        node.publish(keys.reference, node.encoder.reference(keys.reference, t, p, v, a))
        node.publish(
            keys.scale, node.encoder.scale(keys.scale, t, k, virtual.scale, virtual.scale_rate, virtual.mode)
        )
        node.records.write({"k": k, "p_v": p.tolist(), "v_v": v.tolist(), "scale": virtual.scale.tolist()})
        if k % 100 == 0:
            node.mail.forget_before(k - 2)
    node.records.write({**node.summary(), "events": list(getattr(virtual, "events", []))})
    return 0
