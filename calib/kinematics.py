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
from scipy.spatial.transform import Rotation

from .model import Geometry

__all__ = [
    "LEG_JOINT", "SINGULAR_MARGIN",
    "inverse_kinematics", "leg_vectors", "orientation_jacobian",
    "ForwardResult", "forward_kinematics",
    "SphereSolution", "intersect_spheres", "sphere_intersection_inverse",
    "branch_of", "solve_B1_from_legs", "solve_B2_from_legs", "solve_B1_from_B2", "solve_B2_from_B1",
    "predict_leg", "to_quaternion", "from_quaternion", "to_zyz_deg", "from_zyz_deg",
    "exp_rotvec", "cross3", "to_quaternion_and_zyz_deg",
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


def to_quaternion(R: np.ndarray) -> np.ndarray:
    """Rotation matrices (N, 3, 3) to unit quaternions (N, 4), scalar last, w >= 0."""
    q = Rotation.from_matrix(R).as_quat()
    return q * np.where(q[..., 3:4] < 0, -1.0, 1.0)


def to_quaternion_and_zyz_deg(R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`to_quaternion` and :func:`to_zyz_deg` of the same matrices (N, 3, 3) from
    one conversion (the live path needs both for every sample)."""
    import warnings
    rot = Rotation.from_matrix(R)
    q = rot.as_quat()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)      # beta = 0: see to_zyz_deg
        zyz = rot.as_euler("ZYZ", degrees=True)
    return q * np.where(q[..., 3:4] < 0, -1.0, 1.0), zyz


def from_quaternion(q: np.ndarray) -> np.ndarray:
    """Quaternions (N, 4), scalar last, to rotation matrices (N, 3, 3)."""
    return Rotation.from_quat(q).as_matrix()


def to_zyz_deg(R: np.ndarray) -> np.ndarray:
    """Z-Y-Z Euler angles (alpha, beta, gamma), degrees, shape (N, 3)."""
    import warnings
    with warnings.catch_warnings():
        # At beta = 0 (the home pose) alpha and gamma are not separable; scipy warns
        # and sets gamma = 0, which is the convention we want.
        warnings.simplefilter("ignore", UserWarning)
        return Rotation.from_matrix(R).as_euler("ZYZ", degrees=True)


def from_zyz_deg(angles: np.ndarray) -> np.ndarray:
    """Rotation matrices from Z-Y-Z Euler angles in degrees, shape (N, 3)."""
    return Rotation.from_euler("ZYZ", angles, degrees=True).as_matrix()


def exp_rotvec(w: np.ndarray) -> np.ndarray:
    """Rotation matrices (N, 3, 3) for rotation vectors ``w`` (N, 3), radians.

    Rodrigues' formula ``R = I + a [w]x + b [w]x^2`` with ``a = sin t / t`` and
    ``b = (1 - cos t) / t^2`` (``t = |w|``), both through ``np.sinc``, so exact at
    ``t = 0``; ``[w]x^2 = w w^T - t^2 I``. (What ``scipy``'s ``from_rotvec`` gives,
    without building Rotation objects in every Gauss-Newton step.)
    """
    w = np.asarray(w, dtype=float)
    t2 = np.einsum("...i,...i->...", w, w)
    t = np.sqrt(t2)
    a = np.sinc(t / np.pi)
    b = 0.5 * np.sinc(t / (2 * np.pi)) ** 2
    R = b[..., None, None] * w[..., :, None] * w[..., None, :]
    diag = 1.0 - b * t2
    aw = a[..., None] * w
    R[..., 0, 0] += diag
    R[..., 1, 1] += diag
    R[..., 2, 2] += diag
    R[..., 0, 1] -= aw[..., 2]
    R[..., 1, 0] += aw[..., 2]
    R[..., 0, 2] += aw[..., 1]
    R[..., 2, 0] -= aw[..., 1]
    R[..., 1, 2] -= aw[..., 0]
    R[..., 2, 1] += aw[..., 0]
    return R


# -- inverse kinematics -----------------------------------------------------------------

def leg_vectors(geom: Geometry, R: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Joint positions and leg vectors for orientations ``R`` (N, 3, 3).

    Returns ``B`` (N, 2, 3) (B1, B2 in the base frame), ``L`` (N, 4, 3) the leg
    vectors ``B_j - A_i`` and ``d`` (N, 4) their lengths (eq. 2).
    """
    R = np.asarray(R, dtype=float)
    b = np.stack([geom.b1, geom.b2])                       # (2, 3)
    B = np.einsum("nij,kj->nki", R, b)                    # (N, 2, 3)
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
        return ~self.valid | (self.margin < SINGULAR_MARGIN)


def intersect_spheres(P: np.ndarray, Q: np.ndarray, r0: np.ndarray, rP: np.ndarray,
                      rQ: np.ndarray, branch: float) -> SphereSolution:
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
        n = np.cross(P, Q)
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
    return np.sign(np.einsum("...i,...i", np.cross(P, Q), X))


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
    sensor's disagreement); ``converged`` (N,); ``iterations``.
    """

    R: np.ndarray
    residual_mm: np.ndarray
    consistency_mm: np.ndarray
    converged: np.ndarray
    iterations: int

    @property
    def quaternion(self) -> np.ndarray:
        return to_quaternion(self.R)

    @property
    def zyz_deg(self) -> np.ndarray:
        return to_zyz_deg(self.R)


def _triad(geom: Geometry, B1: np.ndarray, B2: np.ndarray) -> np.ndarray:
    """Best rotation taking (b1, b2, b1 x b2) to (B1, B2, B1 x B2): batched Kabsch."""
    src = np.stack([geom.b1, geom.b2, np.cross(geom.b1, geom.b2) / geom.k[0]])
    dst = np.stack([B1, B2, np.cross(B1, B2) / geom.k[0]], axis=1)     # (N, 3, 3)
    H = np.einsum("ki,nkj->nij", src, dst)
    U, _, Vt = np.linalg.svd(H)
    D = np.sign(np.linalg.det(np.einsum("nij,njk->nik", U, Vt)))
    U[:, :, 2] *= D[:, None]
    return np.einsum("nij,njk->nki", U, Vt)


def forward_kinematics(geom: Geometry, lengths: np.ndarray, *,
                       weights: np.ndarray | None = None,
                       R_init: np.ndarray | None = None,
                       max_iter: int = 30, tol: float = 1e-12) -> ForwardResult:
    """Orientations that best explain four leg lengths, by batched Gauss-Newton.

    Minimises ``sum_i w_i^2 (d_i(R) - l_i)^2`` over the three rotation coordinates of
    every pose; ``weights`` (4,) are inverse sensor sigmas (default equal). Starts from
    ``R_init`` or from the sub-chain solutions (legs 1-2 give B1, legs 3-4 give B2);
    where those have no real solution, from the home pose.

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
    converged = np.zeros(n, dtype=bool)
    it = 0
    active = np.arange(n)
    for it in range(1, max_iter + 1):
        B, L, d = leg_vectors(geom, R[active])
        J = orientation_jacobian(B, L, d) * w[None, :, None]
        r = (d - d_meas[active]) * w
        JtJ = np.einsum("nki,nkj->nij", J, J) + 1e-12 * np.eye(3)
        step = -np.linalg.solve(JtJ, np.einsum("nki,nk->ni", J, r)[..., None])[..., 0]
        R[active] = np.einsum("nij,njk->nik", exp_rotvec(step), R[active])
        done = np.einsum("ni,ni->n", step, step) < tol
        converged[active[done]] = True
        active = active[~done]
        if active.size == 0:
            break
    _, _, d = leg_vectors(geom, R)
    res = d - d_meas
    wres = res * w
    scale = np.sqrt(np.mean(w ** -2)) if weights is not None else 1.0
    consistency = np.sqrt(np.sum(wres ** 2, axis=1)) * scale
    return ForwardResult(R=R, residual_mm=res, consistency_mm=consistency,
                         converged=converged, iterations=it)
