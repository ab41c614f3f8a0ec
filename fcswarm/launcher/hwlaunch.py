"""What ``fcswarm launch --bodies cfemu|hardware`` adds to a distributed run.

``cfemu``: the scenario's Crazyflies become emulated ones on consecutive free UDP ports of 127.0.0.1
(from 19850 up), each kept in its bridge group (one bridge per Crazyradio of the scenario); the
launcher starts ``fcswarm cfemu`` first and waits until every port answers a null packet (and, with
motion capture, until its emulated QTM listens). The bridges
(``fcswarm hwbridge``) take the world's place. ``hardware``: the bridges fly the URIs of the scenario's
``[hardware]`` section; nothing is emulated. Either way the run is on the wall clock, and agents and
planner start with the same command lines as in simulation.
"""

from __future__ import annotations

import dataclasses
import math
import socket
import sys
import time
from pathlib import Path

from fcswarm.config.hardware import Crazyflie, Hardware, Mocap, bridge_of, require_vehicles
from fcswarm.config.scenario import Scenario, check_avoidance, loop_clips
from fcswarm.errors import FcswarmError

BODIES = ("sim", "cfemu", "hardware")
CFEMU = "cfemu"
"""The emulator's child-process name (not a swarm process: it speaks UDP, not Zenoh)."""
DEFAULT_BASE_PORT = 19850
READY_TIMEOUT = 30.0


def prepare(
    s: Scenario, bodies: str, clock: str, base_port: int | None = None
) -> tuple[Scenario, int | None]:
    """The scenario the run's processes read, and the emulator's base port (``None`` without one)."""
    if bodies not in BODIES:
        raise FcswarmError(f"--bodies {bodies!r}: choose from {', '.join(BODIES)}")
    if bodies == "sim":
        return s, None
    if clock != "wall":
        raise FcswarmError(f"--bodies {bodies}: Crazyflies fly on the wall clock; use --clock wall")
    s = flown(s)
    names = [a.name for a in s.agents]
    if bodies == "hardware":
        require_vehicles(s.hardware, names)
        return s, None
    port = free_udp_base(len(names), base_port)
    return emulated(s, port), port


def emulated(s: Scenario, port: int, host: str = "127.0.0.1", mocap_port: int | None = None) -> Scenario:
    """The scenario with each agent's Crazyflie an emulated one on udp://``host``:``port`` + i (the agents'
    order), keeping the scenario's decks, bridge groups and rigid bodies. With motion capture (a
    ``[hardware.mocap]`` section, or ``positioning.preset = "mocap"``) the emulator's QTM on ``host``
    (``mocap_port``, default a free one) tracks them."""
    hw = s.hardware or Hardware()

    def vehicle(i: int, name: str) -> Crazyflie:
        v = hw.vehicle(name)
        uri = f"udp://{host}:{port + i}"
        return Crazyflie(name, uri) if v is None else Crazyflie(name, uri, v.decks, bridge_of(v), v.body)

    vehicles = tuple(vehicle(i, a.name) for i, a in enumerate(s.agents))
    mocap = hw.mocap if hw.mocap is not None or s.positioning.preset != "mocap" else Mocap()
    if mocap is not None:
        from fcswarm.runtime.bus import free_port

        mocap = dataclasses.replace(mocap, host=host, port=free_port() if mocap_port is None else mocap_port)
    return s.replace(hardware=dataclasses.replace(hw, vehicles=vehicles, mocap=mocap))


def flown(s: Scenario) -> Scenario:
    """The scenario as Crazyflies fly it: the bridge loop's gain ceilings and the avoidance filter."""
    return with_avoidance(with_loop_gains(s))


def with_avoidance(s: Scenario) -> Scenario:
    """The avoidance filter on for a run on vehicles, unless ``hardware.avoidance`` is false. Without a
    ``controller.v_max`` the agents take ``hardware.max_speed``, the bridge's bound on every reference
    velocity, from which the relative sensor's range follows (docs/theory.md §8)."""
    hw = s.hardware or Hardware()
    if not hw.avoidance:
        return s
    if not math.isfinite(s.controller.v_max):
        s = s.with_controller(v_max=hw.max_speed)
    s = s.replace(safety=dataclasses.replace(s.safety, avoidance=True))
    check_avoidance(s)
    return s


def with_loop_gains(s: Scenario) -> Scenario:
    """Gain ceilings for the loop through the bridge, unless the scenario sets its own: the agents'
    default clips (k2·dt ≤ 0.5, k1 ≤ k2²/4) assume a one-tick delay, but a command reaches a Crazyflie
    a log period, a tick and a setpoint period after the sample it answers, so k2 ≤ 0.5 / that delay."""
    hw = s.hardware or Hardware()
    if s.controller.k1_max is not None or s.controller.k2_max is not None:
        return s
    k1_max, k2_max = loop_clips(s.bodies.dt + 1.0 / hw.state_rate + 1.0 / hw.setpoint_rate)
    return s.with_controller(k1_max=k1_max, k2_max=k2_max)


def free_udp_base(n: int, start: int | None = None) -> int:
    """The first base port (``start``, else 19850, then up in steps of n) with n free UDP ports."""
    base = start if start is not None else DEFAULT_BASE_PORT
    while base + n <= 65535:
        socks: list[socket.socket] = []
        try:
            for i in range(n):
                sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(sock)
                sock.bind(("127.0.0.1", base + i))
            return base
        except OSError:
            if start is not None:
                raise FcswarmError(f"--cfemu-port {start}: {n} UDP ports from there are not free") from None
            base += n
        finally:
            for sock in socks:
                sock.close()
    raise FcswarmError(f"no {n} consecutive free UDP ports on 127.0.0.1")


def cfemu_command(scenario_path: Path, base_port: int, host: str | None = None) -> list[str]:
    """``fcswarm cfemu``'s command line (``host``: the address it binds, default 127.0.0.1)."""
    where = ["--host", host] if host else []
    return [
        sys.executable,
        "-m",
        "fcswarm",
        "cfemu",
        str(scenario_path),
        "--base-port",
        str(base_port),
        *where,
    ]


def wait_ready(ports: list[int], timeout: float) -> bool:
    """Whether every port answers a null packet (as cflib's scan does) within ``timeout`` [s]."""
    deadline = time.monotonic() + timeout
    pending = list(ports)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.settimeout(0.1)
        while pending and time.monotonic() < deadline:
            port = pending[0]
            try:
                sock.sendto(b"\xff", ("127.0.0.1", port))
                _, addr = sock.recvfrom(64)
                if addr[1] in pending:
                    pending.remove(addr[1])
            except OSError:
                time.sleep(0.05)
    return not pending


def wait_listening(port: int, timeout: float) -> bool:
    """Whether a TCP server (the emulator's QTM) accepts connections on 127.0.0.1:``port`` within
    ``timeout`` [s]."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return True
        except OSError:
            time.sleep(0.05)
    return False
