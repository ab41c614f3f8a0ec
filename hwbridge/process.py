"""The bridge process (``fcswarm hwbridge``): the world process's keys, served by Crazyflies.

It takes the world's place in a distributed run (process name ``world``, or ``world-<group>`` for one
of several bridges, one per Crazyradio), always on the wall clock, so agents cannot tell it from
simworld: each tick of ``bodies.dt`` it publishes every vehicle's newest
state estimate on ``body/<name>/state`` (and at sensor ticks each leader's multi-ranger on
``body/<name>/range``), then turns each agent's newest command into its reference and, at
``hardware.setpoint_rate``, a full-state setpoint. The acceleration it publishes is, by default, the
command its reference integrated on the tick before, not the estimator's (``Hardware.acceleration``).
Once a second it publishes each vehicle's link health (msgpack) on ``body/<name>/health``.

Failures and how they end (exit code):

* an agent quiet for ``hardware.agent_timeout``: its vehicle brakes and holds its position (the reference
  stops); quiet for ``hardware.agent_land_after`` (or silent for 10 s after the hand-over): it lands; the
  others fly on. A stall of the bridge itself (its loop late by more than 0.2 s, as on a loaded
  machine) does not count against agents or vehicles;
* a vehicle whose log stream stops for ``hardware.lost_after``: reported (log, health record); with
  ``on_vehicle_lost = "land-all"`` every other vehicle lands and the run ends (5); with "continue" the
  others fly on (the lost one's own firmware levels out after 0.5 s and stops its motors after 2 s);
* with several bridges and ``land-all``: another bridge landing everything, or going away before it
  said its mission was done, lands this one's vehicles too (5);
* a frame on the ``estop`` key: **every motor stops at once** (supervisor emergency stop; the vehicles
  drop and lock, a reboot is needed) — the emergency stop is for when landing is not safe (4);
* Ctrl-C / SIGTERM, or the end of the mission: every vehicle lands through the HL commander (0);
* connect failure, failed arm check: a one-line error before anything takes off (2).
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import msgpack
import numpy as np

from fcswarm.errors import FcswarmError
from fcswarm.hardware import budget_warnings
from fcswarm.mesh import worlds
from fcswarm.node import Node
from hwbridge import convert
from hwbridge.bridge import Bridge, health
from hwbridge.peers import SYNC_TIMEOUT, PeerBridges
from hwbridge.reference import saturate

START_MARGIN = 0.5
"""Tick 0 of every bridge is this long [s] after the last of them was ready."""
FIRST_COMMAND_TIMEOUT = 10.0
"""After the hand-over, how long [s] a vehicle hovers waiting for its agent's first command."""
EXIT_ESTOP = 4
EXIT_VEHICLE_LOST = 5


def run(node: Node) -> int:
    s = node.scenario
    served = worlds(s, "hardware")
    names = served.get(node.name)  # None: this one bridge drives every group
    others = [w for w in served if w != node.name] if names is not None else []
    peers = PeerBridges(node, others) if others else None
    bridge = Bridge(s, names)
    hw = bridge.hw
    for name in bridge.vehicles:
        node.subscribe(node.keys.agent_command(name), "agent_command")
    mine = dataclasses.replace(hw, vehicles=tuple(v for v in hw.vehicles if v.agent in bridge.vehicles))
    for line in budget_warnings(mine, {a.name for a in s.leaders}):
        node.log.warning("radio budget: %s", line)
    bridge.connect()
    try:
        problems = bridge.arm_check(node.stop)
        if problems:
            raise FcswarmError("arm check failed: " + "; ".join(problems))
        node.log.info(
            "connected and armed: %s", ", ".join(f"{v.agent}={v.uri}" for v in bridge.vehicles.values())
        )
        node.announce()
        if not bridge.take_off(node.stop):
            node.records.write({**node.summary(), "events": [{"t": 0.0, "event": "take-off aborted"}]})
            return 0 if node.stop.is_set() else 3
        start = agree_start(node, peers) if peers is not None else time.monotonic()
        if start is None:
            node.records.write({**node.summary(), "events": [{"t": 0.0, "event": "no common start"}]})
            return 0 if node.stop.is_set() else 3
        node.stop.wait(max(0.0, start - time.monotonic()))
        bridge.hand_over()
        return _fly(node, bridge, start, peers, ticking=names is None or node.name == next(iter(served)))
    finally:
        bridge.land()
        bridge.wait_landed(hw.land_duration + 3.0)
        bridge.close()


