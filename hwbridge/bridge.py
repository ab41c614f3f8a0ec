"""Every Crazyflie of a scenario through the mission phases, without the swarm's keys (those are
:mod:`hwbridge.process`'s):

1. connect (all in parallel, each within ``hardware.connect_timeout``), set parameters, start logs;
2. arm checks: a state estimate arriving (with motion capture, its poses being forwarded), battery ≥
   ``min_vbat``, the estimator converged (Kalman position variance ≤ ``max_variance``, or no longer
   moving over 5 s, as cflib waits for it), the decks it must carry detected (those the scenario
   lists, a leader's multiranger when the planner needs beams), not locked, standing within 0.5 m
   (horizontally) of its start;
3. take-off through the high-level commander to the start height, then go-to the start position;
4. hand-over: each reference starts at its measured state; the formation controller flies;
5. landing (mission end, Ctrl-C, a quiet agent, a lost vehicle with ``land-all``) through the HL
   commander, or an emergency stop (motors off, locked) for a frame on the ``estop`` key.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from fcswarm.config.hardware import DECKS, require_vehicles, required_decks
from fcswarm.config.scenario import Scenario
from fcswarm.errors import FcswarmError
from hwbridge.vehicle import STABLE_SAMPLES, STABLE_SPREAD, Vehicle

log = logging.getLogger(__name__)

LOCKED_BIT = 1 << 6
START_TOLERANCE = 0.5
"""How far [m, horizontally] a vehicle may stand from its start position at the arm check."""
ARRIVE_TOLERANCE = 0.15
"""How close [m] to its start position a vehicle must come before the hand-over."""
ARM_WAIT = 10.0
"""How long [s] the arm check waits for first samples and for the estimators to converge."""


class Bridge:
    """The Crazyflies of the agents ``names`` (default every agent of ``s``)."""

    def __init__(self, s: Scenario, names: tuple[str, ...] | None = None) -> None:
        require_vehicles(s.hardware, [a.name for a in s.agents])
        assert s.hardware is not None
        self.s, self.hw = s, s.hardware
        self.vehicles: dict[str, Vehicle] = {}
        for a in s.agents:
            if names is not None and a.name not in names:
                continue
            v = self.hw.vehicle(a.name)
            assert v is not None
            self.vehicles[a.name] = Vehicle(a.name, v.uri, a.role == "leader", self.hw)
        rangers = [a.name for a in s.leaders] if s.goal is not None else []
        self.decks = {
            n: required_decks(v, rangers) for n in self.vehicles if (v := self.hw.vehicle(n)) is not None
        }
        """The decks each vehicle must carry: those the scenario lists, and a leader's multiranger."""
        self.starts = {
            a.name: np.array(a.position, float)
            for a in s.agents
            if a.position is not None and a.name in self.vehicles
        }
        for name, start in self.starts.items():
            self.vehicles[name].start = start

    # -- set-up ----------------------------------------------------------------------------------

    def connect(self) -> None:
        """Connect and configure every vehicle in parallel; on any failure close them all and raise
        the first failure (one line)."""
        errors = self.connect_each()
        if errors:
            self.close()
            ordered = [errors[n] for n in self.vehicles if n in errors]
            more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
            raise FcswarmError(ordered[0] + more)

    def connect_each(self) -> dict[str, str]:
        """Connect and configure every vehicle in parallel; what went wrong with each that failed (one
        line each). The others stay connected."""
        errors: dict[str, str] = {}

        def one(v: Vehicle) -> None:
            try:
                v.connect(self.hw.connect_timeout)
                v.configure()
            except FcswarmError as exc:
                errors[v.agent] = str(exc)
            except Exception as exc:  # cflib raising from a half-open link
                errors[v.agent] = f"{v.agent} ({v.uri}): {type(exc).__name__}: {exc}"

        threads = [threading.Thread(target=one, args=(v,), daemon=True) for v in self.vehicles.values()]
        for t in threads:
            t.start()
        for t in threads:
            t.join(self.hw.connect_timeout + 15.0)
        for (name, v), thread in zip(self.vehicles.items(), threads, strict=True):
            if thread.is_alive() and name not in errors:
                errors[name] = f"{name} ({v.uri}): did not finish connecting"
        return errors

    def arm_check(self, stop: threading.Event) -> list[str]:
        """Problems that forbid take-off (empty: go). Waits up to 10 s for the first samples and for
        every estimator to converge (:meth:`converged`; the estimators were just reset)."""
        self.settle(stop)
        return [problem for name in self.vehicles for problem in self.problems(name)]

    def settle(self, stop: threading.Event, names: list[str] | None = None) -> None:
        """Wait up to ARM_WAIT for every vehicle of ``names`` (default all) to send its first samples and
        for its estimator to converge."""
        deadline = time.monotonic() + ARM_WAIT
        vehicles = [self.vehicles[n] for n in (self.vehicles if names is None else names)]
        while time.monotonic() < deadline and not stop.is_set():
            samples = [v.snapshot() for v in vehicles]
            if all(s.state_count > 0 and not math.isnan(s.vbat) and self.converged(s) for s in samples):
                break
            stop.wait(0.05)

    def problems(self, name: str) -> list[str]:
        """What forbids vehicle ``name`` to take off now (empty: go), one line each."""
        v = self.vehicles[name]
        problems: list[str] = []
        s = v.snapshot()
        if s.state_count == 0:
            return [f"{name}: no state estimate arrives over the link"]
        if math.isnan(s.vbat):
            problems.append(f"{name}: no battery reading arrives over the link")
        elif s.vbat < self.hw.min_vbat:
            problems.append(f"{name}: battery {s.vbat:.2f} V < hardware.min_vbat {self.hw.min_vbat} V")
        if self.hw.mocap is not None and s.pose_count == 0:
            entry = self.hw.vehicle(name)
            body = entry.rigid_body if entry is not None else name
            problems.append(
                f"{name}: no motion-capture pose forwarded (nothing on mocap/{name}/pose: is fcswarm mocap "
                f"running, and does the tracking system see rigid body {body!r}?)"
            )  # the cause, before the estimator it leaves without a position
        elif name in self.untracked():
            problems.append(f"{name}: no motion-capture pose for {time.monotonic() - s.pose_at:.1f} s")
        if not math.isnan(s.variance) and not self.converged(s):
            if s.variance > self.hw.max_settled_variance:
                moving = f"and above hardware.max_settled_variance {self.hw.max_settled_variance}: is a "
                moving += "positioning system heard?"
            elif math.isnan(s.variance_spread):
                moving = "too few samples to tell whether it has settled"
            else:
                window = STABLE_SAMPLES / 2
                moving = f"and still moving by {s.variance_spread:.3g} m² over the last {window:g} s"
            problems.append(
                f"{name}: estimator not converged (position variance {s.variance:.3g} m² > "
                f"hardware.max_variance {self.hw.max_variance}, {moving})"
            )
        for deck in self.decks.get(name, []):
            if not v.deck_found(deck):
                why = "; the planner needs a leader's beams" if deck == "multiranger" and v.leader else ""
                problems.append(f"{name}: no {deck} deck detected (deck.{DECKS[deck]} is not 1){why}")
        if s.info & LOCKED_BIT:
            problems.append(f"{name}: the supervisor is locked (emergency stop or crash); reboot it")
        start = self.starts.get(name)
        if start is not None and math.dist(s.p[:2], start[:2]) > START_TOLERANCE:
            problems.append(
                f"{name}: stands {math.dist(s.p[:2], start[:2]):.2f} m from its start; place it under "
                f"({start[0]:.2f}, {start[1]:.2f})"
            )
        return problems

    def untracked(self) -> list[str]:
        """With motion capture, the vehicles whose newest pose went out more than ``hardware.lost_after``
        ago: their estimators run on the IMU alone."""
        if self.hw.mocap is None:
            return []
        now = time.monotonic()
        return [n for n, v in self.vehicles.items() if now - v.snapshot().pose_at > self.hw.lost_after]

    def converged(self, s: Any) -> bool:
        """The estimator has converged: its position variance is below ``hardware.max_variance``, or it
        is below ``hardware.max_settled_variance`` and has stopped moving (STABLE_SPREAD over
        STABLE_SAMPLES health samples, as cflib waits). A variance held at the firmware's cap of 100 m²
        (no positioning system heard) never moves, and never passes."""
        if s.variance <= self.hw.max_variance:
            return True
        if s.variance > self.hw.max_settled_variance:  # e.g. the firmware's cap of 100 m²: no position source
            return False
        return not math.isnan(s.variance_spread) and s.variance_spread < STABLE_SPREAD

    def take_off(self, stop: threading.Event) -> bool:
        """Take off to the start heights, go to the start positions; ``False`` if stopped or a vehicle
        did not arrive (then everything lands)."""
        if self.untracked():  # since the arm check
            log.error("no motion-capture pose for %s; not taking off", ", ".join(self.untracked()))
            return False
        for name, v in self.vehicles.items():
            v.takeoff(float(self.starts[name][2]), self.hw.takeoff_duration)
        if not self.hold(time.monotonic() + self.hw.takeoff_duration, stop):
            return False
        for name, v in self.vehicles.items():
            v.go_to(self.starts[name], self.hw.goto_duration)
        deadline = time.monotonic() + self.hw.goto_duration + 5.0
        if not self.hold(time.monotonic() + self.hw.goto_duration, stop):
            return False
        while True:
            away = {n: math.dist(v.snapshot().p, self.starts[n]) for n, v in self.vehicles.items()}
            far = {n: d for n, d in away.items() if d > ARRIVE_TOLERANCE}
            if not far:
                return True
            if time.monotonic() > deadline:
                worst = max(far, key=lambda n: far[n])
                log.error("%s did not reach its start position (%.2f m away); landing", worst, far[worst])
                return False
            if not self.hold(time.monotonic() + 0.05, stop):
                return False

    def hold(self, until: float, stop: threading.Event) -> bool:
        """Wait, the vehicles hovering or flying what they were told, until the monotonic instant
        ``until``; ``False`` (logged) as soon as a vehicle's motion-capture poses stop
        (:meth:`untracked`: its estimator would drift on the IMU alone), or if stopped."""
        while not stop.is_set():
            lost = self.untracked()
            if lost:
                log.error("no motion-capture pose for %s; landing", ", ".join(lost))
                return False
            left = until - time.monotonic()
            if left <= 0:
                return True
            stop.wait(min(0.05, left))
        return False

    def hand_over(self) -> None:
        for v in self.vehicles.values():
            v.hand_over()

    # -- ending ----------------------------------------------------------------------------------

    def land(self, names: list[str] | None = None) -> None:
        for name in names or list(self.vehicles):
            v = self.vehicles[name]
            if v.lost is None:
                try:
                    v.land(self.hw.land_duration)
                except Exception as exc:
                    log.error("%s: land failed: %s", name, exc)

    def wait_landed(self, timeout: float, report: Callable[[Vehicle], None] | None = None) -> bool:
        """Wait until no landing vehicle is above 0.05 m (each below it is then ``landed``), at most
        ``timeout`` s; ``report`` is called with every vehicle at the start, twice a second and at the
        end (its health on the swarm's keys, so a ground station sees the landing)."""
        deadline = time.monotonic() + timeout
        reported = -math.inf
        landed = False
        while True:
            for v in self.vehicles.values():
                if v.phase == "landing" and v.snapshot().p[2] <= 0.05:
                    v.phase = "landed"
            landed = not any(v.phase == "landing" for v in self.vehicles.values())
            now = time.monotonic()
            if report is not None and (landed or now >= deadline or now - reported >= 0.5):
                for v in self.vehicles.values():
                    report(v)
                reported = now
            if landed or now >= deadline:
                return landed
            time.sleep(0.05)

    def emergency_stop(self) -> None:
        for name, v in self.vehicles.items():
            try:
                v.emergency_stop()
            except Exception as exc:
                log.error("%s: emergency stop failed: %s", name, exc)

    def close(self) -> None:
        for v in self.vehicles.values():
            v.close()


def health(v: Vehicle, now: float) -> dict[str, Any]:
    """The msgpack record on ``body/<name>/health``: link and log staleness of one Crazyflie."""
    s = v.snapshot()
    return {
        "agent": v.agent,
        "uri": v.uri,
        "phase": v.phase,
        "lost": v.lost,
        "latency_ms": None if math.isnan(v.latency_ms) else v.latency_ms,
        "since_state_s": None if s.state_count == 0 else now - s.state_at,
        "log_age_s": None if math.isnan(s.log_age) else s.log_age,
        "state_samples": s.state_count,
        "range_samples": s.range_count,
        "setpoints": v.setpoints,
        "vbat": None if math.isnan(s.vbat) else s.vbat,
        "supervisor": s.info,
        "variance": None if math.isnan(s.variance) else s.variance,
        "since_pose_s": None if s.pose_count == 0 else now - s.pose_at,
        "poses": s.pose_count,
    }
