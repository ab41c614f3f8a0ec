"""``fcswarm preflight``: every Crazyflie of a scenario connected and checked as the bridge checks it before
take-off, without flying, as one table (deploy/hardware.md).

Each vehicle is connected and configured as :class:`hwbridge.bridge.Bridge` does it (the estimator is
reset), given up to 10 s to converge, and judged by the bridge's own arm check
(:meth:`~hwbridge.bridge.Bridge.problems`), so what preflight passes the flight's arm check passes too.
The table adds what the bridge knows but does not judge: the link's round trip, the CRTP protocol version,
the decks found. Below it each Crazyradio's packet load against ``hardware.radio_budget``. Exit 0 when
every vehicle is a go, 1 when any is not.
"""

from __future__ import annotations

import asyncio
import logging
import math
import threading
import time
from dataclasses import astuple, dataclass
from typing import Any, TextIO

from fcswarm.config.hardware import DECKS, radio_loads, relative_positioning
from fcswarm.config.scenario import Scenario
from fcswarm.errors import FcswarmError
from hwbridge.bridge import Bridge

LATENCY_WAIT = 2.0
"""How long [s] preflight waits for cflib's first link round trip after the estimators settled."""


@dataclass
class Row:
    vehicle: str
    uri: str
    link: str
    protocol: str
    decks: str
    battery: str
    estimator: str
    start: str
    problems: list[str]

    @property
    def verdict(self) -> str:
        return "go" if not self.problems else "NO-GO"


COLUMNS = ("vehicle", "uri", "link", "protocol", "decks", "battery", "estimator", "start", "verdict")


def check(s: Scenario, stop: threading.Event | None = None) -> tuple[list[Row], list[str]]:
    """Connect to every vehicle of ``s``, check it, disconnect: a row per vehicle and a line per radio."""
    stop = stop or threading.Event()
    logging.getLogger("cflib").setLevel(logging.CRITICAL)  # a refused link is its row's, not a traceback
    bridge = Bridge(s)
    tracking = Tracking(bridge) if bridge.hw.mocap is not None else None
    try:
        failed = bridge.connect_each()
        connected = [n for n in bridge.vehicles if n not in failed]
        bridge.settle(stop, connected)
        deadline = time.monotonic() + LATENCY_WAIT
        while (
            any(math.isnan(bridge.vehicles[n].latency_ms) for n in connected) and time.monotonic() < deadline
        ):
            stop.wait(0.05)
        rows = [
            _unreachable(name, bridge.vehicles[name].uri, failed[name])
            if name in failed
            else _row(bridge, name)
            for name in bridge.vehicles
        ]
    finally:
        if tracking is not None:
            tracking.close()
        bridge.close()
    leaders = {a.name for a in s.leaders}
    assert s.hardware is not None
    radios = [
        f"{radio}: {n} Crazyflies, {up:.0f} packets/s up and {down:.0f} down of the "
        f"{s.hardware.radio_budget:.0f} one Crazyradio carries"
        + (
            ""
            if max(up, down) <= s.hardware.radio_budget
            else "; OVER BUDGET: lower the rates or add a radio"
        )
        for radio, (up, down, n) in radio_loads(s.hardware, leaders).items()
    ]
    lines = radios or ["no Crazyradio: every link is udp:// (emulated Crazyflies), no radio budget"]
    return rows, lines + ([tracking.summary()] if tracking is not None else [])


class Tracking:
    """Motion capture during preflight: this process reads the tracking system itself (the bridge will
    hear ``fcswarm mocap`` on the swarm's keys) and forwards each pose straight to its vehicle, as the
    bridge does, so the estimators converge on the poses they will fly with."""

    def __init__(self, bridge: Bridge) -> None:
        from hwbridge.extpos import Forwarder
        from hwbridge.mocap import stream

        mocap = bridge.hw.mocap
        assert mocap is not None
        self.where = f"{mocap.system} at {mocap.host}:{mocap.port}"
        self.forwarder = Forwarder(bridge.vehicles, mocap)
        self.error: str | None = None
        self.poses: Any = None
        self._stop = threading.Event()
        wanted = {n: v.rigid_body for n in bridge.vehicles if (v := bridge.hw.vehicle(n)) is not None}

        def emit(agent: str, t: float, p: Any, q: Any) -> None:
            self.forwarder.forward(agent, p, q)

        def run() -> None:
            try:
                asyncio.run(stream(mocap, wanted, emit, self._stop, on_streaming=self._streaming))
            except FcswarmError as exc:
                self.error = str(exc)

        self._thread = threading.Thread(target=run, name="preflight-mocap", daemon=True)
        self._thread.start()

    def _streaming(self, poses: Any) -> None:
        self.poses = poses

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)

    def summary(self) -> str:
        """One line: what the tracking system gave, or why it gave nothing."""
        if self.error is not None:
            return f"motion capture ({self.where}): {self.error}"
        if self.poses is None:
            return f"motion capture ({self.where}): no frame streamed"
        p = self.poses
        return (
            f"motion capture ({self.where}): {len(p.bodies)} rigid bodies, {p.frames} frames, "
            f"{p.lost} poses lost"
        )


def _unreachable(name: str, uri: str, why: str) -> Row:
    return Row(name, uri, "FAILED", "-", "-", "-", "-", "-", [why])


def _row(bridge: Bridge, name: str) -> Row:
    v = bridge.vehicles[name]
    s = v.snapshot()
    problems = bridge.problems(name)
    link = "ok" if math.isnan(v.latency_ms) else f"ok, {v.latency_ms:.1f} ms"
    required = bridge.decks.get(name, [])
    found = [d for d in DECKS if v.deck_found(d)]
    decks = ", ".join(found) or "none"
    missing = [d for d in required if d not in found]
    if missing:
        decks += f"; MISSING {', '.join(missing)}"
    battery = "-" if math.isnan(s.vbat) else f"{s.vbat:.2f} V"
    if math.isnan(s.variance):
        estimator = "no variance logged"
    else:
        estimator = f"{'converged' if bridge.converged(s) else 'NOT converged'} ({s.variance:.1e} m²)"
    start = bridge.starts.get(name)
    where = "-" if start is None or s.state_count == 0 else f"{math.dist(s.p[:2], start[:2]):.2f} m off"
    if (
        start is not None
        and (v_hw := bridge.hw.vehicle(name)) is not None
        and relative_positioning(v_hw, bridge.hw)
    ):
        where += " (relative)"  # a Flow deck: its estimate starts at the start (docs/crazyflie.md §1.5)
    return Row(name, v.uri, link, _protocol(v.cf), decks, battery, estimator, where, problems)


def _protocol(cf: Any) -> str:
    try:
        return str(cf.platform.get_protocol_version())
    except Exception:  # an old firmware that does not answer the platform query
        return "?"


def report(rows: list[Row], radios: list[str], out: TextIO) -> int:
    """Print the table, each radio's load and every problem; 0 when every vehicle is a go."""
    cells = [COLUMNS] + [(*astuple(r)[:-1], r.verdict) for r in rows]  # every field but the problems
    widths = [max(len(row[k]) for row in cells) for k in range(len(COLUMNS))]
    for k, row in enumerate(cells):
        print("  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)).rstrip(), file=out)
        if k == 0:
            print("  ".join("-" * w for w in widths), file=out)
    for line in radios:
        print(line, file=out)
    problems = [p for r in rows for p in r.problems]
    for p in problems:
        print(f"NO-GO {p}", file=out)
    go = sum(r.verdict == "go" for r in rows)
    print(f"preflight: {go} of {len(rows)} vehicles ready to fly", file=out)
    return 0 if not problems else 1
