"""The wire: MAVLink 2 frames of the pymavlink-generated dialect (no port, no mavutil), packed and, when
well-formed, parsed with its layouts as precompiled structs (:mod:`fcswarm.protocol.frames`); any other frame
is handed to pymavlink's ``decode()``, which names its fault (docs/wire.md §1.7).

Every telemetry sample on a key of :mod:`fcswarm.protocol.keys` is one frame, except that a body's sample
to its agent also carries its relative sensor's and its beams' frames (:data:`CARRIES`, docs/wire.md
§4.1), each still the frame of its own key. The controller works in
one world frame (ENU, z up); this module is the only place that converts to and from MAVLink's local NED
frame: (x, y, z)_NED = (y, x, −z)_ENU for positions, velocities and accelerations. MAVLink carries float32, so
every value crosses the wire rounded to float32 (:func:`quantise`); ranges travel in whole centimetres
(DISTANCE_SENSOR).

:class:`Encoder` stamps frames with the process's system id and keeps one sequence counter per published
key (pymavlink's ``pack()`` does not advance it; docs/wire.md §1.2). :class:`Decoder` never raises:
a frame that does not decode, has the wrong message type for its key or carries non-finite values is
dropped and counted, and gaps in a key's sequence numbers are counted as lost frames.

With a swarm key (32 bytes, never in a scenario: :func:`load_key`), frames are MAVLink 2 signed, and
every signing stream is bound to the key it is published on: its secret is derived from the swarm key and
the key (:func:`stream_secret`) and its link id from the key (:func:`link_id`). A signed frame moved to
another key (the world's ``body/L1/state`` frames re-published on ``body/F1/state``, one agent's state on
another's key) therefore fails the check on receipt, although it carries a valid signature for the key it
was sent on; the decoder drops and counts it (``wrong key``, or ``forged`` when the link ids collide),
with unsigned, forged and replayed frames. Replay windows are kept per receiving key. The decoder verifies
the signature before it stores a stream's timestamp, as MAVLink's C library does; pymavlink stores it
first, so one forged frame with a far-future timestamp would lock a stream out (docs/wire.md §2.4).

A frame longer than a MAVLink 2 frame can be (:data:`MAX_FRAME`) is refused before any decoding.
"""

from __future__ import annotations

import hashlib
import hmac
import math
import os
import secrets
import time
import zlib
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from fcswarm.config.scenario import BEAM_DIRECTIONS
from fcswarm.errors import FcswarmError
from fcswarm.protocol import frames
from fcswarm.protocol.dialect import fcswarm_v20 as mav
from fcswarm.protocol.keys import PLANNER_SYSID

KEY_ENV = "FCSWARM_SWARM_KEY"
"""Environment variable that may hold the swarm key (64 hex digits)."""
_EPOCH_2015 = 1420070400


def new_key() -> bytes:
    """A fresh 32-byte swarm key."""
    return secrets.token_bytes(32)


def write_key(path: Any, key: bytes) -> None:
    """Write a key file (64 hex digits) readable by its owner only."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    os.fchmod(fd, 0o600)  # also when the file existed
    with os.fdopen(fd, "w") as f:
        f.write(key.hex() + "\n")


def seal(secret: bytes | None, text: str) -> str:
    """An HMAC-SHA256 of ``text`` with the swarm key ("" without a key): what a process serving the
    scenario attaches, so a late joiner can tell the swarm's scenario from a forged one."""
    if secret is None:
        return ""
    return hmac.new(secret, text.encode("utf-8"), hashlib.sha256).hexdigest()


def load_key(path: str | None = None) -> bytes | None:
    """The swarm key from a key file, else from $FCSWARM_SWARM_KEY, else ``None`` (unsigned links)."""
    text, origin = None, None
    if path:
        try:
            with open(path, encoding="utf-8") as f:
                text, origin = f.read().strip(), path
        except OSError as exc:
            raise FcswarmError(f"{path}: cannot read the swarm key: {exc.strerror or exc}") from None
    elif os.environ.get(KEY_ENV):
        text, origin = os.environ[KEY_ENV].strip(), f"${KEY_ENV}"
    if text is None:
        return None
    try:
        key = bytes.fromhex(text)
    except ValueError:
        raise FcswarmError(f"{origin}: a swarm key is 64 hexadecimal digits") from None
    if len(key) != 32:
        raise FcswarmError(f"{origin}: a swarm key is 32 bytes (64 hex digits), got {len(key)} bytes")
    return key


