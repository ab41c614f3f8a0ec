"""``fcswarm gcs`` against real MAVLink clients on loopback: pymavlink's mavutil listening as a ground
station would, and MAVProxy itself. Each must see one vehicle per agent (its system id,
MAV_COMP_ID_AUTOPILOT1) at the positions the run recorded, and only a land command signed with the
ground-station key may stop the swarm."""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from fcswarm.errors import FcswarmError
from fcswarm.launcher.gcs import (
    DEFAULT_ORIGIN,
    EARTH_RADIUS,
    gcs_key,
    parse_endpoint,
    parse_origin,
    to_global,
)
from fcswarm.runtime.node import read_records
from tests.groundstation import Swarm, forwarded, free_port, ground_station


def test_flat_earth_conversion_round_trips_and_bad_arguments_are_one_line_errors():
    lat, lon, alt = to_global((10.0, -20.0, -1.5), DEFAULT_ORIGIN)
    north = math.radians(lat / 1e7 - DEFAULT_ORIGIN[0]) * EARTH_RADIUS
    east = (
        math.radians(lon / 1e7 - DEFAULT_ORIGIN[1]) * EARTH_RADIUS * math.cos(math.radians(DEFAULT_ORIGIN[0]))
    )
    assert abs(north - 10.0) < 0.01 and abs(east + 20.0) < 0.01 and alt == round((488.0 + 1.5) * 1e3)
    assert parse_endpoint("127.0.0.1:14550") == ("udpout", ("127.0.0.1", 14550))
    assert parse_endpoint("udpin:0.0.0.0:14551") == ("udpin", ("0.0.0.0", 14551))
    assert parse_origin("51.5,-0.1,20") == (51.5, -0.1, 20.0)
    for bad in ("tcp:host:1", "udpout:host", "udpout:host:99999"):
        with pytest.raises(FcswarmError, match="--mavlink"):
            parse_endpoint(bad)
    for bad in ("1,2", "91,0,0", "a,b,c"):
        with pytest.raises(FcswarmError, match="--origin"):
            parse_origin(bad)


def test_gcs_on_a_folder_that_is_no_run_is_a_one_line_error(tmp_path, fcswarm):
    r = fcswarm("gcs", str(tmp_path), "--duration", "1")
    text = r.out + r.err
    assert r.code != 0 and ("plan.json" in text or "scenario.toml" in text), text
    assert "Traceback" not in text and len(text.strip().splitlines()) == 1


def _stopped_by_the_operator(sw: Swarm) -> Path:
    folder = Path(str(sw.result["folder"]))
    m = json.loads((folder / "metrics.json").read_text())
    assert m["distributed"]["estop"]["reason"] == "operator" and m["interrupted"]
    for a in sw.s.agents:
        assert any("estop" in r for r in read_records(folder / "records" / f"agent-{a.name}.msgpack"))
    return folder


def _recorded(folder: Path, ids: dict[int, str], t: float, sysid: int) -> np.ndarray | None:
    """(north, east, down) the run recorded for agent ``sysid`` at mission time t, if it has that tick."""
    tr = np.load(folder / "trajectory.npz")
    k = int(np.argmin(np.abs(tr["t"] - t)))
    if abs(tr["t"][k] - t) > 1e-3:
        return None  # a state the world had not recorded yet when it stopped
    east, north, up = tr["p"][k, [str(n) for n in tr["names"]].index(ids[sysid])]
    return np.array([north, east, -up])


