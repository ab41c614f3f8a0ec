"""Throughput of the reference runner: agent-steps per second against swarm size and edge count.

An agent-step is one agent advanced by one control tick. Scenarios come from
:func:`fcswarm.config.generate.sphere_swarm` (leaders on a sphere, followers inside), run away from T so the
figures measure the steady cost per tick, with nothing recorded but the last sample.
"""

from __future__ import annotations

import os
import platform
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from functools import partial
from typing import Any

from fcswarm.config.generate import sphere_swarm
from simworld.reference import ReferenceRunner


@dataclass(frozen=True)
class BenchRow:
    agents: int
    edges: int
    feedback: str
    ticks: int
    seconds: float

    @property
    def agent_steps_per_second(self) -> float:
        return self.agents * self.ticks / self.seconds

    @property
    def nanoseconds_per_edge_step(self) -> float:
        return 1e9 * self.seconds / (self.edges * self.ticks)


def measure(agents: int, feedback: str, neighbours: int = 4, ticks: int = 200, repeat: int = 3) -> BenchRow:
    """Best of ``repeat`` runs of ``ticks`` ticks (dt = 0.01 s, paper law, T = 20 s)."""
    s = sphere_swarm(agents, neighbours=neighbours, duration=ticks * 0.01)
    s = s.with_controller(acceleration_feedback=feedback)
    best = float("inf")
    for _ in range(repeat):
        runner = ReferenceRunner(s)
        runner.run(record=False)  # warm: factorisation and caches are built on first use
        runner = ReferenceRunner(s)
        start = time.perf_counter()
        runner.run(record=False)
        best = min(best, time.perf_counter() - start)
    return BenchRow(agents, len(s.directed_edges()), feedback, ticks, best)


def table(sizes: tuple[int, ...], neighbour_sweep: tuple[int, ...], sweep_agents: int) -> Iterator[str]:
    """Lines of the benchmark report (markdown), yielded as each measurement finishes."""
    yield (
        f"machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}, "
        f"{platform.system()}"
    )
    yield ""
    yield "| agents | edges | feedback | agent-steps/s | ns per edge-step |"
    yield "| ---: | ---: | --- | ---: | ---: |"
    for n in sizes:
        for fb in ("solve", "delayed"):
            r = measure(n, fb)
            yield (
                f"| {r.agents} | {r.edges} | {fb} | {r.agent_steps_per_second:,.0f} | "
                f"{r.nanoseconds_per_edge_step:.1f} |"
            )
    if neighbour_sweep:
        yield ""
        yield f"cost against edges at N = {sweep_agents} (neighbours per agent varied):"
        yield ""
        yield "| neighbours | edges | feedback | agent-steps/s | ns per edge-step |"
        yield "| ---: | ---: | --- | ---: | ---: |"
        for k in neighbour_sweep:
            for fb in ("solve", "delayed"):
                r = measure(sweep_agents, fb, neighbours=k)
                yield (
                    f"| {k} | {r.edges} | {fb} | {r.agent_steps_per_second:,.0f} | "
                    f"{r.nanoseconds_per_edge_step:.1f} |"
                )


HOPS_PER_TICK = 2
"""The lockstep tick's critical path, one Zenoh hop each: world → agent (its body's sample), agent → world
(its command). The planner's reference and s and the neighbours' states of a tick leave with the
commands of the tick before (docs/theory.md §9), so they travel while the world steps."""

_ECHO = """
import sys, threading
from fcswarm.runtime import bus
port, prefix = int(sys.argv[1]), sys.argv[2]
done = threading.Event()
with bus.open_session(bus.config([f"tcp/127.0.0.1:{port}"], [])) as session:
    pong = session.declare_publisher(prefix + "/pong")
    def on_ping(sample):
        data = sample.payload.to_bytes()
        if data == b"stop":
            done.set()
        else:
            pong.put(data)
    session.declare_subscriber(prefix + "/ping", on_ping)
    print("ready", flush=True)
    done.wait(300)
"""


def _longer(items: list[float], n: int) -> bool:
    return len(items) > n