@dataclass(frozen=True)
class Run:
    """One run of a swarm, as its signatures are bound to it (docs/security.md §2): an ``id`` of 16 hex
    digits that the launcher (or ``fcswarm plan``, ``fcswarm compose``) draws, and the signing time
    (:func:`signing_time`) at which the run ``started``. Written ``ID@STARTED`` on every process's command
    line (``--run``) and in the run folder's ``plan.json``."""

    id: str
    started: int

    @classmethod
    def new(cls) -> Run:
        return cls(secrets.token_hex(8), signing_time())

    @classmethod
    def parse(cls, text: str) -> Run:
        """A run as :meth:`__str__` writes it; a one-line error otherwise."""
        ident, sep, started = text.partition("@")
        if not (sep and len(ident) == 16 and all(c in "0123456789abcdef" for c in ident)) or not (
            started.isascii() and started.isdigit() and len(started) <= 15
        ):
            raise FcswarmError(
                f"--run {text!r}: expected ID@STARTED (16 hex digits, '@', a signing time), as "
                "'fcswarm launch', 'plan' and 'compose' write it"
            )
        return cls(ident, int(started))

    def __str__(self) -> str:
        return f"{self.id}@{self.started}"


def run_key(swarm_key: bytes, swarm: str, run: Run) -> bytes:
    """The key a run signs with: HMAC-SHA256(swarm key, "fcswarm-run" 0 swarm name 0 run). Every signing
    stream, the emergency stop and the ground station's key derive from it, so nothing signed in one run
    verifies in another, even with the same key file and swarm name; the key file's own key signs
    nothing."""
    label = b"fcswarm-run\x00" + swarm.encode("utf-8") + b"\x00" + str(run).encode("ascii")
    return hmac.new(swarm_key, label, hashlib.sha256).digest()


def stream_secret(secret: bytes, key: str) -> bytes:
    """The signing secret of the stream published on ``key``: HMAC-SHA256(swarm key, "fcswarm-stream" 0
    key). A signature made for one key is no signature on any other, and the swarm key itself never
    signs a frame."""
    return hmac.new(secret, b"fcswarm-stream\x00" + key.encode("utf-8"), hashlib.sha256).digest()


def link_id(key: str) -> int:
    """The MAVLink 2 link id of the stream published on ``key`` (8 bits of its CRC-32): lets a receiver
    name a frame moved between keys as such; the binding itself is :func:`stream_secret`."""
    return zlib.crc32(key.encode("utf-8")) & 0xFF


MAX_FRAME = 280
"""The longest MAVLink 2 frame [bytes]: 10 header + 255 payload + 2 checksum + 13 signature."""
MAX_SAMPLE = 64 * MAX_FRAME
"""The longest Zenoh sample of telemetry [bytes]: a body server's sample for one agent carries at most
its state, 32 FCSWARM_NEARBY frames (255 agents) and one frame per beam (:data:`CARRIES`)."""


def signing_time() -> int:
    """MAVLink signing time: units of 10 µs since 2015-01-01."""
    return int((time.time() - _EPOCH_2015) * 1e5)


BEAMS: tuple[str, ...] = tuple(BEAM_DIRECTIONS)
"""Beam order of FCSWARM_LEADER_REPORT.ranges: the scenario's beams (:data:`fcswarm.config.scenario.Beam`)."""
ORIENTATION = {"front": 0, "right": 2, "back": 4, "left": 6, "up": 24, "down": 25}
"""DISTANCE_SENSOR orientation per beam (MAV_SENSOR_ORIENTATION as ArduPilot and PX4 use it; the text
of common.xml swaps left and right, docs/wire.md §3.1)."""
_BEAM_OF = {v: k for k, v in ORIENTATION.items()}
COMPONENT = mav.MAV_COMP_ID_ONBOARD_COMPUTER
ACCEL_ONLY = 3135
"""SET_POSITION_TARGET_LOCAL_NED type_mask: use the acceleration, ignore position, velocity, yaw."""

UNKNOWN_ERROR = 1e6
"""The formation error a leader reports before it has computed one (tick 0) [m]."""

MODES: tuple[str, ...] = tuple(
    entry.name.removeprefix("FCSWARM_MODE_").lower().replace("_", "-")
    for value, entry in sorted(mav.enums["FCSWARM_PLANNER_MODE"].items())
    if not entry.name.endswith("_ENUM_END")
)
"""The planner's modes, defined once by the dialect's FCSWARM_PLANNER_MODE enum (in its order):
``constant`` (a virtual leader at constant velocity, no planner) and the planner's modes."""


def enu_to_ned(v: Any) -> tuple[float, float, float]:
    x, y, z = v.tolist() if isinstance(v, np.ndarray) else v  # one call, not three numpy scalars
    return float(y), float(x), -float(z)


