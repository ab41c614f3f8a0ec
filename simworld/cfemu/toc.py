"""The log and parameter tables of contents of the emulated Crazyflie (a subset of a real firmware
build: what the bridge and cflib's helpers use; names, types and units of docs/crazyflie.md §1.4–1.5).

Entries are answered in the V2 form (protocol ≥ 4): ``[cmd, id u16, type, group\\0, name\\0]``, no
padding, no "extended" flag. The CRC is a CRC32 of the table's content, so a cached TOC is reused only
when it is the same table.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

from simworld.cfemu.crtp import (
    LOG_FLOAT,
    LOG_INT16,
    LOG_UINT8,
    LOG_UINT16,
    LOG_UINT32,
    PARAM_FLOAT,
    PARAM_READ_ONLY,
    PARAM_UINT8,
    PARAM_UINT16,
)


@dataclass(frozen=True)
class TocEntry:
    group: str
    name: str
    type: int
    """Log: LOG_* type code. Param: PARAM_* code, with PARAM_READ_ONLY or-ed in for read-only ones."""

    @property
    def full(self) -> str:
        return f"{self.group}.{self.name}"

    def item(self) -> bytes:
        """The TOC item's bytes after ``[cmd, id u16]``."""
        return bytes([self.type]) + self.group.encode() + b"\0" + self.name.encode() + b"\0"


def _log(group: str, type_: int, *names: str) -> list[TocEntry]:
    return [TocEntry(group, n, type_) for n in names]


LOG_TOC: tuple[TocEntry, ...] = tuple(
    _log("stateEstimate", LOG_FLOAT, "x", "y", "z", "vx", "vy", "vz", "ax", "ay", "az")
    + _log("stateEstimate", LOG_FLOAT, "roll", "pitch", "yaw", "qx", "qy", "qz", "qw")
    + _log("stateEstimateZ", LOG_INT16, "x", "y", "z", "vx", "vy", "vz", "ax", "ay", "az")
    + _log("stateEstimateZ", LOG_UINT32, "quat")
    + _log("stateEstimateZ", LOG_INT16, "rateRoll", "ratePitch", "rateYaw")
    + _log("range", LOG_UINT16, "front", "back", "left", "right", "up", "zrange")
    + _log("kalman", LOG_FLOAT, "varPX", "varPY", "varPZ")
    + _log("pm", LOG_FLOAT, "vbat")
    + _log("pm", LOG_UINT8, "state")
    + _log("supervisor", LOG_UINT16, "info")
)

RO = PARAM_READ_ONLY
PARAM_TOC: tuple[TocEntry, ...] = (
    TocEntry("stabilizer", "estimator", PARAM_UINT8),
    TocEntry("stabilizer", "controller", PARAM_UINT8),
    TocEntry("stabilizer", "stop", PARAM_UINT8),
    TocEntry("commander", "enHighLevel", PARAM_UINT8),
    TocEntry("hlCommander", "groupmask", PARAM_UINT8),
    TocEntry("kalman", "resetEstimation", PARAM_UINT8),
    TocEntry("kalman", "initialX", PARAM_FLOAT),
    TocEntry("kalman", "initialY", PARAM_FLOAT),
    TocEntry("kalman", "initialZ", PARAM_FLOAT),
    TocEntry("locSrv", "extPosStdDev", PARAM_FLOAT),
    TocEntry("crtpsrv", "echoDelay", PARAM_UINT16),
    TocEntry("deck", "bcMultiranger", PARAM_UINT8 | RO),
    TocEntry("deck", "bcFlow2", PARAM_UINT8 | RO),
    TocEntry("deck", "bcLighthouse4", PARAM_UINT8 | RO),
    TocEntry("deck", "bcDWM1000", PARAM_UINT8 | RO),
    TocEntry("deck", "bcZRanger2", PARAM_UINT8 | RO),
)

PARAM_DEFAULTS: dict[str, float] = {
    "stabilizer.estimator": 0,  # auto
    "stabilizer.controller": 0,  # auto (= PID)
    "stabilizer.stop": 0,
    "commander.enHighLevel": 0,
    "hlCommander.groupmask": 0,
    "kalman.resetEstimation": 0,
    "kalman.initialX": 0.0,
    "kalman.initialY": 0.0,
    "kalman.initialZ": 0.0,
    "locSrv.extPosStdDev": 0.01,
    "crtpsrv.echoDelay": 0,
    "deck.bcMultiranger": 0,
    "deck.bcFlow2": 0,
    "deck.bcLighthouse4": 0,
    "deck.bcDWM1000": 0,
    "deck.bcZRanger2": 0,
}


def crc(toc: tuple[TocEntry, ...]) -> int:
    return zlib.crc32(b"".join(e.item() for e in toc)) & 0xFFFFFFFF


LOG_INDEX = {e.full: k for k, e in enumerate(LOG_TOC)}
PARAM_INDEX = {e.full: k for k, e in enumerate(PARAM_TOC)}
