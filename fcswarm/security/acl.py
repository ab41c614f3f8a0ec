"""The router's access-control list, generated from the graph (docs/design.md §4, router profile).

Each process of a run is a Zenoh client of one router and authenticates as itself: user name (and,
with mutual TLS, certificate common name) = process name (``agent-L1``, ``planner``, ``world``,
``launcher``). The router enforces, with ``default_permission: deny``, what the process may do:

=================  =========================================================================================
process            may publish (put)                       may subscribe to
=================  =========================================================================================
``agent-<i>``      ``agent/<i>/{state,cmd,report,health}``  ``agent/<j>/state`` and ``agent-<j>/heartbeat``
                   ``agent-<i>/heartbeat``                   for each in-neighbour j, ``body/<i>/{state,
                                                            range,health}``, ``estop``, ``planner/
                                                            reference`` and its heartbeat if V is an
                                                            in-neighbour, ``planner/scale`` if a leader;
                                                            ``body/<i>/nearby`` with ``safety.avoidance``
``planner``        ``planner/{reference,scale}``, heartbeat ``agent/<l>/report`` of each leader, ``estop``
``world``          ``body/<i>/{state,range,health}``,       ``agent/<i>/cmd`` of every agent, ``estop``;
                   ``world/tick``, heartbeat; with          a bridge of several: the other bridges'
                   avoidance: ``body/<i>/nearby``           ``ready``, and with ``safety.avoidance``
                                                            their vehicles' ``body/<j>/state``
``mocap``          ``mocap/<i>/pose`` of every agent,       ``estop``; a bridge subscribes to the poses of its
                   heartbeat (motion capture only)          vehicles
``launcher``       ``estop`` (the operator)                 ``world/tick``, ``estop``, every heartbeat,
                                                            agent health table (``fcswarm status``),
                                                            agent state (``fcswarm gcs``, ``view``),
                                                            body health (``gcs``: battery, link),
                                                            ``planner/{reference,scale}`` (``view``)
=================  =========================================================================================

Liveliness: each process declares only its own ``alive/<process>`` token and sees only the tokens of
the processes it shares a link with (the launcher sees all). Everyone may ask for the resolved scenario
(``scenario`` queryable); only the operator's process serves it (the launcher, or the process a deployment
names: :mod:`fcswarm.security.operator`), so no other login can even declare the queryable. Anything else,
including every key of another swarm, is denied.

Zenoh evaluates a rule on the router, per link and direction: ``ingress`` is what a client sends (its
puts, its subscriber declarations), ``egress`` what the router forwards to it. A subscription is only
forwarded to the publisher if the publisher may receive that declaration (rule ``owner``), otherwise
the publisher's write-side filtering drops its own samples (docs/runtime.md §3.3, verified here too):
``owner`` is needed for delivery, while ``put``, ``sub`` and ``recv`` are what keep others out
(tests/faults/test_security.py removes each kind in turn).
A message matches a rule only if its key is included in one of the rule's keys. Pure functions, no I/O.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from fcswarm.config.scenario import VIRTUAL_LEADER, Scenario
from fcswarm.protocol.keys import AGENT, LAUNCHER, MOCAP, PLANNER, WORLD, Keys, worlds


@dataclass(frozen=True)
class Grant:
    """What one process may do on the bus (exact keys unless a key ends in a wildcard)."""

    publishes: tuple[str, ...]
    subscribes: tuple[str, ...]
    tokens: tuple[str, ...]
    """Liveliness tokens it may declare."""
    watches: tuple[str, ...]
    """Liveliness tokens it may see."""


def body_servers(s: Scenario) -> dict[str, tuple[str, ...]]:
    """Every process that may serve bodies in a run of ``s``, with its agents: the world (simulation, or
    one bridge for every Crazyflie), and each bridge when the ``[hardware]`` section has several groups
    (:func:`fcswarm.protocol.keys.worlds`). One ACL and one set of credentials then serve every
    ``--bodies``."""
    out = {WORLD: tuple(a.name for a in s.agents)}
    bridges = worlds(s, "hardware")
    return out if WORLD in bridges else {**out, **bridges}


def tracked(s: Scenario) -> bool:
    """Whether the scenario's Crazyflies are positioned by motion capture (the ``mocap`` adapter)."""
    return s.hardware is not None and s.hardware.mocap is not None


