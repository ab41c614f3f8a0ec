"""Link health, MAVLink style: one row per in-neighbour of an agent, and the rule that names its state.

A row joins what the receiver knows of one link: the last sequence number and the loss counted from the
gaps between sequence numbers (``wire.Decoder``), the age of the newest sample (mission time), the rate
samples arrived at since the last table, the age of the sender's last HEARTBEAT (wall time) and whether
its Zenoh liveliness token is present. The state:

``live``   the newest sample is at most ``links.stale_after`` old;
``stale``  older than that (the agent leaves the neighbour out of eqs. 3–6), but not lost;
``lost``   the liveliness token is gone, or the newest sample (or, before any sample, the heartbeat) is
           older than ``links.lost_after``.

Agents publish their table (msgpack) on ``agent/<name>/health`` at ``links.health_rate`` and keep each
table in their records; ``fcswarm status`` shows the tables of a whole swarm.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

from fcswarm.config.scenario import Links

STATES = ("live", "stale", "lost")


@dataclass(frozen=True)
class LinkRow:
    """What one receiver knows about one incoming link."""

    source: str
    """The in-neighbour (an agent's name, or "V" for the virtual leader)."""
    seq: int | None
    received: int
    lost: int
    age: float | None
    """Mission time since the newest sample's stamp [s]; ``None`` before the first sample."""
    rate: float
    """Samples per second of wall time since the previous table."""
    heartbeat_age: float | None
    """Wall time since the sender's last HEARTBEAT [s]; ``None`` if none was heard."""
    alive: bool
    state: str

    @property
    def loss(self) -> float:
        """The fraction of the sender's frames that never arrived (from sequence gaps)."""
        total = self.received + self.lost
        return self.lost / total if total else 0.0


def link_state(age: float | None, heartbeat_age: float | None, alive: bool, links: Links) -> str:
    """``live``, ``stale`` or ``lost`` (see the module docstring)."""
    if not alive:
        return "lost"
    if age is None:  # nothing heard yet: lost only if the sender is silent altogether
        return "lost" if heartbeat_age is None or heartbeat_age > links.lost_after else "stale"
    if age > links.lost_after:
        return "lost"
    return "live" if age <= links.stale_after + 1e-9 else "stale"


def table(name: str, t: float, mode: str, rows: list[LinkRow], alarms: list[str]) -> dict[str, Any]:
    """The msgpack record of an agent's link table at mission time ``t``."""
    return {
        "agent": name,
        "t": t,
        "mode": mode,
        "alarms": alarms,
        "links": [{**asdict(r), "loss": r.loss} for r in rows],
    }


_NUMBER = (int, float)
_ROW = {
    "source": (str,),
    "seq": (int, type(None)),
    "received": (int,),
    "lost": (int,),
    "age": (*_NUMBER, type(None)),
    "rate": _NUMBER,
    "heartbeat_age": (*_NUMBER, type(None)),
    "alive": (bool,),
    "state": (str,),
    "loss": _NUMBER,
}


def valid_table(table: Any) -> bool:
    """Whether a received record has the shape :func:`table` gives (tables travel unsigned: a malformed
    or hostile one is dropped, never shown)."""
    if not isinstance(table, dict):
        return False
    head = {"agent": (str,), "t": _NUMBER, "mode": (str,), "alarms": (list,), "links": (list,)}
    if any(not isinstance(table.get(k), types) for k, types in head.items()):
        return False
    if not all(isinstance(a, str) for a in table["alarms"]):
        return False
    return all(
        isinstance(r, dict) and all(isinstance(r.get(k), types) for k, types in _ROW.items())
        for r in table["links"]
    )


def format_tables(tables: dict[str, dict[str, Any]], now: float | None = None) -> str:
    """A terminal table of every agent's links: one line per (receiver, source) link."""
    head = f"{'agent':<8} {'mode':<12} {'from':<6} {'state':<6} {'age ms':>7} {'rate Hz':>8} "
    head += f"{'loss %':>7} {'seq':>4} {'hb s':>5}  alarms"
    lines = [head, "-" * len(head)]
    for name in sorted(tables):
        tab = tables[name]
        alarms = ", ".join(tab.get("alarms", [])) or ""
        rows = tab.get("links", []) or [None]
        for k, r in enumerate(rows):
            first = k == 0
            left = f"{name if first else '':<8} {tab.get('mode', '?') if first else '':<12} "
            if r is None:
                lines.append(left + "(no in-neighbours)")
                continue
            age = "-" if r["age"] is None else f"{1e3 * r['age']:.0f}"
            hb = "-" if r["heartbeat_age"] is None else f"{r['heartbeat_age']:.1f}"
            seq = "-" if r["seq"] is None else str(r["seq"])
            lines.append(
                left + f"{r['source']:<6} {r['state']:<6} {age:>7} {r['rate']:>8.1f} "
                f"{100 * r['loss']:>7.1f} {seq:>4} {hb:>5}  {alarms if first else ''}"
            )
    if now is not None and tables:
        oldest = min(tab.get("t", math.nan) for tab in tables.values())
        lines.append(f"{len(tables)} agents; oldest table at t = {oldest:.1f} s")
    return "\n".join(lines)
