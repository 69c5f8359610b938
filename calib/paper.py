"""The paper's estimator: each LVDT predicted from the other three (section 3.1).

For every pose k and leg i the error (eq. 4) is

    f_i(k) = |B^i_j(k) - A_i|^2 - d_i(k)^2,

where ``B^i_j`` is the joint at the end of leg i, found from the three *other*
legs by two sphere intersections (:func:`calib.kinematics.predict_leg`): the first
sub-chain gives the opposite joint from its two legs, the second gives ``B^i_j``
from it, the remaining leg and the plate triangle. Branches are picked by the
four-sensor forward kinematics at the current parameters (see the kinematics
module). Poses where either sub-chain of any leg is singular, nearly so
(:data:`MIN_MARGIN`), or has no real solution are excluded (and counted).

The Jacobian (eq. 6) is analytic: the implicit-function derivative of each sphere
intersection (:func:`calib.kinematics.sphere_intersection_inverse`) chained from
the second sub-chain back through the first, with respect to the four lengths,
the A coordinates and k1, k2, k3; lengths depend on offsets and gains by eq. 3.
It is computed for the full parameter vector and mapped to the fitted names
through ``Parameterization.T`` (blueprint ties included).

Gauss-Newton with column scaling (eqs. 7-8) minimises ``f^T f`` (eq. 5), with step
halving when a full step does not reduce the cost. A pose that crosses the margin
along a step is dropped and the step recomputed; at convergence, poses usable
again are re-admitted, so the result does not depend on the path from the start.

Uncertainty: the four residuals of a pose share its four noisy lengths and every
LVDT is noisy, so the covariance is the sandwich
``(J^T J)^-1 J^T Sigma_f J (J^T J)^-1`` with ``Sigma_f`` block diagonal,
``Sigma_f(k) = D_k diag(sigma_d^2) D_k^T``, ``D_k = df(k)/dd(k)`` (4 x 4).
The estimator treats the 'other three' lengths as exact (errors in variables),
which biases it at second order in the noise: see ``docs/estimators.md``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Iterable

import numpy as np

from . import kinematics
from .diagnostics import Diagnostics, PaperDetails
from .model import PARAMETER_NAMES, ModelError, Parameterization, ShoulderModel, parse_param_list
from .observability import column_scale, observability_indices, sandwich_covariance
from .result import CalibResult
from .sensors import check_counts, counts_to_volts

__all__ = ["MIN_MARGIN", "PaperEvaluation", "evaluate", "residual_covariance",
           "identification_terms", "pose_jacobian", "fit_paper"]

#: Sub-chains per predicted leg (0-based): (k of the first sphere at O, its two legs),
#: (k of the second sphere at O, its leg). The second sphere pair closes on k3.
_CHAINS = (
    ((1, 2, 3), (0, 1)),      # leg 1: B2 from legs 3, 4; B1 from leg 2 and B2
    ((1, 2, 3), (0, 0)),      # leg 2: B2 from legs 3, 4; B1 from leg 1 and B2
    ((0, 0, 1), (1, 3)),      # leg 3: B1 from legs 1, 2; B2 from leg 4 and B1
    ((0, 0, 1), (1, 2)),      # leg 4: B1 from legs 1, 2; B2 from leg 3 and B1
)

_N_FULL = len(PARAMETER_NAMES)

#: Default ``min_margin`` of the fit. Where a sub-chain's out-of-plane distance h
#: is small, length noise moves it by about ``r sigma_d / h``: below roughly
#: ``sqrt(sigma_d / r)`` (0.04 for the blueprint) eq. 4 is far from linear in the
#: noise, and its large derivatives let a few such poses dominate the unweighted
#: sum of squares. Excluding them costs ~12% of the poses; the value is the
#: measured best for accuracy at 450 and 5,000 samples, with an honest std
#: (docs/estimators.md, bench/bench_calibration.py).
MIN_MARGIN = 0.2

#: Times the fit re-admits poses usable again at a converged solution.
_RESTARTS = 6
#: A trial step that makes more than this fraction of the poses in use unusable is
#: too long: it is halved rather than accepted on the poses that remain.
_MAX_LOST = 0.1

#: Excluded poses listed by index in the diagnostics (all are counted); the list
#: goes into every calibration file.
_LISTED = 100


@dataclass(frozen=True)
class PaperEvaluation:
    """Eq. 4 at one parameter vector, for N poses.

    ``f`` (N, 4) in mm^2; ``error_mm`` (N, 4) predicted minus measured length;
    ``usable`` (N,) poses whose eight sub-chains are all regular; ``jac_full``
    (N, 4, 23) df/d(full parameters) and ``dfdd`` (N, 4, 4) df/d(lengths), zero for
    unusable poses (None unless asked for); ``R`` (N, 3, 3) the forward kinematics
    used for the branches.
    """

    f: np.ndarray
    error_mm: np.ndarray
    usable: np.ndarray
    jac_full: np.ndarray | None
    dfdd: np.ndarray | None

    def jacobian(self) -> np.ndarray:
        """``jac_full``, which the caller knows was computed (``jac=True``)."""
        if self.jac_full is None:
            raise ValueError("the evaluation has no derivatives (evaluate with jac=True)")
        return self.jac_full
    R: np.ndarray


def _lengths(volts: np.ndarray, full: np.ndarray) -> np.ndarray:
    """Eq. 3 with the gains and offsets of a full parameter vector."""
    out: np.ndarray = volts * full[4:8] + full[0:4]
    return out


def evaluate(volts: np.ndarray, model: ShoulderModel, full: np.ndarray, *,
             jac: bool = True, R_init: np.ndarray | None = None,
             min_margin: float = kinematics.SINGULAR_MARGIN) -> PaperEvaluation:
    """Residuals (eq. 4) and, if ``jac``, their analytic derivatives (eq. 6).

    Parameters
    ----------
    volts : ndarray, shape (N, 4)
        LVDT voltages.
    model : ShoulderModel
        Supplies the plate frame and the noise used to weight forward kinematics.
    full : ndarray, shape (23,)
        All parameters, :data:`calib.model.PARAMETER_NAMES` order.
    R_init : ndarray, shape (N, 3, 3), optional
        Start for the forward kinematics that chooses the branches.
    min_margin : float
        Sub-chains whose normalised out-of-plane distance (``SphereSolution.margin``)
        is below this make their pose unusable.

    Raises
    ------
    ModelError
        If k1, k2, k3 do not form a triangle.
    """
    full = np.asarray(full, dtype=float)
    d = _lengths(volts, full)
    geom = model.geometry(full)
    fk = kinematics.forward_kinematics(geom, d, R_init=R_init)
    B_ref = kinematics.leg_vectors(geom, fk.R)[0]
    N = d.shape[0]
    f = np.empty((N, 4))
    err = np.empty((N, 4))
    usable = np.ones(N, dtype=bool)
    sols = []
    for i in range(4):
        pred, ok, first, second = kinematics.predict_leg(geom, d, i + 1, B_ref)
        f[:, i] = pred ** 2 - d[:, i] ** 2
        err[:, i] = pred - d[:, i]
        usable &= ok & (first.margin >= min_margin) & (second.margin >= min_margin)
        sols.append((first.X, second.X))
    f[~usable] = 0.0
    err[~usable] = 0.0
    if not jac:
        return PaperEvaluation(f=f, error_mm=err, usable=usable, jac_full=None, dfdd=None,
                               R=fk.R)
    u = np.flatnonzero(usable)
    du = d[u]
    A, k = geom.A, geom.k
    Jd = np.zeros((u.size, 4, 4))
    JA = np.zeros((u.size, 4, 4, 3))
    Jk = np.zeros((u.size, 4, 3))
    for i, ((kf, a, b), (ks, p)) in enumerate(_CHAINS):
        X1, X2 = sols[i][0][u], sols[i][1][u]
        e2 = 2.0 * (X2 - A[i])
        Jd[:, i, i] -= 2.0 * du[:, i]
        JA[:, i, i] -= e2
        # Second sub-chain: spheres (O, k_s), (A_p, d_p), (X1, k3).
        w2 = np.einsum("nab,na->nb", kinematics.sphere_intersection_inverse(X2, A[p], X1), e2)
        Jk[:, i, ks] += w2[:, 0] * k[ks]
        JA[:, i, p] += w2[:, 1, None] * (X2 - A[p])
        Jd[:, i, p] += w2[:, 1] * du[:, p]
        Jk[:, i, 2] += w2[:, 2] * k[2]
        # ... through X1: spheres (O, k_f), (A_a, d_a), (A_b, d_b).
        c = w2[:, 2, None] * (X2 - X1)
        w1 = np.einsum("nab,na->nb", kinematics.sphere_intersection_inverse(X1, A[a], A[b]), c)
        Jk[:, i, kf] += w1[:, 0] * k[kf]
        JA[:, i, a] += w1[:, 1, None] * (X1 - A[a])
        Jd[:, i, a] += w1[:, 1] * du[:, a]
        JA[:, i, b] += w1[:, 2, None] * (X1 - A[b])
        Jd[:, i, b] += w1[:, 2] * du[:, b]
    jf = np.zeros((N, 4, _N_FULL))
    jf[u, :, 0:4] = Jd
    jf[u, :, 4:8] = Jd * volts[u][:, None, :]
    jf[u, :, 8:20] = JA.reshape(u.size, 4, 12)
    jf[u, :, 20:23] = Jk
    dfdd = np.zeros((N, 4, 4))
    dfdd[u] = Jd
    return PaperEvaluation(f=f, error_mm=err, usable=usable, jac_full=jf, dfdd=dfdd, R=fk.R)


def _noise_mm(model: ShoulderModel, full: np.ndarray) -> np.ndarray:
    """One-sigma length noise per leg (mm) for the gains in ``full``."""
    noise: np.ndarray = model.sigma_V * full[4:8]
    return noise


def residual_covariance(ev: PaperEvaluation, noise_mm: np.ndarray) -> np.ndarray:
    """``Sigma_f(k) = D_k diag(noise^2) D_k^T``, shape (N, 4, 4), mm^4."""
    if ev.dfdd is None:
        raise ValueError("the evaluation has no derivatives (evaluate with jac=True)")
    D = ev.dfdd
    out: np.ndarray = np.einsum("nij,j,nkj->nik", D, np.asarray(noise_mm) ** 2, D)
    return out


def identification_terms(counts: np.ndarray, model: ShoulderModel,
                         names: str | Iterable[str], *, min_margin: float = MIN_MARGIN
                         ) -> tuple[np.ndarray, np.ndarray]:
    """Per-pose eq. 6 blocks and residual covariances at the model's parameters.

    Returns
    -------
    jac : ndarray, shape (N, 4, n)
        df/dx for the fitted ``names`` (mm^2 per parameter unit); zero for poses with
        a (nearly) singular sub-chain, so pose selection never picks them.
    residual_cov : ndarray, shape (N, 4, 4)
        ``Sigma_f`` of each pose from the model's sensor noise (mm^4).
    """
    names = parse_param_list(names)
    param = model.parameterization(names)
    volts = counts_to_volts(check_counts(counts, model), model)
    full = param.full(param.x0)
    ev = evaluate(volts, model, full, jac=True, min_margin=min_margin)
    return ev.jac_full @ param.T, residual_covariance(ev, _noise_mm(model, full))


def pose_jacobian(counts: np.ndarray, model: ShoulderModel,
                  names: str | Iterable[str], *, min_margin: float = MIN_MARGIN) -> np.ndarray:
    """Per-pose blocks of the eq. 6 Jacobian at the model's parameters, (N, 4, n).

    For pose selection (:func:`calib.poses.select_poses`); see
    :func:`identification_terms`.
    """
    return identification_terms(counts, model, names, min_margin=min_margin)[0]


def _result(status: int, param: Parameterization, model: ShoulderModel, x: np.ndarray,
            ev: PaperEvaluation | None, u: np.ndarray | None, it: int, nfev: int,
            samples: int, extra: PaperDetails,
            excluded: tuple[int, ...] | None = None) -> CalibResult:
    n = len(param.names)
    fitted = param.apply(model, x)
    if ev is None or u is None or u.sum() == 0:
        return CalibResult(method="paper", names=param.names, x=x, std=np.full(n, np.inf),
                           cov=np.full((n, n), np.nan), model=fitted, status=status,
                           iterations=it, nfev=nfev, residual_rms_mm=float("nan"),
                           sigma_min=0.0, condition=float("inf"), samples=samples,
                           poses_used=0, diagnostics=Diagnostics(
                               excluded_indices=excluded, details=extra))
    blocks = ev.jacobian()[u] @ param.T                      # (m, 4, n)
    J = blocks.reshape(-1, n)
    full = param.full(x)
    Sigma = residual_covariance(ev, _noise_mm(model, full))[u]
    cov = sandwich_covariance(blocks, Sigma)
    obs = observability_indices(J)
    f = ev.f[u].ravel()
    dof = max(f.size - n, 1)
    Jh, h = column_scale(J)
    with np.errstate(divide="ignore", invalid="ignore"):
        plain = np.linalg.pinv(Jh.T @ Jh) * np.outer(h, h) * (f @ f / dof)
    extra = dataclasses.replace(
        extra, covariance="sandwich",
        std_gauss_newton=tuple(float(v) for v in np.sqrt(np.abs(np.diag(plain)))),
        cost_mm4=float(f @ f), borm_menq=float(obs.borm_menq),
        noise_amplification=float(obs.noise_amplification),
        noise_mm=tuple(float(v) for v in _noise_mm(model, full)))
    return CalibResult(
        method="paper", names=param.names, x=x, std=np.sqrt(np.diag(cov)), cov=cov,
        model=fitted, status=status, iterations=it, nfev=nfev,
        residual_rms_mm=float(np.sqrt(np.mean(ev.error_mm[u] ** 2))),
        sigma_min=obs.sigma_min, condition=obs.condition, samples=samples,
        poses_used=int(u.sum()), jac=J,
        diagnostics=Diagnostics(excluded_indices=excluded, details=extra))


def fit_paper(counts: np.ndarray, model: ShoulderModel, names: str | Iterable[str], *,
              max_iter: int = 100, xtol: float = 1e-9, ftol: float = 1e-12,
              max_halvings: int = 10, max_condition: float = 1e7,
              min_margin: float = MIN_MARGIN, loss: str = "linear") -> CalibResult:
    """Identify ``names`` from raw counts by the paper's method (eqs. 4-8).

    Parameters
    ----------
    counts : ndarray, shape (N, 4)
        Raw A/D counts, one row per pose.
    model : ShoulderModel
        Starting values; parameters not in ``names`` stay at the model's values.
    names : str or iterable of str
        Parameter names or groups (``"offsets,geometry"``).
    max_iter : int
        Gauss-Newton iterations at most.
    xtol : float
        Converged (status 1) when ``|dx| <= xtol * (xtol + |x|)``.
    ftol : float
        Converged (status 2) when the cost falls by less than ``ftol`` (relative).
    max_halvings : int
        Step halvings tried before the fit is declared diverging (status -1).
    max_condition : float
        A solution whose scaled Jacobian has a larger condition number (eq. 14) is
        reported as ill-conditioned (status -2).
    min_margin : float
        Poses with a sub-chain closer to singular than this (normalised out-of-plane
        distance, see :data:`MIN_MARGIN`) are excluded.
    loss : {"linear"}
        The paper's method is plain least squares (eq. 5).

    Returns
    -------
    CalibResult
        ``diagnostics`` holds ``excluded_poses`` (poses with a nearly singular
        sub-chain at the solution, or dropped on the way; the first 100 by index in
        ``excluded_indices``), ``restarts``, the classic Gauss-Newton std for
        comparison, the cost and the noise used for the covariance.

    Raises
    ------
    ValueError
        For bad shapes, names or options.
    """
    names = parse_param_list(names)
    if loss != "linear":
        raise ValueError(f"loss={loss!r}: the paper's method is plain least squares")
    c = check_counts(counts, model)
    if not (isinstance(max_iter, int) and max_iter >= 1):
        raise ValueError(f"max_iter must be a positive integer, got {max_iter!r}")
    for key, val in (("xtol", xtol), ("ftol", ftol), ("max_condition", max_condition),
                     ("min_margin", min_margin)):
        if not (isinstance(val, (int, float)) and val > 0):
            raise ValueError(f"{key} must be a positive number, got {val!r}")
    param = model.parameterization(names)
    n = len(names)
    volts = counts_to_volts(c, model)
    x = param.x0.copy()
    nfev = 1
    try:
        ev = evaluate(volts, model, param.full(x), min_margin=min_margin)
    except ModelError as exc:
        return _result(-1, param, model, x, None, None, 0, nfev, len(c),
                       PaperDetails(error=str(exc)))
    # Poses in use (u): one that becomes unusable along a step is dropped and the step
    # recomputed without it, so costs are always compared on one pose set and the
    # iteration cannot cycle. At a converged solution, poses dropped on the way that
    # are usable again (many, from a far start) are re-admitted, so the fit does not
    # depend on the path; a re-admitted pose that drops out again stays out.
    u = ev.usable.copy()
    readmitted = np.zeros_like(u)
    banned = np.zeros_like(u)
    status, it, restarts = 0, 0, 0
    for it in range(1, max_iter + 1):
        if u.sum() < n:
            status = -3
            break
        J = (ev.jacobian()[u] @ param.T).reshape(-1, n)
        f = ev.f[u].ravel()
        Jh, h = column_scale(J)
        dxh = np.linalg.lstsq(Jh, -f, rcond=None)[0]
        dx = h * dxh
        cost = float(f @ f)
        predicted = cost - float(np.sum((f + Jh @ dxh) ** 2))
        if np.linalg.norm(dx) <= xtol * (xtol + np.linalg.norm(x)):
            status = 1
        elif predicted <= ftol * cost:
            status = 2                 # the linear model promises no further reduction
        else:
            t, accepted, lost = 1.0, None, None
            for _ in range(max_halvings + 1):
                try:
                    trial = evaluate(volts, model, param.full(x + t * dx), R_init=ev.R,
                                     min_margin=min_margin)
                except ModelError:
                    trial = None
                nfev += 1
                gone = u if trial is None else u & ~trial.usable
                if trial is not None and gone.sum() <= _MAX_LOST * u.sum():  # else: too long
                    keep = u & ~gone
                    old = float(np.sum(ev.f[keep] ** 2))
                    new = float(np.sum(trial.f[keep] ** 2))
                    if new <= old:
                        accepted = (trial, keep, old, new)
                        break
                    if gone.any():     # a pose crossing the margin spoils the step
                        lost = gone
                        break
                t *= 0.5
            if lost is not None:
                u &= ~lost
                banned |= lost & readmitted
                continue
            if accepted is None:
                status = -1
                break
            step = t * dx
            x = x + step
            ev, keep, old, new = accepted
            banned |= u & ~keep & readmitted
            u = keep
            if np.linalg.norm(step) <= xtol * (xtol + np.linalg.norm(x)):
                status = 1
            elif old - new <= ftol * old:
                status = 2
        if status > 0:
            regain = ev.usable & ~u & ~banned
            if restarts < _RESTARTS and regain.any():
                u |= regain
                readmitted |= regain
                restarts += 1
                status = 0
                continue
            break
    result_status = status
    if status > 0:
        obs = observability_indices((ev.jacobian()[u] @ param.T).reshape(-1, n))
        if not obs.condition <= max_condition:
            result_status = -2
    excluded = np.flatnonzero(~u)
    return _result(result_status, param, model, x, ev, u, it, nfev, len(c),
                   PaperDetails(excluded_poses=int(excluded.size), restarts=restarts),
                   excluded=tuple(int(i) for i in excluded[:_LISTED]))
