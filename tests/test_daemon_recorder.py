"""The recorder between loop and disk: a stuck writer never blocks the loop, overflows
are counted and logged, calibrations switch between two samples, --duration is exact."""

from __future__ import annotations

import json
import time

from mcap.reader import make_reader

from calib.model import default_model
from daq.config import SessionSettings
from daq.live import ActiveCalibration
from daq.recorder import Recorder, RecordRequest
from daq.session import SessionContext
from test_session import samples

BLUEPRINT = ActiveCalibration(default_model(), None, '{"version": null}', "blueprint")
V1 = ActiveCalibration(default_model().with_values({"d03": 100.7}), 1, '{"version": 1}', "v1")


def recorder(tmp_path, **settings) -> Recorder:
    ctx = lambda: SessionContext("r", "o", "test", "", None, BLUEPRINT.json_text)  # noqa: E731
    r = Recorder(tmp_path, SessionSettings(chunk_seconds=0.1, fsync="close", **settings), ctx)
    r.start_thread()
    return r


def read(path):
    out = {}
    with open(path, "rb") as f:
        for _s, ch, m in make_reader(f).iter_messages():
            out.setdefault(ch.topic, []).append(json.loads(m.data))
    return out


def test_stuck_writer_never_blocks_the_loop_and_overflows_are_logged(tmp_path):
    r = recorder(tmp_path, queue_samples=10)
    info = r.start(RecordRequest(name="slow disk"))
    with r._lock:                            # the writer is stuck (a disk that hangs)
        t0 = time.monotonic()
        for s in samples(50):
            r.offer(s, BLUEPRINT)            # returns at once, full or not
        assert time.monotonic() - t0 < 1.0
        assert r.overflows == 40
    done = r.stop()
    msgs = read(tmp_path / info.files[0])
    assert len(msgs["/lvdt/raw"]) == 10 and done.samples == 10 and done.overflows == 40
    assert any("overflow: 40 sample(s) dropped" in m["message"] for m in msgs["/daq/log"])
    r.shutdown()


def test_calibration_switches_between_two_samples(tmp_path):
    r = recorder(tmp_path)
    info = r.start(RecordRequest(name="swap"))
    batch = samples(20)
    for s in batch[:7]:
        r.offer(s, BLUEPRINT)
    r.calibration_changed(1, V1.json_text, "v1")
    for s in batch[7:]:
        r.offer(s, V1)
    r.stop()
    msgs = read(tmp_path / info.files[0])
    versions = [m["calibration_version"] for m in msgs["/shoulder/consistency"]]
    assert versions == [None] * 7 + [1] * 13
    lengths = [m["lengths_mm"][2] for m in msgs["/lvdt/length"]]
    assert abs((lengths[7] - lengths[6]) - 3.7) < 0.01     # d03 moved by 3.7 mm at the swap
    assert any("calibration v1 in force" in m["message"] for m in msgs["/daq/log"])
    r.shutdown()


def test_duration_keeps_duration_times_rate_samples(tmp_path):
    r = recorder(tmp_path)
    r.start(RecordRequest(name="timed", duration_s=1.0))
    for s in samples(40):                    # 2 s of samples, 50 ms apart
        r.offer(s, BLUEPRINT)
    deadline = time.monotonic() + 10
    while r.status()["recording"]:
        assert time.monotonic() < deadline
        time.sleep(0.05)
    assert r.last_session.samples == 20 and r.last_session.status == "complete"
    r.shutdown()
