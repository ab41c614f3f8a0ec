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
        self._latest: tuple[float, str] = (0.0, "")
        self._written: tuple[float, str] | None = None  # the state of the last line written
        self._broken = False  # the stream failed (a closed pipe or file): nothing more is written

    def __call__(self, t: float, status: str = "") -> None:
        self._latest = (t, status)
        now = time.monotonic()
        if self._broken or now - self._last < (0.1 if self.enabled else LOG_EVERY):
            return
        self._last = now
        self._write(self._line(now, t, status))

    def _line(self, now: float, t: float, status: str) -> str:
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
            return ", ".join(p for p in parts if p) + "\n"
        bar = "#" * int(24 * frac)
        return f"\r{self.label} [{bar:<24}] {100 * frac:5.1f}%  {done}  {status}  ({elapsed})"[:160].ljust(
            100
        )

    def _write(self, text: str) -> None:
        try:
            self.stream.write(text)
            self.stream.flush()
            self._written = self._latest
        except (OSError, ValueError):  # a closed pipe or file (`| head`, a log reader gone): the run goes on
            self._broken = True

    def close(self) -> None:
        """A terminal's line is cleared; a log that got progress lines gets the last state as its final
        line, so it ends on how the run ended rather than up to LOG_EVERY before."""
        if self._broken:
            return
        if self.enabled:
            with contextlib.suppress(OSError, ValueError):
                self.stream.write("\r" + " " * 120 + "\r")
                self.stream.flush()
        elif self._written is not None and self._latest != self._written:
            self._write(self._line(time.monotonic(), *self._latest))
