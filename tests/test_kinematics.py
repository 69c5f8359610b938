"""Sensors (eq. 3), inverse (eq. 2) and forward kinematics, sub-chains (section 3.1)."""

from __future__ import annotations

import numpy as np
import pytest

from calib import kinematics as K
from calib.sensors import (counts_from_lengths, counts_to_volts, lengths_from_counts,
                           volts_to_counts)
from calib.simulate import random_poses


@pytest.fixture(scope="module")
def poses(model):
    return random_poses(model, 2000, np.random.default_rng(7))


def test_counts_volts_lengths_follow_eq3(model):
    counts = np.array([[0, 2048, 4095, 1024]])
    v = counts_to_volts(counts, model)
    assert np.allclose(v, [[-10.0, 0.0, 10.0 - 20 / 4096, -5.0]])
    d = lengths_from_counts(counts, model)
    assert np.allclose(d, 3.75 * v + 97.0)
    assert (volts_to_counts(v, model) == counts).all()
    assert (volts_to_counts(np.array([-20.0, 20.0]), model) == [0, 4095]).all()


def test_home_pose_puts_every_leg_mid_stroke(model):
    d = K.inverse_kinematics(model.geometry(), np.eye(3)[None])
    assert np.allclose(d, 97.0, atol=0.05)
    # 97 mm is 0 V, the middle of the converter's range (count 2048 +- 2)
    assert np.abs(counts_from_lengths(d, model) - 2048).max() <= 2


def test_inverse_kinematics_matches_a_direct_loop(model, poses):
    g = model.geometry()
    d = K.inverse_kinematics(g, poses[:20])
    for R, row in zip(poses[:20], d):
        B1, B2 = R @ g.b1, R @ g.b2
        expect = [np.linalg.norm(B1 - g.A[0]), np.linalg.norm(B1 - g.A[1]),
                  np.linalg.norm(B2 - g.A[2]), np.linalg.norm(B2 - g.A[3])]
        assert np.allclose(row, expect)


def test_forward_kinematics_recovers_orientations(model, poses):
    g = model.geometry()
    fk = K.forward_kinematics(g, K.inverse_kinematics(g, poses))
    assert fk.converged.all()
    assert np.abs(fk.R - poses).max() < 1e-9
    assert fk.consistency_mm.max() < 1e-9
    # quaternion (xyzw, w >= 0) and Z-Y-Z angles describe the same rotation
    assert np.allclose(K.from_quaternion(fk.quaternion), poses, atol=1e-9)
    assert (fk.quaternion[:, 3] >= 0).all()
    assert np.allclose(K.from_zyz_deg(fk.zyz_deg), poses, atol=1e-9)


def test_forward_kinematics_with_noise_is_least_squares(model, poses):
    """A noisy set of lengths: the solution's gradient vanishes and it beats the truth."""
    g = model.geometry()
    d_true = K.inverse_kinematics(g, poses[:200])
    d = d_true + np.random.default_rng(1).normal(0, 0.15, d_true.shape)
    fk = K.forward_kinematics(g, d, tol=1e-24)
    B, L, dp = K.leg_vectors(g, fk.R)
    J = K.orientation_jacobian(B, L, dp)
    grad = np.einsum("nki,nk->ni", J, dp - d)
    assert np.abs(grad).max() < 1e-8 * np.abs(J).max() ** 2
    cost_fit = np.sum((dp - d) ** 2, axis=1)
    cost_true = np.sum((d_true - d) ** 2, axis=1)
    assert (cost_fit <= cost_true + 1e-12).all()
    # the redundant sensor's disagreement is about one leg's noise
    assert 0.05 < np.median(fk.consistency_mm) < 0.25


def test_orientation_jacobian_against_finite_differences(model, poses):
    g = model.geometry()
    R = poses[:5]
    B, L, d = K.leg_vectors(g, R)
    J = K.orientation_jacobian(B, L, d)
    h = 1e-6
    for j in range(3):
        w = np.zeros((5, 3))
        w[:, j] = h
        dp = K.inverse_kinematics(g, np.einsum("nij,njk->nik", K.exp_rotvec(w), R))
        dm = K.inverse_kinematics(g, np.einsum("nij,njk->nik", K.exp_rotvec(-w), R))
        assert np.allclose((dp - dm) / (2 * h), J[:, :, j], atol=1e-6)


