"""Kinematics of the redundant spherical shoulder, vectorised over poses.

- Inverse kinematics (paper eq. 2): the four leg lengths for end-plate orientations.
- Forward kinematics: the orientation from four lengths, by weighted least squares
  over all four legs (three degrees of freedom, four sensors), started from the
  sub-chain solution.
- Sub-chains (paper section 3.1): B1 or B2 by the intersection of three spheres, one
  of them centred at O. Each intersection has two mirror solutions, one either side
  of the plane through O and the other two centres. The branch choice is explicit:
  by default the side on which the four-sensor forward kinematics puts the joint
  (``B_ref``). A fixed "home" branch is not enough: for the second sub-chain of
  each loop the plane sweeps through about 5% of the reachable workspace, and there
  the home branch is the wrong pose. Where the joint lies within
  :data:`SINGULAR_MARGIN` of that plane the two solutions merge, the sub-chain is
  singular and the pose is flagged.

Legs 1 and 2 meet at B1, legs 3 and 4 at B2. Orientations are rotation matrices
``R`` of shape (N, 3, 3) mapping the end-plate frame to the base frame, so that
``B1 = R @ b1``. Quaternions are scalar-last ``(x, y, z, w)`` as in Foxglove;
Euler angles are Z-Y-Z (alpha, beta, gamma) in degrees, as in the paper (4.1.2 d).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .model import Geometry

__all__ = [
    "LEG_JOINT", "SINGULAR_MARGIN",
    "inverse_kinematics", "leg_vectors", "orientation_jacobian",
    "ForwardResult", "forward_kinematics",
    "SphereSolution", "intersect_spheres", "sphere_intersection_inverse",
    "branch_of", "solve_B1_from_legs", "solve_B2_from_legs", "solve_B1_from_B2", "solve_B2_from_B1",
    "predict_leg", "to_quaternion", "from_quaternion", "to_zyz_deg", "from_zyz_deg",
    "exp_rotvec", "cross3", "to_quaternion_and_zyz_deg", "normal_solve",
]

#: Leg i (0-based) ends at joint LEG_JOINT[i] (0: B1, 1: B2).
LEG_JOINT = np.array([0, 0, 1, 1])

#: A sub-chain whose normalised out-of-plane distance is below this is singular:
#: the two sphere solutions nearly coincide and the result is unreliable.
SINGULAR_MARGIN = 1e-3


# -- rotations ------------------------------------------------------------------------

def cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``np.cross(a, b)`` of 3-vectors along the last axis (broadcast), by components.

    The same numbers as ``np.cross``, without its axis handling, which costs more than
    the arithmetic for the few poses of a live batch.
    """
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = a1 * b2 - a2 * b1
    out[..., 1] = a2 * b0 - a0 * b2
    out[..., 2] = a0 * b1 - a1 * b0
    return out


#: Levi-Civita symbol: ``(a x b)_i = _EPS[i, j, k] a_j b_k``.
_EPS = np.zeros((3, 3, 3))
_EPS[[0, 1, 2], [1, 2, 0], [2, 0, 1]] = 1.0
_EPS[[0, 1, 2], [2, 0, 1], [1, 2, 0]] = -1.0


def _shepperd_map() -> tuple[np.ndarray, np.ndarray]:
    """``(T, c)`` (9, 16), (16,): ``R.ravel() @ T + c`` is ``4 q q^T`` (flattened) for
    the unit quaternion q (x, y, z, w) of a rotation matrix R.

    Shepperd's symmetric matrix: ``K[i, i] = 1 + 2 R[i, i] - tr R`` and
    ``K[i, j] = R[i, j] + R[j, i]`` (i, j < 3), ``K[3, 3] = 1 + tr R``,
    ``K[i, 3] = R[k, j] - R[j, k]`` ((i, j, k) cyclic).
    """
    T = np.zeros((3, 3, 4, 4))
    for i in range(3):
        j, k = (i + 1) % 3, (i + 2) % 3
        T[[0, 1, 2], [0, 1, 2], i, i] = -1.0
        T[i, i, i, i] = 1.0
        T[i, j, [i, j], [j, i]] = T[j, i, [i, j], [j, i]] = 1.0
        T[k, j, [i, 3], [3, i]] = 1.0
        T[j, k, [i, 3], [3, i]] = -1.0
    T[[0, 1, 2], [0, 1, 2], 3, 3] = 1.0
    return T.reshape(9, 16), np.eye(4).ravel()


