"""The MAVLink wire: frames round-trip, frames convert ENU <-> NED only here, bad frames are dropped and
counted, never raised, and the committed dialect module is what mavgen makes of fcswarm.xml."""

from __future__ import annotations

import math
import random
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fcswarm.protocol import frames as framing
from fcswarm.protocol.dialect import MODULE, SUBSET, generate
from fcswarm.protocol.dialect import fcswarm_v20 as mav
from fcswarm.protocol.keys import WORLD_SYSID, Keys
from fcswarm.protocol.wire import (
    MAX_FRAME,
    Decoder,
    Encoder,
    enu_to_ned,
    link_id,
    message_id,
    ned_to_enu,
    new_key,
    quantise,
)


def test_enu_to_ned_with_known_directions():
    assert enu_to_ned([1, 0, 0]) == (0.0, 1.0, -0.0)  # east is NED's y
    assert enu_to_ned([0, 1, 0]) == (1.0, 0.0, -0.0)  # north is NED's x
    assert enu_to_ned([0, 0, 1]) == (0.0, 0.0, -1.0)  # up is minus down
    np.testing.assert_array_equal(ned_to_enu(enu_to_ned([1.5, -2.0, 0.25])), [1.5, -2.0, 0.25])


def test_state_frame_is_ned_on_the_wire_and_enu_after_decoding():
    enc = Encoder(7)
    frame = enc.state("k", 1.25, [1.0, 2.0, 3.0], [0.1, 0.2, 0.3], [0.0, 0.0, -9.81])
    raw = mav.MAVLink(None).decode(bytearray(frame))
    assert (raw.x, raw.y, raw.z) == (2.0, 1.0, -3.0)  # north = ENU y, east = ENU x, down = -up
    assert raw.get_srcSystem() == 7 and raw.get_type() == "LOCAL_POSITION_NED_COV"
    s = Decoder().decode("k", "agent_state", frame)
    np.testing.assert_array_equal(s.p, [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(s.v, quantise([0.1, 0.2, 0.3]))  # float32 on the wire
    assert s.t == 1.25 and s.sysid == 7


def test_every_message_round_trips():
    enc, dec = Encoder(3), Decoder()
    cmd = dec.decode("c", "agent_command", enc.command("c", 2.0, [0.5, -0.25, 0.125], 3))
    np.testing.assert_array_equal(cmd.u, [0.5, -0.25, 0.125])
    ref = dec.decode("r", "reference", enc.reference("r", 0.5, [1, 2, 3], [0.25, 0, 0], [0, 0.5, 0]))
    np.testing.assert_array_equal(ref.p, [1, 2, 3])
    np.testing.assert_array_equal(ref.a, [0, 0.5, 0])
    rng = dec.decode("b", "body_range", enc.range("b", 0.1, "left", 1.234, 4.0))
    assert (rng.beam, rng.distance) == ("left", 1.23)  # whole centimetres
    assert dec.decode("b", "body_range", enc.range("b", 0.1, "up", None, 4.0)).distance is None
    sc = dec.decode("s", "scale", enc.scale("s", 1.0, 100, [1.0, 0.5, 0.25], [0, -0.04, 0], "shrink"))
    np.testing.assert_allclose(sc.scale, [1.0, 0.5, 0.25])
    np.testing.assert_allclose(sc.rate, [0, -0.04, 0], atol=1e-8)
    assert sc.mode == "shrink" and sc.tick == 100
    rep = dec.decode("p", "leader_report", enc.report("p", 1.0, 100, [1, 2, 3], {"front": 1.5}, 0.05))
    assert rep.ranges["front"] == 1.5 and rep.ranges["left"] is None
    assert dec.decode("p", "leader_report", enc.report("p", 1.01, 101, [1, 2, 3], None, 0.05)).ranges is None
    assert dec.decode("t", "tick", enc.tick("t", 0.5, 50)).tick == 50
    stop = dec.decode("e", "estop", enc.estop("e", 3.5, "separation"))
    assert (stop.t, stop.reason, stop.sysid) == (3.5, 2, 3)
    assert dec.total_dropped == 0
    assert dec.decode("e", "estop", enc.heartbeat("e")) is None  # only the termination command stops


def test_a_pose_is_frd_ned_on_the_wire_and_the_same_attitude_after_decoding():
    """ATT_POS_MOCAP carries FRD in NED (MAVLink's convention); the pose decodes to FLU in ENU again. A
    yaw of 90° in ENU (nose along +y, north) is a yaw of 0° in NED; an attitude that is no unit
    quaternion is dropped."""
    enc, dec = Encoder(254), Decoder()
    h = math.sqrt(0.5)
    yaw90 = (h, 0.0, 0.0, h)  # FLU in ENU, nose along +y
    frame = enc.pose("m", 1.5, [1.0, 2.0, 0.5], yaw90)
    raw = mav.MAVLink(None).decode(bytearray(frame))
    assert (raw.x, raw.y, raw.z) == (2.0, 1.0, -0.5)
    np.testing.assert_allclose(raw.q, [1.0, 0.0, 0.0, 0.0], atol=1e-7)  # heading north: yaw 0 in NED
    pose = dec.decode("m", "mocap_pose", frame)
    np.testing.assert_array_equal(pose.p, [1.0, 2.0, 0.5])
    np.testing.assert_allclose(pose.q, yaw90, atol=1e-7)
    assert (pose.t, pose.sysid) == (1.5, 254)
    assert dec.decode("m", "mocap_pose", enc.pose("m", 1.6, [1.0, 2.0, 0.5])).q is None  # position only
    assert dec.decode("m", "mocap_pose", enc.pose("m", 1.7, [0, 0, 0], (0.5, 0.5, 0.5, 0.0))) is None
    assert dec.decode("m", "mocap_pose", enc.pose("m", 1.8, [math.nan, 0, 0])) is None
    assert dec.dropped["non-finite values"] == 2


def test_the_relative_sensor_spans_frames_of_eight_and_says_when_nobody_is_near():
    enc, dec = Encoder(251), Decoder()
    p, v = np.arange(33.0).reshape(11, 3), -np.arange(33.0).reshape(11, 3) / 10
    frames = enc.nearby("n", 2.5, 250, range(1, 12), p, v)
    got = [dec.decode("n", "body_nearby", f) for f in frames]
    assert [(g.count, g.first, g.ids) for g in got] == [(11, 0, tuple(range(1, 9))), (11, 8, (9, 10, 11))]
    np.testing.assert_allclose(np.vstack([g.p for g in got]), p)
    np.testing.assert_allclose(np.vstack([g.v for g in got]), quantise(v))
    (empty,) = enc.nearby("n", 2.52, 251, [], np.zeros((0, 3)), np.zeros((0, 3)))
    nobody = dec.decode("n", "body_nearby", empty)
    assert (nobody.count, nobody.ids, nobody.p.shape, nobody.tick) == (0, (), (0, 3), 251)
    assert dec.total_dropped == 0
    with pytest.raises(ValueError, match="255"):
        enc.nearby("n", 0.0, 0, range(256), np.zeros((256, 3)), np.zeros((256, 3)))


@pytest.mark.parametrize(
    "fields, why",
    [
        ({"count": 3, "first": 3}, "a frame past the count"),
        ({"count": 12, "first": 5}, "a first index off the frames of eight"),
        ({"positions": [math.nan] * 24}, "a position that is not finite"),
    ],
)
def test_a_relative_sensor_frame_no_body_server_sends_is_dropped(fields, why):
    base = {
        "count": 2,
        "first": 0,
        "ids": [4, 5] + [0] * 6,
        "positions": [1.0] * 24,
        "velocities": [0.0] * 24,
    }
    m = {**base, **fields}
    frame = Encoder(251)._pack(
        "n",
        mav.MAVLink_fcswarm_nearby_message,
        0,
        1,
        m["count"],
        m["first"],
        m["ids"],
        m["positions"],
        m["velocities"],
    )
    dec = Decoder()
    assert dec.decode("n", "body_nearby", frame) is None, why
    assert dec.total_dropped == 1


def test_sequence_numbers_are_per_key_and_reveal_loss():
    enc, dec = Encoder(1), Decoder()
    frames = [enc.state("a", k * 0.01, [0, 0, 0], [0, 0, 0], [0, 0, 0]) for k in range(300)]
    other = [enc.state("b", k * 0.01, [0, 0, 0], [0, 0, 0], [0, 0, 0]) for k in range(5)]
    for k, f in enumerate(frames):
        if k % 10 != 3:  # drop every tenth frame on key a
            dec.decode("a", "agent_state", f)
    for f in other:
        dec.decode("b", "agent_state", f)
    assert dec.lost["a"] == 30 and dec.lost["b"] == 0  # a's gaps, b's counter is its own


def test_frames_forgotten_after_decoding_show_as_lost_like_frames_lost_on_the_wire():
    enc, dec = Encoder(1), Decoder()
    frames = [enc.state("a", k * 0.01, [0, 0, 0], [0, 0, 0], [0, 0, 0]) for k in range(10)]
    for k, frame in enumerate(frames):
        mark = dec.mark("a")
        dec.decode("a", "agent_state", frame)
        if k in (1, 2, 3, 6):  # fault injection dropped these after decoding; 3 of them in a row
            dec.forget("a", mark)
    assert (dec.received["a"], dec.lost["a"], dec.last_seq("a")) == (6, 4, 9)


def test_wrong_type_and_non_finite_values_are_dropped_and_counted():
    enc, dec = Encoder(2), Decoder()
    assert dec.decode("k", "agent_command", enc.state("k", 0.0, [0, 0, 0], [0, 0, 0], [0, 0, 0])) is None
    assert dec.decode("k", "agent_state", enc.state("k", 0.0, [np.nan, 0, 0], [0, 0, 0], [0, 0, 0])) is None
    assert dec.decode("k", "agent_state", enc.state("k", 0.0, [0, 0, 0], [np.inf, 0, 0], [0, 0, 0])) is None
    assert dec.decode("k", "agent_state", b"") is None
    assert dec.dropped == {"wrong type for key": 1, "non-finite values": 2, "undecodable": 1}


def _valid_frames() -> list[tuple[str, bytes]]:
    enc = Encoder(9)
    return [
        ("agent_state", enc.state("k", 1.0, [1, 2, 3], [0.1, 0.2, 0.3], [0, 0, 1])),
        ("agent_command", enc.command("k", 1.0, [0.1, 0.2, 0.3], 9)),
        ("reference", enc.reference("k", 1.0, [1, 2, 3], [0, 0, 0], [0, 0, 0])),
        ("body_range", enc.range("k", 1.0, "front", 2.0, 4.0)),
        ("scale", enc.scale("k", 1.0, 10, [1, 1, 1], [0, 0, 0], "seek")),
        ("leader_report", enc.report("k", 1.0, 10, [1, 2, 3], {"front": 1.0}, 0.1)),
        ("tick", enc.tick("k", 1.0, 100)),
        ("estop", enc.estop("k", 1.0, "geofence")),
    ]


KINDS = [
    "agent_state",
    "agent_command",
    "reference",
    "body_range",
    "scale",
    "leader_report",
    "tick",
    "heartbeat",
    "estop",
]


def test_decoder_fuzz_100k_random_and_mutated_frames_never_raise():
    rng = random.Random(1234)
    dec = Decoder()
    valid = _valid_frames()
    cases = 0
    for _ in range(100_000):
        _, frame = valid[rng.randrange(len(valid))]
        buf = bytearray(frame)
        choice = rng.random()
        if choice < 0.45:  # flip a few bytes
            for _ in range(rng.randint(1, 4)):
                buf[rng.randrange(len(buf))] = rng.randrange(256)
        elif choice < 0.6:  # truncate or extend
            buf = (
                buf[: rng.randrange(len(buf) + 1)]
                if rng.random() < 0.5
                else buf + bytes(rng.randrange(256) for _ in range(rng.randint(1, 40)))
            )
        elif choice < 0.8:  # pure noise
            buf = bytearray(rng.randrange(256) for _ in range(rng.randint(0, 300)))
        # else: the valid frame on a random key kind (wrong type for most)
        sample = dec.decode("fuzz", rng.choice(KINDS), bytes(buf))
        cases += 1
        assert sample is None or hasattr(sample, "sysid") or hasattr(sample, "get_type")
    assert cases == 100_000
    assert dec.total_dropped > 80_000  # nearly everything mutated is rejected, and counted
    assert set(dec.dropped) <= {
        "undecodable",
        "unknown message",
        "wrong type for key",
        "non-finite values",
        "bad values",
        "oversized",
    }


@settings(max_examples=2000, deadline=None)
@given(st.binary(max_size=300), st.sampled_from(KINDS))
def test_decoder_survives_arbitrary_bytes(data, kind):
    dec = Decoder()
    dec.decode("h", kind, data)
    assert dec.total_dropped + sum(dec.received.values()) == 1


def test_committed_dialect_module_is_what_mavgen_generates(tmp_path):
    out, subset = tmp_path / "fcswarm_v20.py", tmp_path / SUBSET.name
    generate(out, subset)
    assert subset.read_bytes() == SUBSET.read_bytes(), "run 'python -m fcswarm.protocol.dialect' and commit"
    assert out.read_bytes() == MODULE.read_bytes(), (
        "run 'python -m fcswarm.protocol.dialect' and commit the result"
    )


def test_dialect_ids_are_private():
    for msg_id in (
        mav.MAVLINK_MSG_ID_FCSWARM_TICK,
        mav.MAVLINK_MSG_ID_FCSWARM_SCALE,
        mav.MAVLINK_MSG_ID_FCSWARM_LEADER_REPORT,
    ):
        assert 60100 <= msg_id <= 65535


def test_keys_are_under_the_swarm_prefix():
    keys = Keys("run-1")
    assert keys.agent_state("L1") == "fcswarm/run-1/agent/L1/state"
    every = [
        keys.agent_state("L1"),
        keys.agent_command("L1"),
        keys.leader_report("L1"),
        keys.body_state("L1"),
        keys.body_range("L1"),
        keys.reference,
        keys.scale,
        keys.tick,
        keys.mocap_pose("L1"),
        keys.heartbeat("planner"),
        keys.alive("planner"),
        keys.scenario,
    ]
    assert len(set(every)) == len(every) and all(k.startswith("fcswarm/run-1/") for k in every)
    assert Keys("run-2").agent_state("L1") != keys.agent_state("L1")


@pytest.mark.parametrize("sysid", [0, 256])
def test_sysid_range(sysid):
    with pytest.raises(ValueError, match="system id"):
        Encoder(sysid)


def test_zenoh_config_flags_are_checked():
    from fcswarm.errors import FcswarmError
    from fcswarm.runtime import bus

    conf = bus.config(["tcp/127.0.0.1:7001"], [], entries=["transport/link/tx/lease:2000"])
    assert conf.get_json("transport/link/tx/lease") == "2000"
    assert conf.get_json("scouting/multicast/enabled") == "false"
    with pytest.raises(FcswarmError, match="expected KEY:VALUE"):
        bus.config([], [], entries=["nonsense"])
    with pytest.raises(FcswarmError, match="no/such/key"):
        bus.config([], [], entries=["no/such/key:1"])
    with pytest.raises(FcswarmError, match="expected PROTOCOL/ADDRESS"):
        bus.config(["127.0.0.1:7447"], [])  # no protocol (udp/, quic/, ws/... are locators too)
    with pytest.raises(FcswarmError, match="cannot use this Zenoh configuration"):
        bus.config([], [], base="/nonexistent/zenoh.json5")


# -- signing -------------------------------------------------------------------------------------


def test_signed_frames_round_trip_and_bad_ones_are_dropped_by_reason():
    from fcswarm.protocol.wire import new_key

    key = new_key()
    good, dec = Encoder(4, key), Decoder(key)
    frame = good.state("k", 0.1, [1, 2, 3], [0, 0, 0], [0, 0, 0])
    assert dec.decode("k", "agent_state", frame) is not None
    assert dec.decode("k", "agent_state", frame) is None  # replayed
    forged = Encoder(4, new_key()).state("k", 0.2, [9, 9, 9], [0, 0, 0], [0, 0, 0])
    assert dec.decode("k", "agent_state", forged) is None
    unsigned = Encoder(4).state("k", 0.2, [9, 9, 9], [0, 0, 0], [0, 0, 0])
    assert dec.decode("k", "agent_state", unsigned) is None
    tampered = bytearray(good.state("k", 0.3, [1, 2, 3], [0, 0, 0], [0, 0, 0]))
    tampered[12] ^= 0xFF  # a payload byte; the CRC no longer matches either
    assert dec.decode("k", "agent_state", bytes(tampered)) is None
    assert dec.decode("k", "agent_state", good.state("k", 0.4, [1, 2, 3], [0, 0, 0], [0, 0, 0])) is not None
    assert dec.dropped["replayed"] == 1 and dec.dropped["forged"] == 1 and dec.dropped["unsigned"] == 1
    assert dec.total_dropped == 4 and dec.received["k"] == 2


def test_a_forged_frame_with_a_future_timestamp_does_not_lock_out_the_stream():
    """pymavlink stores a stream's timestamp before checking the signature; fcswarm checks first."""
    from fcswarm.protocol.wire import new_key

    key = new_key()
    good, dec = Encoder(4, key), Decoder(key)
    assert dec.decode("k", "agent_state", good.state("k", 0.1, [1, 2, 3], [0, 0, 0], [0, 0, 0])) is not None
    attacker = mav.MAVLink(None, srcSystem=4, srcComponent=mav.MAV_COMP_ID_ONBOARD_COMPUTER)
    attacker.signing.secret_key = new_key()
    attacker.signing.sign_outgoing = True
    attacker.signing.link_id = link_id("k")  # the victim's stream
    attacker.signing.timestamp = 2**47  # far in the future
    msg = mav.MAVLink_local_position_ned_cov_message(
        0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, [float("nan")] + [0.0] * 44
    )
    assert dec.decode("k", "agent_state", bytes(msg.pack(attacker))) is None
    assert dec.decode("k", "agent_state", good.state("k", 0.2, [1, 2, 3], [0, 0, 0], [0, 0, 0])) is not None


def test_decoder_fuzz_on_signed_frames_never_raises():
    from fcswarm.protocol.wire import new_key

    key = new_key()
    enc, dec = Encoder(5, key), Decoder(key)
    rng = random.Random(7)
    for k in range(20_000):
        frame = bytearray(enc.state("k", k * 0.01, [1, 2, 3], [0, 0, 0], [0, 0, 0]))
        for _ in range(rng.randint(1, 3)):
            frame[rng.randrange(len(frame))] = rng.randrange(256)
        dec.decode("k", rng.choice(KINDS), bytes(frame))
    assert dec.total_dropped + sum(dec.received.values()) == 20_000
    assert dec.total_dropped > 19_000


def test_swarm_keys_load_from_file_or_environment_with_clear_errors(tmp_path, monkeypatch, fcswarm):
    import os

    from fcswarm.errors import FcswarmError
    from fcswarm.protocol.wire import KEY_ENV, load_key

    r = fcswarm("keys", "--out", str(tmp_path / "k"))
    assert r.code == 0
    path = tmp_path / "k" / "swarm.key"
    assert oct(os.stat(path).st_mode & 0o777) == "0o600"
    assert len(load_key(str(path))) == 32
    assert fcswarm("keys", "--out", str(tmp_path / "k")).code == 2  # never overwrites a key
    monkeypatch.setenv(KEY_ENV, "ab" * 32)
    assert load_key() == bytes.fromhex("ab" * 32)
    monkeypatch.setenv(KEY_ENV, "xyz")
    with pytest.raises(FcswarmError, match="64 hexadecimal digits"):
        load_key()
    monkeypatch.delenv(KEY_ENV)
    assert load_key() is None
    short = tmp_path / "short.key"
    short.write_text("abcd")
    with pytest.raises(FcswarmError, match="32 bytes"):
        load_key(str(short))
    with pytest.raises(FcswarmError, match="cannot read the swarm key"):
        load_key(str(tmp_path / "missing.key"))


def test_listening_ports_are_distinct_and_below_the_ephemeral_range():
    from fcswarm.runtime.ports import DEFAULT_PORTS, free_ports, release

    ports = free_ports(64)
    release(ports)
    assert len(set(ports)) == 64 and all(p in DEFAULT_PORTS for p in ports)
    assert DEFAULT_PORTS.stop <= 32768  # Linux hands out outgoing ports from 32768 up


def test_estop_frames_carry_the_key_they_were_sent_on_and_never_raise():
    from fcswarm.protocol.dialect import fcswarm_v20 as dialect
    from fcswarm.protocol.wire import swarm_tag

    enc, dec = Encoder(4), Decoder()
    stop = dec.decode("fcswarm/a/estop", "estop", enc.estop("fcswarm/a/estop", 0.0))
    assert stop.swarm == swarm_tag("fcswarm/a/estop") != swarm_tag("fcswarm/b/estop")
    link = dialect.MAVLink(None, srcSystem=4, srcComponent=1)
    for bad in (float("inf"), float("-inf"), float("nan")):
        msg = dialect.MAVLink_command_long_message(
            0, 0, dialect.MAV_CMD_DO_FLIGHTTERMINATION, 0, 1.0, bad, 0.0, 0.0, 0, 0, 0
        )
        assert dec.decode("e", "estop", bytes(msg.pack(link))) is None  # dropped, not raised


def test_a_restarted_sender_starts_a_new_stream_not_a_gap():
    dec = Decoder()
    old = Encoder(5)
    for k in range(40):
        dec.decode("a", "agent_state", old.state("a", k * 0.01, [0, 0, 0], [0, 0, 0], [0, 0, 0]))
    dec.restart(5)  # its liveliness token came back
    new = Encoder(5)
    dec.decode("a", "agent_state", new.state("a", 0.5, [0, 0, 0], [0, 0, 0], [0, 0, 0]))
    assert dec.lost["a"] == 0
    dec.restart(6)  # another sender's restart leaves this stream alone
    dec.decode("a", "agent_state", new.state("a", 0.51, [0, 0, 0], [0, 0, 0], [0, 0, 0]))
    dec.decode("a", "agent_state", new.state("a", 0.53, [0, 0, 0], [0, 0, 0], [0, 0, 0]))
    assert dec.lost["a"] == 0
    new.state("a", 0.52, [0, 0, 0], [0, 0, 0], [0, 0, 0])  # one frame never sent to the decoder
    dec.decode("a", "agent_state", new.state("a", 0.54, [0, 0, 0], [0, 0, 0], [0, 0, 0]))
    assert dec.lost["a"] == 1


def test_a_sample_on_a_key_from_another_system_id_is_dropped():
    from types import SimpleNamespace

    from fcswarm.runtime.bus import Inbox, Mailbox

    box = Mailbox(Decoder(), 0.01)
    handler = box.handler([Inbox("fcswarm/s/agent/L3/state", "agent_state", source="L3", sender=3)])

    def sample(frame: bytes) -> SimpleNamespace:
        return SimpleNamespace(payload=_Payload(frame), key_expr="fcswarm/s/agent/L3/state")

    l1, l3 = Encoder(1), Encoder(3)
    handler(sample(l1.state("k", 0.01, [9, 9, 9], [0, 0, 0], [0, 0, 0])))  # L1's frame replayed as L3's
    assert "fcswarm/s/agent/L3/state" not in box.latest
    assert box.decoder.dropped["wrong sender"] == 1
    handler(sample(l3.state("k", 0.02, [1, 2, 3], [0, 0, 0], [0, 0, 0])))
    assert box.latest["fcswarm/s/agent/L3/state"].p.tolist() == [1, 2, 3]
    assert box.decoder.lost["fcswarm/s/agent/L3/state"] == 0


def _body_sample(enc: Encoder, keys: dict[str, str], tick: int, beams: bool = True) -> bytes:
    """What the world sends an agent for one tick: its state, its relative sensor, its beams."""
    t = 0.01 * tick
    frames = [enc.state(keys["body"], t, [1, 2, 3], [0.5, 0, 0], [0, 0, 0])]
    frames += enc.nearby(keys["nearby"], t, tick, [2], np.array([[1.5, 2, 3]]), np.zeros((1, 3)))
    if beams:
        frames += [enc.range(keys["range"], t, b, 1.0 + i, 4.0) for i, b in enumerate(("front", "left"))]
    return b"".join(frames)


def _body_inboxes(keys: dict[str, str]) -> list[Any]:
    from fcswarm.runtime.bus import Inbox

    return [
        Inbox(keys["body"], "body_state", sender=WORLD_SYSID),
        Inbox(keys["range"], "body_range", multi=True, sender=WORLD_SYSID),
        Inbox(keys["nearby"], "body_nearby", multi=True, sender=WORLD_SYSID),
    ]


BODY_KEYS = {
    "body": "fcswarm/s/body/L1/state",
    "range": "fcswarm/s/body/L1/range",
    "nearby": "fcswarm/s/body/L1/nearby",
}


@pytest.mark.parametrize("secret", [None, b"k" * 32], ids=["unsigned", "signed"])
def test_one_body_sample_fills_the_state_the_relative_sensor_and_the_beams_and_wakes_once(secret):
    """wire.CARRIES: the world's sample for one agent holds three keys' frames; each lands in its own
    inbox with its own sequence numbers, and a waiter for all three wakes once."""
    import threading

    from fcswarm.runtime.bus import Mailbox

    box = Mailbox(Decoder(secret), 0.01)
    handler = box.handler(_body_inboxes(BODY_KEYS))
    enc = Encoder(WORLD_SYSID, secret)
    stop = threading.Event()
    for k in range(3):
        payload = _body_sample(enc, BODY_KEYS, k, beams=k != 1)
        handler(SimpleNamespace(payload=_Payload(payload), key_expr=BODY_KEYS["body"]))
    assert box.samples == 3 and not box.decoder.dropped
    assert box.by_tick[BODY_KEYS["body"]][2].p.tolist() == [1, 2, 3]
    assert [r.distance for r in box.by_tick[BODY_KEYS["range"]][2]] == [1.0, 2.0]
    assert 1 not in box.by_tick[BODY_KEYS["range"]]  # no beams that tick
    assert box.by_tick[BODY_KEYS["nearby"]][0][0].ids == (2,)
    assert box.decoder.received == {BODY_KEYS["body"]: 3, BODY_KEYS["nearby"]: 3, BODY_KEYS["range"]: 4}
    assert not any(box.decoder.lost.values())
    assert box.heard == {BODY_KEYS["body"]}  # the Zenoh keys heard: the carried ones travel inside
    assert box.wait(lambda: all(2 in box.by_tick[key] for key in BODY_KEYS.values()), 1.0, stop)
    assert box.wakeups == 0  # everything had come in whole samples: nothing left to wait for


def test_frames_carried_for_others_are_skipped_and_moved_frames_are_refused():
    """Another body server subscribes to an agent's body key for the states only: the carried frames
    are skipped unread. A range frame signed for L2's key and spliced into L1's sample is refused as
    signed for another stream, and L1's own frames around it still arrive."""
    from fcswarm.runtime.bus import Inbox, Mailbox

    secret = b"k" * 32
    enc = Encoder(WORLD_SYSID, secret)
    states = Mailbox(Decoder(secret), 0.01)
    states_only = states.handler([Inbox(BODY_KEYS["body"], "body_state", sender=WORLD_SYSID)])
    states_only(
        SimpleNamespace(payload=_Payload(_body_sample(enc, BODY_KEYS, 0)), key_expr=BODY_KEYS["body"])
    )
    assert states.decoder.received == {BODY_KEYS["body"]: 1} and not states.decoder.dropped

    box = Mailbox(Decoder(secret), 0.01)
    handler = box.handler(_body_inboxes(BODY_KEYS))
    other = enc.range("fcswarm/s/body/L2/range", 0.01, "front", 0.3, 4.0)
    spliced = _body_sample(enc, BODY_KEYS, 1) + other
    handler(SimpleNamespace(payload=_Payload(spliced), key_expr=BODY_KEYS["body"]))
    assert box.decoder.dropped == {"wrong key": 1}
    assert [r.distance for r in box.by_tick[BODY_KEYS["range"]][1]] == [1.0, 2.0]
    cut = _body_sample(enc, BODY_KEYS, 2)[:-5]  # not a run of whole frames: refused as one frame
    handler(SimpleNamespace(payload=_Payload(cut), key_expr=BODY_KEYS["body"]))
    assert 2 not in box.by_tick[BODY_KEYS["body"]] and box.decoder.total_dropped == 2


def test_split_finds_the_frames_of_a_sample_by_their_lengths():
    enc = Encoder(7, b"k" * 32)
    frames_ = [
        enc.tick("a", 0.0, 0),
        enc.state("b", 0.0, [1, 2, 3], [0, 0, 0], [0, 0, 0]),
        Encoder(7).tick("c", 0, 1),
    ]
    assert framing.split(b"".join(frames_)) == frames_
    assert [framing.message_id(f) for f in frames_] == [
        message_id("tick"),
        message_id("body_state"),
        message_id("tick"),
    ]
    assert framing.split(b"".join(frames_)[:-1]) is None
    assert framing.split(b"") is None and framing.split(b"\x00" * 20) is None


class _Payload:
    """What a Zenoh sample's payload offers a handler: its length and its bytes."""

    def __init__(self, frame: bytes) -> None:
        self.frame = frame

    def __len__(self) -> int:
        return len(self.frame)

    def to_bytes(self) -> bytes:
        return self.frame


def test_a_signed_frame_moved_to_another_key_is_dropped_and_counted():
    """The world signs every body's frames with one system id: only the key binds a stream to its body."""
    secret = new_key()
    world, dec = Encoder(252, secret), Decoder(secret)
    l1, f1 = "fcswarm/s/body/L1/state", "fcswarm/s/body/F1/state"
    frame = world.state(l1, 0.1, [1, 0, 1], [0, 0, 0], [0, 0, 0])
    assert dec.decode(f1, "body_state", frame) is None  # relayed onto F1's key before F1 hears L1's
    assert dec.decode(l1, "body_state", frame) is not None  # on its own key it is good
    for k in range(1, 20):  # a relay that follows each genuine frame
        genuine = world.state(f1, 0.1 + k * 0.01, [0, 0, 1], [0, 0, 0], [0, 0, 0])
        relayed = world.state(l1, 0.1 + k * 0.01, [1, 0, 1], [0, 0, 0], [0, 0, 0])
        assert dec.decode(f1, "body_state", genuine).p.tolist() == [0, 0, 1]
        assert dec.decode(f1, "body_state", relayed) is None
    assert dec.dropped["wrong key"] + dec.dropped["forged"] == 20
    assert dec.received[f1] == 19
    # one agent's signed state on another agent's state key
    a1, a2 = Encoder(1, secret), "fcswarm/s/agent/L2/state"
    moved = a1.state("fcswarm/s/agent/L1/state", 0.5, [5, 5, 5], [0, 0, 0], [0, 0, 0])
    assert dec.decode(a2, "agent_state", moved) is None
    assert dec.total_dropped == 21


def test_keys_whose_link_ids_collide_are_still_bound_by_their_secret():
    keys = [f"fcswarm/s/body/A{i}/state" for i in range(600)]
    first: dict[int, str] = {}
    a = b = ""
    for k in keys:
        if link_id(k) in first:
            a, b = first[link_id(k)], k
            break
        first[link_id(k)] = k
    assert a and b and link_id(a) == link_id(b)
    secret = new_key()
    dec = Decoder(secret)
    frame = Encoder(252, secret).state(a, 0.1, [1, 0, 1], [0, 0, 0], [0, 0, 0])
    assert dec.decode(b, "body_state", frame) is None
    assert dec.dropped["forged"] == 1


def test_an_oversized_frame_is_refused_before_decoding():
    dec = Decoder()
    frame = Encoder(3).state("k", 0.1, [1, 0, 1], [0, 0, 0], [0, 0, 0])
    assert dec.decode("k", "agent_state", frame + bytes(MAX_FRAME)) is None
    assert dec.dropped == {"oversized": 1}
    assert dec.decode("k", "agent_state", frame) is not None


def test_common_messages_keep_common_xml_ids_and_crc_extras():
    """The subset copies common.xml's definitions: a message's id, CRC extra and field layout are those of
    pymavlink's own common module, so QGroundControl, MAVProxy and mavlogdump read fcswarm's frames."""
    from pymavlink.dialects.v20 import common

    from fcswarm.protocol.dialect import COMMON

    for name in COMMON:
        ours = mav.mavlink_map[getattr(mav, f"MAVLINK_MSG_ID_{name}")]
        theirs = common.mavlink_map[getattr(common, f"MAVLINK_MSG_ID_{name}")]
        assert ours.msgname == theirs.msgname == name
        assert (ours.crc_extra, ours.fieldnames, ours.fieldtypes) == (
            theirs.crc_extra,
            theirs.fieldnames,
            theirs.fieldtypes,
        ), name
    for name in ("MAV_CMD_NAV_LAND", "MAV_CMD_DO_FLIGHTTERMINATION", "MAV_COMP_ID_ONBOARD_COMPUTER"):
        assert getattr(mav, name) == getattr(common, name)


def test_the_run_key_differs_for_each_swarm_and_run_and_a_run_is_written_as_it_is_read():
    from fcswarm.errors import FcswarmError
    from fcswarm.protocol.wire import Run, new_key, run_key

    swarm_key, run = new_key(), Run.new()
    assert Run.parse(str(run)) == run and len(run.id) == 16
    key = run_key(swarm_key, "lab", run)
    others = {
        run_key(swarm_key, "lab2", run),
        run_key(swarm_key, "lab", Run.new()),
        run_key(new_key(), "lab", run),
    }
    assert key == run_key(swarm_key, "lab", run) and key not in others and len(others) == 3
    assert key != swarm_key
    for bad in ("", "abc@1", "0123456789abcdef", "0123456789abcdeg@1", "0123456789abcdef@-1", "x\n@1"):
        with pytest.raises(FcswarmError, match=r"--run .*expected ID@STARTED") as e:
            Run.parse(bad)
        assert "\n" not in str(e.value)


def test_a_frame_signed_for_one_run_is_refused_in_another_with_the_same_key_file_and_swarm():
    from fcswarm.protocol.wire import Run, new_key, run_key

    swarm_key = new_key()
    first, second = Run.new(), Run.new()
    old = Encoder(253, run_key(swarm_key, "lab", first)).estop("fcswarm/lab/estop", 0.0, "operator")
    dec = Decoder(run_key(swarm_key, "lab", second), since=second.started)
    assert dec.decode("fcswarm/lab/estop", "estop", old) is None and dec.dropped["forged"] == 1
    fresh = Encoder(253, run_key(swarm_key, "lab", second)).estop("fcswarm/lab/estop", 0.0, "operator")
    assert dec.decode("fcswarm/lab/estop", "estop", fresh) is not None


def test_a_new_stream_is_accepted_only_from_the_run_start_on():
    from fcswarm.protocol.wire import new_key, signing_time

    key = new_key()
    before = Encoder(4, key).state("k", 0.1, [1, 2, 3], [0, 0, 0], [0, 0, 0])  # signed now
    later = Decoder(key, since=signing_time() + 100_000)  # a run that starts a second from now
    assert later.decode("k", "agent_state", before) is None and later.dropped["replayed"] == 1
    assert Decoder(key, since=signing_time() - 100_000).decode("k", "agent_state", before) is not None
