"""The ``[hardware]`` section of a scenario: which Crazyflie flies which agent, and how the bridge drives
them (rates, take-off and landing, watchdogs, arm checks, what to do when a vehicle is lost).

    [hardware]
    on_vehicle_lost = "land-all"      # or "continue"
    vehicles = [
      { agent = "L1", uri = "radio://0/80/2M/E7E7E7E701", decks = ["multiranger", "lighthouse"] },
      ...
    ]

With motion capture, ``[hardware.mocap]`` says where the tracking system streams (``fcswarm mocap``
reads it and publishes each vehicle's pose; the vehicle's ``body`` names its rigid body, default its
agent's name) and how often the bridge forwards a pose to each vehicle:

    [hardware.mocap]
    system = "qualisys"     # the QTM real-time protocol
    host = "192.168.1.20"
    rate = 50.0             # extpos/extpose per vehicle per second, counted in the radio budget

Each ``bridge`` group is one ``fcswarm hwbridge`` process (by default one per Crazyradio).
URIs are cflib's: ``radio://DONGLE/CHANNEL/RATE/ADDRESS`` (a Crazyradio), ``udp://HOST:PORT`` (an
emulated Crazyflie or a SITL firmware), ``usb://N``. The Crazyflies that share a dongle share its
packet budget (docs/crazyflie.md §5: about 500 packets per second each way).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Literal

from fcswarm.errors import ScenarioError

_RADIO = re.compile(r"^radio://(\d+)/(\d{1,3})/(250K|1M|2M)(?:/([0-9A-Fa-f]{10}))?(?:\?[\w=&]*)?$")
_UDP = re.compile(r"^udp://([A-Za-z0-9_.\-]+):(\d{1,5})$")
_USB = re.compile(r"^usb://(\d+)$")
_BRIDGE = re.compile(r"^[a-z0-9]{1,16}$")
DECKS: dict[str, str] = {
    "multiranger": "bcMultiranger",
    "flow": "bcFlow2",
    "lighthouse": "bcLighthouse4",
    "loco": "bcDWM1000",
    "zranger": "bcZRanger2",
}
"""The decks a vehicle may list, and the firmware deck driver each is detected as: its read-only parameter
``deck.<driver>`` is 1 when the deck is mounted (the drivers' names in crazyflie-firmware
``src/deck/drivers/src``; docs/crazyflie.md §1.5). A leader of a mission with obstacles needs its
``multiranger``: the planner's beams come from it."""
PING_RATE = 10.0
"""cflib's latency ping [Hz], one packet each way per Crazyflie."""


@dataclass(frozen=True)
class Crazyflie:
    """One vehicle: the agent it flies, its cflib URI, its decks (documentation and arm checks) and the
    bridge that drives it (``bridge``; default one bridge per Crazyradio, :func:`bridge_of`). A radio's
    vehicles share one bridge (a dongle belongs to one process), unless every one of them names its
    bridge: then the same ``radio://N`` stands for radio N of several hosts, one bridge on each."""

    agent: str
    uri: str
    decks: tuple[str, ...] = ()
    bridge: str = ""
    body: str = ""
    """Its rigid body's name in the motion-capture system (default: the agent's name)."""

    @property
    def rigid_body(self) -> str:
        return self.body or self.agent


MOCAP_SYSTEMS = ("qualisys",)
"""The motion-capture protocols ``fcswarm mocap`` speaks (hwbridge/mocap.py)."""
QTM_PORT = 22223
"""QTM's real-time protocol port (little-endian)."""


@dataclass(frozen=True)
class Mocap:
    """A motion-capture system that tracks every vehicle: ``fcswarm mocap`` connects to it at
    ``host``:``port`` and publishes each tracked rigid body's pose on ``mocap/<agent>/pose``; each
    bridge forwards its vehicles' newest poses at ``rate`` [Hz] as external positions, with their
    attitude (extpose) when ``attitude`` is true, else positions only (extpos)."""

    system: Literal["qualisys"] = "qualisys"
    host: str = "127.0.0.1"
    port: int = QTM_PORT
    rate: float = 50.0
    attitude: bool = True


ABSOLUTE_DECKS = ("lighthouse", "loco")
"""Decks that give the Kalman filter an absolute position in the room's frame."""


