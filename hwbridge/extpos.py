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
    """Forwards the poses of ``vehicles`` (agent → vehicle) as ``mocap`` says."""

    def __init__(self, node: Node, vehicles: dict[str, Vehicle], mocap: Mocap) -> None:
        self.period = JITTER / mocap.rate
        self.attitude = mocap.attitude
        self.last: dict[str, float] = {}
        self.skipped = 0
        for name, v in vehicles.items():
            node.subscribe_samples(node.keys.mocap_pose(name), "mocap_pose", MOCAP_SYSID, self._to(v))

    def _to(self, v: Vehicle) -> Callable[[Any], None]:
        return lambda pose: self._on_pose(v, pose)

    def _on_pose(self, v: Vehicle, pose: Any) -> None:
        now = time.monotonic()
        if v.phase not in FORWARDING or now - self.last.get(v.agent, -1.0) < self.period:
            self.skipped += 1
            return
        self.last[v.agent] = now
        v.send_pose(pose.p, pose.q if self.attitude else None)
