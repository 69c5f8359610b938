"""calib.recalibrate: the one decision both daqctl and the daemon's worker call.

Arrays in, a Decision out: accepted with notes, or a refusal naming the gate, its
numbers and the LVDT or gain at fault.
"""

from __future__ import annotations

import numpy as np
import pytest

import calib
from calib import decision, gates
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
    # d03 moved and the others did not: LVDT 3 was replaced, its gain is fitted too
    assert d.identified == OFFSETS + ("S3",)
    assert "LVDT 3 taken as replaced" in d.notes[0] and d.notes[0] in d.warnings
    truth = {"d01": 97.0, "d02": 97.0, "d03": 100.7, "d04": 97.0, "S3": 3.75}
    for n, v in truth.items():                     # an honest 1-sigma (bench_sigma.py)
        assert abs(d.parameters[n] - v) < 3 * d.std[n]
        assert d.std[n] <= gates.SigmaLimits().limit(n, v)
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
    tight = gates.SigmaLimits(offsets_mm=0.001)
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
    s = simulate(model, 90.0, seed=42, truth={"d03": 99.4, "S3": 3.74})
    d = calib.recalibrate(s.counts, model, "d03", replaced=3)
    assert d.accepted, d.refusal
    assert d.identified == OFFSETS + ("S3",)
    assert abs(d.parameters["S3"] - 3.74) < 3 * d.std["S3"]
    given = calib.recalibrate(s.counts, model, "d03", replaced=3, gains={"S3": 3.74})
    assert given.accepted and given.identified == OFFSETS
    assert given.notes[0] == "bench gains given with --gains: S3 = 3.74 mm/V"


def test_an_estimator_without_tests_makes_the_gates_say_so(model, good):
    d = calib.recalibrate(good.counts[::4], model, "offsets", method="paper",
                          gains={"S3": 3.75})
    assert d.accepted, d.refusal
    assert d.result.diagnostics.chi2 is None
    assert any("provides no chi-square or per-sensor tests" in n for n in d.notes)


def test_the_cli_imports_no_numerics_to_offer_calibs_names():
    """daqctl's start-up (every command) must not load numpy for --method/--loss/--force."""
    import subprocess
    import sys
    code = ("import sys; import daq.cli.commands.calibration as c; "
            "print(sorted(m for m in ('numpy', 'scipy', 'calib.ml') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout
    assert out.strip() == "[]"
    assert gates.FORCEABLE == tuple(g for g in gates.GATES if g not in ("data", "fit"))


def _wild(model, counts, fraction=0.01, channel=2, seed=0):
    c = counts.copy()
    rng = np.random.default_rng(seed)
    k = rng.choice(len(c), int(len(c) * fraction), replace=False)
    c[k, channel] = rng.integers(1, model.counts_max, len(k))
    return c, k


#: The issue's bad sessions: (name, truth, seconds, workspace limit in degrees, gains given)
BAD = [
    ("two seconds", {"d03": 100.7}, 2.0, None, None),
    ("six seconds", {"d02": 95.0}, 6.0, None, None),
    ("very little motion", {"d03": 100.7}, 60.0, 4.0, None),
    ("new gain 0.5 % off, not given", {"d03": 98.1, "S3": 3.75 * 1.005}, 60.0, None,
     {"S3": 3.75}),
    ("gain typo", {"d03": 100.7, "S3": 3.731}, 60.0, None, {"S3": 37.31}),
]


@pytest.mark.parametrize("name, truth, seconds, limit, gains", BAD, ids=[b[0] for b in BAD])
def test_bad_sessions_are_refused_naming_the_gate_and_the_lvdt_or_gain(model, name, truth,
                                                                       seconds, limit, gains):
    import dataclasses

    from calib.simulate import SimulatedShoulder
    true = model.with_values(truth)
    if limit is not None:
        true = dataclasses.replace(true, tilt_max_deg=limit, swivel_max_deg=limit)
    counts = SimulatedShoulder(true, seed=43).take(int(seconds * model.rate_hz)).counts
    d = calib.recalibrate(counts, model, "offsets", gains=gains)
    assert not d.accepted, (name, d.parameters, d.std)
    r = d.refusal
    assert r.gate in gates.GATES and r.message
    assert r.lvdt is not None or r.gain is not None, r


def test_wild_samples_are_excluded_and_cannot_move_an_offset_by_its_sigma(model, good):
    clean = calib.recalibrate(good.counts, model, "offsets", gains={"S3": 3.75})
    counts, wild = _wild(model, good.counts)
    d = calib.recalibrate(counts, model, "offsets", gains={"S3": 3.75})
    assert d.accepted
    excluded = set(d.fit["excluded_indices"])
    assert excluded <= set(wild.tolist()) and len(excluded) > 0.8 * len(wild)
    for n in OFFSETS:
        assert abs(d.parameters[n] - clean.parameters[n]) < d.std[n]
    linear = calib.recalibrate(counts, model, "offsets", gains={"S3": 3.75}, loss="linear")
    assert "excluded_indices" not in linear.fit
    assert linear.result.poses_used == len(counts)          # every sample kept


def test_a_new_lvdt_whose_gain_was_not_given_is_fitted_or_refused_never_wrong(model):
    truth = {"d03": 98.1, "S3": 3.75 * 1.005}
    s = simulate(model, 60.0, seed=44, truth=truth)
    d = calib.recalibrate(s.counts, model, "offsets")
    if d.accepted:
        assert "S3" in d.identified
        for n in d.identified:
            assert abs(d.parameters[n] - model.with_values(truth).values[n]) < 4 * d.std[n]
    else:
        assert d.refusal.lvdt == 3 and d.refusal.gain == "S3"


def test_the_post_fit_gates_are_a_table_of_functions_named_after_them_in_gates_order():
    """``calib.gates.GATES`` documents the order; each gate after the fit is one function."""
    table = decision._POST_FIT_GATES
    assert list(table) == [g for g in gates.GATES if g not in ("data", "gain", "fit")]
    assert [f.__name__ for f in table.values()] == [f"_{g}_gate" for g in table]
