"""The emulator's socket loop: one UDP socket per vehicle on 127.0.0.1 (base port + i; ``--host``), the
flight clock at the scenario's dt, the leaders' multi-rangers from simworld, and optional latency and loss.

Replies go to the address the request came from; log data goes to the vehicle's client, the address
of the last non-null packet (a scanner's lone 0xFF is answered but does not take the vehicle over).
Latency and loss apply to streaming traffic only — log data, setpoints (ports 3 and 7:0) and echo pings
— never to the connect sequence or parameters, which cflib does not retry over UDP.
"""

from __future__ import annotations

import contextlib
import heapq
import itertools
import logging
import selectors
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import replace

import numpy as np

from fcswarm.config.hardware import relative_positioning
from fcswarm.config.scenario import BEAM_DIRECTIONS, Agent, Beam, Scenario
from fcswarm.errors import FcswarmError
from simworld.cfemu import crtp
from simworld.cfemu.firmware import EXT_POSE, INVALID_RANGE, Firmware
from simworld.cfemu.qtm import QtmServer
from simworld.positioning import Estimator
from simworld.sensors import MultiRanger
from simworld.world import World

log = logging.getLogger(__name__)

DEFAULT_BASE_PORT = 19850
RANGER_BEAMS: tuple[Beam, ...] = tuple(BEAM_DIRECTIONS)  # type: ignore[arg-type]
RANGER_MAX = 4.0
"""VL53L1x range [m]; beyond it the deck reports an invalid reading."""


def streaming(datagram: bytes) -> bool:
    """Whether a datagram is streaming traffic (subject to injected latency and loss)."""
    if not datagram:
        return False
    port, channel = crtp.split_header(datagram[0])
    return (
        port == crtp.PORT_COMMANDER
        or (port == crtp.PORT_SETPOINT_GENERIC and channel == 0)
        or (port == crtp.PORT_LINK and channel == 0)
        or (port == crtp.PORT_LOG and channel == 2)
        or (port == crtp.PORT_LOCALIZATION and (channel == 0 or datagram[1:2] == bytes([EXT_POSE])))
    )


