"""One emulated Crazyflie's firmware: CRTP packets in → packets out, and its flight, without any I/O.

What it reproduces (docs/crazyflie.md; firmware module in brackets):

* the connect sequence cflib needs answered: link source string, protocol version 12, log reset, log and
  parameter TOCs (V2), memory count 0, parameter reads, echo pings [crtpservice, platformservice];
* the log engine: create/append (V2) / start (10 ms units) / stop / delete / reset with the firmware's
  limits (26 bytes of variables per block, 16 blocks, 128 variables) and errno replies, fetch-as type
  conversion (e.g. float → FP16) and the 24-bit millisecond timestamp; all blocks are dropped when the
  radio has been silent for 1 s [log.c, radiolink.c];
* parameters: read, write (echoed), set-by-name; ``stabilizer.stop`` stops the motors,
  ``kalman.resetEstimation`` makes the position variance jump and reconverge [param_logic.c];
* setpoints: full-state (int16 mm, mm/s, mm/s², compressed quaternion, mrad/s), position (yaw in
  degrees), velocity-world, stop, RPYT; notify-setpoint-stop [crtp_commander_generic.c];
* the high-level commander: take-off, land, go-to (v2 commands), stop, with group masks; low-level
  setpoints win over it and stop its planner [crtp_commander_high_level.c];
* external positions (motion capture): extpos (localization port, channel 0) and extpose (channel 1,
  type 8) are the estimator's only position source when the vehicle has no positioning deck
  (``external``): the estimate is then the newest external position, carried forward with the
  vehicle's motion; each one updates the Kalman variance P to P·R/(P + R), R = ``locSrv.extPosStdDev``²,
  and it grows once they stop [crtp_localization_service.c, kalman_core.c];
* the commander watchdog: 0.5 s without a low-level setpoint → level out (x/y released, height held),
  2 s → motors off and locked; the emergency stop (supervisor port, legacy localization packet, the
  1 s emergency-stop watchdog) → motors off and locked [supervisor.c];
* its flight: :class:`simworld.bodies.Bodies` at ``dt`` (double integrator + inner lag)
  driven by a Mellinger-like tracking law a = a_ref + kp (p_ref − p) + kd (v_ref − v); with the PID
  controller selected (``stabilizer.controller`` 0 or 1) the velocity and acceleration references are
  ignored, as the firmware's position PID does; with motors off it falls and rests on the floor (z = 0).

Logged values follow the firmware's units: ``stateEstimate.a*`` in g in the world frame with gravity
removed from ``az``, ``stateEstimateZ.*`` in mm, mm/s and mm/s² (``az`` including gravity), ``range.*``
in mm with 32767 for "no valid reading".
"""

from __future__ import annotations

import math
import struct
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from fcswarm.config.hardware import DECKS
from simworld.bodies import Bodies
from simworld.cfemu import crtp
from simworld.cfemu.toc import LOG_TOC, PARAM_DEFAULTS, PARAM_INDEX, PARAM_TOC, crc
from simworld.positioning import Estimator

GRAVITY = 9.81
"""GRAVITY_MAGNITUDE of the firmware [m/s²]; the unit of stateEstimate.a*."""
MAX_LOG_LEN = 26
MAX_BLOCKS = 16
MAX_OPS = 128
WDT_LEVEL = 0.5
WDT_SHUTDOWN = 2.0
ESTOP_WATCHDOG = 1.0
RADIO_TIMEOUT = 1.0
INVALID_RANGE = 32767
VARIANCE_CAP = 100.0
"""The Kalman filter's cap on a position variance [m²]: what it reads with no position source."""
EXTPOS_FRESH = 0.1
"""External positions no older than this [s] keep the variance falling; after it, it grows (at
EXTPOS_GROWTH m²/s, to VARIANCE_CAP): dead reckoning on the IMU."""
EXTPOS_GROWTH = 1.0
EXT_POSE = 8
"""The generic localization packet type of an extpose (cflib's ``Localization.EXT_POSE``)."""
LANDED_HEIGHT = 0.03
# Mellinger-like tracking gains (the firmware's mass-normalised defaults, roughly) [1/s², 1/s]
KP_XY, KD_XY, KP_Z, KD_Z = 15.0, 7.5, 40.0, 13.0
A_MAX = 2.0 * GRAVITY