def ned_to_enu(v: Any) -> np.ndarray:
    n, e, d = v
    return np.array((float(e), float(n), -float(d)))


def flu_enu_to_frd_ned(q: Any) -> tuple[float, float, float, float]:
    """An attitude quaternion (w, x, y, z) of a body frame FLU (x forward, y left, z up) in the ENU world
    frame as the same attitude of FRD in NED, MAVLink's convention: R' = P R Q with P the ENU ↔ NED swap and
    Q = diag(1, −1, −1), which works out to √½ (w + z, x + y, x − y, w − z). The map is its own inverse."""
    w, x, y, z = (float(c) for c in q)
    h = math.sqrt(0.5)
    return h * (w + z), h * (x + y), h * (x - y), h * (w - z)


def quantise(x: Any) -> np.ndarray:
    """What a float value becomes after a trip through a MAVLink float field."""
    return np.asarray(x, dtype=np.float32).astype(float)


def quantise_range(r: float | None) -> float | None:
    """A range after a trip through DISTANCE_SENSOR (whole centimetres)."""
    return None if r is None else round(r * 100.0) / 100.0


def usec(t: float) -> int:
    return max(0, round(t * 1e6))


def msec(t: float) -> int:
    return max(0, round(t * 1e3)) & 0xFFFFFFFF


# -- decoded samples, in the world frame --------------------------------------------------------------


@dataclass(frozen=True)
class State:
    """p, v, a at time t (ENU, SI) of an agent, a body or the virtual leader; ``sysid`` of the sender."""

    t: float
    p: np.ndarray
    v: np.ndarray
    a: np.ndarray
    sysid: int


@dataclass(frozen=True)
class Command:
    t: float
    u: np.ndarray
    sysid: int


@dataclass(frozen=True)
class Range:
    t: float
    beam: str
    distance: float | None
    sysid: int


@dataclass(frozen=True)
class Scale:
    t: float
    tick: int
    scale: np.ndarray
    rate: np.ndarray
    mode: str
    sysid: int


@dataclass(frozen=True)
class Report:
    t: float
    tick: int
    position: np.ndarray
    ranges: dict[str, float | None] | None
    """Beam readings, or ``None`` when this report carries no new sensor sample."""
    formation_error: float
    sysid: int


@dataclass(frozen=True)
class Nearby:
    """One frame of a body server's relative sensor (FCSWARM_NEARBY): agents ``first`` … ``first`` +
    len(ids) − 1 of the ``count`` near one agent at tick ``tick``, their system ids and their estimated
    p, v (ENU, (m, 3))."""

    t: float
    tick: int
    count: int
    first: int
    ids: tuple[int, ...]
    p: np.ndarray
    v: np.ndarray
    sysid: int


@dataclass(frozen=True)
class Pose:
    """A tracked vehicle's pose at time t (the pose source's clock): position (ENU, m) and attitude (w, x,
    y, z of the FLU body in ENU), ``None`` when the source gives only a position."""

    t: float
    p: np.ndarray
    q: tuple[float, float, float, float] | None
    sysid: int


@dataclass(frozen=True)
class Tick:
    t: float
    tick: int
    sysid: int


@dataclass(frozen=True)
class Estop:
    """An emergency stop: ``reason`` is a short code (0 operator, 1 geofence, 2 separation, 3 watchdog)."""

    t: float
    reason: int
    sysid: int
    swarm: int = 0
    """:func:`swarm_tag` of the estop key it was sent on (a stop captured in one run stops no other)."""


def swarm_tag(key: str) -> int:
    """A 24-bit tag of a key (exact in a MAVLink float parameter)."""
    return zlib.crc32(key.encode("utf-8")) & 0xFFFFFF


ESTOP_REASONS = ("operator", "geofence", "separation", "watchdog")


# -- encoding --------------------------------------------------------------------------------------


