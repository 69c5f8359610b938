"""The live job's pipe protocol (daq/daemon/jobprotocol.py): every message kind survives
pickling field for field, the progress record's JSON is the schema's, and a worker
process (spawned, as the daemon starts it) that is sent a message it does not take logs
it and goes on instead of crashing."""

from __future__ import annotations

import dataclasses
import multiprocessing
import pickle
import time
from typing import Any

import jsonschema
import numpy as np
import pytest

from calib.model import ShoulderModel, default_model
from daq.daemon import calworker
from daq.daemon.jobprotocol import (MESSAGES, Ack, Cancel, Decided, Fitted, JobSpec, Locate,
                             Located, NotLocated, ParameterProgress, Progress, Ready,
                             Refused, Samples, WorkerError)
from daq.schemas import TOPICS

RNG = np.random.default_rng(7)
PROGRESS = Progress(
    timestamp_ns=1_766_364_000_123_456_789, job="live-20261222-004500-1", state="running",
    elapsed_s=12.5, usable_poses=240, kept_poses=180, target_sigma=0.05,
    parameters=(ParameterProgress("d01", 0.071, 0.05, "mm"),
                ParameterProgress("S3", None, 0.002, "mm/V")),
    coverage=0.412, next_move="raise the arm to the left")
FITTED = Fitted(
    parameters={"d01": 0.12, "S3": 3.73}, std={"d01": 0.04}, identified=("d01",),
    covariance=np.array([[0.0016]]), sigma_over_bound={"d01": 1.3},
    fit={"indices": "rows", "pose_indices": [0, 3, 5], "rms_mm": 0.01},
    used=(0, 3, 5), notes=("gains given: S3",), forced=(),
    recent_agreement={"seconds": 10.0, "rms_mm": 0.02}, coverage=0.41)


def _examples() -> list[Any]:
    counts = RNG.integers(1, 65535, size=(5, 4))
    return [
        Samples(counts=counts, status=np.zeros(5, dtype=np.int64), index=np.arange(5)),
        Locate(files=("/s/part-0.mcap", "/s/part-1.mcap"), t_mono=np.arange(3) * 50_000_000,
               seq=np.array([7, 8, 9])),
        Cancel(), Ready(nice=10), Ack(), PROGRESS,
        Decided(outcome=FITTED, kept_index=np.array([2, 9, 40]), elapsed_s=31.25,
                progress=dataclasses.replace(PROGRESS, state="accepted", message="accepted")),
        Decided(outcome=Refused(gate="sigma", message="fit refused: too uncertain"),
                kept_index=np.array([1]), elapsed_s=300.0,
                progress=dataclasses.replace(PROGRESS, state="refused")),
        Located(rows=np.array([4, 10, 77]), log_ns=np.array([5, 6, 7]), start_ns=1),
        NotLocated(reason="holds 2 of the 3 poses the fit was given"),
        WorkerError(message="LinAlgError: singular matrix"),
    ]


def _same(a: Any, b: Any) -> bool:
    """Equal field for field, arrays by value and dtype, models by their parameters."""
    if type(a) is not type(b):
        return False
    if isinstance(a, np.ndarray):
        return a.dtype == b.dtype and a.shape == b.shape and bool(np.array_equal(a, b))
    if isinstance(a, ShoulderModel):
        return a.as_dict() == b.as_dict()
    if dataclasses.is_dataclass(a):
        return all(_same(getattr(a, f.name), getattr(b, f.name))
                   for f in dataclasses.fields(a))
    if isinstance(a, (tuple, list)):
        return len(a) == len(b) and all(map(_same, a, b))
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    return bool(a == b)


def test_every_message_kind_round_trips_through_pickle():
    examples = _examples()
    assert {type(m) for m in examples} == set(MESSAGES)      # none left untested
    for m in examples:
        back = pickle.loads(pickle.dumps(m))
        assert _same(back, m), m
        with pytest.raises(dataclasses.FrozenInstanceError):
            setattr(m, "job", None)          # frozen: no side changes one in passing
    # a changed field is seen: the comparison above can fail
    assert not _same(examples[0], dataclasses.replace(examples[0], index=np.arange(1, 6)))


def test_the_job_spec_carries_a_real_model_through_pickle():
    model = default_model().with_values({"S3": 3.731})
    spec = JobSpec(job="j", start=model, params="offsets", replaced=3, gains={"S3": 3.731})
    back = pickle.loads(pickle.dumps(spec))
    assert isinstance(back.start, ShoulderModel) and _same(back, spec)
    assert back.start.as_dict()["S3"] == pytest.approx(3.731)


def test_the_progress_json_is_the_schema_s_and_has_a_message_only_when_one_is_said():
    validator = jsonschema.Draft202012Validator(TOPICS["/calibration/progress"].schema)
    plain = PROGRESS.to_json()
    validator.validate(plain)
    assert "message" not in plain
    assert plain["timestamp"] == {"sec": 1_766_364_000, "nsec": 123_456_789}
    assert plain["parameters"][1] == {"name": "S3", "sigma": None, "target": 0.002,
                                      "unit": "mm/V"}
    said = dataclasses.replace(PROGRESS, message="stalled: ...").to_json()
    validator.validate(said)
    assert said["message"] == "stalled: ..." and list(said)[:-1] == list(plain)


def _next(conn: Any, kind: type, timeout: float = 60.0) -> Any:
    """The worker's next message of ``kind`` (its progress records passed over)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if conn.poll(0.5):
            m = conn.recv()
            if isinstance(m, kind):
                return m
            assert isinstance(m, Progress), m
    raise AssertionError(f"no {kind.__name__} from the worker within {timeout:g} s")


def test_the_worker_logs_a_message_it_does_not_take_and_goes_on(capfd):
    ctx = multiprocessing.get_context("spawn")
    conn, child = ctx.Pipe()
    spec = JobSpec(job="j", start=default_model(), params="offsets", duration_s=3600.0)
    proc = ctx.Process(target=calworker.run, args=(child, spec), daemon=True)
    proc.start()
    child.close()
    try:
        assert isinstance(_next(conn, Ready), Ready)
        conn.send(("samples", (np.zeros((1, 4)), np.zeros(1), np.zeros(1))))   # the old tags
        conn.send(Located(rows=np.arange(1), log_ns=np.arange(1), start_ns=0))  # not its own
        n = 3
        conn.send(Samples(counts=np.full((n, 4), 30000, dtype=np.int64),
                          status=np.zeros(n, dtype=np.int64), index=np.arange(n)))
        _next(conn, Ack)                     # still taking samples
        progress = _next(conn, Progress)
        assert progress.job == "j" and progress.state == "running"
        conn.send(Cancel())
        proc.join(30.0)
        assert proc.exitcode == 0
    finally:
        if proc.is_alive():
            proc.kill()
        proc.join(5.0)
        conn.close()
    err = capfd.readouterr().err
    assert "calibration worker: ignored a tuple while taking samples" in err
    assert "calibration worker: ignored a Located while taking samples" in err
