"""The safety layer of the agent processes, really started: the emergency stop (signed: a frame with the
wrong key stops nothing), the live link tables of ``fcswarm status``, a lost body, the geofence and the
separation alarm."""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest

from fcswarm.config.scenario import load
from fcswarm.launcher.launch import LaunchOptions, launch
from fcswarm.protocol.wire import new_key, write_key
from fcswarm.runtime.node import read_records

pytestmark = pytest.mark.slow

SHORT = ["controller.T=2.5", "controller.law=prescribed", "bodies.dt=0.02"]


def _records(folder, process):
    return read_records(folder / "records" / f"{process}.msgpack")


def test_status_shows_live_links_and_only_a_correctly_signed_estop_stops_every_process(tmp_path, fcswarm):
    s = load("paper-sim", ["run.duration=40", *SHORT])
    out = tmp_path / "run"
    result: dict[str, object] = {}

    def run() -> None:
        result["code"], result["folder"] = launch(s, str(out), LaunchOptions(clock="wall", sign=True))

    thread = threading.Thread(target=run)
    thread.start()
    try:
        deadline = time.monotonic() + 60
        while True:  # the swarm is up once every agent's table says every link is live
            r = fcswarm("status", str(out), "--once", "--timeout", "3")
            if r.code == 0 or time.monotonic() > deadline:
                break
            time.sleep(0.5)
        assert r.code == 0, r.out + r.err
        lines = r.out.splitlines()
        assert sum(" live " in line for line in lines) == len(s.directed_edges())  # one row per edge
        assert "16 agents" in lines[-1]
        rogue = tmp_path / "rogue.key"
        write_key(rogue, new_key())
        r = fcswarm("estop", str(out), "--key-file", str(rogue), "--timeout", "1.5")
        assert r.code == 1 and "still alive" in r.out  # a wrongly signed stop stops nothing
        r = fcswarm("estop", str(out))  # signed with the run's own key (its secrets/ folder)
        assert r.code == 0 and "18 processes stopped" in r.out, r.out
        print(r.out.strip())
    finally:
        if thread.is_alive() and (out / "plan.json").exists():
            fcswarm("estop", str(out))  # stop the swarm on every path
        thread.join(120)
    assert result["code"] == 1  # the mission was stopped, not completed
    folder = result["folder"]
    m = json.loads((folder / "metrics.json").read_text())
    assert m["distributed"]["estop"]["reason"] == "operator"
    assert m["interrupted"]
    processes = json.loads((folder / "plan.json").read_text())["processes"]
    for p in processes:
        if p != "launcher":
            stops = [r["estop"] for r in _records(folder, p) if "estop" in r]
            assert len(stops) == 1 and stops[0]["reason"] == "operator", p
    links = json.loads((folder / "links.json").read_text())["processes"]
    assert all(sum(audit["dropped"].values()) >= 1 for audit in links.values())  # the rogue frames


def test_a_lost_body_is_noticed_and_the_agents_stop_commanding(tmp_path):
    faults = tmp_path / "faults.toml"
    faults.write_text('[[faults]]\nkind = "kill"\nprocess = "world"\nstart = 3.0\n')
    s = load("paper-sim", ["run.duration=8", *SHORT])
    _, folder = launch(s, str(tmp_path / "run"), LaunchOptions(clock="wall", faults=str(faults)))
    world = [r for r in _records(folder, "world") if "k" in r]
    assert world and world[-1]["k"] >= round(3.0 / 0.02) - 50  # kept up to its last flush (every 50)
    assert (folder / "metrics.json").exists() and (folder / "trajectory.npz").exists()
    for a in s.agents:
        records = _records(folder, f"agent-{a.name}")
        lost = [r for r in records if r.get("event") == "body-lost"]
        assert len(lost) == 1, a.name
        assert lost[0]["after_tick"] >= world[-1]["k"] - 5  # noticed after the last sample the world sent
        assert [t for t in records if "health" in t][-1]["health"]["mode"] == "body-lost"


def test_geofence_holds_the_team_back_and_close_neighbours_raise_the_separation_alarm(tmp_path):
    s = load(
        "experiment1",
        [
            "run.duration=16",
            "safety.geofence_min=[-4, -3, 0]",
            "safety.geofence_max=[0, 3, 3]",
            "safety.min_separation=0.8",
        ],
    )
    _, folder = launch(s, str(tmp_path / "run"))  # lockstep: deterministic
    tr = np.load(folder / "trajectory.npz")
    overshoot = float(tr["p"][..., 0].max())
    print(f"geofence x <= 0: furthest x reached {overshoot:.3f} m")
    assert 0.0 < overshoot <= 0.3  # the virtual leader goes on towards x = 5; the agents stop at the fence
    fenced = {
        a.name
        for a in s.agents
        if any(r.get("mode") == "geofence" for r in _records(folder, f"agent-{a.name}"))
    }
    assert {"L1"} <= fenced
    alarms = [
        r for a in s.agents for r in _records(folder, f"agent-{a.name}") if r.get("alarm") == "separation"
    ]
    assert alarms and all(r["distance"] < 0.8 for r in alarms)
    tables = [r["health"] for r in _records(folder, "agent-L1") if "health" in r]
    assert any(any(x.startswith("separation") for x in t["alarms"]) for t in tables)
    m = json.loads((folder / "metrics.json").read_text())
    assert m["collisions"] == 0