def zenoh_floor(samples: int = 2000, size: int = 80) -> dict[str, float]:
    """The floor under a lockstep tick: one Zenoh hop between two processes on this machine, half the
    round trip of a ``size``-byte sample (a MAVLink frame) to an echoing process and back, with the same
    session settings and the same callback-and-condition receive path as fcswarm's processes. Returns
    the p50 and p99 of the hop [ms] over ``samples`` round trips, and ``cpu_ms``: the CPU this process
    spent per round trip (one frame sent, one received, all of its threads) [ms]."""
    import subprocess
    import sys
    import threading

    from fcswarm.runtime import bus

    port, prefix = bus.free_port(), f"fcswarm/bench-floor-{os.getpid()}"
    child = subprocess.Popen(
        [sys.executable, "-c", _ECHO, str(port), prefix], stdout=subprocess.PIPE, text=True
    )
    hops: list[float] = []
    cpu = 0.0
    try:
        assert child.stdout is not None
        child.stdout.readline()  # the echo's session is open
        cond = threading.Condition()
        arrived: list[float] = []

        def on_pong(sample: object) -> None:
            with cond:
                arrived.append(time.perf_counter())
                cond.notify()

        with bus.open_session(bus.config([], [f"tcp/127.0.0.1:{port}"])) as session:
            session.declare_subscriber(prefix + "/pong", on_pong)
            ping = session.declare_publisher(prefix + "/ping")
            payload = bytes(size)
            for k in range(samples + 200):  # the first round trips wait for the route: not counted
                if k == 200:
                    cpu = time.process_time()
                n = len(arrived)
                start = time.perf_counter()
                ping.put(payload)
                with cond:
                    if not cond.wait_for(partial(_longer, arrived, n), 1.0):
                        continue
                if k >= 200:
                    hops.append((arrived[-1] - start) / 2)
            cpu = time.process_time() - cpu
            ping.put(b"stop")
    finally:
        try:
            child.wait(10)
        except subprocess.TimeoutExpired:
            child.kill()
            child.wait()
    if not hops:
        return {"p50": float("nan"), "p99": float("nan"), "cpu_ms": float("nan")}
    hops.sort()
    return {
        "p50": 1e3 * hops[len(hops) // 2],
        "p99": 1e3 * hops[min(len(hops) - 1, int(0.99 * len(hops)))],
        "cpu_ms": 1e3 * cpu / samples,
    }


ROLES = ("agent.process", "planner.process", "simworld.process", "hwbridge.process")
"""The modules each role process imports at start-up."""


def startup(module: str | None, repeat: int = 3) -> tuple[float, float]:
    """A fresh interpreter importing ``module`` (``None``: nothing): its wall time from start to exit
    [s], best of ``repeat``, and its resident memory once imported [MB] (``VmRSS``; NaN where there is
    no ``/proc``)."""
    code = (f"import {module}; " if module else "") + (
        "import os; f = '/proc/self/status'; "
        "print(open(f).read().split('VmRSS:')[1].split()[0] if os.path.exists(f) else 'nan')"
    )
    best, rss = float("inf"), float("nan")
    for _ in range(repeat):
        start = time.perf_counter()
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
        best = min(best, time.perf_counter() - start)
        rss = float(out.split()[-1]) / 1024
    return best, rss


def startup_line(repeat: int = 3) -> str:
    """One line: each role module's import in a fresh interpreter, next to the bare interpreter."""
    bare, bare_rss = startup(None, repeat)
    parts = [f"{m} {t:.2f} s {rss:.0f} MB" for m in ROLES for t, rss in [startup(m, repeat)]]
    return (
        f"start-up, a fresh interpreter importing each role (best of {repeat}; wall time, resident memory): "
        + ", ".join(parts)
        + f"; the bare interpreter {bare:.2f} s {bare_rss:.0f} MB"
    )


PROTOCOLS = ("pipelined", "chained")
"""The lockstep protocols the transport model can play: fcswarm's (``pipelined``: one sample per
receiver from the world, the planner a tick behind its leaders' reports, each agent's state for the next
tick sent with its command: docs/theory.md §9) and the one it replaced (``chained``: a sample per frame,
the planner and the neighbours' states of the same tick, so world → leader → planner → leader → world)."""


def model_steps(s: Any, swarm: str, protocol: str = "pipelined") -> dict[str, list[dict[str, Any]]]:
    """Each process's steps per tick in the transport model (:mod:`simworld.transport_model`) of a
    lockstep run of ``s`` under ``protocol`` (:data:`PROTOCOLS`): what it publishes and what it waits
    for, in order, taken from the agent's own wiring (:class:`agent.process.Wiring`) and the world's and
    planner's loops. A step is ``{"put": [keys]}`` or ``{"wait": {key: samples}}``, with ``"every": n``
    for one made on every n-th tick only (the sensor ticks) and ``"lag": 1`` for a wait for the samples
    of the tick before."""
    from types import SimpleNamespace

    from agent.process import Wiring
    from fcswarm.protocol.keys import AGENT, PLANNER, WORLD, Keys

    keys = Keys(swarm)
    wiring = {a.name: Wiring.of(SimpleNamespace(scenario=s, keys=keys), a.name) for a in s.agents}  # type: ignore[arg-type]
    ws = list(wiring.values())
    beams, every = ws[0].beams, ws[0].sensor_every
    sensing = [w for w in ws if w.sensing]
    pipelined = protocol == "pipelined"
    world: list[dict[str, Any]] = [{"put": [w.body for w in ws]}]
    if not pipelined and s.safety.avoidance:
        world.append({"put": [w.nearby for w in ws]})
    if not pipelined and s.goal is not None:  # the world casts every leader's beams
        world.append({"put": [w.range for w in ws if w.leader for _ in range(beams)], "every": every})
    world.append({"wait": {w.command: 1 for w in ws}})
    reports = {"wait": {w.report: 1 for w in ws if w.leader}, **({"lag": 1} if pipelined else {})}
    out: dict[str, list[dict[str, Any]]] = {
        WORLD: world,
        PLANNER: [reports, {"put": [keys.reference, keys.scale]}],
    }
    for w in ws:
        states = {key: 1 for key in w.neighbours.values()}
        planner = {k: 1 for k in (w.reference, w.scale) if k}
        steps: list[dict[str, Any]] = [{"wait": {w.body: 1}}]
        if pipelined:  # the body's sample carries the beams and the relative sensor
            steps += [{"wait": states, "lag": 1}, {"wait": planner}]
            steps.append({"put": [w.command, w.state, *([w.report] if w.leader else [])]})  # one burst
        else:
            if w in sensing:
                steps.append({"wait": {w.range: beams}, "every": every})
            steps += [{"put": [w.state, *([w.report] if w.leader else [])]}, {"wait": {**states, **planner}}]
            if w.nearby is not None:
                steps.append({"wait": {w.nearby: 1}})
            steps.append({"put": [w.command]})
        out[AGENT.format(w.name)] = steps
    return out


def transport_model(s: Any, folder: str, ticks: int = 2000, protocol: str = "pipelined") -> dict[str, float]:
    """Time the transport model of a lockstep run of ``s`` under ``protocol`` (its own processes on
    loopback, the mesh plan's links): the model's tick [s] and the world's CPU over it [s]."""
    import json
    import secrets
    import shutil
    from pathlib import Path

    from fcswarm.launcher.mesh import make_plan
    from fcswarm.runtime.ports import held

    root = Path(folder)
    shutil.rmtree(root, ignore_errors=True)
    root.mkdir(parents=True)
    swarm = f"model-{os.getpid()}-{secrets.token_hex(3)}"
    with held():
        plan = make_plan(s, monitored=False)
        spec = {
            "prefix": f"fcswarm/{swarm}",
            "folder": str(root),
            "ticks": ticks,
            "endpoints": {p: plan.endpoint(p) for p in plan.processes},
            "processes": {
                p: {"dials": plan.dials(p), "peers": plan.peers(p), "steps": steps}
                for p, steps in model_steps(s, swarm, protocol).items()
            },
        }
        (root / "spec.json").write_text(json.dumps(spec))
        procs = [
            subprocess.Popen(
                [sys.executable, "-m", "simworld.transport_model", str(root / "spec.json"), p],
                stdout=subprocess.DEVNULL,
                stderr=(root / f"{p}.log").open("wb"),
            )
            for p in plan.processes
        ]
        try:
            for proc in procs:
                proc.wait(timeout=600)
        finally:
            for proc in procs:
                if proc.poll() is None:
                    proc.kill()
                    proc.wait()
    result = root / "world.json"
    if not result.exists():
        log = (root / "world.log").read_text(errors="replace").strip().splitlines()
        raise RuntimeError(f"the transport model did not finish: {log[-1] if log else 'no log'}")
    return dict(json.loads(result.read_text()))


SECURITY: dict[str, dict[str, Any]] = {"signed": {}, "unsigned": {"sign": False, "access": False}}
"""The launches of the distributed benchmark, by what secures them: the default (every frame signed with
the run's key, every session logged in) and ``--no-sign --no-acl``, so the table shows what security
costs."""


def distributed_table(scenarios: tuple[str, ...], out_root: str) -> Iterator[str]:
    """Lines of the distributed benchmark: each scenario launched as processes (lockstep, mesh), once
    for each entry of :data:`SECURITY`, and run in the reference runner (delayed feedback, wire
    rounding) for the baseline; with the floor (one Zenoh hop between two processes,
    :func:`zenoh_floor`) and each lockstep tick as a multiple of the floor times :data:`HOPS_PER_TICK`;
    and next to its transport model (:func:`transport_model`: the same processes, links, samples and
    waits with no fcswarm code), timed in the same run: ``tick / model``, the figure to drive towards 1."""
    from fcswarm.config.scenario import load
    from fcswarm.launcher.launch import LaunchOptions, launch

    floor = zenoh_floor()
    yield (
        f"machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}; "
        "lockstep clock, mesh profile, loopback"
    )
    yield startup_line()
    yield (
        f"floor: one Zenoh hop between two processes, p50 {1e3 * floor['p50']:.0f} µs, "
        f"p99 {1e3 * floor['p99']:.0f} µs; a lockstep tick is at least {HOPS_PER_TICK} hops; "
        f"CPU {1e3 * floor['cpu_ms']:.0f} µs per frame sent and received"
    )
    yield ""
    yield (
        "| scenario | security | agent processes | ticks | wall [s] | real-time factor | tick [ms] | "
        "model tick [ms] | tick / model | chained model tick [ms] | chained / model | tick / floor | "
        "reference [s] | distributed / reference | bytes per agent per tick | CPU s per process | "
        "CPU per agent-tick [ms] |"
    )
    yield "| --- | --- |" + " ---: |" * 15
    import json

    roles: list[str] = []
    models: dict[tuple[str, str], float] = {}
    for name, security in ((n, m) for n in scenarios for m in SECURITY):
        s = load(name)
        for protocol in PROTOCOLS:  # the same run's floor: its transport models, timed just before it
            if (name, protocol) not in models:
                where = f"{out_root}/{name}-model-{protocol}"
                models[name, protocol] = transport_model(s, where, protocol=protocol)["tick"]
        model, chained = models[name, "pipelined"], models[name, "chained"]
        code, folder = launch(s, f"{out_root}/{name}-{security}", LaunchOptions(**SECURITY[security]))
        d = json.loads((folder / "metrics.json").read_text())["distributed"]
        links = json.loads((folder / "links.json").read_text())["processes"]
        roles += role_rows(s, f"{name} | {security}", links)
        start = time.perf_counter()
        ReferenceRunner(s.with_controller(acceleration_feedback="delayed"), wire=True).run()
        ref = time.perf_counter() - start
        ticks = round(s.run.duration / s.bodies.dt) + 1
        tick_ms = 1e3 * d["wall_seconds"] / ticks
        per_process = d["cpu_seconds_children"] / d["processes"]
        yield (
            f"| {name} | {security} | {len(s.agents)} | {ticks} | {d['wall_seconds']:.1f} | "
            f"{d['real_time_factor']:.2f} | "
            f"{tick_ms:.2f} | {1e3 * model:.2f} | {tick_ms / (1e3 * model):.1f}× | "
            f"{1e3 * chained:.2f} | {chained / model:.1f}× | "
            f"{tick_ms / (HOPS_PER_TICK * floor['p50']):.1f}× | "
            f"{ref:.2f} | {d['wall_seconds'] / ref:.0f}× | {d['bytes_per_agent_per_tick']:.0f} | "
            f"{per_process:.1f} | {1e3 * per_process / ticks:.2f} |"
            + ("" if code == 0 else f" (exit {code})")
        )
    yield ""
    yield (
        "Per role, averaged over its processes and the run's ticks: CPU by thread (the main thread; Zenoh's "
        "receive threads, which run fcswarm's sample callbacks; its send threads; its other pools; other "
        "Python threads), samples received, waits for inputs and wake-ups inside them."
    )
    yield ""
    yield (
        "| scenario | security | role | processes | main [ms/tick] | Zenoh rx [ms/tick] | "
        "Zenoh tx [ms/tick] | Zenoh other [ms/tick] | other [ms/tick] | samples / tick | waits / tick | "
        "wake-ups / tick |"
    )
    yield "| --- | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"
    yield from roles


ROLE_COLUMNS = (("main",), ("rx",), ("tx",), ("net", "acc", "app"), ("other",))
"""The thread groups of the per-role table (:func:`fcswarm.runtime.threads.cpu_by_thread`)."""


def role_rows(s: Any, label: str, links: dict[str, Any]) -> list[str]:
    """Rows of the per-role table for one run: each role's processes' receive audits (``links.json``:
    their CPU by thread, samples, waits and wake-ups) per tick of the run."""
    from fcswarm.protocol.keys import AGENT, PLANNER, WORLD

    ticks = round(s.run.duration / s.bodies.dt) + 1
    members = {
        WORLD: [WORLD],
        PLANNER: [PLANNER],
        "leader": [AGENT.format(a.name) for a in s.agents if a.role == "leader"],
        "follower": [AGENT.format(a.name) for a in s.agents if a.role == "follower"],
    }
    rows = []
    for role, names in members.items():
        audits = [links[n] for n in names if n in links and isinstance(links[n].get("cpu"), dict)]
        if not audits:
            continue

        def per_tick(value: Any, scale: float = 1.0, audits: list[Any] = audits) -> str:
            return f"{scale * sum(value(a) for a in audits) / (len(audits) * ticks):.2f}"

        cpu = [
            per_tick(lambda a, g=group: sum(a["cpu"].get(k, 0.0) for k in g), 1e3) for group in ROLE_COLUMNS
        ]
        counts = [per_tick(lambda a, f=f: a.get(f, 0)) for f in ("samples", "waits", "wakeups")]
        rows.append(f"| {label} | {role} | {len(audits)} | " + " | ".join(cpu + counts) + " |")
    return rows


def wall_table(
    sizes: tuple[int, ...], out_root: str, rate: float = 50.0, duration: float = 10.0
) -> Iterator[str]:
    """Lines of the wall-clock benchmark: generated swarms of ``sizes`` agent processes at ``rate`` Hz."""
    import json
    import resource

    from fcswarm.launcher.launch import LaunchOptions, launch

    yield (
        f"machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}; "
        f"wall clock at {rate:g} Hz, {duration:g} s, mesh profile, loopback"
    )
    yield ""
    yield (
        "| agent processes | neighbour-state age p50 / p99 [ms] | sense-to-act p50 / p99 [ms] | "
        "missed ticks | CPU per process | max RSS of a process [MB] |"
    )
    yield "| ---: | ---: | ---: | ---: | ---: | ---: |"
    for n in sizes:
        s = sphere_swarm(n, duration=duration, dt=1.0 / rate)
        code, folder = launch(s, f"{out_root}/wall-{n}", LaunchOptions(clock="wall"))
        d = json.loads((folder / "metrics.json").read_text())["distributed"]
        age, lat = d["neighbour_state_age_ms"] or {}, d["sense_to_act_latency_ms"] or {}
        cpu = 100 * d["cpu_seconds_children"] / (d["processes"] * (d["wall_seconds"] or duration))
        rss = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
        yield (
            f"| {n} | {age.get('p50', float('nan')):.1f} / {age.get('p99', float('nan')):.1f} | "
            f"{lat.get('p50', float('nan')):.2f} / {lat.get('p99', float('nan')):.2f} | "
            f"{100 * (d['missed_tick_fraction'] or 0):.2f} % | {cpu:.1f} % | {rss:.0f} |"
            + ("" if code == 0 else f" (exit {code})")
        )


def codec_table(frames_per_row: int = 20000) -> Iterator[str]:
    """Lines of the codec benchmark: µs per frame to encode and to decode each telemetry message, with
    fcswarm's precompiled framing (:mod:`fcswarm.protocol.frames`) and with pymavlink's message objects
    (its ``pack()`` and ``decode()``, which the tests hold the framing to), unsigned and signed."""
    from fcswarm.protocol.wire import Decoder, Encoder, PymavlinkDecoder, PymavlinkEncoder, new_key

    p, v, a = (1.5, -2.25, 1.0), (0.1, 0.2, -0.3), (0.01, 0.02, 0.03)
    readings = {"front": 1.2, "back": None, "left": 0.8, "right": None, "up": None, "down": 0.5}
    cases: list[tuple[str, str, Any]] = [
        ("LOCAL_POSITION_NED_COV", "agent_state", lambda e, k: e.state(k, 12.34, p, v, a)),
        ("SET_POSITION_TARGET_LOCAL_NED", "agent_command", lambda e, k: e.command(k, 12.34, a, 3)),
        ("FCSWARM_LEADER_REPORT", "leader_report", lambda e, k: e.report(k, 12.34, 1234, p, readings, 0.1)),
    ]
    yield f"machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}"
    yield ""
    yield "| message | signed | encode [µs] | pymavlink encode [µs] | decode [µs] | pymavlink decode [µs] |"
    yield "| --- | --- | ---: | ---: | ---: | ---: |"
    key, n = "bench/key", frames_per_row
    for name, kind, make in cases:
        for secret in (None, new_key()):
            ours, theirs = Encoder(3, secret), PymavlinkEncoder(3, secret)
            encode = _per_call(lambda e=ours, make=make: make(e, key), n)
            reference_encode = _per_call(lambda e=theirs, make=make: make(e, key), n)
            sent = [make(ours, key) for _ in range(n)]  # fresh timestamps: none is a replay
            fast, slow = Decoder(secret), PymavlinkDecoder(secret)
            decode = _per_frame(lambda f, d=fast, kind=kind: d.decode(key, kind, f), sent)
            reference_decode = _per_frame(lambda f, d=slow, kind=kind: d.decode(key, kind, f), sent)
            assert fast.received == slow.received and not fast.dropped and not slow.dropped
            yield (
                f"| {name} | {'yes' if secret else 'no'} | {encode:.1f} | {reference_encode:.1f} | "
                f"{decode:.1f} | {reference_decode:.1f} |"
            )


def _per_call(fn: Any, n: int) -> float:
    """Best of three runs of ``n`` calls [µs per call]."""
    best = float("inf")
    for _ in range(3):
        start = time.perf_counter()
        for _ in range(n):
            fn()
        best = min(best, time.perf_counter() - start)
    return 1e6 * best / n


def _per_frame(fn: Any, frames_: list[bytes]) -> float:
    """One pass of ``fn`` over every frame [µs per frame] (a second pass would be replays)."""
    start = time.perf_counter()
    for f in frames_:
        fn(f)
    return 1e6 * (time.perf_counter() - start) / len(frames_)
