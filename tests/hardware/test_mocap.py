"""Motion capture without flying: the emulated QTM read by Qualisys's own SDK, the adapter's parts (body
names, rotation → quaternion, which frame index flies which agent), and the emulated firmware taking
cflib's own extpos and extpose packets as its only position source."""

from __future__ import annotations

import asyncio
import dataclasses
import itertools
import math
import random
import threading
import time

import numpy as np
import pytest

from fcswarm.config.positioning import Positioning
from fcswarm.errors import FcswarmError
from hwbridge.mocap import assign, body_names, quaternion
from simworld.cfemu import crtp
from simworld.cfemu.firmware import EXTPOS_FRESH, VARIANCE_CAP, Firmware
from simworld.cfemu.qtm import QtmServer

qtm_rt = pytest.importorskip("qtm_rt")
localization = pytest.importorskip("cflib.crazyflie.localization")


def rotation(q: tuple[float, float, float, float]) -> np.ndarray:
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def test_a_rotation_matrix_column_by_column_becomes_its_unit_quaternion():
    rng = random.Random(4)
    for _ in range(200):  # every branch of Shepperd's method, near-π rotations among them
        q = [rng.gauss(0, 1) for _ in range(4)]
        if rng.random() < 0.2:
            q[0] = 1e-4
        n = math.sqrt(sum(c * c for c in q))
        q = [c / n for c in q]
        q = q if q[0] >= 0 else [-c for c in q]
        columns = rotation(tuple(q)).T.reshape(-1)  # QTM's order: column by column
        np.testing.assert_allclose(quaternion(columns), q, atol=1e-9)


def test_every_vehicle_needs_a_tracked_rigid_body_and_the_error_names_the_missing_ones():
    xml = "<QTM_Parameters_Ver_1.25><The_6D><Body><Name>cf1</Name></Body><Body><Name>L2</Name></Body></The_6D></QTM_Parameters_Ver_1.25>"
    tracked = body_names(xml)
    assert tracked == ["cf1", "L2"]
    assert assign(tracked, {"L1": "cf1", "L2": "L2"}) == {0: "L1", 1: "L2"}
    with pytest.raises(FcswarmError, match=r"no rigid body 'cf3' \(for L3\); its 6D bodies are 'cf1', 'L2'"):
        assign(tracked, {"L1": "cf1", "L3": "cf3"})
    with pytest.raises(FcswarmError, match="not XML"):
        body_names("<QTM_Parameters")


def test_the_qualisys_sdk_reads_the_emulated_qtm_bodies_and_frames():
    """The vendor's client connects, reads the bodies' names, and streams 6D frames at the rate it asks
    for: positions in mm where the vehicles are, identity rotations, NaN for a lost body."""
    server = QtmServer(["L1", "F1"], [1, 5], Positioning(), dt=0.01)
    stop = threading.Event()
    p = np.array([[0.5, -1.25, 1.0], [2.0, 0.0, 0.5]])

    def cameras() -> None:
        k = 0
        while not stop.is_set():
            server.capture(k * 0.01, p + np.array([0.001 * k, 0, 0]))
            k += 1
            time.sleep(0.01)

    thread = threading.Thread(target=cameras, daemon=True)
    thread.start()

    async def client() -> tuple[str, list[object], bytes]:
        conn = await qtm_rt.connect("127.0.0.1", server.port, version="1.25", timeout=2)
        assert conn is not None
        version = await conn.qtm_version()
        xml = await conn.get_parameters(parameters=["6d"])
        packets: list[object] = []
        await conn.stream_frames(frames="frequency:50", components=["6d"], on_packet=packets.append)
        await asyncio.sleep(1.0)
        await conn.stream_frames_stop()
        conn.disconnect()
        return xml.decode(), packets, version

    try:
        xml, packets, version = asyncio.run(client())
    finally:
        stop.set()
        thread.join()
        server.close()
    assert b"fcswarm" in version
    assert body_names(xml) == ["L1", "F1"]
    assert 35 <= len(packets) <= 55, len(packets)  # 50 Hz of the 100 Hz cameras, for a second
    numbers = [pk.framenumber for pk in packets]
    assert all(b - a == 2 for a, b in itertools.pairwise(numbers)), numbers[:10]
    header, bodies = packets[-1].get_6d()
    assert header.body_count == 2
    (pos, rot), (pos2, _) = bodies
    k = packets[-1].framenumber
    np.testing.assert_allclose([pos.x, pos.y, pos.z], 1000 * (p[0] + [0.001 * k, 0, 0]), atol=1e-3)
    np.testing.assert_allclose([pos2.x, pos2.y, pos2.z], 1000 * (p[1] + [0.001 * k, 0, 0]), atol=1e-3)
    assert quaternion(rot.matrix) == (1.0, 0.0, 0.0, 0.0)


