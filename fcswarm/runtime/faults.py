"""Fault injection: what a run's ``--faults FILE`` does to the links, applied where samples are received.

A fault file is TOML with one ``[[faults]]`` table per fault (times are mission time, seconds)::

    [[faults]]
    kind = "drop-edge"      # samples from `src` never reach `dst` between start and end
    src = "L2"              # an agent name, or "V" for the virtual leader (the planner)
    dst = "L1"
    start = 10.0
    end = 20.0              # optional: restored then

    [[faults]]
    kind = "loss"           # drop each sample with probability `fraction` (seeded)
    fraction = 0.2
    src = "L2"              # optional: every source when absent
    dst = "L1"              # optional: every receiver when absent
    seed = 1

    [[faults]]
    kind = "delay"          # hold each sample back by `delay` ± `jitter` seconds
    delay = 0.05
    jitter = 0.01

    [[faults]]
    kind = "partition"      # no sample crosses between `group` and the rest between start and end
    group = ["L1", "F1"]    # agent names, and "V" to put the planner on this side
    start = 10.0
    end = 15.0

    [[faults]]
    kind = "cut"            # cut the real link between two agents' namespaces (needs launch --netns):
    src = "L1"              # nothing passes either way between start and end; Zenoh's lease closes
    dst = "L2"              # the connection, which comes back after the end
    start = 10.0
    end = 15.0

    [[faults]]
    kind = "kill"           # SIGKILL a process at `start` (or "freeze": SIGSTOP from start to end)
    process = "F1"          # an agent's name, "planner" or "world"
    start = 5.0
    restart = 8.0           # optional (kill only): start it again then; it fetches the served scenario

Faults need the wall clock: in lockstep a lost sample would stop the tick. Every fault a receiver applies is
counted in its receive audit (``links.json``).

A fault file is untrusted input, read within the limits of :mod:`fcswarm.config.tomlio` (1 MiB, nesting) and
checked at load: at most :data:`MAX_FAULTS` faults, times at most :data:`MAX_FAULT_TIME`, ``delay`` +
``jitter`` at most :data:`MAX_FAULT_DELAY`, ``fraction`` a probability.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass, field
from typing import Literal

from fcswarm.config import schema
from fcswarm.config.scenario import MAX_DURATION, VIRTUAL_LEADER, Scenario
from fcswarm.config.schema import show_number
from fcswarm.config.tomlio import one_line, parse_document, read_text
from fcswarm.errors import ScenarioError

_INF = {"allow_inf": True}

MAX_FAULTS = 256
"""The most faults in one file: every receiver checks each sample against every fault, and the launcher
every kill or freeze at every poll. The fault matrix uses one per run."""
MAX_FAULT_TIME = MAX_DURATION
"""The latest ``start``, ``end`` or ``restart`` [s] (``end`` and ``restart`` may also be absent, i.e.
never): no later than the longest mission (:data:`fcswarm.config.scenario.MAX_DURATION`); the launcher and the
receivers turn them into waits and timers."""
MAX_FAULT_DELAY = 5.0
"""The longest ``delay`` + ``jitter`` [s]: each held sample is a live timer thread in its receiver
(hundreds a second at a 100 Hz tick), and a sample older than ``links.lost_after`` (1 s by default) only
counts as lost anyway."""


@dataclass(frozen=True)
class Fault:
    """One injected fault (see the module docstring)."""

    kind: Literal["drop-edge", "loss", "delay", "partition", "cut", "kill", "freeze"]
    process: str | None = None
    """For kill and freeze: an agent's name, "planner" or "world"."""
    src: str | None = None
    dst: str | None = None
    start: float = 0.0
    end: float = field(default=math.inf, metadata=_INF)
    fraction: float = 0.0
    delay: float = 0.0
    jitter: float = 0.0
    seed: int = 0
    group: tuple[str, ...] = ()
    """For a partition: the agents (and "V") cut off from the others."""
    restart: float = field(default=math.inf, metadata=_INF)
    """For a kill: the mission time at which the launcher starts the process again."""

    def active(self, t: float) -> bool:
        return self.start <= t < self.end

    def applies(self, src: str, dst: str) -> bool:
        if self.kind == "partition":
            return (src in self.group) != (dst in self.group)
        return (self.src is None or self.src == src) and (self.dst is None or self.dst == dst)


@dataclass(frozen=True)
class FaultFile:
    faults: tuple[Fault, ...] = ()


def load_faults(path: str, s: Scenario) -> tuple[Fault, ...]:
    """Read and check a fault file against the scenario; errors (one line) name the offending entry."""
    try:
        return _check_faults(path, s)
    except ScenarioError as exc:
        raise ScenarioError(one_line(str(exc))) from None
    except RecursionError:  # pragma: no cover - parse_document refuses deep nesting first
        raise ScenarioError(one_line(f"{path}: nested too deeply")) from None


