"""Several bridges (one per Crazyradio) start the formation at one instant, so that their ticks and the
agents' clocks agree (``hwbridge.process.agree_start``): two bridge nodes on real loopback Zenoh
sessions, with the swarm key, and a rogue that publishes forged ``ready`` records."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import msgpack
import pytest

from fcswarm import bus
from fcswarm.node import Node, NodeOptions
from fcswarm.scenario import load, to_toml
from fcswarm.wire import new_key, write_key
from hwbridge.process import START_MARGIN, agree_start

BRIDGES = ("world-radio0", "world-radio1")


@pytest.fixture
def bridges(tmp_path: Path) -> Iterator[dict[str, Node]]:
    path = tmp_path / "scenario.toml"
    path.write_text(to_toml(load("experiment1")), encoding="utf-8")
    key = tmp_path / "swarm.key"
    write_key(key, new_key())
    ports = bus.free_ports(len(BRIDGES))
    nodes = {}
    for i, name in enumerate(BRIDGES):
        options = NodeOptions(
            scenario=str(path),
            swarm=f"sync-{ports[0]}",
            listen=(bus.endpoint(ports[i]),),
            connect=tuple(bus.endpoint(p) for p in ports[:i]),
            links=i,
            run_dir=tmp_path / name,
            clock="wall",
            peers=tuple(b for b in BRIDGES if b != name),
            key_file=str(key),
        )
        nodes[name] = Node(name, 252, options)
    try:
        for node in nodes.values():
            node.open()
        threads = [threading.Thread(target=n.announce, args=(10.0,)) for n in nodes.values()]
        for t in threads:
            t.start()
        for t in threads:
            t.join(15.0)
        yield nodes
    finally:
        for node in nodes.values():
            node.close()


def _agree(node: Node, delay: float, timeout: float = 10.0) -> tuple[float | None, float]:
    time.sleep(delay)
    ready = time.monotonic()
    return agree_start(node, [b for b in BRIDGES if b != node.name], timeout), ready


def test_two_bridges_start_tick_0_at_one_instant_after_the_later_is_ready(bridges):
    rogue = bus.open_session(bus.config([], [bridges["world-radio0"].options.listen[0]]))
    forged = {"process": "world-radio1", "ready": time.time() + 5.0, "seal": "0" * 64}
    stop = threading.Event()

    def forge() -> None:  # a far-future "ready" without the swarm key's seal: it must not delay tick 0
        while not stop.is_set():
            rogue.put(bridges["world-radio0"].keys.bridge_ready("world-radio1"), msgpack.packb(forged))
            stop.wait(0.02)

    forger = threading.Thread(target=forge, daemon=True)
    forger.start()
    try:
        with ThreadPoolExecutor(2) as pool:
            first = pool.submit(_agree, bridges["world-radio0"], 0.0)
            second = pool.submit(_agree, bridges["world-radio1"], 0.4)  # its vehicles arrive 0.4 s later
            (a, ready_a), (b, ready_b) = first.result(), second.result()
    finally:
        stop.set()
        forger.join(2.0)
        rogue.close()
    assert a is not None and b is not None
    print(
        f"bridge sync: tick 0 {1e3 * abs(a - b):.2f} ms apart, {b - ready_b:.3f} s after the later was ready"
    )
    assert abs(a - b) < 0.01  # one wall clock on one host: the same instant
    assert START_MARGIN - 0.1 < b - ready_b < START_MARGIN + 0.1 and a > ready_a + 0.4


def test_a_bridge_that_never_says_ready_gives_no_common_start(bridges):
    start = time.monotonic()
    assert agree_start(bridges["world-radio0"], ["world-radio1"], timeout=1.0) is None
    assert 1.0 <= time.monotonic() - start < 3.0
