"""The paper's estimator: eq. 4 residuals, analytic eq. 6 Jacobian, Gauss-Newton, covariance."""

from __future__ import annotations

import numpy as np
import pytest

from calib import kinematics, paper
from calib.model import PARAMETER_NAMES, ShoulderModel, parse_param_list
from calib.sensors import counts_to_volts, volts_from_lengths, volts_to_counts
from calib.simulate import TABLE1_TRUTH, simulate

OG = parse_param_list("offsets,geometry")


@pytest.fixture(scope="module")
def session(table1_model: ShoulderModel):
    """300 samples spread over five minutes of hand motion (sampled at 1 Hz)."""
    return simulate(table1_model, 300, seed=11, rate_hz=1.0)


@pytest.fixture(scope="module")
def exact_volts(session, table1_model):
    """Noise-free, unquantised voltages of the true lengths."""
    return volts_from_lengths(session.lengths_mm, table1_model)


def test_residuals_vanish_at_the_truth_and_not_elsewhere(exact_volts, table1_model):
    full = table1_model.full_vector()
    ev = paper.evaluate(exact_volts, table1_model, full, min_margin=0.05)
    assert ev.usable.mean() > 0.9
    assert np.abs(ev.error_mm[ev.usable]).max() < 1e-8
    wrong = full.copy()
    wrong[PARAMETER_NAMES.index("d03")] += 1.0
    ev2 = paper.evaluate(exact_volts, table1_model, wrong, min_margin=0.05)
    # A 1 mm offset error shows up in every leg's prediction, not only leg 3.
    assert np.all(np.sqrt(np.mean(ev2.error_mm[ev2.usable] ** 2, axis=0)) > 0.05)


@pytest.mark.parametrize("name", PARAMETER_NAMES)
def test_analytic_jacobian_matches_finite_differences(name, session, table1_model):
    volts = counts_to_volts(session.counts[:80], table1_model)
    full = table1_model.full_vector()
    ev = paper.evaluate(volts, table1_model, full, min_margin=0.05)
    j = PARAMETER_NAMES.index(name)
    h = 1e-5 * max(1.0, abs(full[j]))
    plus, minus = full.copy(), full.copy()
    plus[j] += h
    minus[j] -= h
    fp = paper.evaluate(volts, table1_model, plus, jac=False, R_init=ev.R, min_margin=0.05)
    fm = paper.evaluate(volts, table1_model, minus, jac=False, R_init=ev.R, min_margin=0.05)
    u = ev.usable & fp.usable & fm.usable
    assert u.sum() > 60
    fd = (fp.f[u] - fm.f[u]) / (2 * h)
    analytic = ev.jac_full[u][:, :, j]
    assert np.abs(analytic).max() > 1.0            # the parameter does enter eq. 4
    np.testing.assert_allclose(analytic, fd, atol=1e-6 * np.abs(analytic).max(), rtol=1e-5)


def test_length_derivatives_are_the_offset_columns(session, table1_model):
    volts = counts_to_volts(session.counts[:50], table1_model)
    ev = paper.evaluate(volts, table1_model, table1_model.full_vector())
    np.testing.assert_array_equal(ev.dfdd, ev.jac_full[:, :, 0:4])
    # Gains enter through d = S V + d0 (eq. 3).
    np.testing.assert_allclose(ev.jac_full[:, :, 4:8], ev.dfdd * volts[:, None, :])


def test_pose_jacobian_goes_through_the_blueprint_ties(session, table1_model):
    """Moving A1x moves A4x = -A1x too: the fitted column is the chain of both."""
    counts = session.counts[:60]
    blocks = paper.pose_jacobian(counts, table1_model, OG)
    assert blocks.shape == (60, 4, 7)
    volts = counts_to_volts(counts, table1_model)
    full = table1_model.full_vector()
    ev = paper.evaluate(volts, table1_model, full, min_margin=paper.MIN_MARGIN)
    param = table1_model.parameterization(OG)
    h = 1e-5
    i = OG.index("A1x")
    xp, xm = param.x0.copy(), param.x0.copy()
    xp[i] += h
    xm[i] -= h
    fp = paper.evaluate(volts, table1_model, param.full(xp), jac=False, R_init=ev.R,
                        min_margin=paper.MIN_MARGIN)
    fm = paper.evaluate(volts, table1_model, param.full(xm), jac=False, R_init=ev.R,
                        min_margin=paper.MIN_MARGIN)
    u = ev.usable & fp.usable & fm.usable
    np.testing.assert_allclose(blocks[u][:, :, i], (fp.f[u] - fm.f[u]) / (2 * h),
                               rtol=1e-5, atol=1e-4)
    direct = ev.jac_full[u][:, :, PARAMETER_NAMES.index("A1x")]
    assert not np.allclose(blocks[u][:, :, i], direct)          # the tie contributes
    assert np.all(blocks[~ev.usable] == 0.0)


