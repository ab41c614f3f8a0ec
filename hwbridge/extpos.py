"""External positions: each vehicle's newest motion-capture pose (``mocap/<agent>/pose``, from ``fcswarm
mocap`` or any pose source sending as MOCAP_SYSID) passed on to its estimator over the vehicle's own
radio link, at most ``hardware.mocap.rate`` times a second (docs/crazyflie.md §1.11).

A bridge owns its Crazyradio, so no other program can reach the vehicles: the bridge forwards the poses
from the moment its vehicles are connected (their estimators need them before the arm check) until it
closes. Each pose is forwarded on Zenoh's receiving thread as it arrives, in slots one period apart: a
pose that comes before its vehicle's next slot is skipped (the next one is newer), so the radio carries
at most ``rate`` packets per second per vehicle whatever the tracking system streams.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import Any

from fcswarm.config.hardware import Mocap
from fcswarm.protocol.keys import MOCAP_SYSID
from fcswarm.runtime.node import Node
from hwbridge.vehicle import Vehicle

log = logging.getLogger(__name__)

FORWARDING = ("connected", "configured", "taking-off", "formation", "landing", "landed")
"""The phases in which a vehicle's estimator is given poses."""


class Forwarder:
    """Forwards the poses of ``vehicles`` (agent → vehicle) as ``mocap`` says: those of the swarm's keys
    (:meth:`subscribe`; the bridge), or those handed to :meth:`forward` (preflight's own QTM stream)."""

    def __init__(self, vehicles: dict[str, Vehicle], mocap: Mocap) -> None:
        self.vehicles = vehicles
        self.period = 1.0 / mocap.rate
        self.attitude = mocap.attitude
        self.due: dict[str, float] = {}
        """When each vehicle's next pose may go (host monotonic time): a period after the last one's
        slot, never more than a period back (a pause does not bank a burst)."""
        self.skipped = 0
        self.failed = 0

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
        due = self.due.get(agent, now)
        if v.phase not in FORWARDING or v.lost is not None or now < due:
            self.skipped += 1
            return
        self.due[agent] = max(due, now - self.period) + self.period
        try:
            v.send_pose(p, q if self.attitude else None)
        except Exception as exc:  # cflib on a link going down (it drops its link under our feet)
            self.failed += 1
            if self.failed == 1:
                log.warning("%s: pose not sent: %s: %s", agent, type(exc).__name__, exc)
