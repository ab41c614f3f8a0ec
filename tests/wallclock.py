"""What a wall-clock run's numbers mean only if its host kept the clock: the fault matrix and the cfemu
mission skip a run whose world (or bridges) missed too many ticks, naming the fraction, never pass it."""

from __future__ import annotations

from typing import Any

MAX_MISSED = 0.3
"""A run whose world missed more than this fraction of its ticks did not keep its clock: the host was too
busy (CPU taken by other guests shows as steal time), and the run says nothing about what it tests. Runs
on this 2-core machine that kept their clock missed 2-28 % of their ticks; runs beside other work or on
a host with 10-20 % steal, 33-78 %."""


def missed(metrics: dict[str, Any]) -> float:
    """The fraction of its ticks a run's world or bridges missed (its metrics.json)."""
    return float(metrics["distributed"]["missed_tick_fraction"] or 0.0)