class Emulator:
    """Emulated Crazyflies for every agent of a scenario, each on its own UDP port, and, when the scenario's
    ``[hardware.mocap]`` is set, the motion-capture system that tracks them (an emulated QTM on its port,
    :mod:`simworld.cfemu.qtm`; ``mocap_port`` overrides it, 0 lets the OS pick): each vehicle's estimator
    then hears only the external positions it is sent.

    ``base_port`` 0 lets the OS pick each port (tests). ``latency`` [s] and ``loss`` (fraction) are
    applied to streaming traffic in both directions, seeded by ``seed``.
    """

    def __init__(
        self,
        s: Scenario,
        base_port: int = DEFAULT_BASE_PORT,
        latency: float = 0.0,
        loss: float = 0.0,
        seed: int = 0,
        clock: Callable[[], float] = time.monotonic,
        host: str = "127.0.0.1",
        mocap_port: int | None = None,
    ) -> None:
        """``host``: the address the vehicles' sockets bind (0.0.0.0 in a container, for the bridges'
        containers to reach them)."""
        if not 0.0 <= loss < 1.0:
            raise FcswarmError(f"--loss: must be a fraction in [0, 1), got {loss}")
        if latency < 0:
            raise FcswarmError(f"--latency: must be >= 0 ms, got {latency * 1000:g}")
        self.scenario = s
        self.host = host
        self.dt = s.bodies.dt
        self.names = tuple(a.name for a in s.agents)
        lag = s.bodies.acceleration_lag  # the inner loop of simworld's bodies (τ of eq. 1 + lag)
        self.vehicles = [_firmware(s, a, self.dt, lag) for a in s.agents]
        self.mocap: QtmServer | None = None
        self.leaders = [i for i, a in enumerate(s.agents) if a.role == "leader"]
        sensors = replace(s.sensors, beams=RANGER_BEAMS, range=min(s.sensors.range, RANGER_MAX), rate=10.0)
        self.ranger = MultiRanger(sensors, World.from_obstacles(s.obstacles), self.dt)
        self.latency, self.loss = latency, loss
        self.rng = np.random.default_rng(seed)
        self.clock = clock
        self.silenced: set[int] = set()
        self.clients: list[tuple[str, int] | None] = [None] * len(self.vehicles)
        self.sockets: list[socket.socket] = []
        self.lost_packets = 0
        self.overruns = 0
        self._queue: list[tuple[float, int, int, bool, bytes, tuple[str, int] | None]] = []
        self._seq = itertools.count()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        try:
            for i in range(len(self.vehicles)):
                sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                self.sockets.append(sock)
                sock.bind((host, 0 if base_port == 0 else base_port + i))
                sock.setblocking(False)
        except OSError as exc:
            self.close()
            port = base_port + len(self.sockets) - 1
            raise FcswarmError(
                f"--base-port {base_port}: cannot bind udp {host}:{port}: {exc.strerror}"
            ) from None
        mocap = s.hardware.mocap if s.hardware is not None else None
        if mocap is not None:
            try:
                self.mocap = QtmServer(
                    [_rigid_body(s, a) for a in s.agents],
                    [a.id for a in s.agents],
                    s.positioning,
                    self.dt,
                    host,
                    mocap.port if mocap_port is None else mocap_port,
                )
            except FcswarmError:
                self.close()
                raise

    @property
    def ports(self) -> list[int]:
        return [int(s.getsockname()[1]) for s in self.sockets]

    @property
    def uris(self) -> list[str]:
        host = "127.0.0.1" if self.host == "0.0.0.0" else self.host  # where a local client reaches it
        return [f"udp://{host}:{p}" for p in self.ports]

    def vehicle(self, name: str) -> Firmware:
        return self.vehicles[self.names.index(name)]

    def silence(self, name: str, silent: bool = True) -> None:
        """Make a vehicle stop answering (a Crazyflie out of radio range or with a flat battery)."""
        i = self.names.index(name)
        with self._lock:
            (self.silenced.add if silent else self.silenced.discard)(i)

    # -- lifecycle -------------------------------------------------------------------------------

    def start(self) -> Emulator:
        self._thread = threading.Thread(target=self.run, name="cfemu", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
        self.close()

    def close(self) -> None:
        for sock in self.sockets:
            sock.close()
        if self.mocap is not None:
            self.mocap.close()

    def __enter__(self) -> Emulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- the loop --------------------------------------------------------------------------------

    def run(self, stop: threading.Event | None = None) -> None:
        """Serve until ``stop`` (or :meth:`stop`) is set."""
        stop = stop or self._stop
        selector = selectors.DefaultSelector()
        for i, sock in enumerate(self.sockets):
            selector.register(sock, selectors.EVENT_READ, i)
        start = self.clock()
        self.start_time = start
        k = 0
        every_range = max(1, round(0.1 / self.dt))
        try:
            while not stop.is_set() and not self._stop.is_set():
                now = self.clock() - start
                next_tick = (k + 1) * self.dt
                wake = min([next_tick, *(q[0] for q in self._queue[:1])])
                for key, _ in selector.select(max(0.0, min(0.05, wake - now))):
                    self._receive(key.data, self.clock() - start)
                now = self.clock() - start
                self._flush(now)
                if now >= next_tick:
                    behind = now - next_tick
                    if behind > 0.2:  # the machine stalled: skip ticks rather than race to catch up
                        self.overruns += 1
                        k += int(behind / self.dt)
                    k += 1
                    self._tick(k * self.dt, k % every_range == 0)
        finally:
            selector.close()

    def _receive(self, i: int, now: float) -> None:
        sock = self.sockets[i]
        while True:
            try:
                data, addr = sock.recvfrom(256)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # e.g. ICMP port unreachable from a client that went away
                return
            with self._lock:
                if i in self.silenced:
                    continue
            if streaming(data) and (self.latency or self.loss):
                self._delay(now, i, True, data, addr)
            else:
                self._deliver(i, data, addr, now)

    def _deliver(self, i: int, data: bytes, addr: tuple[str, int], now: float) -> None:
        if not (crtp.is_null(data[0]) and len(data) == 1):
            self.clients[i] = addr
        for reply in self.vehicles[i].handle(data, now):
            self._send(i, reply, addr, now)

    def _send(self, i: int, data: bytes, addr: tuple[str, int] | None, now: float) -> None:
        if streaming(data) and (self.latency or self.loss) and addr is not None:
            self._delay(now, i, False, data, addr)
        else:
            self._sendto(i, data, addr)

    def _sendto(self, i: int, data: bytes, addr: tuple[str, int] | None) -> None:
        if addr is None:
            return
        with contextlib.suppress(OSError):  # the client is gone; the firmware's watchdog will act
            self.sockets[i].sendto(data, addr)

    def _delay(self, now: float, i: int, incoming: bool, data: bytes, addr: tuple[str, int] | None) -> None:
        if self.loss and self.rng.random() < self.loss:
            self.lost_packets += 1
            return
        heapq.heappush(self._queue, (now + self.latency, next(self._seq), i, incoming, data, addr))

    def _flush(self, now: float) -> None:
        while self._queue and self._queue[0][0] <= now:
            _, _, i, incoming, data, addr = heapq.heappop(self._queue)
            if incoming and addr is not None:
                self._deliver(i, data, addr, now)
            else:
                self._sendto(i, data, addr)

    def _tick(self, t: float, sense: bool) -> None:
        for v in self.vehicles:
            v.step(t)
        if self.mocap is not None:  # the cameras see where the vehicles are
            self.mocap.capture(t, np.array([v.p for v in self.vehicles]))
        if sense and self.leaders:
            positions = np.array([self.vehicles[i].p for i in self.leaders])
            for i, readings in zip(self.leaders, self.ranger.read(positions), strict=True):
                self.vehicles[i].ranges = _millimetres(readings, float(self.vehicles[i].p[2]))
        for i, v in enumerate(self.vehicles):
            with self._lock:
                if i in self.silenced:
                    continue
            for packet in v.log_packets(t):
                self._send(i, packet, self.clients[i], t)


def _firmware(s: Scenario, a: Agent, dt: float, lag: float) -> Firmware:
    """Agent ``a``'s emulated Crazyflie, standing at its start, with the decks its [hardware] entry lists:
    a multi-ranger as listed (without an entry, every leader has one: the planner's beams come from
    them), a Flow deck alone making its estimate relative; with motion capture its estimate comes from
    the external positions it is sent, and its error is the tracking system's. Its Kalman position variance
    settles at the positioning model's error variance (white noise² + bias², at least 10⁻⁴ m²)."""
    v = s.hardware.vehicle(a.name) if s.hardware is not None else None
    tracked = s.hardware is not None and s.hardware.mocap is not None  # its error is the mocap's
    fw = Firmware(
        (a.position[0], a.position[1], 0.0) if a.position else (0.0, 0.0, 0.0),
        dt,
        lag,
        multiranger="multiranger" in v.decks if v is not None else a.role == "leader",
        estimator=None if tracked else Estimator(s.positioning, [a.id], dt),
        decks=v.decks if v is not None else (),
        relative=v is not None and relative_positioning(v, s.hardware),
        external=tracked,
    )
    if not tracked:  # the filter's belief settles at its source's error: a Loco deck's stays above 0.001 m²
        m = s.positioning
        fw.variance = fw.variance_floor = max(fw.variance_floor, m.position_noise**2 + m.bias**2)
    return fw


def _rigid_body(s: Scenario, a: Agent) -> str:
    v = s.hardware.vehicle(a.name) if s.hardware is not None else None
    return v.rigid_body if v is not None else a.name


def _millimetres(readings: dict[str, float | None], height: float) -> dict[str, int]:
    """A multi-ranger's readings [m] as the deck reports them: uint16 mm, invalid as 32767. The z-ranger
    (down) also sees the floor."""
    out = {}
    for beam, r in readings.items():
        if beam == "down":
            r = height if r is None else min(r, height)
            beam = "zrange"
        out[beam] = INVALID_RANGE if r is None or r > RANGER_MAX else min(int(r * 1000), 65535)
    return out
