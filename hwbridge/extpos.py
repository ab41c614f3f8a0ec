"""External positions: each vehicle's newest motion-capture pose (``mocap/<agent>/pose``, from ``fcswarm
mocap`` or any pose source sending as MOCAP_SYSID) passed on to its estimator over the vehicle's own
radio link, at most ``hardware.mocap.rate`` times a second (docs/crazyflie.md §1.11).

A bridge owns its Crazyradio, so no other program can reach the vehicles: the bridge forwards the poses
from the moment its vehicles are connected (their estimators need them before the arm check) until it
closes. Each pose is forwarded on Zenoh's receiving thread as it arrives; a pose that comes sooner than
the forwarding period after the last one forwarded is skipped (the next one is newer), so the radio
carries ``rate`` packets per second per vehicle whatever the tracking system streams.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from fcswarm.config.hardware import Mocap
from fcswarm.protocol.keys import MOCAP_SYSID
from fcswarm.runtime.node import Node
from hwbridge.vehicle import Vehicle

JITTER = 0.8
"""A pose is forwarded once this fraction of the period has passed since the last: frames that arrive a
little early (a stream at twice the rate, with jitter) still go at the rate."""
FORWARDING = ("connected", "configured", "taking-off", "formation", "landing")
"""The phases in which a vehicle's estimator is given poses."""


class Forwarder:
    """Forwards the poses of ``vehicles`` (agent → vehicle) as ``mocap`` says: those of the swarm's keys
    (:meth:`subscribe`; the bridge), or those handed to :meth:`forward` (preflight's own QTM stream)."""

    def __init__(self, vehicles: dict[str, Vehicle], mocap: Mocap) -> None:
        self.vehicles = vehicles
        self.period = JITTER / mocap.rate
        self.attitude = mocap.attitude
        self.last: dict[str, float] = {}
        self.skipped = 0

    def subscribe(self, node: Node) -> Forwarder:
        for name in self.vehicles:
            node.subscribe_samples(node.keys.mocap_pose(name), "mocap_pose", MOCAP_SYSID, self._of(name))
        return self

    def _of(self, agent: str) -> Callable[[Any], None]:
        return lambda pose: self.forward(agent, pose.p, pose.q)

    def forward(self, agent: str, p: Any, q: tuple[float, float, float, float] | None) -> None:
        """Pose (position ``p``, attitude ``q`` or ``None``) of ``agent``'s vehicle, forwarded unless the
        last one went less than a period ago or the vehicle is not in a phase that takes poses."""
        v = self.vehicles[agent]
        now = time.monotonic()
        if v.phase not in FORWARDING or now - self.last.get(agent, -1.0) < self.period:
            self.skipped += 1
            return
        self.last[agent] = now
        v.send_pose(p, q if self.attitude else None)
