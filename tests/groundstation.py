"""A ground station for the tests: a run of experiment1 with ``fcswarm gcs`` forwarding it to a pymavlink
listener on loopback (tests/integration/test_gcs.py, tests/hardware/test_mission_cfemu.py)."""

from __future__ import annotations

import contextlib
import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fcswarm.config.scenario import load
from fcswarm.launcher.launch import LaunchOptions, launch


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def ground_station(port: int):  # type: ignore[no-untyped-def]
    os.environ["MAVLINK20"] = "1"  # mavutil's own switch to MAVLink 2 (signing needs it)
    from pymavlink import mavutil

    return mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", dialect="common", source_system=255)


@dataclass
class Swarm:
    s: Any
    out: Path
    forwarder: subprocess.Popen[str]
    thread: threading.Thread
    result: dict[str, Any]

    def passphrase(self) -> str:
        return (self.out / "secrets" / "gcs.passphrase").read_text().strip()


@contextlib.contextmanager
def forwarded(
    tmp_path: Path,
    port: int,
    profile: str = "mesh",
    sets: list[str] | None = None,
    bodies: str = "sim",
    sign: bool = True,
) -> Iterator[Swarm]:
    """A signed (``sign``) experiment1 (lockstep; on the wall clock for emulated Crazyflies) and ``fcswarm gcs``
    sending it to 127.0.0.1:``port``; both stopped on every path. In the router profile the forwarder logs
    in as the operator, under the ACL."""
    s = load("experiment1", sets or ["run.duration=60"])
    out = tmp_path / "run"
    result: dict[str, Any] = {}
    clock = "lockstep" if bodies == "sim" else "wall"

    def run() -> None:
        result["code"], result["folder"] = launch(
            s, str(out), LaunchOptions(profile=profile, sign=sign, bodies=bodies, clock=clock, plots=False)
        )

    thread = threading.Thread(target=run)
    thread.start()
    forwarder = None
    try:
        deadline = time.monotonic() + 60
        while not (out / "plan.json").exists() and time.monotonic() < deadline:
            time.sleep(0.2)
        env = {**os.environ, "PYTHONPATH": os.getcwd()}
        forwarder = subprocess.Popen(
            [sys.executable, "-m", "fcswarm", "gcs", str(out), "--mavlink", f"udpout:127.0.0.1:{port}"],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        while sign and not (out / "secrets" / "gcs.passphrase").exists() and forwarder.poll() is None:
            time.sleep(0.1)
        yield Swarm(s, out, forwarder, thread, result)
    finally:
        if forwarder is not None and forwarder.poll() is None:
            forwarder.kill()
            forwarder.wait()
        if thread.is_alive():
            from fcswarm.launcher.monitor import estop

            estop(out)
        thread.join(60)
