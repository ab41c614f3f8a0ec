"""The transport model of a lockstep run: the same processes, links, keys, samples and waits, and no
control code at all.

The distributed benchmark (``simworld/bench.py``) times it next to the real run, as its floor: what
Zenoh and Python cost for the sample pattern of fcswarm's lockstep protocol, before any of fcswarm's
decoding, signing, control law or records. Each model process runs the steps of its role for every tick
(:func:`steps` in the benchmark builds them from the scenario and the agent's own wiring): publish these
keys, or wait until these keys have brought so many samples of this tick. A sample is 80 bytes (a
MAVLink 2 frame of fcswarm's size) carrying its tick. Receiving is done as fcswarm's mailbox does it: the
callback runs on Zenoh's receiving thread, counts the sample under a lock, and wakes the main thread only
once what it waits for is complete.

Run as ``python -m simworld.transport_model SPEC NAME``: SPEC is the JSON file the benchmark writes
(every process's endpoint, the endpoints it dials, its steps, the number of ticks, a folder to mark
readiness in; a step may wait for the samples of the tick before, ``"lag": 1``); the process named
``world`` also writes the tick time to ``world.json`` in that folder.
"""

from __future__ import annotations

import json
import struct
import sys
import threading
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import zenoh

from fcswarm.runtime import bus

PAYLOAD = 80
"""Bytes per sample: fcswarm's frames are 40-110 bytes, signed ones 13 more."""
SETTLE = 0.5
"""How long a process keeps its session after its last tick [s], for its last samples to leave."""
TIMEOUT = 30.0


class Counter:
    """Samples received, by key and tick; wakes the main thread once what it waits for is complete."""

    def __init__(self) -> None:
        self.cond = threading.Condition()
        self.got: dict[str, dict[int, int]] = defaultdict(lambda: defaultdict(int))
        self.awaited: dict[str, int] = {}
        self.tick = -1

    def handler(self, key: str) -> Any:
        def on_sample(sample: zenoh.Sample) -> None:
            (k,) = struct.unpack_from("<i", sample.payload.to_bytes())
            with self.cond:
                self.got[key][k] += 1
                if self.awaited and self._complete():
                    self.cond.notify()

        return on_sample

    def _complete(self) -> bool:
        return all(self.got[key][self.tick] >= n for key, n in self.awaited.items())

    def wait(self, k: int, counts: dict[str, int]) -> bool:
        with self.cond:
            self.tick, self.awaited = k, counts
            try:
                return self.cond.wait_for(self._complete, TIMEOUT)
            finally:
                self.awaited = {}
                for ticks in self.got.values():
                    ticks.pop(k - 2, None)


def run(spec: dict[str, Any], name: str) -> None:
    me = spec["processes"][name]
    conf = bus.config([spec["endpoints"][name]], [spec["endpoints"][p] for p in me["dials"]])
    counter = Counter()
    folder = Path(spec["folder"])
    with bus.open_session(conf) as session:
        waited = {key for step in me["steps"] for key in step.get("wait", {})}
        subs = [session.declare_subscriber(key, counter.handler(key)) for key in sorted(waited)]
        pubs = {key: session.declare_publisher(key) for step in me["steps"] for key in step.get("put", [])}
        peers = set(me["peers"])
        seen: set[str] = set()
        linked = threading.Event()

        def on_token(sample: zenoh.Sample) -> None:
            seen.add(str(sample.key_expr).rsplit("/", 1)[-1])
            if peers <= seen:
                linked.set()

        prefix = spec["prefix"]
        token = session.liveliness().declare_token(f"{prefix}/alive/{name}")  # kept: dropped, it goes
        tokens = session.liveliness().declare_subscriber(f"{prefix}/alive/*", on_token, history=True)
        if not (peers <= seen or linked.wait(TIMEOUT)):
            raise SystemExit(f"{name}: not linked to {sorted(peers - seen)}")
        (folder / f"{name}.ready").touch()
        if name == "world":
            deadline = time.monotonic() + TIMEOUT
            while len(list(folder.glob("*.ready"))) < len(spec["processes"]):
                if time.monotonic() > deadline:
                    raise SystemExit("world: not every model process got ready")
                time.sleep(0.01)
        ticks, start = spec["ticks"], time.perf_counter()
        cpu = time.process_time()
        for k in range(ticks):
            payload = struct.pack("<i", k).ljust(PAYLOAD, b"\0")
            for step in me["steps"]:
                if k % step.get("every", 1):
                    continue
                for key in step.get("put", []):
                    pubs[key].put(payload)
                tick = k - step.get("lag", 0)  # a wait for the tick before's samples starts at tick 1
                if "wait" in step and tick >= 0 and not counter.wait(tick, step["wait"]):
                    raise SystemExit(f"{name}: tick {tick} never completed {step['wait']}")
        elapsed = time.perf_counter() - start
        if name == "world":
            result = {"tick": elapsed / ticks, "cpu": time.process_time() - cpu}
            (folder / "world.json").write_text(json.dumps(result))
        time.sleep(SETTLE)  # let the last samples reach the others before the session closes
        del subs, token, tokens


def main(argv: list[str]) -> int:
    spec_path, name = argv
    run(json.loads(Path(spec_path).read_text()), name)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