def _check_faults(path: str, s: Scenario) -> tuple[Fault, ...]:
    data = parse_document(read_text(path, "the fault file"), path)
    entries = data.get("faults")
    if isinstance(entries, list) and len(entries) > MAX_FAULTS:
        raise ScenarioError(f"{path}: faults: {len(entries)} entries, more than the limit of {MAX_FAULTS}")
    try:
        faults = schema.build(FaultFile, data).faults
    except ScenarioError as exc:
        raise ScenarioError(f"{path}: {exc}") from None
    names = {a.name for a in s.agents} | {VIRTUAL_LEADER}
    edges = {(src, dst) for src, dst, _ in s.directed_edges()}
    faulted: set[str] = set()
    for k, f in enumerate(faults):
        where = f"{path}: faults[{k}] ({f.kind})"
        for end in (f.src, f.dst, *f.group):
            if end is not None and end not in names:
                raise ScenarioError(f"{where}: unknown agent {end!r}")
        if f.kind == "partition" and not 0 < len(set(f.group)) < len(names):
            raise ScenarioError(f"{where}: a partition needs a group of some, not all, agents")
        if f.kind != "partition" and f.group:
            raise ScenarioError(f"{where}: only a partition takes a group")
        if f.restart != math.inf and (f.kind != "kill" or f.restart <= f.start):
            raise ScenarioError(f"{where}: restart needs kind 'kill' and restart > start")
        if f.restart != math.inf and f.process in ("planner", "world"):
            raise ScenarioError(
                f"{where}: only an agent can be restarted (a new planner or world would start from the "
                "scenario's initial state, not the swarm's)"
            )
        if f.kind in ("kill", "freeze") and f.process in faulted:
            raise ScenarioError(f"{where}: {f.process} already has a kill or freeze fault; one per process")
        if f.kind in ("kill", "freeze"):
            faulted.add(str(f.process))
        if f.kind in ("drop-edge", "cut") and (f.src is None or f.dst is None):
            raise ScenarioError(f"{where}: a dropped edge or a cut link needs both src and dst")
        if f.kind == "cut" and (
            VIRTUAL_LEADER in (f.src, f.dst)
            or not ({(f.src, f.dst), (f.dst, f.src)} & edges)
            or math.isinf(f.end)
        ):
            raise ScenarioError(f"{where}: a cut needs two agents joined by an edge, and an end")
        if f.kind == "drop-edge" and (f.src, f.dst) not in edges:
            raise ScenarioError(f"{where}: the graph has no edge {f.src} -> {f.dst}")
        if f.end <= f.start or f.start < 0:
            raise ScenarioError(f"{where}: needs 0 <= start < end, got start {f.start}, end {f.end}")
        if f.kind == "loss" and not 0 < f.fraction <= 1:
            raise ScenarioError(f"{where}: fraction must be in (0, 1], got {f.fraction}")
        if f.kind == "delay" and (f.delay <= 0 or f.jitter < 0 or f.jitter > f.delay):
            raise ScenarioError(f"{where}: needs delay > 0 and 0 <= jitter <= delay")
        for name in ("start", "end", "restart"):
            value = getattr(f, name)
            if value != math.inf and value > MAX_FAULT_TIME:
                never = "" if name == "start" else " (leave it out for never)"
                most, got = show_number(MAX_FAULT_TIME), show_number(value)
                raise ScenarioError(f"{where}: {name} must be at most {most} s{never}, got {got}")
        if not 0 <= f.fraction <= 1:
            raise ScenarioError(
                f"{where}: fraction is a probability in [0, 1], got {show_number(f.fraction)}"
            )
        if f.delay < 0 or f.jitter < 0 or f.jitter > f.delay or f.delay + f.jitter > MAX_FAULT_DELAY:
            most = show_number(MAX_FAULT_DELAY)
            raise ScenarioError(
                f"{where}: needs 0 <= jitter <= delay and delay + jitter <= {most} s, got delay "
                f"{show_number(f.delay)}, jitter {show_number(f.jitter)}"
            )
        if f.kind in ("kill", "freeze") and f.process not in (names - {VIRTUAL_LEADER}) | {
            "planner",
            "world",
        }:
            raise ScenarioError(
                f"{where}: process must be an agent's name, 'planner' or 'world', got {f.process!r}"
            )
        if f.kind == "freeze" and math.isinf(f.end):
            raise ScenarioError(f"{where}: a freeze needs an end")
    return faults


class Injector:
    """Decides, for a receiver, what happens to each sample: delivered, dropped or delayed."""

    def __init__(self, faults: tuple[Fault, ...], receiver: str) -> None:
        self.faults = [
            f
            for f in faults
            if f.kind in ("drop-edge", "loss", "delay", "partition") and f.dst in (None, receiver)
        ]
        self.receiver = receiver
        self._rng = {id(f): random.Random(f.seed) for f in self.faults}
        self.applied: dict[str, int] = {}

    def __bool__(self) -> bool:
        return bool(self.faults)

    def verdict(self, src: str, t: float) -> float | None:
        """``None`` to drop the sample from ``src`` stamped ``t``; else the delay [s] to deliver it after."""
        delay = 0.0
        for f in self.faults:
            if not (f.active(t) and f.applies(src, self.receiver)):
                continue
            cut = f.kind in ("drop-edge", "partition")
            if cut or (f.kind == "loss" and self._rng[id(f)].random() < f.fraction):
                self.applied[f.kind] = self.applied.get(f.kind, 0) + 1
                return None
            if f.kind == "delay":
                delay += f.delay + self._rng[id(f)].uniform(-f.jitter, f.jitter)
                self.applied["delay"] = self.applied.get("delay", 0) + 1
        return delay
