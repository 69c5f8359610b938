"""The maximum-likelihood estimator's building block: the reduced (poses eliminated) problem.

For given parameters every pose's orientation is solved by batched Gauss-Newton
(``kinematics.forward_kinematics`` with weights ``1/(S_i sigma_V)``, warm-started); at
that inner optimum the 4-vector of leg residuals (eq. 2 and eq. 3 inverted, in units of
the A/D noise) lies in the left null space of the pose's 4x3 orientation Jacobian,
spanned by the unit vector ``n_k``: one scalar residual ``e_k = n_k . r_k`` per pose,
and exactly ``de_k/dp = n_k^T dr_k/dp`` (:func:`reduced_terms`). The estimator
(:mod:`calib.ml`), the data gates' closure check (:mod:`calib.quality`), the live pose
guide (:mod:`calib.guide`) and the drift statistics (:mod:`calib.drift`) all build on
these terms, so they have a module of their own rather than the estimator's.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from . import kinematics
from .model import GAINS, OFFSETS, PARAMETER_NAMES, Parameterization, ShoulderModel

__all__ = ["ReducedTerms", "reduced_terms", "reduced_jacobian", "leg_residuals",
           "left_null", "I_D0", "I_S", "I_A", "CHUNK", "INNER_ITER"]

I_D0 = np.array([PARAMETER_NAMES.index(n) for n in OFFSETS])
I_S = np.array([PARAMETER_NAMES.index(n) for n in GAINS])
I_A = PARAMETER_NAMES.index("A1x")
_I_K = PARAMETER_NAMES.index("k1")
#: The offsets' and gains' indices: fits of these alone differentiate eq. 3 only.
_SENSOR_PARAMETERS = frozenset(np.r_[I_D0, I_S].tolist())

#: Poses solved and differentiated at once: bounds the memory of a fit on an hour of
#: samples (the full-parameter Jacobian (N, 4, 23) of 72,000 poses is 53 MB), and keeps
#: each step's arrays in the processor's cache (an hour's inner solves take about 40 %
#: less time in blocks of 2048 than at once).
CHUNK = 2048
#: Inner solve: Gauss-Newton steps at most, and the converged step (rad^2). Near a
#: pose's optimum the steps shrink quadratically, so after a step of 1e-6 rad the
#: orientation is within about 1e-12 rad; ``e`` itself is second-order in the
#: orientation's error (the residual is orthogonal to the orientation's directions).
#: Only inconsistent poses (far from the optimum, or wild samples) converge linearly.
INNER_ITER = 25
_INNER_TOL = 1e-12
#: With ``cold_check``, poses whose warm-started misfit exceeds this (sigma units) are
#: also solved from the sub-chains.
_COLD_SIGMA = 3.0


# -- the residual model -------------------------------------------------------------------

def _plate_point_derivatives(k: np.ndarray, frame: np.ndarray) -> np.ndarray:
    """d b_j / d(k1, k2, k3) in the end-plate frame, shape (2, 3, 3) [joint, xyz, k].

    ``b1 = F [k1, 0, 0]``, ``b2 = F [x, y, 0]`` with
    ``x = (k1^2 + k2^2 - k3^2) / (2 k1)``, ``y = sqrt(k2^2 - x^2)`` (model._plate_points).
    """
    k1, k2, k3 = (float(v) for v in k)
    x = (k1 * k1 + k2 * k2 - k3 * k3) / (2.0 * k1)
    y = math.sqrt(k2 * k2 - x * x)
    dx = np.array([1.0 - x / k1, k2 / k1, -k3 / k1])
    dy = (np.array([0.0, k2, 0.0]) - x * dx) / y
    dc = np.zeros((2, 3, 3))
    dc[0, 0, 0] = 1.0
    dc[1, 0] = dx
    dc[1, 1] = dy
    out: np.ndarray = np.einsum("ij,bjk->bik", frame, dc)
    return out


def leg_residuals(model: ShoulderModel, full: np.ndarray, volts: np.ndarray,
                  R: np.ndarray, *, derivatives: bool = True, parameters: bool = True
                  ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Leg residuals in sigma units and their derivatives, for orientations ``R``.

    Parameters
    ----------
    model : ShoulderModel
        Supplies the plate frame and the A/D noise.
    full : ndarray, shape (23,)
        Parameters in :data:`~calib.model.PARAMETER_NAMES` order.
    volts : ndarray, shape (N, 4)
        Measured LVDT voltages.
    R : ndarray, shape (N, 3, 3)
        End-plate orientations.

    Returns
    -------
    r : ndarray, shape (N, 4)
        ``((d_i(R) - d0_i) / S_i - V_i) / sigma_V``.
    jac_w : ndarray, shape (N, 4, 3)
        Derivative with respect to a left rotation-vector perturbation of ``R``.
    jac_p : ndarray, shape (N, 4, 23)
        Derivative with respect to the full parameter vector (None if not
        ``parameters``).
    """
    full = np.asarray(full, dtype=float)
    geom = model.geometry(full)
    sig = model.sigma_V
    S, d0 = full[I_S], full[I_D0]
    B, L, d = kinematics.leg_vectors(geom, R)
    scale = 1.0 / (S * sig)                                   # (4,)
    r = (d - d0) * scale - volts / sig
    if not derivatives:
        return r, None, None
    u = L / d[..., None]                                      # (N, 4, 3)
    jac_w = kinematics.orientation_jacobian(B, L, d) * scale[None, :, None]
    if not parameters:
        return r, jac_w, None
    n = len(r)
    jac_p = np.zeros((n, 4, len(PARAMETER_NAMES)))
    legs = np.arange(4)
    jac_p[:, legs, I_D0] = -scale
    jac_p[:, legs, I_S] = -(d - d0) * scale / S
    for i in range(4):
        jac_p[:, i, I_A + 3 * i:I_A + 3 * i + 3] = -u[:, i] * scale[i]
    # d d_i / d b_j = R^T u_i (b_j in the plate frame), then through the triangle k.
    # (matrix products: einsum takes five to ten times as long for these)
    db = _plate_point_derivatives(geom.k, model.plate_frame)          # (2, 3, 3)
    q = u @ R                                                         # R^T u_i, (N, 4, 3)
    for i in range(4):
        jac_p[:, i, _I_K:_I_K + 3] = (q[:, i] @ db[kinematics.LEG_JOINT[i]]) * scale[i]
    return r, jac_w, jac_p


