"""The command bound every body server enforces, whoever sent the command.

An agent saturates its own command at ``controller.u_max`` (:func:`agent.protocol.limit_command`), but a
body must not rely on that: the world process and each hardware bridge scale down any command they
receive to the same bound before they apply it. The bound admits the float32 rounding a command picks up
on the wire (:data:`WIRE_SLACK`), so an agent's saturated command passes unchanged and a distributed run
stays equal to the reference runner's.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

WIRE_SLACK = 1e-6
"""Relative slack of a body's bound: float32 carries 24 bits (a relative rounding of 6e-8)."""


def saturate(u: Any, limit: float) -> np.ndarray:
    """u scaled down to ‖u‖ ≤ limit, direction kept: one command (3,) or many (N, 3), row by row (one
    command in float arithmetic: numpy's calls cost more than the sum, to the same bits)."""
    u = np.asarray(u, float)
    if u.shape == (3,):
        x, y, z = u.tolist()
        return u * min(1.0, limit / max(math.sqrt(x * x + y * y + z * z), 1e-300))  # type: ignore[no-any-return]
    norm = np.linalg.norm(u, axis=-1, keepdims=True)
    return u * np.minimum(1.0, limit / np.maximum(norm, 1e-300))  # type: ignore[no-any-return]


def accepted(u: Any, u_max: float) -> np.ndarray:
    """The command a body applies when it receives ``u``: at most ``u_max`` (plus the wire's rounding)."""
    return saturate(u, u_max * (1.0 + WIRE_SLACK)) if np.isfinite(u_max) else np.asarray(u, float)