def _matrix_map() -> np.ndarray:
    """``Q`` (16, 9): ``(q q^T).ravel() @ Q`` is the rotation matrix (flattened) of a unit
    quaternion q (x, y, z, w): ``R = (w^2 - v.v) I + 2 v v^T + 2 w [v]x``, v = (x, y, z)."""
    eye = np.eye(3)
    Q = np.zeros((4, 4, 3, 3))
    Q[3, 3] = eye
    Q[[0, 1, 2], [0, 1, 2]] = -eye
    for m in range(3):
        Q[m, :3, m, :] += eye
        Q[:3, m, m, :] += eye
    Q[3, :3] += _EPS.transpose(1, 0, 2)          # [v]x[m, k] = eps_mjk v_j
    Q[:3, 3] += _EPS.transpose(1, 0, 2)
    return Q.reshape(16, 9)


_SHEPPERD_T, _SHEPPERD_C = _shepperd_map()
_MATRIX_Q = _matrix_map()

#: Z-Y-Z ``beta`` within this of 0 or pi (rad) is gimbal lock (scipy's threshold).
_GIMBAL_RAD = 1e-7


def _quaternion(R: np.ndarray) -> np.ndarray:
    """Unit quaternions (N, 4), scalar last, w >= 0, of rotation matrices R (N, 3, 3).

    Shepperd's method: of the rows of ``K = 4 q q^T`` the one with the largest
    diagonal (>= 1) is normalised, so no component is found from a small number.
    """
    K = (R.reshape(-1, 9) @ _SHEPPERD_T + _SHEPPERD_C).reshape(-1, 4, 4)
    row = K[np.arange(len(K)), K.reshape(-1, 16)[:, ::5].argmax(axis=1)]
    scale = np.copysign(1.0 / np.sqrt(np.einsum("ni,ni->n", row, row)), row[:, 3])
    out: np.ndarray = row * scale[:, None]
    return out


def _zyz_rad(q: np.ndarray) -> np.ndarray:
    """Intrinsic Z-Y-Z angles (N, 3), radians, of unit quaternions q (N, 4), scalar last.

    scipy's conventions: ``beta = 2 atan2(|(x, y)|, |(z, w)|)`` in [0, pi];
    ``alpha, gamma = atan2(z, w) +- atan2(-x, y)`` wrapped to [-pi, pi]. Within
    :data:`_GIMBAL_RAD` of beta = 0 or pi only ``alpha +- gamma`` is defined and
    gamma = 0: alpha = 2 atan2(z, w), or 2 atan2(-x, y) at beta = pi.
    """
    x, y, z, w = q.T
    half_sum, half_diff = np.arctan2(z, w), np.arctan2(-x, y)
    beta = 2.0 * np.arctan2(np.hypot(x, y), np.hypot(z, w))
    at_0, at_pi = beta <= _GIMBAL_RAD, beta >= np.pi - _GIMBAL_RAD
    alpha = np.where(at_0, 2.0 * half_sum,
                     np.where(at_pi, 2.0 * half_diff, half_sum + half_diff))
    gamma = np.where(at_0 | at_pi, 0.0, half_sum - half_diff)
    ang = np.stack([alpha, beta, gamma], axis=-1)
    ang[ang > np.pi] -= 2.0 * np.pi
    ang[ang < -np.pi] += 2.0 * np.pi
    return ang


def to_quaternion(R: np.ndarray) -> np.ndarray:
    """Rotation matrices (N, 3, 3) to unit quaternions (N, 4), scalar last, w >= 0.

    The matrices must be rotations (orthonormal to rounding, det +1): unlike scipy's
    ``from_matrix`` this neither checks nor re-orthogonalises them.
    """
    R = np.asarray(R, dtype=float)
    return _quaternion(R).reshape(R.shape[:-2] + (4,))