#: Column i: the other three legs, the rows (a, b, c) of the minor that is n's
#: component i; and each minor's sign.
_MINOR_ROWS = np.array([[1, 0, 0, 0], [2, 2, 1, 1], [3, 3, 3, 2]])
_MINOR_SIGN = np.array([1.0, -1.0, 1.0, -1.0])


def left_null(jac_w: np.ndarray) -> np.ndarray:
    """Unit vectors ``n`` (N, 4) with ``n @ jac_w[k] = 0``: signed 3x3 minors
    ``a . (b x c)``, all four at once."""
    a, b, c = (jac_w[:, rows] for rows in _MINOR_ROWS)                # (N, 4, 3) each
    nvec = np.einsum("nij,nij->ni", a, kinematics.cross3(b, c)) * _MINOR_SIGN
    norm = np.sqrt(np.einsum("ni,ni->n", nvec, nvec))[:, None]
    out: np.ndarray = nvec / np.where(norm > 0.0, norm, 1.0)
    return out


@dataclass(frozen=True)
class ReducedTerms:
    """The reduced (poses eliminated) problem at one parameter vector.

    ``e`` (N,) scalar residual per pose, sigma units; ``jac`` (N, n) its derivative
    with respect to the fitted parameters (None until asked for); ``r`` (N, 4) the leg
    residuals at the inner optimum (``r = e n``); ``nvec`` (N, 4) the unit null
    vectors; ``R`` (N, 3, 3) the inner orientations; ``inner_converged`` (N,);
    ``dw_dx`` (N, 3, n), with ``jac``: how the inner optimum's rotation vector moves
    with ``x`` (to predict the next warm start); ``jac_w`` (N, 4, 3): the leg residuals'
    derivative with respect to the orientation (:func:`leg_residuals`), when known.
    """

    e: np.ndarray
    jac: np.ndarray | None
    r: np.ndarray
    nvec: np.ndarray
    R: np.ndarray
    inner_converged: np.ndarray
    dw_dx: np.ndarray | None = None
    jac_w: np.ndarray | None = None

    def jacobian(self) -> np.ndarray:
        """``jac``, which the caller knows was computed."""
        if self.jac is None:
            raise ValueError("reduced terms computed without their Jacobian")
        return self.jac


