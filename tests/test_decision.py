"""calib.recalibrate: the one decision both daqctl and the daemon's worker call.

Arrays in, a Decision out: accepted with notes, or a refusal naming the gate, its
numbers and the LVDT or gain at fault.
"""

from __future__ import annotations

import numpy as np
import pytest

import calib
from calib import decision
from calib.simulate import simulate

OFFSETS = ("d01", "d02", "d03", "d04")


@pytest.fixture(scope="module")
def good(model):
    """A good minute of motion after LVDT 3 was replaced (offset 100.7 mm)."""
    return simulate(model, 60.0, seed=41, truth={"d03": 100.7})


def test_a_good_session_is_accepted_with_rows_of_the_counts_given(model, good):
    counts = good.counts.copy()
    counts[7, 1] = model.counts_max                # one clipped sample, left out by the gates
    d = calib.recalibrate(counts, model, "offsets")
    assert d.accepted and d.refusal is None and d.forced == ()
    assert d.identified == OFFSETS
    truth = {"d01": 97.0, "d02": 97.0, "d03": 100.7, "d04": 97.0}
    for n, v in truth.items():
        assert abs(d.parameters[n] - v) < 4 * d.std[n] and d.std[n] < 0.25
    assert d.fit["data"] == {"samples_in_file": len(counts), "samples_usable": len(counts) - 1,
                             "distinct_poses": d.quality.poses}
    assert d.fit["loss"] == "soft_l1" and d.fit["status"] == "converged"
    assert not d.quality.usable[7] and d.quality.usable.sum() == len(counts) - 1


def test_a_gain_typo_is_refused_naming_the_gain_before_any_fit(model, good):
    d = calib.recalibrate(good.counts, model, "offsets", gains={"S3": 37.31})
    assert not d.accepted and d.result is None
    r = d.refusal
    assert (r.gate, r.gain, r.lvdt) == ("gain", "S3", 3)
    assert "S3 = 37.31 mm/V is 895 % above the model's 3.75" in r.message
    assert r.values["change"] == pytest.approx(37.31 / 3.75 - 1)


def test_force_overrides_a_gate_and_is_recorded(model, good):
    tight = decision.SigmaLimits(offsets_mm=0.001)
    d = calib.recalibrate(good.counts, model, "offsets", max_sigma=tight)
    assert d.refusal.gate == "sigma" and d.refusal.lvdt in (1, 2, 3, 4)
    assert "(limit 0.001 mm)" in d.refusal.message
    forced = calib.recalibrate(good.counts, model, "offsets", max_sigma=tight, force=["sigma"])
    assert forced.accepted and forced.forced == ("sigma",)
    assert forced.fit["forced_gates"] == ["sigma"]
    assert any("forced past the gate(s) sigma" in n for n in forced.notes)


@pytest.mark.parametrize("gate", ["data", "fit", "nonsense"])
def test_bad_data_and_failed_fits_cannot_be_forced(model, good, gate):
    with pytest.raises(ValueError, match="cannot be forced"):
        calib.recalibrate(good.counts, model, "offsets", force=[gate])


def test_a_dead_channel_is_a_data_refusal_naming_the_lvdt(model, good):
    counts = good.counts.copy()
    counts[:, 3] = 2000
    d = calib.recalibrate(counts, model, "offsets")
    assert (d.refusal.gate, d.refusal.lvdt) == ("data", 4)
    assert "LVDT 4 is dead" in d.refusal.message and d.result is None


def test_replaced_fits_all_offsets_and_the_gain_when_not_given(model):
    s = simulate(model, 60.0, seed=42, truth={"d03": 99.4, "S3": 3.74})
    d = calib.recalibrate(s.counts, model, "d03", replaced=3)
    assert d.accepted, d.refusal
    assert d.identified == OFFSETS + ("S3",)
    assert abs(d.parameters["S3"] - 3.74) < 4 * d.std["S3"]
    given = calib.recalibrate(s.counts, model, "d03", replaced=3, gains={"S3": 3.74})
    assert given.accepted and given.identified == OFFSETS
    assert given.notes[0] == "bench gains given with --gains: S3 = 3.74 mm/V"


def test_an_estimator_without_tests_makes_the_gates_say_so(model, good):
    d = calib.recalibrate(good.counts[::4], model, "offsets", method="paper")
    assert d.accepted, d.refusal
    assert d.result.diagnostics.chi2 is None
    assert any("provides no chi-square or per-sensor tests" in n for n in d.notes)


def test_the_cli_offers_calibs_own_names():
    from calib import estimate, ml
    from daq.commands import calibration as cli
    assert cli.METHODS == estimate.METHODS
    assert cli.LOSSES == estimate.LOSSES == ml.LOSSES
    assert cli.GATES == decision.FORCEABLE
    limits = decision.SigmaLimits()
    assert cli.MAX_SIGMA == (limits.offsets_mm, limits.geometry_mm,
                             100 * limits.gains_relative)
    assert cli.MAX_CONDITION == decision.MAX_CONDITION
    assert np.isfinite(limits.limit("S1", 3.75))
