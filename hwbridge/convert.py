"""Log values as the Crazyflie firmware reports them → fcswarm's units (SI, world frame, z up). Pure.

The Crazyflie's world frame is the positioning system's (Lighthouse, Loco or motion capture: right-handed,
z up); fcswarm takes it as its own world frame, and yaw is held at 0 so the multi-ranger's front, left, …
beams point along +x, +y, … as in simworld.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

GRAVITY = 9.81
"""The firmware's GRAVITY_MAGNITUDE: the unit of ``stateEstimate.a*`` [m/s² per g]."""
INVALID_MM = 8000
"""A multi-ranger reading at or above this [mm] is "nothing in range" (the deck writes 32767 for an
invalid reading; cflib's multiranger helper also drops everything ≥ 8000 mm)."""
POSITION_VARIABLES = tuple(f"stateEstimate.{n}" for n in ("x", "y", "z"))
VELOCITY_VARIABLES = tuple(f"stateEstimate.{n}" for n in ("vx", "vy", "vz"))
ACC_VARIABLES = tuple(f"stateEstimate.{n}" for n in ("ax", "ay", "az"))
STATE_BLOCK = (
    *((n, "float") for n in POSITION_VARIABLES),
    *((n, "FP16") for n in VELOCITY_VARIABLES),
    *((n, "FP16") for n in ACC_VARIABLES),
)
"""One log block, 12 + 6 + 6 = 24 of its 26 bytes: position as floats, velocity and acceleration
fetched as half floats (the firmware converts), so all three are sampled together at one rate."""
RANGE_BEAMS = ("front", "back", "left", "right", "up", "zrange")


def position_velocity(values: Mapping[str, float]) -> tuple[np.ndarray, np.ndarray]:
    """stateEstimate.{x,y,z} [m] and .{vx,vy,vz} [m/s] (already SI, world frame)."""
    p = np.array([float(values[n]) for n in POSITION_VARIABLES])
    return p, np.array([float(values[n]) for n in VELOCITY_VARIABLES])


def acceleration(values: Mapping[str, float]) -> np.ndarray:
    """stateEstimate.{ax,ay,az} arrive in g, world frame, with gravity already removed from az by the
    firmware (az ≈ 0 at hover): multiply by g to get m/s²."""
    a: np.ndarray = np.array([float(values[n]) for n in ACC_VARIABLES]) * GRAVITY
    return a


def range_metres(mm: float, max_range: float) -> float | None:
    """One multi-ranger reading [mm] in metres, or ``None`` for nothing in range (invalid readings,
    and readings beyond the scenario's sensor range)."""
    if mm >= INVALID_MM or mm < 0:
        return None
    r = mm / 1000.0
    return None if r > max_range else r


def ranges(mm: Mapping[str, float], beams: tuple[str, ...], max_range: float) -> dict[str, float | None]:
    """The scenario's beams from a multi-ranger sample ``{front, back, left, right, up, zrange: mm}``
    (simworld's ``down`` beam is the deck's ``zrange``)."""
    return {b: range_metres(float(mm["zrange" if b == "down" else b]), max_range) for b in beams}