def test_each_leg_predicted_from_the_other_three(model, poses):
    g = model.geometry()
    d = K.inverse_kinematics(g, poses)
    for leg in range(1, 5):
        pred, ok, first, second = K.predict_leg(g, d, leg)
        assert ok.mean() > 0.99
        assert np.abs(pred[ok] - d[ok, leg - 1]).max() < 1e-8


def test_home_branch_alone_would_be_wrong_somewhere(model, poses):
    """Why the branch is chosen from the forward kinematics (module docstring)."""
    g = model.geometry()
    d = K.inverse_kinematics(g, poses)
    first = K.solve_B1_from_legs(g, d[:, 0], d[:, 1])
    home = np.broadcast_to(g.b2, first.X.shape)
    second = K.solve_B2_from_B1(g, first.X, d[:, 3], 4, home)
    wrong = np.abs(np.linalg.norm(second.X - g.A[2], axis=1) - d[:, 2]) > 1e-6
    assert 0.005 < wrong.mean() < 0.2


def test_inconsistent_lengths_have_no_real_solution(model):
    g = model.geometry()
    sol = K.solve_B1_from_legs(g, np.array([10.0, 97.0]), np.array([10.0, 97.0]))
    assert list(sol.valid) == [False, True]
    assert sol.singular[0] and not sol.singular[1]


def test_sphere_intersection_derivative(model, poses):
    """inv(G) from the implicit-function theorem against finite differences in the radii."""
    g = model.geometry()
    d = K.inverse_kinematics(g, poses[:10])
    sol = K.solve_B1_from_legs(g, d[:, 0], d[:, 1])
    Ginv = K.sphere_intersection_inverse(sol.X, g.A[0], g.A[1])
    h = 1e-6
    up = K.solve_B1_from_legs(g, d[:, 0] + h, d[:, 1]).X
    dn = K.solve_B1_from_legs(g, d[:, 0] - h, d[:, 1]).X
    # dX/d(rP) = inv(G) @ [0, rP, 0]
    expect = Ginv[:, :, 1] * d[:, 0:1]
    assert np.allclose((up - dn) / (2 * h), expect, atol=1e-5)


# -- the hand-written fast paths against numpy and scipy --------------------------------

@pytest.mark.parametrize("shape_a, shape_b", [((3,), (3,)), ((7, 3), (7, 3)), ((5, 4, 3), (5, 4, 3)),
                                              ((3,), (6, 3)), ((6, 1, 3), (1, 4, 3))])
def test_cross3_is_np_cross(shape_a, shape_b):
    rng = np.random.default_rng(3)
    a, b = rng.normal(size=shape_a) * 50, rng.normal(size=shape_b) * 50
    np.testing.assert_allclose(K.cross3(a, b), np.cross(a, b), rtol=1e-15, atol=1e-12)
    assert K.cross3(a, b).shape == np.cross(a, b).shape


def test_exp_rotvec_is_scipys_rotation_including_zero_and_tiny_angles():
    from scipy.spatial.transform import Rotation
    rng = np.random.default_rng(4)
    w = np.concatenate([rng.normal(size=(50, 3)),                 # up to a few radians
                        rng.normal(size=(20, 3)) * 1e-9,           # Gauss-Newton's last steps
                        np.zeros((1, 3)), [[np.pi, 0, 0], [0, 0, -3.0]]])
    R = K.exp_rotvec(w)
    np.testing.assert_allclose(R, Rotation.from_rotvec(w).as_matrix(), rtol=0, atol=1e-14)
    np.testing.assert_allclose(np.einsum("nji,njk->nik", R, R), np.broadcast_to(np.eye(3), R.shape),
                               atol=1e-14)
    np.testing.assert_allclose(K.exp_rotvec(w[0]), Rotation.from_rotvec(w[0]).as_matrix(),
                               atol=1e-14)


def test_quaternion_and_zyz_together_equal_the_separate_conversions():
    R = K.from_zyz_deg(np.array([[10.0, 20.0, -30.0], [0.0, 0.0, 0.0], [170.0, 90.0, 5.0],
                                 [-120.0, 45.0, 179.0]]))
    q, z = K.to_quaternion_and_zyz_deg(R)
    np.testing.assert_array_equal(q, K.to_quaternion(R))
    np.testing.assert_array_equal(z, K.to_zyz_deg(R))
    assert np.all(q[:, 3] >= 0)


def _scipy_quaternion_and_zyz(R):
    import warnings
    from scipy.spatial.transform import Rotation
    rot = Rotation.from_matrix(R)
    q = rot.as_quat()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)          # gimbal lock
        zyz = rot.as_euler("ZYZ", degrees=True)
    return q * np.where(q[:, 3:4] < 0, -1.0, 1.0), zyz