def processes(s: Scenario, monitored: bool = True) -> list[str]:
    """The client processes of a router-profile run of ``s`` (the names they authenticate as)."""
    return (
        ([LAUNCHER] if monitored else [])
        + [*body_servers(s), *([MOCAP] if tracked(s) else []), PLANNER]
        + [AGENT.format(a.name) for a in s.agents]
    )


def grants(s: Scenario, swarm: str, monitored: bool = True) -> dict[str, Grant]:
    """Per process, the keys it may publish and subscribe to, from the graph of ``s``."""
    k = Keys(swarm)
    heard_by: dict[str, list[str]] = {a.name: [] for a in s.agents}  # in-neighbours of each agent
    for src, dst, _ in s.directed_edges():
        heard_by[dst].append(src)
    linked: dict[str, set[str]] = {a.name: set() for a in s.agents}  # a link either way (mesh.make_plan)
    for src, dst, _ in s.directed_edges():
        if src != VIRTUAL_LEADER:
            linked[src].add(AGENT.format(dst))
            linked[dst].add(AGENT.format(src))
    monitor = [LAUNCHER] if monitored else []
    servers = body_servers(s)
    body_of = {a: [w for w, names in servers.items() if a in names] for a in heard_by}
    out: dict[str, Grant] = {}
    for a in s.agents:
        me = AGENT.format(a.name)
        leader = a.role == "leader"
        sources = heard_by[a.name]
        subscribes = [
            k.body_state(a.name),  # with its relative sensor and beams (wire.CARRIES)
            k.body_health(a.name),
            *(k.agent_state(j) for j in sources if j != VIRTUAL_LEADER),
            *([k.reference] if VIRTUAL_LEADER in sources else []),
            *([k.scale] if leader else []),
            k.estop,
            # the link table: heartbeats of the processes it hears (node.watch_heartbeats)
            *(k.heartbeat(AGENT.format(j)) for j in sources if j != VIRTUAL_LEADER),
            *([k.heartbeat(PLANNER)] if VIRTUAL_LEADER in sources else []),
        ]
        peers = sorted(linked[a.name]) + body_of[a.name] + ([PLANNER] if leader else []) + monitor
        out[me] = Grant(
            publishes=(
                k.agent_state(a.name),
                k.agent_command(a.name),
                k.leader_report(a.name),
                k.agent_health(a.name),
                k.heartbeat(me),
            ),
            subscribes=tuple(subscribes),
            tokens=(k.alive(me),),
            watches=tuple(k.alive(p) for p in peers),
        )
    out[PLANNER] = Grant(
        publishes=(k.reference, k.scale, k.heartbeat(PLANNER)),
        subscribes=(*(k.leader_report(a.name) for a in s.leaders), k.estop),
        tokens=(k.alive(PLANNER),),
        watches=tuple(k.alive(p) for p in [*(AGENT.format(a.name) for a in s.leaders), *monitor]),
    )
    bridges = [w for w in servers if w != WORLD]  # several bridges agree on their start (hwbridge)
    for world, names in servers.items():
        others = [b for b in bridges if b != world] if world != WORLD else []
        # a bridge's relative sensors also see the vehicles of the other bridges (hwbridge.process)
        theirs = [k.body_state(n) for b in others for n in servers[b]] if s.safety.avoidance else []
        out[world] = Grant(
            publishes=(
                *(key for n in names for key in (k.body_state(n), k.body_health(n))),
                k.tick,
                k.heartbeat(world),
                *([k.bridge_ready(world)] if world != WORLD else []),
            ),
            subscribes=(
                *(k.agent_command(n) for n in names),
                k.estop,
                *(k.bridge_ready(b) for b in others),
                *theirs,
                *((k.mocap_pose(n) for n in names) if tracked(s) else ()),
            ),
            tokens=(k.alive(world),),
            watches=tuple(
                k.alive(p)
                for p in [
                    *(AGENT.format(n) for n in names),
                    *others,
                    *([MOCAP] if tracked(s) else []),
                    *monitor,
                ]
            ),
        )
    if tracked(s):
        out[MOCAP] = Grant(
            publishes=(*(k.mocap_pose(a.name) for a in s.agents), k.heartbeat(MOCAP)),
            subscribes=(k.estop,),
            tokens=(k.alive(MOCAP),),
            watches=tuple(k.alive(p) for p in [*servers, *monitor]),
        )
    if monitored:
        out[LAUNCHER] = Grant(  # also 'fcswarm status', 'estop' and 'gcs', which log in as the launcher
            publishes=(k.estop,),
            subscribes=(
                k.tick,
                k.estop,
                k.heartbeat("*"),
                k.agent_health("*"),
                k.agent_state("*"),
                k.body_health("*"),  # 'fcswarm gcs': a bridge's battery and link
                k.reference,  # 'fcswarm view': V and the planner's mode
                k.scale,
            ),
            tokens=(),
            watches=(k.alive_all,),
        )
    return out