def test_a_lost_body_is_nan_in_its_frames():
    server = QtmServer(["L1"], [1], Positioning(dropout=1.0), dt=0.01)
    try:
        server.capture(0.0, np.zeros((1, 3)))

        async def one() -> object:
            conn = await qtm_rt.connect("127.0.0.1", server.port, version="1.25", timeout=2)
            frame = await conn.get_current_frame(components=["6d"])
            conn.disconnect()
            return frame

        _, [(pos, rot)] = asyncio.run(one()).get_6d()
        assert math.isnan(pos.x) and all(math.isnan(c) for c in rot.matrix)
    finally:
        server.close()


class _Link:
    """What cflib's Localization sends, as the datagrams a Crazyflie receives."""

    def __init__(self) -> None:
        self.sent: list[bytes] = []

    def send_packet(self, pk: object) -> None:
        self.sent.append(bytes([pk.header]) + bytes(pk.data))  # type: ignore[attr-defined]

    def add_port_callback(self, port: int, callback: object) -> None:
        pass  # nothing comes back here


def test_extpos_and_extpose_are_the_estimate_of_a_tracked_vehicle_and_their_absence_shows():
    """Tracked (``external``): no estimate but the initial position until a pose arrives; then the pose,
    carried with the vehicle's motion; the variance falls while poses arrive and grows to the cap after
    they stop. A vehicle with its own positioning deck only counts them."""
    link = _Link()
    loc = localization.Localization(link)
    fw = Firmware((1.0, 2.0, 0.0), dt=0.01, external=True)
    assert fw.variance == VARIANCE_CAP
    np.testing.assert_array_equal(fw.p_hat, [0.0, 0.0, 0.0])  # kalman.initialX/Y: nothing heard yet
    loc.send_extpos([1.02, 2.0, 0.0])
    fw.handle(link.sent[-1], 0.0)
    np.testing.assert_allclose(fw.p_hat, [1.02, 2.0, 0.0], atol=1e-6)
    for k in range(1, 51):  # 0.5 s at 100 Hz of extpose
        loc.send_extpose([1.0, 2.0, 0.0], [0.0, 0.0, 0.0, 1.0])
        fw.handle(link.sent[-1], k * 0.01)
        fw.step(k * 0.01)
    assert fw.variance < 1e-3 and fw.counts["extpose"] == 50 and fw.counts["extpos"] == 1
    np.testing.assert_allclose(fw.p_hat, [1.0, 2.0, 0.0], atol=1e-6)
    quiet = 0.5 + EXTPOS_FRESH
    for k in range(1, 101):
        fw.step(quiet + k * 0.01)
    assert fw.variance > 0.5  # a second without poses
    deck = Firmware((1.0, 2.0, 0.0), dt=0.01)
    deck.handle(link.sent[0], 0.0)
    assert deck.counts["extpos"] == 1
    np.testing.assert_allclose(deck.p_hat, [1.0, 2.0, 0.0])
    assert crtp.split_header(link.sent[0][0]) == (crtp.PORT_LOCALIZATION, 0)


@pytest.mark.slow
def test_a_tracked_vehicle_no_pose_reaches_fails_the_arm_check_naming_the_pose_key_and_its_body(monkeypatch):
    """Motion capture with nothing forwarding poses (no ``fcswarm mocap``): every vehicle's estimator
    has no position source, and the arm check says so, naming the key and the rigid body to look for.
    (The arm check's wait for convergence is cut to 2 s: nothing could converge here.)"""
    from fcswarm.config.hardware import Mocap
    from fcswarm.config.scenario import load
    from fcswarm.launcher.hwlaunch import emulated
    from hwbridge import bridge as bridge_module
    from hwbridge.bridge import Bridge
    from simworld.cfemu.server import Emulator

    monkeypatch.setattr(bridge_module, "ARM_WAIT", 2.0)

    s = emulated(load("experiment1", ["positioning.preset=mocap"]), 0, mocap_port=0)
    assert s.hardware.mocap == Mocap(port=0)  # the preset in a rehearsal: the emulator tracks them
    emu = Emulator(s, base_port=0).start()
    try:
        bridge = Bridge(s.replace(hardware=with_ports(s, emu.uris)))
        bridge.connect()
        try:
            problems = bridge.arm_check(threading.Event())
        finally:
            bridge.close()
    finally:
        emu.stop()
    l1 = [p for p in problems if p.startswith("L1:")]
    assert l1[0] == (
        "L1: no motion-capture pose forwarded (nothing on mocap/L1/pose: is fcswarm mocap running, and does "
        "the tracking system see rigid body 'L1'?)"
    ), l1
    assert "is a positioning system heard?" in l1[1]  # the variance never fell after the reset
    assert len([p for p in problems if "no motion-capture pose" in p]) == 6