def _assert_same_rotation_coordinates(R, atol_deg=1e-9):
    """Our quaternion and Z-Y-Z angles are scipy's: same conventions, same branch."""
    q, zyz = K.to_quaternion_and_zyz_deg(R)
    q_ref, zyz_ref = _scipy_quaternion_and_zyz(R)
    assert np.all(q[:, 3] >= 0)
    # at w = 0 both signs are valid: compare up to sign there only
    flip = np.where(np.abs(q_ref[:, 3]) < 1e-12, np.sign(np.einsum("ni,ni->n", q, q_ref)), 1.0)
    np.testing.assert_allclose(q * flip[:, None], q_ref, rtol=0, atol=1e-12)
    # alpha and gamma may come out as +180 or -180 at the wrap
    dz = (zyz - zyz_ref + 180.0) % 360.0 - 180.0
    np.testing.assert_allclose(dz, 0.0, rtol=0, atol=atol_deg)
    assert np.all((zyz >= -180.0) & (zyz <= 180.0))
    assert np.all((zyz[:, 1] >= 0.0) & (zyz[:, 1] <= 180.0))
    np.testing.assert_array_equal(q, K.to_quaternion(R))
    np.testing.assert_array_equal(zyz, K.to_zyz_deg(R))
    return q, zyz


def test_quaternion_and_zyz_are_scipys_on_random_rotations():
    from scipy.spatial.transform import Rotation
    R = Rotation.random(5000, rng=np.random.default_rng(11)).as_matrix()
    q, zyz = _assert_same_rotation_coordinates(R)
    np.testing.assert_allclose(K.from_quaternion(q), R, atol=1e-14)
    np.testing.assert_allclose(K.from_zyz_deg(zyz), R, atol=1e-12)
    # one matrix alone: shapes (4,) and (3,)
    assert K.to_quaternion(R[0]).shape == (4,) and K.to_zyz_deg(R[0]).shape == (3,)
    np.testing.assert_array_equal(K.to_zyz_deg(R[0]), zyz[0])


def test_from_zyz_and_from_quaternion_are_scipys():
    from scipy.spatial.transform import Rotation
    rng = np.random.default_rng(4)
    angles = np.column_stack([rng.uniform(-360, 360, 3000), rng.uniform(-10, 190, 3000),
                              rng.uniform(-360, 360, 3000)])
    angles[:4] = [[0, 0, 0], [30, 0, -30], [10, 180, 20], [-170, 90, 170]]
    np.testing.assert_allclose(K.from_zyz_deg(angles),
                               Rotation.from_euler("ZYZ", angles, degrees=True).as_matrix(),
                               atol=1e-14)
    q = rng.normal(size=(3000, 4)) * rng.uniform(0.1, 10, (3000, 1))   # not normalised
    np.testing.assert_allclose(K.from_quaternion(q), Rotation.from_quat(q).as_matrix(),
                               atol=1e-14)
    assert K.from_zyz_deg(angles[1]).shape == (3, 3) and K.from_quaternion(q[0]).shape == (3, 3)


@pytest.mark.parametrize("beta_deg", [0.0, 1e-9, 1e-6, 1e-5, 0.5, 90.0, 179.5,
                                      180.0 - 1e-5, 180.0 - 1e-6, 180.0 - 1e-9, 180.0])
def test_quaternion_and_zyz_are_scipys_at_and_near_gimbal_lock(beta_deg):
    """scipy's gimbal-lock rule: beta within 1e-7 rad (5.7e-6 deg) of 0 or 180 deg puts
    gamma = 0; just outside it, alpha and gamma are separate again."""
    alpha_gamma = np.array([[0.0, 0.0], [30.0, 40.0], [-170.0, 175.0], [179.0, 179.0],
                            [-90.0, 45.0], [120.0, -120.0]])
    angles = np.column_stack([alpha_gamma[:, 0], np.full(len(alpha_gamma), beta_deg),
                              alpha_gamma[:, 1]])
    R = K.from_zyz_deg(angles)
    _, zyz = _assert_same_rotation_coordinates(R)
    off_lock_rad = np.deg2rad(min(beta_deg, 180.0 - beta_deg))
    locked = off_lock_rad < 1e-7
    if locked:
        assert np.all(zyz[:, 2] == 0.0)
    else:                                   # the angles we started from
        np.testing.assert_allclose((zyz - angles + 180.0) % 360.0 - 180.0, 0.0, atol=1e-6)
    # locked, the angles describe R only up to the tilt that was dropped
    np.testing.assert_allclose(K.from_zyz_deg(zyz), R, atol=1e-12 + 2 * locked * off_lock_rad)


