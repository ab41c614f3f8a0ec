"""What every fcswarm process shares: its Zenoh session, liveliness, heartbeat, signals and records.

A process opens one session in a ``with`` block, declares its subscriptions, then its ``alive`` token,
then waits until it sees the ``alive`` token of every process it shares a link with. Tokens travel the
same link as subscription declarations, in order, so once a peer's token is seen, that peer's
subscriptions are known here and nothing published is lost. Only then does it declare ``ready`` and
start publishing. SIGINT and SIGTERM set a stop flag; the session is closed and the records flushed on
every path.
"""

from __future__ import annotations

import contextlib
import logging
import signal
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
import zenoh

from fcswarm.config.scenario import VIRTUAL_LEADER, Scenario, load, to_toml
from fcswarm.errors import FcswarmError
from fcswarm.protocol.keys import MOCAP, MOCAP_SYSID, PLANNER, PLANNER_SYSID, WORLD_SYSID, Keys, is_world
from fcswarm.protocol.wire import (
    ESTOP_REASONS,
    MAX_FRAME,
    Decoder,
    Encoder,
    Estop,
    Run,
    load_key,
    run_key,
    swarm_tag,
)
from fcswarm.results.files import Appender
from fcswarm.runtime import bus, lifetime
from fcswarm.runtime.faults import Injector, load_faults
from fcswarm.runtime.health import LinkRow, link_state
from fcswarm.runtime.threads import cpu_by_thread
from fcswarm.runtime.tlog import Tlog
from fcswarm.security import operator
from fcswarm.security.credentials import load as load_credentials

CHANNEL_DEPTH = 4096
"""Samples a lockstep subscription's FIFO channel holds before Zenoh's receive waits for room: far more
than arrive between two waits of the main loop (a few a tick, every channel drained at each wait)."""
LINK_GRACE = 5.0
"""On the wall clock, how long [s] a process that has heard every linked process's ``alive`` token waits
for all its links before it goes on with those it has: a process restarted into a running swarm may
wait for a peer that does not dial it again soon, while the swarm flies on without it; what arrives over
the links it has is already used, and a missing link shows in the link table. Lockstep waits, as a tick
cannot start without every input."""


@dataclass(frozen=True)
class NodeOptions:
    """Command-line options every process takes (zenoh-python's example flags where they apply)."""

    scenario: str
    swarm: str
    listen: tuple[str, ...]
    connect: tuple[str, ...]
    links: int
    run_dir: Path
    clock: str = "lockstep"
    mode: str | None = "peer"
    """Zenoh session mode: ``peer`` (mesh profile) or ``client`` (router profile); ``None``: the ``-c``
    file's (else peer)."""
    peers: tuple[str, ...] = field(default=())
    """Process names this one shares a link with (it waits for their ``alive`` tokens)."""
    zenoh_config: str | None = None
    """A Zenoh JSON5 configuration file to start from (``-c``)."""
    zenoh_cfg: tuple[str, ...] = ()
    """``KEY:VALUE`` Zenoh configuration entries applied last (``--cfg``)."""
    key_file: str | None = None
    """The swarm key for MAVLink 2 signing (else $FCSWARM_SWARM_KEY, else unsigned)."""
    run: str | None = None
    """The run the swarm key signs for (:class:`fcswarm.protocol.wire.Run`, ``ID@STARTED``): needed with a
    swarm key, since frames are signed with the run's key (:func:`fcswarm.protocol.wire.run_key`)."""
    faults: str | None = None
    """A fault file (:mod:`fcswarm.runtime.faults`) to apply to what this process receives."""
    credentials: str | None = None
    """This process's credentials file (:mod:`fcswarm.security.credentials`): user/password, TLS
    certificates."""
    operator_key: str | None = None
    """The operator's public key (:mod:`fcswarm.security.operator`): a scenario fetched from the swarm
    (``swarm:``) is taken only with the operator's signature. Required for ``swarm:`` in a signed run."""
    scenario_signer: str | None = None
    """The operator's private key: this process serves the resolved scenario to late joiners, signed."""

    def signing(self) -> tuple[bytes | None, int]:
        """The run's signing key (``None``: unsigned) and the signing time from which a new stream is
        accepted (:attr:`fcswarm.protocol.wire.Run.started`)."""
        swarm_key = load_key(self.key_file)
        if swarm_key is None:
            return None, 0
        if self.run is None:
            raise FcswarmError(
                "a swarm key needs --run ID@STARTED, the run it signs for ('fcswarm launch', 'plan' and "
                "'compose' give it to every process)"
            )
        run = Run.parse(self.run)
        return run_key(swarm_key, self.swarm, run), run.started

    def session_config(self) -> zenoh.Config:
        """The session config: endpoints, then credentials, then ``--cfg`` entries."""
        auth = load_credentials(self.credentials).entries(bool(self.listen)) if self.credentials else []
        return bus.config(
            list(self.listen), list(self.connect), self.mode, self.zenoh_config, [*auth, *self.zenoh_cfg]
        )


