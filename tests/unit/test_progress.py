"""The progress display: redrawn in place on a terminal, a plain line now and then in a log."""

from __future__ import annotations

import io

from fcswarm.results import progress
from fcswarm.results.progress import Progress


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_a_log_gets_a_plain_line_every_log_every_seconds_and_none_before(monkeypatch):
    log = io.StringIO()
    bar = Progress("experiment1 sweep", 720, log, unit="runs")
    bar(3, "1 failed")  # less than LOG_EVERY after the start: nothing yet
    assert log.getvalue() == ""
    monkeypatch.setattr(progress, "LOG_EVERY", 0.0)
    bar(360, "1 failed")
    bar.close()
    lines = log.getvalue().splitlines()
    assert len(lines) == 1 and "\r" not in log.getvalue()
    assert lines[0].startswith("experiment1 sweep: 50 %, 360 / 720 runs, 1 failed, ")
    assert lines[0].endswith(" s elapsed")


def test_a_log_ends_on_the_last_state_once_it_got_progress_lines(monkeypatch):
    log = io.StringIO()
    bar = Progress("experiment1 sweep", 720, log, unit="runs")
    monkeypatch.setattr(progress, "LOG_EVERY", 0.0)
    bar(360, "1 failed")
    monkeypatch.setattr(progress, "LOG_EVERY", 1e9)
    bar(720, "2 failed")  # within LOG_EVERY of the last line: not written yet
    bar.close()
    lines = log.getvalue().splitlines()
    assert len(lines) == 2 and lines[1].startswith("experiment1 sweep: 100 %, 720 / 720 runs, 2 failed, ")
    quiet = io.StringIO()
    short = Progress("experiment1 sweep", 720, quiet, unit="runs")
    short(720)  # a run shorter than LOG_EVERY leaves a log untouched, at the end too
    short.close()
    assert quiet.getvalue() == ""


def test_a_terminal_gets_one_line_redrawn_and_cleared_at_the_end():
    tty = _Terminal()
    bar = Progress("experiment1/paper", 60.0, tty)
    bar(12.3456, "shrink")
    assert tty.getvalue().startswith("\rexperiment1/paper [####") and "t =   12.35 / 60 s" in tty.getvalue()
    bar.close()
    assert tty.getvalue().endswith("\r") and "\n" not in tty.getvalue()


class _ClosedPipe(io.StringIO):
    def write(self, text: str) -> int:
        raise BrokenPipeError(32, "Broken pipe")


def test_a_closed_pipe_ends_the_display_not_the_run(monkeypatch):
    monkeypatch.setattr(progress, "LOG_EVERY", 0.0)
    bar = Progress("experiment1 sweep", 720, _ClosedPipe(), unit="runs")
    bar(1)  # `fcswarm sweep ... 2>&1 | head` after head has exited
    bar(2)
    bar.close()
