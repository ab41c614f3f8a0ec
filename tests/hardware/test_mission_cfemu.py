"""The whole mission with emulated Crazyflies: agents and planner as in simulation, the bridge in the
world's place talking real cflib (udp://) to ``fcswarm cfemu``."""

from __future__ import annotations

import json
import shlex
from pathlib import Path

import numpy as np
import pytest

from fcswarm.config.scenario import load
from fcswarm.launcher.hwlaunch import prepare
from fcswarm.launcher.mesh import WORLD, command, make_plan
from fcswarm.protocol.keys import worlds
from fcswarm.runtime.node import read_records
from tests.wallclock import MAX_MISSED, missed


def test_agents_start_with_the_same_command_lines_as_in_simulation(tmp_path):
    s = load("experiment1")
    plan = make_plan(s)
    path, run = Path("scenario.toml"), Path("run")
    for name in plan.processes[1:]:
        sim = command(plan, name, path, "swarm", run, "wall")
        hw = command(plan, name, path, "swarm", run, "wall", bodies="cfemu")
        if name == WORLD:
            assert sim[3] == "world" and hw[3] == "hwbridge" and sim[4:] == hw[4:], shlex.join(hw)
        else:
            assert sim == hw


def test_cfemu_bodies_point_every_agent_at_its_own_emulated_port():
    s, port = prepare(load("experiment1"), "cfemu", "wall", None)
    uris = [v.uri for v in s.hardware.vehicles]
    assert uris == [f"udp://127.0.0.1:{port + i}" for i in range(6)]
    assert [v.agent for v in s.hardware.vehicles] == [a.name for a in s.agents]
    assert s.hardware.on_vehicle_lost == "land-all" and s.hardware.vehicle("L1").decks[0] == "multiranger"


@pytest.mark.slow
def test_experiment1_with_emulated_crazyflies_completes_the_mission_under_motion_capture(tmp_path):
    """The same mission, clearances and hull as simworld's (docs/crazyflie.md §3.4), with every vehicle
    positioned by motion capture end to end (§1.11): the emulated QTM read by Qualisys's SDK in
    ``fcswarm mocap``, each pose on the swarm's keys, forwarded by the bridges as extpose over cflib, the
    emulated vehicles' only position source. It was flaky (1 contact in about half the runs, a vertical
    oscillation of the whole team) while the bridge published the estimator's acceleration; it publishes
    the reference's (``Hardware.acceleration``). The bridges tick at 50 Hz, the radio's state and
    setpoint rates (on this loaded 2-core box 100 Hz ticks missed most of their deadlines)."""
    from fcswarm.launcher.launch import LaunchOptions, launch

    # This runs on a shared 2-core box where other runs stall whole processes for over a second (all six
    # links "lost" at once): give the watchdogs room; their own behaviour is tested in test_bridge.py.
    tolerant = ["hardware.lost_after=4.0", "hardware.agent_land_after=5.0"]
    s = load("experiment1", [*tolerant, "positioning.preset=mocap", "bodies.dt=0.02"])
    code, folder = launch(s, str(tmp_path / "cfemu"), LaunchOptions(clock="wall", bodies="cfemu"))
    m = json.loads((folder / "metrics.json").read_text())
    late = missed(m)
    if late > MAX_MISSED:
        pytest.skip(f"the host did not keep the wall clock: the bridges missed {late:.0%} of their ticks")
    logs = {log.name: log.read_text()[-1500:] for log in sorted((folder / "logs").glob("world*.log"))}
    assert code == 0, (m["modes"], m["distributed"]["exit_codes"], logs)  # the bridges' logs say why
    assert m["goal_reached"] and m["collisions"] == 0
    # 100 % in most runs; 93 % seen with the machine at load 15-25 (followers lag after the escape)
    assert m["fraction_followers_inside_hull_after_T"] >= 0.9
    tr = np.load(folder / "trajectory.npz")
    after = tr["t"] >= s.controller.T
    height = np.abs(tr["p"][after, :, 2] - tr["p_v"][after, None, 2]).max()
    assert height < 0.05, f"the team left V's height by {height:.3f} m"  # 0.6 m with the estimator's a_i
    d = m["distributed"]
    assert d["bodies"] == "cfemu" and d["sense_to_act_latency_ms"]["n"] > 1000
    assert set(d["exit_codes"].values()) == {0} and "mocap" in d["exit_codes"]
    bridges = ("world-radio0", "world-radio1")  # experiment1's two Crazyradios: one bridge each
    assert set(bridges) <= set(d["exit_codes"]) and WORLD not in d["exit_codes"]
    for bridge in bridges:
        records = read_records(folder / "records" / f"{bridge}.msgpack")
        summary = next(r for r in reversed(records) if r.get("summary"))
        assert not [e for e in summary["events"] if "lost" in e["event"] or "pose" in e["event"]], bridge
        assert summary["heard"] and all(
            any(k.endswith(f"/mocap/{n}/pose") for k in summary["heard"])
            for n in worlds(s, "hardware")[bridge]
        ), bridge
    mocap = next(r for r in reversed(read_records(folder / "records" / "mocap.msgpack")) if r.get("summary"))
    assert mocap["poses_published"] > 6 * 50 * 40, mocap  # 100 Hz for each of six bodies, most of the run
    # the avoidance filter is on for vehicles (hardware.avoidance): each bridge's relative sensors see
    # the other bridge's vehicles on their body keys, and the agents' filters act on what they report
    links = json.loads((folder / "links.json").read_text())["processes"]
    groups = worlds(s, "hardware")
    for bridge in bridges:
        heard = {k.split("/")[-2] for k in links[bridge]["heard"] if "/body/" in k}
        assert heard == {a.name for a in s.agents} - set(groups[bridge]), (bridge, heard)
    avoided = sum(
        bool(r.get("avoided"))
        for a in s.agents
        for r in read_records(folder / "records" / f"agent-{a.name}.msgpack")
    )
    assert avoided > 100, avoided
    # one tick clock: both bridges put tick 0 at the same instant of the wall clock (the start they agree
    # on, hwbridge.process.agree_start), and each then publishes tick k on time: on this loaded 2-core box
    # a bridge's loop runs late now and then (medians of 0.06 ms idle, 8 ms under load), so the median gap
    # is held to two ticks: a bridge that could not keep up at all
    tick0 = [
        next(r for r in reversed(read_records(folder / "records" / f"{b}.msgpack")) if r.get("summary"))[
            "tick0"
        ]
        for b in bridges
    ]
    assert abs(tick0[0] - tick0[1]) < 0.002, tick0
    ticks = [
        {r["k"]: r["published"] for r in read_records(folder / "records" / f"{b}.msgpack") if "k" in r}
        for b in bridges
    ]
    common = sorted(set(ticks[0]) & set(ticks[1]))
    skew = np.median([abs(ticks[0][k] - ticks[1][k]) for k in common])
    assert len(common) > 0.8 * s.run.duration / s.bodies.dt and skew < 2 * s.bodies.dt, skew
    print(
        f"cfemu mission: goal at {m['time_to_goal']:.1f} s, collisions {m['collisions']}, clearance "
        f"{m['min_obstacle_clearance']:.3f} m, off V's height {height:.3f} m, hull {100 * m['fraction_followers_inside_hull_after_T']:.1f} %, "
        f"sense-to-act {d['sense_to_act_latency_ms']}, tick skew between the bridges {1e3 * skew:.2f} ms"
    )
