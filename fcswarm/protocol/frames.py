"""MAVLink 2 framing with precompiled structs: the per-frame path of :mod:`fcswarm.protocol.wire`.

pymavlink builds a message object, a header object and a CRC object for every frame it packs, and as many
again for every frame it parses; at a few frames per agent per tick that was most of an agent's CPU. This
module packs and parses the same bytes with the layouts pymavlink's generated dialect already holds (each
message class's wire-order ``unpacker`` struct, ``orders``, ``lengths`` and ``crc_extra``), so the dialect
stays the one definition of every message; ``tests/unit/test_frames.py`` checks the bytes against
pymavlink's own ``pack()`` and ``decode()`` for every message fcswarm sends, signed and unsigned.

Framing (docs/wire.md §1): header ``FD len incompat compat seq sysid compid msgid[3]``, the payload in wire
order with its trailing zero bytes cut (at least one byte stays), CRC-16/MCRF4XX over everything after the
magic byte plus the message's CRC extra, then, when signed, link id, a 48-bit timestamp and the first 6
bytes of SHA-256(secret, everything before them).
"""

from __future__ import annotations

import hashlib
import struct
from collections.abc import Sequence
from typing import Any, NamedTuple

from fcswarm.protocol.dialect import fcswarm_v20 as mav

MAGIC = 0xFD
HEADER = struct.Struct("<BBBBBBBHB")
CRC = struct.Struct("<H")
SIGNATURE_LINK = struct.Struct("<BQ")
SIGNED = 0x01
"""MAVLINK_IFLAG_SIGNED: the frame carries a 13-byte signature block."""
SIGNATURE_LEN = 13


def _crc_slow(data: bytes, crc: int) -> int:
    c = mav.x25crc()
    c.crc = crc
    c.accumulate(data)
    return int(c.crc)


crc16 = mav.mcrf4xx if mav.mcrf4xx is not None else _crc_slow
"""CRC-16/MCRF4XX (``crc16(data, 0xFFFF)``): fastcrc's, as pymavlink uses it, else pymavlink's own."""


class Layout:
    """One message's wire layout, taken from its pymavlink class: the struct of its payload in wire
    order, which declared field goes where, and its CRC extra."""

    def __init__(self, msgtype: Any) -> None:
        self.id: int = msgtype.id
        self.name: str = msgtype.msgname
        self.crc_extra = bytes([msgtype.crc_extra])
        self.struct: struct.Struct = msgtype.unpacker
        lengths = msgtype.lengths  # wire order
        wire_index = msgtype.orders  # declared field i sits at wire position orders[i]
        declared_at = {w: i for i, w in enumerate(wire_index)}
        self._wire: list[tuple[int, int]] = [(declared_at[w], lengths[w]) for w in range(len(lengths))]
        starts = [sum(lengths[:w]) for w in range(len(lengths))]
        self._fields: list[tuple[str, int, int]] = [
            (name, starts[wire_index[i]], msgtype.array_lengths[wire_index[i]])
            for i, name in enumerate(msgtype.fieldnames)  # declared order: the constructor's
        ]

    def payload(self, fields: Sequence[Any]) -> bytes:
        """The payload of a message whose fields are given in declared order (arrays as sequences), as
        its constructor takes them: fields left off at the end (MAVLink 2 extensions) are zero."""
        given = len(fields)
        flat: list[Any] = []
        for i, length in self._wire:
            if i >= given:
                flat.extend([0] * length)
            elif length == 1:
                flat.append(fields[i])
            else:
                flat.extend(fields[i])
        return self.struct.pack(*flat)

    def fields(self, payload: bytes) -> dict[str, Any]:
        """The fields of a payload (cut or not), by name; arrays as tuples."""
        size = self.struct.size
        if len(payload) < size:
            payload = payload + bytes(size - len(payload))
        flat = self.struct.unpack(payload[:size])
        return {name: flat[start] if n == 0 else flat[start : start + n] for name, start, n in self._fields}


LAYOUTS: dict[int, Layout] = {
    msgtype.id: Layout(msgtype) for msgtype in mav.mavlink_map.values() if msgtype.id >= 0
}
"""Every message of fcswarm's dialect, by message id."""


def layout(msgtype: Any) -> Layout:
    return LAYOUTS[msgtype.id]


def pack(
    lay: Layout,
    fields: Sequence[Any],
    seq: int,
    sysid: int,
    compid: int,
    signing: tuple[bytes, int, int] | None = None,
) -> bytes:
    """One frame. ``signing`` is (secret, link id, timestamp) for a signed frame."""
    payload = lay.payload(fields)
    cut = payload.rstrip(b"\x00") or payload[:1]
    header = HEADER.pack(
        MAGIC, len(cut), SIGNED if signing else 0, 0, seq, sysid, compid, lay.id & 0xFFFF, lay.id >> 16
    )
    body = header + cut
    frame = body + CRC.pack(crc16(body[1:] + lay.crc_extra, 0xFFFF))
    if signing is None:
        return frame
    secret, link, stamp = signing
    frame += SIGNATURE_LINK.pack(link, stamp)[:7]
    return frame + hashlib.sha256(secret + frame).digest()[:6]


class Parsed(NamedTuple):
    """A parsed frame's header and payload (:func:`parse`); :meth:`Layout.fields` unpacks the payload."""

    msgid: int
    seq: int
    sysid: int
    compid: int
    signed: bool
    payload: bytes
    crc_ok: bool


def parse(frame: bytes) -> Parsed | None:
    """The header and payload of a MAVLink 2 frame of a known message, with its CRC checked, or ``None``
    when the frame is not one (too short, another magic byte, a length that does not match, an unknown
    message id): the caller then decides what such a frame is (:mod:`fcswarm.protocol.wire` hands it to
    pymavlink, which names the fault)."""
    n = len(frame)
    if n < HEADER.size + CRC.size or frame[0] != MAGIC:
        return None
    _, mlen, incompat, _, seq, sysid, compid, low, high = HEADER.unpack_from(frame)
    end = n - (SIGNATURE_LEN if incompat & SIGNED else 0)
    if mlen != end - HEADER.size - CRC.size:
        return None
    msgid = low | (high << 16)
    lay = LAYOUTS.get(msgid)
    if lay is None:
        return None
    (crc,) = CRC.unpack_from(frame, end - CRC.size)
    ok = crc == crc16(frame[1 : end - CRC.size] + lay.crc_extra, 0xFFFF)
    return Parsed(msgid, seq, sysid, compid, bool(incompat & SIGNED), frame[HEADER.size : end - CRC.size], ok)


def split(data: bytes) -> list[bytes] | None:
    """The frames of a run of whole MAVLink 2 frames (one Zenoh sample of several, docs/wire.md §1), by
    the lengths in their headers alone; ``None`` when ``data`` is not such a run (a frame cut short,
    another magic byte, nothing at all). Nothing is checked but the lengths: each frame is decoded on
    its own afterwards."""
    out = []
    at, end = 0, len(data)
    while at < end:
        if data[at] != MAGIC or at + HEADER.size > end:
            return None
        n = HEADER.size + data[at + 1] + CRC.size + (SIGNATURE_LEN if data[at + 2] & SIGNED else 0)
        if at + n > end:
            return None
        out.append(data[at : at + n])
        at += n
    return out or None


def message_id(frame: bytes) -> int | None:
    """The message id in a MAVLink 2 frame's header, ``None`` for anything shorter than a header."""
    if len(frame) < HEADER.size or frame[0] != MAGIC:
        return None
    return frame[7] | frame[8] << 8 | frame[9] << 16
