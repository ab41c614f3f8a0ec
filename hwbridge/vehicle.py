"""One Crazyflie over cflib: a bounded connect, the parameters the bridge needs, its log blocks, and the
commands the mission sends (high-level take-off/go-to/land, full-state setpoints, emergency stop).

cflib's ``SyncCrazyflie.open_link`` waits without a timeout and blocks forever on a silent peer
(docs/crazyflie.md §1.1), so this uses the asynchronous ``Crazyflie.open_link`` and waits for
``fully_connected`` on its own event, with the scenario's ``hardware.connect_timeout``.
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fcswarm.config.hardware import DECKS, Hardware
from fcswarm.errors import FcswarmError
from hwbridge import convert
from hwbridge.setpoint import Track, full_state

log = logging.getLogger(__name__)

CONTROLLERS = {"mellinger": 2, "lee": 5}
ESTIMATORS = {"kalman": 2}
PARAM_TIMEOUT = 3.0
LOG_START_TIMEOUT = 3.0
TS_WRAP = 1 << 24
"""The log timestamp is a 24-bit millisecond counter (wraps every ~4.7 h)."""


STABLE_SAMPLES = 10
"""Health samples (2 Hz: 5 s) over which a Kalman variance that stays above ``hardware.max_variance``
counts as converged when it no longer moves by more than STABLE_SPREAD: cflib's own
``reset_estimator.wait_for_position_estimator`` waits for 10 samples at 500 ms within 0.001 of each
other. Positioning systems whose variance never falls that low (Loco, Flow) converge this way."""
STABLE_SPREAD = 0.001


def init_drivers() -> Any:
    """cflib, its link drivers initialised once; a one-line error if the ``hw`` extra is missing."""
    try:
        import cflib.crtp
    except ImportError:
        raise FcswarmError('cflib is not installed: pip install -e ".[hw]"') from None
    if not getattr(init_drivers, "done", False):
        cflib.crtp.init_drivers()
        init_drivers.done = True  # type: ignore[attr-defined]
    return cflib


def one_line(message: object) -> str:
    """cflib's link-error text on one line: its first line and, if it carries a traceback, the
    exception's last line (``ConnectionRefusedError: [Errno 111] Connection refused``)."""
    lines = [line.strip() for line in str(message).splitlines() if line.strip()]
    if not lines:
        return ""
    if any(line.startswith("Traceback") for line in lines):
        return f"{lines[0]}: {lines[-1]}"
    return " ".join(lines)


def toc_cache() -> Path:
    """Where cflib keeps TOCs by CRC ($XDG_CACHE_HOME/fcswarm/cflib): a reconnect skips the item
    downloads, one radio round trip each on hardware."""
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    path = base / "fcswarm" / "cflib"
    path.mkdir(parents=True, exist_ok=True)
    return path


@dataclass
class Sample:
    """The newest log values of one vehicle, with when they arrived (host monotonic time)."""

    p: np.ndarray = field(default_factory=lambda: np.zeros(3))
    v: np.ndarray = field(default_factory=lambda: np.zeros(3))
    a: np.ndarray = field(default_factory=lambda: np.zeros(3))
    ranges: dict[str, float] = field(default_factory=dict)
    """range.* in mm, as logged."""
    vbat: float = math.nan
    info: int = 0
    variance: float = math.nan
    """The largest of the Kalman filter's position variances kalman.varP{X,Y,Z} [m²]."""
    variance_spread: float = math.nan
    """How much each of them moved over the last STABLE_SAMPLES health samples, the largest [m²]; NaN
    until that many have arrived."""
    state_at: float = -math.inf
    state_count: int = 0
    range_count: int = 0
    vehicle_ms: int = -1
    """The unwrapped vehicle timestamp of the newest state sample [ms]."""
    offset: float = math.inf
    """min(host receipt − vehicle time) [s]: the clock offset plus the smallest link delay."""
    log_age: float = math.nan
    """How old the newest state sample was when it arrived, beyond the smallest delay seen [s]."""
    pose_at: float = -math.inf
    """When the newest motion-capture pose was forwarded to it (host monotonic time)."""
    pose_count: int = 0


