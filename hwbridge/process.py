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
* with motion capture, a vehicle in formation whose poses stop for ``hardware.lost_after`` (the cameras
  lost it, or ``fcswarm mocap`` stopped): it lands, and with ``on_vehicle_lost = "land-all"`` every
  vehicle lands and the run ends (5); the same loss from take-off to tick 0 (the climb, the move to the
  starts, the wait for the other bridges) lands every vehicle of this bridge, tells the other bridges
  ``land-all`` (before tick 0 they then land too) and ends the run (3);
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

import numpy as np

from fcswarm.config.hardware import budget_warnings
from fcswarm.errors import FcswarmError
from fcswarm.protocol.keys import MOCAP, WORLD_SYSID, worlds
from fcswarm.protocol.limits import accepted
from fcswarm.runtime import relative
from fcswarm.runtime.node import Node
from hwbridge import convert
from hwbridge.bridge import Bridge, health
from hwbridge.extpos import Forwarder
from hwbridge.peers import SYNC_TIMEOUT, PeerBridges

START_MARGIN = 0.5
"""Tick 0 of every bridge is this long [s] after the last of them was ready."""
FIRST_COMMAND_TIMEOUT = 10.0
"""After the hand-over, how long [s] a vehicle hovers waiting for its agent's first command."""
MOCAP_WAIT = 30.0
"""With motion capture, how long [s] the arm check waits for ``fcswarm mocap`` to say it streams."""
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
        node.subscribe(node.keys.agent_command(name), "agent_command", sender=s.agent(name).id)
    mine = dataclasses.replace(hw, vehicles=tuple(v for v in hw.vehicles if v.agent in bridge.vehicles))
    for line in budget_warnings(mine, {a.name for a in s.leaders}):
        node.log.warning("radio budget: %s", line)
    if hw.mocap is not None:  # from the connect on: the estimators need poses before the arm check
        Forwarder(bridge.vehicles, hw.mocap).subscribe(node)
    bridge.connect()
    try:
        if hw.mocap is not None:  # its token says it streams: the arm check's wait starts with the poses
            deadline = time.monotonic() + MOCAP_WAIT
            while not node.is_alive(MOCAP) and time.monotonic() < deadline and not node.stop.is_set():
                node.stop.wait(0.1)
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
        start = agree_start(node, peers, bridge=bridge) if peers is not None else time.monotonic()
        if start is None or not bridge.hold(start, node.stop):
            lost = bridge.untracked()
            if lost and peers is not None:
                peers.say("land-all")  # at once, not when this bridge's session closes after the landing
            event = (
                f"no motion-capture pose for {', '.join(lost)} before tick 0" if lost else "no common start"
            )
            node.records.write({**node.summary(), "events": [{"t": 0.0, "event": event}]})
            return 0 if node.stop.is_set() else 3
        bridge.hand_over()
        return _fly(node, bridge, start, peers, ticking=names is None or node.name == next(iter(served)))
    finally:
        bridge.land()
        bridge.wait_landed(hw.land_duration + 3.0, lambda v: _publish_health(node, v, time.monotonic()))
        bridge.close()


def agree_start(
    node: Node, peers: PeerBridges, timeout: float = SYNC_TIMEOUT, bridge: Bridge | None = None
) -> float | None:
    """With several bridges, the monotonic instant of tick 0, the same for all of them, so that their
    ticks (and the agents' clocks, t = k·dt) agree: each says ``ready`` when its vehicles stood at their
    starts (:mod:`hwbridge.peers`), and tick 0 is the latest of those plus ``START_MARGIN`` on the wall
    clock (``time.time()``: one host, or hosts kept in step by NTP or PTP). ``None`` if stopped, if a
    peer bridge went away or said nothing for ``timeout``, or if a vehicle of ``bridge`` hovering for it
    loses its motion-capture poses (then this bridge leaves, and the others see it go)."""
    ready = time.time()
    deadline = time.monotonic() + timeout
    start: float | None = None
    while start is None or time.time() < start:
        peers.say("ready", ready)  # again and again: for peers that subscribe late
        heard = peers.all_ready() if start is None else None
        if heard is not None:
            start = max([ready, *heard.values()]) + START_MARGIN
            node.log.info("bridges %s ready: tick 0 in %.2f s", ", ".join(peers.peers), start - time.time())
        gone, landing = peers.gone(), peers.landing()
        if node.stop.is_set() or gone or landing or (start is None and time.monotonic() > deadline):
            if not node.stop.is_set():
                if gone:
                    why = f"{', '.join(gone)} went away"
                elif landing:
                    why = f"{', '.join(landing)} lands every vehicle"
                else:
                    why = f"no word from {', '.join(sorted(set(peers.peers) - set(peers.ready_at)))}"
                node.log.error(
                    "no common start with the other bridges (%s within %g s); landing", why, timeout
                )
            return None
        if bridge is None:
            node.stop.wait(0.05)
        elif not bridge.hold(time.monotonic() + 0.05, node.stop):
            return None
    return time.monotonic() - (time.time() - start)


