"""The drift statistics (calib.drift) name the LVDT whose offset or gain moved, stay ok on
a right calibration and wait for motion; the daemon's watch (daq.daemon.health) starts again under
a new calibration."""

from __future__ import annotations

import numpy as np
import pytest

from calib.simulate import simulate
from calib.drift import MIN_MOTION_S, DriftWindow
from daq.daemon.calibration_in_force import ActiveCalibration, load_active_calibration
from daq.daemon.health import DriftWatch


@pytest.fixture(scope="module")
def blueprint(model, tmp_path_factory) -> ActiveCalibration:
    return load_active_calibration(tmp_path_factory.mktemp("empty"), model)


def _feed(window: DriftWindow, counts: np.ndarray, batch: int = 20):
    verdicts = []
    for i in range(0, len(counts), batch):
        window.add(counts[i:i + batch])
        verdicts.append(window.verdict())
    return verdicts


@pytest.mark.parametrize("lvdt", [1, 2, 3, 4])
def test_a_0_3_mm_offset_shift_is_named_within_60_s_of_motion(model, lvdt):
    name = f"d0{lvdt}"
    s = simulate(model, 60.0, seed=10 + lvdt, truth={name: model.values[name] + 0.3})
    v = _feed(DriftWindow(model, "v7"), s.counts)[-1]
    assert (v.status, v.suspect_lvdt, v.effect) == ("suspect", lvdt, "offset"), v
    assert 0.2 < v.estimate_mm < 0.4 and f"LVDT {lvdt}'s offset" in v.message
    assert v.calibration == "v7" and "disagree under v7" in v.message


def test_a_gain_error_is_named_as_a_gain(model):
    s = simulate(model, 25.0, seed=3, truth={"S3": model.values["S3"] * 1.01})
    v = _feed(DriftWindow(model, "v1"), s.counts)[-1]
    assert (v.status, v.suspect_lvdt, v.effect) == ("suspect", 3, "gain"), v


def test_the_right_model_is_ok_and_no_motion_is_unknown(model):
    s = simulate(model, 40.0, seed=21)
    verdicts = _feed(DriftWindow(model, "v1"), s.counts)
    assert {v.status for v in verdicts} <= {"unknown", "ok"} and verdicts[-1].status == "ok"
    assert verdicts[0].status == "unknown" and abs(verdicts[-1].estimate_mm) < 0.1
    still = DriftWindow(model, "v1")
    _feed(still, np.repeat(s.counts[:1], 400, axis=0))   # 20 s at rest: one pose
    assert still.verdict().status == "unknown" and still.motion_s < MIN_MOTION_S


def test_the_watch_starts_again_under_a_new_calibration(model, blueprint):
    from drivers.base import Sample
    from daq.daemon.listeners import TaggedSample
    s = simulate(model, 40.0, seed=4, truth={"d01": model.values["d01"] + 0.5})
    reports = []
    watch = DriftWatch(lambda level, msg: reports.append((level, msg)))
    fixed = ActiveCalibration(model.with_values({"d01": model.values["d01"] + 0.5}), 1,
                              "{}", "v1")

    def samples(cal, rows):
        for i, c in enumerate(rows):
            watch.on_sample(TaggedSample(Sample(seq=i, counts=tuple(int(x) for x in c),
                                                status=0, t_mono_ns=i, t_wall_ns=i), cal))
            if i % 20 == 19:
                watch.step()

    samples(blueprint, s.counts)
    assert watch.status()["status"] == "suspect" and watch.status()["suspect_lvdt"] == 1
    samples(fixed, s.counts[:100])                   # the recalibrated one: window anew
    assert watch.status()["status"] == "unknown" and watch.status()["calibration"] == "v1"
    samples(fixed, s.counts[100:])
    assert watch.status()["status"] == "ok"
    statuses = [msg.split(":")[1].strip() for _, msg in reports]
    assert statuses[-2:] == ["unknown", "ok"] and set(statuses[:-2]) == {"suspect"}
    assert [lv for lv, _ in reports[:-2]] == ["warning"] * (len(reports) - 2)
    assert "LVDT 1's offset" in reports[-3][1]      # named before the recalibration


def test_status_under_another_calibration_than_the_verdicts_is_unknown(model, blueprint):
    """Right after a swap, before the watch has seen a sample under the new calibration,
    ``status(current)`` names the new one and says ``unknown``, not the old verdict."""
    from drivers.base import Sample
    from daq.daemon.listeners import TaggedSample
    s = simulate(model, 20.0, seed=21)
    watch = DriftWatch(lambda level, msg: None)
    first = watch.status(blueprint)
    assert (first["status"], first["calibration"]) == ("unknown", blueprint.label)
    assert first["message"].startswith(f"no samples yet under {blueprint.label}")
    for i, c in enumerate(s.counts):
        watch.on_sample(TaggedSample(Sample(seq=i, counts=tuple(int(x) for x in c), status=0,
                                            t_mono_ns=i, t_wall_ns=i), blueprint))
    watch.step()
    assert watch.status(blueprint)["status"] == "ok" == watch.status()["status"]
    v1 = ActiveCalibration(model, 1, "{}", "v1")
    h = watch.status(v1)
    assert (h["status"], h["calibration"], h["suspect_lvdt"], h["window_s"]) == (
        "unknown", "v1", None, 0.0)
    assert h["message"] == (f"the calibration changed from {blueprint.label}: window "
                            f"restarting under v1, {MIN_MOTION_S:g} s of motion needed")