class Records:
    """An append-only msgpack stream in the run folder, flushed every ``every`` entries and on close, so
    a killed process leaves everything up to its last flush. On a full or read-only disk, a write,
    flush or close raises a one-line :class:`~fcswarm.errors.FcswarmError` naming the file, and the
    file keeps every entry flushed before (:class:`~fcswarm.results.files.Appender`)."""

    def __init__(self, path: Path, every: int = 50) -> None:
        self._file = Appender(path, "records", every)

    def write(self, entry: dict[str, Any]) -> None:
        self._file.write(msgpack.packb(entry, use_bin_type=True))

    def flush(self) -> None:
        self._file.flush()

    def close(self) -> None:
        """Flush and close; closing twice (a node closed by its run and by a test) is no error."""
        self._file.close()


def read_records(path: Path) -> list[dict[str, Any]]:
    """Every entry of a records file that is a table with string keys, in order (what a process writes;
    anything else decoded from the file is skipped). Reading stops, keeping what came before, at a torn
    or corrupted tail (a kill mid-write, a full disk, junk appended). A missing file has no entries; one
    that cannot be read is a one-line :class:`~fcswarm.errors.FcswarmError`."""
    if not path.exists():
        return []
    out: list[dict[str, Any]] = []
    try:
        with path.open("rb") as handle:
            unpacker = msgpack.Unpacker(handle, raw=False)  # streamed: no limit on the file's size
            try:
                for entry in unpacker:
                    if isinstance(entry, dict) and all(isinstance(key, str) for key in entry):
                        out.append(entry)
            except (ValueError, TypeError, OverflowError, msgpack.UnpackException):
                pass  # a torn or corrupted tail: keep everything before it
    except OSError as exc:
        raise FcswarmError(f"{path}: cannot read records: {exc.strerror or exc}") from None
    return out


