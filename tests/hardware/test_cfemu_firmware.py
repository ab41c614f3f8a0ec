"""The emulated firmware on its own (packets in → packets out), against cflib's own encoders."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest

from hwbridge.setpoint import Track
from simworld.cfemu import crtp
from simworld.cfemu.firmware import E2BIG, EEXIST, ENOENT, Firmware, Setpoint
from simworld.cfemu.toc import LOG_INDEX, LOG_TOC

encoding = pytest.importorskip("cflib.utils.encoding")


def packet(port: int, channel: int, *payload: int | bytes) -> bytes:
    body = b"".join(bytes([p]) if isinstance(p, int) else p for p in payload)
    return bytes([crtp.header(port, channel)]) + body


def create(fw: Firmware, block: int, names: list[str], fetch: int = 0, cmd: int = 6) -> bytes:
    entries = b"".join(
        bytes([fetch or LOG_TOC[LOG_INDEX[n]].type]) + struct.pack("<H", LOG_INDEX[n]) for n in names
    )
    (reply,) = fw.handle(packet(crtp.PORT_LOG, 1, cmd, block, entries), 0.0)
    return reply


def test_connect_answers_have_the_shapes_cflib_parses():
    fw = Firmware((0, 0, 0), 0.01)
    (source,) = fw.handle(packet(15, 1, 0), 0.0)
    assert source[1:19] == b"Bitcraze Crazyflie" and len(source) == 31
    (version,) = fw.handle(packet(13, 1, 0), 0.0)
    assert version[1:3] == bytes([0, 12])
    (reset,) = fw.handle(packet(5, 1, 5), 0.0)
    assert len(reset) == 4 and reset[1] == 5  # [cmd, x, 0]: cflib reads two bytes after the command
    (info,) = fw.handle(packet(5, 0, 3), 0.0)
    count, crc = struct.unpack("<HI", info[2:8])
    assert count == len(LOG_TOC) and crc == fw.log_crc
    (item,) = fw.handle(packet(5, 0, 2, struct.pack("<H", LOG_INDEX["stateEstimate.az"])), 0.0)
    assert item[5:] == b"stateEstimate\0az\0"  # no padding after the name
    (mem,) = fw.handle(packet(4, 0, 1), 0.0)
    assert mem[1:] == b"\x01\x00"
    (echo,) = fw.handle(packet(15, 0, 0, b"12345678"), 0.0)
    assert echo[1:] == b"\x0012345678"


def test_log_blocks_enforce_the_26_byte_limit_and_errnos():
    fw = Firmware((0, 0, 0), 0.01)
    floats = [f"stateEstimate.{n}" for n in ("x", "y", "z", "vx", "vy", "vz")]
    assert create(fw, 1, floats)[3] == 0  # 24 bytes
    assert create(fw, 1, floats)[3] == EEXIST
    assert create(fw, 1, ["stateEstimate.ax"], cmd=7)[3] == E2BIG  # 28 bytes
    assert create(fw, 2, [*floats, "stateEstimate.ax"])[3] == E2BIG
    (start,) = fw.handle(packet(5, 1, 3, 9, 2), 0.0)
    assert start[1:] == bytes([3, 9, ENOENT])
    (start,) = fw.handle(packet(5, 1, 3, 1, 2), 0.0)  # period 2 × 10 ms
    assert start[1:] == bytes([3, 1, 0])
    fw.p[:] = (1.0, 2.0, 3.0)
    (data,) = fw.log_packets(0.5)
    assert data[1] == 1 and int.from_bytes(data[2:5], "little") == 500
    assert struct.unpack("<6f", data[5:]) == (1.0, 2.0, 3.0, 0.0, 0.0, 0.0)
    assert fw.log_packets(0.51) == []  # next one due at 0.52 s
    assert len(fw.log_packets(0.52)) == 1


def test_log_values_use_firmware_units_and_fetch_as_conversion():
    fw = Firmware((0, 0, 0), 0.01)
    fw.a = np.array([0.981, -1.962, 4.905])  # m/s²
    assert (
        create(fw, 3, ["stateEstimate.ax", "stateEstimate.ay", "stateEstimate.az"], fetch=crtp.LOG_FP16)[3]
        == 0
    )
    assert create(fw, 4, ["stateEstimateZ.az"])[3] == 0
    fw.handle(packet(5, 1, 3, 3, 1), 0.0)
    fw.handle(packet(5, 1, 3, 4, 1), 0.0)
    by_block = {p[1]: p[5:] for p in fw.log_packets(0.0)}
    assert struct.unpack("<3e", by_block[3]) == pytest.approx(
        (0.1, -0.2, 0.5), abs=1e-3
    )  # g, gravity removed
    assert struct.unpack("<h", by_block[4])[0] == pytest.approx((0.5 + 1) * 9810, abs=1)  # mm/s², with g


def test_full_state_setpoint_is_decoded_with_cflib_scaling():
    fw = Firmware((0, 0, 0), 0.01)
    q = encoding.compress_quaternion([0.0, 0.0, 0.0, 1.0])
    body = struct.pack("<BhhhhhhhhhIhhh", 6, 1234, -567, 890, 100, -200, 300, 1500, -2500, 0, q, 10, 20, -30)
    fw.handle(packet(7, 0, body), 1.0)
    sp = fw.last_setpoint
    assert sp.kind == "full" and sp.position == (1.234, -0.567, 0.89)
    assert sp.velocity == (0.1, -0.2, 0.3) and sp.acceleration == (1.5, -2.5, 0.0)
    assert sp.quaternion == pytest.approx((0, 0, 0, 1)) and sp.rates == (0.01, 0.02, -0.03)
    fw.handle(packet(7, 0, body[:-2]), 1.0)  # wrong length: dropped, as the firmware's ASSERT would
    assert fw.counts["malformed"] == 1 and fw.counts["setpoint.full"] == 1


@pytest.mark.parametrize(
    "q", [(0.0, 0.0, 0.3826834, 0.9238795), (0.5, -0.5, 0.5, -0.5), (0.1, 0.7, -0.1, 0.7)]
)
def test_quaternion_decompression_inverts_cflib(q):
    q = np.array(q) / np.linalg.norm(q)
    back = np.array(crtp.decompress_quaternion(encoding.compress_quaternion(q)))
    assert min(np.abs(back - q).max(), np.abs(back + q).max()) < 3e-3


def test_watchdog_levels_at_half_a_second_and_stops_at_two():
    fw = Firmware((0, 0, 1.0), 0.01)
    fw.motors = True
    body = struct.pack("<ffff", 0, 0, 1.0, 0)
    fw.handle(packet(7, 0, 7, body), 0.0)
    t = 0.0
    while t < 2.2:
        t += 0.01
        fw.step(t)
        if 0.45 < t < 0.5:
            assert not any(e == "watchdog-level" for _, e in fw.events)
    kinds = [e for _, e in fw.events]
    assert "watchdog-level" in kinds and "watchdog-shutdown" in kinds
    level_t = next(t for t, e in fw.events if e == "watchdog-level")
    off_t = next(t for t, e in fw.events if e == "watchdog-shutdown")
    assert 0.5 < level_t <= 0.52 and 2.0 < off_t <= 2.02
    assert fw.locked and not fw.motors


def test_emergency_stop_locks_from_supervisor_and_legacy_packets():
    for pk in (packet(9, 1, 3), packet(6, 1, 3)):
        fw = Firmware((0, 0, 1.0), 0.01)
        fw.motors = True
        fw.handle(pk, 0.0)
        assert fw.locked and not fw.motors and fw.emergency
        (bits,) = fw.handle(packet(9, 0, 0x0C), 0.0)
        assert struct.unpack("<H", bits[2:4])[0] & (1 << 6)


def test_high_level_takeoff_then_land_moves_and_stops_the_motors():
    fw = Firmware((0.5, -0.5, 0.0), 0.01)
    fw.params["stabilizer.controller"] = 2
    fw.handle(packet(8, 0, struct.pack("<BBff?f", 7, 0, 0.8, 0.0, False, 1.5)), 0.0)
    t = 0.0
    for _ in range(250):
        t += 0.01
        fw.step(t)
    assert fw.p == pytest.approx([0.5, -0.5, 0.8], abs=0.02)
    fw.handle(packet(8, 0, struct.pack("<BBff?f", 8, 0, 0.0, 0.0, False, 1.5)), t)
    for _ in range(300):
        t += 0.01
        fw.step(t)
    assert fw.p[2] < 0.05 and not fw.motors and "landed" in [e for _, e in fw.events]


def test_position_velocity_and_stop_setpoints_decode_as_cflib_packs_them():
    from cflib.crazyflie.commander import TYPE_POSITION, TYPE_STOP, TYPE_VELOCITY_WORLD

    fw = Firmware((0, 0, 1.0), 0.01)
    fw.handle(packet(7, 0, struct.pack("<Bffff", TYPE_POSITION, 1.0, -2.0, 0.5, 90.0)), 0.0)
    assert fw.last_setpoint.position == (1.0, -2.0, 0.5) and fw.last_setpoint.yaw == 90.0  # degrees
    fw.handle(packet(7, 0, struct.pack("<Bffff", TYPE_VELOCITY_WORLD, 0.5, 0.0, -0.25, 0.0)), 0.1)
    assert fw.last_setpoint.kind == "velocity" and fw.last_setpoint.velocity == (0.5, 0.0, -0.25)
    assert fw.motors
    fw.handle(packet(7, 0, bytes([TYPE_STOP])), 0.2)
    assert fw.last_setpoint.kind == "stop" and not fw.motors


def _acceleration_gain(axis: int, hz: float, lag: float) -> float:
    """|a/u| at ``hz`` of the emulated loop the bridge closes: u_i integrated into the reference every
    10 ms, a full-state setpoint every 20 ms (held in between, as the firmware does), the firmware's
    tracking law, and the estimator's acceleration read back."""
    dt, w = 0.01, 2 * math.pi * hz
    fw = Firmware((0.0, 0.0, 1.0), dt, lag)
    fw.params["stabilizer.controller"] = 2  # Mellinger, as the bridge sets it: u_i is feed-forward
    ref = Track.start(fw.p, fw.v)
    n = round(max(20.0, 10.0 / hz) / dt)
    a, u = np.zeros(n), np.zeros(n)
    for k in range(n):
        now = k * dt
        u3 = np.zeros(3)
        u3[axis] = 0.2 * math.sin(w * now)
        ref.advance(u3, dt, fw.p, max_lead=10.0)
        if k % 2 == 0:
            sp = Setpoint("full", now, tuple(ref.p), tuple(ref.v), tuple(u3))
            fw._low_level(sp, now)
        fw.step(now + dt)
        a[k], u[k] = fw.a[axis], u3[axis]
    phase = np.exp(-1j * w * dt * np.arange(n))[n // 2 :]
    return float(abs((a[n // 2 :] @ phase) / (u[n // 2 :] @ phase)))


def test_the_estimators_acceleration_peaks_above_the_command_in_the_bridges_loop():
    """Why the bridge publishes the command it integrated as a_i (hardware.acceleration = "reference"):
    eqs. (15)/(23) feed the neighbours' accelerations forward with weights summing to one, so a gain
    above 1 here is echoed around the leaders' cycles (docs/crazyflie.md §3.4)."""
    gains = {
        (axis, lag): max(_acceleration_gain(axis, hz, lag) for hz in (1, 2, 3, 5))
        for axis in (0, 2)
        for lag in (0.0, 0.03)
    }
    print(
        "estimator a/u peak, 1-5 Hz: "
        + ", ".join(f"{'xz'[axis // 2]} lag {lag * 1e3:.0f} ms {g:.3f}" for (axis, lag), g in gains.items())
    )
    assert gains[(2, 0.0)] > 1.05 and gains[(0, 0.0)] > 1.03  # no motor lag: above 1 already
    assert gains[(2, 0.03)] > 1.3  # a 30 ms motor lag makes it worse
    assert _acceleration_gain(2, 0.05, 0.0) == pytest.approx(1.0, abs=0.01)  # slow commands pass as sent