def relative_positioning(v: Crazyflie, hw: Hardware | None = None) -> bool:
    """Whether the vehicle knows only where it moved since its estimator was reset: a Flow deck, no
    absolute positioning deck and no motion capture (``hw.mocap``). Its estimate starts at
    ``kalman.initialX/Y/Z``, which the bridge sets to the scenario's start before the reset
    (docs/crazyflie.md §1.5)."""
    tracked = hw is not None and hw.mocap is not None
    return "flow" in v.decks and not tracked and not any(d in v.decks for d in ABSOLUTE_DECKS)


@dataclass(frozen=True)
class Hardware:
    """How the bridge drives the Crazyflies. Rates in Hz, durations and timeouts in s.

    ``controller``: the on-board controller that uses the full-state setpoint's acceleration as
    feed-forward (Mellinger = 2, Lee = 5). ``setpoint_rate``: full-state setpoints per second (20–50);
    ``state_rate``/``range_rate``: the log blocks (position, velocity and acceleration in one block;
    the multi-ranger on leaders). ``agent_timeout``: an agent whose newest command is older than this makes
    its vehicle brake and hold its position; ``agent_land_after``: … older than this, it lands.
    ``lost_after``: a vehicle whose log stream has been silent this long is lost; ``on_vehicle_lost`` says
    whether the others go on or land. ``min_vbat`` [V] and ``max_variance`` [m², the Kalman position
    variance] are arm checks; a variance above ``max_variance`` that has stopped moving (cflib's rule,
    docs/crazyflie.md §3.6) also passes, but only below ``max_settled_variance`` [m²]: an estimator with
    no position source sits still at the firmware's cap of 100 m². ``max_lead`` [m]: how far the
    integrated reference may run ahead of the measured position before it is pulled back.
    ``max_acceleration`` [m/s²] and ``max_speed`` [m/s] bound the command and the reference velocity the
    bridge sends (what a deck-laden Crazyflie 2.1 can do, whatever an agent asks). ``radio_budget``:
    packets per second one Crazyradio carries each way. ``mocap``: the motion-capture system, if the
    vehicles are positioned by one (:class:`Mocap`).

    ``acceleration``: what the bridge publishes as a_i on ``body/<name>/state``. ``"reference"`` (the
    default): the command u_i (saturated at ``max_acceleration``) it integrated into the vehicle's
    reference on the tick before (a hold or the speed limit may then change the reference more), the
    acceleration of the double integrator of eq. (1) that the on-board loop makes the vehicle follow.
    ``"estimate"``: the estimator's ``stateEstimate.a*``, which is u_i after the on-board loop (delayed,
    and peaking above u_i between 1 and 5 Hz). Eqs. (15)/(23) feed the neighbours' accelerations
    forward with weights that sum to one, so the leaders' cycles echo that peak: with ``"estimate"``
    experiment1 through the emulated Crazyflies grew a vertical oscillation of the whole team to 0.6 m
    and counted 2 contacts (docs/crazyflie.md §3.4).

    ``avoidance``: a run on vehicles (``--bodies hardware`` or ``cfemu``) turns the inter-agent avoidance
    filter (``safety.avoidance``, docs/theory.md §8) on, whatever the scenario says, unless this is false:
    on a real vehicle every contact between agents is a crash.
    """

    vehicles: tuple[Crazyflie, ...] = ()
    mocap: Mocap | None = None
    controller: Literal["mellinger", "lee"] = "mellinger"
    estimator: Literal["kalman"] = "kalman"
    setpoint_rate: float = 50.0
    state_rate: float = 50.0
    range_rate: float = 10.0
    takeoff_duration: float = 2.5
    goto_duration: float = 2.5
    land_duration: float = 2.5
    connect_timeout: float = 10.0
    agent_timeout: float = 0.5
    agent_land_after: float = 2.0
    lost_after: float = 1.5
    on_vehicle_lost: Literal["continue", "land-all"] = "continue"
    min_vbat: float = 3.7
    max_variance: float = 0.001
    max_settled_variance: float = 0.05
    max_lead: float = 0.3
    max_acceleration: float = 2.0
    max_speed: float = 1.0
    radio_budget: float = 500.0
    acceleration: Literal["reference", "estimate"] = "reference"
    avoidance: bool = True

    def vehicle(self, agent: str) -> Crazyflie | None:
        return next((v for v in self.vehicles if v.agent == agent), None)


def radio_of(uri: str) -> str:
    """The link a URI's packets share: ``radio://N`` for a Crazyradio, else the URI itself."""
    m = _RADIO.match(uri)
    return f"radio://{m.group(1)}" if m else uri