class Vehicle:
    """One Crazyflie flying one agent. Thread-safe: cflib calls back from its own threads."""

    def __init__(self, agent: str, uri: str, leader: bool, hw: Hardware) -> None:
        self.agent, self.uri, self.leader, self.hw = agent, uri, leader, hw
        self.cf: Any = None
        self.lock = threading.Lock()
        self.sample = Sample()
        self.latency_ms = math.nan
        self.lost: str | None = None
        """Why the link is gone (cflib's connection_lost message, or "silent")."""
        self.phase = "disconnected"
        self.start: np.ndarray | None = None
        """Where it stands on the floor before take-off (x, y of its scenario start): the estimator's
        initial position, which a Flow-deck vehicle keeps as its origin."""
        self.track: Track | None = None
        self.setpoints = 0
        self._fully = threading.Event()
        self._failed: list[str] = []
        self._configs: list[Any] = []
        self._variances: deque[list[float]] = deque(maxlen=STABLE_SAMPLES)

    # -- connect ---------------------------------------------------------------------------------

    def connect(self, timeout: float) -> None:
        """Open the link and download the TOCs and parameter values within ``timeout`` [s]."""
        cflib = init_drivers()
        from cflib.crazyflie import Crazyflie

        self.cf = cf = Crazyflie(rw_cache=str(toc_cache()))
        cf.fully_connected.add_callback(lambda uri: self._fully.set())
        cf.connection_failed.add_callback(self._on_failed)
        cf.connection_lost.add_callback(self._on_lost)
        cf.link_statistics.latency_updated.add_callback(self._on_latency)
        del cflib
        opener = threading.Thread(target=self._open, name=f"open-{self.agent}", daemon=True)
        opener.start()
        if not self._fully.wait(timeout) or self._failed:
            reason = self._failed[0] if self._failed else f"no answer within {timeout:g} s"
            self.close()
            raise FcswarmError(f"{self.agent} ({self.uri}): cannot connect: {reason}")
        self.phase = "connected"

    def _open(self) -> None:
        try:
            self.cf.open_link(self.uri)
        except Exception as exc:  # a driver that raises (no dongle, USB permissions)
            self._on_failed(self.uri, str(exc))

    def _on_failed(self, uri: str, message: str) -> None:
        self._failed.append(one_line(message) or "connection failed")
        self._fully.set()

    def _on_lost(self, uri: str, message: str) -> None:
        with self.lock:
            self.lost = one_line(message) or "link lost"

    def _on_latency(self, ms: float) -> None:
        self.latency_ms = float(ms)

    def configure(self) -> None:
        """Estimator, a controller with acceleration feed-forward, the HL commander, then the log
        blocks: the state (position float, velocity and acceleration FP16, acceleration in g), on leaders
        the multi-ranger (uint16 mm), and a slow health block (battery, supervisor, Kalman variance)."""
        controller = CONTROLLERS[self.hw.controller]
        self._set("stabilizer.estimator", ESTIMATORS[self.hw.estimator])
        self._set("stabilizer.controller", controller)
        if self._has("commander.enHighLevel"):
            self._set("commander.enHighLevel", 1)  # older builds need it; removed from newer ones
        if self.start is not None and self._has("kalman.initialX"):  # where the reset starts it
            for axis, value in zip("XYZ", (self.start[0], self.start[1], 0.0), strict=True):
                self._set(f"kalman.initial{axis}", float(value))
        self._set("kalman.resetEstimation", 1)  # restart the estimator where the vehicle stands ...
        self._set("kalman.resetEstimation", 0)  # ... the arm check waits for it to converge
        from cflib.crazyflie.log import LogConfig

        blocks: list[tuple[str, float, list[tuple[str, str]], Any]] = [
            ("state", self.hw.state_rate, list(convert.STATE_BLOCK), self._on_state),
            (
                "health",
                2.0,
                [("pm.vbat", "float"), ("supervisor.info", "uint16_t")]
                + [(f"kalman.varP{c}", "float") for c in "XYZ"],
                self._on_health,
            ),
        ]
        if self.leader:
            beams = [(f"range.{b}", "uint16_t") for b in convert.RANGE_BEAMS]
            blocks.append(("range", self.hw.range_rate, beams, self._on_range))
        for name, rate, variables, callback in blocks:
            period = max(10, round(100.0 / rate) * 10)  # ms, a multiple of 10
            config = LogConfig(name=name, period_in_ms=period)
            for var, fetch in variables:
                config.add_variable(var, fetch)
            try:
                self.cf.log.add_config(config)
            except (KeyError, AttributeError) as exc:
                raise FcswarmError(f"{self.agent}: log block {name!r} refused: {exc}") from None
            config.data_received_cb.add_callback(callback)
            config.start()
            self._configs.append(config)
        deadline = time.monotonic() + LOG_START_TIMEOUT
        while not all(c.started for c in self._configs):
            if time.monotonic() > deadline:
                late = [c.name for c in self._configs if not c.started]
                raise FcswarmError(f"{self.agent}: log blocks {', '.join(late)} did not start")
            time.sleep(0.01)
        self.phase = "configured"

    def deck_found(self, deck: str) -> bool:
        """Whether the firmware detected ``deck`` (a name of :data:`fcswarm.config.hardware.DECKS`): its
        ``deck.<driver>`` parameter exists (the driver is built in) and reads 1."""
        name = f"deck.{DECKS[deck]}"
        if self.cf is None or self.cf.param.toc.get_element_by_complete_name(name) is None:
            return False
        return int(float(self.cf.param.get_value(name))) == 1

    def _has(self, name: str) -> bool:
        return self.cf.param.toc.get_element_by_complete_name(name) is not None

    def _set(self, name: str, value: float) -> None:
        """Set a parameter and wait until the vehicle reads it back (a float to float32's precision)."""
        self.cf.param.set_value(name, value)
        deadline = time.monotonic() + PARAM_TIMEOUT
        while time.monotonic() < deadline:
            try:
                if abs(float(self.cf.param.get_value(name)) - value) <= 1e-6 * max(1.0, abs(value)):
                    return
            except (KeyError, ValueError):
                break
            time.sleep(0.01)
        raise FcswarmError(f"{self.agent}: parameter {name} did not take the value {value}")

    # -- log callbacks ---------------------------------------------------------------------------

    def _on_state(self, ts: int, values: dict[str, float], config: Any) -> None:
        now = time.monotonic()
        p, v = convert.position_velocity(values)
        a = convert.acceleration(values)
        with self.lock:
            s = self.sample
            if s.vehicle_ms >= 0:  # unwrap the 24-bit counter
                previous = s.vehicle_ms % TS_WRAP
                wraps = s.vehicle_ms - previous
                ms = wraps + ts if ts >= previous - TS_WRAP // 2 else wraps + TS_WRAP + ts
            else:
                ms = ts
            s.vehicle_ms = ms
            s.offset = min(s.offset, now - ms / 1000.0)
            s.log_age = now - (ms / 1000.0 + s.offset)
            s.p, s.v, s.a, s.state_at = p, v, a, now
            s.state_count += 1

    def _on_range(self, ts: int, values: dict[str, float], config: Any) -> None:
        with self.lock:
            self.sample.ranges = {k.removeprefix("range."): float(x) for k, x in values.items()}
            self.sample.range_count += 1

    def _on_health(self, ts: int, values: dict[str, float], config: Any) -> None:
        with self.lock:
            self.sample.vbat = float(values["pm.vbat"])
            self.sample.info = int(values["supervisor.info"])
            variances = [float(values[f"kalman.varP{c}"]) for c in "XYZ"]
            self.sample.variance = max(variances)
            self._variances.append(variances)
            if len(self._variances) == STABLE_SAMPLES:
                history = np.array(self._variances)
                self.sample.variance_spread = float((history.max(axis=0) - history.min(axis=0)).max())

    def snapshot(self) -> Sample:
        with self.lock:
            s = self.sample
            return Sample(**{**s.__dict__, "ranges": dict(s.ranges)})

    def silent_for(self, now: float) -> float:
        with self.lock:
            return now - self.sample.state_at

    # -- commands --------------------------------------------------------------------------------

    def takeoff(self, height: float, duration: float) -> None:
        self.cf.high_level_commander.takeoff(height, duration)
        self.phase = "taking-off"

    def go_to(self, p: np.ndarray, duration: float) -> None:
        self.cf.high_level_commander.go_to(float(p[0]), float(p[1]), float(p[2]), 0.0, duration)

    def hand_over(self) -> None:
        """From here the formation controller flies it: the reference starts at the measured state."""
        s = self.snapshot()
        self.track = Track.start(s.p, s.v)
        self.phase = "formation"

    def send(self, u: np.ndarray) -> None:
        """One full-state setpoint (p_ref, v_ref, u_i as acceleration feed-forward, yaw 0, rates 0)."""
        assert self.track is not None
        pos, vel, acc, quat = full_state(self.track, u)
        self.cf.commander.send_full_state_setpoint(pos, vel, acc, quat, 0.0, 0.0, 0.0)
        self.setpoints += 1

    def send_pose(self, p: np.ndarray, q: tuple[float, float, float, float] | None) -> None:
        """An external pose for its estimator (motion capture): extpose with the attitude ``q`` (w, x, y,
        z), else extpos (position only), in the room's frame [m]."""
        x, y, z = (float(c) for c in p)
        if q is None:
            self.cf.extpos.send_extpos(x, y, z)
        else:
            w, qx, qy, qz = q
            self.cf.extpos.send_extpose(x, y, z, qx, qy, qz, w)  # cflib's order: x, y, z, w
        with self.lock:
            self.sample.pose_at = time.monotonic()
            self.sample.pose_count += 1

    def land(self, duration: float) -> None:
        """Hand the commander back to the HL planner and land straight down: notify-stop immediately
        followed by the HL land (the planner would otherwise feed null setpoints)."""
        if self.phase in ("landing", "landed", "stopped", "lost"):
            return
        if self.phase == "formation":
            self.cf.commander.send_notify_setpoint_stop()
        self.cf.high_level_commander.land(0.0, duration)
        self.track = None
        self.phase = "landing"

    def emergency_stop(self) -> None:
        """Motors off and locked: the supervisor's emergency stop (protocol ≥ 12), else the legacy
        localization packet, whichever this firmware understands."""
        if self.cf is None:
            return
        if self.cf.platform.get_protocol_version() >= 12:
            self.cf.supervisor.send_emergency_stop()
        else:
            self.cf.loc.send_emergency_stop()
        self.track = None
        self.phase = "stopped"

    def close(self) -> None:
        """Close the link (cflib sends a zero-thrust setpoint first: only on the ground or stopped)."""
        if self.cf is not None:
            try:
                self.cf.close_link()
            except Exception as exc:  # a half-open link: nothing left to do but say so
                log.debug("%s: close_link: %s", self.agent, exc)
            self.cf.link_statistics.stop()  # its ping thread is not a daemon: it would keep us alive