def test_inconsistent_and_near_singular_poses_are_excluded(session, table1_model):
    counts = session.counts[:40].copy()
    counts[5] = [4095, 4095, 0, 0]               # lengths no shoulder can have at once
    r = paper.fit_paper(counts, table1_model, "offsets")
    assert 5 in r.diagnostics.excluded_indices
    assert r.diagnostics.details.excluded_poses == len(r.diagnostics.excluded_indices)
    assert r.poses_used == 40 - r.diagnostics.details.excluded_poses
    volts = counts_to_volts(session.counts, table1_model)
    loose = paper.evaluate(volts, table1_model, table1_model.full_vector(),
                           min_margin=kinematics.SINGULAR_MARGIN)
    strict = paper.evaluate(volts, table1_model, table1_model.full_vector())
    assert strict.usable.sum() <= loose.usable.sum()
    assert np.all(strict.usable <= loose.usable)


def test_fit_recovers_the_truth_from_the_blueprint_with_little_noise(table1_model, model):
    s = simulate(table1_model, 200, seed=4, rate_hz=1.0, noise_V_rms=0.002)
    r = paper.fit_paper(s.counts, model, OG)
    assert r.success, r.message
    truth = np.array([TABLE1_TRUTH[n] for n in OG])
    start = model.vector(OG)
    assert np.abs(start - truth).max() > 0.5
    assert np.abs(r.x - truth).max() < 0.03
    assert np.all(np.abs(r.x - truth) < 4 * r.std)
    assert r.residual_rms_mm < 0.05
    assert r.jac.shape == (4 * r.poses_used, 7)


def test_unfitted_parameters_stay_at_the_model_values(session, model):
    r = paper.fit_paper(session.counts, model, ["d01", "d02"])
    assert r.names == ("d01", "d02")
    for name in PARAMETER_NAMES:
        if name not in r.names:
            assert r.parameters[name] == model.values[name]
    assert r.parameters["d01"] != model.values["d01"]


def test_sandwich_std_matches_monte_carlo(table1_model, model):
    """Same poses, fresh sensor noise: the spread of the estimates is the reported std."""
    s = simulate(table1_model, 150, seed=21, rate_hz=1.0)
    rng = np.random.default_rng(5)
    est, std = [], []
    for _ in range(30):
        volts = volts_from_lengths(s.lengths_mm, table1_model)
        volts = volts + rng.normal(0.0, table1_model.noise_V_rms, volts.shape)
        r = paper.fit_paper(volts_to_counts(volts, table1_model), model, "offsets")
        assert r.success
        est.append(r.x)
        std.append(r.std)
    ratio = np.std(est, axis=0, ddof=1) / np.mean(std, axis=0)
    assert np.all((ratio > 0.6) & (ratio < 1.5)), ratio
    # The plain Gauss-Newton formula treats the four residuals of a pose as
    # independent, which they are not: it is not what the fit reports.
    assert not np.allclose(r.diagnostics.details.std_gauss_newton, r.std, rtol=0.2)


def test_status_codes(session, model):
    assert paper.fit_paper(session.counts[:5], model, OG).status == -3
    r = paper.fit_paper(session.counts, model, OG, max_iter=1)
    assert r.status == 0 and not r.success and r.iterations == 1
    r = paper.fit_paper(session.counts, model, OG, max_condition=1.0)
    assert r.status == -2 and r.condition > 1.0
    broken = model.with_values({"k3": 500.0})          # k1, k2, k3 no triangle
    r = paper.fit_paper(session.counts, broken, OG)
    assert r.status == -1 and "triangle" in r.diagnostics.details.error
    assert "diverged" in r.message


def test_bad_arguments_name_the_argument(session, model):
    with pytest.raises(ValueError, match="counts"):
        paper.fit_paper(session.counts[:, :3], model, OG)
    with pytest.raises(ValueError, match="max_iter"):
        paper.fit_paper(session.counts, model, OG, max_iter=0)
    with pytest.raises(ValueError, match="xtol"):
        paper.fit_paper(session.counts, model, OG, xtol=-1.0)
    with pytest.raises(ValueError, match="unknown parameter"):
        paper.fit_paper(session.counts, model, "d05")


def test_converges_from_offsets_ten_mm_off(table1_model, model):
    """Sensor replacement moves offsets by a few mm; every start reaches the same fit."""
    counts = simulate(table1_model, 300, seed=12, rate_hz=1.0).counts
    rng = np.random.default_rng(9)
    fits = []
    for _ in range(4):
        start = model.with_values({n: TABLE1_TRUTH[n] + rng.uniform(-10, 10)
                                   for n in ("d01", "d02", "d03", "d04")})
        r = paper.fit_paper(counts, start, OG)
        assert r.success, r.message
        fits.append(r.x)
    # The same optimum; at most a pose sitting at the margin may be in or out.
    assert np.all(np.abs(np.array(fits) - fits[0]) < 0.5 * r.std)
    truth = np.array([TABLE1_TRUTH[n] for n in OG])
    assert np.all(np.abs(fits[0] - truth) < 3 * r.std)