def to_quaternion_and_zyz_deg(R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`to_quaternion` and :func:`to_zyz_deg` of the same matrices (N, 3, 3) from
    one conversion (the live path needs both for every sample)."""
    R = np.asarray(R, dtype=float)
    q = _quaternion(R)
    zyz = np.degrees(_zyz_rad(q))
    lead = R.shape[:-2]
    return q.reshape(lead + (4,)), zyz.reshape(lead + (3,))


def from_quaternion(q: np.ndarray) -> np.ndarray:
    """Quaternions (N, 4), scalar last (normalised here), to rotation matrices (N, 3, 3)."""
    q = np.asarray(q, dtype=float)
    return _unit_quaternion_matrix(q / np.sqrt(np.einsum("...i,...i->...", q, q))[..., None])


def _unit_quaternion_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of unit quaternions q (..., 4), by one product."""
    lead = q.shape[:-1]
    qq = (q[..., :, None] * q[..., None, :]).reshape(lead + (16,))
    out: np.ndarray = (qq @ _MATRIX_Q).reshape(lead + (3, 3))
    return out


def to_zyz_deg(R: np.ndarray) -> np.ndarray:
    """Z-Y-Z Euler angles (alpha, beta, gamma), degrees, shape (N, 3).

    At beta = 0 (the home pose) alpha and gamma are not separable; gamma = 0 there
    (and at beta = 180 deg), as scipy's ``as_euler`` does.
    """
    return to_quaternion_and_zyz_deg(R)[1]


def from_zyz_deg(angles: np.ndarray) -> np.ndarray:
    """Rotation matrices ``Rz(alpha) Ry(beta) Rz(gamma)`` from intrinsic Z-Y-Z angles in
    degrees, shape (N, 3) (scipy's ``from_euler("ZYZ")``), through the quaternion
    ``(-sin(b/2) sin((a-g)/2), sin(b/2) cos((a-g)/2), cos(b/2) sin((a+g)/2),
    cos(b/2) cos((a+g)/2))``."""
    a, b, g = np.moveaxis(np.radians(np.asarray(angles, dtype=float)), -1, 0)
    sb, cb = np.sin(0.5 * b), np.cos(0.5 * b)
    hs, hd = 0.5 * (a + g), 0.5 * (a - g)
    q = np.stack([-sb * np.sin(hd), sb * np.cos(hd), cb * np.sin(hs), cb * np.cos(hs)], axis=-1)
    return from_quaternion(q)


def exp_rotvec(w: np.ndarray) -> np.ndarray:
    """Rotation matrices (N, 3, 3) for rotation vectors ``w`` (N, 3), radians.

    The matrix of the quaternion ``(sin(t/2) w / t, cos(t/2))``, ``t = |w|``: what
    ``scipy``'s ``from_rotvec`` gives, without building Rotation objects for every warm
    start of a fit: :func:`_rotation_rows`, the Gauss-Newton loop's form, on rows.
    Exact at ``t = 0``, where the vector part is 0 whatever the factor.
    """
    w = np.asarray(w, dtype=float)
    rows = w.reshape(-1, 3).T
    out = _rotation_rows(rows, (rows * rows).sum(axis=0))
    return np.ascontiguousarray(out.T).reshape(w.shape[:-1] + (3, 3))


# -- inverse kinematics -----------------------------------------------------------------

def leg_vectors(geom: Geometry, R: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Joint positions and leg vectors for orientations ``R`` (N, 3, 3).

    Returns ``B`` (N, 2, 3) (B1, B2 in the base frame), ``L`` (N, 4, 3) the leg
    vectors ``B_j - A_i`` and ``d`` (N, 4) their lengths (eq. 2).
    """
    R = np.asarray(R, dtype=float)
    b = np.stack([geom.b1, geom.b2])                       # (2, 3)
    # B[n, k] = R[n] @ b[k], as one matrix product (einsum takes ten times as long)
    B = (R.reshape(-1, 3) @ b.T).reshape(-1, 3, 2).transpose(0, 2, 1)      # (N, 2, 3)
    L = B[:, LEG_JOINT, :] - geom.A[None, :, :]           # (N, 4, 3)
    d = np.linalg.norm(L, axis=2)
    return B, L, d


def inverse_kinematics(geom: Geometry, R: np.ndarray) -> np.ndarray:
    """Eq. 2: leg lengths ``d_i = |B_j - A_i|`` in mm, shape (N, 4), for ``R`` (N, 3, 3)."""
    return leg_vectors(geom, R)[2]


def orientation_jacobian(B: np.ndarray, L: np.ndarray, d: np.ndarray) -> np.ndarray:
    """d(lengths)/d(rotation vector), shape (N, 4, 3), for a left perturbation.

    With ``R <- exp([w]) R`` a joint moves by ``w x B``, so leg i changes by
    ``u_i . (w x B_j) = w . (B_j x u_i)``, ``u_i`` the unit leg vector.
    """
    u = L / d[..., None]
    return cross3(B[:, LEG_JOINT, :], u)


# -- sphere intersections (section 3.1) -------------------------------------------------

@dataclass(frozen=True)
class SphereSolution:
    """Intersection of spheres (O, r0), (P, rP), (Q, rQ) on one branch.

    ``X`` (N, 3); ``valid`` (N,) False where no real solution exists (the lengths are
    inconsistent); ``margin`` (N,) the out-of-plane distance over r0: the sub-chain is
    singular where it is below :data:`SINGULAR_MARGIN` (or where O, P, Q are colinear).
    """

    X: np.ndarray
    valid: np.ndarray
    margin: np.ndarray

    @property
    def singular(self) -> np.ndarray:
        singular: np.ndarray = ~self.valid | (self.margin < SINGULAR_MARGIN)
        return singular


def intersect_spheres(P: np.ndarray, Q: np.ndarray, r0: np.ndarray, rP: np.ndarray,
                      rQ: np.ndarray, branch: float | np.ndarray) -> SphereSolution:
    """Intersect the spheres (O, r0), (P, rP), (Q, rQ); keep ``sign(det[P, Q, X]) = branch``.

    From ``|X|^2 = r0^2`` and ``|X - P|^2 = rP^2``: ``P.X = (r0^2 + |P|^2 - rP^2)/2``,
    likewise for Q; so ``X = a P + b Q + g (P x Q)`` with (a, b) from the 2x2 Gram
    system and ``g^2 = (r0^2 - |a P + b Q|^2) / |P x Q|^2``. Broadcasts over leading
    axes; P, Q have shape (..., 3), radii (...,).
    """
    P = np.asarray(P, dtype=float)
    Q = np.asarray(Q, dtype=float)
    r0 = np.asarray(r0, dtype=float)
    P, Q = np.broadcast_arrays(P, Q)
    pp = np.einsum("...i,...i", P, P)
    qq = np.einsum("...i,...i", Q, Q)
    pq = np.einsum("...i,...i", P, Q)
    sp = 0.5 * (r0 ** 2 + pp - np.asarray(rP, dtype=float) ** 2)
    sq = 0.5 * (r0 ** 2 + qq - np.asarray(rQ, dtype=float) ** 2)
    det = pp * qq - pq ** 2                      # = |P x Q|^2
    with np.errstate(divide="ignore", invalid="ignore"):
        a = (sp * qq - sq * pq) / det
        b = (sq * pp - sp * pq) / det
        base = a[..., None] * P + b[..., None] * Q
        n = cross3(P, Q)
        g2 = (r0 ** 2 - np.einsum("...i,...i", base, base)) / det
        valid = np.isfinite(g2) & (g2 >= 0.0)
        g = np.sqrt(np.where(valid, g2, 0.0)) * np.sign(branch)
        X = base + g[..., None] * n
        margin = np.abs(g) * np.sqrt(det) / r0
    margin = np.where(np.isfinite(margin), margin, 0.0)
    return SphereSolution(X=X, valid=valid & (det > 1e-12 * pp * qq), margin=margin)


def sphere_intersection_inverse(X: np.ndarray, P: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """Implicit-function derivative of an intersection point, shape (..., 3, 3).

    With ``G`` the rows ``X, X - P, X - Q``,
    ``dX = inv(G) @ [r0 dr0, (X - P).dP + rP drP, (X - Q).dQ + rQ drQ]``;
    this returns ``inv(G)``. It blows up where the sub-chain is singular.
    """
    G = np.stack(np.broadcast_arrays(X, X - P, X - Q), axis=-2)
    return np.linalg.inv(G)


def branch_of(P: np.ndarray, Q: np.ndarray, X: np.ndarray) -> np.ndarray:
    """The branch a point X is on: ``sign(det[P, Q, X])``, broadcast over poses."""
    out: np.ndarray = np.sign(np.einsum("...i,...i", cross3(P, Q), X))
    return out


def solve_B1_from_legs(geom: Geometry, d1: np.ndarray, d2: np.ndarray,
                       B1_ref: np.ndarray | None = None) -> SphereSolution:
    """B1 from spheres (O, k1), (A1, d1), (A2, d2) on the side of ``B1_ref``.

    Without a reference, the home pose's side (the plane is z = 0 and the end plate
    is above it everywhere in the workspace, so this is always right).
    """
    A1, A2 = geom.A[0], geom.A[1]
    ref = geom.b1 if B1_ref is None else B1_ref
    return intersect_spheres(A1, A2, geom.k[0], d1, d2, branch_of(A1, A2, ref))


def solve_B2_from_legs(geom: Geometry, d3: np.ndarray, d4: np.ndarray,
                       B2_ref: np.ndarray | None = None) -> SphereSolution:
    """B2 from spheres (O, k2), (A3, d3), (A4, d4) on the side of ``B2_ref`` (or home)."""
    A3, A4 = geom.A[2], geom.A[3]
    ref = geom.b2 if B2_ref is None else B2_ref
    return intersect_spheres(A3, A4, geom.k[1], d3, d4, branch_of(A3, A4, ref))


def solve_B1_from_B2(geom: Geometry, B2: np.ndarray, d: np.ndarray, leg: int,
                     B1_ref: np.ndarray) -> SphereSolution:
    """B1 from spheres (O, k1), (A_leg, d), (B2, k3) on the side of ``B1_ref``; leg 1 or 2."""
    A = geom.A[leg - 1]
    return intersect_spheres(A, B2, geom.k[0], d, geom.k[2], branch_of(A, B2, B1_ref))


def solve_B2_from_B1(geom: Geometry, B1: np.ndarray, d: np.ndarray, leg: int,
                     B2_ref: np.ndarray) -> SphereSolution:
    """B2 from spheres (O, k2), (A_leg, d), (B1, k3) on the side of ``B2_ref``; leg 3 or 4."""
    A = geom.A[leg - 1]
    return intersect_spheres(A, B1, geom.k[1], d, geom.k[2], branch_of(A, B1, B2_ref))


def predict_leg(geom: Geometry, lengths: np.ndarray, leg: int,
                B_ref: np.ndarray | None = None
                ) -> tuple[np.ndarray, np.ndarray, SphereSolution, SphereSolution]:
    """Length of ``leg`` (1..4) predicted from the other three (paper section 3.1).

    For leg 3, say: B1 from legs 1 and 2, then ``B2^3`` from (O, k2), (A4, d4),
    (B1, k3); the prediction is ``|B2^3 - A3|``. ``B_ref`` (N, 2, 3) picks the
    branches (default: the forward kinematics of ``lengths``). Returns the predicted
    length (N,), a mask of poses where both sub-chains are regular, and the two
    sphere solutions (first, second) for derivatives.
    """
    d = np.atleast_2d(np.asarray(lengths, dtype=float))
    if B_ref is None:
        B_ref = leg_vectors(geom, forward_kinematics(geom, d).R)[0]
    if leg in (1, 2):
        first = solve_B2_from_legs(geom, d[:, 2], d[:, 3], B_ref[:, 1])
        second = solve_B1_from_B2(geom, first.X, d[:, 2 - leg], 3 - leg, B_ref[:, 0])
    elif leg in (3, 4):
        first = solve_B1_from_legs(geom, d[:, 0], d[:, 1], B_ref[:, 0])
        other = 7 - leg                                   # 3 -> 4, 4 -> 3
        second = solve_B2_from_B1(geom, first.X, d[:, other - 1], other, B_ref[:, 1])
    else:
        raise ValueError(f"leg must be 1..4, got {leg}")
    pred = np.linalg.norm(second.X - geom.A[leg - 1], axis=-1)
    ok = ~first.singular & ~second.singular
    return pred, ok, first, second


# -- forward kinematics -----------------------------------------------------------------

@dataclass(frozen=True)
class ForwardResult:
    """Orientations from leg lengths.

    ``R`` (N, 3, 3); ``residual_mm`` (N, 4) predicted minus measured lengths;
    ``consistency_mm`` (N,) the weighted RMS misfit scaled to mm (the redundant
    sensor's disagreement); ``converged`` (N,); ``iterations``;
    ``length_jacobian`` (N, 4, 3): :func:`orientation_jacobian` at ``R`` (unweighted),
    which the last residual evaluation gives for free.
    """

    R: np.ndarray
    residual_mm: np.ndarray
    consistency_mm: np.ndarray
    converged: np.ndarray
    iterations: int
    length_jacobian: np.ndarray

    @property
    def quaternion(self) -> np.ndarray:
        return to_quaternion(self.R)

    @property
    def zyz_deg(self) -> np.ndarray:
        return to_zyz_deg(self.R)


#: Fewer poses than this: the SVD is quicker than the polar iteration's numpy calls.
_POLAR_MIN = 64


def _triad(geom: Geometry, B1: np.ndarray, B2: np.ndarray) -> np.ndarray:
    """Best rotation taking (b1, b2, b1 x b2) to (B1, B2, B1 x B2): batched Kabsch.

    The rotation is the transposed orthogonal polar factor of ``H = sum src dst^T``
    (:func:`_polar_factor`): ``det H = det(src) det(dst) > 0``, both triads being
    right-handed, so that factor is a rotation. For a few poses, and where ``det H``
    is 0 (B1 parallel to B2) or the iteration does not settle, it comes from the SVD.
    """
    src = np.stack([geom.b1, geom.b2, np.cross(geom.b1, geom.b2) / geom.k[0]])
    dst = np.stack([B1, B2, cross3(B1, B2) / geom.k[0]], axis=1)     # (N, 3, 3)
    H = np.einsum("ki,nkj->nij", src, dst)
    if len(H) < _POLAR_MIN:
        Q, ok = H, np.zeros(len(H), dtype=bool)
    else:
        Q, ok = _polar_factor(H)
    out: np.ndarray = np.ascontiguousarray(Q.transpose(0, 2, 1))
    bad = np.flatnonzero(~ok)
    if bad.size:
        U, _, Vt = np.linalg.svd(H[bad])
        D = np.sign(np.linalg.det(np.einsum("nij,njk->nik", U, Vt)))
        U[:, :, 2] *= D[:, None]
        out[bad] = np.einsum("nij,njk->nki", U, Vt)
    return out


def _polar_factor(H: np.ndarray, max_iter: int = 30) -> tuple[np.ndarray, np.ndarray]:
    """The orthogonal factor ``U V^T`` of ``H = U S V^T`` (N, 3, 3), by the scaled
    Newton iteration ``X <- (g X + X^-T / g) / 2`` (Higham), ``X^-T`` the cofactor
    matrix over the determinant, ``g = |det X|^(-1/3)``: elementwise arithmetic on the
    nine entries (rows of a (9, N) array), where a batched SVD costs a LAPACK call per
    pose (0.6 s for an hour of samples).

    Returns the factor and a mask (N,) of where it holds: ``det H > 0`` and the
    iteration settled to rounding (about eight steps); elsewhere it is unfinished.
    """
    n = len(H)
    out = np.array(H, dtype=float).reshape(n, 9)
    ok = np.zeros(n, dtype=bool)
    active = np.arange(n)
    X = out.T.copy()                                   # (9, n): X[3 i + j] = H[:, i, j]
    for it in range(max_iter):
        a, b, c, d, e, f, g, h, k = X
        cof = np.stack([e * k - f * h, f * g - d * k, d * h - e * g,
                        c * h - b * k, a * k - c * g, b * g - a * h,
                        b * f - c * e, c * d - a * f, a * e - b * d])
        det = a * cof[0] + b * cof[1] + c * cof[2]
        if it == 0 and not (det > 0.0).all():
            good = det > 0.0
            active, X, cof, det = active[good], X[:, good], cof[:, good], det[good]
        if it < 3:
            s = np.abs(det) ** (-1.0 / 3.0)
            nxt = 0.5 * (s * X + cof / (det * s))
        else:
            nxt = 0.5 * (X + cof / det)
        done = np.max(np.abs(nxt - X), axis=0) <= 3e-15
        out[active] = nxt.T
        ok[active[done]] = True
        if done.all():
            break
        active, X = active[~done], nxt[:, ~done]
    return out.reshape(n, 3, 3), ok


def _leg_map(geom: Geometry) -> np.ndarray:
    """``M`` (24, 9) with ``M @ R_rows`` = (B, C), each (3, 4) flattened, for ``R_rows``
    (9, N) the entries of N orientations (row ``3 r + c`` holds ``R[r, c]``): column i
    of B is ``R b_j`` of leg i's joint j, of C ``A_i x B`` (both linear in R, so one
    product gives them for every leg and pose). Kept in ``geom.derived``: building it
    costs about as much as a Gauss-Newton iteration."""
    M = geom.derived.get("leg_rows")
    if M is None:
        b = np.stack([geom.b1, geom.b2])[LEG_JOINT]                 # (4, 3), plate frame
        to_B = np.einsum("km,il->mikl", np.eye(3), b)              # B_m = R_ml b_l
        to_C = np.einsum("mjk,ij,il->mikl", _EPS, geom.A, b)       # C_m = eps_mjk A_j B_k
        M = geom.derived["leg_rows"] = np.ascontiguousarray(
            np.concatenate([to_B, to_C]).reshape(24, 9))
    return M


def _pair_index() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Index arrays for the Gauss-Newton step on (k, N) arrays, N poses in columns.

    ``JTJ``: rows (a, b) of J^T J's six distinct entries ``S00 S01 S02 S11 S12 S22``;
    ``COF``: those entries' (4, 6) positions such that ``T[P] T[Q] - T[R] T[S]`` are
    the six distinct cofactors; ``FULL``: the 3 x 3 matrix (9,) from the six;
    ``PRODUCT``: (2, 27) rows of two flattened 3 x 3 matrices whose products, summed
    in threes, give the matrix product.
    """
    jtj = np.array([[0, 0, 0, 1, 1, 2], [0, 1, 2, 1, 2, 2]])
    # a=S00 b=S01 c=S02 e=S11 f=S12 i=S22: e i - f f, c f - b i, b f - c e, a i - c c,
    # b c - a f, a e - b b
    cof = np.array([[3, 2, 1, 0, 1, 0], [5, 4, 4, 5, 2, 3],
                    [4, 1, 2, 2, 0, 1], [4, 5, 3, 2, 4, 1]])
    full = np.array([0, 1, 2, 1, 3, 4, 2, 4, 5])
    r, c, m = np.meshgrid(np.arange(3), np.arange(3), np.arange(3), indexing="ij")
    product = np.stack([(3 * r + m).ravel(), (3 * m + c).ravel()])
    return jtj, cof, full, product


_JTJ, _COF, _FULL, _PRODUCT = _pair_index()
#: Added to the normal equations' diagonal (of their six entries, see
#: :func:`_pair_index`), so that they are never exactly singular.
_DAMPING = 1e-12 * np.array([1.0, 0.0, 0.0, 1.0, 0.0, 1.0])[:, None]


def _rows_product(P: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """The matrix products ``P Q`` of orientations in rows (9, N) each."""
    terms = (P[_PRODUCT[0]] * Q[_PRODUCT[1]]).reshape(9, 3, -1)
    out: np.ndarray = terms[:, 0] + terms[:, 1] + terms[:, 2]
    return out


def _rotation_rows(step: np.ndarray, t2: np.ndarray) -> np.ndarray:
    """:func:`exp_rotvec` of rotation vectors in rows (3, N), ``t2`` their squared
    norms, as rows (9, N): the matrix of the quaternion (sin(t/2) w / t, cos(t/2))."""
    t = np.sqrt(t2)
    q = np.concatenate([step * (np.sin(0.5 * t) / np.maximum(t, 1e-300)),
                        np.cos(0.5 * t)[None]])
    out: np.ndarray = _MATRIX_Q.T @ (q[:, None] * q[None, :]).reshape(16, -1)
    return out


def _moments_and_lengths(M: np.ndarray, A_cols: np.ndarray, R_rows: np.ndarray
                         ) -> tuple[np.ndarray, np.ndarray]:
    """``C`` (3, 4, N), ``C[:, i]`` = ``A_i x B_j``, and the leg lengths ``d`` (4, N)
    (eq. 2) for orientations in rows (9, N); ``A_cols`` (3, 4, 1) the base joints."""
    X = (M @ R_rows).reshape(2, 3, 4, -1)
    L = X[0] - A_cols                                               # B_j - A_i
    L2 = L * L
    return X[1], np.sqrt(L2[0] + L2[1] + L2[2])


def _gauss_newton_step(M: np.ndarray, A_cols: np.ndarray, R_rows: np.ndarray,
                       w: np.ndarray, wl: np.ndarray) -> np.ndarray:
    """The weighted Gauss-Newton step (3, N) on the rotation vector (left perturbation)
    of orientations in rows (9, N) towards weighted lengths ``wl`` (4, N), ``w`` (4, 1).

    The Jacobian of :func:`orientation_jacobian`: ``B_j x u_i = (A_i x B_j) / d_i``
    (``B_j x B_j = 0``), here as (3, 4, N), weighted. The 3 x 3 normal equations are
    solved by the adjugate over the determinant, on all poses at once: elementwise
    arithmetic on rows, where batched matrix products and ``np.linalg.solve`` cost a
    call per pose.
    """
    C, d = _moments_and_lengths(M, A_cols, R_rows)
    J = C * (w / d)
    Jr = J * (d * w - wl)
    g = Jr[:, 0] + Jr[:, 1] + Jr[:, 2] + Jr[:, 3]                    # J^T r, (3, N)
    out: np.ndarray = -_adjugate_solve(_normal_rows(J), g)
    return out


def _normal_rows(J: np.ndarray) -> np.ndarray:
    """The six distinct entries (6, N) of ``J^T J`` (damped) for J (3, 4, N)."""
    P = J[_JTJ[0]] * J[_JTJ[1]]                                      # (6, 4, N)
    T: np.ndarray = P[:, 0] + P[:, 1] + P[:, 2] + P[:, 3] + _DAMPING
    return T


def _adjugate_solve(T: np.ndarray, g: np.ndarray) -> np.ndarray:
    """``S^-1 g`` for the symmetric 3 x 3 matrices S given by :func:`_normal_rows` (6, N)
    and right-hand sides g (3, N) or (3, n, N): the adjugate over the determinant."""
    G = T[_COF]
    cof = G[0] * G[1] - G[2] * G[3]                                  # (6, N)
    det = T[0] * cof[0] + T[1] * cof[1] + T[2] * cof[2]
    adj = cof[_FULL].reshape((3, 3) + (1,) * (g.ndim - 2) + (-1,)) / det
    x = adj * g[None]
    out: np.ndarray = x[:, 0] + x[:, 1] + x[:, 2]
    return out


def normal_solve(J: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Each pose's least-squares solution ``(J^T J)^-1 J^T B`` (N, 3, n) for J (N, 4, 3),
    B (N, 4, n): the normal equations by :func:`_adjugate_solve`, where
    ``np.linalg.solve`` calls LAPACK once per pose."""
    Jr = J.transpose(2, 1, 0)                                        # (3, 4, N)
    rhs = (Jr[:, :, None, :] * B.transpose(1, 2, 0)[None]).sum(axis=1)   # (3, n, N)
    out: np.ndarray = _adjugate_solve(_normal_rows(Jr), rhs).transpose(2, 0, 1)
    return out


def forward_kinematics(geom: Geometry, lengths: np.ndarray, *,
                       weights: np.ndarray | None = None,
                       R_init: np.ndarray | None = None,
                       max_iter: int = 30, tol: float = 1e-12) -> ForwardResult:
    """Orientations that best explain four leg lengths, by batched Gauss-Newton.

    Minimises ``sum_i w_i^2 (d_i(R) - l_i)^2`` over the three rotation coordinates of
    every pose; ``weights`` (4,) are inverse sensor sigmas (default equal). Starts from
    ``R_init`` or from the sub-chain solutions (legs 1-2 give B1, legs 3-4 give B2);
    where those have no real solution, from the home pose. A pose stops (converged)
    once its squared step is below ``tol``. The poses are columns of (k, N) arrays
    while iterating (see :func:`_gauss_newton_step`).

    Parameters
    ----------
    lengths : ndarray, shape (N, 4)
        Leg lengths in mm.
    """
    d_meas = np.atleast_2d(np.asarray(lengths, dtype=float))
    n = d_meas.shape[0]
    w = np.ones(4) if weights is None else np.asarray(weights, dtype=float)
    if R_init is None:
        s1 = solve_B1_from_legs(geom, d_meas[:, 0], d_meas[:, 1])
        s2 = solve_B2_from_legs(geom, d_meas[:, 2], d_meas[:, 3])
        R = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
        ok = s1.valid & s2.valid
        if ok.any():
            R[ok] = _triad(geom, s1.X[ok], s2.X[ok])
    else:
        R = np.array(R_init, dtype=float).reshape(n, 3, 3)
    M, A_cols, w_col = _leg_map(geom), geom.A.T[:, :, None], w[:, None]
    rows = np.ascontiguousarray(R.reshape(n, 9).T)                    # (9, N)
    converged = np.zeros(n, dtype=bool)
    it = 0
    active = None                   # the poses still iterating; None: all (no copies)
    rows_act, wl_act = rows, (d_meas * w).T
    for it in range(1, max_iter + 1):
        step = _gauss_newton_step(M, A_cols, rows_act, w_col, wl_act)
        step2 = (step * step).sum(axis=0)
        rows_act = _rows_product(_rotation_rows(step, step2), rows_act)
        done = step2 < tol
        if active is None:
            rows, converged = rows_act, done
        else:
            rows[:, active] = rows_act
            converged[active[done]] = True
        if done.all():
            break
        if done.any():
            keep = ~done
            active = np.flatnonzero(keep) if active is None else active[keep]
            rows_act, wl_act = rows_act[:, keep], wl_act[:, keep]
    C, d = _moments_and_lengths(M, A_cols, rows)
    R = np.ascontiguousarray(rows.T).reshape(n, 3, 3)
    C, d = C.transpose(2, 0, 1), d.T                                  # (N, 3, 4), (N, 4)
    res = d - d_meas
    wres = res * w
    scale = np.sqrt(np.mean(w ** -2)) if weights is not None else 1.0
    consistency = np.sqrt(np.einsum("ni,ni->n", wres, wres)) * scale
    # B_j x u_i = (A_i x B_j) / d_i (see _gauss_newton_step), as rows
    return ForwardResult(R=R, residual_mm=res, consistency_mm=consistency,
                         converged=converged, iterations=it,
                         length_jacobian=np.swapaxes(C / d[:, None, :], 1, 2))