def test_identity_is_the_unit_quaternion_and_zero_angles():
    q, zyz = K.to_quaternion_and_zyz_deg(np.eye(3)[None])
    np.testing.assert_array_equal(q, [[0.0, 0.0, 0.0, 1.0]])
    np.testing.assert_array_equal(np.abs(zyz), [[0.0, 0.0, 0.0]])


def test_half_turns_have_w_zero_and_valid_quaternions():
    R = np.array([np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]),
                  np.diag([-1.0, -1.0, 1.0])])
    q, _ = _assert_same_rotation_coordinates(R)
    np.testing.assert_allclose(np.abs(q), np.eye(4)[:3], atol=1e-15)


def test_forward_kinematics_of_a_batch_is_each_pose_alone(model, poses):
    """Poses stop iterating at different steps; the batch must not mix them up."""
    g = model.geometry()
    d_true = K.inverse_kinematics(g, poses[:40])
    d = d_true + np.random.default_rng(2).normal(0, 0.15, d_true.shape)
    w = 1.0 / np.array([0.1, 0.15, 0.2, 0.12])
    start = np.broadcast_to(poses[40], (40, 3, 3))
    batch = K.forward_kinematics(g, d, weights=w, R_init=start)
    alone = [K.forward_kinematics(g, d[i:i + 1], weights=w, R_init=start[:1]) for i in range(40)]
    assert len({a.iterations for a in alone}) > 1          # the batch had stragglers
    assert batch.iterations == max(a.iterations for a in alone)
    np.testing.assert_allclose(batch.R, np.concatenate([a.R for a in alone]), atol=1e-13)
    np.testing.assert_allclose(batch.residual_mm, np.concatenate([a.residual_mm for a in alone]),
                               atol=1e-10)
    assert list(batch.converged) == [bool(a.converged[0]) for a in alone]
    # too few iterations for some: the flags say which, per pose
    short = K.forward_kinematics(g, d, weights=w, R_init=start, max_iter=5)
    assert 0 < short.converged.sum() < 40
    assert list(short.converged) == [a.iterations <= 5 for a in alone]
    np.testing.assert_allclose(short.R[short.converged], batch.R[short.converged], atol=1e-13)


@pytest.mark.parametrize("n", [10, 300])           # below and above the SVD's small-batch switch
def test_start_rotation_is_the_kabsch_rotation(model, n):
    """The sub-chain start (polar iteration; SVD for a few poses) is the best rotation
    of scipy's ``align_vectors`` on the same triads, also for lengths far from
    consistent."""
    from scipy.spatial.transform import Rotation
    geom = model.geometry()
    rng = np.random.default_rng(5)
    R = Rotation.random(n, random_state=6).as_matrix()
    B1 = R @ geom.b1 + rng.normal(0.0, 5.0, (n, 3))
    B2 = R @ geom.b2 + rng.normal(0.0, 5.0, (n, 3))
    B2[:3] += rng.normal(0.0, 40.0, (3, 3))         # a few far from a rigid end plate
    src = np.stack([geom.b1, geom.b2, np.cross(geom.b1, geom.b2) / geom.k[0]])
    got = K._triad(geom, B1, B2)
    for i in range(n):
        dst = np.stack([B1[i], B2[i], np.cross(B1[i], B2[i]) / geom.k[0]])
        want = Rotation.align_vectors(dst, src)[0].as_matrix()
        np.testing.assert_allclose(got[i], want, atol=1e-9)
    np.testing.assert_allclose(got @ got.transpose(0, 2, 1), np.broadcast_to(np.eye(3), got.shape),
                               atol=1e-12)


def test_normal_solve_is_each_poses_least_squares_solution():
    rng = np.random.default_rng(5)
    J = rng.normal(size=(40, 4, 3))
    J[0] = np.eye(4, 3)                     # an exact, well-known case
    B = rng.normal(size=(40, 4, 2))
    out = K.normal_solve(J, B)
    assert out.shape == (40, 3, 2)
    for k in range(40):
        np.testing.assert_allclose(out[k], np.linalg.lstsq(J[k], B[k], rcond=None)[0],
                                   rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(out[0], B[0, :3], atol=1e-12)