class Node:
    """One process's connection to the swarm."""

    def __init__(self, name: str, sysid: int, options: NodeOptions) -> None:
        self.name = name
        self.options = options
        self.scenario: Scenario = load(options.scenario)
        self.keys = Keys(options.swarm)
        secret, since = options.signing()
        self.encoder = Encoder(sysid, secret)
        self.decoder = Decoder(secret, since=since)
        self.mail = bus.Mailbox(self.decoder, self.scenario.bodies.dt)
        self.stop = threading.Event()
        self.session: zenoh.Session | None = None
        self._alive: set[str] = set()
        self._gone: set[str] = set()
        self._alive_cond = threading.Condition()
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._subscribers: list[Any] = []
        self._last_heartbeat = 0.0
        self._heartbeats: dict[str, float] = {}
        self._rate_base: dict[str, tuple[int, float]] = {}
        self._last_health = 0.0
        self.estop: Estop | None = None
        """The emergency stop this process obeyed, if any (it also sets :attr:`stop`)."""
        self.links_at_start = 0
        """Peers linked to this session once every link was up (the mesh audit)."""
        self.log = logging.getLogger(f"fcswarm.{name}")
        try:
            self.records = Records(options.run_dir / "records" / f"{name}.msgpack")
            self.tlog = Tlog(options.run_dir / "records" / f"{name}.tlog")
            lifetime.on_hard_exit(self.records.flush)  # an orphan whose stop hangs keeps what it recorded
            lifetime.on_hard_exit(self.tlog.flush)
        except OSError as exc:
            raise FcswarmError(f"{options.run_dir}: cannot write records: {exc.strerror or exc}") from None
        receiver = VIRTUAL_LEADER if name == PLANNER else name.removeprefix("agent-")
        self.injector = Injector(
            load_faults(options.faults, self.scenario) if options.faults else (), receiver
        )

    # -- lifecycle ---------------------------------------------------------------------------------

    def install_signal_handlers(self) -> None:
        def on_signal(signum: int, frame: Any) -> None:
            self.halt()

        signal.signal(signal.SIGINT, on_signal)
        signal.signal(signal.SIGTERM, on_signal)

    def halt(self) -> None:
        """Set the stop flag and wake every wait."""
        self.stop.set()
        for cond in (self.mail.cond, self._alive_cond):
            with cond:
                cond.notify_all()
        self.mail.ring()

    def _on_estop(self, sample: zenoh.Sample) -> None:
        with self.mail.cond:
            stop = self.decoder.decode(self.keys.estop, "estop", sample.payload.to_bytes())
        if stop is None or self.estop is not None or stop.swarm != swarm_tag(self.keys.estop):
            return  # unsigned, forged, replayed or another run's frames are dropped
        self.estop = stop
        self.log.warning("emergency stop (%s) from system %d", ESTOP_REASONS[stop.reason], stop.sysid)
        record = {"estop": {"t": stop.t, "reason": ESTOP_REASONS[stop.reason], "by": stop.sysid}}
        with contextlib.suppress(FcswarmError):  # a full disk, on a Zenoh thread: the close reports it
            self.records.write(record)
        self.halt()

    def open(self) -> zenoh.Session:
        self.session = bus.open_session(self.options.session_config())
        if self.options.clock == "lockstep":  # the inputs' channels drained by the main loop
            self.mail.alarm = bus.Alarm(self.session)
            if threading.current_thread() is threading.main_thread():
                self.mail.alarm.catch_signals()
        self._subscribers.append(
            self.session.liveliness().declare_subscriber(self.keys.alive_all, self._on_token, history=True)
        )
        signer = operator.load_signer(self.options.scenario_signer) if self.options.scenario_signer else None
        trusting = self.encoder.secret is None and self.options.operator_key is None
        if signer is not None or (trusting and self.name == PLANNER):  # an unsigned run trusts everyone
            self.serve_scenario(self.session, self.keys, self.scenario, signer)
        self._subscribers.append(self.session.declare_subscriber(self.keys.estop, self._on_estop))
        return self.session

    def serve_scenario(self, session: zenoh.Session, keys: Keys, s: Scenario, signer: Any) -> None:
        """Answer the ``scenario`` queryable with ``s``, signed by the operator's ``signer``."""
        reply = operator.served(signer, keys.swarm, s.name, to_toml(s), self.options.run or "")
        self._subscribers.append(serve(session, keys, reply))

    def close(self) -> None:
        if self.mail.alarm is not None:
            self.mail.alarm.close()
            if threading.current_thread() is threading.main_thread():
                signal.set_wakeup_fd(-1)
        try:
            if self.session is not None:  # first: no callback can write records after this
                self.session.close()  # type: ignore[no-untyped-call]
                self.session = None
        finally:
            try:
                self.records.close()
            finally:  # a full disk fails both: the tlog is closed too, and its error is the one shown
                self.tlog.close()

    def _on_token(self, sample: zenoh.Sample) -> None:
        name, put = bus.token_change(sample)
        back = False
        with self._alive_cond:
            if put:
                back = name in self._gone
                self._alive.add(name)
                self._gone.discard(name)
            else:
                self._alive.discard(name)
                self._gone.add(name)
            self._alive_cond.notify_all()
        with self.mail.cond:
            sysid = self._sysid_of(name) if back else None
            if sysid is not None:  # restarted (or reconnected): its sequence numbers start afresh
                self.decoder.restart(sysid)
            self.mail.cond.notify_all()
        self.mail.ring()  # a wait may depend on who is alive (the world's last tick)

    def _sysid_of(self, process: str) -> int | None:
        if process == PLANNER:
            return PLANNER_SYSID
        if process == MOCAP:
            return MOCAP_SYSID
        if is_world(process):  # every bridge sends as the one body system
            return WORLD_SYSID
        try:
            return self.scenario.agent(process.removeprefix("agent-")).id
        except KeyError:
            return None

    def is_alive(self, name: str) -> bool:
        with self._alive_cond:
            return name in self._alive

    def announce(self, timeout: float = 60.0) -> None:
        """Declare ``alive``, wait for every linked process's ``alive`` token and for the links."""
        assert self.session is not None
        self._subscribers.append(self.session.liveliness().declare_token(self.keys.alive(self.name)))
        deadline = time.monotonic() + timeout
        with self._alive_cond:
            ok = self._alive_cond.wait_for(
                lambda: self.stop.is_set() or set(self.options.peers) <= self._alive,
                max(0.0, deadline - time.monotonic()),
            )
        if not ok:
            missing = sorted(set(self.options.peers) - self._alive)
            raise FcswarmError(f"{self.name}: no sign of {', '.join(missing)} within {timeout:g} s")
        grace = time.monotonic() + LINK_GRACE
        while self.link_count() < self.options.links and not self.stop.is_set():
            if self.options.clock == "wall" and time.monotonic() > grace:
                self.log.warning(
                    "%d of %d links up after %g s; going on (the others may still come up)",
                    self.link_count(),
                    self.options.links,
                    LINK_GRACE,
                )
                break
            if time.monotonic() > deadline:
                raise FcswarmError(f"{self.name}: only {self.link_count()} of {self.options.links} links up")
            time.sleep(0.01)
        self.links_at_start = self.link_count()

    def link_count(self) -> int:
        assert self.session is not None
        return len(list(self.session.info.peers_zid())) + len(list(self.session.info.routers_zid()))

    # -- pub/sub -----------------------------------------------------------------------------------

    def subscribe(
        self,
        key: str,
        kind: str,
        multi: bool = False,
        source: str | None = None,
        sender: int | None = None,
        carried: Sequence[bus.Inbox] = (),
    ) -> None:
        """Subscribe to ``key``; ``source`` names the graph node it comes from (for fault injection).
        A frame on it must carry the system id of the process that publishes the key: ``sender``, else
        that of the ``source`` node (a frame moved from another process's key is dropped). ``carried``:
        the other keys' frames its samples bring (:data:`fcswarm.protocol.wire.CARRIES`)."""
        assert self.session is not None
        if source == VIRTUAL_LEADER:
            sender = PLANNER_SYSID
        elif source is not None:
            sender = self.scenario.agent(source).id
        inboxes = [bus.Inbox(key, kind, multi, source, sender), *carried]
        handler = self.mail.handler(inboxes, self.injector)
        subscriber: Any
        if self.mail.alarm is not None:  # lockstep: a FIFO channel the main loop drains as it waits
            subscriber = self.session.declare_subscriber(key, zenoh.handlers.FifoChannel(CHANNEL_DEPTH))
            self.mail.listen(key, subscriber, handler, inboxes)
        else:  # on Zenoh's receiving thread: no Python thread per subscription and no hand-off per sample
            subscriber = self.session.declare_subscriber(
                key, zenoh.handlers.Callback(handler, indirect=False)
            )
        self._subscribers.append(subscriber)

    def subscribe_samples(self, key: str, kind: str, sender: int, on_sample: Callable[[Any], None]) -> None:
        """Every sample of ``kind`` on ``key`` from system ``sender`` to ``on_sample``, on Zenoh's receiving
        thread as it arrives (no mailbox: a stream to pass on, not a tick's input); what does not decode,
        or comes from another system, is dropped and counted."""
        assert self.session is not None

        def handler(sample: zenoh.Sample) -> None:
            if len(sample.payload) > MAX_FRAME:
                with self.mail.cond:
                    self.decoder.dropped["oversized"] += 1
                return
            with self.mail.cond:  # one decoder for every callback thread
                self.mail.heard.add(str(sample.key_expr))
                mark = self.decoder.mark(key)
                decoded = self.decoder.decode(key, kind, sample.payload.to_bytes())
                if decoded is not None and decoded.sysid != sender:
                    self.decoder.forget(key, mark)
                    self.decoder.dropped["wrong sender"] += 1
                    decoded = None
            if decoded is not None:
                on_sample(decoded)

        self._subscribers.append(self.session.declare_subscriber(key, handler))

    def subscribe_records(self, key: str, on_record: Callable[[dict[str, Any]], None]) -> None:
        """msgpack records (not telemetry) on ``key`` to ``on_record``; what is not a map is dropped."""
        assert self.session is not None

        def handler(sample: zenoh.Sample) -> None:
            if len(sample.payload) > bus.MAX_RECORD:
                return
            try:
                record = msgpack.unpackb(sample.payload.to_bytes())
            except Exception:  # msgpack raises several unrelated types on bad input; nothing to keep
                return
            if isinstance(record, dict):
                on_record(record)

        self._subscribers.append(self.session.declare_subscriber(key, handler))

    def publish(self, key: str, *frames: bytes) -> None:
        """One sample on ``key`` of the frames given, in order (a body server's frames for one agent
        travel together: :data:`fcswarm.protocol.wire.CARRIES`); each frame to the tlog."""
        assert self.session is not None
        pub = self._publishers.get(key)
        if pub is None:
            pub = self._publishers[key] = self.session.declare_publisher(key)
        pub.put(frames[0] if len(frames) == 1 else b"".join(frames))
        for frame in frames:
            self.tlog.write(frame)
        self.heartbeat()

    def heartbeat(self) -> None:
        now = time.monotonic()
        if now - self._last_heartbeat >= 1.0:
            self._last_heartbeat = now
            key = self.keys.heartbeat(self.name)
            assert self.session is not None
            frame = self.encoder.heartbeat(key)
            self.session.put(key, frame)
            self.tlog.write(frame)

    # -- link health -------------------------------------------------------------------------------

    def watch_heartbeats(self, processes: Iterable[str]) -> None:
        """Note when each of these processes' HEARTBEATs arrives (for the link table)."""
        assert self.session is not None
        for process in processes:
            key = self.keys.heartbeat(process)

            def on_beat(sample: zenoh.Sample, key: str = key, process: str = process) -> None:
                with self.mail.cond:
                    if self.decoder.decode(key, "heartbeat", sample.payload.to_bytes()) is not None:
                        self._heartbeats[process] = time.monotonic()

            self._subscribers.append(self.session.declare_subscriber(key, on_beat))

    def link_rows(self, sources: dict[str, tuple[str, str]], t: float) -> list[LinkRow]:
        """One row per source ``{name: (key, process)}``, with the newest samples as of mission time t."""
        now = time.monotonic()
        rows = []
        with self.mail.cond:
            for source, (key, process) in sources.items():
                sample = self.mail.latest.get(key)
                received = self.decoder.received[key]
                base, since = self._rate_base.get(key, (0, now))
                self._rate_base[key] = (received, now)
                beat = self._heartbeats.get(process)
                age = None if sample is None else max(0.0, t - sample.t)
                heartbeat_age = None if beat is None else now - beat
                alive = self.is_alive(process) if self.session is not None else False
                rows.append(
                    LinkRow(
                        source=source,
                        seq=self.decoder.last_seq(key),
                        received=received,
                        lost=self.decoder.lost[key],
                        age=age,
                        rate=(received - base) / (now - since) if now > since else 0.0,
                        heartbeat_age=heartbeat_age,
                        alive=alive,
                        state=link_state(age, heartbeat_age, alive, self.scenario.links),
                    )
                )
        return rows

    def health_due(self) -> bool:
        """True once every 1/links.health_rate seconds of wall time."""
        now = time.monotonic()
        if now - self._last_health < 1.0 / self.scenario.links.health_rate:
            return False
        self._last_health = now
        return True

    def publish_record(self, key: str, record: dict[str, Any]) -> None:
        """A msgpack record (not telemetry) on ``key``."""
        assert self.session is not None
        self.session.put(key, msgpack.packb(record, use_bin_type=True))

    def wait(self, ready: Any, timeout: float) -> bool:
        return self.mail.wait(ready, timeout, self.stop)

    def wait_for(self, missing: Callable[[], str | None], timeout: float) -> bool:
        """Wait until ``missing()``, the key of an input still missing, is ``None``
        (:meth:`fcswarm.runtime.bus.Mailbox.wait_for`); False on timeout or stop."""
        return self.mail.wait_for(missing, timeout, self.stop)

    def summary(self) -> dict[str, Any]:
        """What this process heard and dropped (the receive audit), for its last record."""
        return {
            "summary": True,
            "heard": sorted(self.mail.heard),
            "received": dict(self.decoder.received),
            "dropped": dict(self.decoder.dropped),
            "lost": dict(self.decoder.lost),
            "links": self.links_at_start,
            "bytes_received": self.mail.bytes,
            "faults_applied": dict(self.injector.applied),
            "samples": self.mail.samples,
            "waits": self.mail.waits,
            "wakeups": self.mail.wakeups,
            "cpu": cpu_by_thread(),
        }