def agree_start(node: Node, peers: PeerBridges, timeout: float = SYNC_TIMEOUT) -> float | None:
    """With several bridges, the monotonic instant of tick 0, the same for all of them, so that their
    ticks (and the agents' clocks, t = k·dt) agree: each says ``ready`` when its vehicles stood at their
    starts (:mod:`hwbridge.peers`), and tick 0 is the latest of those plus ``START_MARGIN`` on the wall
    clock (``time.time()``: one host, or hosts kept in step by NTP or PTP). ``None`` if stopped, or if a
    peer bridge went away or said nothing for ``timeout``."""
    ready = time.time()
    deadline = time.monotonic() + timeout
    start: float | None = None
    while start is None or time.time() < start:
        peers.say("ready", ready)  # again and again: for peers that subscribe late
        heard = peers.all_ready() if start is None else None
        if heard is not None:
            start = max([ready, *heard.values()]) + START_MARGIN
            node.log.info("bridges %s ready: tick 0 in %.2f s", ", ".join(peers.peers), start - time.time())
        gone = peers.gone()
        if node.stop.is_set() or gone or (start is None and time.monotonic() > deadline):
            if not node.stop.is_set():
                silent = sorted(set(peers.peers) - set(peers.ready_at))
                why = f"{', '.join(gone)} went away" if gone else f"no word from {', '.join(silent)}"
                node.log.error(
                    "no common start with the other bridges (%s within %g s); landing", why, timeout
                )
            return None
        node.stop.wait(0.05)
    return time.monotonic() - (time.time() - start)