@pytest.mark.slow
@pytest.mark.parametrize("profile", ["mesh", "router"])
def test_a_ground_station_sees_each_agent_and_only_a_signed_land_stops_the_swarm(tmp_path, profile):
    port = free_port()
    gs = ground_station(port)
    try:
        with forwarded(tmp_path, port, profile) as sw:
            ids = {a.id: a.name for a in sw.s.agents}
            beats: dict[int, set[int]] = {}
            local: list[Any] = []
            glob: list[Any] = []
            until = time.monotonic() + 60

            def everyone() -> bool:  # each agent's heartbeat and position, and a few seconds of them
                return (
                    set(ids) <= set(beats)
                    and set(ids) <= {m.get_srcSystem() for m in glob}
                    and len(local) > 200
                )

            while time.monotonic() < until and not everyone():
                msg = gs.recv_match(
                    type=["HEARTBEAT", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT"], timeout=1
                )
                if msg is None:
                    continue
                if msg.get_type() == "HEARTBEAT":
                    beats.setdefault(msg.get_srcSystem(), set()).add(msg.get_srcComponent())
                    assert msg.type == 2  # MAV_TYPE_QUADROTOR
                else:
                    (local if msg.get_type() == "LOCAL_POSITION_NED" else glob).append(msg)
            assert set(beats) == set(ids), beats  # one vehicle per agent, no planner or world
            assert all(c == {1} for c in beats.values())  # MAV_COMP_ID_AUTOPILOT1
            assert glob and {m.get_srcSystem() for m in glob} == set(ids)

            gs.mav.command_long_send(0, 0, 21, 0, 0, 0, 0, 0, 0, 0, 0)  # MAV_CMD_NAV_LAND, unsigned
            time.sleep(2.0)
            assert sw.thread.is_alive(), "an unsigned land stopped the swarm"

            gs.setup_signing(gcs_key(sw.passphrase()), sign_outgoing=True)
            # a forged frame on the ground station's own signing stream, stamped far in the future: it
            # must not make the forwarder refuse the genuine command after it as "old"
            from pymavlink.dialects.v20 import common

            from fcswarm.protocol.wire import signing_time

            forger = common.MAVLink(None, srcSystem=gs.mav.srcSystem, srcComponent=gs.mav.srcComponent)
            forger.signing.secret_key, forger.signing.sign_outgoing = bytes(32), True
            forger.signing.link_id = gs.mav.signing.link_id
            forger.signing.timestamp = signing_time() + 10**10
            gs.write(common.MAVLink_command_long_message(0, 0, 21, 0, 0, 0, 0, 0, 0, 0, 0).pack(forger))
            time.sleep(0.5)
            assert sw.thread.is_alive(), "a forged land stopped the swarm"
            gs.mav.command_long_send(0, 0, 21, 0, 0, 0, 0, 0, 0, 0, 0)  # the same, signed
            ack = None
            until = time.monotonic() + 15
            while time.monotonic() < until:
                ack = gs.recv_match(type="COMMAND_ACK", timeout=1)
                if ack is not None and ack.result == 0:  # MAV_RESULT_ACCEPTED
                    break
            assert ack is not None and ack.command == 21 and ack.result == 0, ack
            sw.thread.join(60)
            assert not sw.thread.is_alive()
            text, _ = sw.forwarder.communicate(timeout=30)
    finally:
        gs.close()
    assert "commands accepted 1;" in text and "2 unsigned or badly signed" in text, text
    folder = _stopped_by_the_operator(sw)
    worst = 0.0
    for msg in local:  # the run's own record of each agent's state at the tick a frame was stamped with
        ned = _recorded(folder, ids, msg.time_boot_ms / 1e3, msg.get_srcSystem())
        if ned is not None:
            worst = max(worst, float(np.abs(np.array([msg.x, msg.y, msg.z]) - ned).max()))
    print(f"gcs: {len(local)} LOCAL_POSITION_NED frames, worst gap to the trajectory {worst:.2e} m")
    assert worst <= 1e-4  # float32 on the wire


def test_a_lost_radio_link_is_critical_and_the_battery_voltage_reaches_the_ground_station():
    """The forwarder's status frames on a real UDP socket, decoded by pymavlink as a ground station does."""
    from fcswarm.launcher.gcs import BODY_SILENT, Forwarder, _current

    port = free_port()
    gs = ground_station(port)
    fwd = Forwarder(("udpout", ("127.0.0.1", port)), {"L1": 3}, DEFAULT_ORIGIN, None)
    try:
        fwd.heartbeat("L1", True, {"agent": "L1", "phase": "formation", "lost": None, "vbat": 3.93})
        fwd.battery("L1", {"agent": "L1", "vbat": 3.93})
        fwd.heartbeat("L1", True, {"agent": "L1", "phase": "lost", "lost": "silent", "vbat": None})
        fwd.battery("L1", {"agent": "L1", "vbat": None})
        fwd.heartbeat("L1", True, {"agent": "L1", "phase": "landed", "lost": None, "vbat": 3.9})
        fwd.heartbeat("L1", True, {"agent": "L1", "phase": "stopped", "lost": None, "vbat": 3.9})
        old = {"agent": "L1", "phase": "formation", "lost": None, "vbat": 3.9, "heard_at": 0.0}
        silent = _current(old, BODY_SILENT + 0.1)  # a bridge that has said nothing for too long
        fwd.heartbeat("L1", True, silent)
        fwd.battery("L1", silent)
        got = [gs.recv_match(blocking=True, timeout=2) for _ in range(11)]
    finally:
        fwd.close()
        gs.close()
    assert all(m is not None and m.get_srcSystem() == 3 for m in got), got
    beats = [m for m in got if m.get_type() == "HEARTBEAT"]
    # ACTIVE, CRITICAL (link lost), STANDBY (landed), FLIGHT_TERMINATION (emergency stop), CRITICAL (silent)
    assert [b.system_status for b in beats] == [4, 5, 3, 8, 5]
    assert [bool(b.base_mode & 128) for b in beats] == [True, True, False, False, True]
    status = [m.voltage_battery for m in got if m.get_type() == "SYS_STATUS"]
    cells = [m.voltages[0] for m in got if m.get_type() == "BATTERY_STATUS"]
    assert status == cells == [3930, 65535, 65535]
    assert _current(old, BODY_SILENT - 0.1) is old


MAVPROXY = shutil.which("mavproxy.py", path=os.path.dirname(sys.executable)) or shutil.which("mavproxy.py")


@pytest.mark.slow
@pytest.mark.skipif(MAVPROXY is None, reason="MAVProxy is not installed (./dev.sh installs it)")
def test_mavproxy_detects_every_agent_and_lands_the_swarm_only_once_signing_is_set_up(tmp_path):
    port = free_port()
    lines: list[str] = []
    with forwarded(tmp_path, port) as sw:
        ids = {a.id: a.name for a in sw.s.agents}
        env = {**os.environ, "MAVLINK20": "1"}
        proxy = subprocess.Popen(
            [
                sys.executable,
                str(MAVPROXY),
                "--master",
                f"udpin:127.0.0.1:{port}",
                "--state-basedir",
                str(tmp_path),
            ],
            env=env,
            cwd=tmp_path,  # MAVProxy writes its telemetry log, mav.tlog, here
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        reader = threading.Thread(target=lambda: lines.extend(iter(proxy.stdout.readline, "")), daemon=True)  # type: ignore[union-attr]
        reader.start()

        def said(text: str, timeout: float) -> bool:
            until = time.monotonic() + timeout
            while time.monotonic() < until:
                if any(text in line for line in list(lines)):
                    return True
                time.sleep(0.1)
            return False

        def tell(command: str) -> None:
            assert proxy.stdin is not None
            proxy.stdin.write(command + "\n")
            proxy.stdin.flush()

        try:
            for sysid in ids:
                assert said(f"Detected vehicle {sysid}:1 ", 60), "".join(lines)
            tell("long MAV_CMD_NAV_LAND")  # not signed yet
            time.sleep(2.0)
            assert sw.thread.is_alive(), "an unsigned land stopped the swarm"
            assert not said("NAV_LAND: ACCEPTED", 0.1)
            tell(f"signing key {sw.passphrase()}")
            assert said("Setup signing key", 10), "".join(lines)
            tell("long MAV_CMD_NAV_LAND")
            assert said("NAV_LAND: ACCEPTED", 15), "".join(lines)
            sw.thread.join(60)
            assert not sw.thread.is_alive()
        finally:
            if proxy.poll() is None:
                proxy.terminate()
                try:
                    proxy.wait(10)
                except subprocess.TimeoutExpired:
                    proxy.kill()
                    proxy.wait()
    assert not any(f"Detected vehicle {k}:" in line for line in lines for k in (251, 252, 253))
    folder = _stopped_by_the_operator(sw)
    # MAVProxy's own telemetry log: where it put each vehicle on its map
    from pymavlink import mavutil

    log = mavutil.mavlink_connection(str(tmp_path / "mav.tlog"), dialect="common")
    worst, n = 0.0, 0
    while (msg := log.recv_match(type="GLOBAL_POSITION_INT")) is not None:
        ned = _recorded(folder, ids, msg.time_boot_ms / 1e3, msg.get_srcSystem())
        if ned is None:
            continue
        lat0, lon0, alt0 = DEFAULT_ORIGIN
        north = math.radians(msg.lat / 1e7 - lat0) * EARTH_RADIUS
        east = math.radians(msg.lon / 1e7 - lon0) * EARTH_RADIUS * math.cos(math.radians(lat0))
        down = alt0 - msg.alt / 1e3
        worst, n = max(worst, float(np.abs(np.array([north, east, down]) - ned).max())), n + 1
    print(f"MAVProxy logged {n} GLOBAL_POSITION_INT frames; worst gap to the trajectory {worst:.3f} m")
    assert n > 50 and worst <= 0.012  # 1e-7 degree is 1.1 cm of latitude
