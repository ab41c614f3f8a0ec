"""``fcswarm launch``: the main job. Spawns the world, the planner and one process per agent, waits for them
through liveliness, shows progress, stops everything at the end or on Ctrl-C, and writes the same run
folder as ``fcswarm simulate`` plus per-process logs and link statistics.

The launcher takes no part in control: it holds a monitoring link to each process and subscribes only
to their liveliness tokens and the world's tick; it publishes nothing.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import resource
import secrets
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from fcswarm.config.scenario import Scenario, to_toml
from fcswarm.errors import FcswarmError
from fcswarm.graph.topology import Topology, analyse
from fcswarm.launcher import hwlaunch
from fcswarm.launcher.mesh import LAUNCHER, ROUTER, Plan, command, make_plan, write_plan
from fcswarm.launcher.netns import Namespaces, available
from fcswarm.protocol.keys import AGENT, MOCAP, PLANNER, WORLD, Keys, swarm_name, valid_swarm_name, worlds
from fcswarm.protocol.wire import (
    ESTOP_REASONS,
    KEY_ENV,
    Decoder,
    Run,
    load_key,
    new_key,
    run_key,
    swarm_tag,
    write_key,
)
from fcswarm.results import metrics
from fcswarm.results.files import write_text
from fcswarm.results.progress import Progress
from fcswarm.results.runfolder import new_folder, write_json, write_run
from fcswarm.results.trajectory import Trajectory
from fcswarm.runtime import bus, ports, tlog
from fcswarm.runtime.faults import Fault, load_faults
from fcswarm.runtime.node import read_records, serve
from fcswarm.security import operator
from fcswarm.security.credentials import load as load_credentials
from fcswarm.security.credentials import router_entries
from fcswarm.security.credentials import write_folder as write_credentials

START_TIMEOUT = 60.0
STOP_GRACE = 10.0


@dataclasses.dataclass(frozen=True)
class LaunchOptions:
    """How :func:`launch` runs a scenario; the defaults are a lockstep mesh-profile run of simulated bodies.

    ``clock``: ``lockstep`` (every process waits for the tick's inputs; deterministic) or ``wall`` (a tick
    every ``bodies.dt`` of real time; needed by ``faults`` and by the ``cfemu`` and ``hardware`` bodies).

    ``profile``: the Zenoh topology, ``mesh`` (no router; each process linked only along the graph) or
    ``router`` (every process a client of one router, started by the launcher). ``join``: the endpoint of a
    router already running (``fcswarm router``, zenohd) that the run uses instead of starting one; under
    its ACL the run takes the router's ``swarm`` name and ``secrets_dir`` (``fcswarm keys --scenario``).

    ``sign``: MAVLink 2 signing with a swarm key (default on; ``False`` is for loopback benchmarks). The
    key comes from ``key_file``, else the ``swarm.key`` of ``secrets_dir``, else $FCSWARM_SWARM_KEY,
    else a fresh one written to ``secrets/swarm.key`` (mode 600). Every frame is signed with the run's
    key (:func:`fcswarm.protocol.wire.run_key`), bound to the swarm name and a run id drawn here.

    ``faults``: a fault file (TOML, :mod:`fcswarm.runtime.faults`) to inject; needs the wall clock.

    ``netns``: each process in its own network namespace (mesh profile; :mod:`fcswarm.launcher.netns`), so
    that ``cut`` faults can cut real links.

    ``access``: every process logs in with its own credentials. In the router profile the router
    enforces the graph's ACL (:mod:`fcswarm.security.acl`), with credentials from ``secrets_dir``
    (``fcswarm keys --scenario``), else fresh ones in ``secrets/``; in the mesh profile each process's
    endpoint accepts only the processes of the plan that dial it, with fresh credentials per run.
    ``tls``: mutual TLS links (router profile, with access).

    ``bodies``: ``sim`` (the world process), ``cfemu`` or ``hardware`` (the Crazyflie bridge in the world's
    place, see :mod:`fcswarm.launcher.hwlaunch`; ``cfemu_port``: the emulator's first UDP port, default a
    free one).
    """

    clock: str = "lockstep"
    profile: str = "mesh"
    sign: bool = True
    key_file: str | None = None
    faults: str | None = None
    netns: bool = False
    access: bool = True
    secrets_dir: str | None = None
    tls: bool = False
    bodies: str = "sim"
    cfemu_port: int | None = None
    plots: bool = True
    """Draw the run's figures when it ends (``--no-plots``: data, metrics and logs only, seconds sooner)."""
    join: str | None = None
    swarm: str | None = None
    """The swarm's name, the prefix of every key (default: the scenario's name and a random suffix)."""


def launch(s: Scenario, out: str | None, options: LaunchOptions | None = None) -> tuple[int, Path]:
    """Run the scenario as separate processes, as ``options`` say (:class:`LaunchOptions`; default a
    lockstep mesh run); returns (exit code, run folder).

    Ctrl-C, SIGTERM and SIGHUP stop the run alike: every child is stopped, the run folder is written
    with ``"interrupted": true`` and the exit code is 130, whatever the signal (it says what became of
    the run, not which signal). A second signal while the children are stopped does not cut the stop
    short. SIGKILL cannot be handled: the children, tied to the launcher (:mod:`fcswarm.runtime.lifetime`),
    stop by themselves, and ``fcswarm collect`` writes the folder.

    The run's listening ports stay reserved host-wide (:mod:`fcswarm.runtime.ports`) until it returns.
    """
    with ports.held():
        return _launch(s, out, options or LaunchOptions())