ENOENT, E2BIG, ENOMEM, ENOEXEC, EEXIST = 2, 7, 12, 8, 17

# log control commands
LOG_DELETE, LOG_START, LOG_STOP, LOG_RESET, LOG_CREATE_V2, LOG_APPEND_V2, LOG_START_V2 = 2, 3, 4, 5, 6, 7, 8
SETPOINT_STOP, SETPOINT_FULL, SETPOINT_POSITION, SETPOINT_VELOCITY = 0, 6, 7, 8
SETPOINT_ZDISTANCE, SETPOINT_HOVER = 9, 10
SETPOINT_SIZES = {SETPOINT_STOP: None, SETPOINT_FULL: 28, SETPOINT_POSITION: 16, SETPOINT_VELOCITY: 16}
SETPOINT_SIZES |= {SETPOINT_ZDISTANCE: 16, SETPOINT_HOVER: 16}
HL_SET_GROUP_MASK, HL_STOP, HL_TAKEOFF_2, HL_LAND_2, HL_GO_TO_2 = 0, 3, 7, 8, 12


@dataclass(frozen=True)
class Setpoint:
    """A decoded low-level setpoint, in SI units and the world frame (ENU)."""

    kind: str
    """"full", "position", "velocity", "stop", "rpyt", "hover", "zdistance"."""
    t: float
    position: tuple[float, float, float] | None = None
    velocity: tuple[float, float, float] | None = None
    acceleration: tuple[float, float, float] | None = None
    quaternion: tuple[float, float, float, float] | None = None
    rates: tuple[float, float, float] | None = None
    """Roll, pitch, yaw rates [rad/s]."""
    yaw: float | None = None
    """Position setpoint yaw [deg], as sent."""


class Trajectory:
    """A quintic from (p0, v0, a = 0) to (p1, 0, 0) over ``duration``: the shape of the HL planner's
    take-off, land and go-to polynomials."""

    def __init__(self, t0: float, p0: np.ndarray, v0: np.ndarray, p1: np.ndarray, duration: float) -> None:
        self.t0, self.T = t0, max(duration, 1e-3)
        T = self.T
        m = np.array(
            [
                [1, 0, 0, 0, 0, 0],
                [0, 1, 0, 0, 0, 0],
                [0, 0, 2, 0, 0, 0],
                [1, T, T**2, T**3, T**4, T**5],
                [0, 1, 2 * T, 3 * T**2, 4 * T**3, 5 * T**4],
                [0, 0, 2, 6 * T, 12 * T**2, 20 * T**3],
            ]
        )
        rhs = np.stack([p0, v0, np.zeros(3), p1, np.zeros(3), np.zeros(3)])
        self.c = np.linalg.solve(m, rhs)  # (6, 3)
        self.end = np.asarray(p1, float)

    def finished(self, t: float) -> bool:
        return t - self.t0 >= self.T

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        s = min(max(t - self.t0, 0.0), self.T)
        powers = np.array([1, s, s**2, s**3, s**4, s**5])
        d1 = np.array([0, 1, 2 * s, 3 * s**2, 4 * s**3, 5 * s**4])
        d2 = np.array([0, 0, 2, 6 * s, 12 * s**2, 20 * s**3])
        return powers @ self.c, d1 @ self.c, d2 @ self.c


@dataclass
class _Block:
    ops: list[tuple[int, int]] = field(default_factory=list)
    """(TOC index, fetch-as type) per variable."""
    period: float = 0.0
    started: bool = False
    due: float = 0.0

    def size(self) -> int:
        return sum(crtp.LOG_TYPES[t][1] for _, t in self.ops)


