"""Bad hardware input: each a one-line error, a non-zero exit, no traceback, and no hang."""

from __future__ import annotations

import re
import socket
import time

import pytest

from fcswarm.config.scenario import load, to_toml
from tests.hardware.conftest import with_uris


def _one_line(r, expected):
    lines = r.err.strip().splitlines()
    assert r.code != 0 and lines and lines[-1].startswith("fcswarm: error: "), r.err
    assert "Traceback" not in r.err and expected in lines[-1], r.err
    assert sum(line.startswith("fcswarm: error: ") for line in lines) == 1, r.err


def _scenario_file(tmp_path, s, name="hw.toml"):
    path = tmp_path / name
    path.write_text(to_toml(s), encoding="utf-8")
    return path


def _bridge(fcswarm, tmp_path, path):
    return fcswarm("hwbridge", str(path), "--swarm", "hwerr", "--run-dir", str(tmp_path / "run"))


@pytest.mark.parametrize(
    ("uri", "expected"),
    [
        ("radio://0/200/2M/E7E7E7E701", "radio channel 200 is not 0..125"),
        ("tcp://127.0.0.1:19850", "is not a Crazyflie URI"),
        ("udp://127.0.0.1:99999", "UDP port 99999 is not 1..65535"),
    ],
)
def test_malformed_uri_is_a_one_line_error(fcswarm, tmp_path, uri, expected):
    r = fcswarm("check", "experiment1", "--set", f"hardware.vehicles=[{{agent='L1', uri='{uri}'}}]")
    _one_line(r, f"hardware.vehicles[0] (L1).uri: {'' if 'not a' not in expected else repr(uri) + ' '}")
    assert expected in r.err


def test_duplicate_uris_are_refused(fcswarm):
    uri = "radio://0/80/2M/E7E7E7E701"
    r = fcswarm(
        "check",
        "experiment1",
        "--set",
        f"hardware.vehicles=[{{agent='L1', uri='{uri}'}}, {{agent='L2', uri='{uri}'}}]",
    )
    _one_line(
        r, "hardware.vehicles[1] (L2).uri: duplicate URI 'radio://0/80/2M/E7E7E7E701' (also vehicles[0])"
    )


def test_an_agent_without_a_crazyflie_is_refused_before_anything_connects(fcswarm, tmp_path):
    s = load("experiment1")
    s = s.replace(hardware=s.hardware.__class__(vehicles=s.hardware.vehicles[:5]))
    _one_line(_bridge(fcswarm, tmp_path, _scenario_file(tmp_path, s)), "agent F2 has no Crazyflie (no uri)")
    r = fcswarm(
        "launch",
        str(_scenario_file(tmp_path, s, "b.toml")),
        "--bodies",
        "hardware",
        "--out",
        str(tmp_path / "o"),
    )
    _one_line(r, "agent F2 has no Crazyflie (no uri)")


def test_cfemu_bodies_need_the_wall_clock(fcswarm, tmp_path):
    r = fcswarm(
        "launch", "experiment1", "--bodies", "cfemu", "--clock", "lockstep", "--out", str(tmp_path / "o")
    )
    _one_line(r, "--bodies cfemu: Crazyflies fly on the wall clock; use --clock wall")


def test_unreachable_vehicle_fails_within_the_connect_timeout(fcswarm, tmp_path):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as silent:
        silent.bind(("127.0.0.1", 0))
        port = silent.getsockname()[1]
        uris = [f"udp://127.0.0.1:{port}"] + [f"udp://127.0.0.1:{port + 1 + i}" for i in range(5)]
        s = with_uris(load("experiment1"), uris, connect_timeout=1.0)
        start = time.monotonic()
        r = _bridge(fcswarm, tmp_path, _scenario_file(tmp_path, s))
        took = time.monotonic() - start
    assert took < 8.0, took
    _one_line(r, "cannot connect")


def test_launch_on_hardware_reports_the_bridge_error_in_one_line(fcswarm, tmp_path):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as silent:
        silent.bind(("127.0.0.1", 0))
        port = silent.getsockname()[1]
        uris = [f"udp://127.0.0.1:{port}"] + [f"udp://127.0.0.1:{port + 1 + i}" for i in range(5)]
        path = _scenario_file(tmp_path, with_uris(load("experiment1"), uris, connect_timeout=1.0))
        r = fcswarm("launch", str(path), "--bodies", "hardware", "--out", str(tmp_path / "run"))
    _one_line(r, "world exited during start-up: L1 (udp://127.0.0.1:")
    assert "cannot connect" in r.err and "logs/world.log" in r.err


def test_launch_on_hardware_without_a_crazyradio_fails_cleanly(fcswarm, tmp_path):
    """The shipped experiment1 names radio:// URIs; on a machine without a Crazyradio the bridge of radio 0 fails
    to connect (no dongle, or no USB library) and says so on one line."""
    start = time.monotonic()
    r = fcswarm("launch", "experiment1", "--bodies", "hardware", "--out", str(tmp_path / "run"))
    assert time.monotonic() - start < 40.0
    _one_line(r, "cannot connect")
    # two radios, two bridges: whichever fails first is named, with the first vehicle of its radio
    assert re.search(r"world-radio(0|1) exited during start-up: L(1|4) \(radio://\1/", r.err), r.err


def test_cfemu_refuses_bad_options_in_one_line(fcswarm):
    _one_line(
        fcswarm("cfemu", "experiment1", "--loss", "1.5"), "--loss: must be a fraction in [0, 1), got 1.5"
    )
    _one_line(fcswarm("cfemu", "experiment1", "--base-port", "65533"), "--base-port 65533: must leave room")


def test_cfemu_command_serves_until_sigterm(tmp_path):
    import signal
    import subprocess
    import sys

    from fcswarm.launcher.hwlaunch import free_udp_base, wait_ready

    base = free_udp_base(6, None)
    proc = subprocess.Popen(
        [sys.executable, "-m", "fcswarm", "cfemu", "experiment1", "--base-port", str(base), "--latency", "5"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert wait_ready(list(range(base, base + 6)), 20.0)
    finally:
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=10)
    assert proc.returncode == 0, err
    assert f"cfemu: 6 Crazyflies on udp://127.0.0.1:{base}..{base + 5}" in out


def test_a_bridge_group_the_scenario_does_not_have_is_a_one_line_error(fcswarm, tmp_path):
    path = _scenario_file(tmp_path, load("experiment1"))
    r = fcswarm("hwbridge", str(path), "--bridge", "radio7", "--swarm", "x", "--run-dir", str(tmp_path / "r"))
    _one_line(r, "--bridge 'radio7': no such bridge group (groups: radio0, radio1)")


def test_plan_for_hardware_prints_one_bridge_per_radio(fcswarm, tmp_path):
    r = fcswarm("plan", "experiment1", "--bodies", "hardware", "--run-dir", str(tmp_path / "p"))
    assert r.code == 0, r.err
    lines = dict(line.split("\t", 1) for line in r.out.splitlines())
    assert list(lines)[:2] == ["world-radio0", "world-radio1"] and "world" not in lines
    assert "hwbridge --bridge radio1 " in lines["world-radio1"] and "--clock wall" in lines["agent-F2"]
