"""A process that joins late (``swarm:``) in a signed run takes only a scenario sealed with the swarm key:
a forged one served by a process without the key is ignored."""

from __future__ import annotations

import msgpack
import pytest

from fcswarm import bus
from fcswarm.errors import FcswarmError
from fcswarm.keys import Keys
from fcswarm.node import NodeOptions, fetch_scenario
from fcswarm.wire import new_key, seal, write_key


def _serve(session, keys, record):
    return session.declare_queryable(
        keys.scenario, lambda q: q.reply(keys.scenario, msgpack.packb(record, use_bin_type=True))
    )


def test_a_late_joiner_ignores_a_scenario_not_sealed_with_the_swarm_key(tmp_path):
    key = new_key()
    write_key(tmp_path / "swarm.key", key)
    keys = Keys("seal-test")
    port = bus.free_port()
    options = NodeOptions(
        scenario="swarm:",
        swarm=keys.swarm,
        listen=(),
        connect=(bus.endpoint(port),),
        links=0,
        run_dir=tmp_path,
        key_file=str(tmp_path / "swarm.key"),
    )
    with bus.open_session(bus.config([bus.endpoint(port)], [])) as server:
        forged = _serve(server, keys, {"name": "x", "toml": "POISON", "mac": seal(new_key(), "POISON")})
        with pytest.raises(FcswarmError, match="served its scenario"):
            fetch_scenario(options, timeout=2.0)
        forged.undeclare()
        _serve(server, keys, {"name": "x", "toml": "schema = 1", "mac": seal(key, "schema = 1")})
        assert fetch_scenario(options, timeout=5.0) == "schema = 1"