class Encoder:
    """Builds frames for one process (one system id), with one sequence counter per key."""

    def __init__(self, sysid: int, secret: bytes | None = None) -> None:
        if not 1 <= sysid <= 255:
            raise ValueError(f"MAVLink system id must be 1..255, got {sysid}")
        self.sysid = sysid
        self.secret = secret
        self._streams: dict[str, _Stream] = {}

    def _pack(self, key: str, msgtype: Any, *fields: Any) -> bytes:
        """One frame of ``msgtype`` (a dialect message class; ``fields`` in its constructor's order) on
        ``key``'s stream: its sequence number and, when signing, its secret, link id and timestamp."""
        stream = self._streams.get(key)
        if stream is None:
            stream = self._streams[key] = _Stream(key, self.secret)
        signing = None
        if stream.secret is not None:  # one signing stream per key, bound to the key
            stream.timestamp = max(stream.timestamp, signing_time())
            signing = (stream.secret, stream.link, stream.timestamp)
            stream.timestamp += 1
        frame = frames.pack(frames.layout(msgtype), fields, stream.seq, self.sysid, COMPONENT, signing)
        stream.seq = (stream.seq + 1) % 256
        return frame

    def state(self, key: str, t: float, p: Any, v: Any, a: Any) -> bytes:
        """LOCAL_POSITION_NED_COV: an agent's shared state or a body's estimate."""
        return self._pack(
            key,
            mav.MAVLink_local_position_ned_cov_message,
            usec(t),
            0,
            *enu_to_ned(p),
            *enu_to_ned(v),
            *enu_to_ned(a),
            _NO_COVARIANCE,
        )

    def command(self, key: str, t: float, u: Any, target: int) -> bytes:
        """SET_POSITION_TARGET_LOCAL_NED carrying only an acceleration command u_i."""
        return self._pack(
            key,
            mav.MAVLink_set_position_target_local_ned_message,
            msec(t),
            target,
            1,
            mav.MAV_FRAME_LOCAL_NED,
            ACCEL_ONLY,
            0,
            0,
            0,
            0,
            0,
            0,
            *enu_to_ned(u),
            0,
            0,
        )

    def reference(self, key: str, t: float, p: Any, v: Any, a: Any) -> bytes:
        """POSITION_TARGET_LOCAL_NED: the virtual leader's p, v_ref, a_ref."""
        return self._pack(
            key,
            mav.MAVLink_position_target_local_ned_message,
            msec(t),
            mav.MAV_FRAME_LOCAL_NED,
            0,
            *enu_to_ned(p),
            *enu_to_ned(v),
            *enu_to_ned(a),
            0,
            0,
        )

    def pose(self, key: str, t: float, p: Any, q: Any = None) -> bytes:
        """ATT_POS_MOCAP: a tracked pose; without an attitude ``q`` its first element is NaN."""
        attitude = _NO_ATTITUDE if q is None else flu_enu_to_frd_ned(q)
        return self._pack(
            key, mav.MAVLink_att_pos_mocap_message, usec(t), attitude, *enu_to_ned(p), _NO_POSE_COVARIANCE
        )

    def range(self, key: str, t: float, beam: str, distance: float | None, max_range: float) -> bytes:
        """DISTANCE_SENSOR for one beam; 'nothing in range' is max_distance + 1 cm."""
        top = round(max_range * 100)
        cm = top + 1 if distance is None else min(round(distance * 100), top)
        return self._pack(
            key,
            mav.MAVLink_distance_sensor_message,
            msec(t),
            1,
            top,
            cm,
            mav.MAV_DISTANCE_SENSOR_LASER,
            0,
            ORIENTATION[beam],
            255,
        )

    def scale(self, key: str, t: float, tick: int, s: Any, rate: Any, mode: str) -> bytes:
        if mode not in MODES:
            raise ValueError(f"planner mode {mode!r} is not one of {', '.join(MODES)}")
        return self._pack(
            key, mav.MAVLink_fcswarm_scale_message, usec(t), tick, _swap(s), _swap(rate), MODES.index(mode)
        )

    def report(
        self, key: str, t: float, tick: int, p: Any, ranges: dict[str, float | None] | None, error: float
    ) -> bytes:
        """FCSWARM_LEADER_REPORT; ``ranges`` ``None`` when there is no new sensor sample this tick."""
        given = ranges or {}
        values = [math.nan if given.get(b) is None else float(given[b]) for b in BEAMS]  # type: ignore[arg-type]
        return self._pack(
            key,
            mav.MAVLink_fcswarm_leader_report_message,
            usec(t),
            tick,
            enu_to_ned(p),
            values,
            error,
            int(ranges is not None),
        )

    def tick(self, key: str, t: float, tick: int) -> bytes:
        return self._pack(key, mav.MAVLink_fcswarm_tick_message, usec(t), tick)

    def nearby(self, key: str, t: float, tick: int, ids: Any, p: Any, v: Any) -> list[bytes]:
        """The FCSWARM_NEARBY frames of one agent's relative sensor at tick ``tick``: the agents ``ids``
        (system ids) at ``p``, ``v`` (ENU, (m, 3)), :data:`NEARBY_PER_FRAME` a frame, in the order given;
        one frame with count 0 when nobody is near."""
        ids = [int(i) for i in ids]
        if len(ids) > 255:
            raise ValueError(f"at most 255 agents fit one tick of FCSWARM_NEARBY, got {len(ids)}")
        out = []
        for first in range(0, max(len(ids), 1), NEARBY_PER_FRAME):
            part = ids[first : first + NEARBY_PER_FRAME]
            pos: list[float] = []
            vel: list[float] = []
            for j in range(first, first + len(part)):
                pos.extend(enu_to_ned(p[j]))
                vel.extend(enu_to_ned(v[j]))
            pad = NEARBY_PER_FRAME - len(part)
            out.append(
                self._pack(
                    key,
                    mav.MAVLink_fcswarm_nearby_message,
                    usec(t),
                    tick,
                    len(ids),
                    first,
                    part + [0] * pad,
                    pos + [0.0] * 3 * pad,
                    vel + [0.0] * 3 * pad,
                )
            )
        return out

    def estop(self, key: str, t: float, reason: str = "operator") -> bytes:
        """COMMAND_LONG MAV_CMD_DO_FLIGHTTERMINATION: param1 = 1 (terminate), param2 = reason code,
        param3 = the sender's mission time [s] (0 when it does not know it, as for ``fcswarm estop``),
        param4 = :func:`swarm_tag` of the key."""
        return self._pack(
            key,
            mav.MAVLink_command_long_message,
            0,
            0,
            mav.MAV_CMD_DO_FLIGHTTERMINATION,
            0,
            1.0,
            ESTOP_REASONS.index(reason),
            t,
            swarm_tag(key),
            0,
            0,
            0,
        )

    def heartbeat(self, key: str, active: bool = True) -> bytes:
        """HEARTBEAT: an agent (system id 1..250) is a quadrotor; the planner, the world, a bridge and the
        operator are onboard controllers, which no ground station takes for a vehicle."""
        vehicle = self.sysid < PLANNER_SYSID  # agents use 1..250
        return self._pack(
            key,
            mav.MAVLink_heartbeat_message,
            mav.MAV_TYPE_QUADROTOR if vehicle else mav.MAV_TYPE_ONBOARD_CONTROLLER,
            mav.MAV_AUTOPILOT_INVALID,
            0,
            0,
            mav.MAV_STATE_ACTIVE if active else mav.MAV_STATE_STANDBY,
            3,
        )