def with_ports(s, uris):
    vehicles = tuple(dataclasses.replace(v, uri=u) for v, u in zip(s.hardware.vehicles, uris, strict=True))
    return dataclasses.replace(s.hardware, vehicles=vehicles)


class _Cameras:
    """A pose source on the swarm's keys (as system 254, with the adapter's liveliness token): each
    emulated vehicle's true position at 50 Hz, except the hidden ones."""

    def __init__(self, flight, emu) -> None:
        from fcswarm.protocol.keys import MOCAP, MOCAP_SYSID
        from fcswarm.protocol.wire import Encoder

        self.flight, self.emu = flight, emu
        self.encoder = Encoder(MOCAP_SYSID)
        self.hidden: set[str] = set()
        self.token = flight.session.liveliness().declare_token(flight.keys.alive(MOCAP))
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        k = 0
        while not self.stop.wait(0.02):
            k += 1
            for name in self.emu.names:
                if name not in self.hidden:
                    key = self.flight.keys.mocap_pose(name)
                    with self.flight.put_lock:
                        if not self.flight.closed:
                            pose = self.encoder.pose(key, 0.02 * k, self.emu.vehicle(name).p, (1.0, 0, 0, 0))
                            self.flight.session.put(key, pose)

    def close(self) -> None:
        self.stop.set()
        self.thread.join(2.0)


@pytest.mark.slow
def test_a_vehicle_whose_poses_stop_in_formation_lands_and_the_others_fly_on(tmp_path):
    """The bridge forwards each pose as extpose (the emulated vehicles' only position source: they arm,
    take off and reach their starts on it), and when one vehicle's poses stop for ``lost_after`` in
    formation it lands that vehicle, and the others (``continue``) fly on."""
    from fcswarm.config.scenario import Run, load
    from fcswarm.launcher.hwlaunch import emulated
    from simworld.cfemu.server import Emulator
    from tests.hardware.conftest import Flight, wait_for, with_uris
    from tests.hardware.test_bridge import FAST, Agents, in_formation

    s = emulated(load("experiment1", ["positioning.preset=mocap"]), 0, mocap_port=0)
    emu = Emulator(s, base_port=0).start()
    f = cameras = agents = None
    try:
        mocap = dataclasses.replace(s.hardware.mocap, port=emu.mocap.port)
        s = with_uris(
            s.replace(run=Run(30.0)),
            emu.uris,
            **FAST,
            lost_after=1.0,
            on_vehicle_lost="continue",
            mocap=mocap,
        )
        f = Flight(s, tmp_path / "run")
        cameras = _Cameras(f, emu)
        f.start()
        agents = Agents(f)
        assert wait_for(lambda: in_formation(f) or not f.thread.is_alive(), 30.0), f.error
        assert all(emu.vehicle(n).counts["extpose"] > 20 for n in emu.names)
        l2 = emu.vehicle("L2")
        cameras.hidden.add("L2")
        assert wait_for(lambda: "land" in [e for _, e in l2.events], 5.0)
        assert wait_for(lambda: not l2.motors, 5.0)
        others = [emu.vehicle(n) for n in emu.names if n != "L2"]
        before = [fw.counts["setpoint.full"] for fw in others]
        time.sleep(0.5)
        assert all(fw.counts["setpoint.full"] > b and fw.motors for fw, b in zip(others, before, strict=True))
        with f.cond:
            assert f.health["L2"]["phase"] in ("landing", "landed"), f.health["L2"]
            assert f.health["L1"]["poses"] > 50
    finally:
        for part in (agents, cameras):
            if part is not None:
                part.close()
        if f is not None:
            f.stop()
        emu.stop()
