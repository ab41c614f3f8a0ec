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


SENSING = ["positioning.preset=lighthouse", "positioning.delay=0.04", "positioning.seed=1"]
"""experiment1 as a Lighthouse deck estimates it, 40 ms (two ticks) late (docs/sensing.md §2): noise, a drifting
bias, dropped samples, the acceleration's bandwidth. The agents never hear the truth. The planner runs
its route layer (docs/planner.md §7), so its evidence grid and searches are checked tick for tick too,
and every agent its avoidance filter on what its body's relative sensor reports (docs/theory.md §8):
without the filter two agents of this run come within 0.16 m of each other, so the filter acts. The
leaders' wall barriers are set at 0.2 m, inside the route's 0.15 m clearance, so that they act too. It
runs at 50 Hz, half the scenario's rate, which halves the suite's longest lockstep run."""
EXTRA = ["planner.mode=route", "safety.avoidance=true", "safety.avoid_wall=0.2", "bodies.dt=0.02"]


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
    assert gap <= 1e-9  # docs/runtime.md §5.3: 0 m at 50 Hz, about 1e-15 m at 100 Hz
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
        if a.role == "leader":  # (the beams and the relative sensor come in the body's samples)
            heard.add(keys.scale)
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


def test_a_run_joins_a_router_that_is_already_running_under_its_acl(tmp_path):
    """``fcswarm router`` started on its own with the scenario's ACL (as a lab runs one for a room), and
    ``launch --join`` on it: the run logs in with the credentials the router was given, equals the
    reference, and leaves the router to its owner."""
    from fcswarm.runtime.bus import free_port

    s = load("paper-sim", ["run.duration=1"])
    secrets_dir, swarm = tmp_path / "keys", "lab-room-1"
    env = {**os.environ, "PYTHONPATH": os.getcwd()}
    fcswarm = [sys.executable, "-m", "fcswarm"]
    subprocess.run(
        [*fcswarm, "keys", "--out", str(secrets_dir), "--scenario", "paper-sim"], check=True, env=env
    )
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = subprocess.Popen(
        [
            *fcswarm,
            "router",
            "-l",
            endpoint,
            "--scenario",
            "paper-sim",
            "--swarm",
            swarm,
            "--secrets",
            str(secrets_dir),
        ],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        assert router.stdout is not None and "listening" in router.stdout.readline()
        options = LaunchOptions(join=endpoint, profile="router", swarm=swarm, secrets_dir=str(secrets_dir))
        code, folder = launch(s, str(tmp_path / "run"), options)
        assert code == 0, (folder / "logs" / "planner.log").read_text()[-1000:]
        assert router.poll() is None  # not the launcher's to stop
        plan = json.loads((folder / "plan.json").read_text())
        assert plan["endpoints"]["router"] == endpoint and plan["swarm"] == swarm
        links = json.loads((folder / "links.json").read_text())["processes"]
        assert all(audit["links"] == 1 for audit in links.values())
        gap = np.abs(
            Trajectory.load(folder / "trajectory.npz").p
            - ReferenceRunner(load(str(folder / "scenario.toml")), wire=True).run().p
        ).max()
        assert gap <= 1e-9
    finally:
        router.terminate()
        router.wait(10)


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


def test_the_cfemu_compose_file_runs_its_bridges_against_the_emulator_service(tmp_path, fcswarm):
    """``compose --bodies cfemu``: the emulated Crazyflies in a ``cfemu`` service, the bridges in the
    world's place flying them over cflib's udp:// link by service name once its health check passes.
    Run here as local processes, as in the test above: the service names 'router' and 'cfemu' mapped to
    loopback, the emulator on free ports, the health check run as Docker would run it. ``fcswarm gcs``
    on the host reaches the deployment through plan.json and shows each vehicle's battery and phase."""
    import re
    import time

    import zenoh

    from fcswarm.launcher.hwlaunch import free_udp_base
    from fcswarm.runtime import bus
    from tests.groundstation import free_port, ground_station

    fcswarm_cmd = [sys.executable, "-m", "fcswarm"]

    out = tmp_path / "compose"
    port = bus.free_port()
    sets = [
        "--set",
        "run.duration=6",
        "--set",
        "hardware.lost_after=4.0",
        "--set",
        "hardware.agent_land_after=5.0",
    ]
    r = fcswarm(
        "compose",
        "experiment1",
        "--bodies",
        "cfemu",
        *sets,
        "--out",
        str(out),
        "--publish",
        f"127.0.0.1:{port}",
    )
    assert r.code == 0, r.err
    services = json.loads((out / "docker-compose.yml").read_text())["services"]
    bridges = ["world-radio0", "world-radio1"]
    assert set(bridges) <= set(services) and "world" not in services
    for b in bridges:
        assert services[b]["depends_on"]["cfemu"] == {"condition": "service_healthy"}
        assert services[b]["command"][:2] == ["fcswarm", "hwbridge"]
    toml = (out / "scenario.toml").read_text()
    assert re.findall(r'uri = "udp://cfemu:(\d+)"', toml) == [str(19850 + i) for i in range(6)]
    base = free_udp_base(6)
    for i in range(6):  # what the compose network's DNS does for 'cfemu'
        toml = toml.replace(f'"udp://cfemu:{19850 + i}"', f'"udp://127.0.0.1:{base + i}"')
    (out / "scenario.toml").write_text(toml)
    env = {**os.environ, "PYTHONPATH": os.getcwd()}

    def local(cmd):
        cmd = [
            part.replace("tcp/router:7447", f"tcp/127.0.0.1:{port}")
            .replace("/run", str(out))
            .replace("0.0.0.0", "127.0.0.1")
            .replace(str(list(range(19850, 19856))), str(list(range(base, base + 6))))
            for part in cmd
        ]
        cmd = [str(base) if part == "19850" else part for part in cmd]
        return (
            [sys.executable, "-m", "fcswarm", *cmd[1:]] if cmd[0] == "fcswarm" else [sys.executable, *cmd[1:]]
        )

    router_json5 = (out / "router.json5").read_text()
    router = zenoh.open(
        zenoh.Config.from_json5(
            router_json5.replace("tcp/0.0.0.0:7447", f"tcp/127.0.0.1:{port}").replace('"/run/', f'"{out}/')
        )
    )
    procs: dict[str, subprocess.Popen[bytes]] = {}
    try:
        procs["cfemu"] = subprocess.Popen(local(services["cfemu"]["command"]), env=env)
        check = local(services["cfemu"]["healthcheck"]["test"][1:])  # ["CMD", "python", "-c", ...]
        assert check[1] == "-c"
        deadline = time.monotonic() + 30
        while subprocess.run(check, env=env, timeout=30).returncode != 0:
            assert time.monotonic() < deadline, "the cfemu service never became healthy"
        for name, svc in services.items():
            if name not in ("router", "cfemu"):
                procs[name] = subprocess.Popen(
                    local(svc["command"]), env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
                )
        # a ground station on the host, through the published port under the operator's login
        ground = free_port()
        gs = ground_station(ground)
        forwarder = subprocess.Popen(
            [*fcswarm_cmd, "gcs", str(out), "--mavlink", f"udpout:127.0.0.1:{ground}"],
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        procs["gcs"] = forwarder
        volts: dict[int, list[int]] = {}
        texts: dict[int, list[str]] = {}
        drained = None  # until every vehicle has landed and its bridge gone, and 2 s more for the last frames
        while drained is None or time.monotonic() < drained:
            if drained is None and all(procs[b].poll() is not None for b in bridges):
                drained = time.monotonic() + 2.0
            msg = gs.recv_match(type=["SYS_STATUS", "BATTERY_STATUS", "STATUSTEXT"], timeout=0.5)
            if msg is None:
                continue
            if msg.get_type() == "STATUSTEXT":
                texts.setdefault(msg.get_srcSystem(), []).append(msg.text)
            elif msg.get_type() == "BATTERY_STATUS":
                assert msg.voltages[0] == volts[msg.get_srcSystem()][-1]  # the SYS_STATUS before it
            else:
                volts.setdefault(msg.get_srcSystem(), []).append(msg.voltage_battery)
        gs.close()
        codes = {n: p.wait(timeout=180) for n, p in procs.items() if n not in ("cfemu", "gcs")}
        assert set(codes.values()) == {0}, codes
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.terminate()
                p.wait(10)
        router.close()
    # what the ground station saw of each vehicle: the voltage its emulated firmware reports (4.1 V at
    # start, draining while it flies) and its phases, the landing at the end included
    ids = {a.id: a.name for a in load("experiment1").agents}
    assert set(volts) == set(ids), volts
    # 65535 is MAVLink's "unknown": sent while a bridge has said nothing for 3 s (before its flight starts)
    known = {i: [x for x in v if x != 65535] for i, v in volts.items()}
    assert all(v and all(3000 <= x <= 4100 for x in v) for v in known.values()), volts
    assert all(v[-1] < v[0] for v in known.values()), volts
    for i, name in ids.items():  # what it flew through, in order, as the ground station's log has it
        said = texts.get(i, [])
        # "landing" is in each health record of the landing (twice a second); "landed" is in its bridge's last,
        # sent as it closes, which the session may not deliver
        assert f"{name}: formation" in said and f"{name}: landing" in said, texts
        assert said.index(f"{name}: formation") < said.index(f"{name}: landing"), said
    fcswarm("collect", str(out))
    tr = Trajectory.load(out / "trajectory.npz")
    assert tr.t[-1] >= 5.9
    travelled = np.linalg.norm(tr.p[-1] - tr.p[0], axis=1)
    assert (travelled > 0.1).all(), travelled  # every vehicle flew toward its place in the formation
    links = json.loads((out / "links.json").read_text())["processes"]
    for b in bridges:
        assert any(k.endswith("/cmd") for k in links[b]["heard"]), links[b]


def test_the_compose_file_follows_the_compose_specification(tmp_path, fcswarm):
    """Checked by check-jsonschema against the compose specification's schema it ships; and one image,
    built once, every service under init, the router's port published on loopback."""
    variants = (("lockstep", []), ("wall", ["--clock", "wall", "--no-acl"]), ("wall", ["--bodies", "cfemu"]))
    for i, (clock, args) in enumerate(variants):
        out = tmp_path / f"{i}-{clock}"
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
        assert all(clock in svc["command"] for n, svc in fcswarm_services.items() if n != "cfemu")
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
