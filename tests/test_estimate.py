"""The entry point calib.estimate.fit: dispatch, poses, argument checks, and the issue's
"Done when" case (Table-1 truth, 450 spread samples, paper, poses all, honest std)."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest

from calib import estimate
from calib.model import ShoulderModel, default_model, parse_param_list
from calib.simulate import TABLE1_TRUTH, simulate

OG = parse_param_list("offsets,geometry")
TRUTH = np.array([TABLE1_TRUTH[n] for n in OG])


def spread_session(seed: int) -> np.ndarray:
    """450 samples spread over the workspace: every 20th of 7.5 minutes at 20 Hz."""
    s = simulate(default_model(), 450.0, truth=TABLE1_TRUTH, seed=seed)
    return s.counts[::20]


@pytest.fixture(scope="module")
def counts() -> np.ndarray:
    return spread_session(1000)


def test_done_when_recovers_table1_from_the_blueprint(counts, model):
    assert len(counts) == 450
    r = estimate.fit(counts, model, "offsets,geometry", method="paper", poses="all")
    assert r.success, r.message
    assert r.names == OG and r.samples == 450 and r.method == "paper"
    assert r.diagnostics.poses.description.startswith("all 450")
    z = (r.x - TRUTH) / r.std
    assert np.all(np.abs(z) < 3.0), dict(zip(OG, z))
    assert np.all(r.std < 0.3)                          # spread samples: well posed
    assert r.poses_used > 0.8 * 450


@pytest.mark.slow
def test_done_when_reported_std_is_honest_over_repetitions(model):
    est, std = [], []
    for seed in range(40):
        r = estimate.fit(spread_session(2000 + seed), model, "offsets,geometry",
                         method="paper", poses="all")
        assert r.success, r.message
        est.append(r.x)
        std.append(r.std)
    est, std = np.array(est), np.array(std)
    ratio = est.std(axis=0, ddof=1) / std.mean(axis=0)
    assert np.all((ratio > 0.7) & (ratio < 1.4)), dict(zip(OG, ratio))
    # Every data set lands within about 3 reported sigma (allowing for 280 draws).
    z = np.abs(est - TRUTH) / std
    assert np.mean(z < 3.0) > 0.98 and z.max() < 4.0


def test_paper_default_is_the_papers_50_selected_poses(counts, model):
    r = estimate.fit(counts, model, OG, method="paper")
    poses = r.diagnostics.poses.description
    assert "50 of 450" in poses and "method default" in poses
    idx = r.diagnostics.poses.indices
    assert len(idx) == 50 and len(set(idx)) == 50 and max(idx) < 450
    sel = r.diagnostics.poses.selection
    assert sel["candidates"] == 450 and sel["sigma_min"] > 0
    assert r.poses_used <= 50 and r.samples == 450
    assert r.success
    json.dumps(r.fit_dict())                             # the spec's fit object is JSON
    # Fewer samples than the paper's 50: all of them.
    few = estimate.fit(counts[:40], model, OG, method="paper")
    assert few.diagnostics.poses.description.startswith("all 40")


def test_poses_int_selects_that_many_and_records_them(counts, model):
    r = estimate.fit(counts, model, "offsets", method="paper", poses=30)
    idx = np.array(r.diagnostics.poses.indices)
    assert len(idx) == 30
    assert "method default" not in r.diagnostics.poses.description
    # The fit used exactly those samples.
    again = estimate.fit(counts[idx], model, "offsets", method="paper", poses="all")
    np.testing.assert_allclose(r.x, again.x)
    # Excluded poses are reported by their index in the samples given.
    assert set(r.diagnostics.excluded_indices) <= set(idx.tolist())


def test_ml_method_is_dispatched(counts, model):
    r = estimate.fit(counts[:200], model, "offsets", method="ml")
    assert r.method == "ml" and r.diagnostics.poses.description.startswith("all 200")
    assert r.success
    sel = estimate.fit(counts[:200], model, "offsets", method="ml", poses=40)
    assert sel.poses_used == 40 and len(sel.diagnostics.poses.indices) == 40
    assert estimate.pose_jacobian(counts[:10], model, "offsets", method="ml").shape == (10, 1, 4)
    assert estimate.pose_jacobian(counts[:10], model, "offsets",
                                  method="paper").shape == (10, 4, 4)


def test_a_missing_ml_module_is_a_clear_error(counts, model, monkeypatch):
    import calib
    monkeypatch.setitem(sys.modules, "calib.ml", None)    # import now fails
    monkeypatch.delattr(calib, "ml", raising=False)
    with pytest.raises(ValueError, match="method 'ml' is not available"):
        estimate.fit(counts, model, "offsets", method="ml")
    assert estimate.fit(counts, model, "offsets", method="paper").success


def test_identifiability_for_both_methods(counts, model):
    for method in ("paper", "ml"):
        rep = estimate.identifiability(counts, model, "offsets,geometry,k", method=method)
        assert rep.names[-3:] == ("k1", "k2", "k3")
        assert rep.indices.condition > 100
        doc = json.loads(json.dumps(rep.to_dict()))
        assert set(doc["std"]) == set(rep.names)
    small = estimate.identifiability(counts, model, "offsets", method="paper", poses=20)
    assert small.poses <= 20


@pytest.mark.parametrize("kwargs, match", [
    (dict(method="lsq"), "method must be one of"),
    (dict(loss="cauchy"), "loss must be one of"),
    (dict(method="paper", loss="soft_l1"), "loss='soft_l1' needs method='ml'"),
    (dict(method="paper", poses=0), "poses=0 is fewer than the 4 parameters"),
    (dict(method="paper", poses=451), "poses=451 is more than the 450 samples"),
    (dict(method="paper", poses="some"), "poses must be None, 'all' or a number"),
    (dict(method="paper", poses=True), "poses must be None, 'all' or a number"),
    (dict(method="paper", tolerance=1e-3), "unknown option 'tolerance' for method 'paper'"),
])
def test_bad_arguments_name_the_argument(counts, model, kwargs, match):
    with pytest.raises(ValueError, match=match):
        estimate.fit(counts, model, "offsets", **kwargs)


def test_bad_counts_and_names(counts, model: ShoulderModel):
    with pytest.raises(ValueError, match=r"counts: expected shape \(N, 4\)"):
        estimate.fit(counts[:, :3], model, "offsets", method="paper")
    bad = counts.astype(float)
    bad[7, 2] = 12.5
    with pytest.raises(ValueError, match="sample 7, LVDT 3: 12.5 is not an integer"):
        estimate.fit(bad, model, "offsets", method="paper")
    bad = counts.copy()
    bad[3, 0] = 5000
    with pytest.raises(ValueError, match="sample 3, LVDT 1: 5000 outside 0..4095"):
        estimate.fit(bad, model, "offsets", method="paper")
    with pytest.raises(ValueError, match="unknown parameter 'A9x'"):
        estimate.fit(counts, model, "offsets,A9x", method="paper")
    with pytest.raises(ValueError, match="model must be a ShoulderModel"):
        estimate.fit(counts, {"d01": 1.0}, "offsets", method="paper")
    with pytest.raises(ValueError, match="no samples"):
        estimate.fit(counts[:0], model, "offsets", method="paper")
