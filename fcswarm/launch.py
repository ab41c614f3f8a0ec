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

from fcswarm import bus, hwlaunch, metrics
from fcswarm.credentials import load as load_credentials
from fcswarm.credentials import router_entries
from fcswarm.credentials import write_folder as write_credentials
from fcswarm.errors import FcswarmError
from fcswarm.faults import load_faults
from fcswarm.keys import AGENT, PLANNER, WORLD, Keys, swarm_name
from fcswarm.mesh import LAUNCHER, ROUTER, command, make_plan, worlds, write_plan
from fcswarm.netns import Namespaces, available
from fcswarm.node import read_records
from fcswarm.progress import Progress
from fcswarm.runfolder import new_folder, write_json, write_run
from fcswarm.scenario import Scenario, to_toml
from fcswarm.topology import analyse
from fcswarm.trajectory import Trajectory
from fcswarm.wire import ESTOP_REASONS, Decoder, load_key, new_key, swarm_tag, write_key

START_TIMEOUT = 60.0
STOP_GRACE = 10.0


def launch(
    s: Scenario,
    out: str | None,
    clock: str = "lockstep",
    profile: str = "mesh",
    sign: bool | None = None,
    key_file: str | None = None,
    faults: str | None = None,
    netns: bool = False,
    access: bool = True,
    secrets_dir: str | None = None,
    tls: bool = False,
    bodies: str = "sim",
    cfemu_port: int | None = None,
) -> tuple[int, Path]:
    """Run the scenario as separate processes; returns (exit code, run folder).

    ``netns``: each process in its own network namespace (mesh profile; :mod:`fcswarm.netns`), so that
    ``cut`` faults can cut real links.

    ``sign``: MAVLink 2 signing with a swarm key (default: on for the router profile). The key comes from
    ``key_file``, else $FCSWARM_SWARM_KEY, else a fresh one written to ``secrets/swarm.key`` (mode 600).
    ``access`` (router profile): every process logs in with its own credentials and the router enforces
    the graph's ACL (:mod:`fcswarm.acl`); credentials come from ``secrets_dir`` (``fcswarm keys
    --scenario``), else fresh ones are written to ``secrets/``. ``tls``: mutual TLS links (with access).
    ``bodies``: ``sim`` (the world process), ``cfemu`` or ``hardware`` (the Crazyflie bridge in the world's
    place, see :mod:`fcswarm.hwlaunch`; ``cfemu_port``: the emulator's first UDP port).
    """
    analyse(s)
    check_distributable(s)
    if tls and not (profile == "router" and access):
        raise FcswarmError("--tls needs the router profile with access control")
    s = s.with_controller(acceleration_feedback="delayed")  # what separate processes can do (Remark 2)
    s, emulator_port = hwlaunch.prepare(s, bodies, clock, cfemu_port)
    fault_list = load_faults(faults, s) if faults else ()
    served = worlds(s, bodies)  # the body servers, as make_plan names them
    if any(f.process == WORLD for f in fault_list) and WORLD not in served:
        raise FcswarmError(
            f"--faults: process 'world': this run's bodies are served by {', '.join(served)}, "
            "one bridge per Crazyradio; a fault cannot name one of them"
        )
    injected: dict[str, dict[str, Any]] = {}
    if fault_list and clock != "wall":
        raise FcswarmError("--faults needs --clock wall: in lockstep a lost sample would stop the tick")
    cuts = [f for f in fault_list if f.kind == "cut"]
    if cuts and not netns:
        raise FcswarmError("--faults: a 'cut' fault cuts a real link and needs --netns")
    if netns and profile != "mesh":
        raise FcswarmError("--netns needs the mesh profile (each process its own namespace and address)")
    if netns and (why := available()) is not None:
        raise FcswarmError(f"--netns: {why}")
    folder = new_folder(out, f"{s.name}-launch")
    fault_path = None
    if faults:
        fault_path = folder / "faults.toml"
        shutil.copyfile(faults, fault_path)
    scenario_path = folder / "scenario.toml"
    scenario_path.write_text(to_toml(s), encoding="utf-8")
    swarm = swarm_name(s.name, f"-{os.getpid()}-{secrets.token_hex(3)}")
    keys = Keys(swarm)
    plan = make_plan(s, profile=profile, tls=tls, bodies=bodies)
    spaces = Namespaces(plan.processes, LAUNCHER) if netns else None
    if spaces is not None:
        plan = dataclasses.replace(plan, hosts=spaces.hosts)
    secret, key_path = None, None
    if secrets_dir and not key_file and (Path(secrets_dir) / "swarm.key").is_file():
        key_file = str(Path(secrets_dir) / "swarm.key")  # a deployment folder's key (fcswarm keys)
    if sign if sign is not None else profile == "router":
        secret = load_key(key_file) or new_key()
        (folder / "secrets").mkdir(mode=0o700)
        key_path = folder / "secrets" / "swarm.key"
        write_key(key_path, secret)
    router = profile == "router" and access
    creds_dir = _credentials(plan.processes, folder, secrets_dir, tls) if router else None
    (folder / "logs").mkdir()
    write_plan(folder, plan, swarm, clock)
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu_before = usage.ru_utime + usage.ru_stime
    children: dict[str, subprocess.Popen[bytes]] = {}
    alive: set[str] = set()
    last_tick = [-1]
    cond = threading.Condition()
    decoder = Decoder(secret)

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
        restart): it appends to its log and records and takes the scenario the running swarm serves."""
        scenario_arg = "swarm:" if again else str(scenario_path)
        with (folder / "logs" / f"{name}.log").open("ab" if again else "wb") as log:  # the child keeps it
            prefix = spaces.prefix(name) if spaces is not None else []
            children[name] = subprocess.Popen(
                argv
                or prefix
                + command(
                    plan, name, scenario_arg, swarm, folder, clock, key_path, fault_path, creds_dir, bodies
                ),
                stdout=log,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                start_new_session=True,
            )

    if profile == "router":  # the launcher is a client too: its open() returns once the router is up
        login = load_credentials(creds_dir / f"{LAUNCHER}.json").entries() if creds_dir else []
        conf = bus.config(
            [], [plan.endpoint(ROUTER)], mode="client", connect_timeout=START_TIMEOUT, entries=login
        )
    else:
        conf = bus.config([plan.endpoint(LAUNCHER)], [plan.endpoint(p) for p in plan.dials(LAUNCHER)])
    bar = Progress(f"{s.name} ({len(plan.processes) - 1} processes)", s.run.duration)
    interrupted = False
    try:
        if spaces is not None:
            spaces.open()
        if emulator_port is not None:
            spawn(hwlaunch.CFEMU, argv=hwlaunch.cfemu_command(scenario_path, emulator_port))
            ports = list(range(emulator_port, emulator_port + len(s.agents)))
            if not hwlaunch.wait_ready(ports, hwlaunch.READY_TIMEOUT):
                raise FcswarmError(
                    f"cfemu did not answer within {hwlaunch.READY_TIMEOUT:g} s; see logs/cfemu.log"
                )
        if profile == "router":
            spawn(ROUTER)
        session = bus.open_session(conf)
    except BaseException:
        _stop_all(children)
        if spaces is not None:
            spaces.close()
        raise
    with session:
        try:
            session.liveliness().declare_subscriber(keys.alive_all, on_token, history=True)
            session.declare_subscriber(keys.tick, on_tick)
            session.declare_subscriber(keys.estop, on_estop)
            for name in plan.processes:
                if name not in (LAUNCHER, *children):
                    spawn(name)
            expected = {p for p in plan.processes if p != LAUNCHER}
            deadline = time.monotonic() + START_TIMEOUT
            with cond:
                while not expected <= alive:
                    failed = [n for n, c in children.items() if c.poll() is not None]
                    if failed:
                        log_path = folder / "logs" / f"{failed[0]}.log"
                        why = _error_line(log_path)
                        raise FcswarmError(f"{failed[0]} exited during start-up{why}; see {log_path}")
                    if time.monotonic() > deadline:
                        missing = ", ".join(sorted(expected - alive))
                        raise FcswarmError(f"no sign of {missing} within {START_TIMEOUT:g} s")
                    cond.wait(0.1)
            pending = [f for f in fault_list if f.kind in ("kill", "freeze")]
            cut_events: list[dict[str, Any]] = []
            while all(children[w].poll() is None for w in served):
                now = max(last_tick[0], 0) * s.bodies.dt
                bar(now, f"{len(alive & expected)}/{len(expected)} processes alive")
                pending = _inject(pending, now, children, injected, gone_at, spawn)
                if spaces is not None:
                    cuts = _cut_links(cuts, now, spaces, cut_events)
                if any(c.poll() not in (None, 0) for n, c in children.items() if n not in injected):
                    break
                time.sleep(0.02)
            _wait_all({n: c for n, c in children.items() if n not in (ROUTER, hwlaunch.CFEMU)}, STOP_GRACE)
        except KeyboardInterrupt:
            interrupted = True
        finally:
            bar.close()
            _stop_all(children)
            if spaces is not None:
                spaces.close()
    codes = {n: c.returncode for n, c in children.items() if n not in (ROUTER, hwlaunch.CFEMU)}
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
    code = collect(s, folder, plan.processes, swarm, codes, interrupted, extra, ignore=killed, served=served)
    return code, folder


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
) -> int:
    """Turn the processes' records into the run folder's trajectory, metrics, plots and links.json;
    the exit code: 0, 1 if a process or the mission failed, 130 if interrupted. ``served``: the body
    servers and their agents (:func:`fcswarm.mesh.worlds`; default the one world)."""
    served = served or worlds(s)
    tr, links = assemble(s, folder, processes, interrupted, served)
    write_json(folder / "links.json", {**links, "exit_codes": codes, "swarm": swarm})
    m = metrics.compute(s, tr)
    world = {w: [r for r in read_records(folder / "records" / f"{w}.msgpack") if "wall" in r] for w in served}
    spans = [rs[-1]["wall"] - rs[0]["wall"] for rs in world.values() if len(rs) > 1]
    wall = max(spans) if spans else None
    latency = [1e3 * x for rs in world.values() for r in rs for x in r.get("latency", [])]
    ages = [
        1e3 * s.bodies.dt * age
        for a in s.agents
        for r in read_records(folder / "records" / f"{AGENT.format(a.name)}.msgpack")
        for age in r.get("age", [])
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
    write_run(folder, s, tr, m)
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


def _credentials(processes: tuple[str, ...], folder: Path, secrets_dir: str | None, tls: bool) -> Path:
    """The credentials folder of a router-profile run: ``secrets_dir`` if given (the file of each of the
    run's ``processes`` checked now), else fresh credentials in the run's ``secrets/``."""
    names = [p for p in processes if p != ROUTER]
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
    """What a scenario needs to run as processes: ticks of whole milliseconds (times travel in ms on the
    wire) and no body noise (the world process does not add it yet)."""
    ms = s.bodies.dt * 1000
    if ms < 1 or abs(ms - round(ms)) > 1e-9:
        raise FcswarmError(
            f"bodies.dt: a distributed run needs a whole number of milliseconds, got {s.bodies.dt} s"
        )
    if s.bodies.position_noise > 0 or s.bodies.velocity_noise > 0:
        raise FcswarmError(
            "bodies.*_noise: the world process does not add measurement noise yet; set them to 0"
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
            child.send_signal(signal.SIGKILL if f.kind == "kill" else signal.SIGSTOP)
            injected[name] = {
                "kind": f.kind,
                "process": name,
                "t": now,
                "wall": time.monotonic(),
                "end": f.end - f.start,
            }
            gone_at.pop(name, None)
            if f.kind == "freeze" or f.restart != math.inf:
                left.append(f)  # to thaw, or to start again
        elif f.kind == "freeze" and time.monotonic() - event["wall"] >= event["end"]:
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
    restart, to see it back."""
    seen = gone_at.get(event["process"])
    detected = None if seen is None or seen < event["wall"] else seen - event["wall"]
    record = {**event, "detected_after": detected}
    restarted = event.get("restarted_wall")
    if restarted is not None:
        back = back_at.get(event["process"])
        record["rejoined_after"] = None if back is None or back < restarted else back - restarted
    return {k: v for k, v in record.items() if k not in ("wall", "restarted_wall")}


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


def _by_tick(entries: list[dict[str, Any]], ticks: int) -> list[dict[str, Any]]:
    """Records indexed by tick 0..ticks-1 (on the wall clock a process may skip ticks, and answers its
    first only once every input has arrived): a missing tick takes the last record before it, leading
    ones the first record. Empty if there is no record at all."""
    by_k = {int(e["k"]): e for e in entries}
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


def _stop_all(children: dict[str, subprocess.Popen[bytes]]) -> None:
    """SIGTERM whatever still runs, then SIGKILL what does not stop within the grace period."""
    for c in children.values():
        if c.poll() is None:
            c.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + STOP_GRACE
    for c in children.values():
        try:
            c.wait(max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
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
    # a body server that ended early keeps its last record (as any process does, _by_tick)
    ticks = max(max((int(r["k"]) + 1 for r in records[w] if "k" in r), default=0) for w in served)
    bodies = {w: _by_tick([r for r in records[w] if "k" in r], ticks) for w in served}
    n = len(s.agents)
    column = {name: (w, j) for w, names in served.items() for j, name in enumerate(names)}

    def body(field: str) -> np.ndarray:
        """(ticks, N, 3) of one recorded field, each agent's column from the server of its body."""
        out = np.zeros((ticks, n, 3))
        for i, a in enumerate(s.agents):
            w, j = column[a.name]
            out[:, i] = np.array([r[field][j] for r in bodies[w][:ticks]]).reshape(ticks, 3)
        return out

    planner = _by_tick([r for r in records[PLANNER] if "k" in r], ticks)
    agents = {
        a.name: _by_tick([r for r in records[AGENT.format(a.name)] if "k" in r], ticks) for a in s.agents
    }
    ticks = min([ticks, len(planner), *(len(v) for v in agents.values())])
    xi = np.zeros((ticks, n, 3))
    zeta = np.zeros((ticks, n, 3))
    for i, a in enumerate(s.agents):
        for k in range(ticks):
            xi[k, i] = agents[a.name][k]["xi"]
            zeta[k, i] = agents[a.name][k]["zeta"]
    summaries: dict[str, dict[str, Any]] = {
        p: next((r for r in reversed(rs) if r.get("summary")), {}) for p, rs in records.items()
    }
    events = summaries[PLANNER].get("events", [])
    tr = Trajectory(
        names=tuple(a.name for a in s.agents),
        is_leader=tuple(a.role == "leader" for a in s.agents),
        t=np.arange(ticks) * s.bodies.dt,
        p=body("p"),
        v=body("v"),
        u=body("u"),
        xi=xi,
        zeta=zeta,
        p_v=np.array([r["p_v"] for r in planner[:ticks]]).reshape(ticks, 3),
        v_v=np.array([r["v_v"] for r in planner[:ticks]]).reshape(ticks, 3),
        scale=np.array([r["scale"] for r in planner[:ticks]]).reshape(ticks, 3),
        events=events,
        interrupted=interrupted or ticks < round(s.run.duration / s.bodies.dt) + 1,
    )
    links = {
        p: {k: v for k, v in summary.items() if k not in ("summary", "events")}
        for p, summary in summaries.items()
    }
    return tr, {"processes": links}
