"""The motion-capture adapter (``fcswarm mocap``): a tracking system's rigid bodies → each vehicle's pose
on ``mocap/<agent>/pose`` (ATT_POS_MOCAP), which its bridge forwards to the vehicle (docs/crazyflie.md
§1.11).

It speaks Qualisys Track Manager's real-time protocol through Qualisys's own SDK (``qtm_rt``, from the
``hw`` extra): connect to ``[hardware.mocap]``'s host and port, read the 6D bodies' names
(``getparameters 6d``), check that every vehicle's rigid body (``body``, default its agent's name) is
among them, then stream 6D frames and publish each tracked body's pose as it arrives. QTM gives positions
in mm and each body's rotation matrix (column by column) in its global frame, which must be the flight
frame: x and y on the floor, z up. A body the cameras lose (NaN) publishes nothing: its vehicle's
estimator carries on with its IMU, and its bridge judges it lost after ``hardware.lost_after``.

Any other tracking system can take this process's place: whatever publishes, as :data:`MOCAP_SYSID`, one
frame per tracked pose on those keys is heard the same way.
"""

from __future__ import annotations

import asyncio
import math
import threading
import xml.etree.ElementTree as ET
from collections.abc import Callable
from typing import Any

from fcswarm.config.hardware import Mocap
from fcswarm.errors import FcswarmError
from fcswarm.runtime.node import Node

CONNECT_TIMEOUT = 5.0
STREAM_RATE = 100
"""Frames per second asked of QTM: twice the default forwarding rate, so a forwarded pose is at most
10 ms older than the newest one."""


def quaternion(m: Any) -> tuple[float, float, float, float]:
    """The unit quaternion (w, x, y, z) of a rotation matrix given column by column (QTM's order: element
    (row r, column c) at 3c + r), by Shepperd's method (the largest of the four candidates, stable for
    every rotation)."""
    r = [[float(m[3 * c + row]) for c in range(3)] for row in range(3)]
    trace = r[0][0] + r[1][1] + r[2][2]
    if trace > 0:
        s = 2.0 * math.sqrt(1.0 + trace)
        q = (0.25 * s, (r[2][1] - r[1][2]) / s, (r[0][2] - r[2][0]) / s, (r[1][0] - r[0][1]) / s)
    elif r[0][0] > r[1][1] and r[0][0] > r[2][2]:
        s = 2.0 * math.sqrt(1.0 + r[0][0] - r[1][1] - r[2][2])
        q = ((r[2][1] - r[1][2]) / s, 0.25 * s, (r[0][1] + r[1][0]) / s, (r[0][2] + r[2][0]) / s)
    elif r[1][1] > r[2][2]:
        s = 2.0 * math.sqrt(1.0 + r[1][1] - r[0][0] - r[2][2])
        q = ((r[0][2] - r[2][0]) / s, (r[0][1] + r[1][0]) / s, 0.25 * s, (r[1][2] + r[2][1]) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + r[2][2] - r[0][0] - r[1][1])
        q = ((r[1][0] - r[0][1]) / s, (r[0][2] + r[2][0]) / s, (r[1][2] + r[2][1]) / s, 0.25 * s)
    norm = math.sqrt(sum(c * c for c in q))
    w, x, y, z = (c / norm for c in q)
    return (w, x, y, z) if w >= 0 else (-w, -x, -y, -z)


def body_names(xml: str) -> list[str]:
    """The 6D bodies of QTM's ``getparameters 6d`` answer, in the order their frames list them."""
    try:
        root = ET.fromstring(xml)
    except ET.ParseError as exc:
        raise FcswarmError(f"QTM's 6D parameters are not XML: {exc}") from None
    return [(e.text or "").strip() for e in root.findall("*/Body/Name")]


def assign(tracked: list[str], wanted: dict[str, str]) -> dict[int, str]:
    """Frame index → agent, for ``wanted`` (agent → rigid body name); a one-line error naming every
    vehicle whose body QTM does not track."""
    index = {name: i for i, name in enumerate(tracked)}
    missing = [f"{body!r} (for {agent})" for agent, body in wanted.items() if body not in index]
    if missing:
        have = ", ".join(repr(n) for n in tracked) or "none"
        raise FcswarmError(f"QTM tracks no rigid body {', '.join(missing)}; its 6D bodies are {have}")
    return {index[body]: agent for agent, body in wanted.items()}


Emit = Callable[[str, float, tuple[float, float, float], "tuple[float, float, float, float] | None"], None]
"""Where a pose goes: (agent, QTM time [s], position [m], attitude (w, x, y, z) or ``None``)."""


