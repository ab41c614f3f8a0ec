"""The other bridges of a run with several Crazyradios (one bridge each,
:func:`fcswarm.protocol.keys.worlds`).

Each bridge says on its ``<bridge>/ready`` key (msgpack, sealed with the swarm key and the swarm's key
prefix when the run signs) ``ready``: when its vehicles stood at their starts; ``done``: its mission
ended normally; ``land-all``: it lands every vehicle (one of its own was lost under
``on_vehicle_lost = "land-all"``). A bridge takes a peer's word only if the seal matches and, for
``ready``, the time is plausible: not before this bridge started listening less ``SYNC_TIMEOUT``, not
more than ``CLOCK_TOLERANCE`` ahead of its own clock.
"""

from __future__ import annotations

import hmac
import math
import threading
import time
from collections.abc import Callable
from typing import Any

from fcswarm.protocol.wire import seal
from fcswarm.runtime.node import Node

STATES = ("ready", "done", "land-all")
SYNC_TIMEOUT = 30.0
"""How long [s] a bridge hovers at the starts waiting to hear that the other bridges are ready."""
CLOCK_TOLERANCE = 2.0
"""How far [s] ahead of this host's wall clock a peer's ``ready`` may be (hosts kept by NTP or PTP)."""


class PeerBridges:
    """What the other bridges ``peers`` have said, and which of them went away."""

    def __init__(self, node: Node, peers: list[str]) -> None:
        self.node, self.peers = node, list(peers)
        self.since = time.time()
        self.ready_at: dict[str, float] = {}
        self.said: dict[str, str] = {}
        """The newest ``done`` or ``land-all`` of each peer."""
        self._seen: set[str] = set()
        self._lock = threading.Lock()
        for peer in self.peers:
            node.subscribe_records(node.keys.bridge_ready(peer), self._taker(peer))

    def _seal(self, process: str, state: str, at: float) -> str:
        return seal(self.node.encoder.secret, f"{self.node.keys.prefix}:{process}:{state}:{at!r}")

    def say(self, state: str, at: float | None = None) -> None:
        at = time.time() if at is None else at
        record = {
            "process": self.node.name,
            "state": state,
            "at": at,
            "seal": self._seal(self.node.name, state, at),
        }
        self.node.publish_record(self.node.keys.bridge_ready(self.node.name), record)

    def _taker(self, peer: str) -> Callable[[dict[str, Any]], None]:
        def take(record: dict[str, Any]) -> None:
            state, at, mac = record.get("state"), record.get("at"), record.get("seal")
            if record.get("process") != peer or state not in STATES or not isinstance(at, float):
                return
            if not math.isfinite(at) or not isinstance(mac, str) or not mac.isascii():
                return
            if not hmac.compare_digest(mac, self._seal(peer, str(state), at)):
                return
            with self._lock:
                if state != "ready":
                    self.said[peer] = str(state)
                elif self.since - SYNC_TIMEOUT <= at <= time.time() + CLOCK_TOLERANCE:
                    self.ready_at[peer] = at

        return take

    def all_ready(self) -> dict[str, float] | None:
        with self._lock:
            return dict(self.ready_at) if set(self.ready_at) == set(self.peers) else None

    def gone(self) -> list[str]:
        """Peers that were alive (their liveliness token) and have gone without saying ``done``."""
        alive = {p for p in self.peers if self.node.is_alive(p)}
        with self._lock:
            self._seen |= alive
            return [
                p for p in self.peers if p in self._seen and p not in alive and self.said.get(p) != "done"
            ]

    def landing(self) -> list[str]:
        """Peers that said they land every vehicle."""
        with self._lock:
            return [p for p, state in self.said.items() if state == "land-all"]
