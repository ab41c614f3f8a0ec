"""Exceptions that reach the user as one-line messages.

Every error a user can cause (a malformed scenario, a bad flag, an unreadable file, a graph that breaks
Assumption 1) is raised as a subclass of :class:`FcswarmError`. The command line prints ``str(error)`` on
one line and exits non-zero; it never shows a traceback for these.
"""

from __future__ import annotations


class FcswarmError(Exception):
    """A problem the user can fix; its message is one line that names the offending entry."""

    exit_code = 2


class ScenarioError(FcswarmError):
    """A scenario file (or a ``--set`` override) is malformed or inconsistent."""


class TopologyError(FcswarmError):
    """The interaction graph violates Assumption 1 or a derived condition (Lemma 1, W ≥ 0, spacing).

    ``violations`` holds one line per problem; ``str(error)`` joins them.
    """

    exit_code = 1

    def __init__(self, violations: list[str]) -> None:
        self.violations = list(violations)
        super().__init__("\n".join(self.violations))
