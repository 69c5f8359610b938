"""The reported 1-sigma is honest: the z-scores of fitted offsets over a handful of seeds
spread as the reported covariance says, with independent noise and with noise
correlated in time (bench/bench_sigma.py in its short setting; docs/ml.md, "How the
1-sigma is computed")."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import special

from calib.ml import serial_covariance
from calib.model import default_model
from calib.simulate import simulate

from bench import bench_sigma


#: Two-sided tail of the chi-square bounds: deterministic seeds, so a failure is a
#: real change, not bad luck (1 in 5,000 sets of seeds would fall outside).
TAIL = 1e-4


def chi2_bounds(dof: int) -> tuple[float, float]:
    return float(special.chdtri(dof, 1.0 - TAIL)), float(special.chdtri(dof, TAIL))


def test_offsets_scatter_as_their_reported_covariance_on_40_s_sessions() -> None:
    # the case: 40 s, LVDT 3 replaced, all four offsets fitted. An honest
    # covariance makes sum z^T C^-1 z chi2(4 x seeds); 1-sigma 1.6 times too small
    # would put it near 2.6 times its degrees of freedom, far above the bound.
    s, missing = bench_sigma.run_case(1, seeds=8)
    lo, hi = chi2_bounds(s["dof"])
    assert missing == 0 and s["dof"] == 32
    assert lo < s["mahalanobis"] < hi, s
    assert np.all(s["std_over_crb"] == pytest.approx(1.0, abs=0.01))   # at the bound
    assert s["serial_applied"] == 0                 # independent noise: no correction


def test_noise_correlated_in_time_widens_the_sigma_to_what_the_offsets_scatter() -> None:
    s, missing = bench_sigma.run_case(7, seeds=6)      # AR(1) noise, 0.8 per sample
    lo, hi = chi2_bounds(s["dof"])
    assert missing == 0 and s["serial_applied"] == 6
    # and the per-sensor tests allow for it too: none fires on correlated noise alone
    assert s["accepted"] == 6
    assert lo < s["mahalanobis"] < hi, s
    # with the independent-residual sigma they would scatter about 2.5 times too far
    assert np.all(s["std_z_independent"] > 1.8), s["std_z_independent"]
    assert np.all(s["std_over_crb"] > 1.8)


def test_serial_covariance_keeps_the_bound_for_independent_residuals() -> None:
    rng = np.random.default_rng(1)
    t = np.linspace(0.0, 6.0, 2000)
    J = np.column_stack([np.ones_like(t), np.sin(t), np.cos(0.7 * t)])   # smooth rows
    cov = np.linalg.inv(J.T @ J)
    out, rep = serial_covariance(rng.normal(size=len(t)), J, cov)
    assert out is cov and not rep.significant and rep.lags == 0
    assert rep.inflation == (1.0, 1.0, 1.0) and abs(rep.z) < 3.09


@pytest.mark.parametrize("rho", [0.5, 0.8])
def test_serial_covariance_inflates_by_the_ar1_factor_for_smooth_rows(rho: float) -> None:
    # rows that barely change over the correlation time: the variance of a mean of m
    # AR(1) samples is (1 + rho) / (1 - rho) / m
    rng = np.random.default_rng(2)
    m = 5000
    t = np.linspace(0.0, 3.0, m)
    J = np.column_stack([np.ones(m), np.sin(t)])
    w = rng.normal(size=m)
    e = np.empty(m)
    e[0] = w[0]
    for k in range(1, m):
        e[k] = rho * e[k - 1] + math.sqrt(1.0 - rho * rho) * w[k]
    cov = np.linalg.inv(J.T @ J)
    out, rep = serial_covariance(e, J, cov)
    assert rep.significant and rep.lag1 == pytest.approx(rho, abs=0.05)
    want = math.sqrt((1.0 + rho) / (1.0 - rho))
    got = np.sqrt(np.diag(out) / np.diag(cov))
    # Bartlett weights under-state a long memory a little (Andrews' bandwidth trades
    # that bias against the variance of the estimated correlations)
    assert np.all((got > 0.8 * want) & (got < 1.05 * want)), (got, want)
    assert rep.effective_poses == pytest.approx(m / max(got) ** 2)
    assert np.all(np.linalg.eigvalsh(out) > 0)


def test_simulated_noise_correlation_is_what_was_asked_and_keeps_its_rms() -> None:
    model = default_model()
    white = simulate(model, 60, seed=4)
    corr = simulate(model, 60, seed=4, noise_corr=0.8)
    assert np.array_equal(white.R_true, corr.R_true)          # the same motion
    lsb = model.lsb_V
    for s, rho in ((white, 0.0), (corr, 0.8)):
        v = s.counts * lsb + model.adc_range_V[0]
        noise = v - (s.lengths_mm - model.offsets) / model.gains
        r1 = [np.corrcoef(noise[:-1, i], noise[1:, i])[0, 1] for i in range(4)]
        assert np.allclose(r1, rho, atol=0.06), r1
        assert np.allclose(noise.std(axis=0), model.sigma_V, rtol=0.12)
    with pytest.raises(ValueError, match="noise_corr"):
        simulate(model, 1, noise_corr=1.0)
