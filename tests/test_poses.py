"""Pose selection: greedy start + exchange, against random subsets, for r = 4 and r = 1."""

from __future__ import annotations

import numpy as np
import pytest

from calib import paper
from calib.model import ShoulderModel
from calib.observability import observability_indices
from calib.poses import select_poses, subset_observability
from calib.simulate import simulate


@pytest.fixture(scope="module")
def blocks(table1_model: ShoulderModel) -> np.ndarray:
    """Paper Jacobian blocks (N, 4, 7) of 3,000 candidate poses (150 s of motion)."""
    s = simulate(table1_model, 150, seed=8)
    return paper.pose_jacobian(s.counts, table1_model, "offsets,geometry")


def _random_best(J: np.ndarray, m: int, rng: np.random.Generator, count: int = 1000) -> float:
    subsets = np.array([rng.choice(len(J), m, replace=False) for _ in range(count)])
    return float(subset_observability(J, subsets)[0].max())


def test_beats_the_best_of_1000_random_subsets(blocks):
    sel = select_poses(blocks, 50)
    assert len(sel.indices) == 50 and len(set(sel.indices.tolist())) == 50
    assert np.all(np.diff(sel.indices) > 0)
    assert sel.candidates == len(blocks)
    best_random = _random_best(blocks, 50, np.random.default_rng(0))
    assert sel.sigma_min > 1.3 * best_random
    # The numbers reported are those of the chosen subset.
    ix = observability_indices(blocks[sel.indices])
    assert sel.sigma_min == pytest.approx(ix.sigma_min, rel=1e-6)
    assert sel.condition == pytest.approx(ix.condition, rel=1e-6)
    # The exchange never makes the greedy start worse.
    assert sel.sigma_min >= sel.greedy_sigma_min


def test_more_poses_than_a_subset_of_them(blocks):
    """50 chosen poses identify better than all 3,000 per row (what sigma_min measures)."""
    sel = select_poses(blocks, 50)
    all_poses = observability_indices(blocks[np.abs(blocks).sum(axis=(1, 2)) > 0])
    assert sel.sigma_min > all_poses.sigma_min


def test_one_row_per_pose_blocks():
    """r = 1 (the ML method's reduced residual): a synthetic design with a weak parameter."""
    rng = np.random.default_rng(1)
    J = rng.normal(size=(4000, 1, 6))
    J[:, 0, 5] *= rng.exponential(0.05, size=4000)       # column 6 seen by few poses
    sel = select_poses(J, 30)
    assert sel.sigma_min > _random_best(J, 30, np.random.default_rng(2))
    # Unit columns give sum(sigma^2) = n, so sigma_min <= 1: this is nearly orthogonal.
    assert sel.sigma_min > 0.95 and sel.condition < 1.2


def test_zero_blocks_are_never_chosen(blocks):
    J = blocks.copy()
    informative = np.flatnonzero(np.abs(J).sum(axis=(1, 2)) > 0)
    J[informative[::2]] = 0.0
    sel = select_poses(J, 40)
    assert np.all(np.abs(J[sel.indices]).sum(axis=(1, 2)) > 0)


def test_asking_for_every_pose_returns_every_pose(blocks):
    sel = select_poses(blocks[:60], 60)
    np.testing.assert_array_equal(sel.indices, np.arange(60))


def test_bad_arguments(blocks):
    with pytest.raises(ValueError, match="m must be"):
        select_poses(blocks, 0)
    with pytest.raises(ValueError, match="m must be"):
        select_poses(blocks[:10], 11)
    with pytest.raises(ValueError, match="m must be"):
        select_poses(blocks, True)
    with pytest.raises(ValueError, match="jac_blocks"):
        select_poses(blocks[:, 0, :], 5)
    bad = blocks[:20].copy()
    bad[3, 0, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        select_poses(bad, 5)
    with pytest.raises(ValueError, match="screen"):
        select_poses(blocks, 5, screen=0)
