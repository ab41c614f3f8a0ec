"""The ``fcswarm`` command: one sub-command per user task.

    fcswarm scenarios                   list the shipped scenarios
    fcswarm check SCENARIO              Assumption 1, eq. (2), Lemma 1, containment weights W, targets
    fcswarm simulate SCENARIO           fly it in the in-process reference runner; writes a run folder
    fcswarm compare SCENARIO            the Fig. 4 study: several laws side by side
    fcswarm bench                       reference-runner throughput (agent-steps per second)
    fcswarm launch SCENARIO             the distributed run: one process per agent, a planner, a world
    fcswarm agent|planner|world ...     one process of a distributed run (what launch starts)

SCENARIO is a path to a TOML file or the name of a shipped scenario. ``--set KEY=VALUE`` overrides any
field (``--set controller.T=7 --set controller.law=prescribed``). Errors print one line naming the
problem and exit non-zero.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any, TypeAlias

import numpy as np

from fcswarm.config.scenario import LAWS, Scenario, load, shipped
from fcswarm.errors import FcswarmError

EXIT_INTERRUPTED = 130

_Subparsers: TypeAlias = "argparse._SubParsersAction[_Parser]"
_AddParser: TypeAlias = Callable[[_Subparsers, str], None]
_Handler: TypeAlias = Callable[[argparse.Namespace], int]


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line (plus argparse's usage) and exit code 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.print_usage(sys.stderr)
        self.exit(2, f"fcswarm: error: {message}\n")


# Options that several commands share: one definition each, so that they mean the same everywhere.


def _overrides_option(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--set",
        dest="overrides",
        metavar="KEY=VALUE",
        action="append",
        default=[],
        help="override a scenario field (repeatable), e.g. --set controller.T=7 "
        "--set agents.L1.position=[0,0,1]",
    )


def _scenario_args(p: argparse.ArgumentParser) -> None:
    """The scenario to load (``args.scenario``) and its overrides (``args.overrides``); see :func:`_load`."""
    p.add_argument("scenario", help="a scenario file (.toml) or a shipped scenario's name, e.g. paper-sim")
    _overrides_option(p)


def _out_option(
    p: argparse.ArgumentParser, help: str, default: str | None = None, required: bool = False
) -> None:
    """``--out``: the folder a command writes (``help`` says which, and its default)."""
    p.add_argument("--out", default=default, required=required, help=help)


def _tls_option(p: argparse.ArgumentParser, what: str) -> None:
    """``--tls`` (``args.tls``): mutual TLS with a swarm CA and a certificate per process."""
    p.add_argument(
        "--tls", action="store_true", help=f"mutual TLS (a swarm CA, a certificate per process): {what}"
    )


def _no_acl_option(p: argparse.ArgumentParser, scope: str = "") -> None:
    """``--no-acl``: ``args.access`` False (default True), the meaning of ``access`` in
    :class:`fcswarm.launcher.launch.LaunchOptions` and :func:`fcswarm.launcher.compose.compose`."""
    p.add_argument(
        "--no-acl",
        dest="access",
        action="store_false",
        help=f"{scope}no per-process credentials: in the mesh profile any session that reaches a process's "
        "port may link to it, in the router profile any client may publish and subscribe to anything "
        "(for loopback benchmarks only)",
    )


def _secrets_option(p: argparse.ArgumentParser, what: str) -> None:
    """``--secrets DIR`` (``args.secrets``): a folder made by ``fcswarm keys --scenario``."""
    p.add_argument(
        "--secrets",
        metavar="DIR",
        help=f"router profile: the credentials in DIR, made by 'fcswarm keys --scenario' ({what})",
    )


def _key_file_option(p: argparse.ArgumentParser, fallback: str) -> None:
    """``--key-file`` (``args.key_file``): the swarm key of MAVLink 2 signing; ``fallback`` its default."""
    p.add_argument(
        "--key-file", help=f"the swarm key that signs and verifies frames (64 hex digits; default {fallback})"
    )


def _credentials_option(p: argparse.ArgumentParser, help: str) -> None:
    p.add_argument("--credentials", metavar="FILE", help=help)


def _listen_option(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "-l",
        "--listen",
        action="append",
        default=[],
        help="Zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7447 (any Zenoh locator: tcp, tls, udp, quic, "
        "ws, unixsock-stream, ...)",
    )


def _connect_option(p: argparse.ArgumentParser, help: str = "Zenoh endpoint to connect to") -> None:
    p.add_argument("-e", "--connect", action="append", default=[], help=help)


def _zenoh_options(p: argparse.ArgumentParser) -> None:
    """The Zenoh session of one process: mode, endpoints and configuration."""
    p.add_argument(
        "-m",
        "--mode",
        choices=("peer", "client"),
        help="Zenoh session mode (default: the -c file's, else peer)",
    )
    _listen_option(p)
    _connect_option(p)
    _config_options(p)


def _config_options(p: argparse.ArgumentParser) -> None:
    """zenoh-python's -c FILE and --cfg KEY:VALUE (fcswarm.runtime.bus.config applies them in its order)."""
    p.add_argument(
        "-c",
        "--config",
        help="a Zenoh configuration file (JSON5) to start from: -m, -l, -e and --cfg apply on top, and "
        "fcswarm's defaults (no scouting, a 1 s lease) only where it leaves Zenoh's",
    )
    p.add_argument(
        "--cfg",
        action="append",
        default=[],
        metavar="KEY:VALUE",
        help="a Zenoh configuration entry, e.g. --cfg transport/link/tx/lease:2000 (repeatable)",
    )


