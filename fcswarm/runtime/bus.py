"""Zenoh sessions for fcswarm processes, and the mailbox their callbacks fill.

Profiles (docs/design.md §4):

``mesh``    every process is a peer listening on its own loopback endpoint, with multicast and gossip
            scouting off; it dials only the processes it shares a link with (a graph edge, a leader and
            the planner, an agent and its body). Zenoh ≥ 1.9 peers never relay, so data cannot reach a
            process that has no link to its source.
``router``  every process is a client of one router (``fcswarm router``: a Python session in router
            mode, so no external binary is needed; or zenohd in a container).

A sample's handler splits it into frames, decodes each and stores it under the mailbox's lock, by key
and tick (:class:`Inbox`). In lockstep the handlers run on the main loop: each subscription is a Zenoh FIFO
channel that the loop drains as it waits, blocking on the channel of the input it still misses, so
Zenoh's receiving threads never take the GIL (:meth:`Mailbox.wait_for`, :class:`Alarm`). On the wall clock
the handlers run on Zenoh's receiving thread (no Python thread per subscription), and a stored sample
wakes the main loop only once what it waits for holds (one wake-up per wait, not one per sample:
docs/runtime.md §5.1, §5.3).
"""

from __future__ import annotations

import contextlib
import json
import math
import re
import select
import signal
import socket
import threading
import time
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import zenoh

from fcswarm.errors import FcswarmError
from fcswarm.protocol import frames
from fcswarm.protocol.wire import CARRIES, MAX_SAMPLE, Decoder, message_id
from fcswarm.runtime.ports import free_port as free_port  # re-exported: where sessions are made
from fcswarm.runtime.ports import free_ports as free_ports

LEASE_MS = 1000
"""Link lease: a frozen peer is detected in about 0.75 s (docs/runtime.md §4.3)."""
MAX_MESSAGE = 512 * 1024
"""The largest message a session accepts [bytes] (Zenoh's ``transport/link/rx/max_message_size``, 1 GiB
by default): larger ones are dropped by the transport before they reach a callback. The largest thing
fcswarm sends is a served scenario (a resolved scenario of the largest swarm a launch accepts is well
under this); telemetry frames are at most :data:`fcswarm.protocol.wire.MAX_FRAME` bytes."""
MAX_RECORD = 64 * 1024
"""The largest msgpack record (health table, bridge ready record) a subscriber decodes [bytes]."""


ENDPOINT = re.compile(r"[a-z][a-z0-9-]*/\S+")
"""A Zenoh locator: ``<protocol>/<address>``, optionally ``#config`` or ``?metadata`` (tcp, tls, udp, quic,
ws, unixsock-stream, unixpipe, serial, vsock: whatever the Zenoh library was built with, which
:func:`open_session` reports in one line if it does not know the protocol)."""


def config(
    listen: list[str] | None,
    connect: list[str] | None,
    mode: str | None = "peer",
    base: str | None = None,
    entries: list[str] | None = None,
    connect_timeout: float | None = None,
) -> zenoh.Config:
    """A session config in zenoh-python's order: the ``base`` file (``-c``) first, then what is given
    (``mode``, ``listen``, ``connect``; ``None`` keeps the file's, or Zenoh's; an empty list with a file
    keeps the file's endpoints, without one means none), then fcswarm's defaults
    (no multicast, no gossip, fast reconnects, the lease, the message bound) wherever the file leaves
    Zenoh's own default, then ``entries`` (``--cfg``). Without a file, endpoints are explicit only: a
    process listens and dials exactly what it is given. The launcher and the tests use loopback endpoints
    only; deployments name their hosts."""
    for endpoint in [*(listen or []), *(connect or [])]:
        if not ENDPOINT.fullmatch(endpoint):
            raise FcswarmError(
                f"endpoint {endpoint!r}: expected PROTOCOL/ADDRESS, e.g. tcp/127.0.0.1:7447 or "
                "udp/127.0.0.1:7447"
            )
    try:
        c = zenoh.Config.from_file(base) if base else zenoh.Config()
    except Exception as exc:  # zenoh raises its own error types for unreadable or invalid files
        raise FcswarmError(f"-c {base}: cannot use this Zenoh configuration: {exc}") from None
    zenoh_default = zenoh.Config()

    def default(key: str, value: Any) -> None:
        """fcswarm's value for ``key``, unless the file set it to something other than Zenoh's default."""
        if base is None or c.get_json(key) == zenoh_default.get_json(key):
            c.insert_json5(key, json.dumps(value))

    if mode is not None:
        c.insert_json5("mode", json.dumps(mode))
    else:
        default("mode", "peer")
    effective = json.loads(c.get_json("mode"))
    if listen is not None and effective != "client":
        if listen or base is None:
            c.insert_json5("listen/endpoints", json.dumps(listen))
        else:
            default("listen/endpoints", [])
    if connect is not None and (connect or base is None):
        c.insert_json5("connect/endpoints", json.dumps(connect))
    given = [*(listen or []), *(connect or [])]
    if given and all(e.startswith("tls/") for e in given):
        c.insert_json5("transport/link/protocols", json.dumps(["tls"]))  # no plain-TCP link at all
    # peers retry in the background; a client waits at most connect_timeout (default: 60 s) in open()
    default("connect/timeout_ms", -1 if effective != "client" else round(1000 * (connect_timeout or 60.0)))
    default("connect/retry", {"period_init_ms": 50, "period_max_ms": 250, "period_increase_factor": 1.5})
    default("scouting/multicast/enabled", False)
    default("scouting/gossip/enabled", False)
    default("scouting/delay", 0)
    default("transport/link/tx/lease", LEASE_MS)
    default("transport/link/rx/max_message_size", MAX_MESSAGE)
    for entry in entries or []:
        key, sep, value = entry.partition(":")
        if not sep or not key:
            raise FcswarmError(f"--cfg {entry!r}: expected KEY:VALUE, e.g. transport/link/tx/lease:2000")
        try:
            c.insert_json5(key, value)
        except Exception as exc:
            raise FcswarmError(f"--cfg {entry!r}: {exc}") from None
    return c