class _Stream:
    """What a key's frames share: a sequence counter and, when signing, the stream's secret, link id and
    last timestamp."""

    def __init__(self, key: str, secret: bytes | None) -> None:
        self.seq = 0
        self.secret = None if secret is None else stream_secret(secret, key)
        self.link = link_id(key)
        self.timestamp = 0


NEARBY_PER_FRAME = 8
"""Agents one FCSWARM_NEARBY frame carries (its ids[8], positions[24], velocities[24])."""

_NO_COVARIANCE = (math.nan,) + (0.0,) * 44
"""LOCAL_POSITION_NED_COV.covariance: NaN first means "unknown"."""


_NO_ATTITUDE = (math.nan, 0.0, 0.0, 0.0)
"""ATT_POS_MOCAP.q of a position without an attitude (fcswarm's convention: NaN first, as for covariances)."""
_NO_POSE_COVARIANCE = (math.nan,) + (0.0,) * 20


def _swap(s: Any) -> tuple[float, float, float]:
    """Per-axis factors follow the axis swap of ENU ↔ NED without the sign."""
    x, y, z = (float(c) for c in s)
    return y, x, z


# -- decoding --------------------------------------------------------------------------------------

_EXPECTED = {
    "agent_state": "LOCAL_POSITION_NED_COV",
    "body_state": "LOCAL_POSITION_NED_COV",
    "agent_command": "SET_POSITION_TARGET_LOCAL_NED",
    "reference": "POSITION_TARGET_LOCAL_NED",
    "body_range": "DISTANCE_SENSOR",
    "scale": "FCSWARM_SCALE",
    "leader_report": "FCSWARM_LEADER_REPORT",
    "tick": "FCSWARM_TICK",
    "mocap_pose": "ATT_POS_MOCAP",
    "body_nearby": "FCSWARM_NEARBY",
    "estop": "COMMAND_LONG",
    "heartbeat": "HEARTBEAT",
}
_MESSAGE_IDS: dict[str, int] = {cls.msgname: msgid for msgid, cls in mav.mavlink_map.items()}


