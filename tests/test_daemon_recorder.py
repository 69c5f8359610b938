"""The recorder between loop and disk: a stuck writer never blocks the loop, overflows
are counted and logged, calibrations switch between two samples, --duration is exact."""

from __future__ import annotations

import dataclasses
import json
import socket
import time

import pytest
from mcap.reader import make_reader

from calib.model import default_model
from daq.daemon.listeners import CalibrationChange, TaggedSample
from daq.daemon.calibration_in_force import ActiveCalibration
from daq.daemon.recorder import RecordError, RecordRequest
from daq.session import SessionWriter, SplitPolicy
from support import BLUEPRINT, CTX, messages, read, recorder, samples

V1 = ActiveCalibration(default_model().with_values({"d03": 100.7}), 1, '{"version": 1}', "v1")


def test_stuck_writer_never_blocks_the_loop_and_overflows_are_logged(tmp_path):
    r = recorder(tmp_path, queue_samples=10)
    info = r.start(RecordRequest(name="slow disk"))
    with r._lock:                            # the writer is stuck (a disk that hangs)
        t0 = time.monotonic()
        for s in samples(50):
            r.on_sample(TaggedSample(s, BLUEPRINT))     # returns at once, full or not
        assert time.monotonic() - t0 < 1.0
        assert r.overflows == 40
    done = r.stop()
    msgs = read(tmp_path / info.files[0])
    assert len(msgs["/lvdt/raw"]) == 10 and done.samples == 10 and done.overflows == 40
    assert any("overflow: 40 sample(s) dropped" in m["message"] for m in msgs["/daq/log"])
    r.shutdown()


def record_a_swap(tmp_path, n: int, k: int, cal: ActiveCalibration) -> dict:
    """A session of ``n`` samples, the blueprint's then (from the ``k``-th) ``cal``'s:
    its messages by topic."""
    r = recorder(tmp_path)
    info = r.start(RecordRequest(name="swap"))
    batch = samples(n)
    for s in batch[:k]:
        r.on_sample(TaggedSample(s, BLUEPRINT))
    r.on_calibration(CalibrationChange(cal, time.time_ns()))
    for s in batch[k:]:
        r.on_sample(TaggedSample(s, cal))
    r.stop()
    r.shutdown()
    return read(tmp_path / info.files[0])


def test_calibration_switches_between_two_samples(tmp_path):
    msgs = record_a_swap(tmp_path, 20, 7, V1)
    versions = [m["calibration_version"] for m in msgs["/shoulder/consistency"]]
    assert versions == [None] * 7 + [1] * 13
    lengths = [m["lengths_mm"][2] for m in msgs["/lvdt/length"]]
    assert abs((lengths[7] - lengths[6]) - 3.7) < 0.01     # d03 moved by 3.7 mm at the swap
    assert any("calibration v1 in force" in m["message"] for m in msgs["/daq/log"])


def test_duration_keeps_duration_times_rate_samples(tmp_path):
    r = recorder(tmp_path)
    r.start(RecordRequest(name="timed", duration_s=1.0))
    for s in samples(40):                    # 2 s of samples, 50 ms apart
        r.on_sample(TaggedSample(s, BLUEPRINT))
    deadline = time.monotonic() + 10
    while r.status()["recording"]:
        assert time.monotonic() < deadline
        time.sleep(0.05)
    assert r.last_session.samples == 20 and r.last_session.status == "complete"
    r.shutdown()


def test_warm_started_batches_match_the_cold_solution_and_the_truth():
    import numpy as np

    from calib.kinematics import from_zyz_deg
    from calib.simulate import simulate
    from daq.daemon.derive import derive

    sim = simulate(default_model(), 30.0, seed=5)
    cold, _ = derive(BLUEPRINT, sim.counts)
    warm, start = [], None
    for i in range(0, len(sim.counts), 10):
        values, start = derive(BLUEPRINT, sim.counts[i:i + 10], start)
        warm.extend(values)
    q_cold = np.array([d.quaternion for d in cold])
    q_warm = np.array([d.quaternion for d in warm])
    assert np.allclose(np.abs(np.sum(q_cold * q_warm, axis=1)), 1.0, atol=1e-9)
    assert np.allclose([d.consistency_mm for d in cold], [d.consistency_mm for d in warm],
                       atol=1e-9)
    # the orientation found is the true one, to noise level (0.15 mm legs ~ 0.1 deg)
    R = from_zyz_deg(np.array([d.zyz_deg for d in warm]))
    err = np.degrees(np.arccos(np.clip((np.einsum("nij,nij->n", R, sim.R_true) - 1) / 2, -1, 1)))
    assert np.median(err) < 0.3
    # a start far from the batch (a 60 degree jump) falls back to the sub-chain start
    far = from_zyz_deg(np.array([[60.0, 40.0, -60.0]]))[0]
    jumped, _ = derive(BLUEPRINT, sim.counts[:10], far)
    assert all(d.converged for d in jumped)
    assert np.allclose([d.consistency_mm for d in jumped],
                       [d.consistency_mm for d in cold[:10]], atol=1e-6)