def _launch(s: Scenario, out: str | None, o: LaunchOptions) -> tuple[int, Path]:
    """:func:`launch`, its ports reserved."""
    clock, profile, faults, netns, tls, bodies = o.clock, o.profile, o.faults, o.netns, o.tls, o.bodies
    s, emulator_port, fault_list, served, cuts = _prepare(s, o)
    injected: dict[str, dict[str, Any]] = {}
    folder = new_folder(out, f"{s.name}-launch")
    fault_path = None
    if faults:
        fault_path = folder / "faults.toml"
        shutil.copyfile(faults, fault_path)
    scenario_path = folder / "scenario.toml"
    write_text(scenario_path, to_toml(s))
    swarm = o.swarm or swarm_name(s.name, f"-{os.getpid()}-{secrets.token_hex(3)}")
    keys = Keys(swarm)
    plan = dataclasses.replace(make_plan(s, profile=profile, tls=tls, bodies=bodies), joined=o.join)
    spaces = Namespaces(plan.processes, LAUNCHER) if netns else None
    if spaces is not None:
        plan = dataclasses.replace(plan, hosts=spaces.hosts)
    run = Run.new()
    swarm_key, key_path = _swarm_key(folder, o)
    secret = None if swarm_key is None else run_key(swarm_key, swarm, run)
    creds_dir = _credentials(plan, folder, o.secrets_dir, tls) if o.access else None
    signer, operator_pub = _operator(folder, o.secrets_dir)
    (folder / "logs").mkdir()
    write_plan(folder, plan, swarm, clock, run if secret is not None else None)
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu_before = usage.ru_utime + usage.ru_stime
    children: dict[str, subprocess.Popen[bytes]] = {}
    alive: set[str] = set()
    last_tick = [-1]
    cond = threading.Condition()
    decoder = Decoder(secret, since=run.started)

    gone_at: dict[str, float] = {}
    back_at: dict[str, float] = {}

    def on_token(sample: zenoh.Sample) -> None:
        name, put = bus.token_change(sample)
        with cond:
            if put:
                alive.add(name)
                back_at[name] = time.monotonic()
            else:
                alive.discard(name)
                gone_at.setdefault(name, time.monotonic())  # the first departure (a fault clears it)
            cond.notify_all()

    stopped: list[Any] = []

    def on_estop(sample: zenoh.Sample) -> None:
        with cond:  # one decoder, two callback threads
            stop = decoder.decode(keys.estop, "estop", sample.payload.to_bytes())
        if stop is not None and stop.swarm == swarm_tag(keys.estop) and not stopped:
            stopped.append({"t": max(last_tick[0], 0) * s.bodies.dt, "reason": ESTOP_REASONS[stop.reason]})

    def on_tick(sample: zenoh.Sample) -> None:
        with cond:
            tick = decoder.decode(keys.tick, "tick", sample.payload.to_bytes())
        if tick is not None:
            last_tick[0] = tick.tick

    def spawn(name: str, again: bool = False, argv: list[str] | None = None) -> None:
        """Start process ``name`` (``argv``: this command line instead of the plan's); ``again`` (a
        restart): it appends to its log and records and takes the scenario the running swarm serves.
        The child is tied to this process (:func:`fcswarm.runtime.lifetime.child_options`): it stops when the
        launcher dies. Only ever called from the thread that runs the whole launch (the parent-death
        signal fires when the forking *thread* ends), which stops every child before it returns."""
        from fcswarm.runtime.lifetime import child_options

        tie = child_options()
        tie["env"].pop(KEY_ENV, None)  # a child signs with --key-file, for --run, or not at all
        scenario_arg = "swarm:" if again else str(scenario_path)
        with (folder / "logs" / f"{name}.log").open("ab" if again else "wb") as log:  # the child keeps it
            prefix = spaces.prefix(name) if spaces is not None else []
            children[name] = subprocess.Popen(
                argv
                or prefix
                + command(
                    plan,
                    name,
                    scenario_arg,
                    swarm,
                    folder,
                    clock,
                    key_path,
                    fault_path,
                    creds_dir,
                    bodies,
                    operator_key=operator_pub,
                    run=run,
                ),
                stdout=log,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                start_new_session=True,
                **tie,
            )

    login = load_credentials(creds_dir / f"{LAUNCHER}.json") if creds_dir else None
    if profile == "router":  # the launcher is a client too: its open() returns once the router is up
        conf = bus.config(
            [],
            [plan.endpoint(ROUTER)],
            mode="client",
            connect_timeout=START_TIMEOUT,
            entries=login.entries() if login else [],
        )
    else:
        conf = bus.config(
            [plan.endpoint(LAUNCHER)],
            [plan.endpoint(p) for p in plan.dials(LAUNCHER)],
            entries=login.entries(listens=True) if login else [],
        )
    bar = Progress(f"{s.name} ({len(plan.processes) - 1} processes)", s.run.duration)
    from fcswarm.runtime.lifetime import Terminated, interrupt_on_signals

    interrupted = False
    router_died: int | None = None
    restore_signals = interrupt_on_signals()  # SIGTERM, SIGHUP: as Ctrl-C, until every child is stopped
    try:
        if spaces is not None:
            spaces.open()
        if emulator_port is not None:
            spawn(hwlaunch.CFEMU, argv=hwlaunch.cfemu_command(scenario_path, emulator_port))
            emulated = list(range(emulator_port, emulator_port + len(s.agents)))
            mocap = s.hardware.mocap if s.hardware is not None else None
            if not hwlaunch.wait_ready(emulated, hwlaunch.READY_TIMEOUT) or (
                mocap is not None and not hwlaunch.wait_listening(mocap.port, hwlaunch.READY_TIMEOUT)
            ):
                raise FcswarmError(
                    f"cfemu did not answer within {hwlaunch.READY_TIMEOUT:g} s; see logs/cfemu.log"
                )
        if profile == "router" and o.join is None:
            spawn(ROUTER)
        session = bus.open_session(conf)
    except BaseException:
        _teardown(children, spaces, restore_signals)
        raise
    with session:
        try:
            session.liveliness().declare_subscriber(keys.alive_all, on_token, history=True)
            session.declare_subscriber(keys.tick, on_tick)
            session.declare_subscriber(keys.estop, on_estop)
            signed_for = str(run) if secret is not None else ""  # a late joiner checks it for its --run
            serve(session, keys, operator.served(signer, swarm, s.name, to_toml(s), signed_for))
            others = {LAUNCHER, ROUTER} if o.join else {LAUNCHER}  # a joined router: started by its owner
            for name in plan.processes:
                if name not in (*others, *children):
                    spawn(name)
            expected = set(plan.processes) - others
            deadline = time.monotonic() + START_TIMEOUT
            with cond:
                # a child that has ended well was up (a short lockstep run may end before its token is seen)
                while not expected <= alive | {n for n, c in children.items() if c.poll() == 0}:
                    failed = [n for n, c in children.items() if c.poll() not in (None, 0)]
                    if failed:
                        log_path = folder / "logs" / f"{failed[0]}.log"
                        why = _error_line(log_path) or f" ({_exit_reason(children[failed[0]].returncode)})"
                        raise FcswarmError(f"{failed[0]} exited during start-up{why}; see {log_path}")
                    if time.monotonic() > deadline:
                        missing = ", ".join(sorted(expected - alive))
                        raise FcswarmError(f"no sign of {missing} within {START_TIMEOUT:g} s")
                    cond.wait(0.1)
            pending = [f for f in fault_list if f.kind in ("kill", "freeze")]
            cut_events: list[dict[str, Any]] = []
            router = children.get(ROUTER)
            while all(children[w].poll() is None for w in served):
                if router is not None and router.poll() is not None:
                    router_died = router.returncode  # every process has lost the bus: say so, and stop
                    break
                now = max(last_tick[0], 0) * s.bodies.dt
                bar(now, f"{len(alive & expected)}/{len(expected)} processes alive")
                pending = _inject(pending, now, children, injected, gone_at, spawn)
                if spaces is not None:
                    cuts = _cut_links(cuts, now, spaces, cut_events)
                if any(c.poll() not in (None, 0) for n, c in children.items() if n not in injected):
                    break
                time.sleep(0.02)
            sources = (ROUTER, hwlaunch.CFEMU, MOCAP)  # they serve until stopped
            _wait_all({n: c for n, c in children.items() if n not in sources}, STOP_GRACE)
        except KeyboardInterrupt as exc:  # Ctrl-C, or SIGTERM / SIGHUP (Terminated): the same stop
            interrupted = True
            if isinstance(exc, Terminated):
                with contextlib.suppress(OSError):  # after SIGHUP the terminal may be gone
                    print(f"fcswarm: {exc}: stopping the run", file=sys.stderr, flush=True)
        finally:
            with contextlib.suppress(OSError):
                bar.close()
            _teardown(children, spaces, restore_signals)
    codes = {n: c.returncode for n, c in children.items() if n not in (ROUTER, hwlaunch.CFEMU)}
    if router_died is not None:
        codes[ROUTER] = router_died
        with contextlib.suppress(OSError):
            print(
                f"fcswarm: the router {_exit_reason(router_died)} during the run, so every process lost "
                f"the bus; see {folder / 'logs' / f'{ROUTER}.log'}",
                file=sys.stderr,
                flush=True,
            )
    if fault_list:
        write_json(
            folder / "faults.json",
            [_fault_record(event, gone_at, back_at) for event in injected.values()]
            + [{k: v for k, v in e.items() if k != "fault"} for e in cut_events],
        )
    cpu = resource.getrusage(resource.RUSAGE_CHILDREN)
    extra = {
        "bodies": bodies,
        "profile": profile,
        "clock": clock,
        "signed": secret is not None,
        "access_control": creds_dir is not None,
        "tls": tls,
        "cpu_seconds_children": cpu.ru_utime + cpu.ru_stime - cpu_before,
        "estop": stopped[0] if stopped else None,
    }
    killed = {n for n, e in injected.items() if e["kind"] == "kill" and "restarted_t" not in e}
    code = collect(
        s,
        folder,
        plan.processes,
        swarm,
        codes,
        interrupted,
        extra,
        ignore=killed,
        served=served,
        plots=o.plots,
    )
    return code, folder


