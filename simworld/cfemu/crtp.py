"""CRTP as cflib 0.1.34 and the Crazyflie firmware frame it (docs/crazyflie.md §2). Pure functions.

A datagram is one CRTP packet: byte 0 the header ``port << 4 | link bits | channel`` (the link bits 3–2
are ignored on receive), then 0–30 bytes of payload.
"""

from __future__ import annotations

import math
import struct

MAX_PAYLOAD = 30
PROTOCOL_VERSION = 12

PORT_CONSOLE = 0
PORT_PARAM = 2
PORT_COMMANDER = 3
PORT_MEM = 4
PORT_LOG = 5
PORT_LOCALIZATION = 6
PORT_SETPOINT_GENERIC = 7
PORT_SETPOINT_HL = 8
PORT_SUPERVISOR = 9
PORT_PLATFORM = 13
PORT_LINK = 15

# Log/param type codes (cflib LogTocElement.types / ParamTocElement.types)
LOG_TYPES: dict[int, tuple[str, int]] = {
    1: ("<B", 1),
    2: ("<H", 2),
    3: ("<L", 4),
    4: ("<b", 1),
    5: ("<h", 2),
    6: ("<i", 4),
    7: ("<f", 4),
    8: ("<e", 2),
}
LOG_UINT8, LOG_UINT16, LOG_UINT32, LOG_INT8, LOG_INT16, LOG_INT32, LOG_FLOAT, LOG_FP16 = range(1, 9)
PARAM_TYPES: dict[int, str] = {
    0x08: "<B",
    0x09: "<H",
    0x0A: "<L",
    0x0B: "<Q",
    0x00: "<b",
    0x01: "<h",
    0x02: "<i",
    0x03: "<q",
    0x05: "<e",
    0x06: "<f",
    0x07: "<d",
}
PARAM_UINT8, PARAM_UINT16, PARAM_FLOAT = 0x08, 0x09, 0x06
PARAM_READ_ONLY = 0x40

_INT_RANGE = {"B": (0, 255), "H": (0, 65535), "L": (0, 2**32 - 1), "Q": (0, 2**64 - 1)}
_INT_RANGE.update({"b": (-128, 127), "h": (-32768, 32767), "i": (-(2**31), 2**31 - 1)})
_INT_RANGE["q"] = (-(2**63), 2**63 - 1)


def header(port: int, channel: int) -> int:
    """The header byte cflib sends (link bits set to 11)."""
    return ((port & 0x0F) << 4) | 0x0C | (channel & 0x03)


def split_header(byte: int) -> tuple[int, int]:
    """(port, channel) of a header byte; the link bits are ignored, as cflib and the firmware do."""
    return (byte & 0xF0) >> 4, byte & 0x03


def is_null(byte: int) -> bool:
    """Port 15 channel 3 (0xFF, 0xF3): the radio's poll packet, ignored by the firmware."""
    return (byte & 0xF3) == 0xF3


def pack_value(fmt: str, value: float) -> bytes:
    """``value`` in the struct format ``fmt``: floats as they are, integers truncated toward zero and
    saturated, as a C cast in the firmware's log engine would do for in-range values."""
    code = fmt[-1]
    if code in "efd":
        if code == "e":
            value = max(-65504.0, min(65504.0, value)) if math.isfinite(value) else value
        return struct.pack(fmt, value)
    lo, hi = _INT_RANGE[code]
    number = int(value) if math.isfinite(value) else 0
    return struct.pack(fmt, max(lo, min(hi, number)))


def decompress_quaternion(comp: int) -> tuple[float, float, float, float]:
    """[qx, qy, qz, qw] from the firmware's 32-bit "smallest three" encoding (quatcompress.h): 2 bits
    for the index of the largest component, then 3 × (sign bit + 9-bit magnitude scaled by 1/√2)."""
    q = [0.0, 0.0, 0.0, 0.0]
    mask = (1 << 9) - 1
    largest = comp >> 30
    squares = 0.0
    for i in range(3, -1, -1):
        if i != largest:
            magnitude = comp & mask
            negative = (comp >> 9) & 1
            comp >>= 10
            q[i] = magnitude / mask / math.sqrt(2.0) * (-1.0 if negative else 1.0)
            squares += q[i] * q[i]
    q[largest] = math.sqrt(max(0.0, 1.0 - squares))
    return q[0], q[1], q[2], q[3]
