"""What a process measures of itself for the benchmark: CPU by thread, samples, waits and wake-ups."""

from __future__ import annotations

import threading
import time
from types import SimpleNamespace

from fcswarm.protocol.wire import Decoder, Encoder
from fcswarm.runtime.bus import Inbox, Mailbox
from fcswarm.runtime.threads import cpu_by_thread
from tests.unit.test_wire import _Payload


def _spin(seconds: float) -> None:
    end = time.process_time() + seconds
    while time.process_time() < end:
        pass


def test_cpu_is_split_between_the_main_thread_and_the_others():
    before = cpu_by_thread()
    _spin(0.3)
    spun, done = threading.Event(), threading.Event()

    def work() -> None:  # spins, then stays alive: an ended thread leaves /proc/self/task
        _spin(0.3)
        spun.set()
        done.wait(10)

    worker = threading.Thread(target=work)
    worker.start()
    spun.wait(10)
    after = cpu_by_thread()
    done.set()
    worker.join()
    assert after["main"] - before.get("main", 0.0) >= 0.25  # the spin of the main thread, and only that
    assert after.get("other", 0.0) >= 0.25  # the worker's, under its name ("python"), as "other"
    assert after["main"] - before.get("main", 0.0) < 0.3 + 0.2


def test_the_mailbox_counts_samples_waits_and_the_wake_ups_inside_them():
    box = Mailbox(Decoder(), 0.01)
    on_sample = box.handler([Inbox("k", "agent_state")])
    enc = Encoder(1)
    stop = threading.Event()
    assert box.wait(lambda: True, 1.0, stop)  # ready at once: a wait without a wake-up
    frames = [enc.state("k", 0.01 * k, [1, 2, 3], [0, 0, 0], [0, 0, 0]) for k in range(3)]

    def feed() -> None:
        for f in frames:
            time.sleep(0.05)
            on_sample(SimpleNamespace(key_expr="k", payload=_Payload(f)))

    feeder = threading.Thread(target=feed)
    feeder.start()
    assert box.wait(lambda: 2 in box.by_tick["k"], 5.0, stop)  # woken by the third sample only
    feeder.join()
    assert box.samples == 3 and box.waits == 2
    assert box.wakeups == 1  # a stored sample wakes the waiter only once what it waits for holds


def _channel_mailbox():
    """A mailbox in channel mode on a loopback session, and a second session that publishes to it."""
    import zenoh

    from fcswarm.runtime import bus
    from fcswarm.runtime.ports import free_port

    port = free_port()
    mine = bus.open_session(bus.config([bus.endpoint(port)], []))
    theirs = bus.open_session(bus.config([], [bus.endpoint(port)]))
    box = Mailbox(Decoder(), 0.01)
    box.alarm = bus.Alarm(mine)
    inbox = Inbox("t/agent/L1/state", "agent_state", sender=1)
    subscriber = mine.declare_subscriber(inbox.key, zenoh.handlers.FifoChannel(64))
    box.listen(inbox.key, subscriber, box.handler([inbox]), [inbox])
    deadline = time.monotonic() + 10
    while not list(theirs.info.peers_zid()) and time.monotonic() < deadline:
        time.sleep(0.01)
    return mine, theirs, box, inbox, subscriber


def test_a_channel_wait_is_woken_by_its_sample_by_its_deadline_and_by_a_ring():
    """Lockstep's receive path (bus.Mailbox.wait_for in channel mode): the main thread blocks in the
    channel's receive with the GIL released; a sample from another session ends it, and so does the
    alarm, at the deadline or when rung after a stop, without a sample."""
    mine, theirs, box, inbox, subscriber = _channel_mailbox()
    stop = threading.Event()
    missing = lambda: None if 3 in box.by_tick[inbox.key] else inbox.key  # noqa: E731
    try:
        start = time.monotonic()
        assert not box.wait_for(missing, 0.5, stop)  # nothing comes: the alarm ends it at its deadline
        assert 0.45 <= time.monotonic() - start < 3.0
        frame = Encoder(1).state(inbox.key, 0.03, [1, 2, 3], [0, 0, 0], [0, 0, 0])
        threading.Timer(0.3, lambda: theirs.put(inbox.key, frame)).start()
        assert box.wait_for(missing, 10.0, stop)  # the sample of tick 3 ends it
        assert box.by_tick[inbox.key][3].p.tolist() == [1, 2, 3] and box.samples == 1  # wake-ups skipped
        later = lambda: None if 4 in box.by_tick[inbox.key] else inbox.key  # noqa: E731

        def halt() -> None:
            stop.set()
            box.ring()

        threading.Timer(0.3, halt).start()
        start = time.monotonic()
        assert not box.wait_for(later, 20.0, stop)  # a halt ends a wait long before its deadline
        assert time.monotonic() - start < 3.0
    finally:
        box.alarm.close()
        subscriber.undeclare()
        theirs.close()
        mine.close()
