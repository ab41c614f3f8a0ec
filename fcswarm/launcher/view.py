"""``fcswarm view``: a run, live, in Foxglove (``docs/gcs.md`` §7).

A Foxglove WebSocket server (the ``foxglove-sdk`` package, the ``view`` extra) on loopback by default;
Foxglove connects to it with "Open connection", ``ws://127.0.0.1:8765``. Its topics and schemas are
those of the run's ``run.mcap`` (:mod:`fcswarm.results.foxglove`), so one layout serves both.

- A finished run folder (``trajectory.npz``): replayed at ``speed`` times mission time, over and over
  (``once``: a single pass), with every topic of ``run.mcap``.
- The run folder of a running swarm (``plan.json``, no trajectory yet): live, through an operator's
  session as ``fcswarm status`` and ``fcswarm gcs`` open it. The bodies are where their agents' shared
  states say (``agent/<name>/state``), V where the planner's reference says, with the mode of its
  ``planner/scale``; every frame is checked as the processes check it (signatures included). The errors
  topics stay empty: no process publishes ξ_i.

``/obstacles`` is sent again to every client that subscribes to it, so a viewer that connects late still
sees the boxes. Nothing here takes part in control.
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from fcswarm.config.scenario import Scenario, load
from fcswarm.errors import FcswarmError
from fcswarm.protocol.keys import PLANNER_SYSID
from fcswarm.results import foxglove as fox

DEFAULT_PORT = 8765
"""Foxglove's default WebSocket port."""
LIVE_RATE = 10.0
"""Scene updates per second of a live view (``run.mcap``'s rate)."""


class Server:
    """A Foxglove WebSocket server, a channel per topic of a run (:func:`fcswarm.results.foxglove.topics`)."""

    def __init__(self, s: Scenario, names: list[str], host: str, port: int) -> None:
        try:
            import foxglove  # the view extra: only this command loads it
        except ImportError as exc:
            raise FcswarmError(
                "fcswarm view needs the foxglove-sdk package: pip install 'fcswarm[view]'"
            ) from exc
        self.s = s
        schemas = {
            name: foxglove.Schema(name=name, encoding="jsonschema", data=json.dumps(schema).encode())
            for name, schema in fox.SCHEMAS.items()
        }
        self.channels = {
            topic: foxglove.Channel(topic, schema=schemas[schema], message_encoding="json")
            for topic, schema in fox.topics(names).items()
        }
        self.now = 0.0
        """Mission time of the newest messages [s]."""

        view = self

        from foxglove.websocket import ServerListener

        class Listener(ServerListener):  # a late subscriber still gets the boxes
            def on_subscribe(self, client: Any, channel: Any) -> None:
                if channel.topic == "/obstacles":
                    view.log("/obstacles", view.now, fox.obstacles_message(view.s, view.now))

        try:
            self.server = foxglove.start_server(
                name=f"fcswarm {s.name}", host=host, port=port, server_listener=Listener()
            )
        except Exception as exc:  # the SDK raises its own error types for a port in use or a bad host
            raise FcswarmError(f"--host {host} --port {port}: cannot listen: {exc}") from exc
        self.url = f"ws://{host}:{self.server.port}"

    def log(self, topic: str, t: float, message: dict[str, Any]) -> None:
        self.channels[topic].log(message, log_time=max(0, round(t * 1e9)))

    def close(self) -> None:
        self.server.stop()


def view(
    folder: Path,
    host: str = "127.0.0.1",
    port: int = DEFAULT_PORT,
    speed: float = 1.0,
    once: bool = False,
    duration: float | None = None,
    endpoints: list[str] | None = None,
    key_file: str | None = None,
    login: str | None = None,
    out: TextIO | None = None,
) -> int:
    """Serve run folder ``folder`` to Foxglove until the replay (``once``) or the swarm ends, Ctrl-C, or
    ``duration`` s of wall time."""
    out = out or sys.stdout
    if not (math.isfinite(speed) and 0.01 <= speed <= 100.0):
        raise FcswarmError(f"--speed {speed:g}: expected 0.01 to 100 (times mission time)")
    if duration is not None and not (math.isfinite(duration) and duration > 0):
        raise FcswarmError(f"--duration {duration:g}: expected a positive number of seconds")
    if not (folder / "scenario.toml").exists():
        raise FcswarmError(f"{folder}: no scenario.toml (not a run folder?)")
    recorded = folder / "trajectory.npz"
    if not recorded.exists() and not (folder / "plan.json").exists():
        raise FcswarmError(
            f"{folder}: neither a finished run (trajectory.npz) nor a running swarm (plan.json)"
        )
    s = load(str(folder / "scenario.toml"))
    tr = _recorded(recorded) if recorded.exists() else None
    names = list(tr.names) if tr is not None else [a.name for a in s.agents]
    what = "replaying the run" if tr is not None else "live from the running swarm"
    until = math.inf if duration is None else time.monotonic() + duration
    server = Server(s, names, host, port)
    try:
        print(f"fcswarm view: {what} {folder.name}; in Foxglove open {server.url}", file=out, flush=True)
        if tr is not None:
            _replay(server, s, tr, speed, once, until)
        else:
            _live(server, s, folder, until, endpoints, key_file, login, out)
    except KeyboardInterrupt:
        pass
    finally:
        server.close()
    return 0


