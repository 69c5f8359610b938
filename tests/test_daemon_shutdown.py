"""Stopping a daemon whose acquisition loop is stuck in a driver read.

In process, on the sim driver's ``hang_after_s`` fault: the read blocks until the
driver is closed, so :meth:`Daemon.shutdown` must close it before joining the loop.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

from daq.config import parse_config
from daq.daemon.daqd import Daemon
from daq.daemon.notify import Notifier
from daq.daemon.recorder import RecordRequest
from daq.session import is_complete, load_info

HANG_AFTER_S = 0.5
RATE_HZ = 20.0


def test_shutdown_with_the_loop_stuck_in_a_read_interrupts_it_and_finishes_the_session(
        tmp_path, caplog):
    cfg = parse_config({
        "driver": {"name": "sim", "seed": 5, "rate_hz": RATE_HZ,
                   "faults": {"hang_after_s": HANG_AFTER_S}},
        "paths": {"state_dir": str(tmp_path / "state"), "runtime_dir": str(tmp_path / "run")},
    })
    daemon = Daemon(cfg, Notifier(environ={}))
    caplog.set_level(logging.INFO)
    try:
        daemon.start()
        info = daemon.recorder.start(RecordRequest(name="stuck"))
        deadline = time.monotonic() + 30                # a wait for the hang, not a timing
        while not any("read() now blocks" in r.getMessage() for r in caplog.records):
            assert time.monotonic() < deadline, "the sim driver never hung"
            time.sleep(0.05)
        assert daemon.loop.alive                        # blocked in the driver's read
    finally:
        daemon.shutdown()

    # the loop had ended when shutdown joined it: the close released its read
    assert not daemon.loop.alive
    assert not any("did not end" in r.getMessage() for r in caplog.records)
    # nothing reported the interrupted read as a loop or driver error
    assert daemon.loop.errors == 0, daemon.loop.last_error
    # and the session was finalised with every sample read before the hang
    done = load_info(cfg.paths.sessions_dir / f"{info.id}.json")
    assert done.status == "complete"
    files = [cfg.paths.sessions_dir / f for f in done.files]
    assert files and all(is_complete(Path(f)) for f in files)
    assert 1 <= done.samples <= HANG_AFTER_S * RATE_HZ