CARRIES: dict[str, tuple[str, ...]] = {"body_state": ("body_nearby", "body_range")}
"""What else a sample of a kind carries, after its own frame: a body server sends an agent, in one
sample on its body key, its state, its relative sensor's frames and, at sensor ticks, its beams, so the
agent wakes once for all it hears from its body (docs/wire.md §1). Each frame keeps the signing stream,
sequence numbers and message of its own key (``body/<name>/nearby``, ``body/<name>/range``): a frame is
bound to the key it was signed for wherever it travels. A receiver skips, unread, the carried frames it
does not use (another body server hears only the states)."""


def message_id(kind: str) -> int:
    """The MAVLink message id of a payload kind's frames (:data:`_EXPECTED`)."""
    return _MESSAGE_IDS[_EXPECTED[kind]]


def signature_matches(secret: bytes, msgbuf: bytearray) -> bool:
    """Whether a signed MAVLink 2 frame's 6-byte signature is SHA-256(secret, frame without it)[:6]."""
    return hashlib.sha256(secret + bytes(msgbuf[:-6])).digest()[:6] == bytes(msgbuf[-6:])


class _Verifying(mav.MAVLink):  # type: ignore[misc]
    """pymavlink's link with the signature checked before the stream timestamp is stored, against the
    secret and link id of the key the frame arrived on (:attr:`key` and :attr:`link`, set before each
    frame)."""

    reject: str | None = None
    key: str = ""
    link: int = 0
    since: int = 0

    def check_signature(self, msgbuf: bytearray, srcSystem: int, srcComponent: int) -> bool:
        if msgbuf[-13] != self.link:
            self.reject = "wrong key"  # signed for another key's stream
            return False
        secret = self.signing.secret_key
        if not signature_matches(secret, msgbuf):
            self.reject = "forged"
            return False
        low, high = self.mav_sign_unpacker.unpack(msgbuf[-12:-6])
        stamp = low + (high << 32)
        stream = (self.key, srcSystem, srcComponent)
        last = self.signing.stream_timestamps.get(stream)
        if last is not None and stamp <= last:
            self.reject = "replayed"
            return False
        if last is None and (stamp + 6_000_000 < self.signing.timestamp or stamp < self.since):
            self.reject = "replayed"  # a "new" stream more than a minute old, or older than the run
            return False
        self.signing.stream_timestamps[stream] = stamp
        self.signing.timestamp = max(self.signing.timestamp, stamp)
        return True


