"""The relative sensor on the wire: what a body server (the world, a hardware bridge) sends each of its
agents as the frames of its ``body/<name>/nearby`` key (:mod:`fcswarm.graph.proximity`, docs/theory.md
§8), in the agent's body sample."""

from __future__ import annotations

from collections.abc import Collection, Sequence

import numpy as np

from fcswarm.graph import proximity
from fcswarm.protocol.wire import quantise
from fcswarm.runtime.node import Node


class Sensor:
    """A body server's relative sensor: its range and the agents' system ids, taken from the scenario
    once, not on every tick."""

    def __init__(self, node: Node) -> None:
        self.node = node
        self.range = proximity.sensing_range(node.scenario)
        self.ids = {a.name: a.id for a in node.scenario.agents}

    def frames(
        self, t: float, k: int, names: Sequence[str], p: np.ndarray, v: np.ndarray, served: Collection[str]
    ) -> dict[str, list[bytes]]:
        """For each agent of ``served``, the frames of its ``body/<name>/nearby`` key: the agents of
        ``names`` (at estimates ``p``, ``v`` (N, 3)) within range of it, as the agents hear them (rounded
        to float32), in the order of ``names``. They travel in the agent's body sample
        (:data:`fcswarm.protocol.wire.CARRIES`)."""
        node = self.node
        p, v = quantise(p), quantise(v)
        ids = np.array([self.ids[n] for n in names])
        out = {}
        for name, near in zip(names, proximity.within(p, self.range), strict=True):
            if name in served:
                key = node.keys.body_nearby(name)
                out[name] = node.encoder.nearby(key, t, k, ids[near], p[near], v[near])
        return out
