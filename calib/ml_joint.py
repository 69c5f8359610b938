"""The implicit-loop ML problem solved jointly: parameters and every pose's orientation.

An independent cross-check of :func:`calib.ml.fit_ml`, which eliminates the poses by
variable projection. Here the unknowns are the ``n`` parameters and three rotation
coordinates ``w_k`` per pose (``R_k = exp([w_k]) R0_k``, ``R0_k`` the forward
kinematics at the start), the residuals are all ``4 N`` legs in sigma units
(:func:`calib.reduced.leg_residuals`), and ``scipy.optimize.least_squares`` works with the
block-sparse Jacobian (each pose's four rows touch its own three columns and the
parameters). The covariance is the parameter block of ``(J^T J)^-1`` of the whole
problem, not a Schur complement. Meant for small N (the covariance is a dense inverse).
"""

from __future__ import annotations

from typing import Iterable

import numpy as np
from scipy import optimize, sparse

from . import kinematics
from .reduced import leg_residuals
from .observability import scaled_conditioning
from .diagnostics import Diagnostics, JointDetails
from .model import ShoulderModel
from .result import CalibResult
from .sensors import check_counts, counts_to_volts

__all__ = ["fit_ml_joint", "left_jacobian"]

_STATUS = {0: 0, 1: 2, 2: 2, 3: 1, 4: 1}


def left_jacobian(w: np.ndarray) -> np.ndarray:
    """Left Jacobian of SO(3), shape (N, 3, 3): ``exp(w + dw) = exp(J dw) exp(w)``."""
    w = np.atleast_2d(w)
    th = np.linalg.norm(w, axis=1)
    K = np.zeros((len(w), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = w[:, 2], -w[:, 1], w[:, 0]
    small = th < 1e-6
    ths = np.where(small, 1.0, th)
    a = np.where(small, 0.5 - th ** 2 / 24.0, (1.0 - np.cos(ths)) / ths ** 2)
    b = np.where(small, 1.0 / 6.0 - th ** 2 / 120.0, (ths - np.sin(ths)) / ths ** 3)
    out: np.ndarray = np.eye(3) + a[:, None, None] * K + b[:, None, None] * (K @ K)
    return out


def fit_ml_joint(counts: np.ndarray, model: ShoulderModel, names: Iterable[str], *,
                 loss: str = "linear", f_scale: float = 3.0,
                 max_nfev: int = 200) -> CalibResult:
    """Joint ML fit of ``names`` and all orientations (see the module docstring).

    ``loss`` applies per leg residual here (per pose in :func:`calib.ml.fit_ml`), so
    only ``linear`` gives the same estimate as the reduced fit.

    Returns
    -------
    CalibResult
        ``method="ml"``, ``diagnostics.details`` a :class:`~calib.diagnostics.JointDetails`; ``jac`` (4N, n)
        the parameter columns of the joint Jacobian.

    Raises
    ------
    ValueError
        For bad ``counts`` or ``names``.
    """
    names = tuple(names)
    volts = counts_to_volts(check_counts(counts, model), model)
    param = model.parameterization(names)
    N, n = len(volts), len(names)
    S, d0 = model.gains, model.offsets
    R0 = kinematics.forward_kinematics(model.geometry(), volts * S + d0,
                                       weights=1.0 / (S * model.sigma_V)).R

    def unpack(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x, w = z[:n], z[n:].reshape(N, 3)
        return x, np.einsum("nij,njk->nik", kinematics.exp_rotvec(w), R0)

    def fun(z: np.ndarray) -> np.ndarray:
        x, R = unpack(z)
        return leg_residuals(model, param.full(x), volts, R, derivatives=False)[0].ravel()

    rows = np.repeat(np.arange(4 * N), 3)
    cols = (n + 3 * np.repeat(np.arange(N), 4)[:, None] + np.arange(3)).ravel()

    def jac(z: np.ndarray) -> sparse.csr_matrix:
        x, R = unpack(z)
        _, jw, jp = leg_residuals(model, param.full(x), volts, R)
        assert jw is not None and jp is not None
        jw = np.einsum("nkj,nji->nki", jw, left_jacobian(z[n:].reshape(N, 3)))
        Jw = sparse.csr_matrix((jw.ravel(), (rows, cols)), shape=(4 * N, n + 3 * N))
        Jx = sparse.csr_matrix((jp @ param.T).reshape(4 * N, n))
        return sparse.hstack([Jx, Jw[:, n:]], format="csr")

    z0 = np.concatenate([param.x0, np.zeros(3 * N)])
    sol = optimize.least_squares(fun, z0, jac=jac, method="trf", tr_solver="lsmr",
                                 tr_options={"atol": 1e-14, "btol": 1e-14},
                                 loss=loss, f_scale=f_scale, x_scale="jac", xtol=1e-12,
                                 ftol=1e-14, gtol=1e-12, max_nfev=max_nfev)
    J = jac(sol.x).toarray()
    cov = np.linalg.pinv(J.T @ J, hermitian=True)[:n, :n]
    x = sol.x[:n]
    # Conditioning of the parameters with the poses eliminated (as the reduced fit's):
    # a square root of the Schur complement, inv(cov) = L L^T.
    smin, cond, _, _ = scaled_conditioning(np.linalg.cholesky(np.linalg.inv(cov)).T)
    r = sol.fun.reshape(N, 4)
    fitted = param.apply(model, x)
    sig_mm = model.sigma_V * fitted.gains
    return CalibResult(
        method="ml", names=names, x=x, std=np.sqrt(np.diag(cov)), cov=cov, model=fitted,
        status=_STATUS.get(int(sol.status), -1), iterations=int(sol.njev or 0),
        nfev=int(sol.nfev), residual_rms_mm=float(np.sqrt(np.mean(np.sum(r ** 2, axis=1)))
                                                   * np.sqrt(np.mean(sig_mm ** 2))),
        sigma_min=smin, condition=cond, samples=N, poses_used=N, jac=J[:, :n],
        diagnostics=Diagnostics(loss=loss, details=JointDetails(
            formulation="joint", chi2_statistic=float(np.sum(r ** 2)), dof=4 * N - 3 * N - n)))