@dataclass
class Decoder:
    """Decodes frames for one receiving process. Never raises; counts what it drops and what it lost.

    With a ``secret`` (the run's key, :func:`run_key`) only frames correctly signed with it, and not
    replayed, get through; a stream is new to the decoder only with a timestamp from ``since`` on (the
    signing time the run started, :attr:`Run.started`).
    """

    secret: bytes | None = None
    since: int = 0
    dropped: Counter[str] = field(default_factory=Counter)
    received: Counter[str] = field(default_factory=Counter)
    lost: Counter[str] = field(default_factory=Counter)
    _last_seq: dict[str, int] = field(default_factory=dict)
    _sender: dict[str, int] = field(default_factory=dict)
    _streams: dict[str, tuple[bytes, int]] = field(default_factory=dict)
    """Per receiving key: its stream's secret and link id, derived once."""
    _mav: Any = None

    def __post_init__(self) -> None:
        self._mav = _Verifying(None)
        self._mav.robust_parsing = False
        self._mav.since = self.since
        if self.secret is not None:
            self._mav.signing.secret_key = self.secret
            self._mav.signing.timestamp = signing_time()

    def decode(self, key: str, kind: str, frame: bytes) -> Any:
        """The sample a frame on ``key`` (of payload ``kind``) carries, or ``None`` if it is dropped.

        A well-formed MAVLink 2 frame of the expected message is parsed with precompiled structs
        (:mod:`fcswarm.protocol.frames`); anything else goes through pymavlink, which names its fault."""
        if len(frame) > MAX_FRAME:
            self.dropped["oversized"] += 1
            return None
        parsed = frames.parse(frame)
        lay = frames.LAYOUTS[parsed.msgid] if parsed is not None and parsed.crc_ok else None
        if parsed is None or lay is None or lay.name != _EXPECTED.get(kind):
            return self._decode_pymavlink(key, kind, frame)
        if self.secret is not None:
            if not parsed.signed:
                self.dropped["unsigned"] += 1
                return None
            self._use_stream(key)
            if not self._mav.check_signature(frame, parsed.sysid, parsed.compid):
                self.dropped[self._mav.reject] += 1
                return None
        return self._accept(key, kind, lay.fields(parsed.payload), parsed.seq, parsed.sysid)

    def _use_stream(self, key: str) -> None:
        """Check signatures against the secret and link id of ``key``'s stream."""
        assert self.secret is not None
        stream = self._streams.get(key)
        if stream is None:
            stream = self._streams[key] = (stream_secret(self.secret, key), link_id(key))
        self._mav.signing.secret_key, self._mav.link = stream
        self._mav.key = key

    def _decode_pymavlink(self, key: str, kind: str, frame: bytes) -> Any:
        self._mav.reject = None
        if self.secret is not None:
            self._use_stream(key)
        try:
            msg = self._mav.decode(bytearray(frame))
        except Exception as exc:  # pymavlink raises MAVError, IndexError, struct.error … on garbage
            if self._mav.reject is not None:
                self.dropped[self._mav.reject] += 1
            elif self.secret is not None and "signature" in str(exc):
                self.dropped["unsigned"] += 1
            else:
                self.dropped["undecodable"] += 1
            return None
        if msg is None or msg.get_msgId() < 0:
            self.dropped["unknown message"] += 1
            return None
        if msg.get_type() != _EXPECTED.get(kind):
            self.dropped["wrong type for key"] += 1
            return None
        fields = {name: getattr(msg, name) for name in msg.get_fieldnames()}
        return self._accept(key, kind, fields, msg.get_seq(), msg.get_srcSystem())

    def _accept(self, key: str, kind: str, fields: dict[str, Any], seq: int, sysid: int) -> Any:
        """The sample of a frame that got through, its sequence number counted; ``None`` (counted) if
        its values are not acceptable."""
        try:
            sample = _convert(kind, fields, sysid)
        except (ValueError, KeyError, TypeError, IndexError):
            self.dropped["bad values"] += 1
            return None
        if sample is None:
            self.dropped["non-finite values"] += 1
            return None
        last = self._last_seq.get(key)
        if last is not None:
            self.lost[key] += (seq - last - 1) % 256
        self._last_seq[key] = seq
        self._sender[key] = sysid
        self.received[key] += 1
        return sample

    def restart(self, sysid: int) -> None:
        """Forget the sequence numbers of every key last heard from ``sysid``: that process has started
        again, and its counters with it (its first frames are not a gap)."""
        for key in [k for k, s in self._sender.items() if s == sysid]:
            self._last_seq.pop(key, None)

    def mark(self, key: str) -> tuple[int | None, int, int]:
        """The counters of ``key`` (last sequence number, received, lost), for :meth:`forget`."""
        return self._last_seq.get(key), self.received[key], self.lost[key]

    def forget(self, key: str, mark: tuple[int | None, int, int]) -> None:
        """Undo the frame just decoded on ``key`` (fault injection dropped it), back to ``mark``: the
        next frame shows the gap, as after a frame lost on the wire."""
        seq, self.received[key], self.lost[key] = mark
        if seq is None:
            self._last_seq.pop(key, None)
        else:
            self._last_seq[key] = seq

    def last_seq(self, key: str) -> int | None:
        """The sequence number of the newest frame decoded on ``key``."""
        return self._last_seq.get(key)

    @property
    def total_dropped(self) -> int:
        return sum(self.dropped.values())


class PymavlinkEncoder(Encoder):
    """The reference :class:`Encoder`: every frame built by pymavlink's message objects and ``pack()``,
    with one pymavlink link per key for the sequence number and signing. What the precompiled framing is
    held to (``tests/unit/test_frames.py``) and compared with (``fcswarm bench --codec``)."""

    def __init__(self, sysid: int, secret: bytes | None = None) -> None:
        super().__init__(sysid, secret)
        self._links: dict[str, Any] = {}

    def _pack(self, key: str, msgtype: Any, *fields: Any) -> bytes:
        link = self._links.get(key)
        if link is None:
            link = self._links[key] = mav.MAVLink(None, srcSystem=self.sysid, srcComponent=COMPONENT)
            if self.secret is not None:
                link.signing.secret_key = stream_secret(self.secret, key)
                link.signing.sign_outgoing = True
                link.signing.link_id = link_id(key)
        if self.secret is not None:
            link.signing.timestamp = max(link.signing.timestamp, signing_time())
        frame = bytes(msgtype(*[list(f) if isinstance(f, tuple) else f for f in fields]).pack(link))
        link.seq = (link.seq + 1) % 256
        return frame


class PymavlinkDecoder(Decoder):
    """The reference :class:`Decoder`: every frame through pymavlink's ``decode()``."""

    def decode(self, key: str, kind: str, frame: bytes) -> Any:
        if len(frame) > MAX_FRAME:
            self.dropped["oversized"] += 1
            return None
        return self._decode_pymavlink(key, kind, frame)


