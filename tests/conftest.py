"""Shared fixtures: the shipped scenarios and a runner of the ``fcswarm`` command in-process."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import pytest

from fcswarm import cli
from fcswarm.config.scenario import Scenario, load


@dataclasses.dataclass
class CommandResult:
    code: int
    out: str
    err: str


@pytest.fixture
def fcswarm(capsys: pytest.CaptureFixture[str]) -> Callable[..., CommandResult]:
    """Run ``fcswarm ARGS...`` in this process and return its exit code and output."""

    def run(*args: str) -> CommandResult:
        try:
            code = cli.main(list(args))
        except SystemExit as exc:  # argparse usage errors
            code = int(exc.code or 0)
        captured = capsys.readouterr()
        return CommandResult(code, captured.out, captured.err)

    return run


@pytest.fixture(scope="session")
def paper_sim() -> Scenario:
    return load("paper-sim")


def pytest_terminal_summary(terminalreporter: Any) -> None:
    """The fault matrix rows of this session, as one table (tests/faults/test_matrix.py)."""
    from tests.faults.test_matrix import MATRIX

    if MATRIX:
        terminalreporter.section("fault matrix")
        for line in MATRIX:
            terminalreporter.write_line(line)