class Firmware:
    """One vehicle. ``handle`` answers a received datagram, ``log_packets`` emits the due log blocks,
    ``step`` advances the flight by one tick. Times are the emulator's clock [s]."""

    def __init__(
        self,
        position: tuple[float, float, float],
        dt: float,
        lag: float = 0.03,
        multiranger: bool = False,
        vbat: float = 4.1,
        boot: float = 0.0,
        estimator: Estimator | None = None,
        decks: tuple[str, ...] = (),
        relative: bool = False,
        external: bool = False,
    ) -> None:
        self.body = Bodies(np.array([position], float), np.zeros((1, 3)), np.zeros((1, 3)), lag, estimator)
        """Its flight: the one body model of every simulated world (:class:`simworld.bodies.Bodies`), with
        the scenario's positioning model as its state estimator (:mod:`simworld.positioning`)."""
        self.relative = relative
        """Flow-deck positioning: the estimate is where it moved since the estimator's reset, from
        ``kalman.initialX/Y/Z`` (0 at power-on), not where it is in the room."""
        self.frame = np.zeros(3)
        """The estimate's origin minus the room's [m]: ``initial − position`` in x and y at the last reset
        (relative); 0 in z."""
        if relative:  # switched on where it stands: it reads (0, 0) there, its height from the z-ranger
            self.frame[:2] = -np.array(position, float)[:2]
        self.external = external
        """Motion capture: the position estimate comes from external positions (extpos, extpose) only."""
        self.extpos: np.ndarray | None = None
        """The newest external position's offset from the true position when it arrived [m] (``None``
        until one arrives after the last reset: the estimate then sits at ``kalman.initialX/Y``, 0)."""
        self.extpos_at = -math.inf
        self.dt, self.boot = dt, boot
        self.params: dict[str, float] = dict(PARAM_DEFAULTS)
        self.params["deck.bcMultiranger"] = 1 if multiranger else 0
        for deck in decks:  # what the scenario says is mounted (fcswarm.config.hardware.DECKS)
            self.params[f"deck.{DECKS[deck]}"] = 1
        self._estimate = self._estimated()
        self.vbat = vbat
        self.blocks: dict[int, _Block] = {}
        self.motors = False
        self.locked = False
        self.emergency = False
        self.low_priority = False
        """Low-level setpoints hold the commander (until notify-stop or the watchdog)."""
        self.last_setpoint: Setpoint | None = None
        self.setpoint_at = -math.inf
        self.level_z: float | None = None
        self.hl: Trajectory | None = None
        self.landing = False
        self.estop_deadline: float | None = None
        self.last_rx = -math.inf
        self.variance = VARIANCE_CAP if external else 1e-4
        self.variance_floor = 1e-4
        """Where the position variance settles after a reset (Lighthouse-like; a Loco or Flow estimate
        settles higher, above hardware.max_variance)."""
        self.ranges: dict[str, int] = {}
        self.counts: Counter[str] = Counter()
        self.setpoint_hooks: list[Callable[[Setpoint, float], None]] = []
        """Called with every decoded low-level setpoint and its receipt time (benchmarks, tests)."""
        self.events: list[tuple[float, str]] = []
        self.log_crc, self.param_crc = crc(LOG_TOC), crc(PARAM_TOC)

    # -- packets in ------------------------------------------------------------------------------

    def handle(self, datagram: bytes, now: float) -> list[bytes]:
        """The datagrams this firmware sends in answer to one received datagram."""
        if not datagram:
            return []
        self.last_rx = now
        if crtp.is_null(datagram[0]) and len(datagram) == 1:
            return [b"\xff"]  # a scan probe or a poll: answer with a null packet
        port, channel = crtp.split_header(datagram[0])
        data = datagram[1:]
        handler = {
            crtp.PORT_LINK: self._link,
            crtp.PORT_PLATFORM: self._platform,
            crtp.PORT_LOG: self._log,
            crtp.PORT_PARAM: self._param,
            crtp.PORT_MEM: self._mem,
            crtp.PORT_COMMANDER: self._rpyt,
            crtp.PORT_SETPOINT_GENERIC: self._generic,
            crtp.PORT_SETPOINT_HL: self._high_level,
            crtp.PORT_SUPERVISOR: self._supervisor,
            crtp.PORT_LOCALIZATION: self._localization,
        }.get(port)
        if handler is None:
            self.counts["ignored"] += 1
            return []
        try:
            replies = handler(channel, data, now)
        except (struct.error, IndexError, KeyError, ValueError):
            self.counts["malformed"] += 1
            return []
        return [bytes([crtp.header(port, ch)]) + payload for ch, payload in replies]

    def _link(self, ch: int, data: bytes, now: float) -> list[tuple[int, bytes]]:
        if ch == 0:  # echo (cflib's 10 Hz latency ping)
            self.counts["ping"] += 1
            return [(0, data)]
        if ch == 1:  # source: the magic string that selects protocol versioning in cflib
            return [(1, b"Bitcraze Crazyflie".ljust(crtp.MAX_PAYLOAD, b"\0"))]
        return []  # sink, null

    def _platform(self, ch: int, data: bytes, now: float) -> list[tuple[int, bytes]]:
        if ch != 1 or not data:
            return []
        if data[0] == 0:
            return [(1, bytes([0]) + struct.pack("<i", crtp.PROTOCOL_VERSION))]
        if data[0] == 1:
            return [(1, b"\x01cfemu")]
        if data[0] == 2:
            return [(1, b"\x02CF21")]
        return []

    def _mem(self, ch: int, data: bytes, now: float) -> list[tuple[int, bytes]]:
        if ch == 0 and data[:1] == b"\x01":
            return [(0, b"\x01\x00")]  # no memories
        return []

    # -- log -------------------------------------------------------------------------------------

    def _log(self, ch: int, data: bytes, now: float) -> list[tuple[int, bytes]]:
        if ch == 0:  # TOC
            if data[0] == 3:
                return [(0, struct.pack("<BHIBB", 3, len(LOG_TOC), self.log_crc, MAX_BLOCKS, MAX_OPS))]
            if data[0] == 2:
                ident = struct.unpack("<H", data[1:3])[0]
                if ident < len(LOG_TOC):
                    return [(0, data[:3] + LOG_TOC[ident].item())]
            return []
        if ch != 1:
            return []
        cmd = data[0]
        if cmd == LOG_RESET:
            self.blocks.clear()
            return [(1, bytes([LOG_RESET, 0, 0]))]
        ident = data[1]
        if cmd in (LOG_CREATE_V2, LOG_APPEND_V2):
            return [(1, bytes([cmd, ident, self._add_ops(cmd, ident, data[2:])]))]
        block = self.blocks.get(ident)
        if block is None:
            return [(1, bytes([cmd, ident, ENOENT]))]
        if cmd in (LOG_START, LOG_START_V2):
            ms = data[2] * 10 if cmd == LOG_START else struct.unpack("<H", data[2:4])[0]
            block.period = max(ms, 10) / 1000.0
            block.started, block.due = True, now
            self.counts["log.start"] += 1
        elif cmd == LOG_STOP:
            block.started = False
        elif cmd == LOG_DELETE:
            del self.blocks[ident]
        else:
            return [(1, bytes([cmd, ident, ENOEXEC]))]
        return [(1, bytes([cmd, ident, 0]))]

    def _add_ops(self, cmd: int, ident: int, entries: bytes) -> int:
        if cmd == LOG_CREATE_V2:
            if ident in self.blocks:
                return EEXIST
            if len(self.blocks) >= MAX_BLOCKS:
                return ENOMEM
        elif ident not in self.blocks:
            return ENOENT
        ops = []
        for k in range(0, len(entries) - 2, 3):
            type_byte, var = entries[k], struct.unpack("<H", entries[k + 1 : k + 3])[0]
            if var >= len(LOG_TOC):
                return ENOENT  # unknown variable (or a raw memory address, which this firmware lacks)
            fetch = type_byte & 0x0F or LOG_TOC[var].type
            if fetch not in crtp.LOG_TYPES:
                return ENOENT
            ops.append((var, fetch))
        block = self.blocks.get(ident, _Block())
        if sum(len(b.ops) for b in self.blocks.values()) + len(ops) > MAX_OPS:
            return ENOMEM
        if block.size() + sum(crtp.LOG_TYPES[t][1] for _, t in ops) > MAX_LOG_LEN:
            return E2BIG
        block.ops.extend(ops)
        self.blocks[ident] = block
        return 0

    def log_packets(self, now: float) -> list[bytes]:
        """The log data packets due at ``now`` (channel 2: block id, 24-bit ms timestamp, values)."""
        if now - self.last_rx > RADIO_TIMEOUT and self.blocks:
            self.blocks.clear()  # the radio has been silent: the firmware drops every block
            self.events.append((now, "radio-timeout"))
        due = [(i, b) for i, b in self.blocks.items() if b.started and now >= b.due]
        if not due:
            return []
        values = self.log_values()
        stamp = round((now - self.boot) * 1000) & 0xFFFFFF
        out = []
        for ident, block in due:
            block.due += block.period
            if block.due <= now:  # late by more than a period: no burst to catch up
                block.due = now + block.period
            body = b"".join(
                crtp.pack_value(crtp.LOG_TYPES[t][0], values[LOG_TOC[v].full]) for v, t in block.ops
            )
            out.append(bytes([crtp.header(crtp.PORT_LOG, 2), ident]) + stamp.to_bytes(3, "little") + body)
        return out

    def log_values(self) -> dict[str, float]:
        """Every log variable's current value, in the firmware's units."""
        p, v, a = self.estimate
        g = a / GRAVITY  # world-frame acceleration in g, gravity removed (kalmanCoreExternalizeState)
        out: dict[str, float] = {}
        for k, axis in enumerate("xyz"):
            out[f"stateEstimate.{axis}"] = p[k]
            out[f"stateEstimate.v{axis}"] = v[k]
            out[f"stateEstimate.a{axis}"] = g[k]
            out[f"stateEstimateZ.{axis}"] = p[k] * 1000
            out[f"stateEstimateZ.v{axis}"] = v[k] * 1000
        out["stateEstimateZ.ax"] = g[0] * GRAVITY * 1000
        out["stateEstimateZ.ay"] = g[1] * GRAVITY * 1000
        out["stateEstimateZ.az"] = (g[2] + 1.0) * GRAVITY * 1000  # compressState: gravity included
        out.update({f"stateEstimate.{n}": 0.0 for n in ("roll", "pitch", "yaw", "qx", "qy", "qz")})
        out["stateEstimate.qw"] = 1.0
        out["stateEstimateZ.quat"] = 3 << 30  # w is the largest component, the others 0
        out.update({f"stateEstimateZ.rate{n}": 0.0 for n in ("Roll", "Pitch", "Yaw")})
        for beam in ("front", "back", "left", "right", "up", "zrange"):
            out[f"range.{beam}"] = self.ranges.get(beam, INVALID_RANGE)
        for axis in ("X", "Y", "Z"):
            out[f"kalman.varP{axis}"] = self.variance
        out["pm.vbat"] = self.vbat
        out["pm.state"] = 0
        out["supervisor.info"] = self.supervisor_bits()
        return out

    # -- parameters ------------------------------------------------------------------------------

    def _param(self, ch: int, data: bytes, now: float) -> list[tuple[int, bytes]]:
        if ch == 0:
            if data[0] == 3:
                return [(0, struct.pack("<BHI", 3, len(PARAM_TOC), self.param_crc))]
            if data[0] == 2:
                ident = struct.unpack("<H", data[1:3])[0]
                if ident < len(PARAM_TOC):
                    return [(0, data[:3] + PARAM_TOC[ident].item())]
            return []
        if ch == 1:  # read
            ident = struct.unpack("<H", data[:2])[0]
            if ident >= len(PARAM_TOC):
                return [(1, data[:2] + bytes([ENOENT]))]
            entry = PARAM_TOC[ident]
            fmt = crtp.PARAM_TYPES[entry.type & 0x0F]
            return [(1, data[:2] + b"\0" + crtp.pack_value(fmt, self.params[entry.full]))]
        if ch == 2:  # write: the firmware echoes the packet
            ident = struct.unpack("<H", data[:2])[0]
            entry = PARAM_TOC[ident]
            if entry.type & crtp.PARAM_READ_ONLY:
                return []
            fmt = crtp.PARAM_TYPES[entry.type & 0x0F]
            (value,) = struct.unpack(fmt, data[2 : 2 + struct.calcsize(fmt)])
            self._set_param(entry.full, float(value), now)
            return [(2, data)]
        if ch == 3 and data[0] == 0:  # set by name: [0, group\0name\0, type, value]
            group, name, rest = data[1:].split(b"\0", 2)
            full = f"{group.decode()}.{name.decode()}"
            entry = PARAM_TOC[PARAM_INDEX[full]]
            fmt = crtp.PARAM_TYPES[entry.type & 0x0F]
            (value,) = struct.unpack(fmt, rest[1 : 1 + struct.calcsize(fmt)])
            if not entry.type & crtp.PARAM_READ_ONLY:
                self._set_param(full, float(value), now)
        return []

    def _set_param(self, name: str, value: float, now: float) -> None:
        self.params[name] = value
        self.counts[f"param.{name}"] += 1
        if name == "stabilizer.stop" and value:
            self.emergency_stop(now, "stabilizer.stop")
        if name == "kalman.resetEstimation" and value:
            self.variance = 1.0
            self.extpos = None
            if self.relative:  # the filter restarts at the initial position, wherever it stands
                initial = np.array([self.params[f"kalman.initial{c}"] for c in "XY"], float)
                self.frame[:2] = initial - self.p[:2]  # height stays absolute: the deck's z-ranger
                self._estimate = self._estimated()

    # -- commanders ------------------------------------------------------------------------------

    def _rpyt(self, ch: int, data: bytes, now: float) -> list[tuple[int, bytes]]:
        *_, thrust = struct.unpack("<fffH", data[:14])
        self._low_level(Setpoint("stop" if thrust == 0 else "rpyt", now), now)
        return []

    def _generic(self, ch: int, data: bytes, now: float) -> list[tuple[int, bytes]]:
        if ch == 1:  # meta: notify-setpoint-stop hands the commander back to the HL planner
            if data[0] == 0:
                self.low_priority = False
                self.level_z = None
                self.counts["notify_stop"] += 1
            return []
        kind, body = data[0], data[1:]
        size = SETPOINT_SIZES.get(kind, -1)
        if size == -1 or (size is not None and len(body) != size):
            self.counts["malformed"] += 1
            return []
        if kind == SETPOINT_STOP:
            sp = Setpoint("stop", now)
        elif kind == SETPOINT_FULL:
            x = struct.unpack("<hhhhhhhhhIhhh", body)
            sp = Setpoint(
                "full",
                now,
                position=(x[0] / 1000, x[1] / 1000, x[2] / 1000),
                velocity=(x[3] / 1000, x[4] / 1000, x[5] / 1000),
                acceleration=(x[6] / 1000, x[7] / 1000, x[8] / 1000),
                quaternion=crtp.decompress_quaternion(x[9]),
                rates=(x[10] / 1000, x[11] / 1000, x[12] / 1000),
            )
        elif kind == SETPOINT_POSITION:
            px, py, pz, yaw = struct.unpack("<ffff", body)
            sp = Setpoint("position", now, position=(px, py, pz), yaw=yaw)
        elif kind == SETPOINT_VELOCITY:
            vx, vy, vz, yawrate = struct.unpack("<ffff", body)
            sp = Setpoint("velocity", now, velocity=(vx, vy, vz), rates=(0.0, 0.0, math.radians(yawrate)))
        else:
            sp = Setpoint("hover" if kind == SETPOINT_HOVER else "zdistance", now)
        self._low_level(sp, now)
        return []

    def _low_level(self, sp: Setpoint, now: float) -> None:
        self.counts[f"setpoint.{sp.kind}"] += 1
        self.last_setpoint, self.setpoint_at = sp, now
        for hook in self.setpoint_hooks:
            hook(sp, now)
        if self.locked:
            return
        self.low_priority = True
        self.level_z = None
        self.hl, self.landing = None, False  # any low-level setpoint stops the HL planner
        self.motors = sp.kind not in ("stop",)

    def _high_level(self, ch: int, data: bytes, now: float) -> list[tuple[int, bytes]]:
        cmd = data[0]
        if cmd == HL_SET_GROUP_MASK:
            self.params["hlCommander.groupmask"] = data[1]
            return []
        group = data[1]
        mask = int(self.params["hlCommander.groupmask"])
        if group != 0 and not group & mask:
            return []
        self.counts[f"hl.{cmd}"] += 1
        if self.locked or (self.low_priority and now - self.setpoint_at <= WDT_LEVEL):
            self.counts["hl.refused"] += 1
            return []  # a low-level stream has priority; the HL planner's output is ignored
        self.low_priority = False
        if cmd == HL_STOP:
            self.hl, self.landing = None, False
            self.events.append((now, "hl-stop"))
        elif cmd in (HL_TAKEOFF_2, HL_LAND_2):
            _, _, height, _yaw, _current, duration = struct.unpack("<BBff?f", data[:15])
            target = np.array([self.p_hat[0], self.p_hat[1], height])
            self.hl = Trajectory(now, self.p_hat.copy(), self.v_hat.copy(), target, duration)
            self.landing = cmd == HL_LAND_2
            self.motors = True
            self.events.append((now, "land" if self.landing else "takeoff"))
        elif cmd == HL_GO_TO_2:
            _, _, relative, _linear, x, y, z, _yaw, duration = struct.unpack("<BBBBfffff", data[:24])
            target = np.array([x, y, z]) + (self.p_hat if relative else 0.0)
            self.hl = Trajectory(now, self.p_hat.copy(), self.v_hat.copy(), target, duration)
            self.landing = False
            self.motors = True
            self.events.append((now, "go_to"))
        return []

    # -- supervisor / emergency stop -------------------------------------------------------------

    def _supervisor(self, ch: int, data: bytes, now: float) -> list[tuple[int, bytes]]:
        cmd = data[0]
        if ch == 0 and cmd == 0x0C:
            return [(0, struct.pack("<BH", 0x8C, self.supervisor_bits()))]
        if ch == 1:
            if cmd == 0x03:
                self.emergency_stop(now, "supervisor")
            elif cmd == 0x04:
                self.estop_deadline = now + ESTOP_WATCHDOG
            elif cmd == 0x01:
                self.counts["arming"] += 1
        return []

    def _localization(self, ch: int, data: bytes, now: float) -> list[tuple[int, bytes]]:
        if ch == 0:  # extpos: x, y, z float [m]
            self._external(np.array(struct.unpack("<fff", data[:12]), float), now, "extpos")
        elif ch == 1 and data[0] == EXT_POSE:  # extpose: x, y, z, qx, qy, qz, qw
            self._external(np.array(struct.unpack("<fff", data[1:13]), float), now, "extpose")
        elif ch == 1 and data[0] == 3:
            self.emergency_stop(now, "localization")
        elif ch == 1 and data[0] == 4:
            self.estop_deadline = now + ESTOP_WATCHDOG
        return []

    def _external(self, p: np.ndarray, now: float, kind: str) -> None:
        """An external position (in the room's frame), as the Kalman filter takes it: with ``external``
        the estimate moves to it; a vehicle with its own positioning deck only counts it."""
        self.counts[kind] += 1
        if not self.external or not np.isfinite(p).all():
            return
        self.extpos = p - self.p
        self.extpos_at = now
        self._estimate = self._estimated()
        r = self.params["locSrv.extPosStdDev"] ** 2  # the Kalman update of a position measured with it
        self.variance = self.variance * r / (self.variance + r)

    def emergency_stop(self, now: float, source: str) -> None:
        if not self.emergency:
            self.events.append((now, f"estop:{source}"))
        self.counts["estop"] += 1
        self.motors, self.locked, self.emergency = False, True, True
        self.hl, self.landing, self.low_priority = None, False, False

    def supervisor_bits(self) -> int:
        """supervisor.info: 0 can be armed, 1 armed, 2 auto-armed, 3 can fly, 4 flying, 6 locked,
        8 HL active, 9 HL trajectory finished."""
        bits = 0b111
        if not self.locked:
            bits |= 1 << 3
        if self.flying:
            bits |= 1 << 4
        if self.locked:
            bits |= 1 << 6
        if self.hl is not None and not self.low_priority:
            bits |= 1 << 8
        return bits

    @property
    def p(self) -> np.ndarray:
        """Its true position [m] (a view into :attr:`body`: writable in place)."""
        return self.body.p[0]  # type: ignore[no-any-return]

    @p.setter
    def p(self, value: np.ndarray) -> None:
        self.body.p[0] = value

    @property
    def v(self) -> np.ndarray:
        return self.body.v[0]  # type: ignore[no-any-return]

    @v.setter
    def v(self, value: np.ndarray) -> None:
        self.body.v[0] = value

    @property
    def a(self) -> np.ndarray:
        return self.body.a[0]  # type: ignore[no-any-return]

    @a.setter
    def a(self, value: np.ndarray) -> None:
        self.body.a[0] = value

    @property
    def estimate(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(p̂, v̂, â): what its estimator believes, what it logs and what its own controller tracks with
        (with an exact positioning model, the true state itself)."""
        if self.body.exact and not self.external:
            return self.p + self.frame, self.v, self.a
        return self._estimate

    @property
    def p_hat(self) -> np.ndarray:
        """Its estimated position [m]."""
        return self.estimate[0]

    @property
    def v_hat(self) -> np.ndarray:
        return self.estimate[1]

    def _estimated(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if self.external:
            if self.extpos is None:  # nothing heard since the reset: where the filter was started
                initial = np.array([self.params[f"kalman.initial{c}"] for c in "XY"] + [0.0], float)
                return initial, np.zeros(3), np.zeros(3)
            return self.p + self.extpos, self.v.copy(), self.a.copy()
        p, v, a = self.body.measure()
        return p[0] + self.frame, v[0].copy(), a[0].copy()

    @property
    def flying(self) -> bool:
        return self.motors and self.p[2] > LANDED_HEIGHT

    # -- flight ----------------------------------------------------------------------------------

    def step(self, now: float) -> None:
        """Advance the flight by one tick ``dt`` ending at ``now``."""
        dt = self.dt
        if self.estop_deadline is not None and now > self.estop_deadline:
            self.emergency_stop(now, "watchdog")
            self.estop_deadline = None
        if self.external and now - self.extpos_at > EXTPOS_FRESH:
            self.variance = min(VARIANCE_CAP, self.variance + EXTPOS_GROWTH * dt)
        elif self.variance > self.variance_floor:
            self.variance = max(self.variance_floor, self.variance * math.exp(-dt / 0.3))
        u = self._command(now)
        if u is None:  # motors off: it falls
            self.body.step(np.array([[0.0, 0.0, -GRAVITY]]), dt, lag=0.0)
        else:
            norm = float(np.linalg.norm(u))
            if norm > A_MAX:
                u = u * (A_MAX / norm)
            self.body.step(u[None], dt)
        if self.p[2] <= 0.0:  # the floor
            self.p[2] = 0.0
            if self.v[2] < 0 or not self.motors:
                self.v[:] = 0.0
                self.a[:] = 0.0
        if self.motors:
            self.vbat = max(3.0, self.vbat - 0.0015 * dt)
        self._estimate = self._estimated()

    def _command(self, now: float) -> np.ndarray | None:
        """The acceleration the controller asks for, or ``None`` with the motors off."""
        if not self.motors or self.locked:
            return None
        if self.low_priority:
            age = now - self.setpoint_at
            sp = self.last_setpoint
            if age > WDT_SHUTDOWN:
                self.events.append((now, "watchdog-shutdown"))
                self.motors, self.locked, self.low_priority = False, True, False
                return None
            if age > WDT_LEVEL or sp is None:
                if self.level_z is None:
                    self.level_z = float(self.p_hat[2])
                    self.events.append((now, "watchdog-level"))
                return self._track(
                    np.array([self.p_hat[0], self.p_hat[1], self.level_z]), None, None, level=True
                )
            return self._follow(sp)
        if self.hl is None:
            return None  # the HL planner is stopped: null setpoints, motors off
        p_ref, v_ref, a_ref = self.hl.at(now)
        if self.landing and self.hl.finished(now) and self.p[2] <= LANDED_HEIGHT + 0.02:
            self.motors, self.hl, self.landing = False, None, False
            self.events.append((now, "landed"))
            return None
        return self._track(p_ref, v_ref, a_ref)

    def _follow(self, sp: Setpoint) -> np.ndarray | None:
        if sp.kind in ("full", "position"):
            v = None if sp.velocity is None else np.array(sp.velocity)
            a = None if sp.acceleration is None else np.array(sp.acceleration)
            return self._track(np.array(sp.position), v, a)
        if sp.kind == "velocity":
            gain = np.array([KD_XY, KD_XY, KD_Z])
            return np.asarray(gain * (np.array(sp.velocity) - self.v_hat))
        return self._track(self.p_hat.copy(), None, None, level=True)  # hover/zdistance/RPYT: hold

    def _track(
        self, p_ref: np.ndarray, v_ref: np.ndarray | None, a_ref: np.ndarray | None, level: bool = False
    ) -> np.ndarray:
        """a = a_ref + kp (p_ref − p) + kd (v_ref − v) (Mellinger, Lee); the PID controller (0, 1) replaces
        v_ref by its position loop and has no acceleration feed-forward; level: x/y released."""
        pid = self.params["stabilizer.controller"] in (0, 1)
        v_ref = np.zeros(3) if v_ref is None or pid else v_ref
        a_ref = np.zeros(3) if a_ref is None or pid else a_ref
        kp = np.array([KP_XY, KP_XY, KP_Z])
        kd = np.array([KD_XY, KD_XY, KD_Z])
        u: np.ndarray = a_ref + kp * (p_ref - self.p_hat) + kd * (v_ref - self.v_hat)
        if level:
            u[:2] = 0.0  # roll = pitch = 0: no horizontal thrust
        return u
