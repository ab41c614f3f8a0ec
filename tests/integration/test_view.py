"""``fcswarm view`` (fcswarm/launcher/view.py, docs/gcs.md §7): a real Foxglove WebSocket client on loopback
subscribes to what the view serves, a finished run replayed and a running swarm live, and the positions
it receives are the run's own."""

from __future__ import annotations

import asyncio
import json
import re
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from fcswarm.config.scenario import load, to_toml
from fcswarm.results.foxglove import mode_at
from fcswarm.results.trajectory import Trajectory

websockets = pytest.importorskip("websockets")
pytest.importorskip("foxglove")

SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
"""What the Foxglove app offers; the SDK's server takes the first."""


def _collect(url: str, topics: set[str], seconds: float) -> dict[str, list[tuple[int, Any]]]:
    """Subscribe to ``topics`` as Foxglove does (advertise → subscribe → binary message data: opcode 1,
    subscription id, log time in ns, payload) and collect (log time, decoded JSON) per topic."""

    async def run() -> dict[str, list[tuple[int, Any]]]:
        got: dict[str, list[tuple[int, Any]]] = {}
        by_sub: dict[int, str] = {}
        async with websockets.connect(url, subprotocols=SUBPROTOCOLS) as ws:
            end = time.monotonic() + seconds
            while (left := end - time.monotonic()) > 0:
                try:
                    msg = await asyncio.wait_for(ws.recv(), timeout=left)
                except TimeoutError:
                    break
                if isinstance(msg, str):
                    m = json.loads(msg)
                    if m["op"] == "advertise":
                        subs = [
                            {"id": len(by_sub) + i, "channelId": c["id"]}
                            for i, c in enumerate(c for c in m["channels"] if c["topic"] in topics)
                        ]
                        chans = {c["id"]: c["topic"] for c in m["channels"]}
                        by_sub |= {s["id"]: chans[s["channelId"]] for s in subs}
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                elif msg[0] == 1:
                    sub, ns = struct.unpack_from("<IQ", msg, 1)
                    got.setdefault(by_sub[sub], []).append((ns, json.loads(msg[13:])))
        return got

    return asyncio.run(run())


def _start_view(folder: Path, *args: str) -> tuple[subprocess.Popen[str], str]:
    """``fcswarm view folder --port 0 ...`` and the URL it prints."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "fcswarm", "view", str(folder), "--port", "0", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    assert proc.stdout is not None
    line = proc.stdout.readline()
    found = re.search(r"ws://127\.0\.0\.1:\d+", line)
    if found is None:
        proc.kill()
        raise AssertionError(f"no URL in {line!r}{proc.stdout.read()}")
    return proc, found.group(0)


def _stop(proc: subprocess.Popen[str]) -> None:
    proc.terminate()
    try:
        proc.wait(10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def _position(pose: dict[str, Any]) -> np.ndarray:
    q = pose["pose"]["position"]
    return np.array([q["x"], q["y"], q["z"]])


def test_a_finished_run_is_replayed_with_its_own_positions_modes_and_obstacles(tmp_path, fcswarm):
    run = tmp_path / "run"
    assert fcswarm("simulate", "experiment1", "--set", "run.duration=6", "--out", str(run)).code == 0
    s, tr = load(str(run / "scenario.toml")), Trajectory.load(run / "trajectory.npz")
    proc, url = _start_view(run, "--speed", "3", "--duration", "30")
    try:
        got = _collect(url, {"/obstacles", "/scene", "/agents/L1/pose", "/planner"}, 3.0)
    finally:
        _stop(proc)
    (_, boxes), *_ = got["/obstacles"]  # sent to this client when it subscribed
    assert len(boxes["entities"][0]["cubes"]) == len(s.obstacles) > 0
    l1 = tr.names.index("L1")
    poses = got["/agents/L1/pose"]
    assert len(poses) >= 20  # 10 per second of mission time, at three times mission time
    for ns, pose in poses:
        k = int(np.argmin(np.abs(tr.t - ns / 1e9)))
        assert abs(tr.t[k] - ns / 1e9) < 1e-9
        np.testing.assert_allclose(_position(pose), tr.p[k, l1], rtol=0, atol=1e-12)
    for ns, planner in got["/planner"]:
        assert planner["mode"] == mode_at(tr.events, ns / 1e9)
    ids = {e["id"] for e in got["/scene"][-1][1]["entities"]}
    assert ids == {*tr.names, "V", "formation"}


@pytest.mark.slow
def test_a_running_swarm_is_shown_live_where_its_agents_say_they_are(tmp_path):
    from fcswarm.launcher.launch import launch

    folder = tmp_path / "live"
    result: dict[str, Any] = {}
    mission = threading.Thread(
        target=lambda: result.update(
            zip(
                ("code", "folder"), launch(load("experiment1", ["run.duration=20"]), str(folder)), strict=True
            )
        ),
        daemon=True,
    )
    mission.start()
    deadline = time.monotonic() + 60
    while not (folder / "plan.json").exists() and time.monotonic() < deadline:
        time.sleep(0.1)
    proc, url = _start_view(folder, "--duration", "60")
    try:
        got = _collect(url, {"/obstacles", "/scene", "/agents/L1/pose", "/agents/F2/pose", "/planner"}, 6.0)
    finally:
        _stop(proc)
        mission.join(120)
    assert result["code"] in (0, 1)  # 1: 20 s are too short for the goal, which this test does not need
    exits = json.loads((folder / "metrics.json").read_text())["distributed"]["exit_codes"]
    assert set(exits.values()) == {0}, exits
    tr = Trajectory.load(folder / "trajectory.npz")
    for name in ("L1", "F2"):
        poses = got[f"/agents/{name}/pose"]
        assert len(poses) >= 20, name  # about 10 per second
        i = tr.names.index(name)
        for ns, pose in poses:  # the agent's shared state: its body's sample of that tick, in float32
            k = round(ns / 1e9 / (tr.t[1] - tr.t[0]))
            np.testing.assert_allclose(_position(pose), tr.p[k, i], rtol=0, atol=1e-6)
        assert [ns for ns, _ in poses] == sorted(ns for ns, _ in poses)
    scene = got["/scene"][-1][1]
    assert {e["id"] for e in scene["entities"]} == {*tr.names, "V", "formation"}
    ns, planner = got["/planner"][-1]
    assert planner["mode"] == mode_at(tr.events, ns / 1e9)
    assert got["/obstacles"]


def test_view_refuses_bad_input_in_one_line(tmp_path, fcswarm):
    r = fcswarm("view", str(tmp_path / "nothing"))
    assert r.code == 2 and "no scenario.toml" in r.err and "Traceback" not in r.err
    (tmp_path / "scenario.toml").write_text("", encoding="utf-8")
    r = fcswarm("view", str(tmp_path), "--speed", "0")
    assert r.code == 2 and "--speed" in r.err and len(r.err.strip().splitlines()) == 1
    r = fcswarm("view", str(tmp_path))
    assert r.code == 2 and "neither a finished run" in r.err
    (tmp_path / "scenario.toml").write_text(to_toml(load("experiment1")), encoding="utf-8")
    (tmp_path / "trajectory.npz").write_bytes(b"PK\x03\x04 torn")
    r = fcswarm("view", str(tmp_path))
    assert r.code == 2 and "not a readable trajectory" in r.err and "Traceback" not in r.err
