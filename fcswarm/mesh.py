"""The mesh profile's plan: which processes a scenario needs, which links they hold, and the command
line of each. "The network is the graph" (DESIGN §4): a link exists only for a graph edge between two
agents, a leader and the planner, an agent and the world, and (for monitoring only) the launcher and
each process; every process listens on its own loopback port and the lower-ranked end of a link dials.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

from fcswarm import bus
from fcswarm.errors import FcswarmError
from fcswarm.keys import AGENT, PLANNER, WORLD
from fcswarm.scenario import VIRTUAL_LEADER, Scenario

LAUNCHER = "launcher"
PLANNER_SYSID = 251
WORLD_SYSID = 252
LAUNCHER_SYSID = 253


@dataclass(frozen=True)
class Plan:
    """Processes (in rank order), their ports and the links between them."""

    processes: tuple[str, ...]
    ports: dict[str, int]
    links: frozenset[frozenset[str]]

    def peers(self, name: str) -> list[str]:
        """The processes ``name`` shares a link with (sorted by rank)."""
        return [p for p in self.processes if frozenset((name, p)) in self.links]

    def dials(self, name: str) -> list[str]:
        """The linked processes that ``name`` connects to (those ranked after it)."""
        rank = self.processes.index(name)
        return [p for p in self.peers(name) if self.processes.index(p) > rank]

    def endpoint(self, name: str) -> str:
        return bus.endpoint(self.ports[name])


def make_plan(s: Scenario, monitored: bool = True) -> Plan:
    """The processes and links for scenario ``s``; ports are picked free now on 127.0.0.1."""
    for a in s.agents:
        if a.id > 250:
            raise FcswarmError(
                f"agents ({a.name}): id {a.id} cannot be a MAVLink system id (1..250) in a distributed run"
            )
    agents = [AGENT.format(a.name) for a in s.agents]
    processes = ([LAUNCHER] if monitored else []) + [WORLD, PLANNER, *agents]
    links: set[frozenset[str]] = set()
    for src, dst, _ in s.directed_edges():
        if src != VIRTUAL_LEADER:
            links.add(frozenset((AGENT.format(src), AGENT.format(dst))))
    for a in s.agents:
        links.add(frozenset((AGENT.format(a.name), WORLD)))
        if a.role == "leader":
            links.add(frozenset((AGENT.format(a.name), PLANNER)))
    if monitored:
        links |= {frozenset((LAUNCHER, p)) for p in processes if p != LAUNCHER}
    return Plan(tuple(processes), {p: bus.free_port() for p in processes}, frozenset(links))


def command(plan: Plan, name: str, scenario_path: Path, swarm: str, run_dir: Path, clock: str) -> list[str]:
    """The command line that starts process ``name`` of the plan."""
    if name == WORLD:
        role = ["world"]
    elif name == PLANNER:
        role = ["planner"]
    else:
        role = ["agent", "--name", name.removeprefix("agent-")]
    args = [sys.executable, "-m", "fcswarm", *role, str(scenario_path), "--swarm", swarm]
    args += ["-l", plan.endpoint(name)]
    for peer in plan.dials(name):
        args += ["-e", plan.endpoint(peer)]
    args += ["--links", str(len(plan.peers(name)))]
    peers = [p for p in plan.peers(name) if p != LAUNCHER]
    if peers:
        args += ["--peers", ",".join(peers)]
    args += ["--run-dir", str(run_dir), "--clock", clock]
    return args