def _prepare(
    s: Scenario, o: LaunchOptions
) -> tuple[Scenario, int | None, tuple[Fault, ...], dict[str, tuple[str, ...]], list[Fault]]:
    """Check the scenario and ``o`` before anything is written, and prepare the run's scenario: returns
    it (delayed acceleration feedback; the bodies of ``o.bodies``), the emulator's first UDP port (or
    None), the faults to inject, the body servers (as ``make_plan`` names them) and the ``cut`` faults."""
    analyse(s)
    if o.tls and not (o.profile == "router" and o.access):  # a mesh authenticates with passwords
        raise FcswarmError("--tls needs the router profile with access control")
    if o.swarm is not None and not valid_swarm_name(o.swarm):
        raise FcswarmError(f"--swarm {o.swarm!r}: use 1-64 letters, digits, '-' or '_'")
    if o.join is not None:
        _check_join(o)
    s = s.with_controller(acceleration_feedback="delayed")  # what separate processes can do (Remark 2)
    s, emulator_port = hwlaunch.prepare(s, o.bodies, o.clock, o.cfemu_port)
    check_distributable(s)  # the run's scenario: on vehicles, with the avoidance filter on
    fault_list = load_faults(o.faults, s) if o.faults else ()
    served = worlds(s, o.bodies)  # the body servers, as make_plan names them
    if any(f.process == WORLD for f in fault_list) and WORLD not in served:
        raise FcswarmError(
            f"--faults: process 'world': this run's bodies are served by {', '.join(served)}, "
            "one bridge per Crazyradio; a fault cannot name one of them"
        )
    if fault_list and o.clock != "wall":
        raise FcswarmError("--faults needs --clock wall: in lockstep a lost sample would stop the tick")
    cuts = [f for f in fault_list if f.kind == "cut"]
    if cuts and not o.netns:
        raise FcswarmError("--faults: a 'cut' fault cuts a real link and needs --netns")
    if o.netns and o.profile != "mesh":
        raise FcswarmError("--netns needs the mesh profile (each process its own namespace and address)")
    if o.netns and (why := available()) is not None:
        raise FcswarmError(f"--netns: {why}")
    return s, emulator_port, fault_list, served, cuts


