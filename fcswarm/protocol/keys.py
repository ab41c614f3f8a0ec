"""Every Zenoh key of a swarm, defined once. All keys live under ``fcswarm/<swarm>/`` so that runs with
different swarm names never cross-talk. One payload type per key:

=====================================  ==========================================  =================
key                                    payload                                     published by
=====================================  ==========================================  =================
``agent/<name>/state``                 LOCAL_POSITION_NED_COV (p, v, a)            agent <name>
``agent/<name>/cmd``                   SET_POSITION_TARGET_LOCAL_NED (accel)       agent <name>
``agent/<name>/report``                FCSWARM_LEADER_REPORT                       leader <name>
``agent/<name>/health``                msgpack: the agent's link table (1 Hz)      agent <name>
``body/<name>/state``                  LOCAL_POSITION_NED_COV (p, v, a)            world / its bridge
``body/<name>/range``                  DISTANCE_SENSOR, one frame per beam         world / its bridge
``body/<name>/nearby``                 FCSWARM_NEARBY, the agents near it          world / its bridge
``body/<name>/health``                 msgpack: radio link and log staleness       its bridge
``mocap/<name>/pose``                  ATT_POS_MOCAP (p, attitude if tracked)      a pose source
``planner/reference``                  POSITION_TARGET_LOCAL_NED (virtual leader)  planner
``planner/scale``                      FCSWARM_SCALE (s, ds/dt, mode)              planner
``world/tick``                         FCSWARM_TICK (lockstep clock)               world / first bridge
``<bridge>/ready``                     msgpack: ready, done, land-all (sealed)     each of 2+ bridges
``<process>/heartbeat``                HEARTBEAT at 1 Hz                           every process
``alive/<process>``                    liveliness token                            every process
``estop``                              COMMAND_LONG DO_FLIGHTTERMINATION           operator (launcher)
``scenario``                           msgpack: the resolved scenario (queryable)  launcher / planner
=====================================  ==========================================  =================
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import TYPE_CHECKING

from fcswarm.config.hardware import bridge_groups

if TYPE_CHECKING:
    from fcswarm.config.scenario import Scenario

_SWARM = re.compile(r"^[A-Za-z0-9_-]{1,64}$")


def valid_swarm_name(name: str) -> bool:
    """Swarm names are 1–64 letters, digits, '-' or '_' (they become one key segment)."""
    return bool(_SWARM.match(name))


def swarm_name(base: str, suffix: str = "") -> str:
    """A valid swarm name from any text (a scenario or folder name): other characters become '-'."""
    clean = re.sub(r"[^A-Za-z0-9_-]", "-", base).strip("-") or "swarm"
    return (clean[: 64 - len(suffix)] + suffix)[:64]


@dataclass(frozen=True)
class Keys:
    """The key expressions of one swarm."""

    swarm: str

    @property
    def prefix(self) -> str:
        return f"fcswarm/{self.swarm}"

    def agent_state(self, name: str) -> str:
        return f"{self.prefix}/agent/{name}/state"

    def agent_command(self, name: str) -> str:
        return f"{self.prefix}/agent/{name}/cmd"

    def leader_report(self, name: str) -> str:
        return f"{self.prefix}/agent/{name}/report"

    def agent_health(self, name: str) -> str:
        return f"{self.prefix}/agent/{name}/health"

    def body_state(self, name: str) -> str:
        return f"{self.prefix}/body/{name}/state"

    def body_range(self, name: str) -> str:
        return f"{self.prefix}/body/{name}/range"

    def body_nearby(self, name: str) -> str:
        return f"{self.prefix}/body/{name}/nearby"

    def body_health(self, name: str) -> str:
        return f"{self.prefix}/body/{name}/health"

    def mocap_pose(self, name: str) -> str:
        """Where a pose source (``fcswarm mocap``, or any motion-capture adapter sending as
        :data:`MOCAP_SYSID`) puts the tracked pose of ``name``'s vehicle; its bridge forwards it to the
        vehicle's estimator (docs/crazyflie.md §1.11)."""
        return f"{self.prefix}/mocap/{name}/pose"

    @property
    def reference(self) -> str:
        return f"{self.prefix}/planner/reference"

    @property
    def scale(self) -> str:
        return f"{self.prefix}/planner/scale"

    @property
    def tick(self) -> str:
        return f"{self.prefix}/world/tick"

    def bridge_ready(self, process: str) -> str:
        """Where one of several bridges says it is ready (its vehicles stand at their starts), done or
        landing every vehicle (:mod:`hwbridge.peers`)."""
        return f"{self.prefix}/{process}/ready"

    def heartbeat(self, process: str) -> str:
        return f"{self.prefix}/{process}/heartbeat"

    def alive(self, process: str) -> str:
        return f"{self.prefix}/alive/{process}"

    @property
    def alive_all(self) -> str:
        return f"{self.prefix}/alive/*"

    @property
    def estop(self) -> str:
        """The emergency stop: every process obeys one frame on it (bodies land or stop, agents halt)."""
        return f"{self.prefix}/estop"

    @property
    def scenario(self) -> str:
        return f"{self.prefix}/scenario"


AGENT = "agent-{}"
"""Process name of an agent: ``agent-L1``."""
PLANNER = "planner"
WORLD = "world"
LAUNCHER = "launcher"
"""The operator's process: ``fcswarm launch`` (and ``status``/``estop``, which log in as it)."""
ROUTER = "router"
MOCAP = "mocap"
"""Process name of the motion-capture adapter (``fcswarm mocap``)."""

PLANNER_SYSID = 251
"""MAVLink system id of the planner (agents use their scenario ids, 1..250)."""
WORLD_SYSID = 252
"""MAVLink system id of every body server: the world, or each hardware bridge in its place."""
LAUNCHER_SYSID = 253
"""MAVLink system id of the operator: the launcher, ``fcswarm status`` and ``fcswarm estop``."""
MOCAP_SYSID = 254
"""MAVLink system id of the pose source on the ``mocap/<name>/pose`` keys."""


def is_world(process: str) -> bool:
    """Whether a process name is a body server (the world, or one of several bridges, ``world-<group>``)."""
    return process == WORLD or process.startswith(f"{WORLD}-")


def worlds(s: Scenario, bodies: str = "sim") -> dict[str, tuple[str, ...]]:
    """The processes that serve the agents' bodies, each with the agents it serves: simworld's one
    ``world``; for Crazyflies (``bodies`` cfemu or hardware) one bridge per group of the ``[hardware]``
    section (:func:`fcswarm.config.hardware.bridge_groups`), named ``world-<group>`` when there are
    several."""
    names = tuple(a.name for a in s.agents)
    groups = bridge_groups(s.hardware) if bodies != "sim" and s.hardware is not None else {}
    if len(groups) <= 1:
        return {WORLD: names}
    # each bridge's agents in the scenario's order: the order its records list their bodies in
    return {f"{WORLD}-{g}": tuple(n for n in names if n in agents) for g, agents in groups.items()}
