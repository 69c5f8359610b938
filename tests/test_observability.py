"""Observability indices (eqs. 7-14) and the identifiability report (section 4.1.2)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from calib import paper
from calib.model import ShoulderModel
from calib.observability import (column_scale, identifiability, observability_indices,
                                 sandwich_covariance)
from calib.simulate import simulate


def _with_singular_values(s: list[float], rows: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    U, _ = np.linalg.qr(rng.normal(size=(rows, len(s))))
    V, _ = np.linalg.qr(rng.normal(size=(len(s), len(s))))
    return U @ np.diag(s) @ V.T


def test_column_scaling_gives_unit_columns_and_leaves_zero_columns():
    g = np.array([[3.0, 0.0, 1.0], [4.0, 0.0, -1.0]])
    gh, h = column_scale(g)
    np.testing.assert_allclose(np.linalg.norm(gh[:, [0, 2]], axis=0), 1.0)
    np.testing.assert_allclose(h, [0.2, 1.0, 1.0 / np.sqrt(2.0)])
    np.testing.assert_allclose(gh, g * h)


def test_indices_of_a_known_spectrum():
    s = [5.0, 2.0, 0.5]
    ix = observability_indices(_with_singular_values(s, rows=12), scale=False)
    np.testing.assert_allclose(ix.singular_values, s)
    assert ix.sigma_min == pytest.approx(0.5)
    assert ix.condition == pytest.approx(10.0)
    assert ix.borm_menq == pytest.approx((5.0 * 2.0 * 0.5) ** (1 / 3) / np.sqrt(12))
    assert ix.noise_amplification == pytest.approx(0.25 / 5.0)
    assert observability_indices(_with_singular_values(s, 12), measurements=3).measurements == 3


def test_the_papers_two_pose_sets_eqs_15_16():
    """Same condition number and same eq. 13 index, but eq. 12 prefers pose set A."""
    a = observability_indices(_with_singular_values([100, 0.1, 0.1], 10), scale=False)
    b = observability_indices(_with_singular_values([10, 10, 0.01], 10), scale=False)
    assert a.condition == pytest.approx(b.condition)
    assert a.borm_menq == pytest.approx(b.borm_menq)
    assert a.sigma_min == pytest.approx(10 * b.sigma_min)
    assert a.noise_amplification > b.noise_amplification


def test_rank_deficient_jacobian():
    g = np.random.default_rng(1).normal(size=(20, 3))
    g = np.column_stack([g, g[:, 0] + g[:, 1]])
    ix = observability_indices(g)
    assert ix.sigma_min < 1e-12 * ix.sigma_max
    rep = identifiability(g, ["a", "b", "c", "d"])
    assert rep.std["c"] < np.inf
    assert all(rep.std[n] == np.inf for n in "abd")
    assert rep.notes and "rank deficient" in rep.notes[0]
    assert set(rep.weakest[0].loadings) == {"a", "b", "d"}


def test_predicted_std_is_the_least_squares_covariance():
    g = np.random.default_rng(2).normal(size=(50, 3)) * [1.0, 10.0, 0.1]
    rep = identifiability(g, ["a", "b", "c"], noise_std=0.3)
    expect = 0.3 * np.sqrt(np.diag(np.linalg.inv(g.T @ g)))
    np.testing.assert_allclose(list(rep.std.values()), expect, rtol=1e-10)
    # The sandwich with independent residuals is the same thing.
    cov = sandwich_covariance(g[:, None, :], np.full((50, 1, 1), 0.09))
    np.testing.assert_allclose(np.sqrt(np.diag(cov)), expect, rtol=1e-10)


def test_sandwich_with_correlated_residuals_matches_simulation():
    rng = np.random.default_rng(3)
    J = rng.normal(size=(40, 2, 3))
    L = rng.normal(size=(40, 2, 2))
    S = L @ L.transpose(0, 2, 1)                    # per-pose residual covariance
    cov = sandwich_covariance(J, S)
    g = J.reshape(-1, 3)
    est = []
    for _ in range(4000):
        e = np.einsum("kij,kj->ki", L, rng.normal(size=(40, 2))).ravel()
        est.append(np.linalg.lstsq(g, e, rcond=None)[0])
    np.testing.assert_allclose(np.cov(np.array(est).T), cov, rtol=0.1, atol=0.02 * cov.max())


def test_nearly_dependent_parameters_are_reported():
    rng = np.random.default_rng(4)
    a = rng.normal(size=200)
    g = np.column_stack([a, a + 0.01 * rng.normal(size=200), rng.normal(size=200)])
    rep = identifiability(g, ["d01", "S1", "A1x"], threshold=0.9)
    assert [(p[0], p[1]) for p in rep.dependent_pairs] == [("d01", "S1")]
    assert rep.dependent_pairs[0][2] < -0.9          # they trade off against each other
    assert rep.dependent_groups == [("d01", "S1")]
    weakest = rep.weakest[0].loadings
    assert set(weakest) >= {"d01", "S1"} and abs(weakest.get("A1x", 0.0)) < 0.1
    doc = json.loads(json.dumps(rep.to_dict()))
    assert doc["dependent_pairs"][0]["a"] == "d01"
    text = rep.render()
    assert "d01 ~ S1" in text and "sigma_min" in text


def test_bad_arguments():
    with pytest.raises(ValueError, match="jac"):
        observability_indices(np.zeros(5))
    with pytest.raises(ValueError, match="non-finite"):
        observability_indices(np.array([[1.0, np.nan]]))
    with pytest.raises(ValueError, match="names"):
        identifiability(np.eye(3), ["a", "b"])
    with pytest.raises(ValueError, match="threshold"):
        identifiability(np.eye(3), ["a", "b", "c"], threshold=1.5)


@pytest.fixture(scope="module")
def spread_counts(table1_model: ShoulderModel) -> np.ndarray:
    return simulate(table1_model, 450, seed=3, rate_hz=1.0).counts


def _indices(counts, model, params):
    J = paper.pose_jacobian(counts, model, params)
    return observability_indices(J[np.abs(J).sum(axis=(1, 2)) > 0])


def test_section_4_1_2_including_k_collapses_observability(spread_counts, table1_model):
    """The paper's story: k3 (and the other k's, and everything) ruin the conditioning."""
    base = _indices(spread_counts, table1_model, "offsets,geometry")
    k3 = _indices(spread_counts, table1_model, "offsets,geometry,k3")
    ks = _indices(spread_counts, table1_model, "offsets,geometry,k")
    everything = _indices(spread_counts, table1_model,
                          "offsets,gains,A1x,A2x,A2y,A3x,A3y,A3z,A4x,A4y,A4z,k")
    assert base.condition < 100
    assert k3.sigma_min < base.sigma_min / 2 and k3.condition > 2 * base.condition
    assert ks.sigma_min < base.sigma_min / 8 and ks.condition > 10 * base.condition
    assert everything.sigma_min < base.sigma_min / 25
    assert everything.condition > 40 * base.condition
    # And the report names the culprits: the weakest direction is made of the k's.
    rep = identifiability(paper.pose_jacobian(spread_counts, table1_model,
                                              "offsets,geometry,k"),
                          ("d01", "d02", "d03", "d04", "A1x", "A2x", "A2y", "k1", "k2", "k3"))
    top = sorted(rep.weakest[0].loadings.items(), key=lambda kv: -abs(kv[1]))[:2]
    assert {n for n, _ in top} == {"k1", "k2"}