def _monitor_options(p: argparse.ArgumentParser) -> None:
    """What 'status' and 'estop' share: the run folder, endpoints, and the operator's login."""
    p.add_argument("run_dir", help="the run folder of a running 'fcswarm launch', 'plan' or 'compose' run")
    _connect_option(p, "endpoints to use instead of the plan's")
    _credentials_option(
        p, "router profile with ACL: log in with this file (default: the run's secrets/launcher.json)"
    )


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="fcswarm",
        description="Distributed fixed-time formation-containment control for quadcopter swarms "
        "(Su, Bhowmick & Lanzon, IEEE TVT 2024).",
        epilog="Run 'fcswarm COMMAND --help' for a command's options.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name, add, _ in _COMMANDS:
        add(sub, name)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    try:
        handler = {name: handler for name, _, handler in _COMMANDS}[args.command]
        return int(handler(args))
    except FcswarmError as exc:
        for line in str(exc).splitlines() or [type(exc).__name__]:
            print(f"fcswarm: error: {line}", file=sys.stderr)
        return exc.exit_code
    except RecursionError:  # a backstop: the loaders bound nesting first (fcswarm.config.tomlio.MAX_NESTING)
        print("fcswarm: error: input nested too deeply (recursion limit reached)", file=sys.stderr)
        return FcswarmError.exit_code
    except KeyboardInterrupt:
        print("fcswarm: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


def _load(args: argparse.Namespace, extra: list[str] | None = None) -> Scenario:
    return load(args.scenario, [*args.overrides, *(extra or [])])


def _add_scenarios(sub: _Subparsers, name: str) -> None:
    sub.add_parser(name, help="list the shipped scenarios")


def _scenarios(args: argparse.Namespace) -> int:
    for name, path in sorted(shipped().items()):
        s = load(str(path))
        print(f"{name:16s} {s.description}")
    return 0


def _add_check(sub: _Subparsers, name: str) -> None:
    p = sub.add_parser(
        name,
        help="check a scenario's graph: Assumption 1, eq. (2), Lemma 1, W, target spacing",
        description="Check Assumption 1 (a spanning tree rooted at the virtual leader V; leaders hear "
        "only V and leaders; every follower reachable from a leader), that L_ll and L_ff are "
        "non-singular, Lemma 1 (-L_ll^-1 L_lv = 1), the containment weights W = -L_ff^-1 L_fl "
        "(non-negative, rows sum to 1) and the spacing of the formation targets. Prints the "
        "partition of eq. (2), W and each follower's target. Exit 1 with one line per violation.",
    )
    _scenario_args(p)


def _check(args: argparse.Namespace) -> int:
    from fcswarm.graph.topology import Topology, analyse

    s = _load(args)
    topo = Topology.from_scenario(s)
    print(
        f"scenario {s.name}: {topo.n} agents ({len(s.leaders)} leaders, {len(s.followers)} followers), "
        f"{len(topo.edges)} directed edges"
    )
    result = analyse(s)  # raises TopologyError with every violation
    print(
        "Assumption 1: holds (spanning tree rooted at V; leaders hear only V and leaders; "
        "every follower reachable from a leader)"
    )
    f_names = [a.name for a in s.followers]
    l_names = [a.name for a in s.leaders]
    print(f"partition of eq. (2): F = {{{', '.join(f_names)}}}, L = {{{', '.join(l_names)}}}, V")
    part = result.partition
    if topo.n <= 24:
        _matrix("L_ff", part.L_ff, f_names, f_names)
        _matrix("L_fl", part.L_fl, f_names, l_names)
        _matrix("L_ll", part.L_ll, l_names, l_names)
        _matrix("L_lv", part.L_lv[:, None], l_names, ["V"])
    eig = np.linalg.eigvals(part.L_ll).real.min() if part.L_ll.size else float("nan")
    print(f"L_ll non-singular (smallest real part of an eigenvalue {eig:.4g}); L_ff non-singular")
    dev = float(np.abs(result.lemma1 - 1).max()) if result.lemma1.size else 0.0
    print(f"Lemma 1: -L_ll^-1 L_lv = 1 (largest deviation {dev:.2g})")
    if f_names:
        _matrix("W = -L_ff^-1 L_fl (rows sum to 1, all >= 0)", result.W, f_names, l_names)
        print("follower targets relative to V with the leaders in formation (sum_j W_kj h_j) [m]:")
        for name, target in zip(f_names, result.follower_targets, strict=True):
            print(f"  {name:>6s}  [{target[0]:+.3f}, {target[1]:+.3f}, {target[2]:+.3f}]")
    a, b = result.closest_pair
    print(
        f"target spacing: closest pair {a}-{b} at {result.min_target_spacing:.3f} m "
        f"(>= checks.min_target_spacing = {s.checks.min_target_spacing} m)"
    )
    print("check passed")
    return 0


def _matrix(title: str, m: np.ndarray, rows: list[str], cols: list[str]) -> None:
    print(f"{title}:")
    width = max([6, *(len(c) + 1 for c in cols)])
    print("  " + " " * 6 + "".join(f"{c:>{width}s}" for c in cols))
    for name, row in zip(rows, m, strict=True):
        cells = "".join(f"{(0.0 if abs(x) < 5e-13 else x):>{width}.3g}" for x in row)
        print(f"  {name:>6s}{cells}")


def _require_assumption1(s: Scenario) -> None:
    from fcswarm.graph.topology import analyse

    analyse(s)


def _add_simulate(sub: _Subparsers, name: str) -> None:
    p = sub.add_parser(
        name,
        help="fly a scenario in the in-process reference runner",
        description="Fly a scenario in the reference runner (laws, virtual leader and bodies in one "
        "process) and write a run folder: scenario.toml (resolved), metrics.json, trajectory.npz and "
        "the Fig. 4 / Fig. 5 analogue plots.",
    )
    _scenario_args(p)
    p.add_argument("--law", choices=LAWS, help="shorthand for --set controller.law=LAW")
    p.add_argument(
        "--feedback",
        choices=("solve", "delayed"),
        help="shorthand for --set controller.acceleration_feedback=...: 'solve' the algebraic loop "
        "exactly (continuous-time law) or use last tick's accelerations (sampled, as the processes do)",
    )
    _out_option(p, "run folder to write (must be new or empty; default runs/NAME-LAW-TIME)")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument(
        "--wire",
        action="store_true",
        help="round every exchanged value as the wire does (float32, ranges in cm), to compare with a "
        "distributed run tick for tick (use with --feedback delayed)",
    )


def _simulate(args: argparse.Namespace) -> int:
    from fcswarm.results import metrics
    from fcswarm.results.progress import Progress
    from fcswarm.results.runfolder import new_folder, write_run
    from simworld.reference import ReferenceRunner

    extra = []
    if args.law:
        extra.append(f"controller.law={args.law}")
    if args.feedback:
        extra.append(f"controller.acceleration_feedback={args.feedback}")
    s = _load(args, extra)
    _require_assumption1(s)
    folder = new_folder(args.out, f"{s.name}-{s.controller.law}")
    bar = Progress(f"{s.name}/{s.controller.law}", s.run.duration)
    try:
        tr = ReferenceRunner(s, wire=args.wire).run(bar)
    finally:
        bar.close()
    m = metrics.compute(s, tr)
    write_run(folder, s, tr, m, with_plots=not args.no_plots)
    _summary(m, folder)
    return EXIT_INTERRUPTED if tr.interrupted else 0


def _summary(m: dict[str, Any], folder: object) -> None:
    def fmt(x: object) -> str:
        return "n/a" if x is None else f"{x:.3g}" if isinstance(x, float) else str(x)

    print(
        f"{m['scenario']} / {m['law']} ({m['acceleration_feedback']}): "
        f"max formation error {fmt(m['max_formation_error_0'])} -> {fmt(m['max_formation_error_T'])} m, "
        f"max containment error {fmt(m['max_containment_error_0'])} -> "
        f"{fmt(m['max_containment_error_T'])} m at T = {m['T']:g} s; "
        f"followers inside hull at T: {'yes' if m['followers_inside_hull_T'] else 'no'}; "
        f"min separation {fmt(m['min_agent_separation'])} m"
        + (" (INTERRUPTED: partial run)" if m["interrupted"] else "")
    )
    if m["goal_reached"] is not None:
        clearance = m["min_obstacle_clearance"]
        inside = m["fraction_followers_inside_hull_after_T"]
        print(
            f"mission: goal {'reached' if m['goal_reached'] else 'NOT reached'}"
            + (f" at {m['time_to_goal']:.1f} s" if m["time_to_goal"] is not None else "")
            + f"; collisions {m['collisions']}; min obstacle clearance "
            + ("n/a" if clearance is None else f"{clearance:.3f} m")
            + f"; followers inside the hull after T {100 * (inside or 0):.1f} %"
            + f"; min scale {[round(x, 3) for x in m['min_scale']]}"
        )
        print("modes: " + ", ".join(f"{e['t']:.1f} s {e['mode']}" for e in m["modes"]))
    print(f"run folder: {folder}")


def _add_compare(sub: _Subparsers, name: str) -> None:
    p = sub.add_parser(
        name,
        help="the Fig. 4 study: fly one scenario with several laws and tabulate them",
        description="Fly one scenario with each law and write, besides a run folder per law, "
        "comparison.md / comparison.json (max error at T relative to t = 0, the time to enter and stay "
        "in a 2 %% band, peak command, containment at T) and fig4_comparison.png.",
    )
    _scenario_args(p)
    p.add_argument(
        "--laws",
        default=",".join(LAWS),
        help=f"comma-separated laws to compare (default {','.join(LAWS)})",
    )
    _out_option(p, "folder to write (must be new or empty; default runs/NAME-compare-TIME)")


def _compare(args: argparse.Namespace) -> int:
    from fcswarm.results.progress import Progress
    from fcswarm.results.runfolder import new_folder
    from simworld import study

    laws = tuple(dict.fromkeys(x.strip() for x in args.laws.split(",") if x.strip()))  # each law once
    unknown = [x for x in laws if x not in LAWS]
    if unknown or not laws:
        raise FcswarmError(
            f"--laws: unknown law {', '.join(unknown) or '(none)'}; choose from {', '.join(LAWS)}"
        )
    s = _load(args)
    _require_assumption1(s)
    folder = new_folder(args.out, f"{s.name}-compare")
    bars: list[Progress] = []

    def progress(law: str) -> Progress:
        if bars:
            bars[-1].close()
        bars.append(Progress(f"{s.name}/{law}", s.run.duration))
        return bars[-1]

    try:
        rows = study.run(s, laws, folder, progress)
    finally:
        if bars:
            bars[-1].close()
    print((folder / "comparison.md").read_text(encoding="utf-8"), end="")
    print(f"run folder: {folder}")
    interrupted = len(rows) < len(laws) or any(row.get("interrupted") for row in rows)
    return EXIT_INTERRUPTED if interrupted else 0


def _add_sweep(sub: _Subparsers, name: str) -> None:
    p = sub.add_parser(
        name,
        help="how often does it work: scenarios x seeds x a --set grid, on every core",
        description="Fly one scenario (or several: the scenario is then the grid's first axis) in the "
        "reference runner for every seed and every point of a grid of --set values, in parallel, and "
        "write runs.csv, summary.md / summary.csv (success rate = goal reached with 0 contacts, worst "
        "obstacle clearance and agent separation, median time to goal and path of the virtual leader) "
        "and sweep.png (with several scenarios and a grid, also sweep-NAME.png for each scenario's "
        "points); failed runs keep a full run folder under failures/. Seed k sets "
        "positioning.seed, sensors.seed and start.seed.",
        epilog="examples: fcswarm sweep experiment1 --seeds 20 --grid positioning.preset=none,lighthouse,uwb "
        "--grid positioning.delay=0,0.03 --grid controller.law=paper,prescribed;  fcswarm sweep room "
        "u-trap dead-end --grid planner.mode=route,paper",
    )
    p.add_argument("scenario", help="a scenario file (.toml) or a shipped scenario's name, e.g. paper-sim")
    p.add_argument("more", nargs="*", metavar="SCENARIO", help="more scenarios, each flown the same way")
    _overrides_option(p)
    p.add_argument(
        "--grid",
        action="append",
        default=[],
        metavar="KEY=V1,V2,...",
        help="one axis of the grid (repeatable): every combination of the axes is flown",
    )
    p.add_argument("--seeds", type=int, default=10, metavar="N", help="seeds per point (default 10)")
    p.add_argument("--first-seed", type=int, default=0, metavar="K", help="the first seed (default 0)")
    p.add_argument("--jobs", type=int, default=None, metavar="J", help="processes (default: every core)")
    _out_option(p, "folder to write (must be new or empty; default runs/NAME-sweep-TIME)")


def _sweep(args: argparse.Namespace) -> int:
    from fcswarm.results.progress import Progress
    from fcswarm.results.runfolder import new_folder
    from simworld import sweep

    if args.seeds < 1:
        raise FcswarmError(f"--seeds: at least 1, got {args.seeds}")
    if args.first_seed < 0:
        raise FcswarmError(f"--first-seed: must be >= 0, got {args.first_seed}")
    if args.jobs is not None and args.jobs < 1:
        raise FcswarmError(f"--jobs: at least 1, got {args.jobs}")
    refs = list(dict.fromkeys([args.scenario, *args.more]))  # a scenario named twice is flown once
    points = sweep.parse_grid(args.grid, refs)
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    s = _load(args)  # the base scenario loads: its errors come first
    for ref in refs[1:]:
        load(ref, list(args.overrides))
    folder = new_folder(
        args.out, f"{s.name}-sweep" if len(refs) == 1 else f"{s.name}-and-{len(refs) - 1}-sweep"
    )
    total = len(points) * len(seeds)
    bar = Progress(
        f"{s.name} sweep" if len(refs) == 1 else f"sweep of {len(refs)} scenarios", total, unit="runs"
    )
    interrupted = False
    try:
        rows = sweep.run(
            args.scenario,
            list(args.overrides),
            points,
            seeds,
            folder,
            args.jobs,
            lambda done, n, failed: bar(done, f"{failed} failed"),
        )
    except KeyboardInterrupt:
        interrupted, rows = True, []
    finally:
        bar.close()
    summary = folder / "summary.md"  # not there when interrupted before the first run was started
    if summary.exists():
        print(summary.read_text(encoding="utf-8"), end="")
    print(f"sweep folder: {folder}")
    if interrupted:
        print("fcswarm: interrupted; the runs that finished are in the folder", file=sys.stderr)
        return EXIT_INTERRUPTED
    return 0 if all(r["success"] for r in rows) else 1


def _add_launch(sub: _Subparsers, name: str) -> None:
    p = sub.add_parser(
        name,
        help="run a scenario as separate processes over Zenoh (one per agent, a planner, a world)",
        description="The distributed run: spawns the world, the planner and one process per agent, each "
        "with its own Zenoh session on loopback, linked only along the graph (mesh profile: no router, "
        "multicast and gossip scouting off). Waits for every process through liveliness, shows progress, "
        "stops everything at the end or on Ctrl-C and writes the run folder of 'simulate' plus logs/, "
        "records/ and links.json. Exit 1 if a process failed or the mission failed.",
    )
    _scenario_args(p)
    p.add_argument("--law", choices=LAWS, help="shorthand for --set controller.law=LAW")
    p.add_argument(
        "--profile",
        choices=("mesh", "router"),
        help="Zenoh topology (default mesh; router with --join)",
    )
    p.add_argument(
        "--join",
        metavar="ENDPOINT",
        help="router profile on a router that is already running (fcswarm router, zenohd), e.g. "
        "tcp/127.0.0.1:7447, instead of starting one; under its ACL give --swarm and --secrets as it has "
        "them",
    )
    p.add_argument(
        "--swarm",
        metavar="NAME",
        help="the swarm's name, the prefix of every key (default: the scenario's name and a random suffix)",
    )
    p.add_argument(
        "--clock",
        choices=("lockstep", "wall"),
        help="clock (default lockstep; wall with --bodies cfemu or hardware)",
    )
    p.add_argument(
        "--sign",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="MAVLink 2 signing with a swarm key, bound to this run (default on, in every profile; "
        "--no-sign is an explicit choice for loopback benchmarks: any session that links can then "
        "steer a vehicle)",
    )
    _key_file_option(p, "$FCSWARM_SWARM_KEY, else a new one")
    p.add_argument(
        "--faults",
        metavar="FILE",
        help="inject the faults of a TOML file (dropped edges, loss, delay, partitions, link cuts, kill, "
        "freeze, restart: fcswarm/runtime/faults.py); wall clock",
    )
    p.add_argument(
        "--plots",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="draw the figures when the run ends (default on; --no-plots: data, metrics, logs and "
        "run.mcap only)",
    )
    p.add_argument(
        "--netns",
        action="store_true",
        help="run each process in its own network namespace with its own address (mesh profile, root, "
        "iproute2), so 'cut' faults cut real links",
    )
    _no_acl_option(p)
    _secrets_option(p, "default: new ones in the run folder's secrets/")
    _tls_option(p, "router profile, tls/127.0.0.1:PORT links")
    p.add_argument(
        "--bodies",
        choices=("sim", "cfemu", "hardware"),
        default="sim",
        help="who flies: simworld (default), emulated Crazyflies through the hardware bridge and cflib "
        "(cfemu), or the scenario's real Crazyflies ([hardware] section); cfemu and hardware run on the "
        "wall clock",
    )
    p.add_argument(
        "--cfemu-port", type=int, help="first UDP port of the emulated Crazyflies (default: free from 19850)"
    )
    _out_option(p, "run folder to write (must be new or empty; default runs/NAME-launch-TIME)")


def _launch(args: argparse.Namespace) -> int:
    from fcswarm.launcher.launch import LaunchOptions, launch

    s = _load(args, [f"controller.law={args.law}"] if args.law else [])
    options = LaunchOptions(
        clock=args.clock or ("lockstep" if args.bodies == "sim" else "wall"),
        bodies=args.bodies,
        cfemu_port=args.cfemu_port,
        profile=args.profile or ("router" if args.join else "mesh"),
        join=args.join,
        swarm=args.swarm,
        sign=args.sign,
        key_file=args.key_file,
        faults=args.faults,
        netns=args.netns,
        access=args.access,
        secrets_dir=args.secrets,
        tls=args.tls,
        plots=args.plots,
    )
    code, folder = launch(s, args.out, options)
    m = json.loads((folder / "metrics.json").read_text(encoding="utf-8"))
    _summary(m, folder)
    return code


def _add_compose(sub: _Subparsers, name: str) -> None:
    p = sub.add_parser(
        name,
        help="write a docker-compose file for the router profile (one service per process)",
        description="Write into a new folder docker-compose.yml (router profile: the eclipse/zenoh router "
        "image, its port published on the host, and one fcswarm service per process, all from one image "
        "built once from deploy/Dockerfile), the resolved scenario and plan.json. 'docker compose up' there "
        "runs the mission; 'fcswarm status FOLDER' and 'fcswarm estop FOLDER' reach it from the host through "
        "the published port; 'fcswarm collect FOLDER' then writes metrics and plots.",
    )
    _scenario_args(p)
    _out_option(p, "folder to write (must be new or empty; default runs/NAME-compose-TIME)")
    _no_acl_option(p)
    _tls_option(p, "between the services and the router")
    p.add_argument(
        "--clock", choices=("lockstep", "wall"), help="the run's clock (default lockstep; wall with cfemu)"
    )
    p.add_argument(
        "--bodies",
        choices=("sim", "cfemu"),
        default="sim",
        help="who flies: simworld (default), or emulated Crazyflies in a 'cfemu' service flown by the "
        "hardware bridges over cflib's udp:// link (wall clock)",
    )
    p.add_argument(
        "--publish",
        default="127.0.0.1:7447",
        metavar="HOST:PORT",
        help="where the host publishes the router's port (default 127.0.0.1:7447, this machine only)",
    )


def _compose(args: argparse.Namespace) -> int:
    from pathlib import Path

    from fcswarm.launcher.compose import compose, parse_publish

    if args.tls and not args.access:
        raise FcswarmError("--tls needs access control (drop --no-acl)")
    publish = parse_publish(args.publish)
    folder = compose(
        _load(args),
        args.out,
        Path.cwd(),
        access=args.access,
        tls=args.tls,
        clock=args.clock,
        publish=publish,
        bodies=args.bodies,
    )
    compose_file = folder / "docker-compose.yml"
    print(f"wrote {compose_file}; run 'docker compose up' there, then 'fcswarm collect {folder}'")
    return 0


def _add_keys(sub: _Subparsers, name: str) -> None:
    p = sub.add_parser(
        name,
        help="make a swarm key for MAVLink 2 signing, and per-process credentials and certificates",
        description="Write a new random swarm key (32 bytes as 64 hex digits, readable by its owner only) to "
        "FOLDER/swarm.key. Give it to every process with --key-file or $FCSWARM_SWARM_KEY; never put it in a "
        "scenario. With --scenario, also a password per process of a router-profile run (FOLDER/NAME.json, "
        "and the router's FOLDER/passwords.txt); with --tls, also a swarm CA and a certificate per process "
        "and for the router (CN = process name). Use the folder with 'fcswarm launch --secrets FOLDER' or "
        "'fcswarm router --secrets FOLDER'.",
    )
    _out_option(p, "folder to write swarm.key into (created if needed)", required=True)
    p.add_argument("--scenario", help="make credentials for the processes of this scenario")
    _overrides_option(p)
    _tls_option(p, "make the CA and the certificates too (needs --scenario)")
    p.add_argument(
        "--host",
        action="append",
        default=[],
        help="a host name or IP address the certificates are valid for (repeatable; default 127.0.0.1, "
        "localhost and router, the compose service)",
    )
    p.add_argument("--force", action="store_true", help="replace existing keys, credentials and certificates")


def _keys(args: argparse.Namespace) -> int:
    import re
    from pathlib import Path

    from fcswarm.protocol.wire import new_key, write_key

    folder = Path(args.out)
    path = folder / "swarm.key"
    if args.tls and not args.scenario:
        raise FcswarmError("--tls: certificates are made per process; name the run's --scenario")
    scenario = load(args.scenario, args.overrides) if args.scenario else None  # before writing anything
    if path.exists() and not args.force:
        raise FcswarmError(f"{path}: already exists; refusing to overwrite a swarm key (use --force)")
    written = [path]
    if scenario is not None:
        from fcswarm.security.acl import processes
        from fcswarm.security.credentials import DEFAULT_HOSTS, write_folder

        hosts = tuple(args.host) or DEFAULT_HOSTS
        bad = [h for h in hosts if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9.\-:]*", h)]
        if bad:
            raise FcswarmError(f"--host {bad[0]!r}: expected a host name or an IP address")
        written += write_folder(folder, processes(scenario), args.tls, hosts, args.force)
    try:
        folder.mkdir(parents=True, exist_ok=True, mode=0o700)
        write_key(path, new_key())
        if scenario is not None:  # the scenario's signer: for the process the operator names to serve it
            from fcswarm.security.operator import new_signer, write_signer

            written.append(write_signer(folder, new_signer()))
    except OSError as exc:
        raise FcswarmError(f"{path}: cannot write the key: {exc.strerror or exc}") from None
    print(f"wrote {path}" if len(written) == 1 else f"wrote {len(written)} files into {folder}")
    return 0


def _add_router(sub: _Subparsers, name: str) -> None:
    p = sub.add_parser(
        name,
        help="a Zenoh router for the router profile (a Python session in router mode; no zenohd needed)",
        description="Run a Zenoh router: multicast and gossip scouting off, listening on the given endpoint. "
        "Every process of a router-profile run is its client. It runs until SIGINT/SIGTERM, until the "
        "launcher that started it has gone, or, with --swarm, until every process of that swarm it has seen "
        "has been gone for 10 s.",
    )
    _listen_option(p)
    p.add_argument(
        "--swarm",
        help="declare the liveliness token alive/router under this swarm's prefix, and exit once the "
        "swarm has gone",
    )
    p.add_argument(
        "--scenario",
        help="the run's scenario: admit only its processes, each with the rights the graph gives it (ACL)",
    )
    _secrets_option(p, "passwords.txt; with --tls ca.pem, router.pem/.key")
    _tls_option(p, "a client needs a certificate of the swarm CA")
    _no_acl_option(p)
    _config_options(p)
    p.epilog = (
        "Without -l the router listens on tcp/127.0.0.1:7447, or, given -c, where the file says (a file that "
        "names no listen endpoint gets zenohd's default, tcp/[::]:7447 on every interface)."
    )


def _router(args: argparse.Namespace) -> int:
    """Route until SIGINT/SIGTERM, the death of the launcher that started it, or, told its ``--swarm``,
    until every process of the swarm it has seen has been gone for a while
    (:mod:`fcswarm.runtime.lifetime`)."""
    import signal
    import threading

    from fcswarm.protocol.keys import Keys, valid_swarm_name
    from fcswarm.runtime import bus
    from fcswarm.runtime.lifetime import SwarmWatch, tie

    tie()
    given = [e for item in args.listen for e in item.split(",") if e]
    # no -l: the -c file's endpoints (or Zenoh's router default), else loopback port 7447
    listen = given or (None if args.config else ["tcp/127.0.0.1:7447"])
    if args.swarm is not None and not valid_swarm_name(args.swarm):
        raise FcswarmError(f"--swarm {args.swarm!r}: use 1-64 letters, digits, '-' or '_'")
    entries: list[str] = []
    if args.access:
        from fcswarm.security.acl import access_control
        from fcswarm.security.credentials import router_entries

        if not (args.scenario and args.secrets and args.swarm):
            raise FcswarmError(
                "router: access control needs --scenario, --swarm and --secrets DIR (or --no-acl to run open)"
            )
        acl = access_control(load(args.scenario), args.swarm, cert_names=args.tls)
        entries = [*router_entries(args.secrets, tls=args.tls), f"access_control:{json.dumps(acl)}"]
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    conf = bus.config(listen, [], mode="router", base=args.config, entries=[*entries, *args.cfg])
    with bus.open_session(conf) as session:
        token = session.liveliness().declare_token(Keys(args.swarm).alive("router")) if args.swarm else None
        watch = SwarmWatch(session, args.swarm) if args.swarm else None
        access = (
            "open, no ACL" if not args.access else f"ACL of {args.scenario}" + (", mTLS" if args.tls else "")
        )
        print(
            f"fcswarm router listening on {_endpoints(conf.get_json('listen/endpoints'))} for swarm "
            f"{args.swarm or '(any)'} ({access})",
            flush=True,
        )
        if watch is None:
            stop.wait()
        elif (why := watch.wait(stop)) is not None:
            print(f"fcswarm router: {why}; exiting", flush=True)
        if token is not None:
            token.undeclare()  # type: ignore[no-untyped-call]
    return 0


def _endpoints(value: str) -> str:
    """A config's ``listen/endpoints`` (JSON) for a message: a list joined, Zenoh's per-mode default as is."""
    endpoints = json.loads(value)
    return ", ".join(endpoints) if isinstance(endpoints, list) else value


def _add_plan(sub: _Subparsers, name: str) -> None:
    p = sub.add_parser(
        name,
        help="prepare a run folder and print the command of every process (for deploy/spawn.sh)",
        description="Write the resolved scenario into a new run folder and print, one per line, "
        "'NAME<TAB>COMMAND' for the world, the planner and every agent of a mesh-profile lockstep run "
        "(--bodies hardware: one bridge per Crazyradio in the world's place, on the wall clock). "
        "Run them in any order, on one machine or several (loopback endpoints here); then 'fcswarm "
        "collect RUN_DIR' writes metrics and plots.",
    )
    _scenario_args(p)
    p.add_argument("--run-dir", required=True, help="the run folder to create (must be new or empty)")
    p.add_argument("--swarm", help="swarm name, the key prefix (default: derived from the folder)")
    p.add_argument(
        "--bodies",
        choices=("sim", "hardware"),
        default="sim",
        help="hardware: one bridge per Crazyradio of the [hardware] section in the world's place, on the "
        "wall clock (default sim: the world process, lockstep)",
    )
    p.add_argument(
        "--sign",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="sign every frame with a swarm key ($FCSWARM_SWARM_KEY, else a new one in RUN_DIR/secrets/), "
        "bound to a run drawn now (default on; --no-sign for loopback benchmarks only)",
    )
    _no_acl_option(p)


def _plan(args: argparse.Namespace) -> int:
    import shlex
    from pathlib import Path

    from fcswarm.config.scenario import to_toml
    from fcswarm.graph.topology import analyse
    from fcswarm.launcher.hwlaunch import prepare
    from fcswarm.launcher.launch import check_distributable
    from fcswarm.launcher.mesh import LAUNCHER, command, make_plan, write_plan
    from fcswarm.protocol.keys import PLANNER, swarm_name, valid_swarm_name
    from fcswarm.protocol.wire import Run, load_key, new_key, write_key
    from fcswarm.results.files import write_text
    from fcswarm.results.runfolder import new_folder
    from fcswarm.security.credentials import write_folder
    from fcswarm.security.operator import PRIVATE, PUBLIC, new_signer, write_signer

    s = _load(args).with_controller(acceleration_feedback="delayed")
    analyse(s)
    clock = "lockstep" if args.bodies == "sim" else "wall"
    s, _ = prepare(s, args.bodies, clock)
    check_distributable(s)
    folder = new_folder(args.run_dir, "unused")
    swarm = args.swarm or swarm_name(Path(folder).name)
    if not valid_swarm_name(swarm):
        raise FcswarmError(f"--swarm {swarm!r}: use 1-64 letters, digits, '-' or '_'")
    path = folder / "scenario.toml"
    write_text(path, to_toml(s))
    (folder / "logs").mkdir(exist_ok=True)
    plan = make_plan(s, monitored=False, bodies=args.bodies)
    run = Run.new() if args.sign else None
    secrets = folder / "secrets"
    if args.sign:  # the key, and the operator's scenario signer, which the planner serves with
        secrets.mkdir(mode=0o700, exist_ok=True)
        write_key(secrets / "swarm.key", load_key() or new_key())
        write_signer(secrets, new_signer())
    if args.access:  # each endpoint accepts the processes that dial it, and the operator's tools
        write_folder(secrets, [LAUNCHER, *plan.processes], dialers=plan.dialers())
    write_plan(folder, plan, swarm, clock, run)
    for name in plan.processes:
        line = command(
            plan,
            name,
            path,
            swarm,
            folder,
            clock,
            secrets / "swarm.key" if args.sign else None,
            secrets=secrets if args.access else None,
            bodies=args.bodies,
            operator_key=secrets / PUBLIC if args.sign else None,
            scenario_signer=secrets / PRIVATE if args.sign and name == PLANNER else None,
            run=run,
        )
        print(f"{name}\t{shlex.join(line)}")
    return 0


def _add_status(sub: _Subparsers, name: str) -> None:
    p = sub.add_parser(
        name,
        help="show the link table of every agent of a running swarm, live",
        description="Connect to the processes of a running swarm (from its run folder's plan.json) and show "
        "each agent's link table: per in-neighbour its state (live, stale, lost), sample age, rate, loss "
        "from sequence gaps, last sequence number and heartbeat age, plus the agent's mode and alarms. "
        "Redrawn every second until Ctrl-C or the swarm has gone; with --once, exit 0 if every link is live.",
    )
    _monitor_options(p)
    p.add_argument("--once", action="store_true", help="print one table once every agent's has arrived")
    p.add_argument("--timeout", type=float, default=10.0, help="--once: wait at most this long [s]")


def _status(args: argparse.Namespace) -> int:
    from pathlib import Path

    from fcswarm.launcher.monitor import status

    return status(Path(args.run_dir), args.connect, args.once, args.timeout, login=args.credentials)


def _add_estop(sub: _Subparsers, name: str) -> None:
    p = sub.add_parser(
        name,
        help="emergency stop: every process of a running swarm stops (bodies stop or land)",
        description="Publish an emergency stop (MAVLink COMMAND_LONG DO_FLIGHTTERMINATION) on the swarm's "
        "estop key, signed with the swarm key when the run signs, repeated until every process has gone. "
        "Exit 1 if some process is still alive after the timeout.",
    )
    _monitor_options(p)
    p.add_argument(
        "--reason", default="operator", help="operator (default), geofence, separation or watchdog"
    )
    _key_file_option(p, "$FCSWARM_SWARM_KEY, else the run folder's")
    p.add_argument(
        "--timeout", type=float, default=5.0, help="wait at most this long for the swarm to stop [s]"
    )


def _estop(args: argparse.Namespace) -> int:
    from pathlib import Path

    from fcswarm.launcher.monitor import estop

    return estop(
        Path(args.run_dir), args.reason, args.connect, args.key_file, args.timeout, login=args.credentials
    )


def _add_gcs(sub: _Subparsers, name: str) -> None:
    p = sub.add_parser(
        name,
        help="show a running swarm to a MAVLink ground station (QGroundControl, MAVProxy) over UDP",
        description="Forward every agent of a running swarm to a ground station as a MAVLink vehicle: its "
        "own system id, component MAV_COMP_ID_AUTOPILOT1, HEARTBEAT, LOCAL_POSITION_NED and "
        "GLOBAL_POSITION_INT about --origin, GPS_GLOBAL_ORIGIN and HOME_POSITION. A COMMAND_LONG NAV_LAND or "
        "DO_FLIGHTTERMINATION signed with the ground-station key (its passphrase is written to the run's "
        "secrets/gcs.passphrase; MAVProxy: 'signing key PASSPHRASE') stops the whole swarm; unsigned "
        "commands are ignored. Runs until the swarm has gone or Ctrl-C (docs/gcs.md).",
    )
    _monitor_options(p)
    p.add_argument(
        "--mavlink",
        default="udpout:127.0.0.1:14550",
        metavar="KIND:HOST:PORT",
        help="udpout:HOST:PORT sends to a listening ground station (default udpout:127.0.0.1:14550, "
        "where QGroundControl and MAVProxy listen); udpin:HOST:PORT listens for one",
    )
    p.add_argument(
        "--origin",
        metavar="LAT,LON,ALT",
        help="geodetic position of the local origin [deg, deg, m AMSL] (default 47.397742,8.545594,488)",
    )
    p.add_argument("--rate", type=float, default=10.0, help="position messages per agent per second")
    _key_file_option(p, "$FCSWARM_SWARM_KEY, else the run folder's")
    p.add_argument("--duration", type=float, help="stop forwarding after this long [s] (default: never)")


def _gcs(args: argparse.Namespace) -> int:
    from pathlib import Path

    from fcswarm.launcher.gcs import gcs

    return gcs(
        Path(args.run_dir),
        args.mavlink,
        args.origin,
        args.rate,
        args.connect,
        args.key_file,
        args.credentials,
        args.duration,
    )


def _add_view(sub: _Subparsers, name: str) -> None:
    p = sub.add_parser(
        name,
        help="watch a run in Foxglove: a finished one replayed, a running swarm live",
        description="Serve a run folder to Foxglove over its WebSocket protocol (needs the 'view' extra: "
        "pip install 'fcswarm[view]'): the 3-D scene (bodies, V with the planner's mode, the leaders' "
        "formation, obstacles), each body's pose, and for a finished run each agent's errors and the "
        "planner's s, with the topics and schemas of the run's run.mcap. A finished run (trajectory.npz) "
        "is replayed at --speed, over and over unless --once; the run folder of a running swarm is shown "
        "live, from the agents' shared states and the planner's reference, until the swarm has gone. In "
        "Foxglove: Open connection, Foxglove WebSocket, the URL printed (docs/gcs.md).",
    )
    p.add_argument("run_dir", help="a run folder: finished (replayed) or of a running swarm (live)")
    p.add_argument(
        "--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1: this machine)"
    )
    p.add_argument(
        "--port", type=int, default=8765, help="TCP port to listen on (default 8765, Foxglove's; 0: any free)"
    )
    p.add_argument(
        "--speed", type=float, default=1.0, help="replay at this many times mission time (default 1)"
    )
    p.add_argument("--once", action="store_true", help="replay once, then exit (default: loop)")
    p.add_argument("--duration", type=float, help="stop after this long [s of wall time] (default: never)")
    _connect_option(p, "live: endpoints to use instead of the plan's")
    _credentials_option(p, "live, router profile with ACL: log in with this file (default: the run's)")
    _key_file_option(p, "$FCSWARM_SWARM_KEY, else the run folder's")


def _view(args: argparse.Namespace) -> int:
    from pathlib import Path

    from fcswarm.launcher.view import view

    return view(
        Path(args.run_dir),
        args.host,
        args.port,
        args.speed,
        args.once,
        args.duration,
        args.connect,
        args.key_file,
        args.credentials,
    )


def _add_dialect(sub: _Subparsers, name: str) -> None:
    p = sub.add_parser(
        name,
        help="make fcswarm's MAVLink dialect available to pymavlink tools (mavlogdump.py --dialect fcswarm)",
        description="Copy fcswarm's generated MAVLink 2 dialect module into the installed pymavlink as "
        "dialect 'fcswarm', so that mavlogdump.py, MAVProxy and mavutil decode a run's run.tlog with "
        "'--dialect fcswarm', fcswarm's own messages included. Prints the installed module's path.",
    )
    p.add_argument("action", choices=("install",), help="install: copy the module (again if it changed)")


def _dialect(args: argparse.Namespace) -> int:
    from fcswarm.protocol.dialect import install

    print(install())
    return 0


def _add_collect(sub: _Subparsers, name: str) -> None:
    p = sub.add_parser(
        name,
        help="write metrics, plots and links.json of a run started with 'fcswarm plan'",
        description="Assemble the records of a run folder prepared by 'fcswarm plan' once its processes "
        "have exited. Exit 1 if the mission failed.",
    )
    p.add_argument("run_dir", help="the run folder")


def _collect(args: argparse.Namespace) -> int:
    from pathlib import Path

    from fcswarm.launcher.launch import collect
    from fcswarm.launcher.mesh import read_plan

    folder = Path(args.run_dir)
    plan = read_plan(folder)
    processes, swarm = plan["processes"], plan["swarm"]
    s = load(str(folder / "scenario.toml"))
    codes: dict[str, int | None] = {p: None for p in processes if p not in ("launcher", "router")}
    extra = {"profile": plan.get("profile", "mesh"), "clock": plan.get("clock", "lockstep")}
    code = collect(s, folder, processes, swarm, codes, extra=extra, served=plan["worlds"] or None)
    _summary(json.loads((folder / "metrics.json").read_text(encoding="utf-8")), folder)
    return code


_ROLES = {
    "agent": "one agent process: hears its in-neighbours, commands its body",
    "planner": "the planner process: the virtual leader, hears only the leaders",
    "world": "the world process: bodies and the leaders' range beams",
    "hwbridge": "the hardware bridge: the scenario's Crazyflies over cflib, in the world's place",
    "mocap": "the motion-capture adapter: [hardware.mocap]'s rigid bodies (Qualisys QTM real-time "
    "protocol) as each vehicle's pose, which its bridge forwards as external positions",
}


def _add_process(sub: _Subparsers, name: str) -> None:
    """One of the processes of a distributed run (``_ROLES``), as 'fcswarm launch' starts it."""
    text = _ROLES[name]
    p = sub.add_parser(name, help=text, description=text + ". Normally started by 'fcswarm launch'.")
    p.add_argument(
        "scenario",
        help="the resolved scenario file of the run, or 'swarm:' to fetch it from the running swarm",
    )
    if name == "agent":
        who = p.add_mutually_exclusive_group(required=True)
        who.add_argument("--name", help="the agent's name in the scenario")
        who.add_argument("--id", type=int, help="the agent's id in the scenario")
    if name == "hwbridge":
        p.add_argument(
            "--bridge",
            metavar="GROUP",
            help="drive only this bridge group of the [hardware] section (default one per Crazyradio: "
            "radio0, radio1, ...); the process is then world-GROUP. Without it, one bridge drives all",
        )
    if name == "mocap":
        p.add_argument(
            "--rate",
            type=int,
            default=100,
            metavar="HZ",
            help="frames per second asked of QTM (default 100; the bridges forward at hardware.mocap.rate)",
        )
    p.add_argument("--swarm", required=True, help="the run's swarm name (the key prefix)")
    _zenoh_options(p)
    p.add_argument("--links", type=int, default=0, help="links to wait for before starting")
    p.add_argument("--peers", default="", help="comma-separated processes whose liveliness to wait for")
    p.add_argument("--run-dir", required=True, help="the run folder (records and logs)")
    p.add_argument("--clock", choices=("lockstep", "wall"), default="lockstep")
    _key_file_option(p, "$FCSWARM_SWARM_KEY")
    p.add_argument(
        "--run",
        metavar="ID@STARTED",
        help="the run the swarm key signs for (needed with a key): frames are signed with a key derived "
        "from the swarm key, the swarm name and this run, so none verifies in another run",
    )
    p.add_argument("--faults", metavar="FILE", help="a fault file to apply to what this process receives")
    p.add_argument(
        "--operator-key",
        metavar="FILE",
        help="the operator's public key (secrets/operator.pub): with 'swarm:', take only a scenario the "
        "operator signed for this swarm (needed when frames are signed)",
    )
    p.add_argument(
        "--scenario-signer",
        metavar="FILE",
        help="the operator's private key (operator.key): this process serves the scenario to late "
        "joiners, signed (a deployment names one process; 'fcswarm launch' serves it itself)",
    )
    _credentials_option(
        p, "this process's credentials file (user/password, TLS certificates) for the router's ACL"
    )


def _process(args: argparse.Namespace) -> int:
    import logging
    from pathlib import Path

    from fcswarm.protocol.keys import (
        AGENT,
        MOCAP,
        MOCAP_SYSID,
        PLANNER,
        PLANNER_SYSID,
        WORLD,
        WORLD_SYSID,
        valid_swarm_name,
    )
    from fcswarm.runtime.lifetime import tie
    from fcswarm.runtime.node import Node, NodeOptions, parse_list
    from fcswarm.runtime.threads import profiled

    tie()  # started by 'fcswarm launch': end with it
    if not valid_swarm_name(args.swarm):
        raise FcswarmError(f"--swarm {args.swarm!r}: use 1-64 letters, digits, '-' or '_'")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    options = NodeOptions(
        scenario=args.scenario,
        swarm=args.swarm,
        listen=parse_list(args.listen),
        connect=parse_list(args.connect),
        links=args.links,
        run_dir=Path(args.run_dir),
        clock=args.clock,
        mode=args.mode,
        peers=parse_list([args.peers]),
        zenoh_config=args.config,
        zenoh_cfg=tuple(args.cfg),
        key_file=args.key_file,
        run=args.run,
        faults=args.faults,
        credentials=args.credentials,
        operator_key=args.operator_key,
        scenario_signer=args.scenario_signer,
    )
    if args.scenario == "swarm:":  # a late joiner: take the resolved scenario from the running swarm
        from fcswarm.results.files import write_text
        from fcswarm.runtime.node import fetch_scenario

        path = options.run_dir / f"scenario-{args.command}-{args.name or args.id or ''}.toml"
        path.parent.mkdir(parents=True, exist_ok=True)
        write_text(path, fetch_scenario(options))
        options = dataclasses.replace(options, scenario=str(path))
        args.scenario = str(path)
    if args.command == "agent":
        scenario = load(args.scenario)
        matches = [a for a in scenario.agents if a.name == args.name or a.id == args.id]
        if not matches:
            which = f"--name {args.name}" if args.name is not None else f"--id {args.id}"
            raise FcswarmError(f"{which}: no such agent in {args.scenario}")
        agent = matches[0]
        name, sysid = AGENT.format(agent.name), agent.id
    else:
        name, sysid = {"planner": (PLANNER, PLANNER_SYSID), "mocap": (MOCAP, MOCAP_SYSID)}.get(
            args.command, (WORLD, WORLD_SYSID)
        )
    if args.command == "mocap" and not 1 <= args.rate <= 1000:
        raise FcswarmError(f"--rate {args.rate}: QTM streams 1..1000 frames per second")
    if args.command == "hwbridge" and args.bridge is not None:
        from fcswarm.config.hardware import bridge_groups

        hardware = load(args.scenario).hardware
        groups = bridge_groups(hardware) if hardware is not None else {}
        if args.bridge not in groups:
            known = ", ".join(groups) or "none: the scenario lists no Crazyflies"
            raise FcswarmError(f"--bridge {args.bridge!r}: no such bridge group (groups: {known})")
        name = f"{WORLD}-{args.bridge}" if len(groups) > 1 else WORLD  # one group: the world, as planned
    if args.command in ("hwbridge", "mocap"):  # Crazyflies and cameras only know the wall clock
        options = dataclasses.replace(options, clock="wall")
        logging.getLogger("cflib").setLevel(logging.WARNING)  # cflib logs every packet step at INFO
    if args.command == "agent" and not 1 <= sysid <= 250:
        raise FcswarmError(f"agents ({agent.name}): id {sysid} cannot be a MAVLink system id (1..250)")
    node = Node(name, sysid, options)
    node.install_signal_handlers()
    try:
        node.open()
        with profiled(name):  # $FCSWARM_PROFILE: the main thread's profile, for the benchmark
            return _role(args, node, agent.name if args.command == "agent" else "")
    finally:
        node.close()


def _role(args: argparse.Namespace, node: Any, agent: str) -> int:
    """Run the process's role on its open node (``agent``: the agent's name, for an agent)."""
    if args.command == "agent":
        from agent.process import run as run_agent

        return run_agent(node, agent)
    if args.command == "planner":
        from planner.process import run as run_planner

        return run_planner(node)
    if args.command == "hwbridge":
        from hwbridge.process import run as run_bridge

        return run_bridge(node)
    if args.command == "mocap":
        from hwbridge.mocap import run as run_mocap

        return run_mocap(node, args.rate)
    from simworld.process import run as run_world

    return run_world(node)


def _add_cfemu(sub: _Subparsers, name: str) -> None:
    p = sub.add_parser(
        name,
        help="emulated Crazyflies (CRTP over UDP) for every agent of a scenario, until Ctrl-C",
        description="One emulated Crazyflie per agent on udp://127.0.0.1:BASE+i, answering cflib like the "
        "firmware (TOCs, parameters, log blocks, setpoints, high-level commander, watchdogs, emergency "
        "stop) and flying with simworld's bodies and multi-ranger. Latency and loss apply to streaming "
        "traffic only (log data, setpoints, pings).",
    )
    _scenario_args(p)
    p.add_argument(
        "--base-port", type=int, default=19850, help="UDP port of the first vehicle (default 19850)"
    )
    p.add_argument(
        "--host",
        default="127.0.0.1",
        help="address the vehicles listen on (default 127.0.0.1; 0.0.0.0 in a container of a compose run)",
    )
    p.add_argument("--latency", type=float, default=0.0, metavar="MS", help="added one-way latency [ms]")
    p.add_argument(
        "--loss", type=float, default=0.0, metavar="FRAC", help="fraction of streaming packets lost"
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the loss draws")


def _cfemu(args: argparse.Namespace) -> int:
    import signal
    import threading

    from fcswarm.runtime.lifetime import tie
    from simworld.cfemu.server import Emulator

    tie()  # started by 'fcswarm launch --bodies cfemu': end with it
    s = _load(args)
    if not 0 <= args.base_port <= 65535 - len(s.agents):
        raise FcswarmError(f"--base-port {args.base_port}: must leave room for {len(s.agents)} UDP ports")
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    emu = Emulator(s, args.base_port, args.latency / 1000.0, args.loss, args.seed, host=args.host)
    try:
        ports = emu.ports
        print(f"cfemu: {len(ports)} Crazyflies on udp://{args.host}:{ports[0]}..{ports[-1]}", flush=True)
        if emu.mocap is not None:
            print(f"cfemu: motion capture (QTM real-time protocol) on tcp://{args.host}:{emu.mocap.port}")
        emu.run(stop)
    finally:
        emu.close()
    return 0


def _add_bench(sub: _Subparsers, name: str) -> None:
    p = sub.add_parser(
        name,
        help="reference-runner throughput in agent-steps per second",
        description="Print the reference runner's agent-steps per second for generated swarms (leaders "
        "on a sphere, followers inside) in both acceleration-feedback modes, and how the cost grows with "
        "the number of edges.",
    )
    p.add_argument("--sizes", default="16,256,4096", help="swarm sizes (default 16,256,4096)")
    p.add_argument(
        "--neighbours",
        default="3,6,12",
        help="neighbour counts for the edge sweep at the largest size (default 3,6,12; '' to skip)",
    )
    p.add_argument(
        "--distributed",
        action="store_true",
        help="instead: launch experiment1 and paper-sim as processes and report real-time factor, bytes on "
        "the wire and CPU, next to the reference runner",
    )
    p.add_argument(
        "--wall",
        action="store_true",
        help="instead: generated swarms of 6, 16, 32 and 64 agent processes on the wall clock at 50 Hz: "
        "neighbour-state age, sense-to-act latency, missed ticks, CPU and memory",
    )
    p.add_argument(
        "--cfemu",
        action="store_true",
        help="instead: six emulated Crazyflies through cflib's udp:// driver: setpoints per second and "
        "sense-to-act latency of the bridge's cflib path",
    )
    p.add_argument(
        "--codec",
        action="store_true",
        help="instead: microseconds per frame to encode and decode the telemetry messages, fcswarm's "
        "precompiled framing next to pymavlink's message objects, unsigned and signed",
    )
    p.add_argument("--seconds", type=float, default=5.0, help="length of each --cfemu measurement [s]")
    _out_option(p, "where --distributed and --wall write run folders", default="runs/bench")


def _bench(args: argparse.Namespace) -> int:
    from simworld import bench

    if args.cfemu:
        from hwbridge.bench import cfemu_table

        if not 0 < args.seconds <= 600:
            raise FcswarmError(f"--seconds: must be in (0, 600], got {args.seconds}")
        for line in cfemu_table(args.seconds):
            print(line, flush=True)
        return 0
    if args.wall:
        stamp = time.strftime("%Y%m%d-%H%M%S")
        for line in bench.wall_table((6, 16, 32, 64), f"{args.out}/{stamp}"):
            print(line, flush=True)
        return 0
    if args.codec:
        for line in bench.codec_table():
            print(line, flush=True)
        return 0
    if args.distributed:
        stamp = time.strftime("%Y%m%d-%H%M%S")
        for line in bench.distributed_table(("experiment1", "paper-sim"), f"{args.out}/{stamp}"):
            print(line, flush=True)
        return 0
    try:
        sizes = tuple(int(x) for x in args.sizes.split(",") if x.strip())
        sweep = tuple(int(x) for x in args.neighbours.split(",") if x.strip())
    except ValueError:
        raise FcswarmError("--sizes and --neighbours take comma-separated whole numbers") from None
    if not sizes or min(sizes) < 2 or (sweep and min(sweep) < 3):
        raise FcswarmError("--sizes must be >= 2 agents and --neighbours >= 3")
    for line in bench.table(sizes, sweep, max(sizes)):
        print(line, flush=True)
    return 0


def _add_preflight(sub: _Subparsers, name: str) -> None:
    p = sub.add_parser(
        name,
        help="connect to every Crazyflie of a scenario and check it as the bridge does before take-off",
        description="Connect to every vehicle of the scenario's [hardware] section (or, with --bodies cfemu, "
        "to emulated ones this command starts), reset and wait for its estimator, and print one table: "
        "link and round trip, CRTP protocol version, decks found (and missing), battery, estimator, "
        "distance from its start, go or NO-GO; then each Crazyradio's packets per second against "
        "hardware.radio_budget. Nothing flies. Exit 1 when a vehicle would fail the arm check of "
        "'fcswarm launch --bodies hardware'.",
    )
    _scenario_args(p)
    p.add_argument(
        "--bodies",
        choices=("hardware", "cfemu"),
        default="hardware",
        help="the scenario's Crazyflies (default), or emulated ones started for the check",
    )


def _preflight(args: argparse.Namespace) -> int:
    from fcswarm.launcher.hwlaunch import emulated, free_udp_base
    from hwbridge.preflight import check, report

    s = _load(args)
    if args.bodies == "hardware":
        rows, radios = check(s)
        return report(rows, radios, sys.stdout)
    from simworld.cfemu.server import Emulator

    base = free_udp_base(len(s.agents))
    s = emulated(s, base)  # with motion capture, on a free port of the emulator's QTM
    with Emulator(s, base):  # stopped on every path
        rows, radios = check(s)
    return report(rows, radios, sys.stdout)


# Every command: its name (in the order of 'fcswarm --help'), the function that adds its parser, its handler.
_COMMANDS: tuple[tuple[str, _AddParser, _Handler], ...] = (
    ("scenarios", _add_scenarios, _scenarios),
    ("check", _add_check, _check),
    ("simulate", _add_simulate, _simulate),
    ("compare", _add_compare, _compare),
    ("sweep", _add_sweep, _sweep),
    ("bench", _add_bench, _bench),
    ("launch", _add_launch, _launch),
    ("plan", _add_plan, _plan),
    ("collect", _add_collect, _collect),
    ("agent", _add_process, _process),
    ("planner", _add_process, _process),
    ("world", _add_process, _process),
    ("hwbridge", _add_process, _process),
    ("mocap", _add_process, _process),
    ("status", _add_status, _status),
    ("estop", _add_estop, _estop),
    ("gcs", _add_gcs, _gcs),
    ("view", _add_view, _view),
    ("dialect", _add_dialect, _dialect),
    ("preflight", _add_preflight, _preflight),
    ("cfemu", _add_cfemu, _cfemu),
    ("compose", _add_compose, _compose),
    ("keys", _add_keys, _keys),
    ("router", _add_router, _router),
)


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