def bridge_of(v: Crazyflie) -> str:
    """The bridge group of a vehicle: its ``bridge``, else ``radio<N>`` for Crazyradio N (one bridge per
    dongle: a dongle belongs to one process), else ``udp`` or ``usb`` (every such vehicle on one)."""
    if v.bridge:
        return v.bridge
    m = _RADIO.match(v.uri)
    return f"radio{m.group(1)}" if m else v.uri.split(":", 1)[0]


def bridge_groups(hw: Hardware) -> dict[str, tuple[str, ...]]:
    """Bridge group → the agents its vehicles fly, in the order of ``hw.vehicles``."""
    out: dict[str, list[str]] = {}
    for v in hw.vehicles:
        out.setdefault(bridge_of(v), []).append(v.agent)
    return {g: tuple(agents) for g, agents in out.items()}


def check_uri(uri: str, where: str) -> None:
    """A one-line error unless ``uri`` is a cflib URI this bridge can open."""
    m = _RADIO.match(uri)
    if m:
        if int(m.group(2)) > 125:
            raise ScenarioError(f"{where}: radio channel {m.group(2)} is not 0..125 in {uri!r}")
        return
    m = _UDP.match(uri)
    if m:
        if not 1 <= int(m.group(2)) <= 65535:
            raise ScenarioError(f"{where}: UDP port {m.group(2)} is not 1..65535 in {uri!r}")
        return
    if _USB.match(uri):
        return
    raise ScenarioError(
        f"{where}: {uri!r} is not a Crazyflie URI; write radio://0/80/2M/E7E7E7E7E7, udp://127.0.0.1:19850 "
        "or usb://0"
    )


def required_decks(v: Crazyflie, rangers: tuple[str, ...] | list[str] = ()) -> list[str]:
    """The decks the arm check looks for on ``v``: those it lists, and a multiranger when its agent is one
    of ``rangers`` (the leaders whose beams the planner needs)."""
    need = dict.fromkeys(v.decks)
    if v.agent in rangers:
        need["multiranger"] = None
    return list(need)


def validate(hw: Hardware, agents: list[str], rangers: list[str] | tuple[str, ...] = ()) -> None:
    """Checks of the section against the scenario's agents (called by the scenario loader). ``rangers``:
    the leaders whose beams the planner needs (a mission with a goal)."""
    for name in ("setpoint_rate", "state_rate", "range_rate", "radio_budget"):
        if getattr(hw, name) <= 0:
            raise ScenarioError(f"hardware.{name}: must be > 0, got {getattr(hw, name)}")
    if hw.setpoint_rate < 5:
        raise ScenarioError(
            f"hardware.setpoint_rate: {hw.setpoint_rate} Hz is too slow for the firmware's 0.5 s setpoint "
            "watchdog; use 20-50"
        )
    for name in ("state_rate", "range_rate"):
        if not 0.4 <= getattr(hw, name) <= 100:
            raise ScenarioError(f"hardware.{name}: a log block runs at 0.4..100 Hz, got {getattr(hw, name)}")
    for name in ("takeoff_duration", "goto_duration", "land_duration", "connect_timeout", "agent_timeout"):
        if getattr(hw, name) <= 0:
            raise ScenarioError(f"hardware.{name}: must be > 0, got {getattr(hw, name)}")
    if hw.agent_land_after <= hw.agent_timeout:
        raise ScenarioError(
            f"hardware.agent_land_after: must exceed agent_timeout {hw.agent_timeout} s, "
            f"got {hw.agent_land_after}"
        )
    for name in (
        "lost_after",
        "max_lead",
        "max_variance",
        "max_settled_variance",
        "max_acceleration",
        "max_speed",
    ):
        if getattr(hw, name) <= 0:
            raise ScenarioError(f"hardware.{name}: must be > 0, got {getattr(hw, name)}")
    if hw.mocap is not None:
        if not 1 <= hw.mocap.rate <= 100:
            raise ScenarioError(
                f"hardware.mocap.rate: external positions go at 1..100 Hz per vehicle, got {hw.mocap.rate}"
            )
        if not 1 <= hw.mocap.port <= 65535:
            raise ScenarioError(f"hardware.mocap.port: must be 1..65535, got {hw.mocap.port}")
        if not hw.mocap.host.strip():
            raise ScenarioError("hardware.mocap.host: the address of the motion-capture server is empty")
        bodies: dict[str, str] = {}
        for v in hw.vehicles:
            if v.rigid_body in bodies:
                raise ScenarioError(
                    f"hardware.vehicles ({v.agent}).body: rigid body {v.rigid_body!r} also tracks "
                    f"{bodies[v.rigid_body]}"
                )
            bodies[v.rigid_body] = v.agent
    agents_seen: dict[str, int] = {}
    uris: dict[str, int] = {}
    for k, v in enumerate(hw.vehicles):
        where = f"hardware.vehicles[{k}] ({v.agent})"
        if v.agent not in agents:
            raise ScenarioError(f"{where}: no agent named {v.agent!r} in the scenario")
        if v.agent in agents_seen:
            other = agents_seen[v.agent]
            raise ScenarioError(f"{where}: agent {v.agent} has two Crazyflies (also vehicles[{other}])")
        agents_seen[v.agent] = k
        check_uri(v.uri, f"{where}.uri")
        for deck in v.decks:
            if deck not in DECKS:
                raise ScenarioError(
                    f"{where}.decks: unknown deck {deck!r}; the decks fcswarm checks are {', '.join(DECKS)}"
                )
        if v.decks and v.agent in rangers and "multiranger" not in v.decks:
            raise ScenarioError(
                f"{where}.decks: leader {v.agent} lists no multiranger, but the planner needs its beams "
                "(a mission with a goal)"
            )
        if v.bridge and not _BRIDGE.match(v.bridge):
            raise ScenarioError(f"{where}.bridge: {v.bridge!r} must be 1-16 lower-case letters or digits")
        key = v.uri.lower().split("?")[0]
        if key in uris:
            raise ScenarioError(f"{where}.uri: duplicate URI {v.uri!r} (also vehicles[{uris[key]}])")
        uris[key] = k
    dongles: dict[str, tuple[str, int]] = {}
    named = {radio_of(v.uri) for v in hw.vehicles if v.bridge} - {
        radio_of(v.uri) for v in hw.vehicles if not v.bridge
    }
    for k, v in enumerate(hw.vehicles):
        radio = radio_of(v.uri)
        if radio.startswith("radio://") and radio not in named:  # all named: radios of several hosts
            bridge, first = dongles.setdefault(radio, (bridge_of(v), k))
            if bridge_of(v) != bridge:
                raise ScenarioError(
                    f"hardware.vehicles[{k}] ({v.agent}).bridge: {radio} is driven by bridge {bridge!r} "
                    f"(vehicles[{first}]); a Crazyradio belongs to one bridge process"
                )