def test_a_progress_message_lands_on_its_own_channel_with_its_schema(tmp_path):
    import jsonschema

    from daq.daemon.recorder import TopicMessage
    from daq.schemas import TOPICS
    r = recorder(tmp_path)
    info = r.start(RecordRequest(name="progress"))
    for s in samples(5):
        r.on_sample(TaggedSample(s, BLUEPRINT))
    payload = {"timestamp": {"sec": 1, "nsec": 0}, "job": "j1", "state": "running",
               "elapsed_s": 1.0, "usable_poses": 5, "kept_poses": 5, "target_sigma": 0.05,
               "parameters": [{"name": "d03", "sigma": 0.4, "unit": "mm"}],
               "coverage": 0.1, "next_move": "tilt forward"}
    r.publish(TopicMessage("/calibration/progress", payload, time.time_ns()))
    r.stop()
    with open(tmp_path / info.files[0], "rb") as f:
        got = [(s.name, m.data) for s, ch, m in make_reader(f).iter_messages(
            topics=["/calibration/progress"])]
    assert [json.loads(d) for _, d in got] == [payload]
    assert got[0][0] == "daq.CalibrationProgress"
    jsonschema.Draft202012Validator(TOPICS["/calibration/progress"].schema).validate(payload)
    r.shutdown()


def test_a_sample_queued_as_a_timed_session_ends_never_leaks_into_the_next(tmp_path):
    r = recorder(tmp_path)
    first = r.start(RecordRequest(name="timed", duration_s=1.0))
    batch = samples(60)
    for s in batch[:40]:
        r.on_sample(TaggedSample(s, BLUEPRINT))
    deadline = time.monotonic() + 10
    while r.status()["recording"]:
        assert time.monotonic() < deadline
        time.sleep(0.02)
    # the loop put this one just before it saw the session end (the race a duration
    # stop leaves open): it is the ended session's, never the next one's
    r._q.put(TaggedSample(batch[40], BLUEPRINT))
    second = r.start(RecordRequest(name="next"))
    for s in batch[50:]:
        r.on_sample(TaggedSample(s, BLUEPRINT))
    r.stop()
    assert [m["seq"] for m in read(tmp_path / first.files[0])["/lvdt/raw"]] == \
        [s.seq for s in batch[:20]]
    assert [m["seq"] for m in read(tmp_path / second.files[0])["/lvdt/raw"]] == \
        [s.seq for s in batch[50:]]
    r.shutdown()


def test_the_journal_names_a_session_without_a_name_of_its_own_once(tmp_path, caplog):
    # issue 18: 'recording session X (X)' when no name is given; with one, 'X (name)'
    r = recorder(tmp_path)
    with caplog.at_level("INFO", logger="daq.recorder"):
        plain = r.start(RecordRequest())
        with pytest.raises(RecordError) as busy:
            r.start(RecordRequest(name="again"))
        r.stop()
        named = r.start(RecordRequest(name="knee"))
        r.stop()
    r.shutdown()
    lines = [m.getMessage() for m in caplog.records if "recording session" in m.getMessage()]
    assert plain.name == plain.id and lines == [
        f"recording session {plain.id} to {tmp_path / plain.files[0]}",
        f"recording session {named.id} (knee) to {tmp_path / named.files[0]}"]
    assert str(busy.value) == f"already recording session {plain.id}; 'daqctl record stop' first"
    logged = [[m["message"] for _, m in messages(tmp_path / s.files[0])["/daq/log"]
               if m["message"].endswith(" started")] for s in (plain, named)]
    assert logged == [[f"session {plain.id} started"], [f"session {named.id} (knee) started"]]


def _scenes(msgs):
    return [[e["id"] for e in m["entities"]] for m in msgs["/shoulder/scene"]]


def test_a_new_calibration_redraws_the_shoulder_with_its_geometry(tmp_path):
    moved = ActiveCalibration(default_model().with_values({"A1x": 70.7}), 1, '{"version": 1}',
                              "v1")                  # A1 2 mm further out than the blueprint
    msgs = record_a_swap(tmp_path, 60, 30, moved)          # 3 s, 50 ms apart
    shoulders = [m for m in msgs["/shoulder/scene"]
                 if [e["id"] for e in m["entities"]] == ["base", "end_plate"]]
    versions = [m["entities"][0]["metadata"] for m in shoulders]
    assert versions == [[{"key": "calibration_version", "value": "blueprint"}],
                        [{"key": "calibration_version", "value": "1"}]]
    a1 = [m["entities"][0]["spheres"][0]["pose"]["position"]["x"] for m in shoulders]
    assert a1 == [pytest.approx(0.0687), pytest.approx(0.0707)]     # m, A1's x each time
    assert _scenes(msgs).count(["legs"]) == 3  # 1 Hz over three seconds of samples


def test_every_split_part_starts_with_the_shoulder(tmp_path):
    r = recorder(tmp_path)
    info = r.start(RecordRequest(name="split", split=SplitPolicy(duration_s=1.0)))
    for s in samples(70):
        r.on_sample(TaggedSample(s, BLUEPRINT))
    info = r.stop()
    r.shutdown()
    assert len(info.files) >= 3
    for name in info.files:
        ids = _scenes(read(tmp_path / name))
        assert ids[0] == ["base", "end_plate"] and ids.count(["base", "end_plate"]) == 1


def test_every_part_names_its_device_for_foxglove(tmp_path):
    """The ``foxglove`` metadata record (Foxglove's data platform files recordings by
    device), read back with the mcap library."""
    for ctx, want in ((CTX, {"deviceName": socket.gethostname()}),
                      (dataclasses.replace(CTX, device_name="arm-2", device_id="rig-7"),
                       {"deviceName": "arm-2", "deviceId": "rig-7"})):
        w = SessionWriter(tmp_path, None, ctx, fsync="close")
        w.open()
        w.close()
        with open(tmp_path / w.info.files[0], "rb") as f:
            meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
        assert meta["foxglove"] == want
