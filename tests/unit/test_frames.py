"""The precompiled framing (fcswarm/protocol/frames.py) against pymavlink, its reference: every frame the
encoder makes is byte for byte what pymavlink's ``pack()`` makes, and the decoder's fast path gives, for
valid, mutated, truncated, re-signed and replayed frames alike, exactly what pymavlink's ``decode()`` path
gives (the same sample, or the same drop counted under the same reason)."""

from __future__ import annotations

import dataclasses
import math
import random
from typing import Any

import numpy as np
import pytest

from fcswarm.protocol import frames, wire
from fcswarm.protocol.dialect import fcswarm_v20 as mav
from fcswarm.protocol.wire import COMPONENT, Decoder, Encoder, PymavlinkDecoder, PymavlinkEncoder, new_key

STAMP = 123_456_789_000


def _unit(rng: random.Random) -> list[float]:
    q = [rng.gauss(0.0, 1.0) for _ in range(4)]
    return [c / math.sqrt(sum(c * c for c in q)) for c in q]


def _frames(enc: Encoder, rng: random.Random) -> list[tuple[str, str, bytes]]:
    """(key, kind, frame) of every message the encoder makes, with random values (zeros and negative
    zeros among them, so payloads end in zero bytes that the framing cuts)."""

    def x() -> float:
        return rng.choice([0.0, -0.0, 1e-3, rng.uniform(-50, 50), 1e6])

    def v3() -> list[float]:
        return [x(), x(), x()]

    t = rng.uniform(0, 600)
    beams = list(wire.BEAMS)
    readings = {b: rng.choice([None, rng.uniform(0.05, 4.0)]) for b in beams}
    return [
        ("a/state", "agent_state", enc.state("a/state", t, v3(), v3(), v3())),
        ("b/state", "body_state", enc.state("b/state", t, v3(), v3(), v3())),
        ("a/cmd", "agent_command", enc.command("a/cmd", t, v3(), rng.randint(1, 250))),
        ("ref", "reference", enc.reference("ref", t, v3(), v3(), v3())),
        ("b/range", "body_range", enc.range("b/range", t, rng.choice(beams), readings[beams[0]], 4.0)),
        ("scale", "scale", enc.scale("scale", t, rng.randint(0, 10**6), [1.0, 0.5, 0.25], v3(), "shrink")),
        ("rep", "leader_report", enc.report("rep", t, rng.randint(0, 10**6), v3(), readings, x())),
        ("rep", "leader_report", enc.report("rep", t, 0, v3(), None, wire.UNKNOWN_ERROR)),
        ("tick", "tick", enc.tick("tick", t, rng.randint(0, 10**6))),
        ("m/pose", "mocap_pose", enc.pose("m/pose", t, v3())),
        ("m/pose", "mocap_pose", enc.pose("m/pose", t, v3(), _unit(rng))),
        *(
            ("b/nearby", "body_nearby", frame)
            for n in (0, rng.randint(1, 8), rng.randint(9, 20))
            for frame in enc.nearby(
                "b/nearby",
                t,
                rng.randint(0, 10**6),
                [rng.randint(1, 250) for _ in range(n)],
                [v3() for _ in range(n)],
                [v3() for _ in range(n)],
            )
        ),
        ("estop", "estop", enc.estop("estop", t, rng.choice(wire.ESTOP_REASONS))),
        ("hb", "heartbeat", enc.heartbeat("hb", rng.random() < 0.5)),
    ]


@pytest.mark.parametrize("signed", [False, True])
def test_every_frame_is_byte_for_byte_what_pymavlink_packs(signed, monkeypatch):
    monkeypatch.setattr(wire, "signing_time", lambda: STAMP)
    secret = new_key() if signed else None
    for sysid in (1, 7, 251):
        ours, theirs = Encoder(sysid, secret), PymavlinkEncoder(sysid, secret)
        for seed in range(300):  # past 256 frames per key: the sequence number wraps
            a, b = _frames(ours, random.Random(seed)), _frames(theirs, random.Random(seed))
            assert [f for _, _, f in a] == [f for _, _, f in b], f"sysid {sysid}, seed {seed}"


def _plain(sample: Any) -> Any:
    """A sample as comparable values (arrays as lists, NaN as a string)."""
    if sample is None or isinstance(sample, dict):
        return sample
    out = []
    for f in dataclasses.fields(sample):
        value = getattr(sample, f.name)
        if isinstance(value, np.ndarray):
            value = value.tolist()
        if isinstance(value, float) and math.isnan(value):
            value = "nan"
        out.append((f.name, value))
    return out


def _mutants(frame: bytes, rng: random.Random) -> list[bytes]:
    """The frame itself, and the same frame truncated, extended, with flipped bytes, a changed length
    byte, a changed message id, or a MAVLink 1 magic byte."""
    out = [frame, frame[: rng.randrange(len(frame))], frame + bytes([rng.randrange(256)])]
    for _ in range(6):
        b = bytearray(frame)
        i = rng.randrange(len(b))
        b[i] ^= 1 << rng.randrange(8)
        out.append(bytes(b))
    b = bytearray(frame)
    b[1] = (b[1] + rng.choice([-1, 1])) % 256
    out.append(bytes(b))
    b = bytearray(frame)
    b[7] = rng.choice([0, 64, 76, 84, 85, 132, 250])
    out.append(bytes(b))
    out.append(b"\xfe" + frame[1:])
    return out


@pytest.mark.parametrize("signed", [False, True])
def test_the_fast_decoder_drops_and_keeps_exactly_what_pymavlink_does(signed):
    rng = random.Random(11)
    secret = new_key() if signed else None
    other = Encoder(9, new_key())  # signed with another swarm key
    unsigned = Encoder(9)
    enc = Encoder(5, secret)
    ours, theirs = Decoder(secret), PymavlinkDecoder(secret)
    seen: list[tuple[str, str, bytes]] = []
    for seed in range(150):
        batch = _frames(enc, random.Random(seed)) + _frames(other, random.Random(seed))
        batch += _frames(unsigned, random.Random(seed))
        seen += batch
        for key, kind, frame in batch:
            candidates = _mutants(frame, rng)
            if seen and rng.random() < 0.3:  # an old frame again: a replay when signed
                candidates.append(rng.choice(seen)[2])
            for f in candidates:
                got_kind = kind if rng.random() < 0.9 else rng.choice(list(wire._EXPECTED))
                assert _plain(ours.decode(key, got_kind, f)) == _plain(theirs.decode(key, got_kind, f)), (
                    key,
                    got_kind,
                    f.hex(),
                )
    assert ours.dropped == theirs.dropped and ours.received == theirs.received and ours.lost == theirs.lost
    kept = sum(ours.received.values())
    assert kept > 1000 and sum(ours.dropped.values()) > 1000  # both paths were exercised
    if signed:
        assert {"unsigned", "forged", "replayed"} <= set(ours.dropped)


def test_a_cut_payload_is_zero_filled_like_pymavlink_does():
    lay = frames.layout(mav.MAVLink_local_position_ned_cov_message)
    fields = (5, 0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, (0.0,) * 45)
    frame = frames.pack(lay, fields, 3, 9, COMPONENT)
    parsed = frames.parse(frame)
    assert parsed is not None and parsed.crc_ok
    assert len(parsed.payload) < lay.struct.size  # the trailing zeros were cut on the wire
    assert lay.fields(parsed.payload)["x"] == 1.0 and lay.fields(parsed.payload)["covariance"] == (0.0,) * 45
    assert frames.parse(frame[:-1]) is None and frames.parse(b"\xfe" + frame[1:]) is None
