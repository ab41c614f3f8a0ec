"""Reference-runner flights for the scenario tests, flown two at a time in child processes: each takes
one core for seconds to a minute, so on a 2-core machine this halves the tests' wall time. A flight
function must be importable (module level) and return only what its tests read, which crosses back by
pickle."""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from typing import Any


def two_at_a_time(fly: Callable[..., Any], runs: dict[Any, tuple[Any, ...]]) -> dict[Any, Any]:
    """``fly(*args)`` for each run's args, by run name."""
    with ProcessPoolExecutor(2) as pool:
        futures = {name: pool.submit(fly, *args) for name, args in runs.items()}
        return {name: f.result() for name, f in futures.items()}
