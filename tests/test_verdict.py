"""The verdict on a calibration: ``recalibrate --from`` and a live job's end say the same
things in the same words (daq.cli.verdict; the live job's end under a real daqd is
in tests/test_daemon_demo.py), its sensor agreement is an RMS over the last seconds
beside the level the noise predicts, and its coverage is the live guide's."""

from __future__ import annotations

import json

import numpy as np
import pytest

from calib.guide import PoseGuide, workspace_coverage
from calib.quality import recent_agreement
from calib.simulate import simulate
from conftest import run_daqctl
from daq.cli.commands.live_recalibrate import _summary
from daq.rawfile import write_csv

pytestmark = pytest.mark.usefixtures("no_system_config")

#: The verdict's lines, by how each begins, in order.
VERDICT = ("verdict: accepted, every gate passed: condition ",
           "sensor agreement over the last 10 s (", "chi-square ", "fit: residual RMS ",
           "old: ", "parameter        old  ->      new     1-sigma    change",
           "d01 ", "d02 ", "d03 ", "d04 ", "gains S1..S4: ", "coverage ")


@pytest.fixture(scope="module")
def session(tmp_path_factory, model):
    d = tmp_path_factory.mktemp("verdict")
    s = simulate(model, 120.0, seed=12, truth={"d03": 100.7, "S3": 3.731})
    write_csv(d / "s.csv", s.t_s, s.counts)
    return d, s


def verdict_of(text: str) -> list[str]:
    lines = [ln.strip() for ln in text.splitlines()]
    start = next(i for i, ln in enumerate(lines) if ln.startswith("verdict: "))
    return lines[start:start + len(VERDICT)]


def test_from_and_live_say_the_same_things_in_the_same_words(capsys, session, tmp_path):
    d, _ = session
    argv = ["recalibrate", "--from", str(d / "s.csv"), "--replaced", "3", "--gains",
            "S3=3.731", "--state-dir", str(tmp_path)]
    code, out, err = run_daqctl(capsys, *argv)
    assert code == 0, err
    said = verdict_of(out)
    assert [ln.startswith(v) for ln, v in zip(said, VERDICT)] == [True] * len(VERDICT), said
    assert "old: the blueprint, no calibration yet" in out and "((" not in out
    assert "(S3 bench, v1; the others the model's)" in out
    code, js, err = run_daqctl(capsys, *argv, "--dry-run", "--json")
    record = json.loads(js)
    # the same record as a live job's end shows it: the same verdict, word for word
    # (dry run: v2 would start from v1, so the old values and their 1-sigma are v1's)
    v1 = json.loads(run_daqctl(capsys, "calib", "show", "1", "--json",
                               "--state-dir", str(tmp_path))[1])
    code, again, err = run_daqctl(capsys, *argv, "--dry-run")
    live = _summary({"job": "live-x", "state": "accepted", "message": "v2 written and active",
                     "session": "s", "elapsed_s": 120.0, "usable_poses": 2400,
                     "kept_poses": 1200, "version": record,
                     "started_from": {"version": 1, "parameters": v1["parameters"],
                                      "std": v1["std"]}})
    assert verdict_of(live) == verdict_of(again)
    fit = record["fit"]
    assert fit["recent_agreement"]["seconds"] == 10.0 and 0 < fit["coverage"] <= 1


def test_the_gains_say_where_each_came_from_as_calib_show_does(capsys, session, tmp_path):
    """A bench gain given in v1 and kept by v2: v2's verdict names the version that set
    it, in the words ``calib show`` uses (``bench, v1``), not only ``bench``."""
    d, _ = session
    state = ("--state-dir", str(tmp_path))
    code, _, err = run_daqctl(capsys, "recalibrate", "--from", d / "s.csv", "--replaced", "3",
                              "--gains", "S3=3.731", *state)
    assert code == 0, err
    code, out, err = run_daqctl(capsys, "recalibrate", "--from", d / "s.csv", *state)
    assert code == 0, err
    gains = next(ln for ln in verdict_of(out) if ln.startswith("gains S1..S4: "))
    code, show, err = run_daqctl(capsys, "calib", "show", "2", *state)
    assert code == 0, err
    said = {ln.split()[0]: ln.rsplit("(", 1)[1].rstrip(")") for ln in show.splitlines()
            if ln.startswith("  S") and ln.rstrip().endswith(")")}
    assert said["S3"] == "bench, v1" and said["S1"] == "model", said
    assert gains.endswith(f"(S3 {said['S3']}; the others the model's)"), gains


def test_the_sensor_agreement_is_an_rms_over_the_last_seconds_beside_the_noise(session,
                                                                              model):
    _, s = session
    right = model.with_values({"d03": 100.7, "S3": 3.731})
    last = s.counts[-200:]                                 # 10 s at 20 Hz
    a = recent_agreement(last, right)
    assert a is not None and a["samples"] == 200 and a["flagged"] == 0
    # a right model: the RMS is the noise's level (200 samples: within about 10 %)
    assert 0.8 < a["rms_mm"] / a["noise_mm"] < 1.2
    assert a["noise_mm"] == pytest.approx(float(np.sqrt(np.mean(right.noise_mm ** 2))))
    wrong = recent_agreement(last, model.with_values({"S3": 3.731}))   # d03 3.7 mm off
    assert wrong is not None and wrong["rms_mm"] > 5 * wrong["noise_mm"]
    assert wrong["samples"] == 200 and wrong["flagged"] > 100     # in the RMS all the same
    assert recent_agreement(np.zeros((5, 4), dtype=int), right) is None   # all clipped


def test_coverage_of_a_file_is_what_the_live_guide_says(session, model):
    _, s = session
    counts = s.counts[:600]
    guide = PoseGuide(model, "offsets")
    guide.add(counts)
    assert workspace_coverage(model, counts) == pytest.approx(guide.state().coverage)
    assert workspace_coverage(model, s.counts) > workspace_coverage(model, counts[:100])
