"""Maximum-likelihood calibration (calib.ml, on calib.reduced's terms): derivatives,
recovery, covariance, robustness, the chi-square and per-sensor tests, convergence, and the
joint cross-check."""

from __future__ import annotations

import json

import numpy as np
import pytest

from calib import kinematics, ml, reduced
from calib.ml_joint import fit_ml_joint, left_jacobian
from calib.model import PARAMETER_NAMES, parse_param_list
from calib.sensors import counts_to_volts
from calib.simulate import TABLE1_TRUTH, simulate

OG = parse_param_list("offsets,geometry")


def spread(session, n):
    """``n`` samples evenly spaced over a long session (poses spread over the workspace)."""
    idx = np.linspace(0, len(session.counts) - 1, n).round().astype(int)
    return session.counts[idx], session.R_true[idx]


@pytest.fixture(scope="module")
def session(model):
    return simulate(model, 600.0, truth=TABLE1_TRUTH, seed=11)


@pytest.fixture(scope="module")
def truth(table1_model):
    return table1_model


# -- derivatives ---------------------------------------------------------------------------

def test_leg_residual_jacobians_match_finite_differences(model, session):
    # Untied model so every one of the 23 parameters moves on its own.
    import dataclasses
    m = dataclasses.replace(model.with_values({"A3z": 1.5, "A4y": -2.0}), tied=False)
    volts = counts_to_volts(session.counts[::500], m)
    R = session.R_true[::500]
    full = m.full_vector()
    r, jw, jp = reduced.leg_residuals(m, full, volts, R)
    h = 1e-6
    for j, name in enumerate(PARAMETER_NAMES):
        dp = np.zeros(23)
        dp[j] = h
        fd = (reduced.leg_residuals(m, full + dp, volts, R, derivatives=False)[0]
              - reduced.leg_residuals(m, full - dp, volts, R, derivatives=False)[0]) / (2 * h)
        np.testing.assert_allclose(jp[:, :, j], fd, rtol=1e-5, atol=1e-5, err_msg=name)
    for a in range(3):
        w = np.zeros((len(R), 3))
        w[:, a] = h
        Rp = np.einsum("nij,njk->nik", kinematics.exp_rotvec(w), R)
        Rm = np.einsum("nij,njk->nik", kinematics.exp_rotvec(-w), R)
        fd = (reduced.leg_residuals(m, full, volts, Rp, derivatives=False)[0]
              - reduced.leg_residuals(m, full, volts, Rm, derivatives=False)[0]) / (2 * h)
        np.testing.assert_allclose(jw[:, :, a], fd, rtol=1e-5, atol=1e-4)


@pytest.mark.parametrize("names", [OG + ("S2", "k1", "k3"),
                                   ("d01", "d02", "d03", "d04", "S3")],   # eq. 3's alone
                         ids=["geometry", "sensors"])