def _check_join(o: LaunchOptions) -> None:
    """A run that joins a running router: the router profile, an endpoint of the run's link protocol, and
    under access control the swarm name and credentials the router was started with."""
    assert o.join is not None
    if o.profile != "router":
        raise FcswarmError("--join needs the router profile (--profile router)")
    if not bus.ENDPOINT.fullmatch(o.join):
        raise FcswarmError(f"--join {o.join!r}: expected PROTOCOL/ADDRESS, e.g. tcp/127.0.0.1:7447")
    if o.tls != o.join.startswith("tls/"):
        raise FcswarmError(f"--join {o.join!r}: --tls links need a tls/ endpoint, and a tls/ endpoint --tls")
    if o.access and not (o.secrets_dir and o.swarm):
        raise FcswarmError(
            "--join with access control: give --swarm and --secrets DIR as the router has them "
            "('fcswarm router --scenario --swarm --secrets'), or --no-acl for an open router"
        )


def _swarm_key(folder: Path, o: LaunchOptions) -> tuple[bytes | None, Path | None]:
    """The run's swarm key and where the processes read it (``secrets/swarm.key``), if it signs
    (:class:`LaunchOptions` ``sign``); else (None, None)."""
    key_file = o.key_file
    if o.secrets_dir and not key_file and (Path(o.secrets_dir) / "swarm.key").is_file():
        key_file = str(Path(o.secrets_dir) / "swarm.key")  # a deployment folder's key (fcswarm keys)
    if not o.sign:
        return None, None
    secret = load_key(key_file) or new_key()
    (folder / "secrets").mkdir(mode=0o700)
    key_path = folder / "secrets" / "swarm.key"
    write_key(key_path, secret)
    return secret, key_path


