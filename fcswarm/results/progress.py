"""A one-line progress display on a terminal (stderr), redrawn in place; when stderr is piped or
redirected (a log file, CI), a plain line every :data:`LOG_EVERY` seconds instead."""

from __future__ import annotations

import contextlib
import sys
import time
from typing import TextIO

LOG_EVERY = 30.0
"""Seconds between the plain progress lines written to a stream that is not a terminal."""


class Progress:
    """Call with (simulated time, status) as a run goes; ``close()`` ends the line."""

    def __init__(self, label: str, total: float, stream: TextIO | None = None, unit: str = "s") -> None:
        self.unit = unit
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = bool(getattr(self.stream, "isatty", lambda: False)())
        self.label = label
        self.total = total
        self.started = time.monotonic()
        self._last = 0.0 if self.enabled else self.started  # a log's first line after LOG_EVERY

    def __call__(self, t: float, status: str = "") -> None:
        now = time.monotonic()
        if now - self._last < (0.1 if self.enabled else LOG_EVERY):
            return
        self._last = now
        frac = min(max(t / self.total, 0.0), 1.0) if self.total > 0 else 1.0
        width = 7 if self.enabled else 0  # the redrawn line keeps its columns
        done = (
            f"t = {t:{width}.2f} / {self.total:g} s"
            if self.unit == "s"
            else f"{t:g} / {self.total:g} {self.unit}"
        )
        elapsed = f"{now - self.started:.0f} s"
        if not self.enabled:
            parts = (f"{self.label}: {100 * frac:.0f} %", done, status, f"{elapsed} elapsed")
            text = ", ".join(p for p in parts if p) + "\n"
        else:
            bar = "#" * int(24 * frac)
            text = f"\r{self.label} [{bar:<24}] {100 * frac:5.1f}%  {done}  {status}  ({elapsed})"[
                :160
            ].ljust(100)
        try:
            self.stream.write(text)
            self.stream.flush()
        except (OSError, ValueError):  # a closed pipe or file (`| head`, a log reader gone): the run goes on
            self._last = float("inf")

    def close(self) -> None:
        if self.enabled and self._last != float("inf"):
            with contextlib.suppress(OSError, ValueError):
                self.stream.write("\r" + " " * 120 + "\r")
                self.stream.flush()