def _finite(*values: Any) -> bool:
    """Whether every number is finite (each value a number or a sequence of numbers)."""
    for v in values:
        if isinstance(v, (tuple, list)):
            if not all(map(math.isfinite, v)):
                return False
        elif not math.isfinite(v):
            return False
    return True


def _convert(kind: str, m: dict[str, Any], sysid: int) -> Any:
    """A decoded message's fields as the sample of ``kind`` (world frame, SI), or ``None`` if a value is
    not finite."""
    if kind in ("agent_state", "body_state"):
        p, v, a = (m["x"], m["y"], m["z"]), (m["vx"], m["vy"], m["vz"]), (m["ax"], m["ay"], m["az"])
        if not _finite(p, v, a):
            return None
        return State(m["time_usec"] / 1e6, ned_to_enu(p), ned_to_enu(v), ned_to_enu(a), sysid)
    if kind == "agent_command":
        u = (m["afx"], m["afy"], m["afz"])
        if not _finite(u) or m["type_mask"] != ACCEL_ONLY:
            return None
        return Command(m["time_boot_ms"] / 1e3, ned_to_enu(u), sysid)
    if kind == "reference":
        p, v, a = (m["x"], m["y"], m["z"]), (m["vx"], m["vy"], m["vz"]), (m["afx"], m["afy"], m["afz"])
        if not _finite(p, v, a):
            return None
        return State(m["time_boot_ms"] / 1e3, ned_to_enu(p), ned_to_enu(v), ned_to_enu(a), sysid)
    if kind == "body_range":
        beam = _BEAM_OF[m["orientation"]]
        distance = None if m["current_distance"] > m["max_distance"] else m["current_distance"] / 100.0
        return Range(m["time_boot_ms"] / 1e3, beam, distance, sysid)
    if kind == "scale":
        if not _finite(m["scale"], m["scale_rate"]) or min(m["scale"]) <= 0:
            return None
        return Scale(
            m["time_usec"] / 1e6,
            m["tick"],
            np.array(_swap(m["scale"])),
            np.array(_swap(m["scale_rate"])),
            MODES[m["mode"]],
            sysid,
        )
    if kind == "leader_report":
        ranges_in = m["ranges"]
        if not _finite(m["position"], m["formation_error"]) or any(math.isinf(r) for r in ranges_in):
            return None
        ranges = (
            {b: (None if math.isnan(r) else float(r)) for b, r in zip(BEAMS, ranges_in, strict=True)}
            if m["flags"] & 1
            else None
        )
        return Report(
            m["time_usec"] / 1e6,
            m["tick"],
            ned_to_enu(m["position"]),
            ranges,
            float(m["formation_error"]),
            sysid,
        )
    if kind == "mocap_pose":
        p, q = (m["x"], m["y"], m["z"]), tuple(m["q"])
        if not _finite(p) or any(math.isinf(c) for c in q):
            return None
        if math.isnan(q[0]):
            return Pose(m["time_usec"] / 1e6, ned_to_enu(p), None, sysid)
        norm = math.sqrt(sum(c * c for c in q))
        if not _finite(q) or abs(norm - 1.0) > 1e-3:
            return None
        return Pose(m["time_usec"] / 1e6, ned_to_enu(p), flu_enu_to_frd_ned(q), sysid)
    if kind == "tick":
        return Tick(m["time_usec"] / 1e6, m["tick"], sysid)
    if kind == "body_nearby":
        count, first = m["count"], m["first"]
        used = min(NEARBY_PER_FRAME, count - first) if first < count else 0
        if not (first < count or first == count == 0) or first % NEARBY_PER_FRAME:
            return None  # a frame no body server sends
        pos, vel = m["positions"][: 3 * used], m["velocities"][: 3 * used]
        if not _finite(pos, vel):
            return None
        return Nearby(
            m["time_usec"] / 1e6,
            m["tick"],
            count,
            first,
            tuple(m["ids"][:used]),
            np.array([ned_to_enu(pos[3 * j : 3 * j + 3]) for j in range(used)]).reshape(-1, 3),
            np.array([ned_to_enu(vel[3 * j : 3 * j + 3]) for j in range(used)]).reshape(-1, 3),
            sysid,
        )
    if kind == "estop":
        params = (m["param1"], m["param2"], m["param3"], m["param4"])
        if m["command"] != mav.MAV_CMD_DO_FLIGHTTERMINATION or not _finite(params):
            return None
        if params[0] < 0.5:
            return None
        reason = int(params[1])
        return Estop(
            float(params[2]), reason if 0 <= reason < len(ESTOP_REASONS) else 0, sysid, int(params[3])
        )
    if kind == "heartbeat":
        return m
    raise KeyError(kind)