def collect(
    s: Scenario,
    folder: Path,
    processes: tuple[str, ...],
    swarm: str,
    codes: dict[str, int | None],
    interrupted: bool = False,
    extra: dict[str, Any] | None = None,
    ignore: set[str] | None = None,
    served: dict[str, tuple[str, ...]] | None = None,
    plots: bool = True,
) -> int:
    """Turn the processes' records into the run folder's trajectory, metrics, plots and links.json;
    the exit code: 0, 1 if a process or the mission failed, 130 if interrupted. ``served``: the body
    servers and their agents (:func:`fcswarm.protocol.keys.worlds`; default the one world)."""
    served = served or worlds(s)
    tr, links = assemble(s, folder, processes, interrupted, served)
    write_json(folder / "links.json", {**links, "exit_codes": codes, "swarm": swarm})
    tlog.merge(sorted((folder / "records").glob("*.tlog")), folder / "run.tlog")  # every frame sent
    last = round(s.run.duration / s.bodies.dt)
    if len(tr.t) == 0:  # name the first records file that gave no usable tick (missing, empty or junk)
        need = {
            **{w: {f: len(names) for f in ("p", "v", "u")} for w, names in served.items()},
            PLANNER: {"p_v": 0, "v_v": 0, "scale": 0},
            **{AGENT.format(a.name): {"xi": 0, "zeta": 0} for a in s.agents},
        }
        for p, fields in need.items():
            path = folder / "records" / f"{p}.msgpack"
            if not _by_tick(read_records(path), 1, fields, last):
                raise FcswarmError(
                    f"{path}: no tick was recorded (the records are missing, empty or corrupt), so there is "
                    "nothing to measure"
                )

    def numbers(values: object) -> list[float]:
        """The numbers of a recorded list (anything else in it, or a non-list, skipped)."""
        if not isinstance(values, list):
            return []
        return [float(x) for x in values if isinstance(x, int | float) and not isinstance(x, bool)]

    def ticked(r: dict[str, Any]) -> bool:
        """Whether ``r`` is a world's tick record with its wall-clock time."""
        k = r.get("k")
        return (
            isinstance(k, int)
            and not isinstance(k, bool)
            and 0 <= k <= last
            and bool(numbers([r.get("wall")]))
        )

    m = metrics.compute(s, tr)
    world = {w: [r for r in read_records(folder / "records" / f"{w}.msgpack") if ticked(r)] for w in served}
    spans = [rs[-1]["wall"] - rs[0]["wall"] for rs in world.values() if len(rs) > 1]
    wall = max(spans) if spans else None
    latency = [1e3 * x for rs in world.values() for r in rs for x in numbers(r.get("latency", []))]
    ages = [
        1e3 * s.bodies.dt * age
        for a in s.agents
        for r in read_records(folder / "records" / f"{AGENT.format(a.name)}.msgpack")
        for age in numbers(r.get("age", []))
    ]
    counts = [links["processes"].get(w, {}).get("missed_ticks") for w in served]
    missed = None if None in counts else sum(counts)
    ticks_served = max((len(rs) for rs in world.values()), default=0)
    received = sum(int(p.get("bytes_received", 0)) for p in links["processes"].values())
    m["distributed"] = {
        **(extra or {}),
        "processes": len(codes),
        "exit_codes": codes,
        "wall_seconds": wall,
        "real_time_factor": (tr.t[-1] / wall) if wall else None,
        "bytes_per_agent_per_tick": received / (len(s.agents) * max(1, len(tr.t))),
        "neighbour_state_age_ms": _percentiles(ages),
        "sense_to_act_latency_ms": _percentiles(latency),
        "missed_tick_fraction": None if missed is None else missed / (len(s.agents) * max(1, ticks_served)),
    }
    write_run(folder, s, tr, m, with_plots=plots)
    if interrupted:
        return 130
    # None: not known here; ``ignore``: processes a fault killed on purpose
    child_failed = any(code not in (0, None) for n, code in codes.items() if n not in (ignore or set()))
    if s.goal is not None:
        mission_failed = not m["goal_reached"] or m["collisions"] > 0
    else:
        mission_failed = m["reached_T"] and not m["followers_inside_hull_T"]
    stop = (extra or {}).get("estop")
    if stop:
        print(f"emergency stop ({stop['reason']}) at t = {stop['t']:.2f} s", file=sys.stderr)
    return 1 if child_failed or mission_failed or stop else 0


def _operator(folder: Path, secrets_dir: str | None) -> tuple[Any, Path]:
    """The operator's scenario signer of this run (:mod:`fcswarm.security.operator`): a deployment folder's
    ``operator.key`` if it has one, else a fresh key that never leaves this process; its public key is
    written to the run's ``secrets/operator.pub``, which every process gets."""
    own = Path(secrets_dir) / operator.PRIVATE if secrets_dir else None
    signer = operator.load_signer(own) if own is not None and own.is_file() else operator.new_signer()
    (folder / "secrets").mkdir(mode=0o700, exist_ok=True)
    return signer, operator.write_signer(folder / "secrets", signer, private=False)


def _credentials(plan: Plan, folder: Path, secrets_dir: str | None, tls: bool) -> Path:
    """The credentials folder of a run: in the router profile ``secrets_dir`` if given (the file of each
    of the plan's processes checked now), else fresh credentials in the run's ``secrets/``; in the mesh
    profile always fresh ones, each process's endpoint accepting only the plan's processes that dial it
    (a deployment folder's logins are the router's)."""
    names = [p for p in plan.processes if p != ROUTER]
    if plan.profile == "mesh":
        write_credentials(folder / "secrets", names, dialers=plan.dialers())
        return folder / "secrets"
    if secrets_dir is None:
        write_credentials(folder / "secrets", names, tls=tls)
        return folder / "secrets"
    creds = Path(secrets_dir)
    for name in names:
        if load_credentials(creds / f"{name}.json").cert is None and tls:
            raise FcswarmError(f"{creds / f'{name}.json'}: no TLS certificate (see 'fcswarm keys --tls')")
    router_entries(creds, tls)  # the router's files are there and readable
    return creds.resolve()