def test_reduced_jacobian_is_the_exact_derivative_of_the_projected_residual(model, session,
                                                                          names):
    param = model.parameterization(names)
    volts = counts_to_volts(session.counts[::200], model)
    t = reduced.reduced_terms(model, param, param.x0, volts)
    # The inner optimum: residuals orthogonal to the orientation directions.
    assert np.max(np.abs(np.abs(t.e) - np.linalg.norm(t.r, axis=1))) < 1e-9
    h = 1e-6
    for j, name in enumerate(names):
        out = []
        for s in (+1, -1):
            x = param.x0.copy()
            x[j] += s * h
            ts = reduced.reduced_terms(model, param, x, volts, t.R)
            out.append(ts.e * np.sign(np.einsum("nk,nk->n", ts.nvec, t.nvec)))
        fd = (out[0] - out[1]) / (2 * h)
        np.testing.assert_allclose(t.jac[:, j], fd, rtol=1e-5, atol=1e-6, err_msg=name)
    # Offsets and gains only: from the residuals, the same as through the kinematics.
    import dataclasses
    general = reduced.reduced_jacobian(model, param, param.x0, volts,
                                  dataclasses.replace(t, jac=None, jac_w=None))
    np.testing.assert_allclose(general.jac, t.jac, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(general.dw_dx, t.dw_dx, rtol=1e-7, atol=1e-9)


def test_left_jacobian_of_so3():
    rng = np.random.default_rng(0)
    w = rng.normal(size=(5, 3))
    dw = 1e-7 * rng.normal(size=(5, 3))
    lhs = kinematics.exp_rotvec(w + dw)
    rhs = np.einsum("nij,njk->nik",
                    kinematics.exp_rotvec(np.einsum("nij,nj->ni", left_jacobian(w), dw)),
                    kinematics.exp_rotvec(w))
    assert np.max(np.abs(lhs - rhs)) < 1e-12


# -- estimation ----------------------------------------------------------------------------

def test_recovers_table1_truth_from_the_blueprint(model, truth, session):
    counts, R = spread(session, 450)
    res = ml.fit_ml(counts, model, OG)
    assert res.success and res.method == "ml"
    assert res.jac.shape == (450, 7) and res.poses_used == 450
    crb = np.sqrt(np.diag(ml.cramer_rao(truth, R, OG)))
    np.testing.assert_allclose(res.std, crb, rtol=0.1)       # reported sigma ~ the bound
    z = (res.x - truth.vector(OG)) / res.std
    assert np.all(np.abs(z) < 4.5), dict(zip(OG, z))
    assert res.diagnostics.chi2.consistent
    assert 0.12 < res.residual_rms_mm < 0.18                  # about noise_mm = 0.15
    assert res.model.values["A3x"] == pytest.approx(-res.model.values["A2x"])
    fit = json.loads(json.dumps(res.fit_dict()))              # JSON-safe diagnostics
    assert fit["method"] == "ml" and len(fit["correlation"]) == 7


def test_covariance_matches_the_monte_carlo_spread(model, truth):
    base = simulate(model, 300.0, truth=TABLE1_TRUTH, seed=3)
    idx = np.linspace(0, len(base.counts) - 1, 300).round().astype(int)
    R = base.R_true[idx]
    d = kinematics.inverse_kinematics(truth.geometry(), R)
    v_true = (d - truth.offsets) / truth.gains
    rng = np.random.default_rng(7)
    errs, vars_ = [], []
    for _ in range(40):
        v = v_true + rng.normal(0.0, model.noise_V_rms, v_true.shape)
        counts = np.clip(np.rint((v + 10.0) / model.lsb_V), 0, 4095).astype(int)
        res = ml.fit_ml(counts, model, OG, starts=1)
        assert res.success
        errs.append(res.x - truth.vector(OG))
        vars_.append(res.std ** 2)
    errs = np.array(errs)
    ratio = errs.var(axis=0, ddof=0) / np.mean(vars_, axis=0)  # MC spread / reported
    assert 0.7 < ratio.mean() < 1.35, ratio
    assert np.all((ratio > 0.35) & (ratio < 2.2)), ratio
    bound = np.diag(ml.cramer_rao(truth, R, OG))
    np.testing.assert_allclose(np.mean(vars_, axis=0), bound, rtol=0.1)


@pytest.mark.parametrize("loss", ["soft_l1", "huber"])
def test_robust_loss_survives_one_percent_outliers(model, truth, session, loss):
    counts, R = spread(session, 1000)
    counts = counts.copy()
    rng = np.random.default_rng(4)
    bad = rng.choice(len(counts), 10, replace=False)
    counts[bad, rng.integers(0, 4, 10)] = rng.integers(0, 4096, 10)
    crb = np.sqrt(np.diag(ml.cramer_rao(truth, R, OG)))
    robust = ml.fit_ml(counts, model, OG, loss=loss)
    assert robust.success
    err = np.abs(robust.x - truth.vector(OG))
    assert np.all(err < 3 * crb), dict(zip(OG, err / crb))
    flagged = set(robust.diagnostics.flagged.samples)
    assert len(flagged & set(bad.tolist())) >= 8 and len(flagged - set(bad.tolist())) <= 1
    assert robust.poses_used == 1000 - len(flagged)
    assert set(robust.diagnostics.excluded_indices) == flagged
    assert robust.diagnostics.chi2.consistent          # the rest is clean
    plain = ml.fit_ml(counts, model, OG, loss="linear", starts=1)
    assert np.max(np.abs(plain.x - truth.vector(OG)) / crb) > 5  # why the loss matters


def test_chi_square_flags_a_wrong_gain_and_names_the_sensor(model):
    S2 = model.values["S2"] * 1.02
    ses = simulate(model, 300.0, truth={**TABLE1_TRUTH, "S2": S2}, seed=5)
    counts = ses.counts                        # five minutes, 6000 samples
    res = ml.fit_ml(counts, model, OG)
    chi2 = res.diagnostics.chi2
    assert not chi2.consistent and chi2.p_value < 1e-6
    assert res.diagnostics.unmodelled_effect
    gains = [t for t in res.diagnostics.sensor_tests if t.effect == "gain"]
    top = max(gains, key=lambda t: abs(t.z))
    assert top.lvdt == 2 and top.significant
    assert top.estimate == pytest.approx(0.02, abs=0.006)
    cause = res.diagnostics.likely_cause
    assert (cause.effect, cause.lvdt) == ("gain", 2)
    # The same data with the right gain: no alarm.
    ok = ml.fit_ml(counts, model.with_values({"S2": S2}), OG)
    assert ok.diagnostics.chi2.consistent and not ok.diagnostics.flagged_sensors


def test_drift_test_names_a_slipping_sensor(model, truth):
    ses = simulate(model, 300.0, truth=TABLE1_TRUTH, seed=8)
    counts, _ = spread(ses, 1500)
    # LVDT 3 slips 1.5 mm over the session: its reading creeps down.
    slip_mm = np.linspace(0.0, 1.5, len(counts))
    counts = counts.copy()
    counts[:, 2] = np.rint(counts[:, 2] - slip_mm / truth.gains[2] / model.lsb_V).astype(int)
    res = ml.fit_ml(counts, model, OG)
    drift = [t for t in res.diagnostics.sensor_tests if t.effect == "drift"]
    top = max(drift, key=lambda t: abs(t.z))
    assert top.lvdt == 3 and top.significant
    # Its offset (length at 0 V) grew by 1.5 mm: the same length now reads lower.
    assert top.estimate == pytest.approx(1.5, abs=0.3)
    assert 3 in res.diagnostics.flagged_sensors
    assert res.diagnostics.likely_cause.effect == "drift"
    assert res.diagnostics.likely_cause.lvdt == 3


def test_joint_and_reduced_formulations_agree(model, session):
    counts, _ = spread(session, 150)
    a = ml.fit_ml(counts, model, OG)
    b = fit_ml_joint(counts, model, OG)
    assert a.success and b.success
    np.testing.assert_allclose(a.x, b.x, atol=1e-6 * a.std.min())
    np.testing.assert_allclose(a.cov, b.cov, rtol=1e-6, atol=1e-8 * a.cov.max())
    assert a.diagnostics.chi2.statistic == pytest.approx(
        b.diagnostics.details.chi2_statistic, rel=1e-9)
    assert (a.sigma_min, a.condition) == pytest.approx((b.sigma_min, b.condition), rel=1e-5)


def test_converges_from_20_mm_offset_errors(model, truth, session):
    counts, R = spread(session, 450)
    crb = np.sqrt(np.diag(ml.cramer_rao(truth, R, OG)))
    rng = np.random.default_rng(12)
    corners = np.array([[20, -20, 20, -20], [-20, -20, 20, 20], [20, 20, 20, 20]], float)
    for dx in np.vstack([corners, rng.uniform(-20, 20, (1, 4))]):
        start = model.with_values({n: truth.values[n] + d
                                   for n, d in zip(("d01", "d02", "d03", "d04"), dx)})
        res = ml.fit_ml(counts, start, OG)
        assert res.success, dx
        assert np.all(np.abs(res.x - truth.vector(OG)) < 5 * crb), dx


def test_gains_fitted_from_two_percent_errors(model, truth, session):
    names = parse_param_list("offsets,gains")
    counts, R = spread(session, 2000)
    crb = np.sqrt(np.diag(ml.cramer_rao(truth, R, names)))
    start = model.with_values({"d01": 110.0, "d03": 80.0, "S1": 3.75 * 1.02,
                               "S4": 3.75 * 0.98, "A1x": 69.0, "A2x": -28.9, "A2y": 62.2})
    res = ml.fit_ml(counts, start, names)
    assert res.success
    assert np.all(np.abs(res.x - truth.vector(names)) < 5 * crb)
    assert res.diagnostics.identifiability.condition < 100


def test_inverse_point_geometry_is_an_exact_twin_when_gains_are_fitted(model, truth, session):
    """A base joint and its inverse in the plate sphere give proportional leg lengths."""
    names = parse_param_list("offsets,geometry,gains")
    counts, _ = spread(session, 300)
    volts = counts_to_volts(counts, model)
    k = truth.values["k1"]
    lam = k / np.hypot(truth.values["A2x"], truth.values["A2y"])  # |A'| / k with |A'||A| = k^2
    twin = truth.with_values({
        "A2x": truth.values["A2x"] * lam ** 2, "A2y": truth.values["A2y"] * lam ** 2,
        "S2": truth.values["S2"] * lam, "S3": truth.values["S3"] * lam,
        "d02": truth.values["d02"] * lam, "d03": truth.values["d03"] * lam})
    assert truth.values["k1"] == pytest.approx(truth.values["k2"], rel=1e-4)
    costs = []
    for m in (truth, twin):
        p = m.parameterization(names)
        costs.append(float(np.sum(reduced.reduced_terms(m, p, p.x0, volts).e ** 2)))
    assert costs[1] == pytest.approx(costs[0], rel=2e-3)
    # The fit from the blueprint takes the physical one, and names both twins.
    res = ml.fit_ml(counts, model, names)
    assert abs(res.model.values["A2y"] - truth.values["A2y"]) < 5.0
    twins = {t.joint: t for t in res.diagnostics.identifiability.gain_twins}
    assert set(twins) == {"A1", "A2"} and all(t.indistinguishable for t in twins.values())
    fit = res.model.values
    lam_fit = fit["k1"] / np.hypot(fit["A2x"], fit["A2y"])
    assert twins["A2"].twin["A2y"] == pytest.approx(fit["A2y"] * lam_fit ** 2)
    assert twins["A2"].twin["S3"] == pytest.approx(fit["S3"] * lam_fit, rel=1e-3)
    assert ml.fit_ml(counts, model, "offsets,gains").diagnostics.\
        identifiability.gain_twins == ()           # geometry known: no twin
    # Some start perturbations land on the twin: the result says so and keeps the other.
    for seed in range(8):
        res = ml.fit_ml(counts, model, names, seed=seed)
        assert abs(res.model.values["A2y"] - truth.values["A2y"]) < 5.0
        if res.diagnostics.starts.disagree:
            break
    else:
        pytest.fail("no start reached the twin in 8 seeds")
    assert "starts reached different optima" in res.message and res.success
    other = [s for s in res.diagnostics.starts.outcomes if s.ambiguous]
    assert other and all(abs(s.x["A2y"]) > 90 or s.x["A1x"] > 90 for s in other)


# -- the bound and pose rows ---------------------------------------------------------------

def test_pose_jacobian_rows_rebuild_the_information(model, truth, session):
    counts, R = spread(session, 400)
    rows = ml.pose_jacobian(counts, truth, OG)
    assert rows.shape == (400, 1, 7)
    info = np.einsum("kij,kil->jl", rows, rows)
    crb = ml.cramer_rao(truth, R, OG)
    np.testing.assert_allclose(np.sqrt(np.diag(np.linalg.inv(info))),
                               np.sqrt(np.diag(crb)), rtol=0.05)
    assert np.all(np.linalg.eigvalsh(crb) > 0)


def test_more_parameters_never_lower_the_bound(truth, session):
    _, R = spread(session, 400)
    small = np.diag(ml.cramer_rao(truth, R, "offsets"))
    big = np.diag(ml.cramer_rao(truth, R, OG))[:4]
    assert np.all(big >= small * (1 - 1e-9))


# -- bad input -----------------------------------------------------------------------------

@pytest.mark.parametrize("counts, match", [
    (np.zeros((10, 3), int), r"counts: expected shape \(N, 4\)"),
    (np.full((10, 4), 2048.5), "integer"),
    (np.full((10, 4), 5000), "sample 0, LVDT 1: 5000 outside 0..4095"),
])
def test_bad_counts_are_named(model, counts, match):
    with pytest.raises(ValueError, match=match):
        ml.fit_ml(counts, model, OG)


def test_bad_options_are_named(model, session):
    with pytest.raises(ValueError, match="loss: expected one of linear, soft_l1, huber"):
        ml.fit_ml(session.counts[:50], model, OG, loss="cauchy")
    with pytest.raises(ValueError, match="unknown parameter"):
        ml.fit_ml(session.counts[:50], model, ("d01", "q7"))
    with pytest.raises(ValueError, match="R_true"):
        ml.cramer_rao(model, np.eye(3), OG)


def test_too_few_poses_is_a_result_not_an_exception(model, session):
    res = ml.fit_ml(session.counts[:7], model, OG)
    assert res.status == -3 and not res.success
    assert "7 poses, 7 parameters" in res.message


def test_geometry_test_flags_a_wrong_blueprint_and_sizes_it(model):
    ses = simulate(model, 300.0, truth=TABLE1_TRUTH, seed=5)
    wrong = ml.fit_ml(ses.counts, model, "offsets")          # blueprint A: 0.1-0.3 mm off
    g = wrong.diagnostics.geometry_test
    assert g.significant and g.dof == 3 and wrong.diagnostics.unmodelled_effect
    assert wrong.diagnostics.likely_cause.effect == "geometry"  # not a gain
    for name in ("A1x", "A2x", "A2y"):
        assert g.estimate_mm[name] == pytest.approx(
            TABLE1_TRUTH[name] - model.values[name], abs=0.06)
    right = ml.fit_ml(ses.counts, model.with_values(
        {n: TABLE1_TRUTH[n] for n in ("A1x", "A2x", "A2y")}), "offsets")
    assert not right.diagnostics.geometry_test.significant
    assert right.diagnostics.likely_cause is None
    assert ml.fit_ml(ses.counts[::10], model, OG).diagnostics.geometry_test is None