def open_session(conf: zenoh.Config) -> zenoh.Session:
    """``zenoh.open`` with its errors (a busy port, no router to connect to) as one-line FcswarmErrors."""
    try:
        return zenoh.open(conf)
    except Exception as exc:  # zenoh.ZError and friends
        raise FcswarmError(f"cannot open the Zenoh session: {exc}") from None


def token_change(sample: zenoh.Sample) -> tuple[str, bool]:
    """A liveliness sample as (process name, alive): the token's last key segment, PUT or DELETE."""
    return str(sample.key_expr).rsplit("/", 1)[-1], sample.kind == zenoh.SampleKind.PUT


def endpoint(port: int, host: str = "127.0.0.1", scheme: str = "tcp") -> str:
    return f"{scheme}/{host}:{port}"


@dataclass(frozen=True)
class Inbox:
    """Where the frames of one key go in a :class:`Mailbox`: the key (the one they are signed for), their
    payload kind, whether a tick has several (``multi``: one per beam, say, kept as a list), the graph
    node they come from (``source``, for fault injection) and the system id that must have sent them."""

    key: str
    kind: str
    multi: bool = False
    source: str | None = None
    sender: int | None = None


class Mailbox:
    """Samples received on subscribed keys, by key and by tick, plus the set of keys heard (the receive
    audit). Filled from Zenoh callback threads; read under :attr:`cond`."""

    def __init__(self, decoder: Decoder, dt: float) -> None:
        self.decoder = decoder
        self.dt = dt
        self.cond = threading.Condition()
        self.by_tick: dict[str, dict[int, Any]] = defaultdict(dict)
        self.latest: dict[str, Any] = {}
        self.arrival: dict[str, dict[int, float]] = defaultdict(dict)
        """When each sample arrived (``time.monotonic()``), by key and tick: for latency figures."""
        self.heard: set[str] = set()
        self._awaited: list[Callable[[], bool]] = []
        """What the threads in :meth:`wait` wait for: a sample wakes them only once one of these holds."""
        self.bytes = 0
        """Payload bytes received on all subscribed keys."""
        self.samples = 0
        """Samples received on all subscribed keys (each one a callback on Zenoh's receiving thread)."""
        self.waits = 0
        """Calls of :meth:`wait`: how often the main loop waited for inputs."""
        self.wakeups = 0
        """How often a thread in :meth:`wait` was woken (by a stored sample, a notify or its timeout)."""
        self.alarm: Alarm | None = None
        """Channel mode (lockstep): subscriptions are FIFO channels drained by the thread that waits
        (:meth:`listen`, :meth:`wait_for`), and this wakes it out of a blocking receive."""
        self._channels: list[tuple[Any, Callable[[Any], None]]] = []
        self._channel_of: dict[str, tuple[str, Any, Callable[[Any], None]]] = {}

    def tick_of(self, t: float) -> int:
        return round(t / self.dt)

    def handler(self, inboxes: Sequence[Inbox], injector: Any = None) -> Callable[[zenoh.Sample], None]:
        """A callback for one subscribed key whose samples carry the frames of ``inboxes``: the key's own
        first, then any it carries (:data:`fcswarm.protocol.wire.CARRIES`). Each frame is decoded on its
        own, checked against its inbox's sender and stored by tick; frames carried for other receivers
        are skipped unread. With an ``injector`` (fault injection), frames from an inbox's ``source`` may
        be dropped or delivered late. The thread in :meth:`wait` is woken once per sample at most."""
        by_id: dict[int | None, Inbox] = {message_id(box.kind): box for box in inboxes}
        others = {message_id(k) for box in inboxes for k in CARRIES.get(box.kind, ())} - set(by_id)
        own = inboxes[0]

        def on_sample(sample: zenoh.Sample) -> None:
            size = len(sample.payload)
            if size == 0:  # no frame at all: the alarm waking a channel's receive (Alarm)
                return
            late: list[tuple[float, Inbox, Any]] = []
            with self.cond:
                self.samples += 1
                self.heard.add(str(sample.key_expr))
                self.bytes += size
                if size > MAX_SAMPLE:  # no sample is this long: refused before it is even copied
                    self.decoder.dropped["oversized"] += 1
                    return
                payload = sample.payload.to_bytes()
                stored = False
                for frame in frames.split(payload) or [payload]:  # not whole frames: the decoder says why
                    msgid = frames.message_id(frame)
                    if msgid in others:
                        continue
                    box = by_id.get(msgid, own)  # another message: the decoder counts it for this key
                    mark = self.decoder.mark(box.key)  # what an injected loss undoes back to
                    decoded = self._decoded(box, frame, mark)
                    if decoded is None:
                        continue
                    verdict = injector.verdict(box.source, decoded.t) if injector and box.source else 0.0
                    if verdict is None:  # an injected loss: as if the frame never arrived
                        self.decoder.forget(box.key, mark)
                    elif verdict > 0:
                        late.append((verdict, box, decoded))
                    else:
                        self._store(box, decoded)
                        stored = True
                if stored:
                    self._wake()
            for delay, box, decoded in late:
                timer = threading.Timer(delay, self._stored_late, (box, decoded))
                timer.daemon = True
                timer.start()

        return on_sample

    def _decoded(self, box: Inbox, frame: bytes, mark: tuple[int | None, int, int]) -> Any:
        """One frame of ``box`` decoded, or ``None``: dropped by the decoder, or not from the inbox's
        sender (its counters then go back to ``mark``, taken before it)."""
        decoded = self.decoder.decode(box.key, box.kind, frame)
        if decoded is not None and box.sender is not None and decoded.sysid != box.sender:
            self.decoder.forget(box.key, mark)  # not from this key's process
            self.decoder.dropped["wrong sender"] += 1
            return None
        return decoded

    def _store(self, box: Inbox, decoded: Any) -> None:
        """Keep a decoded frame by tick (under :attr:`cond`)."""
        key = box.key
        tick = self.tick_of(decoded.t) if hasattr(decoded, "t") else -1
        if box.multi:
            self.by_tick[key].setdefault(tick, []).append(decoded)
        else:
            self.by_tick[key][tick] = decoded
        if key not in self.latest or decoded.t >= self.latest[key].t:  # a late sample stays late
            self.latest[key] = decoded
        self.arrival[key][tick] = time.monotonic()

    def _stored_late(self, box: Inbox, decoded: Any) -> None:
        with self.cond:
            self._store(box, decoded)
            self._wake()

    def _wake(self) -> None:
        if any(ready() for ready in self._awaited):  # a wake-up per wait, not one per sample
            self.cond.notify_all()

    def wait(self, ready: Callable[[], bool], timeout: float, stop: threading.Event) -> bool:
        """Wait until ``ready()`` (called under the lock, also by the receiving thread after each sample it
        stores) holds; False on timeout or stop. Whatever else ``ready`` depends on (the stop flag,
        liveliness) notifies :attr:`cond` itself."""
        checks = 0

        def done() -> bool:
            nonlocal checks
            checks += 1  # once before sleeping, then once per wake-up
            return ready() or stop.is_set()

        with self.cond:
            self._awaited.append(ready)
            self.waits += 1
            try:
                return self.cond.wait_for(done, timeout) and not stop.is_set()
            finally:
                self._awaited.remove(ready)
                self.wakeups += max(0, checks - 1)

    def listen(
        self, key: str, subscriber: Any, on_sample: Callable[[Any], None], inboxes: Sequence[Inbox]
    ) -> None:
        """Channel mode: the samples of ``subscriber`` (a FIFO channel on ``key``) go to ``on_sample`` on
        the thread that waits, not on Zenoh's receiving thread, so a sample costs no hand-over of the GIL
        (docs/runtime.md §5.3); ``inboxes``: the keys whose frames it brings."""
        self._channels.append((subscriber, on_sample))
        for box in inboxes:
            self._channel_of[box.key] = (key, subscriber, on_sample)

    def drain(self) -> None:
        """Channel mode: take every sample waiting in the channels."""
        for subscriber, on_sample in self._channels:
            while (sample := subscriber.try_recv()) is not None:
                on_sample(sample)

    def wait_for(self, missing: Callable[[], str | None], timeout: float, stop: threading.Event) -> bool:
        """Wait until ``missing()`` (an inbox key the caller still needs a sample of, ``None`` once it has
        all) is ``None``; False on timeout or stop. In channel mode the waiting thread drains every
        channel, then blocks on the channel that brings the missing key, once per sample that arrives
        (the :attr:`alarm` ends the receive at the deadline, on a signal or a :meth:`ring`); otherwise as
        :meth:`wait`."""
        alarm = self.alarm
        if alarm is None:
            return self.wait(lambda: missing() is None, timeout, stop)
        self.waits += 1
        deadline = time.monotonic() + timeout
        while True:
            self.drain()
            with self.cond:
                key = missing()
            if key is None:
                return not stop.is_set()
            if stop.is_set() or time.monotonic() >= deadline:
                return False
            channel_key, subscriber, on_sample = self._channel_of[key]
            alarm.arm(channel_key, deadline)
            try:
                if stop.is_set():  # a halt before the alarm was armed has rung already: do not block
                    return False
                sample = subscriber.recv()
            finally:
                alarm.disarm()
            self.wakeups += 1
            on_sample(sample)

    def ring(self) -> None:
        """Wake a thread in :meth:`wait_for` to look again (a halt, a liveliness change)."""
        if self.alarm is not None:
            self.alarm.ring()

    def forget_before(self, tick: int) -> None:
        """Drop samples older than ``tick`` (bounded memory in long runs)."""
        with self.cond:
            for stores in (self.by_tick, self.arrival):
                for store in stores.values():
                    for old in [k for k in store if k < tick]:
                        del store[old]


