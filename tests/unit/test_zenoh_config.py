"""Session configuration in zenoh-python's order: the -c file first, the flags on top, fcswarm's defaults
only where the file leaves Zenoh's, --cfg last; and locators of every kind the library accepts."""

from __future__ import annotations

import json
import threading

import pytest

from fcswarm.errors import FcswarmError
from fcswarm.runtime import bus

FILE = """{
  mode: "client", // a comment, as JSON5 allows
  connect: { endpoints: ["tcp/127.0.0.1:7999"] },
  scouting: { multicast: { enabled: true } },
  transport: { link: { tx: { lease: 3000 } } },
}
"""


def _get(c, key):  # type: ignore[no-untyped-def]
    return json.loads(c.get_json(key))


@pytest.fixture
def zenoh_file(tmp_path):
    path = tmp_path / "zenoh.json5"
    path.write_text(FILE)
    return str(path)


def test_the_file_is_the_base_and_what_it_sets_survives(zenoh_file):
    c = bus.config([], [], mode=None, base=zenoh_file)
    assert _get(c, "mode") == "client"
    assert _get(c, "connect/endpoints") == ["tcp/127.0.0.1:7999"]
    assert _get(c, "scouting/multicast/enabled") is True  # the file's choice, not fcswarm's default
    assert _get(c, "transport/link/tx/lease") == 3000
    assert _get(c, "scouting/gossip/enabled") is False  # the file is silent: fcswarm's default
    assert _get(c, "transport/link/rx/max_message_size") == bus.MAX_MESSAGE


def test_flags_apply_on_top_of_the_file_and_cfg_last(zenoh_file):
    c = bus.config(
        ["tcp/127.0.0.1:7001"],
        ["tcp/127.0.0.1:7002"],
        mode="peer",
        base=zenoh_file,
        entries=["transport/link/tx/lease:1500"],
    )
    assert _get(c, "mode") == "peer"
    assert _get(c, "listen/endpoints") == ["tcp/127.0.0.1:7001"]
    assert _get(c, "connect/endpoints") == ["tcp/127.0.0.1:7002"]
    assert _get(c, "transport/link/tx/lease") == 1500


def test_without_a_file_endpoints_are_explicit_and_scouting_is_off():
    c = bus.config([], ["tcp/127.0.0.1:7002"])
    assert _get(c, "mode") == "peer" and _get(c, "listen/endpoints") == []
    assert _get(c, "scouting/multicast/enabled") is False
    assert _get(c, "transport/link/tx/lease") == bus.LEASE_MS


@pytest.mark.parametrize("bad", ["127.0.0.1:7447", "tcp/", "TCP/127.0.0.1:1", "tcp/127.0.0.1:1 x"])
def test_a_malformed_locator_is_a_one_line_error(bad):
    with pytest.raises(FcswarmError, match="PROTOCOL/ADDRESS"):
        bus.config([bad], [])


@pytest.mark.parametrize("kind", ["udp", "unixsock-stream", "ws"])
def test_sessions_talk_over_other_locator_kinds(kind, tmp_path):
    address = (
        f"unixsock-stream/{tmp_path / 'z.sock'}"
        if kind == "unixsock-stream"
        else f"{kind}/127.0.0.1:{bus.free_port()}"
    )
    got = threading.Event()
    with bus.open_session(bus.config([address], [])) as a:
        a.declare_subscriber("fcswarm/test/kind", lambda sample: got.set())
        with bus.open_session(bus.config([], [address])) as b:
            for _ in range(50):
                b.put("fcswarm/test/kind", b"x")
                if got.wait(0.1):
                    break
    assert got.is_set(), f"nothing arrived over {address}"