def access_control(
    s: Scenario,
    swarm: str,
    monitored: bool = True,
    usernames: bool = True,
    cert_names: bool = False,
    scenario_server: str = LAUNCHER,
) -> dict[str, Any]:
    """The ``access_control`` section of the router's Zenoh config: one policy per process, its subject
    the process name as a user name (``usernames``) and/or as a certificate common name (``cert_names``;
    with both, a link must carry both). ``scenario_server``: the one process that may serve the scenario."""
    if not (usernames or cert_names):
        raise ValueError("an ACL subject needs user names or certificate common names")
    k = Keys(swarm)
    rules: list[dict[str, Any]] = [
        _rule("watch-in", "ingress", ["declare_liveliness_subscriber", "liveliness_query"], [k.alive_all]),
        _rule("watch-out", "egress", ["declare_liveliness_subscriber"], [k.alive_all]),
        _rule("scenario-ask", "ingress", ["query"], [k.scenario]),
        _rule("scenario-answer", "egress", ["reply"], [k.scenario]),
        _rule("scenario-serve", "ingress", ["declare_queryable", "reply"], [k.scenario]),
        _rule("scenario-asked", "egress", ["query"], [k.scenario]),
    ]
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for name, g in grants(s, swarm, monitored).items():
        own = [
            _rule(f"{name}-put", "ingress", ["put", "delete"], g.publishes),
            _rule(f"{name}-owner", "egress", ["declare_subscriber"], g.publishes),
            _rule(f"{name}-sub", "ingress", ["declare_subscriber"], g.subscribes),
            _rule(f"{name}-recv", "egress", ["put", "delete"], g.subscribes),
            _rule(f"{name}-token", "ingress", ["liveliness_token"], g.tokens),
            _rule(f"{name}-watch", "egress", ["liveliness_token"], g.watches),
        ]
        own = [r for r in own if r["key_exprs"]]  # a rule without keys is refused at start-up
        rules += own
        # one subject per process; with both lists Zenoh requires both to match (user name AND
        # certificate CN), so a stolen password is no use without that process's certificate
        subject: dict[str, Any] = {"id": name}
        if usernames:
            subject["usernames"] = [name]
        if cert_names:
            subject["cert_common_names"] = [name]
        subjects.append(subject)
        policies.append(
            {
                "id": name,
                "rules": [r["id"] for r in own]
                + ["watch-in", "watch-out", "scenario-ask", "scenario-answer"]
                + (["scenario-serve", "scenario-asked"] if name == scenario_server else []),
                "subjects": [name],
            }
        )
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def _rule(rid: str, flow: str | None, messages: list[str], keys: Sequence[str]) -> dict[str, Any]:
    return {
        "id": rid,
        "permission": "allow",
        "flows": [flow] if flow else ["ingress", "egress"],
        "messages": messages,
        "key_exprs": list(dict.fromkeys(keys)),
    }