def check_distributable(s: Scenario) -> None:
    """What a scenario needs to run as processes: at most ``MAX_LAUNCH_AGENTS`` agents (one process each,
    on this machine) whose ids are MAVLink system ids, and ticks of whole milliseconds (times travel in ms
    on the wire). Cheap checks only."""
    from fcswarm.config.scenario import MAX_LAUNCH_AGENTS
    from fcswarm.graph.proximity import needs_finite_speed
    from fcswarm.protocol.keys import PLANNER_SYSID

    if len(s.agents) > MAX_LAUNCH_AGENTS:
        raise FcswarmError(
            f"agents: a distributed run starts one process per agent, at most {MAX_LAUNCH_AGENTS}; "
            f"this scenario has {len(s.agents)}"
        )
    bad = next((a for a in s.agents if not 1 <= a.id < PLANNER_SYSID), None)
    if bad is not None:
        raise FcswarmError(
            f"agents ({bad.name}): id {bad.id} cannot be a MAVLink system id (1..{PLANNER_SYSID - 1}), "
            "which a distributed run needs"
        )
    why = needs_finite_speed(s)
    if why is not None:
        raise FcswarmError(why)
    ms = s.bodies.dt * 1000
    if ms < 1 or abs(ms - round(ms)) > 1e-9:
        raise FcswarmError(
            f"bodies.dt: a distributed run needs a whole number of milliseconds, got {s.bodies.dt} s"
        )


def _inject(
    pending: list[Any],
    now: float,
    children: dict[str, subprocess.Popen[bytes]],
    injected: dict[str, dict[str, Any]],
    gone_at: dict[str, float],
    spawn: Any,
) -> list[Any]:
    """Kill or freeze the processes whose fault is due at mission time ``now``; thaw frozen ones whose
    freeze (wall-clock length end - start) is over; start killed ones again whose restart is due. Returns
    the faults still pending."""
    left = []
    for f in pending:
        name = f.process if f.process in (PLANNER, WORLD) else AGENT.format(f.process)
        child = children.get(name)
        event = injected.get(name)
        if event is None:  # not applied yet
            if child is None or child.poll() is not None:
                continue  # nothing left to fault
            if now < f.start:
                left.append(f)
                continue
            # Forget an earlier departure and take the time *before* the signal: the liveliness
            # callback (another thread) may record this departure as soon as the signal is sent.
            gone_at.pop(name, None)
            injected[name] = {
                "kind": f.kind,
                "process": name,
                "t": now,
                "wall": time.monotonic(),
                "end": f.end if f.end != math.inf else None,  # mission time, as in the faults file
            }
            child.send_signal(signal.SIGKILL if f.kind == "kill" else signal.SIGSTOP)
            if f.kind == "freeze" or f.restart != math.inf:
                left.append(f)  # to thaw, or to start again
        elif f.kind == "freeze" and time.monotonic() - event["wall"] >= f.end - f.start:
            if child is not None and child.poll() is None:
                child.send_signal(signal.SIGCONT)
            event["resumed_after"] = time.monotonic() - event["wall"]
        elif f.kind == "kill" and now >= f.restart:
            if child is not None:
                child.wait()
            event["restarted_t"] = now
            event["restarted_wall"] = time.monotonic()
            spawn(name, again=True)
        else:
            left.append(f)
    return left


def _cut_links(pending: list[Any], now: float, spaces: Namespaces, events: list[dict[str, Any]]) -> list[Any]:
    """Cut the real links whose ``cut`` fault is due at mission time ``now``; restore those whose fault
    ended. Returns the faults still pending."""
    left = []
    for f in pending:
        a, b = AGENT.format(f.src), AGENT.format(f.dst)
        event = next((e for e in events if e["fault"] is f), None)
        if event is None and now >= f.start:
            spaces.cut(a, b)
            events.append({"fault": f, "kind": "cut", "between": [a, b], "t": now})
            left.append(f)
        elif event is not None and now >= f.end:
            spaces.restore(a, b)
            event["restored_t"] = now
        else:
            left.append(f)
    return left


def _fault_record(
    event: dict[str, Any], gone_at: dict[str, float], back_at: dict[str, float]
) -> dict[str, Any]:
    """An injected fault with how long the swarm took to see the process go (liveliness) and, after a
    restart, to see it back. A departure counts as the fault's detection only while the fault lasts: a
    freeze shorter than the lease is never seen, and the process's normal end after it is no detection."""
    seen = gone_at.get(event["process"])
    until = math.inf
    if event["kind"] == "freeze" and "resumed_after" in event:  # the lease may expire just after a thaw
        until = event["wall"] + event["resumed_after"] + bus.LEASE_MS / 1000.0
    if "restarted_wall" in event:
        until = min(until, event["restarted_wall"])
    detected = None if seen is None or not event["wall"] <= seen <= until else seen - event["wall"]
    record = {**event, "detected_after": detected}
    restarted = event.get("restarted_wall")
    if restarted is not None:
        back = back_at.get(event["process"])
        record["rejoined_after"] = None if back is None or back < restarted else back - restarted
    return {k: v for k, v in record.items() if k not in ("wall", "restarted_wall")}