def _recorded(path: Path) -> Any:
    """The run's trajectory, or a one-line error naming what is wrong with the file."""
    import zipfile

    from fcswarm.results.trajectory import Trajectory

    try:
        tr = Trajectory.load(path)
    except (OSError, EOFError, KeyError, ValueError, zipfile.BadZipFile) as exc:
        raise FcswarmError(f"{path}: not a readable trajectory ({type(exc).__name__}: {exc})") from exc
    if len(tr.t) == 0:
        raise FcswarmError(f"{path}: the run recorded no tick")
    return tr


def _replay(server: Server, s: Scenario, tr: Any, speed: float, once: bool, until: float) -> None:
    ks = fox.samples(tr)
    t0 = float(tr.t[0])
    while True:
        start = time.monotonic()
        server.now = t0
        server.log("/obstacles", t0, fox.obstacles_message(s, t0))
        for k in ks:
            t = float(tr.t[k])
            wait = start + (t - t0) / speed - time.monotonic()
            if start + (t - t0) / speed > until:
                return
            if wait > 0:
                time.sleep(wait)
            server.now = t
            for topic, message in fox.messages(s, tr, int(k)):
                server.log(topic, t, message)
        if once:
            return
        time.sleep(min(1.0, max(0.0, until - time.monotonic())))  # a pause before the run starts again


def _live(
    server: Server,
    s: Scenario,
    folder: Path,
    until: float,
    endpoints: list[str] | None,
    key_file: str | None,
    login: str | None,
    out: TextIO,
) -> None:
    from fcswarm.launcher.monitor import Watch, run_secret

    names = [a.name for a in s.agents]
    is_leader = [a.role == "leader" for a in s.agents]
    with Watch(folder, endpoints, login) as w:
        states = {n: w.keys.agent_state(n) for n in names}
        kinds = dict.fromkeys(states.values(), "agent_state") | {
            w.keys.reference: "reference",
            w.keys.scale: "scale",
        }
        senders = {states[a.name]: a.id for a in s.agents}
        senders |= {w.keys.reference: PLANNER_SYSID, w.keys.scale: PLANNER_SYSID}
        heard = w.follow(kinds, run_secret(folder, key_file), senders)
        seen_alive = False
        shown: dict[str, float] = {}  # the time of each agent's newest state sent
        tick = time.monotonic()
        while time.monotonic() < until:
            with w.cond:
                got = {n: heard[k] for n, k in states.items() if k in heard}
                ref, scale = heard.get(w.keys.reference), heard.get(w.keys.scale)
                alive = bool(w.alive)
            seen_alive = seen_alive or alive
            if seen_alive and not alive:
                print("fcswarm view: the swarm has gone", file=out, flush=True)
                return
            fresh = [n for n in names if n in got and shown.get(n) != got[n].t]
            if len(got) == len(names) and fresh:  # every body placed at least once, and news
                if not shown:
                    print(f"fcswarm view: hearing all {len(names)} agents", file=out, flush=True)
                t = max(x.t for x in got.values())
                server.now = t
                p = np.array([got[n].p for n in names])
                mode = scale.mode if scale is not None else "constant"
                p_v = ref.p if ref is not None else None
                server.log("/scene", t, fox.scene_message(t, names, is_leader, p, p_v, mode, s.bodies.radius))
                for n in fresh:
                    server.log(f"/agents/{n}/pose", got[n].t, fox.pose_message(got[n].t, got[n].p))
                    shown[n] = got[n].t
                if ref is not None and scale is not None:  # at the planner's own time: the agents'
                    # newest states may be a tick ahead of it (lockstep's forecasts, docs/theory.md §9)
                    server.log("/planner", scale.t, fox.planner_message(mode, scale.scale, ref.v))
            tick += 1.0 / LIVE_RATE
            time.sleep(max(0.0, tick - time.monotonic()))
