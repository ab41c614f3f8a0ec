"""The planner process: hosts the virtual leader (node N+1) and hears only the leaders.

``lockstep``: for tick k it waits for every leader's report of tick k − 1 (position, beam readings at
sensor ticks, formation error), advances Algorithms 1 and 2 (or the constant-velocity reference of
Sec. IV) and publishes the virtual leader's reference and the scaling vector s of tick k: one tick
behind the reports, so the leaders find them waiting (docs/theory.md §9).

``wall``: it steps whenever a newer tick shows up in any leader's report, with the newest reports it
has; a new sensor sample is used once every leader has reported one.

It never sees a follower's state, nor the world.
"""

from __future__ import annotations

from fcswarm.runtime.node import Node
from planner.planner import Planner
from planner.virtual_leader import ConstantVelocity, LeaderReport

TIMEOUT = 30.0


def run(node: Node) -> int:
    s = node.scenario
    dt = s.bodies.dt
    keys = node.keys
    wall = node.options.clock == "wall"
    virtual = Planner(s) if s.goal is not None else ConstantVelocity.from_scenario(s.virtual_leader)
    leaders = [a.name for a in s.leaders]
    report_keys = {n: keys.leader_report(n) for n in leaders}
    for n, key in report_keys.items():
        node.subscribe(key, "leader_report", source=n)
    node.announce()
    box, latest, tick_of = node.mail.by_tick, node.mail.latest, node.mail.tick_of
    ticks = round(s.run.duration / dt)
    sensed_at = {n: -1 for n in leaders}
    last_ranges: dict[str, dict[str, float | None]] = {n: {} for n in leaders}
    used_sample = -1
    k = -1
    stepped = -1
    while k < ticks:
        if wall:
            previous = k

            def newer(previous: int = previous) -> bool:
                return any(
                    key in latest and tick_of(latest[key].t) > previous for key in report_keys.values()
                )

            if not node.wait(newer, TIMEOUT):
                break
            with node.mail.cond:
                k = max(tick_of(latest[key].t) for key in report_keys.values() if key in latest)
                got = {n: latest[key] for n, key in report_keys.items() if key in latest}
                for n, key in report_keys.items():
                    with_ranges = [t for t, r in box[key].items() if r.ranges is not None]
                    if with_ranges and max(with_ranges) > sensed_at[n]:
                        sensed_at[n] = max(with_ranges)
                        last_ranges[n] = box[key][sensed_at[n]].ranges or {}
                sample = min(sensed_at.values())
                fresh = len(got) == len(leaders) and sample > used_sample
            reports = (
                [LeaderReport(n, got[n].position, last_ranges[n], got[n].formation_error) for n in leaders]
                if fresh
                else None
            )
            if fresh:
                used_sample = sample
        else:
            k += 1
            arrived, reports = _previous_reports(node, report_keys, k)
            if not arrived:
                break
        t = k * dt
        virtual.step(t, max(1, k - stepped) * dt, reports)  # on the wall clock ticks may be skipped
        stepped = k
        p, v, a = virtual.reference.at(t)
        node.publish(keys.reference, node.encoder.reference(keys.reference, t, p, v, a))
        node.publish(
            keys.scale, node.encoder.scale(keys.scale, t, k, virtual.scale, virtual.scale_rate, virtual.mode)
        )
        node.records.write({"k": k, "p_v": p.tolist(), "v_v": v.tolist(), "scale": virtual.scale.tolist()})
        if k % 100 == 0:
            node.mail.forget_before(k - 20)
    node.records.write({**node.summary(), "events": list(getattr(virtual, "events", []))})
    return 0 if node.stop.is_set() or k >= ticks else 3


def _previous_reports(
    node: Node, report_keys: dict[str, str], k: int
) -> tuple[bool, list[LeaderReport] | None]:
    """Lockstep: whether the leaders' reports of tick k − 1 arrived (waited for), and those reports for
    the step of tick k, ``None`` when that tick was no sensor tick (or k = 0). The planner runs one tick
    behind its leaders' reports, so its reference and s of tick k are out while the leaders are still at
    tick k − 1, and no leader waits on the planner within a tick (docs/theory.md §9)."""
    if k == 0:
        return True, None
    box = node.mail.by_tick
    if not node.wait_for(
        lambda: next((key for key in report_keys.values() if k - 1 not in box[key]), None), TIMEOUT
    ):
        return False, None
    with node.mail.cond:
        got = {n: box[key][k - 1] for n, key in report_keys.items()}
    if not all(r.ranges is not None for r in got.values()):
        return True, None
    return True, [LeaderReport(n, r.position, r.ranges or {}, r.formation_error) for n, r in got.items()]