def _exit_reason(code: int) -> str:
    """How a child ended, from its return code: "exited with code 3", "was killed by SIGKILL"."""
    if code >= 0:
        return f"exited with code {code}"
    try:
        return f"was killed by {signal.Signals(-code).name}"
    except ValueError:
        return f"was killed by signal {-code}"


def _error_line(log_path: Path) -> str:
    """``: <message>`` of the last one-line error a child printed, or nothing."""
    try:
        lines = log_path.read_text(encoding="utf-8", errors="replace").splitlines()
    except OSError:
        return ""
    errors = [line.removeprefix("fcswarm: error: ") for line in lines if line.startswith("fcswarm: error: ")]
    return f": {errors[-1]}" if errors else ""


def _percentiles(values: list[float]) -> dict[str, float] | None:
    if not values:
        return None
    p50, p99 = np.percentile(values, [50, 99])
    return {"p50": float(p50), "p99": float(p99), "max": float(np.max(values)), "n": len(values)}


def _by_tick(
    entries: list[dict[str, Any]],
    ticks: int,
    need: dict[str, int] | None = None,
    last_tick: int | None = None,
) -> list[dict[str, Any]]:
    """Records indexed by tick 0..ticks-1 (on the wall clock a process may skip ticks, and answers its
    first only once every input has arrived): a missing tick takes the last record before it, leading
    ones the first record. Empty if there is no usable record at all.

    Usable: a whole tick number ``k`` >= 0 (at most ``last_tick``) and, for each field of ``need``, a
    3-vector of numbers (``need[field]`` 0) or a list of that many 3-vectors. Anything else (a summary,
    an event, junk from a torn or corrupted file) is skipped."""

    def vector(x: object) -> bool:
        return (
            isinstance(x, list)
            and len(x) == 3
            and all(isinstance(c, int | float) and not isinstance(c, bool) for c in x)
        )

    def fits(x: object, rows: int) -> bool:
        if rows == 0:
            return vector(x)
        return isinstance(x, list) and len(x) == rows and all(vector(r) for r in x)

    by_k: dict[int, dict[str, Any]] = {}
    for e in entries:
        k = e.get("k")
        if not isinstance(k, int) or isinstance(k, bool) or k < 0:
            continue
        if last_tick is not None and k > last_tick:
            continue
        if all(fits(e.get(field), rows) for field, rows in (need or {}).items()):
            by_k[k] = e
    if not by_k:
        return []
    out: list[dict[str, Any]] = []
    last = by_k[min(by_k)]
    for k in range(ticks):  # a process killed early keeps its last record
        last = by_k.get(k, last)
        out.append(last)
    return out


def _wait_all(children: dict[str, subprocess.Popen[bytes]], grace: float) -> None:
    deadline = time.monotonic() + grace
    for c in children.values():
        with contextlib.suppress(subprocess.TimeoutExpired):
            c.wait(max(0.1, deadline - time.monotonic()))


def _teardown(children: dict[str, subprocess.Popen[bytes]], spaces: Namespaces | None, restore: Any) -> None:
    """Stop every child, remove the run's network namespaces, then give the signals back (``restore``,
    from :func:`fcswarm.runtime.lifetime.interrupt_on_signals`) whatever happened on the way."""
    try:
        _stop_all(children)
        if spaces is not None:
            spaces.close()
    finally:
        restore()


def _stop_all(children: dict[str, subprocess.Popen[bytes]]) -> None:
    """SIGTERM whatever still runs, then SIGKILL what does not stop within the grace period, or at once
    if the wait is interrupted (a second Ctrl-C: the interruption goes on once every child is gone).
    The swarm's processes go first and the sources they lean on (the emulated Crazyflies, the poses
    of motion capture, the router) only once those have stopped: landing vehicles still need them."""
    deadline = time.monotonic() + STOP_GRACE
    try:
        for sources in (False, True):
            wave = [c for n, c in children.items() if (n in (hwlaunch.CFEMU, MOCAP, ROUTER)) == sources]
            for c in wave:
                if c.poll() is None:
                    c.send_signal(signal.SIGTERM)
            for c in wave:
                with contextlib.suppress(subprocess.TimeoutExpired):
                    c.wait(max(0.1, deadline - time.monotonic()))
    finally:
        for c in children.values():
            if c.poll() is None:
                c.kill()
                c.wait()