def reduced_terms(model: ShoulderModel, param: Parameterization, x: np.ndarray,
                  volts: np.ndarray, R_init: np.ndarray | None = None,
                  *, cold_check: bool = False, with_jac: bool = True,
                  inner_iter: int = INNER_ITER) -> ReducedTerms:
    """Solve every pose's orientation at ``x`` and return the reduced residuals.

    The inner solve starts from ``R_init`` when given, else from the sub-chain
    solutions. With ``cold_check``, poses left more than :data:`_COLD_SIGMA` from
    consistent are solved again from the sub-chains, keeping the better of the two:
    far from the optimum (offsets 20 mm off) a warm start can stay in a pose's
    secondary minimum and lead the outer fit astray. ``with_jac=False`` leaves
    ``jac`` as None (see :func:`reduced_jacobian`). ``inner_iter``: Gauss-Newton
    steps at most per pose. Poses are solved in blocks of :data:`CHUNK` (each pose's
    solve is its own: the blocks change no number).
    """
    if len(volts) > CHUNK:
        parts = [reduced_terms(model, param, x, volts[k:k + CHUNK],
                               None if R_init is None else R_init[k:k + CHUNK],
                               cold_check=cold_check, with_jac=False,
                               inner_iter=inner_iter)
                 for k in range(0, len(volts), CHUNK)]
        whole = ReducedTerms(**{f: np.concatenate([getattr(p, f) for p in parts])
                                for f in ("e", "r", "nvec", "R", "inner_converged",
                                          "jac_w")},
                             jac=None)
        return reduced_jacobian(model, param, x, volts, whole) if with_jac else whole
    full = param.full(x)
    geom = model.geometry(full)
    S, d0 = full[I_S], full[I_D0]
    lengths, w = volts * S + d0, 1.0 / (S * model.sigma_V)
    fk = kinematics.forward_kinematics(geom, lengths, weights=w, R_init=R_init,
                                       max_iter=inner_iter, tol=_INNER_TOL)
    R, converged, res, dd_dw = fk.R, fk.converged, fk.residual_mm, fk.length_jacobian
    if R_init is not None and cold_check:
        misfit = fk.consistency_mm / np.sqrt(np.mean(w ** -2.0))      # sigma units
        redo = np.flatnonzero(~(misfit <= _COLD_SIGMA))
        if redo.size:
            cold = kinematics.forward_kinematics(geom, lengths[redo], weights=w,
                                                 max_iter=inner_iter, tol=_INNER_TOL)
            better = cold.consistency_mm < fk.consistency_mm[redo] - 1e-12
            R, converged, res, dd_dw = R.copy(), converged.copy(), res.copy(), dd_dw.copy()
            for mine, theirs in ((R, cold.R), (converged, cold.converged),
                                 (res, cold.residual_mm), (dd_dw, cold.length_jacobian)):
                mine[redo[better]] = theirs[better]
    # leg_residuals' r and jac_w, from the inner solve's last evaluation
    r = res * w                                   # ((d - d0) / S - V) / sigma_V
    jac_w = dd_dw * w[None, :, None]
    nvec = left_null(jac_w)
    e = np.einsum("nk,nk->n", nvec, r)
    t = ReducedTerms(e=e, jac=None, r=r, nvec=nvec, R=R, inner_converged=converged,
                     jac_w=jac_w)
    return reduced_jacobian(model, param, x, volts, t) if with_jac else t


def reduced_jacobian(model: ShoulderModel, param: Parameterization, x: np.ndarray,
                     volts: np.ndarray, terms: ReducedTerms) -> ReducedTerms:
    """``terms`` with ``jac = n_k^T dr_k/dx`` (N, n) and ``dw_dx`` filled in.

    ``dw_dx = -(Jw^T Jw)^-1 Jw^T dr/dx`` per pose: the first-order move of the inner
    optimum (implicit function theorem, residual curvature neglected). When only
    offsets and gains are fitted (a recalibration), ``dr/dx`` is eq. 3's derivative
    alone, from the residuals and ``terms.jac_w``: no kinematics again.
    """
    n = len(param.names)
    g = np.empty((len(volts), n))
    dw = np.empty((len(volts), 3, n))
    full = param.full(x)
    used = np.flatnonzero(np.any(param.T != 0.0, axis=1))
    sensors = terms.jac_w is not None and _SENSOR_PARAMETERS.issuperset(used.tolist())
    S, sig = full[I_S], model.sigma_V
    for k in range(0, len(volts), CHUNK):
        part = slice(k, k + CHUNK)
        if sensors:
            assert terms.jac_w is not None
            jac_w = terms.jac_w[part]
            # r = ((d - d0)/S - V)/sigma: dr/dd0 = -1/(S sigma), dr/dS = -(r + V/sigma)/S
            jx = (param.T[I_D0] * (-1.0 / (S * sig))[:, None]
                  - ((terms.r[part] + volts[part] / sig) / S)[:, :, None] * param.T[I_S])
        else:
            _, w_part, jac_p = leg_residuals(model, full, volts[part], terms.R[part])
            assert w_part is not None and jac_p is not None
            jac_w, jx = w_part, jac_p @ param.T                          # jx: (c, 4, n)
        g[part] = np.einsum("nk,nkp->np", terms.nvec[part], jx)
        dw[part] = -kinematics.normal_solve(jac_w, jx)
    return dataclasses.replace(terms, jac=g, dw_dx=dw)
