"""Distributed runs: real child processes, one Zenoh session each on loopback (multicast and gossip off,
a per-run key prefix), linked only along the graph. What they must show: the same trajectory as the
reference runner, and that every process heard exactly what the graph allows."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fcswarm.config.scenario import VIRTUAL_LEADER, load
from fcswarm.launcher.launch import LaunchOptions, launch
from fcswarm.protocol.keys import AGENT, Keys
from fcswarm.results.trajectory import Trajectory
from fcswarm.runtime.node import read_records
from simworld.reference import ReferenceRunner

pytestmark = pytest.mark.slow


SENSING = ["positioning.preset=lighthouse", "positioning.delay=0.03", "positioning.seed=1"]
"""experiment1 as a Lighthouse deck estimates it, 30 ms late (docs/sensing.md §2): noise, a drifting
bias, dropped samples, the acceleration's bandwidth. The agents never hear the truth. The planner runs
its route layer (docs/planner.md §7), so its evidence grid and searches are checked tick for tick too,
and every agent its avoidance filter on what its body's relative sensor reports (docs/theory.md §8):
without the filter two agents of this run come within 0.16 m of each other, so the filter acts. The
leaders' wall barriers are set at 0.2 m, inside the route's 0.15 m clearance, so that they act too."""
EXTRA = ["planner.mode=route", "safety.avoidance=true", "safety.avoid_wall=0.2"]


@pytest.fixture(scope="module")
def experiment1_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("exp1") / "run"
    code, folder = launch(load("experiment1", [*SENSING, *EXTRA]), str(out))
    return code, folder


def test_distributed_experiment1_completes_the_mission(experiment1_run):
    code, folder = experiment1_run
    assert code == 0, (folder / "links.json").read_text()
    m = json.loads((folder / "metrics.json").read_text())
    assert m["goal_reached"] and m["collisions"] == 0
    # the followers fly on their estimates: a 2 cm bias moves them off the leaders' true hull now and then
    assert m["fraction_followers_inside_hull_after_T"] >= 0.95
    assert m["acceleration_feedback"] == "delayed"
    for name in ("fig9_trajectories.png", "fig11_errors.png", "trajectory.npz", "links.json"):
        assert (folder / name).exists()


def test_distributed_experiment1_equals_the_reference_tick_for_tick(experiment1_run):
    _, folder = experiment1_run
    s = load(str(folder / "scenario.toml"))
    distributed = Trajectory.load(folder / "trajectory.npz")
    reference = ReferenceRunner(s, wire=True).run()
    assert distributed.p.shape == reference.p.shape
    gap = float(np.abs(distributed.p - reference.p).max())
    print(f"experiment1: max position difference distributed vs reference = {gap:.3g} m")
    assert gap <= 1e-9  # docs/runtime.md §5.3: 1.2e-15 m
    # every applied command; the last tick's are only recorded, and an agent may end before the world
    # hears its last one (the world then records the one it held: simworld/process.py)
    assert np.abs(distributed.u[:-1] - reference.u[:-1]).max() <= 1e-9
    # the true errors, here from the world's and the planner's float64 records, in the reference from
    # the wire's float32 s and V: the same within that rounding (a run on the truth compares the agents'
    # own errors at 1e-9: tests/faults/test_relay.py)
    assert np.abs(distributed.xi - reference.xi).max() <= 1e-6
    assert [e["mode"] for e in distributed.events] == [e["mode"] for e in reference.events]
    # the filter really acted, in the agent processes, on their relative sensors
    avoided = {
        a.name: sum(
            bool(r.get("avoided")) for r in read_records(folder / "records" / f"agent-{a.name}.msgpack")
        )
        for a in s.agents
    }
    print(f"experiment1: ticks the avoidance filter changed u_i, per agent: {avoided}")
    assert sum(avoided.values()) >= 100, avoided
    # and the wall barriers acted: with them where the route keeps clear of every wall, the run differs
    clear = s.replace(safety=dataclasses.replace(s.safety, avoid_wall=0.08))
    assert np.abs(ReferenceRunner(clear, wire=True).run().p - distributed.p).max() > 1e-3


def _expected_heard(s, keys: Keys) -> dict[str, set[str]]:
    expected: dict[str, set[str]] = {}
    for a in s.agents:
        heard = {keys.body_state(a.name)}
        for src, dst, _ in s.directed_edges():
            if dst == a.name:
                heard.add(keys.reference if src == VIRTUAL_LEADER else keys.agent_state(src))
        if a.role == "leader":
            heard |= {keys.scale, keys.body_range(a.name)}
        if s.safety.avoidance:
            heard.add(keys.body_nearby(a.name))
        expected[AGENT.format(a.name)] = heard
    expected["planner"] = {keys.leader_report(a.name) for a in s.leaders}
    expected["world"] = {keys.agent_command(a.name) for a in s.agents}
    return expected


def test_every_process_heard_exactly_what_the_graph_allows(experiment1_run):
    _, folder = experiment1_run
    s = load(str(folder / "scenario.toml"))
    links = json.loads((folder / "links.json").read_text())
    keys = Keys(links["swarm"])
    for process, heard in _expected_heard(s, keys).items():
        audit = links["processes"][process]
        assert set(audit["heard"]) == heard, process
        assert not audit["dropped"] and not any(audit["lost"].values()), process
    # the planner never hears a follower; the world hears no state at all
    assert not any("/F" in k for k in links["processes"]["planner"]["heard"])


def test_mesh_links_match_the_graph(experiment1_run):
    _, folder = experiment1_run
    s = load(str(folder / "scenario.toml"))
    links = json.loads((folder / "links.json").read_text())["processes"]
    for a in s.agents:
        neighbours = {src for src, dst, _ in s.directed_edges() if dst == a.name and src != VIRTUAL_LEADER}
        neighbours |= {dst for src, dst, _ in s.directed_edges() if src == a.name}
        expected = len(neighbours) + 1 + (a.role == "leader") + 1  # graph, world, planner, launcher
        assert links[AGENT.format(a.name)]["links"] == expected, a.name
    assert links["planner"]["links"] == len(s.leaders) + 1
    assert links["world"]["links"] == len(s.agents) + 1


def test_parallel_runs_do_not_cross_talk(tmp_path):
    env = {**os.environ, "PYTHONPATH": os.getcwd()}
    outs = [tmp_path / f"run{k}" for k in range(2)]
    procs = [
        subprocess.Popen(
            [
                sys.executable,
                "-m",
                "fcswarm",
                "launch",
                "paper-sim",
                "--set",
                "run.duration=1.5",
                "--set",
                f"start.seed={k}",
                "--out",
                str(out),
            ],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
        )
        for k, out in enumerate(outs)
    ]
    for proc in procs:
        stdout, _ = proc.communicate(timeout=240)
        assert proc.returncode == 0, stdout.decode()
    swarms = []
    for out in outs:
        links = json.loads((out / "links.json").read_text())
        prefix = Keys(links["swarm"]).prefix
        swarms.append(prefix)
        for audit in links["processes"].values():
            assert all(k.startswith(prefix + "/") for k in audit["heard"])
        s = load(str(out / "scenario.toml"))
        gap = np.abs(Trajectory.load(out / "trajectory.npz").p - ReferenceRunner(s, wire=True).run().p).max()
        assert gap <= 1e-9
    assert swarms[0] != swarms[1]


def test_launch_refuses_bad_input_in_one_line(fcswarm, tmp_path):
    r = fcswarm("launch", "paper-sim", "--profile", "cloud", "--out", str(tmp_path / "r"))
    assert r.code == 2 and "invalid choice: 'cloud'" in r.err
    r = fcswarm("launch", "paper-sim", "--set", "agents.L1.id=300", "--out", str(tmp_path / "r2"))
    assert r.code == 2 and "id 300 cannot be a MAVLink system id" in r.err
    assert len(r.err.strip().splitlines()) == 1


def test_spawned_roles_answer_help():
    env = {**os.environ, "PYTHONPATH": os.getcwd()}
    for module in ("agent", "planner", "simworld"):
        proc = subprocess.run(
            [sys.executable, "-m", module, "--help"], env=env, capture_output=True, text=True, timeout=60
        )
        assert proc.returncode == 0 and "--swarm" in proc.stdout, module


def test_a_process_with_a_bad_scenario_fails_cleanly(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("schema = 1\n")
    env = {**os.environ, "PYTHONPATH": os.getcwd()}
    proc = subprocess.run(
        [sys.executable, "-m", "agent", str(bad), "--name", "L1", "--swarm", "x", "--run-dir", str(tmp_path)],
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert proc.stderr.strip().startswith("fcswarm: error: bad.toml:")


def test_spawn_script_starts_the_same_processes_and_collects_the_run(tmp_path):
    """deploy/spawn.sh prints and starts every process by hand (no launcher), then collects the run."""
    out = tmp_path / "spawned"
    env = {**os.environ, "PYTHONPATH": os.getcwd(), "FCSWARM": f"{sys.executable} -m fcswarm"}
    proc = subprocess.run(
        ["bash", "deploy/spawn.sh", "paper-sim", str(out), "--set", "run.duration=1"],
        env=env,
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    printed = [line for line in proc.stdout.splitlines() if " -m fcswarm " in line]
    assert len(printed) == 2 + 16  # world, planner, 16 agents, each command shown before it runs
    assert all("-l tcp/127.0.0.1:" in line for line in printed)
    s = load(str(out / "scenario.toml"))
    gap = np.abs(Trajectory.load(out / "trajectory.npz").p - ReferenceRunner(s, wire=True).run().p).max()
    assert gap <= 1e-9
    links = json.loads((out / "links.json").read_text())["processes"]
    assert links["world"]["links"] == 16  # no launcher: agents only


def test_router_profile_gives_the_same_run_with_one_link_each(tmp_path):
    code, folder = launch(
        load("paper-sim", ["run.duration=1"]), str(tmp_path / "router"), LaunchOptions(profile="router")
    )
    assert code == 0
    links = json.loads((folder / "links.json").read_text())["processes"]
    assert set(links) == {"world", "planner", *(f"agent-{a.name}" for a in load("paper-sim").agents)}
    assert all(audit["links"] == 1 for audit in links.values())  # each a client of the router only
    s = load(str(folder / "scenario.toml"))
    gap = np.abs(Trajectory.load(folder / "trajectory.npz").p - ReferenceRunner(s, wire=True).run().p).max()
    assert gap <= 1e-9


def test_every_command_of_the_generated_compose_file_runs_as_a_local_process(tmp_path, fcswarm):
    """Containers cannot start here, so run each service's command as a process, with the service
    name 'router' mapped to the router's published address and, in place of the zenohd image, a Python
    router session opened from the compose folder's router.json5 (the same Zenoh config parser, with the
    ACL and the password dictionary the services log in against) listening there, as Docker's port
    publishing would. ``fcswarm status`` from the host reaches the run through plan.json alone."""
    import importlib.metadata
    import threading

    from fcswarm.launcher.compose import ZENOH_IMAGE
    from fcswarm.runtime import bus

    out = tmp_path / "compose"
    port = bus.free_port()
    r = fcswarm(
        "compose", "paper-sim", "--set", "run.duration=4", "--out", str(out), "--publish", f"127.0.0.1:{port}"
    )
    assert r.code == 0, r.err
    doc = json.loads((out / "docker-compose.yml").read_text())
    zenoh_version = importlib.metadata.version("eclipse-zenoh")
    assert doc["services"]["router"]["image"] == ZENOH_IMAGE == f"eclipse/zenoh:{zenoh_version}"
    assert doc["services"]["router"]["ports"] == [f"127.0.0.1:{port}:7447"]
    assert json.loads((out / "plan.json").read_text())["endpoints"]["router"] == f"tcp/127.0.0.1:{port}"
    env = {**os.environ, "PYTHONPATH": os.getcwd()}

    def local(cmd):
        cmd = [
            part.replace("tcp/router:7447", f"tcp/127.0.0.1:{port}").replace("/run", str(out)) for part in cmd
        ]
        return [sys.executable, "-m", "fcswarm", *cmd[1:]] if cmd[0] == "fcswarm" else cmd

    import zenoh

    router_json5 = (out / "router.json5").read_text()
    assert '"default_permission": "deny"' in router_json5
    router = zenoh.open(
        zenoh.Config.from_json5(
            router_json5.replace("tcp/0.0.0.0:7447", f"tcp/127.0.0.1:{port}").replace('"/run/', f'"{out}/')
        )
    )
    seen: dict[str, object] = {}
    try:
        commands = [svc["command"] for name, svc in doc["services"].items() if name != "router"]
        late = commands[-1]  # the last agent joins by id and takes the scenario from the running swarm
        name_at = late.index("--name")
        late[name_at : name_at + 2] = ["--id", str(load("paper-sim").agent(late[name_at + 1]).id)]
        late[late.index("/run/scenario.toml")] = "swarm:"
        procs = [
            subprocess.Popen(local(cmd), env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            for cmd in commands
        ]
        assert len(procs) == 2 + 16

        def watch() -> None:  # from the host, as a user would: the run folder and its secrets, nothing else
            seen["status"] = fcswarm("status", str(out), "--once", "--timeout", "30")

        watcher = threading.Thread(target=watch)
        watcher.start()
        assert all(p.wait(timeout=240) == 0 for p in procs)
        watcher.join(60)
    finally:
        router.close()
    status = seen["status"]
    assert status.code == 0 and "16 agents" in status.out, status.out + status.err  # type: ignore[attr-defined]
    r = fcswarm("collect", str(out))
    assert r.code == 0, r.err
    s = load(str(out / "scenario.toml"))
    gap = np.abs(Trajectory.load(out / "trajectory.npz").p - ReferenceRunner(s, wire=True).run().p).max()
    assert gap <= 1e-9


def test_the_compose_file_follows_the_compose_specification(tmp_path, fcswarm):
    """Checked by check-jsonschema against the compose specification's schema it ships; and one image,
    built once, every service under init, the router's port published on loopback."""
    for clock, args in (("lockstep", []), ("wall", ["--clock", "wall", "--no-acl"])):
        out = tmp_path / clock
        r = fcswarm("compose", "experiment1", "--out", str(out), *args)
        assert r.code == 0, r.err
        path = out / "docker-compose.yml"
        checker = str(Path(sys.executable).parent / "check-jsonschema")
        check = subprocess.run(
            [checker, "--builtin-schema", "vendor.compose-spec", str(path)],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert check.returncode == 0, check.stdout + check.stderr
        services = json.loads(path.read_text())["services"]
        assert services["router"]["ports"] == ["127.0.0.1:7447:7447"]
        assert all(svc["init"] is True for svc in services.values())
        fcswarm_services = {n: svc for n, svc in services.items() if n != "router"}
        assert {svc["image"] for svc in fcswarm_services.values()} == {"fcswarm:local"}
        assert sum("build" in svc for svc in fcswarm_services.values()) == 1
        assert all(
            svc.get("pull_policy") == "never" for svc in fcswarm_services.values() if "build" not in svc
        )
        assert all(clock in svc["command"] for svc in fcswarm_services.values())
    r = fcswarm("compose", "experiment1", "--out", str(tmp_path / "bad"), "--publish", "127.0.0.1:99999")
    assert r.code == 2 and "--publish" in r.err


@pytest.mark.parametrize("profile", ["router", "mesh"])
def test_rogue_frames_are_rejected_by_signature_and_never_change_a_command(tmp_path, profile):
    """A process without the swarm key joins a signed run (a client of the router; in the mesh profile a
    peer that dials the world, L1 and F1 directly), and publishes forged, unsigned and replayed frames
    on an agent's command key and a body's state key. The router's ACL is off here so that the rogue
    gets in: this checks the signing layer on its own (tests/faults/test_security.py checks that the
    ACL keeps such a process out)."""
    import re
    import threading
    import time

    import zenoh

    from fcswarm.protocol.wire import Encoder, new_key
    from fcswarm.runtime import bus

    out = tmp_path / "signed"
    result = {}
    run = threading.Thread(
        target=lambda: result.update(
            zip(
                ("code", "folder"),
                launch(
                    load("paper-sim", ["run.duration=4"]),
                    str(out),
                    LaunchOptions(profile=profile, sign=True, access=False),
                ),
                strict=True,
            )
        ),
    )
    run.start()
    deadline = time.monotonic() + 60
    if profile == "router":
        log = out / "logs" / "router.log"
        while time.monotonic() < deadline and not (log.exists() and "listening" in log.read_text()):
            time.sleep(0.05)
        endpoint, swarm = re.search(r"listening on (\S+) for swarm (\S+)", log.read_text()).groups()
        conf = bus.config([], [endpoint], mode="client")
    else:
        while time.monotonic() < deadline and not (out / "plan.json").exists():
            time.sleep(0.05)
        plan = json.loads((out / "plan.json").read_text())
        swarm = plan["swarm"]
        conf = bus.config([], [plan["endpoints"][p] for p in ("world", "agent-L1", "agent-F1")])
    keys = Keys(swarm)
    captured = []
    forger, plain = Encoder(9, new_key()), Encoder(9)
    ticking = threading.Event()
    with zenoh.open(conf) as rogue:
        rogue.declare_subscriber(keys.agent_command("L1"), lambda s: captured.append(s.payload.to_bytes()))
        rogue.declare_subscriber(keys.tick, lambda s: ticking.set())
        assert ticking.wait(60)  # attack while the mission runs
        while not captured and run.is_alive():
            time.sleep(0.001)
        replay = captured[0]  # a real, signed command of L1 (captured before the rogue's own frames)
        stop_at = time.monotonic() + 60
        while run.is_alive() and time.monotonic() < stop_at:
            rogue.put(
                keys.agent_command("L1"), forger.command(keys.agent_command("L1"), 0.5, [9.0, 9.0, 9.0], 9)
            )
            rogue.put(
                keys.agent_command("L1"), plain.command(keys.agent_command("L1"), 0.5, [9.0, 9.0, 9.0], 9)
            )
            rogue.put(
                keys.body_state("F1"),
                plain.state(keys.body_state("F1"), 0.5, [50.0, 0, 0], [0, 0, 0], [0, 0, 0]),
            )
            rogue.put(keys.agent_command("L1"), replay)
            time.sleep(0.005)
    run.join(240)
    assert result["code"] == 0
    folder = result["folder"]
    links = json.loads((folder / "links.json").read_text())["processes"]
    world, follower = links["world"]["dropped"], links["agent-F1"]["dropped"]
    assert world.get("forged", 0) > 0 and world.get("unsigned", 0) > 0 and world.get("replayed", 0) > 0
    assert follower.get("unsigned", 0) > 0
    s = load(str(folder / "scenario.toml"))
    gap = np.abs(Trajectory.load(folder / "trajectory.npz").p - ReferenceRunner(s, wire=True).run().p).max()
    assert gap == 0.0  # not one rogue frame changed a command