STALL = 0.2
"""A loop iteration of the bridge this much later [s] than the one before (a loaded machine): nobody is
judged lost or quiet on that tick."""


def _fly(node: Node, bridge: Bridge, start: float, peers: PeerBridges | None, ticking: bool) -> int:
    """The formation phase from the monotonic instant ``start`` of tick 0 (:class:`Flight`)."""
    return Flight(node, bridge, start, peers, ticking).run()


class Flight:
    """The formation phase. Each tick is the same sequence of named steps: :meth:`_lost` →
    :meth:`_publish` → wait for the tick's end → :meth:`_stopped` (emergency stop, Ctrl-C) →
    :meth:`_steer` → :meth:`_record`.

    ``peers``: the other bridges; with ``on_vehicle_lost = "land-all"`` one of them landing everything,
    or going away before it said it was done, lands this one's vehicles too. ``ticking``: this bridge
    publishes the tick key (one sender per key: the first body server of the plan)."""

    def __init__(self, node: Node, bridge: Bridge, start: float, peers: PeerBridges | None, ticking: bool):
        self.node, self.bridge, self.start, self.peers, self.ticking = node, bridge, start, peers, ticking
        self.s, self.hw, self.keys = node.scenario, bridge.hw, node.keys
        self.dt = self.s.bodies.dt
        self.names = list(bridge.vehicles)
        self.leaders = [a.name for a in self.s.leaders if a.name in bridge.vehicles]
        self.cmd_keys = {n: self.keys.agent_command(n) for n in self.names}
        self.setpoint_every = max(1, round(1.0 / (self.hw.setpoint_rate * self.dt)))
        self.sensor_every = max(1, round(1.0 / (self.s.sensors.rate * self.dt)))
        self.health_every = max(1, round(1.0 / self.dt))
        self.bound = min(self.hw.max_acceleration, self.s.controller.u_max)  # on every command applied
        self.u = {n: np.zeros(3) for n in self.names}
        self.holding: set[str] = set()
        self.events: list[dict[str, Any]] = []
        self.missed = 0
        self.first_deadline = start + FIRST_COMMAND_TIMEOUT
        self.last_tick = time.monotonic()
        # the relative sensor: this bridge's vehicles and, from their body keys, the other bridges'
        self.nearby = relative.Sensor(node) if self.s.safety.avoidance else None
        self.theirs = [a.name for a in self.s.agents if a.name not in bridge.vehicles] if self.nearby else []
        for n in self.theirs:
            node.subscribe(self.keys.body_state(n), "body_state", sender=WORLD_SYSID)
        self.seen: dict[str, tuple[float, np.ndarray, np.ndarray]] = {}
        """Each vehicle's newest estimate for the relative sensor: (mission time, p, v)."""

    def event(self, t: float, name: str, text: str) -> None:
        self.events.append({"t": t, "agent": name, "event": text})

    def run(self) -> int:
        node, bridge, dt = self.node, self.bridge, self.dt
        code = 0
        for k in range(round(self.s.run.duration / dt) + 1):
            t = k * dt
            published = time.monotonic()
            samples = {n: v.snapshot() for n, v in bridge.vehicles.items()}
            stalled = published - self.last_tick > STALL  # this process was late: judge nobody now
            self.last_tick = published
            code = self._lost(t, published, samples, stalled)
            if code:
                break
            self._publish(t, k, published, samples)
            late = self.start + (k + 1) * dt - time.monotonic()
            if late > 0:
                node.stop.wait(late)
            stopped = self._stopped(t)
            if stopped is not None:  # Ctrl-C (0) or an emergency stop
                code = stopped
                break
            with node.mail.cond:
                newest = {n: node.mail.latest.get(key) for n, key in self.cmd_keys.items()}
                arrival = node.mail.arrival
                latency = [arrival[key][k] - published for key in self.cmd_keys.values() if k in arrival[key]]
            self._steer(t, k, newest, samples, stalled)
            self._record(k, published, samples, latency)
            if k % 100 == 0:
                node.mail.forget_before(k - 2)
            if all(v.phase in ("landing", "landed", "lost", "stopped") for v in bridge.vehicles.values()):
                self.event(t, "*", "no vehicle left in formation")
                break
        else:  # the mission's last tick: a normal end, which the others must not take for a failure
            if self.peers is not None:
                self.peers.say("done")
        tick0 = time.time() - (time.monotonic() - self.start)  # tick 0 on the wall clock the bridges agree on
        summary = {**node.summary(), "missed_ticks": self.missed, "events": self.events, "tick0": tick0}
        node.records.write(summary)
        return code

    # -- the steps of a tick ---------------------------------------------------------------------------

    def _lost(self, t: float, published: float, samples: dict[str, Any], stalled: bool) -> int:
        """Vehicles whose log stream stopped are lost; with ``land-all`` that (or another bridge landing
        everything, or going away) lands every vehicle: returns EXIT_VEHICLE_LOST, else 0."""
        node, bridge, hw, peers = self.node, self.bridge, self.hw, self.peers
        code = 0
        for n, v in bridge.vehicles.items():
            if v.phase == "lost" or (stalled and v.lost is None):
                continue
            silent = published - samples[n].state_at
            unseen = published - samples[n].pose_at if hw.mocap is not None else 0.0
            if (
                v.lost is None
                and silent <= hw.lost_after
                and unseen > hw.lost_after
                and v.phase == "formation"
            ):
                # still on the radio, but the cameras lost it: its estimate drifts on the IMU alone
                node.log.error("%s: no motion-capture pose for %.1f s; landing", n, unseen)
                self.event(t, n, f"no motion-capture pose for {unseen:.1f} s: landing")
                v.land(hw.land_duration)
                if hw.on_vehicle_lost == "land-all":
                    node.log.error("hardware.on_vehicle_lost = land-all: landing every vehicle")
                    bridge.land()
                    code = EXIT_VEHICLE_LOST
                continue
            if v.lost is not None or silent > hw.lost_after:
                v.lost = v.lost or f"no log data for {silent:.1f} s"
                v.phase, v.track = "lost", None
                node.log.error("%s (%s) lost: %s", n, v.uri, v.lost)
                self.event(t, n, f"lost: {v.lost}")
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
                self.event(t, "*", f"bridge {', '.join(why)}: landing")
                bridge.land()
                code = EXIT_VEHICLE_LOST
        return code

    def _publish(self, t: float, k: int, published: float, samples: dict[str, Any]) -> None:
        """Each vehicle's state on its body key (the acceleration per ``Hardware.acceleration``) with its
        relative sensor and, for leaders at sensor ticks, its ranges in the same sample
        (:data:`fcswarm.protocol.wire.CARRIES`), the tick, and once a second each vehicle's link health."""
        node, s, hw, keys, vehicles = self.node, self.s, self.hw, self.keys, self.bridge.vehicles
        out: dict[str, list[bytes]] = {}
        for n in self.names:
            if vehicles[n].phase != "lost":
                smp = samples[n]
                flown = hw.acceleration == "reference" and vehicles[n].phase == "formation"
                a = self.u[n] if flown else smp.a  # off formation the HL commander flies
                out[n] = [node.encoder.state(keys.body_state(n), t, smp.p, smp.v, a)]
        if self.nearby is not None:
            for n, frames in self._nearby(self.nearby, t, k, samples).items():
                out[n] += frames
        if s.goal is not None and k % self.sensor_every == 0:
            for n in self.leaders:
                smp = samples[n]
                if n not in out or smp.range_count == 0:
                    continue
                key = keys.body_range(n)
                for beam, distance in convert.ranges(smp.ranges, s.sensors.beams, s.sensors.range).items():
                    out[n].append(node.encoder.range(key, t, beam, distance, s.sensors.range))
        for n, frames in out.items():
            node.publish(keys.body_state(n), *frames)
        if self.ticking:
            node.publish(keys.tick, node.encoder.tick(keys.tick, t, k))
        if k % self.health_every == 0:
            for v in vehicles.values():
                _publish_health(node, v, published)

    def _nearby(
        self, nearby: relative.Sensor, t: float, k: int, samples: dict[str, Any]
    ) -> dict[str, list[bytes]]:
        """Each flying vehicle's relative sensor frames: every vehicle within range, this bridge's at their
        estimates of this tick, the other bridges' at their newest body state, carried to this tick at
        its velocity (forward, or back when this bridge runs late). A lost vehicle, this bridge's or
        another's, stays at its last estimate carried forward for ``links.stale_after``, then is left out."""
        node, s, vehicles = self.node, self.s, self.bridge.vehicles
        flying = {n for n in self.names if vehicles[n].phase != "lost"}
        for n in flying:
            self.seen[n] = (t, samples[n].p, samples[n].v)
        with node.mail.cond:
            for n in self.theirs:
                st = node.mail.latest.get(self.keys.body_state(n))
                if st is not None:
                    self.seen[n] = (st.t, st.p, st.v)
        estimates = {
            n: (p + v * (t - at), v)
            for n, (at, p, v) in self.seen.items()
            if abs(t - at) <= s.links.stale_after
        }
        names = [a.name for a in s.agents if a.name in estimates]
        p = np.array([estimates[n][0] for n in names], float).reshape(-1, 3)
        v = np.array([estimates[n][1] for n in names], float).reshape(-1, 3)
        return nearby.frames(t, k, names, p, v, flying)

    def _stopped(self, t: float) -> int | None:
        """An emergency stop (a valid frame on the estop key; the node also sets its stop flag) stops
        every motor: EXIT_ESTOP. Ctrl-C / SIGTERM ends the flight: 0 (every vehicle then lands). ``None``
        to fly on."""
        node = self.node
        stop_frame = node.estop
        if stop_frame is None and node.stop.is_set():
            self.event(t, "*", "interrupted: landing")
            return 0
        if stop_frame is not None:
            node.log.error("emergency stop (reason %d): stopping every motor", stop_frame.reason)
            self.bridge.emergency_stop()
            self.event(t, "*", "emergency stop")
            return EXIT_ESTOP
        return None

    def _steer(
        self, t: float, k: int, newest: dict[str, Any], samples: dict[str, Any], stalled: bool
    ) -> None:
        """Each vehicle in formation: its agent's newest command, bounded, into its reference and, at the
        setpoint rate, a full-state setpoint; the watchdogs hold or land a vehicle whose agent is quiet."""
        node, hw, dt = self.node, self.hw, self.dt
        now = time.monotonic()
        for n in self.names:
            v = self.bridge.vehicles[n]
            if v.phase != "formation" or v.track is None:
                continue
            cmd = newest[n]
            if cmd is None:
                if now > self.first_deadline:
                    node.log.warning("%s: no command from its agent; landing", n)
                    self.event(t, n, "watchdog: no command")
                    v.land(hw.land_duration)
                    continue
                self.u[n] = np.zeros(3)
            elif t - cmd.t > hw.agent_land_after and not stalled:
                node.log.warning("%s: agent quiet for %.2f s; landing", n, t - cmd.t)
                self.event(t, n, f"watchdog: agent quiet for {t - cmd.t:.2f} s, landing")
                v.land(hw.land_duration)
                continue
            elif t - cmd.t > hw.agent_timeout:
                if n not in self.holding:
                    node.log.warning("%s: agent quiet for %.2f s; holding position", n, t - cmd.t)
                    self.event(t, n, f"watchdog: agent quiet for {t - cmd.t:.2f} s, holding")
                    self.holding.add(n)
                    v.track.v = np.zeros(3)
                self.u[n] = np.zeros(3)
            else:
                self.holding.discard(n)
                if round(cmd.t / dt) < k:
                    self.missed += 1
                self.u[n] = accepted(cmd.u, self.bound)
            v.track.advance(self.u[n], dt, samples[n].p, hw.max_lead, hw.max_speed)
            if k % self.setpoint_every == 0:
                v.send(self.u[n])

    def _record(self, k: int, published: float, samples: dict[str, Any], latency: list[float]) -> None:
        """The tick's record: ``published`` is when tick k's states went out, ``wall`` when its commands
        were sent on (both ``time.monotonic()``)."""
        self.node.records.write(
            {
                "k": k,
                "published": published,
                "p": [samples[n].p.tolist() for n in self.names],
                "v": [samples[n].v.tolist() for n in self.names],
                "u": [self.u[n].tolist() for n in self.names],
                "wall": time.monotonic(),
                "latency": latency,
            }
        )


def _publish_health(node: Node, v: Any, now: float) -> None:
    key = node.keys.body_health(v.agent)
    node.publish_record(key, health(v, now))