def serve(session: zenoh.Session, keys: Keys, reply: bytes) -> Any:
    """Declare the ``scenario`` queryable answering ``reply`` (:func:`fcswarm.security.operator.served`)."""
    return session.declare_queryable(keys.scenario, lambda query: query.reply(keys.scenario, reply))


def fetch_scenario(options: NodeOptions, timeout: float = 30.0) -> str:
    """The resolved scenario served on the ``scenario`` key of ``options.swarm``, for a process that
    joins late; returns its TOML text. With the operator's public key only a scenario the operator
    signed for this swarm is taken; a signed run (a swarm key) needs that key."""
    keys = Keys(options.swarm)
    if options.operator_key is None and load_key(options.key_file) is not None:
        raise FcswarmError(
            "swarm: in a signed run needs --operator-key FILE (the operator's public key, "
            "secrets/operator.pub): a scenario is taken only with the operator's signature"
        )
    verifier = operator.load_verifier(options.operator_key) if options.operator_key else None
    conf = options.session_config()
    deadline = time.monotonic() + timeout
    refused = 0
    with bus.open_session(conf) as session:
        while time.monotonic() < deadline:
            for reply in session.get(keys.scenario, timeout=1.0):
                if reply.ok is None or len(reply.ok.payload) > bus.MAX_MESSAGE:
                    continue
                payload = reply.ok.payload.to_bytes()
                toml = operator.accepted(verifier, options.swarm, payload, options.run or "")
                if toml is not None:
                    return toml
                refused += 1  # not a scenario, or not signed by the operator for this swarm
            time.sleep(0.1)
    why = f" ({refused} replies refused: not signed by the operator)" if refused else ""
    raise FcswarmError(f"no process of swarm {options.swarm!r} served its scenario within {timeout:g} s{why}")


def parse_list(values: Iterable[str] | None) -> tuple[str, ...]:
    return tuple(v for item in (values or []) for v in item.split(",") if v)
