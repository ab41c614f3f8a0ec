"""Fixtures of the hardware tests: emulated Crazyflies on OS-picked loopback UDP ports, a scenario whose
[hardware] section points at them, and the bridge process run in a thread on its own Zenoh session with
a test session that plays the agents (publishes their commands, hears the bodies)."""

from __future__ import annotations

import dataclasses
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import msgpack
import pytest

pytest.importorskip("cflib")

from fcswarm.config.hardware import Crazyflie, Hardware
from fcswarm.config.scenario import Scenario, load, to_toml
from fcswarm.protocol import frames
from fcswarm.protocol.keys import WORLD, Keys
from fcswarm.protocol.wire import Decoder, Encoder, message_id
from fcswarm.runtime import bus
from fcswarm.runtime.node import Node, NodeOptions
from simworld.cfemu.server import Emulator


def wait_for(condition: Callable[[], bool], timeout: float, step: float = 0.02) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(step)
    return condition()


def with_uris(s: Scenario, uris: list[str], **hw: Any) -> Scenario:
    vehicles = tuple(Crazyflie(a.name, uri) for a, uri in zip(s.agents, uris, strict=True))
    return s.replace(hardware=dataclasses.replace(s.hardware or Hardware(), vehicles=vehicles, **hw))


@pytest.fixture
def experiment1() -> Scenario:
    return load("experiment1")


@pytest.fixture
def emulator(experiment1: Scenario) -> Iterator[Emulator]:
    emu = Emulator(experiment1, base_port=0).start()
    try:
        yield emu
    finally:
        emu.stop()


class Flight:
    """The bridge process (in a thread) and a test session on the same swarm keys."""

    def __init__(
        self,
        s: Scenario,
        tmp: Path,
        name: str = WORLD,
        swarm: str | None = None,
        connect: tuple[str, ...] = (),
    ) -> None:
        """``name``: the bridge process (``world-<group>`` for one of several); ``swarm`` and
        ``connect``: another flight's swarm and endpoint, to fly two bridges of one swarm."""
        self.s = s
        self.keys = Keys(swarm or f"hwtest-{id(self) % 100000}")
        tmp.mkdir(parents=True, exist_ok=True)
        path = tmp / "scenario.toml"
        path.write_text(to_toml(s), encoding="utf-8")
        port = bus.free_port()
        options = NodeOptions(
            scenario=str(path),
            swarm=self.keys.swarm,
            listen=(bus.endpoint(port),),
            connect=connect,
            links=len(connect),
            run_dir=tmp,
            clock="wall",
        )
        self.endpoint = bus.endpoint(port)
        self.node = Node(name, 252, options)
        self.decoder = Decoder()
        self.states: dict[str, Any] = {}
        self.ranges: dict[str, dict[str, Any]] = {}
        self.health: dict[str, dict[str, Any]] = {}
        self.cond = threading.Condition()
        self.closed = False
        self.put_lock = threading.Lock()
        self.code: int | None = None
        self.error: BaseException | None = None
        self.node.open()
        self.session = bus.open_session(bus.config([], [bus.endpoint(port)]))
        for a in s.agents:
            self.session.declare_subscriber(self.keys.body_state(a.name), self._on_body)
            self.session.declare_subscriber(self.keys.body_health(a.name), self._on_health)
        self.encoders = {a.name: Encoder(a.id) for a in s.agents}
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        from hwbridge.process import run

        try:
            self.code = run(self.node)
        except BaseException as exc:
            self.error = exc
        finally:
            self.node.close()

    def _on_body(self, sample: Any) -> None:
        """A vehicle's sample: its state, then the frames it carries (wire.CARRIES), of which the ranges."""
        name = str(sample.key_expr).split("/")[-2]
        for frame in frames.split(sample.payload.to_bytes()) or []:
            msgid = frames.message_id(frame)
            if msgid == message_id("body_state"):
                state = self.decoder.decode(self.keys.body_state(name), "body_state", frame)
                with self.cond:
                    self.states[name] = state
                    self.cond.notify_all()
            elif msgid == message_id("body_range"):
                r = self.decoder.decode(self.keys.body_range(name), "body_range", frame)
                with self.cond:
                    self.ranges.setdefault(name, {})[r.beam] = r.distance

    def _on_health(self, sample: Any) -> None:
        name = str(sample.key_expr).split("/")[-2]
        with self.cond:
            self.health[name] = msgpack.unpackb(sample.payload.to_bytes(), raw=False)

    def start(self) -> Flight:
        self.thread.start()
        return self

    def state(self, name: str) -> Any:
        with self.cond:
            return self.states.get(name)

    def command(self, name: str, t: float, u: Any) -> None:
        key = self.keys.agent_command(name)
        with self.put_lock:  # not after stop() has closed the session (an agent helper may still run)
            if not self.closed:
                self.session.put(key, self.encoders[name].command(key, t, u, self.encoders[name].sysid))

    def estop(self) -> None:
        self.session.put(self.keys.estop, Encoder(253).estop(self.keys.estop, 0.0))

    def mission_time(self) -> float:
        """The newest body tick's time [s] (the bridge's mission clock)."""
        with self.cond:
            return max((x.t for x in self.states.values()), default=-1.0)

    def stop(self) -> None:
        self.node.stop.set()
        with self.node.mail.cond:
            self.node.mail.cond.notify_all()
        self.thread.join(30.0)
        with self.put_lock:
            if not self.closed:
                self.closed = True
                self.session.close()


@pytest.fixture
def flight(tmp_path: Path, emulator: Emulator) -> Iterator[Callable[[Scenario], Flight]]:
    """Flights against ``emulator``; each stops (lands, closes its links) before the emulator does."""
    flights: list[Flight] = []

    def make(s: Scenario, **kw: Any) -> Flight:
        flights.append(Flight(s, tmp_path / f"run{len(flights)}", **kw))
        return flights[-1]

    try:
        yield make
    finally:
        for f in flights:
            f.stop()
