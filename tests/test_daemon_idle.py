"""An idle daemon sleeps: only the acquisition thread wakes at the board's rate.

Counted from the kernel, not timed: ``voluntary_ctxt_switches`` of each of the
daemon's threads (``/proc/self/task/TID/status``) over a window in which nobody asks
anything and nothing is recorded. A thread that polls (a socket ``accept`` with a
timeout, a writer waking every chunk between sessions, a main thread checking for
signals every half second) wakes several times a second; one that blocks until
there is work does not wake at all. In process, so that the threads can be named.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import pytest

from daq.config import parse_config
from daq.daemon.daqd import Daemon
from daq.daemon.notify import Notifier
from daq.daemon.recorder import RecordRequest

WINDOW_S = 3.0


def _switches(thread: threading.Thread) -> int:
    status = Path(f"/proc/self/task/{thread.native_id}/status").read_text()
    line = next(x for x in status.splitlines() if x.startswith("voluntary_ctxt_switches"))
    return int(line.split()[1])


@pytest.fixture
def daemon(tmp_path):
    cfg = parse_config({
        "driver": {"name": "sim", "seed": 2},
        "paths": {"state_dir": str(tmp_path / "state"), "runtime_dir": str(tmp_path / "run")},
    })
    d = Daemon(cfg, Notifier(environ={}))
    d.start()
    try:
        assert d.loop.first_sample.wait(30)
        time.sleep(0.5)          # every thread reaches its wait (a start-up switch is not a wake)
        yield d
    finally:
        d.shutdown()


def _threads(d: Daemon) -> dict[str, threading.Thread]:
    """This daemon's threads (not another test's that happen to share the names)."""
    return {"control": d.control._thread, "session-writer": d.recorder._thread,
            "acquisition": d.loop._thread}


def test_between_sessions_only_the_acquisition_thread_wakes(daemon):
    watched = _threads(daemon)
    before = {name: _switches(t) for name, t in watched.items()}
    time.sleep(WINDOW_S)
    woke = {name: _switches(t) - before[name] for name, t in watched.items()}
    # blocked until asked: no wake-up at all
    assert woke["control"] == 0, woke
    assert woke["session-writer"] == 0, woke
    # the loop reads every sample (20 Hz): it is awake, and the count is not a fluke
    assert woke["acquisition"] >= WINDOW_S * 20 * 0.5, woke


def test_the_writer_wakes_per_chunk_while_recording_and_sleeps_again_after(daemon):
    writer = _threads(daemon)["session-writer"]
    daemon.recorder.start(RecordRequest(name="wakes"))
    time.sleep(0.5)
    n0 = _switches(writer)
    time.sleep(WINDOW_S)
    recording = _switches(writer) - n0
    chunks = WINDOW_S / daemon.recorder.settings.chunk_seconds
    assert recording >= chunks * 0.5, (recording, chunks)
    daemon.recorder.stop()
    time.sleep(0.5)
    n1 = _switches(writer)
    time.sleep(WINDOW_S)
    assert _switches(writer) - n1 == 0


def test_the_serving_thread_sleeps_until_a_stop_request_wakes_it(daemon):
    """serve() sleeps until the next STATUS= update (every 5 s): at most one wake-up
    in the window, and a stop request ends it at once, not at the next update."""
    result = []
    serving = threading.Thread(target=lambda: result.append(daemon.serve()), name="serving",
                               daemon=True)
    serving.start()
    time.sleep(0.5)                          # READY sent, now asleep
    n0 = _switches(serving)
    time.sleep(WINDOW_S)
    assert _switches(serving) - n0 <= 1
    assert serving.is_alive()
    daemon.request_stop()
    serving.join(2.0)
    assert not serving.is_alive(), "a stop request did not wake the serving thread"
    assert result == [0]