class Poses:
    """Turns QTM 6D packets into each vehicle's pose, handed to ``emit``."""

    def __init__(self, emit: Emit, bodies: dict[int, str], attitude: bool) -> None:
        self.emit, self.bodies, self.attitude = emit, bodies, attitude
        self.frames = 0
        self.published = 0
        self.lost = 0

    def on_packet(self, packet: Any) -> None:
        found = packet.get_6d()
        if found is None:
            return
        _, bodies = found
        t = packet.timestamp / 1e6
        self.frames += 1
        for i, agent in self.bodies.items():
            if i >= len(bodies):
                continue
            position, rotation = bodies[i]
            p = (position.x / 1000.0, position.y / 1000.0, position.z / 1000.0)
            if not all(map(math.isfinite, p)):
                self.lost += 1
                continue
            tracked = self.attitude and all(map(math.isfinite, rotation.matrix))
            self.emit(agent, t, p, quaternion(rotation.matrix) if tracked else None)
            self.published += 1


def sdk() -> Any:
    """Qualisys's SDK (``qtm_rt``), or a one-line error naming the extra that brings it."""
    try:
        import qtm_rt
    except ImportError:
        raise FcswarmError('motion capture needs the Qualisys SDK: pip install -e ".[hw]"') from None
    return qtm_rt


async def stream(
    mocap: Mocap,
    wanted: dict[str, str],
    emit: Emit,
    stop: threading.Event,
    rate: float = STREAM_RATE,
    on_streaming: Callable[[Poses], None] | None = None,
) -> Poses:
    """Connect to QTM, check that it tracks every rigid body of ``wanted`` (agent → body name), then hand
    every pose of every frame to ``emit`` until ``stop`` is set (returns) or QTM hangs up (raises);
    ``on_streaming`` is called once frames are on their way. Connection problems are one-line errors."""
    qtm_rt = sdk()
    gone = asyncio.Event()
    loop = asyncio.get_running_loop()
    where = f"QTM at {mocap.host}:{mocap.port}"
    try:
        conn = await asyncio.wait_for(
            qtm_rt.connect(
                mocap.host,
                mocap.port,
                version="1.25",
                timeout=CONNECT_TIMEOUT,
                on_disconnect=lambda exc: loop.call_soon_threadsafe(gone.set),
            ),
            CONNECT_TIMEOUT,
        )
    except TimeoutError:
        conn = None
    if conn is None:
        raise FcswarmError(f"cannot connect to {where} (is QTM running, with real-time output on?)")
    try:
        try:
            xml = await conn.get_parameters(parameters=["6d"])
            tracked = body_names(
                xml.decode("utf-8", errors="replace") if isinstance(xml, bytes) else str(xml)
            )
            poses = Poses(emit, assign(tracked, wanted), mocap.attitude)
            await conn.stream_frames(
                frames=f"frequency:{round(rate)}", components=["6d"], on_packet=poses.on_packet
            )
        except (TimeoutError, OSError, qtm_rt.QRTCommandException) as exc:  # no answer, or an error packet
            raise FcswarmError(f"{where}: {type(exc).__name__}: {exc}".rstrip(": ")) from None
        if on_streaming is not None:
            await loop.run_in_executor(None, on_streaming, poses)  # it may block: frames keep coming
        while not stop.is_set() and not gone.is_set():
            await asyncio.sleep(0.05)
        if gone.is_set() and not stop.is_set():
            raise FcswarmError(f"{where} closed the connection")
        return poses
    finally:
        if conn.has_transport():
            conn.disconnect()


def run(node: Node, rate: int = STREAM_RATE) -> int:
    """``fcswarm mocap``: the scenario's QTM to the swarm's pose keys until stopped (0), or until QTM hangs
    up (3)."""
    hw = node.scenario.hardware
    if hw is None or hw.mocap is None:
        raise FcswarmError("fcswarm mocap: the scenario has no [hardware.mocap] section")
    mocap = hw.mocap
    keys = {v.agent: node.keys.mocap_pose(v.agent) for v in hw.vehicles}

    def publish(agent: str, t: float, p: tuple[float, float, float], q: Any) -> None:
        key = keys[agent]
        node.publish(key, node.encoder.pose(key, t, p, q))

    seen: list[Poses] = []

    def streaming(poses: Poses) -> None:
        seen.append(poses)
        node.announce()  # waits for nobody (fcswarm.launcher.mesh.command): the bridges wait for poses
        node.log.info("streaming %d rigid bodies from %s:%d (%g Hz)", len(keys), mocap.host, mocap.port, rate)

    wanted = {v.agent: v.rigid_body for v in hw.vehicles}
    code = 0
    try:
        asyncio.run(stream(mocap, wanted, publish, node.stop, rate, streaming))
    except FcswarmError as exc:
        if not seen:  # at start-up: the one-line error of the process
            raise
        node.log.error("%s", exc)
        code = 3
    if seen:
        poses = seen[0]
        counts = {"qtm_frames": poses.frames, "poses_published": poses.published, "bodies_lost": poses.lost}
        node.records.write({**node.summary(), **counts})
    return code
