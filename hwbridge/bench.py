"""``fcswarm bench --cfemu``: what the bridge's cflib path carries, measured against the emulator.

Six Crazyflies (experiment1's) are emulated in this process and connected through cflib's ``udp://``
driver with the bridge's own log blocks (hardware defaults: state 50 Hz, ranges
10 Hz on leaders). Two figures:

* sense-to-act: each state sample, on arrival in cflib's callback, is answered at once by a full-state
  setpoint that carries the sample's vehicle timestamp (in its yaw-rate field); the emulator takes the
  time from emitting that sample to receiving the setpoint — log packing, UDP, cflib's receive thread and
  callback, setpoint packing, UDP, decoding. It excludes the Zenoh hop to the agents, which the launch
  metrics report (``sense_to_act_latency_ms``);
* throughput: one Python loop sending full-state setpoints round-robin to all six as fast as it can,
  counted where the emulator decodes them.
"""

from __future__ import annotations

import os
import platform
import threading
import time
from collections.abc import Iterator

import numpy as np

from fcswarm.config.hardware import Crazyflie
from fcswarm.config.scenario import load
from hwbridge.bridge import Bridge
from hwbridge.setpoint import Track
from simworld.cfemu.firmware import Setpoint
from simworld.cfemu.server import Emulator

WRAP_MS = 30000
"""The vehicle timestamp travels modulo this [ms] in the int16 yaw-rate field (mrad/s)."""


def cfemu_table(seconds: float = 5.0) -> Iterator[str]:
    s = load("experiment1")
    emu = Emulator(s, base_port=0).start()
    try:
        assert s.hardware is not None
        hw = s.hardware.__class__(
            vehicles=tuple(Crazyflie(a.name, uri) for a, uri in zip(s.agents, emu.uris, strict=True))
        )
        bridge = Bridge(s.replace(hardware=hw))
        bridge.connect()
        try:
            yield from _measure(emu, bridge, seconds)
        finally:
            bridge.close()
    finally:
        emu.stop()


def _measure(emu: Emulator, bridge: Bridge, seconds: float) -> Iterator[str]:
    latencies: list[float] = []
    lock = threading.Lock()
    echo = threading.Event()

    def on_setpoint(sp: Setpoint, now: float) -> None:
        if echo.is_set() and sp.rates is not None:
            sent_ms = round(sp.rates[2] * 1000)
            now_ms = round(now * 1000) % WRAP_MS
            with lock:
                latencies.append(((now_ms - sent_ms) % WRAP_MS) / 1000.0)

    for fw in emu.vehicles:
        fw.setpoint_hooks.append(on_setpoint)
    vehicles = list(bridge.vehicles.values())
    for v in vehicles:
        v.track = Track.start(np.zeros(3), np.zeros(3))
        state_block = next(c for c in v._configs if c.name == "state")

        def answer(ts: int, values: dict[str, float], config: object, v: object = v) -> None:
            if echo.is_set():
                yawrate = (ts % WRAP_MS + 0.4) / 1000.0  # + 0.4 ms: cflib's int() must not round it down
                v.cf.commander.send_full_state_setpoint(  # type: ignore[attr-defined]
                    [0.0, 0.0, 0.5], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0, 0, 0, 1], 0.0, 0.0, yawrate
                )

        state_block.data_received_cb.add_callback(answer)

    def counted() -> int:
        return sum(fw.counts["setpoint.full"] for fw in emu.vehicles)

    echo.set()
    before, start = counted(), time.monotonic()
    time.sleep(seconds)
    echo.clear()
    rate = (counted() - before) / (time.monotonic() - start)
    time.sleep(0.2)
    with lock:
        ms = 1000 * np.array(latencies)
    p50, p99 = np.percentile(ms, [50, 99]) if ms.size else (float("nan"), float("nan"))
    # throughput: one loop, round-robin
    before, start, sent = counted(), time.monotonic(), 0
    while time.monotonic() - start < seconds:
        for v in vehicles:
            v.send(np.zeros(3))
            sent += 1
    elapsed = time.monotonic() - start
    time.sleep(0.3)
    received = counted() - before
    load1 = os.getloadavg()[0]
    machine = f"{os.cpu_count()} cores ({platform.machine()}), load average {load1:.1f} during the run"
    yield (
        f"cfemu bench, {len(vehicles)} Crazyflies through cflib udp:// "
        f"(state log {bridge.hw.state_rate:g} Hz): "
        f"event-driven {rate:.0f} setpoints/s, sense-to-act p50 {p50:.2f} ms, p99 {p99:.2f} ms "
        f"(n = {ms.size}, 1 ms resolution)"
    )
    yield (
        f"cfemu bench, throughput: {sent / elapsed:.0f} full-state setpoints/s sent by one loop, "
        f"{received / elapsed:.0f}/s decoded by the emulator ({received}/{sent})"
    )
    yield f"machine: {machine}"