def require_vehicles(hw: Hardware | None, agents: list[str]) -> None:
    """Every agent must have a Crazyflie before the bridge flies the scenario."""
    if hw is None or not hw.vehicles:
        raise ScenarioError("hardware.vehicles: the scenario lists no Crazyflies (add a [hardware] section)")
    missing = [a for a in agents if hw.vehicle(a) is None]
    if missing:
        raise ScenarioError(f"hardware.vehicles: agent {', '.join(missing)} has no Crazyflie (no uri)")


def packet_rates(hw: Hardware, leader: bool) -> tuple[float, float]:
    """(uplink, downlink) packets per second of one Crazyflie: setpoints + pings (+ external positions,
    with motion capture) up; the log blocks (one packet per block per period) + ping answers down."""
    up = hw.setpoint_rate + PING_RATE + (hw.mocap.rate if hw.mocap is not None else 0.0)
    down = hw.state_rate + (hw.range_rate if leader else 0.0) + 2.0 + PING_RATE
    return up, down


def radio_loads(hw: Hardware, leaders: set[str]) -> dict[str, tuple[float, float, int]]:
    """(uplink, downlink) packets per second and the number of Crazyflies of each Crazyradio (``radio://``
    links only), sorted by radio."""
    load: dict[str, tuple[float, float, int]] = {}
    for v in hw.vehicles:
        radio = radio_of(v.uri)
        if not radio.startswith("radio://"):
            continue
        up, down = packet_rates(hw, v.agent in leaders)
        total = load.get(radio, (0.0, 0.0, 0))
        load[radio] = (total[0] + up, total[1] + down, total[2] + 1)
    return dict(sorted(load.items()))


def budget_warnings(hw: Hardware, leaders: set[str]) -> list[str]:
    """One line per Crazyradio whose vehicles need more packets per second than it carries."""
    return [
        f"{radio}: {n} Crazyflies need {max(up, down):.0f} packets/s, more than the "
        f"{hw.radio_budget:.0f} one Crazyradio carries; lower the rates or add a radio"
        for radio, (up, down, n) in radio_loads(hw, leaders).items()
        if max(up, down) > hw.radio_budget
    ]
