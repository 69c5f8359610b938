"""The acquisition loop's listeners: subscribed and removed while it runs, a stuck or
failing listener never stalls the loop nor the others, a full mailbox counts its drops."""

from __future__ import annotations

import threading
import time

from calib.model import default_model
from daq.daemon.acquisition import AcquisitionLoop
from daq.daemon.listeners import CalibrationChange, Listener, LogEvent, Mailbox, TaggedSample
from daq.daemon.calibration_in_force import ActiveCalibration, CalibrationSwitch
from daq.daemon.live import LiveState
from drivers.sim import SimDriver

BLUEPRINT = ActiveCalibration(default_model(), None, '{"version": null}', "blueprint")
V1 = ActiveCalibration(default_model().with_values({"d03": 100.7}), 1, '{"version": 1}', "v1")


class Collect(Listener):
    """Keeps everything (for the test), as a real listener would keep it in a Mailbox."""

    name = "collect"

    def __init__(self) -> None:
        self.samples: list[TaggedSample] = []
        self.events: list[LogEvent] = []
        self.changes: list[CalibrationChange] = []
        self.timeline: list[object] = []

    def on_sample(self, item: TaggedSample) -> None:
        self.samples.append(item)
        self.timeline.append(item)

    def on_event(self, event: LogEvent) -> None:
        self.events.append(event)

    def on_calibration(self, change: CalibrationChange) -> None:
        self.changes.append(change)
        self.timeline.append(change)


class Broken(Listener):
    name = "broken"

    def on_sample(self, item: TaggedSample) -> None:
        raise RuntimeError("a bug in a listener")


class StuckConsumer(Listener):
    """Its consumer thread never drains: the mailbox fills, the loop goes on."""

    name = "stuck"

    def __init__(self) -> None:
        self.box: Mailbox[TaggedSample] = Mailbox(5)

    def on_sample(self, item: TaggedSample) -> None:
        self.box.put(item)


def wait_for(cond, timeout=10.0):
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.01)


def run_loop(listeners, **driver):
    drv = SimDriver(seed=3, realtime=False, **driver)
    loop = AcquisitionLoop(drv, CalibrationSwitch(BLUEPRINT), listeners, read_timeout=0.05)
    loop.start()
    return drv, loop


def stop(drv, loop):
    loop.request_stop()
    drv.close()
    assert loop.stop()


def test_every_listener_sees_every_sample_in_order_with_its_calibration():
    a, b, live = Collect(), Collect(), LiveState()
    drv, loop = run_loop([a, live])
    try:
        wait_for(lambda: len(a.samples) >= 50)
        loop.add_listener(b)
        wait_for(lambda: len(b.samples) >= 50)
        loop.swap_calibration(V1)
        wait_for(lambda: b.changes and len(b.samples) > 100 and b.samples[-1].cal is V1)
        loop.remove_listener(a)
        n = len(a.samples)
        loop.event("info", "from another thread")
        wait_for(lambda: len(b.samples) > 200)
    finally:
        stop(drv, loop)
    assert len(a.samples) <= n + 1            # at most the pass under way when removed
    seqs = [x.sample.seq for x in a.samples]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))
    # b joined later: its samples are the tail of the same stream, one object per sample
    first = next(i for i, x in enumerate(a.samples) if x is b.samples[0])
    assert a.samples[first:] == b.samples[:len(a.samples) - first]
    # the swap happened between two samples, and the change came before the first V1 sample
    cals = [x.cal for x in b.samples]
    k = cals.index(V1)
    assert all(c is BLUEPRINT for c in cals[:k]) and all(c is V1 for c in cals[k:])
    assert [c.cal for c in b.changes] == [V1]
    assert b.timeline.index(b.changes[0]) == b.timeline.index(b.samples[k]) - 1
    assert [e.message for e in b.events] == ["from another thread"]
    assert live.samples >= len(b.samples)


def test_a_failing_or_stuck_listener_never_stops_the_loop_nor_the_others():
    good, stuck = Collect(), StuckConsumer()
    drv, loop = run_loop([Broken(), stuck, good])
    try:
        wait_for(lambda: len(good.samples) >= 300)
    finally:
        stop(drv, loop)
    assert loop.listener_errors >= 300 and loop.errors == 0
    assert len(stuck.box) == 5 and stuck.box.overflows == len(good.samples) - 5 > 0
    seqs = [x.sample.seq for x in good.samples]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))


def test_mailbox_is_bounded_and_keeps_order():
    box: Mailbox[int] = Mailbox(3)
    assert [box.put(i) for i in range(5)] == [True, True, True, False, False]
    box.put_always(99)
    assert box.overflows == 2 and box.drain() == [0, 1, 2, 99] and len(box) == 0


def test_mailbox_from_two_threads_loses_nothing_below_its_bound():
    box: Mailbox[int] = Mailbox(1_000_000)
    got: list[int] = []
    done = threading.Event()

    def consume():
        while not done.is_set() or len(box):
            got.extend(box.drain())
            time.sleep(0.001)

    t = threading.Thread(target=consume)
    t.start()
    for i in range(100_000):
        box.put(i)
    done.set()
    t.join()
    assert got == list(range(100_000)) and box.overflows == 0


def test_a_swap_is_waited_for_until_the_loop_takes_it():
    switch = CalibrationSwitch(BLUEPRINT)
    switch.swap(V1)
    assert not switch.wait_taken(0.05) and switch.current is BLUEPRINT   # no loop: pending
    drv = SimDriver(seed=3, realtime=False)
    loop = AcquisitionLoop(drv, switch, [], read_timeout=0.05)
    loop.start()
    try:
        assert switch.wait_taken(10.0) and switch.current is V1
    finally:
        stop(drv, loop)