class Alarm:
    """What ends a blocking receive on a FIFO channel, which Python cannot interrupt (the thread waits in
    Zenoh with the GIL released, so not even a signal's handler runs): a sample of no bytes, put on the
    key being waited on for this session only (:attr:`zenoh.Locality.SESSION_LOCAL`), at the wait's
    deadline, when :meth:`ring` is called, or when a signal arrives (:meth:`catch_signals`: SIGINT and
    SIGTERM then run their handlers as soon as the receive returns). Handlers skip empty samples. Its
    thread looks at the clock four times a second while nothing is armed."""

    def __init__(self, session: zenoh.Session) -> None:
        self.session = session
        self._key: str | None = None
        self._deadline = math.inf
        self._closed = False
        self._rx, self._tx = socket.socketpair()
        self._rx.setblocking(False)
        self._tx.setblocking(False)
        threading.Thread(target=self._run, name="fcswarm-alarm", daemon=True).start()

    def catch_signals(self) -> None:
        """Ring on every signal (:func:`signal.set_wakeup_fd`; from the main thread only)."""
        signal.set_wakeup_fd(self._tx.fileno(), warn_on_full_buffer=False)

    def arm(self, key: str, deadline: float) -> None:
        self._deadline, self._key = deadline, key

    def disarm(self) -> None:
        self._key = None

    def ring(self) -> None:
        with contextlib.suppress(OSError):  # a full socket has a ring pending already
            self._tx.send(b"\0")

    def close(self) -> None:
        self._closed = True
        self.ring()

    def _run(self) -> None:
        expired: tuple[str, float] | None = None  # the wait whose deadline it has already ended
        while not self._closed:
            key, deadline = self._key, self._deadline
            due = key is not None and (key, deadline) != expired
            wait = min(0.25, max(0.0, deadline - time.monotonic())) if due else 0.25
            rung, _, _ = select.select([self._rx], [], [], wait)
            if rung:
                with contextlib.suppress(OSError):
                    self._rx.recv(4096)
            key, deadline = self._key, self._deadline
            late = key is not None and (key, deadline) != expired and time.monotonic() >= deadline
            if key is not None and not self._closed and (rung or late):
                if late:
                    expired = (key, deadline)
                with contextlib.suppress(Exception):  # the session closing under it: nothing to wake
                    self.session.put(key, b"", allowed_destination=zenoh.Locality.SESSION_LOCAL)
