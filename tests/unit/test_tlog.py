"""The telemetry log: entries round-trip, a torn tail keeps what came before, merging orders by time."""

from __future__ import annotations

from fcswarm.protocol.wire import Encoder, new_key
from fcswarm.runtime.tlog import Tlog, frames, merge


def _frames(sysid: int, n: int, signed: bool) -> list[bytes]:
    enc = Encoder(sysid, new_key() if signed else None)
    return [
        enc.state(f"fcswarm/x/agent/L{sysid}/state", 0.02 * k, (k, 0, 1), (0, 0, 0), (0, 0, 0))
        for k in range(n)
    ]


def test_entries_round_trip_signed_or_not_and_a_torn_tail_keeps_the_rest(tmp_path):
    path = tmp_path / "a.tlog"
    log = Tlog(path, every=3)
    sent = _frames(1, 5, signed=True) + _frames(2, 5, signed=False)
    for k, frame in enumerate(sent):
        log.write(frame, usec=1_000 + k)
    log.close()
    got = list(frames(path))
    assert [f for _, f in got] == sent and [t for t, _ in got] == list(range(1_000, 1_010))
    data = path.read_bytes()
    path.write_bytes(data[:-7])  # a kill in the middle of the last frame
    assert [f for _, f in frames(path)] == sent[:-1]
    path.write_bytes(data + b"\x00" * 8 + b"junk")  # junk after a whole log
    assert [f for _, f in frames(path)] == sent


def test_merge_orders_frames_by_time_across_processes(tmp_path):
    a, b = tmp_path / "a.tlog", tmp_path / "b.tlog"
    for path, sysid, start in ((a, 1, 0), (b, 2, 5)):
        log = Tlog(path)
        for k, frame in enumerate(_frames(sysid, 4, signed=True)):
            log.write(frame, usec=start + 10 * k)
        log.close()
    out = tmp_path / "run.tlog"
    assert merge([a, b, tmp_path / "missing.tlog"], out) == 8
    stamps = [t for t, _ in frames(out)]
    assert stamps == sorted(stamps) == [0, 5, 10, 15, 20, 25, 30, 35]


def test_a_restarted_process_cuts_the_torn_entry_its_kill_left_and_its_frames_follow(tmp_path):
    path = tmp_path / "agent-F1.tlog"
    first, second = _frames(1, 3, signed=True), _frames(1, 2, signed=False)
    log = Tlog(path)
    for k, frame in enumerate(first):
        log.write(frame, usec=k)
    log.close()
    path.write_bytes(path.read_bytes()[:-5])  # SIGKILL in the middle of the last entry
    log = Tlog(path)  # the restart
    for k, frame in enumerate(second):
        log.write(frame, usec=10 + k)
    log.write(b"\x81\xa4not a frame", usec=20)  # a msgpack record is not telemetry
    log.close()
    assert [f for _, f in frames(path)] == first[:-1] + second