def _fly(node: Node, bridge: Bridge, start: float, peers: PeerBridges | None, ticking: bool) -> int:
    """The formation phase from the monotonic instant ``start`` of tick 0. ``peers``: the other bridges;
    with ``on_vehicle_lost = "land-all"`` one of them landing everything, or going away before it said
    it was done, lands this one's vehicles too. ``ticking``: this bridge publishes the tick key (one
    sender per key: the first body server of the plan)."""
    s, hw, keys = node.scenario, bridge.hw, node.keys
    dt = s.bodies.dt
    names = list(bridge.vehicles)
    leaders = [a.name for a in s.leaders if a.name in bridge.vehicles]
    cmd_keys = {n: keys.agent_command(n) for n in names}
    ticks = round(s.run.duration / dt)
    setpoint_every = max(1, round(1.0 / (hw.setpoint_rate * dt)))
    sensor_every = max(1, round(1.0 / (s.sensors.rate * dt)))
    health_every = max(1, round(1.0 / dt))
    sensing = s.goal is not None
    u = {n: np.zeros(3) for n in names}
    holding: set[str] = set()
    events: list[dict[str, Any]] = []
    missed = 0
    first_deadline = start + FIRST_COMMAND_TIMEOUT
    code = 0
    last_tick = time.monotonic()
    STALL = 0.2

    def event(t: float, name: str, text: str) -> None:
        events.append({"t": t, "agent": name, "event": text})

    for k in range(ticks + 1):
        t = k * dt
        published = time.monotonic()
        samples = {n: v.snapshot() for n, v in bridge.vehicles.items()}
        stalled = published - last_tick > STALL  # this process was late: judge nobody on this tick
        last_tick = published
        for n, v in bridge.vehicles.items():  # lost vehicles
            if v.phase == "lost" or (stalled and v.lost is None):
                continue
            silent = published - samples[n].state_at
            if v.lost is not None or silent > hw.lost_after:
                v.lost = v.lost or f"no log data for {silent:.1f} s"
                v.phase, v.reference = "lost", None
                node.log.error("%s (%s) lost: %s", n, v.uri, v.lost)
                event(t, n, f"lost: {v.lost}")
                _publish_health(node, v, published)
                if hw.on_vehicle_lost == "land-all":
                    node.log.error("hardware.on_vehicle_lost = land-all: landing every vehicle")
                    bridge.land()
                    code = EXIT_VEHICLE_LOST
        if code and peers is not None:
            peers.say("land-all")  # this bridge's vehicle was lost: the others land theirs too
        elif peers is not None and hw.on_vehicle_lost == "land-all":
            why = [f"{p} lands every vehicle" for p in peers.landing()] + [
                f"{p} went away" for p in peers.gone()
            ]
            if why:
                node.log.error("bridge %s; hardware.on_vehicle_lost = land-all: landing", ", ".join(why))
                event(t, "*", f"bridge {', '.join(why)}: landing")
                bridge.land()
                code = EXIT_VEHICLE_LOST
        if code:
            break
        for n in names:
            if bridge.vehicles[n].phase != "lost":
                key = keys.body_state(n)
                smp = samples[n]
                flown = hw.acceleration == "reference" and bridge.vehicles[n].phase == "formation"
                a = u[n] if flown else smp.a  # Hardware.acceleration; off formation the HL commander flies
                node.publish(key, node.encoder.state(key, t, smp.p, smp.v, a))
        if sensing and k % sensor_every == 0:
            for n in leaders:
                smp = samples[n]
                if bridge.vehicles[n].phase == "lost" or smp.range_count == 0:
                    continue
                key = keys.body_range(n)
                for beam, distance in convert.ranges(smp.ranges, s.sensors.beams, s.sensors.range).items():
                    node.publish(key, node.encoder.range(key, t, beam, distance, s.sensors.range))
        if ticking:
            node.publish(keys.tick, node.encoder.tick(keys.tick, t, k))
        if k % health_every == 0:
            for v in bridge.vehicles.values():
                _publish_health(node, v, published)
        late = start + (k + 1) * dt - time.monotonic()
        if late > 0:
            node.stop.wait(late)
        stop_frame = node.estop  # set by the node on a valid frame on the estop key (it also sets stop)
        if stop_frame is None and node.stop.is_set():
            event(t, "*", "interrupted: landing")
            break
        with node.mail.cond:
            newest = {n: node.mail.latest.get(cmd_keys[n]) for n in names}
            latency = [
                node.mail.arrival[cmd_keys[n]][k] - published
                for n in names
                if k in node.mail.arrival[cmd_keys[n]]
            ]
        if stop_frame is not None:
            node.log.error("emergency stop (reason %d): stopping every motor", stop_frame.reason)
            bridge.emergency_stop()
            event(t, "*", "emergency stop")
            code = EXIT_ESTOP
            break
        now = time.monotonic()
        for n in names:
            v = bridge.vehicles[n]
            if v.phase != "formation" or v.reference is None:
                continue
            cmd = newest[n]
            if cmd is None:
                if now > first_deadline:
                    node.log.warning("%s: no command from its agent; landing", n)
                    event(t, n, "watchdog: no command")
                    v.land(hw.land_duration)
                    continue
                u[n] = np.zeros(3)
            elif t - cmd.t > hw.agent_land_after and not stalled:
                node.log.warning("%s: agent quiet for %.2f s; landing", n, t - cmd.t)
                event(t, n, f"watchdog: agent quiet for {t - cmd.t:.2f} s, landing")
                v.land(hw.land_duration)
                continue
            elif t - cmd.t > hw.agent_timeout:
                if n not in holding:
                    node.log.warning("%s: agent quiet for %.2f s; holding position", n, t - cmd.t)
                    event(t, n, f"watchdog: agent quiet for {t - cmd.t:.2f} s, holding")
                    holding.add(n)
                    v.reference.v = np.zeros(3)
                u[n] = np.zeros(3)
            else:
                holding.discard(n)
                if round(cmd.t / dt) < k:
                    missed += 1
                u[n] = saturate(cmd.u, hw.max_acceleration)
            v.reference.advance(u[n], dt, samples[n].p, hw.max_lead, hw.max_speed)
            if k % setpoint_every == 0:
                v.send(u[n])
        node.records.write(
            {
                "k": k,
                "p": [samples[n].p.tolist() for n in names],
                "v": [samples[n].v.tolist() for n in names],
                "u": [u[n].tolist() for n in names],
                "wall": time.monotonic(),
                "latency": latency,
            }
        )
        if k % 100 == 0:
            node.mail.forget_before(k - 2)
        if all(v.phase in ("landing", "landed", "lost", "stopped") for v in bridge.vehicles.values()):
            event(t, "*", "no vehicle left in formation")
            break
    else:  # the mission's last tick: a normal end, which the others must not take for a failure
        if peers is not None:
            peers.say("done")
    node.records.write({**node.summary(), "missed_ticks": missed, "events": events})
    return code


def _publish_health(node: Node, v: Any, now: float) -> None:
    key = node.keys.body_health(v.agent)
    node.publish(key, msgpack.packb(health(v, now), use_bin_type=True))