def assemble(
    s: Scenario,
    folder: Path,
    processes: tuple[str, ...],
    interrupted: bool,
    served: dict[str, tuple[str, ...]] | None = None,
) -> tuple[Trajectory, dict[str, Any]]:
    """Build the run's trajectory from the processes' records, and their receive audits. Each body
    server (``served``, default the one world) records p, v, u of its own agents per tick; they are
    joined by tick."""
    records = {
        p: read_records(folder / "records" / f"{p}.msgpack") for p in processes if p not in (LAUNCHER, ROUTER)
    }
    served = served or worlds(s)
    last = round(s.run.duration / s.bodies.dt)  # the last tick a process records
    # a body server that ended early keeps its last record (as any process does, _by_tick); a record
    # without the fields used here (junk, a torn file) is skipped
    full = {
        w: _by_tick(records.get(w, []), last + 1, {f: len(names) for f in ("p", "v", "u")}, last)
        for w, names in served.items()
    }
    ticks = max((int(rs[-1]["k"]) + 1 for rs in full.values() if rs), default=0)
    bodies = {w: rs[:ticks] for w, rs in full.items()}
    n = len(s.agents)
    column = {name: (w, j) for w, names in served.items() for j, name in enumerate(names)}

    def body(field: str) -> np.ndarray:
        """(ticks, N, 3) of one recorded field, each agent's column from the server of its body."""
        out = np.zeros((ticks, n, 3))
        for i, a in enumerate(s.agents):
            w, j = column[a.name]
            out[:, i] = np.array([r[field][j] for r in bodies[w][:ticks]]).reshape(ticks, 3)
        return out

    planner = _by_tick(records.get(PLANNER, []), ticks, {"p_v": 0, "v_v": 0, "scale": 0})
    agents = {
        a.name: _by_tick(records.get(AGENT.format(a.name), []), ticks, {"xi": 0, "zeta": 0}) for a in s.agents
    }
    ticks = min([ticks, len(planner), *(len(v) for v in agents.values())])
    xi = np.zeros((ticks, n, 3))
    zeta = np.zeros((ticks, n, 3))
    for i, a in enumerate(s.agents):
        for k in range(ticks):
            xi[k, i] = agents[a.name][k]["xi"]
            zeta[k, i] = agents[a.name][k]["zeta"]
    p_v = np.array([r["p_v"] for r in planner[:ticks]]).reshape(ticks, 3)
    v_v = np.array([r["v_v"] for r in planner[:ticks]]).reshape(ticks, 3)
    scale = np.array([r["scale"] for r in planner[:ticks]]).reshape(ticks, 3)
    if not s.positioning.exact and ticks:  # the agents' own errors are of their estimates: record the truth
        xi, zeta = _true_errors(s, body("p")[:ticks], body("v")[:ticks], p_v, v_v, scale)

    def plain(value: object) -> bool:
        """Whether ``value`` is JSON data (str keys; no bytes or msgpack extension types); no recursion."""
        stack = [value]
        while stack:
            v = stack.pop()
            if isinstance(v, dict):
                if not all(isinstance(key, str) for key in v):
                    return False
                stack.extend(v.values())
            elif isinstance(v, list):
                stack.extend(v)
            elif not (v is None or isinstance(v, bool | int | float | str)):
                return False
        return True

    def audit(r: dict[str, Any]) -> bool:
        """Whether ``r`` is a usable receive audit (what links.json and the metrics read of it)."""
        counts = [r.get(f, 0) for f in ("missed_ticks", "bytes_received")]
        whole = all(isinstance(c, int) and not isinstance(c, bool) for c in counts)
        return r.get("summary") is True and whole and isinstance(r.get("events", []), list) and plain(r)

    summaries: dict[str, dict[str, Any]] = {
        p: next((r for r in reversed(rs) if audit(r)), {}) for p, rs in records.items()
    }
    events = [
        e
        for e in summaries.get(PLANNER, {}).get("events", [])
        if isinstance(e, dict)
        and isinstance(e.get("t"), int | float)
        and not isinstance(e.get("t"), bool)
        and isinstance(e.get("mode"), str)
    ]
    tr = Trajectory(
        names=tuple(a.name for a in s.agents),
        is_leader=tuple(a.role == "leader" for a in s.agents),
        t=np.arange(ticks) * s.bodies.dt,
        p=body("p"),
        v=body("v"),
        u=body("u"),
        xi=xi,
        zeta=zeta,
        p_v=p_v,
        v_v=v_v,
        scale=scale,
        events=events,
        interrupted=interrupted or ticks < round(s.run.duration / s.bodies.dt) + 1,
    )
    links = {
        p: {k: v for k, v in summary.items() if k not in ("summary", "events")}
        for p, summary in summaries.items()
    }
    return tr, {"processes": links}


def _true_errors(
    s: Scenario, p: np.ndarray, v: np.ndarray, p_v: np.ndarray, v_v: np.ndarray, scale: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """ξ, ζ (K, N, 3) of eqs. (3)-(6) over the whole graph from the true states the world recorded, as
    the reference runner records them when the agents fly on estimates (simworld/reference.py): what the
    formation really is, not what its agents believe. ṡ is the planner's step between recorded ticks."""
    topo = Topology.from_scenario(s)
    h = np.zeros((len(s.agents) + 1, 3))
    for i, a in enumerate(s.agents):
        if a.offset is not None:
            h[i] = a.offset
    rate = np.vstack([np.zeros((1, 3)), np.diff(scale, axis=0) / s.bodies.dt])
    xi, zeta = np.empty_like(p), np.empty_like(p)
    for k in range(len(p)):
        xi[k], zeta[k] = topo.errors(
            np.vstack([p[k], p_v[k]]),
            np.vstack([v[k], v_v[k]]),
            h * scale[k],
            h * rate[k] if np.any(rate[k]) else None,
        )
    return xi, zeta
