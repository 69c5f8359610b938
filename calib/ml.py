"""Maximum-likelihood (implicit-loop) calibration, its Cramer-Rao bound and its tests.

The paper (Nahvi, Hollerbach, Hayward 1994, eq. 4) predicts each LVDT from the other
three as if those were exact. Every LVDT is noisy, so here, as in the implicit-loop
formulation of Wampler, Hollerbach and Arai (1995), the orientation ``R_k`` of every
pose is an unknown next to the parameters ``p``, and all four legs are residuals:

    r_ki = (V_pred_ki - V_ki) / sigma_V,   V_pred_ki = (d_i(R_k, p) - d0_i) / S_i

with ``d_i`` from inverse kinematics (eq. 2) and eq. 3 inverted. The A/D noise is in
volts, so this is the exact Gaussian likelihood even when the gains ``S_i`` are fitted
(in mm it reads ``(d_i - d_meas_ki) / (S_i sigma_V)``, ``d_meas`` from eq. 3).

Variable projection: for given ``p`` every pose's three orientation coordinates are
solved by batched Gauss-Newton (``kinematics.forward_kinematics`` with weights
``1/(S_i sigma_V)``, warm-started). At that inner optimum the 4-vector ``r_k`` lies in
the left null space of the pose's 4x3 orientation Jacobian, spanned by the unit vector
``n_k``, so ``r_k = e_k n_k`` with ``e_k = n_k . r_k``, and exactly
``de_k/dp = n_k^T dr_k/dp`` (the orientation terms vanish). The fit is a least-squares
problem in ``m`` scalar residuals and ``n`` parameters, and ``(J^T J)^-1`` of that
reduced Jacobian is the parameters' covariance with the poses eliminated (the Schur
complement of the joint problem). :mod:`calib.ml_joint` solves the joint problem
(parameters plus three coordinates per pose) as an independent cross-check.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from dataclasses import dataclass
from typing import Any, Iterable, Sequence

import numpy as np
from scipy import optimize, special

from . import kinematics
from .model import (GAINS, OFFSETS, PARAMETER_NAMES, Parameterization, ShoulderModel,
                    parse_param_list)
from .diagnostics import (Cause, Chi2Test, Diagnostics, Flagged, GainTwin, GeometryTest,
                          Identifiability, MLDetails, SensorTest, SerialCorrelation,
                          StartOutcome, Starts)
from .result import STATUS_MESSAGES, CalibResult
from .estimators import LOSSES
from .gates import FLAG_SIGMA
from .observability import scaled_conditioning
from .reduced import (CHUNK, I_A, I_D0, I_S, INNER_ITER, ReducedTerms, leg_residuals,
                      left_null, reduced_jacobian, reduced_terms)
from .sensors import check_counts, counts_to_volts

__all__ = ["fit_ml", "diagnose", "gain_twins", "serial_covariance", "pose_jacobian",
           "identification_terms", "cramer_rao", "SERIAL_ALPHA"]

#: One-sided significance of the residuals' lag-1 autocorrelation test: below it the
#: residuals are taken as independent and the covariance is ``(J^T J)^-1``.
SERIAL_ALPHA = 1e-3
#: The bandwidth's AR(1) coefficient is capped here (0.95: about 40 samples of memory),
#: which bounds the lags summed at 72,000 poses to a few hundred.
_SERIAL_RHO_MAX = 0.95


# -- chi-square tails (scipy.special: scipy.stats costs more to import than the fit) ----------

def _chi2_999(dof: int) -> float:
    """The 99.9 % point of chi2(dof)."""
    return float(special.chdtri(dof, 1e-3))


def _chi2_logsf(stat: float, dof: int) -> float:
    """``log P(chi2(dof) > stat)``, also where the tail underflows to 0 (then the
    leading term of the upper incomplete gamma function's asymptotic series)."""
    p = float(special.chdtrc(dof, stat))
    if p > 0.0:
        return math.log(p)
    a, x = dof / 2.0, stat / 2.0
    return float((a - 1.0) * math.log(x) - x - special.gammaln(a))


# -- the fit ----------------------------------------------------------------------------------

_LSQ_STATUS = {0: 0, 1: 2, 2: 2, 3: 1, 4: 1}
_LSQ_MESSAGE = {1: "converged: the gradient fell below the tolerance"}


@dataclass
class _Run:
    """One start's outcome."""

    x0: np.ndarray
    x: np.ndarray
    cost: float
    lsq_status: int
    nfev: int
    njev: int
    terms: ReducedTerms


class _Problem:
    """Residual and Jacobian callbacks for least_squares, sharing one inner solve.

    Warm starts every inner solve from the orientations of the best point so far
    (moved to first order by the parameter step once its Jacobian is known), so that a
    rejected trial step cannot drag the poses onto another branch.
    """

    def __init__(self, model: ShoulderModel, param: Parameterization, volts: np.ndarray,
                 cold_check: bool, R0: np.ndarray | None,
                 known: tuple[np.ndarray, ReducedTerms] | None = None,
                 inner_iter: int = INNER_ITER):
        self.model, self.param, self.volts = model, param, volts
        self.cold_check, self.inner_iter = cold_check, inner_iter
        self.R_best = R0
        self.cost_best = math.inf
        self._best: tuple[np.ndarray, ReducedTerms] | None = None
        self._last: tuple[np.ndarray, ReducedTerms] | None = None
        if known is not None:
            self._keep(known[0].copy(), known[1])

    def _warm_start(self, x: np.ndarray) -> np.ndarray | None:
        """The best point's orientations, moved to first order towards ``x``."""
        if self._best is None or self._best[1].dw_dx is None:
            return self.R_best
        xb, tb = self._best
        w = tb.dw_dx @ (x - xb)
        out = np.empty_like(tb.R)
        for k in range(0, len(w), CHUNK):          # in blocks: the arrays stay in cache
            out[k:k + CHUNK] = kinematics.exp_rotvec(w[k:k + CHUNK]) @ tb.R[k:k + CHUNK]
        return out

    def terms(self, x: np.ndarray, with_jac: bool = True) -> ReducedTerms:
        """The terms at ``x``: those of the last or the best point when ``x`` is one of
        them (least_squares ends at its best point, often not its last trial)."""
        hit = next((k for k in (self._last, self._best)
                    if k is not None and np.array_equal(k[0], x)), None)
        if hit is not None:
            t = hit[1]
            if with_jac and t.jac is None:
                with np.errstate(invalid="ignore", divide="ignore"):
                    t = reduced_jacobian(self.model, self.param, x, self.volts, t)
                entry = (hit[0], t)
                if self._last is not None and np.array_equal(self._last[0], x):
                    self._last = entry
                if self._best is not None and np.array_equal(self._best[0], x):
                    self._best = entry
            return t
        with np.errstate(invalid="ignore", divide="ignore"):
            t = reduced_terms(self.model, self.param, x, self.volts, self._warm_start(x),
                              cold_check=self.cold_check, with_jac=with_jac,
                              inner_iter=self.inner_iter)
        self._keep(x.copy(), t)
        return t

    def _keep(self, x: np.ndarray, t: ReducedTerms) -> None:
        """Remember the terms at ``x`` (the last point), and as the best if they are."""
        self._last = (x, t)
        cost = float(np.dot(t.e, t.e))
        if np.isfinite(cost) and cost < self.cost_best:
            self.cost_best, self.R_best = cost, t.R
            self._best = self._last

    def fun(self, x: np.ndarray) -> np.ndarray:
        e = self.terms(x, with_jac=False).e
        return np.where(np.isfinite(e), e, 1e6)

    def jac(self, x: np.ndarray) -> np.ndarray:
        g = self.terms(x).jacobian()
        return np.where(np.isfinite(g), g, 0.0)


def _solve(model: ShoulderModel, param: Parameterization, volts: np.ndarray, x0: np.ndarray,
           loss: str, f_scale: float, max_nfev: int, *, cold_check: bool,
           x0_report: np.ndarray | None = None, before: _Run | None = None,
           R0: np.ndarray | None = None, known: ReducedTerms | None = None,
           tol: float = 1e-10, inner_iter: int = INNER_ITER) -> _Run:
    """One least-squares run from ``x0`` (orientations from ``R0`` if given, else from
    the sub-chains); ``before`` (an earlier stage) adds its evaluation counts;
    ``known``: the terms at ``x0`` on these poses, already solved (not solved again);
    ``tol``: least_squares' xtol and gtol (ftol 1e-2 of it); ``inner_iter``: each
    pose's Gauss-Newton steps at most."""
    prob = _Problem(model, param, volts, cold_check, R0,
                    None if known is None else (x0, known), inner_iter)
    try:
        sol = optimize.least_squares(prob.fun, x0, jac=prob.jac, method="trf", loss=loss,
                                     f_scale=f_scale, x_scale="jac", xtol=tol,
                                     ftol=1e-2 * tol, gtol=tol, max_nfev=max_nfev)
        x, status, nfev, njev = sol.x, int(sol.status), int(sol.nfev), int(sol.njev or 0)
    except (ValueError, np.linalg.LinAlgError, FloatingPointError):
        # A start so far off that the model itself breaks (k not a triangle).
        x, status, nfev, njev = x0.copy(), -1, 0, 0
    try:
        terms = prob.terms(x)
    except ValueError:
        terms = None
    if terms is None or not np.all(np.isfinite(terms.e)):
        status = -1
        if terms is None:
            n = len(volts)
            nan = np.full(n, np.nan)
            terms = ReducedTerms(e=nan, jac=np.full((n, len(x)), np.nan),
                                 r=np.full((n, 4), np.nan), nvec=np.full((n, 4), np.nan),
                                 R=np.broadcast_to(np.eye(3), (n, 3, 3)).copy(),
                                 inner_converged=np.zeros(n, bool))
    if before is not None:
        nfev, njev = nfev + before.nfev, njev + before.njev
    return _Run(x0=x0 if x0_report is None else x0_report, x=x,
                cost=_robust_cost(terms.e, loss, f_scale), lsq_status=status, nfev=nfev,
                njev=njev, terms=terms)


def _robust_cost(e: np.ndarray, loss: str, c: float) -> float:
    if not np.all(np.isfinite(e)):
        return math.inf
    z = (e / c) ** 2
    if loss == "linear":
        rho = z
    elif loss == "soft_l1":
        rho = 2.0 * (np.sqrt(1.0 + z) - 1.0)
    else:
        rho = np.where(z <= 1.0, z, 2.0 * np.sqrt(z) - 1.0)
    return float(0.5 * c * c * np.sum(rho))


def _start_points(param: Parameterization, starts: int,
                  offset_spread_mm: float, gain_spread: float, seed: int) -> list[np.ndarray]:
    """The model's own values first, then ``starts - 1`` deterministic perturbations.

    Perturbations move offsets by up to ``offset_spread_mm`` and gains by up to
    ``gain_spread`` (relative), as a technician's uncertainty after a repair would.
    """
    x0 = param.x0
    out = [x0.copy()]
    rng = np.random.default_rng(seed)
    for _ in range(max(starts, 1) - 1):
        x = x0.copy()
        for j, n in enumerate(param.names):
            if n in OFFSETS:
                x[j] += rng.uniform(-offset_spread_mm, offset_spread_mm)
            elif n in GAINS:
                x[j] *= 1.0 + rng.uniform(-gain_spread, gain_spread)
        out.append(x)
    return out


#: The screening's first stage: evenly spaced poses of the screening set, at least this
#: many and this many per parameter (a start's first steps, far from any optimum, cost
#: the most; its end is then refined on the whole screening set).
_FIRST_POSES = 60
_FIRST_PER_PARAM = 15
#: The first stage's tolerances (least_squares' xtol and gtol; ftol 1e-2 of it) and
#: inner Gauss-Newton steps: its ends only have to be in their optimum's basin, the
#: refinement polishes them. (Consistent poses converge in a few steps; far from an
#: optimum a few inconsistent ones converge linearly and would take all 25.)
_FIRST_TOL = 1e-6
_FIRST_INNER_ITER = 12
#: Two first-stage ends closer than this (in sigma of that stage's best fit, every
#: parameter) are one optimum: it is refined once, for both starts.
_SAME_END_SIGMA = 1e-3


def _screen(model: ShoulderModel, param: Parameterization, volts: np.ndarray,
            starts: Sequence[np.ndarray], f_scale: float, max_nfev: int,
            first_poses: int) -> list[_Run]:
    """Every start by plain least squares on the screening poses ``volts``.

    With more poses than ``first_poses``, in two stages: each start on that many evenly
    spaced poses, then each distinct end refined on all of them (a start whose end is
    another's shares that one's refinement, counts included). The outcome is each
    start's optimum on the screening poses, as if run there alone, at the cost of
    about one start: the far-off first steps, where every pose's inner solve needs its
    25 steps and a cold check, are taken on few poses.
    """
    if len(volts) <= first_poses:
        return [_solve(model, param, volts, x0, "linear", f_scale, max_nfev, cold_check=True)
                for x0 in starts]
    first = _subsample(len(volts), first_poses)
    coarse = [_solve(model, param, volts[first], x0, "linear", f_scale, max_nfev,
                     cold_check=True, tol=_FIRST_TOL, inner_iter=_FIRST_INNER_ITER)
              for x0 in starts]
    scale = _end_scale(min(coarse, key=lambda r: r.cost))
    refined: list[tuple[np.ndarray, _Run]] = []
    out = []
    for x0, c in zip(starts, coarse):
        same = next((r for end, r in refined
                     if np.all(np.abs(end - c.x) <= _SAME_END_SIGMA * scale)), None)
        if same is None or c.lsq_status <= 0:
            same = _solve(model, param, volts, c.x, "linear", f_scale, max_nfev,
                          cold_check=True, x0_report=x0, before=c)
            if c.lsq_status > 0:
                refined.append((c.x, same))
        out.append(dataclasses.replace(same, x0=x0))
    return out


def _end_scale(run: _Run) -> np.ndarray:
    """1-sigma of each parameter at a run's end (its Jacobian's), 0 where unknown."""
    jac = run.terms.jac
    if jac is None or not np.all(np.isfinite(jac)):
        return np.zeros(len(run.x))
    with np.errstate(invalid="ignore", divide="ignore"):
        cov = np.linalg.pinv(jac.T @ jac, hermitian=True)
    std: np.ndarray = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    return std


def _subsample(n: int, size: int) -> np.ndarray:
    """Evenly spaced indices (over the session's time) for a cheap first pass."""
    if n <= size:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, size).round().astype(int))


def fit_ml(counts: np.ndarray, model: ShoulderModel, names: str | Iterable[str], *,
           loss: str = "linear", f_scale: float = 3.0, flag_sigma: float = FLAG_SIGMA,
           starts: int = 4, start_offset_mm: float = 20.0, start_gain: float = 0.02,
           screen_poses: int = 600, max_nfev: int = 100, chi2_alpha: float = 1e-3,
           seed: int = 0) -> CalibResult:
    """Maximum-likelihood calibration from raw counts (implicit loops, poses eliminated).

    Parameters
    ----------
    counts : ndarray, shape (N, 4)
        Raw A/D counts, one row per pose (sample).
    model : ShoulderModel
        The start point and the fixed parameters (and the A/D noise, which weights
        every leg: ``sigma_i = S_i sigma_V``, ``model.noise_mm``).
    names : str or iterable of str
        Spec names of the parameters to fit, or a list with groups such as
        ``"offsets,geometry"`` (blueprint ties via ``model.parameterization``).
    loss : {"linear", "soft_l1", "huber"}
        Per-pose loss on ``e_k`` (sigma units); ``linear`` is the plain ML estimate on
        every pose. A robust loss finds the outliers; poses beyond ``flag_sigma`` are
        then rejected and the rest refitted by plain ML (``poses_used`` counts them).
    f_scale : float
        Where a robust loss bends, in sigma units.
    flag_sigma : float
        Poses with ``|e_k|`` above this (sigma units) are reported as flagged and left
        out of the chi-square test (and rejected, with a robust loss).
    starts : int
        Number of starts: the model's values, then perturbations of offsets by up to
        ``start_offset_mm`` and gains by ``start_gain`` (relative). They are screened
        on at most ``screen_poses`` evenly spaced poses (first on fewer, see
        :func:`_screen`); the best is refined on all poses. Starts that end at
        different optima are reported.
    start_offset_mm, start_gain : float
        Spread of the start perturbations (mm; relative).
    screen_poses : int
        Poses (evenly spaced in time) on which the starts are compared.
    max_nfev : int
        Outer evaluations allowed per start.
    chi2_alpha : float
        Significance of the chi-square, per-sensor and serial-correlation tests.
    seed : int
        Seed of the start perturbations (the fit is deterministic).

    Returns
    -------
    CalibResult
        ``method="ml"``; ``jac`` (N, n) the reduced identification Jacobian (sigma
        units per parameter unit), ``cov`` with the poses eliminated (the Cramer-Rao
        bound ``(J^T J)^-1``, or, when the residuals are significantly correlated in
        time, the sandwich of :func:`serial_covariance`; ``diagnostics.serial`` says
        which); ``residual_rms_mm`` the RMS over poses of ``|e_k|`` times the RMS leg sigma
        (the redundant-sensor disagreement, about ``noise_mm`` for a good model).
        ``diagnostics`` holds the chi-square test, per-sensor tests, flagged samples,
        the starts, correlations and identifiability (see :func:`diagnose`).

    Raises
    ------
    ValueError
        For bad ``counts``, ``names``, ``loss`` or option values.
    """
    names = parse_param_list(names) if isinstance(names, str) else tuple(names)
    if loss not in LOSSES:
        raise ValueError(f"loss: expected one of {', '.join(LOSSES)}, got {loss!r}")
    for key, val in (("f_scale", f_scale), ("flag_sigma", flag_sigma)):
        if not (math.isfinite(val) and val > 0):
            raise ValueError(f"{key}: expected a positive number, got {val!r}")
    if not 0 < chi2_alpha < 1:
        raise ValueError(f"chi2_alpha: expected a number in (0, 1), got {chi2_alpha!r}")
    if starts < 1:
        raise ValueError(f"starts: expected at least 1, got {starts!r}")
    volts = counts_to_volts(check_counts(counts, model), model)
    param = model.parameterization(names)
    m, n = len(volts), len(names)
    if m <= n:
        return _too_few(model, param, m, loss)

    # Screening: every start on an evenly spaced subset by plain least squares (which has
    # the wider basin), the best on all poses; a robust loss then starts from the best.
    sub = _subsample(m, screen_poses)
    runs = _screen(model, param, volts[sub], _start_points(param, starts, start_offset_mm,
                                                            start_gain, seed),
                   f_scale, max_nfev, first_poses=max(_FIRST_POSES, _FIRST_PER_PARAM * n))
    best = _pick(runs, param.x0)
    start_report = _compare_starts(runs, best, param)
    keep = np.ones(m, dtype=bool)
    if loss == "linear":
        final = best if len(sub) == m else _solve(model, param, volts, best.x, loss, f_scale,
                                                  max_nfev, cold_check=False, before=best)
    else:
        # The robust solution is close enough to flag outliers on all poses; the
        # rejection then refits the clean ones (the plain fit already is that refit
        # when it was on every pose and nothing is flagged).
        start = _solve(model, param, volts[sub], best.x, loss, f_scale, max_nfev,
                       cold_check=True, before=best, known=best.terms)
        if len(sub) < m:
            with np.errstate(invalid="ignore", divide="ignore"):
                start = dataclasses.replace(
                    start, terms=reduced_terms(model, param, start.x, volts, with_jac=False))
        final, keep = _reject(model, param, volts, start, flag_sigma, f_scale, max_nfev,
                              plain=best if len(sub) == m else None)
    return _result(model, param, volts, final, keep, loss, f_scale, flag_sigma, chi2_alpha,
                   start_report, screened_on=len(sub))


def _reject(model: ShoulderModel, param: Parameterization, volts: np.ndarray, run: _Run,
            flag_sigma: float, f_scale: float, max_nfev: int,
            plain: _Run | None = None) -> tuple[_Run, np.ndarray]:
    """After a robust fit: drop poses beyond ``flag_sigma``, refit by plain ML, repeat.

    A bounded-influence loss still lets every outlier pull by about ``f_scale``; the
    rejection removes that bias and leaves the ML estimate (and its covariance) of the
    clean poses. Stops when the flagged set no longer changes (three rounds at most).
    """
    keep = np.abs(run.terms.e) <= flag_sigma
    if plain is not None and keep.all():
        return dataclasses.replace(plain, nfev=run.nfev, njev=run.njev), keep
    for _ in range(3):
        if keep.sum() <= len(run.x):
            break
        inl = _solve(model, param, volts[keep], run.x, "linear", f_scale, max_nfev,
                     cold_check=False, before=run, R0=run.terms.R[keep],
                     known=_subset(run.terms, keep))
        if keep.all():
            terms = inl.terms               # already every pose's, with its Jacobian
        else:
            with np.errstate(invalid="ignore", divide="ignore"):
                terms = reduced_terms(model, param, inl.x, volts, run.terms.R)
        run = _Run(x0=run.x0, x=inl.x, cost=inl.cost, lsq_status=inl.lsq_status,
                   nfev=inl.nfev, njev=inl.njev, terms=terms)
        new = np.abs(terms.e) <= flag_sigma
        if np.array_equal(new, keep):
            break
        keep = new
    if run.terms.jac is None:
        with np.errstate(invalid="ignore", divide="ignore"):
            run = dataclasses.replace(
                run, terms=reduced_jacobian(model, param, run.x, volts, run.terms))
    return run, keep


def _subset(terms: ReducedTerms, keep: np.ndarray) -> ReducedTerms:
    """The terms of the poses ``keep`` (a mask) selects."""
    t = terms
    return ReducedTerms(e=t.e[keep], jac=None if t.jac is None else t.jac[keep], r=t.r[keep],
                        nvec=t.nvec[keep], R=t.R[keep], inner_converged=t.inner_converged[keep],
                        dw_dx=None if t.dw_dx is None else t.dw_dx[keep],
                        jac_w=None if t.jac_w is None else t.jac_w[keep])


def _too_few(model: ShoulderModel, param: Parameterization, m: int, loss: str) -> CalibResult:
    n = len(param.names)
    return CalibResult(
        method="ml", names=param.names, x=param.x0.copy(), std=np.full(n, np.nan),
        cov=np.full((n, n), np.nan), model=model, status=-3, iterations=0, nfev=0,
        residual_rms_mm=math.nan, sigma_min=0.0, condition=math.inf, samples=m,
        poses_used=m, jac=None,
        message=f"too few usable poses for the number of parameters: {m} poses, "
                f"{n} parameters (one redundant equation per pose: need more poses "
                "than parameters)",
        diagnostics=Diagnostics(loss=loss))


def _pick(runs: Sequence[_Run], x_model: np.ndarray) -> _Run:
    """The lowest cost; among optima the data cannot tell apart, the nearest the model.

    Equally good optima are real when gains are fitted: a base joint ``A_i`` and its
    inverse in the end-plate sphere (``|A'| |A| = k^2``) give leg lengths in a fixed
    ratio, absorbed by ``S_i`` and ``d0_i`` (docs/ml.md). The blueprint tells them apart.
    """
    lowest = min(runs, key=lambda r: r.cost)
    limit = _chi2_999(len(x_model))
    rivals = [r for r in runs if r.lsq_status > 0 and 2.0 * (r.cost - lowest.cost) < limit]
    if not rivals:
        return lowest
    scale = np.maximum(np.abs(x_model), 1.0)
    return min(rivals, key=lambda r: float(np.sum(((r.x - x_model) / scale) ** 2)))


def _compare_starts(runs: Sequence[_Run], best: _Run, param: Parameterization) -> Starts:
    """Where the starts ended, and whether two of them disagree.

    A start that ends more than 3 sigma (of the best start's covariance) from the best
    is *at another optimum*. It is a local minimum if a likelihood-ratio test rejects it
    (``2 (cost - cost_best)`` above the 99.9% point of chi2(n)); otherwise the data
    cannot choose between the two and ``starts_disagree`` is set.
    """
    jac = best.terms.jacobian()
    cov = np.linalg.pinv(jac.T @ jac, hermitian=True) if np.all(np.isfinite(jac)) \
        else np.full((len(best.x),) * 2, np.nan)
    std = np.sqrt(np.clip(np.diag(cov), 0, None))
    limit = _chi2_999(len(best.x))
    rows = []
    disagree = False
    for r in runs:
        with np.errstate(invalid="ignore", divide="ignore"):
            dz = np.abs(r.x - best.x) / std
        far = r is not best and not bool(np.all(dz < 3.0))
        lr = 2.0 * (r.cost - best.cost)
        ambiguous = far and r.lsq_status > 0 and abs(lr) < limit
        disagree |= ambiguous
        rows.append(StartOutcome(
            x0=dict(zip(param.names, map(float, r.x0))),
            x=dict(zip(param.names, map(float, r.x))), cost=r.cost,
            converged=r.lsq_status > 0, at_best=not far, likelihood_ratio=lr,
            ambiguous=bool(ambiguous)))
    return Starts(outcomes=tuple(rows), disagree=bool(disagree),
                  at_best=sum(o.at_best for o in rows),
                  local_minima=sum(not o.at_best and not o.ambiguous for o in rows))


def _result(model: ShoulderModel, param: Parameterization, volts: np.ndarray, run: _Run,
            keep: np.ndarray, loss: str, f_scale: float, flag_sigma: float, alpha: float,
            starts: Starts, screened_on: int) -> CalibResult:
    t = run.terms
    m, n = len(volts), len(param.names)
    J = t.jacobian()
    Jk, ek = J[keep], t.e[keep]
    status = _LSQ_STATUS.get(run.lsq_status, -1)
    message = _LSQ_MESSAGE.get(run.lsq_status, "")
    finite = np.all(np.isfinite(t.e)) and np.all(np.isfinite(J))
    if not finite:
        status, message = -1, ""
    try:
        fitted = param.apply(model, run.x)
        fitted.geometry()
    except ValueError:
        fitted, status, message = model, -1, ""
    serial = None
    if finite and keep.sum() > n:
        smin, cond, svals, vt = scaled_conditioning(Jk)
        cov = np.linalg.pinv(Jk.T @ Jk, rcond=1e-14, hermitian=True)
        cov, serial = serial_covariance(ek, Jk, cov, alpha)
    else:
        smin, cond, svals, vt = 0.0, math.inf, np.zeros(n), np.eye(n)
        cov = np.full((n, n), np.nan)
    if status > 0 and not cond < 1e8:
        status, message = -2, ""
    if keep.sum() <= n:
        status = -3
        message = (f"too few usable poses for the number of parameters: {int(keep.sum())} of "
                   f"{m} poses within {flag_sigma:g} sigma, {n} parameters")
    std = np.sqrt(np.clip(np.diag(cov), 0, None))
    sig_mm = model.sigma_V * fitted.gains
    rms_mm = float(np.sqrt(np.mean(ek ** 2)) * np.sqrt(np.mean(sig_mm ** 2)))
    tests = diagnose(fitted, param, volts, t, flag_sigma, alpha) if finite else Diagnostics()
    twins = None
    if status > 0:
        twins = gain_twins(fitted, param, volts[keep], _subset(t, keep))
    if starts.disagree and status > 0:
        message = ((message or STATUS_MESSAGES[status])
                   + "; warning: starts reached different optima the data cannot tell apart")
    with np.errstate(divide="ignore", invalid="ignore"):
        sd = np.sqrt(np.diag(cov))
        correlation = cov / np.outer(sd, sd)
    diagnostics = dataclasses.replace(
        tests, loss=loss, starts=starts,
        identifiability=_identifiability(param.names, svals, vt, cond, smin, twins),
        serial=serial,
        excluded_indices=(tuple(int(i) for i in np.flatnonzero(~keep))
                          if loss != "linear" else None),
        details=MLDetails(f_scale=f_scale, rejected=int(m - keep.sum()),
                          screened_on_poses=screened_on,
                          inner_unconverged_poses=int(np.sum(~t.inner_converged)),
                          correlation=tuple(tuple(float(v) for v in row)
                                            for row in correlation)))
    res = CalibResult(
        method="ml", names=param.names, x=run.x.copy(), std=std, cov=cov, model=fitted,
        status=status, iterations=run.njev, nfev=run.nfev, residual_rms_mm=rms_mm,
        sigma_min=smin, condition=cond, samples=m, poses_used=int(keep.sum()), jac=t.jac,
        residuals=t.e, message=message, diagnostics=diagnostics)
    return res


def _autocorrelation(e: np.ndarray, lags: int) -> np.ndarray:
    """Sample autocorrelation of ``e`` at lags 1..``lags`` (the biased, divide-by-m
    estimate, whose sequence is positive semi-definite)."""
    d = e - e.mean()
    den = float(np.dot(d, d))
    if not den > 0.0:
        return np.zeros(lags)
    return np.array([float(np.dot(d[:-k], d[k:])) / den for k in range(1, lags + 1)])


@dataclass(frozen=True)
class _SerialTest:
    """The lag-1 test of :func:`serial_covariance` and, when it is significant, the
    residuals' tapered correlations ``w_l r_l`` at lags 1..L (else None)."""

    lag1: float
    z: float
    p_value: float
    weights: np.ndarray | None


def _serial_test(e: np.ndarray, alpha: float) -> _SerialTest:
    """See :func:`serial_covariance`: the test, and Bartlett-weighted correlations over
    Andrews' bandwidth."""
    m = len(e)
    r1 = float(_autocorrelation(e, 1)[0]) if m > 2 else 0.0
    z = r1 * math.sqrt(m)
    p = float(special.ndtr(-z))
    if not p < alpha:
        return _SerialTest(r1, z, p, None)
    rho = min(r1, _SERIAL_RHO_MAX)
    a = 4.0 * rho * rho / (1.0 - rho * rho) ** 2
    lags = int(min(m - 1, math.ceil(1.1447 * (a * m) ** (1.0 / 3.0))))
    r = _autocorrelation(e, lags)
    return _SerialTest(r1, z, p, (1.0 - np.arange(1, lags + 1) / (lags + 1.0)) * r)


def _lagged_gram(A: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """``A^T S A`` for the Toeplitz correlation ``S`` with 1 on the diagonal and
    ``weights[l-1]`` at lag ``l``: the covariance of ``A^T e`` for such residuals."""
    out: np.ndarray = A.T @ A
    for k in range(1, len(weights) + 1):
        g = A[:-k].T @ A[k:]
        out = out + weights[k - 1] * (g + g.T)
    return out


def serial_covariance(e: np.ndarray, J: np.ndarray, cov: np.ndarray,
                      alpha: float = SERIAL_ALPHA) -> tuple[np.ndarray, SerialCorrelation]:
    """The parameters' covariance when the residuals may be correlated in time.

    ``(J^T J)^-1`` is the Cramer-Rao bound for independent residuals. At 20 Hz and a
    hand's (or a hydraulic actuator's) pace, consecutive poses have nearly the same
    Jacobian rows, so noise correlated from one sample to the next (a low-pass filter
    in the LVDT's signal conditioning, supply ripple, slow drift) does not average out
    over them: the estimate scatters as if there were fewer independent poses, by
    ``1 + 2 sum_l rho_l`` for slowly varying rows, and nothing else (the chi-square
    test's mean is unchanged) shows it.

    Test: the lag-1 autocorrelation ``r1`` of the residuals in row order (capture
    order); for independent residuals ``z = sqrt(m) r1`` is nearly standard normal
    (Bartlett's large-sample variance ``1/m``; Box and Jenkins, *Time Series
    Analysis*). Only positive correlation is tested (one-sided, ``alpha``):
    it never makes the covariance smaller. When it is significant the covariance is
    the sandwich ``C (J^T S J) C``, ``C = (J^T J)^-1``, with the residuals' Toeplitz
    correlation ``S_kl = w_l r_l`` (``l = |k - l|``) estimated from the residuals with
    the Bartlett weights ``w_l = 1 - l/(L+1)`` of Newey and West (1987, Econometrica 55,
    703), which keep it positive semi-definite, and the bandwidth
    ``L = 1.1447 (a m)^(1/3)``, ``a = 4 r1^2 / (1 - r1^2)^2``: Andrews' (1991,
    Econometrica 59, 817, section 6) plug-in for the Bartlett kernel with an AR(1)
    fitted to the residuals. The noise scale stays the model's (unit variance
    in sigma units): a noisier board is the chi-square test's business
    (:mod:`calib.decision`).

    Parameters
    ----------
    e : ndarray, shape (m,)
        Residuals of the poses fitted, sigma units, in capture order (a subset of
        poses counts its rows' order: lags are rows, not samples).
    J : ndarray, shape (m, n)
        Their rows of the identification Jacobian.
    cov : ndarray, shape (n, n)
        ``(J^T J)^-1``.
    alpha : float
        Significance of the test.

    Returns
    -------
    cov : ndarray, shape (n, n)
        ``cov`` itself when the test passes, else the sandwich.
    report : SerialCorrelation
    """
    m, n = J.shape
    test = _serial_test(e, alpha)
    if test.weights is None:
        return cov, SerialCorrelation(lag1=test.lag1, z=test.z, p_value=test.p_value,
                                      alpha=alpha, significant=False, lags=0,
                                      inflation=(1.0,) * n, poses=m,
                                      effective_poses=float(m))
    out: np.ndarray = cov @ _lagged_gram(J, test.weights) @ cov
    out = 0.5 * (out + out.T)
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = np.sqrt(np.diag(out) / np.diag(cov))
    worst = float(np.nanmax(ratio)) if np.any(np.isfinite(ratio)) else 1.0
    return out, SerialCorrelation(
        lag1=test.lag1, z=test.z, p_value=test.p_value, alpha=alpha, significant=True,
        lags=len(test.weights), inflation=tuple(float(v) for v in ratio), poses=m,
        effective_poses=float(m / worst ** 2))


def _identifiability(names: tuple[str, ...], svals: np.ndarray, vt: np.ndarray,
                     cond: float, smin: float,
                     twins: tuple[GainTwin, ...] | None) -> Identifiability:
    weakest = vt[-1]
    order = np.argsort(-np.abs(weakest))
    return Identifiability(
        sigma_min=smin, condition=cond, singular_values=tuple(float(v) for v in svals),
        weakest_direction={names[j]: float(weakest[j]) for j in order
                           if abs(weakest[j]) > 0.1}, gain_twins=twins)


# -- diagnostics ------------------------------------------------------------------------------

def gain_twins(fitted: ShoulderModel, param: Parameterization, volts: np.ndarray,
               terms: ReducedTerms) -> tuple[GainTwin, ...]:
    """The inverse-point twins of a fit that has gains, offsets and a base joint free.

    A base joint ``A`` and its inverse ``A' = (k/|A|)^2 A`` in the sphere of radius
    ``k`` (the end-plate joint's) see every point of that sphere at the fixed distance
    ratio ``lam = k/|A|`` (Apollonius), so scaling the leg's gain and offset by ``lam``
    fits the same data with the same orientations. For each base joint whose
    coordinates, legs' gains and offsets are all fitted, this builds the twin and
    evaluates its cost: ``indistinguishable`` when ``chi2_difference`` is below the
    99.9 % point of chi2(n). Then the data cannot tell the two apart (docs/ml.md), and
    only the blueprint (or a bench gain) can.
    """
    names = set(param.names)
    full = fitted.full_vector()
    geom = fitted.geometry()
    limit = _chi2_999(len(param.names))
    out: list[GainTwin] = []
    for i in range(4):
        coords = [PARAMETER_NAMES[I_A + 3 * i + c] for c in range(3)]
        free = [c for c in coords if c in names]
        if not free:
            continue
        tw = full.copy()
        legs = [j for j in range(4) if np.any(param.T[I_A + 3 * j:I_A + 3 * j + 3]
                                              [:, [param.names.index(c) for c in free]])]
        if not all(GAINS[j] in names and OFFSETS[j] in names for j in legs):
            continue
        for j in legs:
            A = geom.A[j]
            lam = geom.k[kinematics.LEG_JOINT[j]] / np.linalg.norm(A)
            tw[I_A + 3 * j:I_A + 3 * j + 3] = A * lam ** 2
            tw[I_S[j]] *= lam
            tw[I_D0[j]] *= lam
        x_tw = np.array([tw[PARAMETER_NAMES.index(n)] for n in param.names])
        tw_terms = reduced_terms(fitted, param, x_tw, volts, terms.R, with_jac=False)
        diff = float(np.sum(tw_terms.e ** 2) - np.sum(terms.e ** 2))
        out.append(GainTwin(
            joint=f"A{i + 1}", legs=tuple(j + 1 for j in legs),
            ratio=float(geom.k[kinematics.LEG_JOINT[i]] / np.linalg.norm(geom.A[i])),
            twin={n: float(v) for n, v in zip(param.names, x_tw)
                  if abs(v - full[PARAMETER_NAMES.index(n)]) > 1e-12},
            chi2_difference=diff, indistinguishable=bool(abs(diff) < limit)))
    return tuple(out)


def diagnose(fitted: ShoulderModel, param: Parameterization, volts: np.ndarray,
             terms: ReducedTerms, flag_sigma: float = FLAG_SIGMA,
             alpha: float = 1e-3) -> Diagnostics:
    """Flagged poses, the chi-square test and per-sensor tests at a fitted solution.

    Returns :class:`~calib.diagnostics.Diagnostics` with ``chi2``, ``sensor_tests``,
    ``geometry_test``, ``flagged`` and ``likely_cause`` filled in.

    - Flagged samples: ``|e_k| > flag_sigma``. One pose has one redundant equation, so
      it cannot say which of its four sensors is wrong: each flagged pose's residual
      energy is shared out as ``n_ki^2`` (``by_sensor``).
    - Chi-square: ``sum e_k^2`` over the unflagged poses against chi2(m' - n): with the
      right model and noise it is consistent (residuals correlated in time, see
      :func:`serial_covariance`, widen its spread: then the p-value is Satterthwaite's,
      ``chi2((m' - n)/c)`` of the statistic over ``c = 1 + 2 sum (w_l r_l)^2``); a
      wrong gain, a wrong geometry or a slipping sensor inflates it. Per-sensor
      contributions ``sum (e_k n_ki)^2`` (they add up to the statistic) next to their
      expectation ``sum n_ki^2 (m'-n)/m'``.
    - Per-sensor score tests (Rao): for each LVDT, the chi-square drop if its gain
      (when not fitted) or a drift of its offset along the session (a slipping
      sensor: ``d0_i + beta_i * (k/N - 1/2)``) were added, ``z`` and p-value, and the
      estimated size (their variances allow for residuals correlated in time, as
      the covariance does). They point at the sensor behind an unmodelled effect.
    - Geometry (when ``A1x A2x A2y`` are not all fitted): the joint score test for
      freeing them, chi2(q), with the change in mm the data ask for.
    """
    e, nvec = terms.e, terms.nvec
    m, n = len(e), len(param.names)
    flagged = np.abs(e) > flag_sigma
    keep = ~flagged
    mk = int(keep.sum())
    stat = float(np.sum(e[keep] ** 2))
    dof = mk - n
    serial = _serial_test(e[keep], alpha)
    # residuals correlated in time leave the statistic's mean but widen its spread:
    # Satterthwaite's scaled chi-square, c = var / (2 mean) = 1 + 2 sum (w_l r_l)^2
    c = 1.0 + 2.0 * float(np.sum(serial.weights ** 2)) if serial.weights is not None else 1.0
    p_value = float(special.chdtrc(dof / c, stat / c)) if dof > 0 else math.nan
    contrib = np.sum((e[keep, None] * nvec[keep]) ** 2, axis=0)
    expected = np.sum(nvec[keep] ** 2, axis=0) * (dof / mk if mk else 0.0)
    chi2 = Chi2Test(statistic=stat, dof=dof, p_value=p_value,
                    reduced=stat / dof if dof > 0 else math.nan, alpha=alpha,
                    consistent=bool(p_value >= alpha) if dof > 0 else False,
                    per_sensor=tuple(float(v) for v in contrib),
                    expected_per_sensor=tuple(float(v) for v in expected))

    sensor_tests, geometry_test = _score_tests(fitted, param, volts, terms, keep, alpha,
                                               serial.weights)
    share = (nvec[flagged] ** 2).sum(axis=0) if flagged.any() else np.zeros(4)
    idx = np.flatnonzero(flagged)
    flag_report = Flagged(
        threshold_sigma=flag_sigma, count=int(flagged.sum()),
        fraction=float(flagged.mean()) if m else 0.0,
        samples=tuple(int(i) for i in idx), e_sigma=tuple(float(v) for v in e[idx]),
        by_sensor=tuple(float(v) for v in share))
    return Diagnostics(chi2=chi2, sensor_tests=sensor_tests, geometry_test=geometry_test,
                       flagged=flag_report,
                       likely_cause=_likely_cause(sensor_tests, geometry_test))


def _likely_cause(sensor_tests: tuple[SensorTest, ...],
                  geometry_test: GeometryTest | None) -> Cause | None:
    """The significant test with the smallest p-value (and the runner-up), or None.

    A wrong blueprint geometry also makes the gain tests fire (gains absorb part of
    it), and a wrong gain part of the geometry test: the smaller p-value is the better
    explanation of the residuals.
    """
    candidates = [Cause(effect=t.effect, lvdt=t.lvdt, estimate=t.estimate, unit=t.unit,
                        p_value=t.p_value, log10_p_value=t.log10_p_value)
                  for t in sensor_tests if t.significant]
    if geometry_test and geometry_test.significant:
        candidates.append(Cause(effect="geometry", lvdt=None, unit="mm",
                                estimate=geometry_test.estimate_mm,
                                p_value=geometry_test.p_value,
                                log10_p_value=geometry_test.log10_p_value))
    if not candidates:
        return None
    ranked = sorted(candidates, key=lambda c: c.log10_p_value)
    # The runner-up shows how sharply the data point at one cause: a gain error on
    # LVDT 2 is nearly as well explained by an opposite one on LVDT 3 (docs/ml.md).
    return dataclasses.replace(ranked[0], runner_up=ranked[1] if len(ranked) > 1 else None)


def _score_tests(fitted: ShoulderModel, param: Parameterization, volts: np.ndarray,
                 terms: ReducedTerms, keep: np.ndarray, alpha: float,
                 serial: np.ndarray | None = None
                 ) -> tuple[tuple[SensorTest, ...], GeometryTest | None]:
    """Rao score tests: one extra parameter at a time, and the unfitted geometry jointly.

    See :func:`diagnose`. The geometry test frees those of ``A1x A2x A2y`` that are not
    fitted (with their blueprint ties): chi2 with as many degrees of freedom.
    ``serial``: the residuals' tapered correlations when they are correlated in time
    (:func:`_serial_test`), which the scores' variances then include.
    """
    e, nvec = terms.e[keep], terms.nvec[keep]
    J = terms.jacobian()[keep]
    full = fitted.full_vector()
    kept_volts, kept_R = volts[keep], terms.R[keep]
    per_leg = np.empty((len(e), len(PARAMETER_NAMES)))         # (m', 23)
    for k in range(0, len(e), CHUNK):
        part = slice(k, k + CHUNK)
        _, _, jac_p = leg_residuals(fitted, full, kept_volts[part], kept_R[part])
        assert jac_p is not None
        per_leg[part] = np.einsum("nk,nkp->np", nvec[part], jac_p)
    m = len(e)
    tpos = (np.flatnonzero(keep) / max(len(keep) - 1, 1)) - 0.5
    cols, labels = [], []
    for i in range(4):
        if GAINS[i] not in param.names:
            cols.append(per_leg[:, I_S[i]] * full[I_S[i]])    # relative gain change
            labels.append((i + 1, "gain"))
        cols.append(per_leg[:, I_D0[i]] * tpos)                # offset drift, mm/session
        labels.append((i + 1, "drift"))
    C = np.column_stack(cols)
    Q, _ = np.linalg.qr(J)
    Cp = C - Q @ (Q.T @ C)
    norm2 = np.einsum("ij,ij->j", Cp, Cp)
    score = Cp.T @ e
    # the score's variance: norm2 for independent residuals, else with their correlation
    var = norm2 if serial is None else np.diagonal(_lagged_gram(Cp, serial)).copy()
    out: list[SensorTest] = []
    bonferroni = alpha / len(labels)
    for j, (lvdt, kind) in enumerate(labels):
        if norm2[j] <= 1e-12 * max(m, 1):
            continue
        z = float(score[j] / math.sqrt(var[j]))
        logp = float(math.log(2.0) + special.log_ndtr(-abs(z)))
        p = math.exp(logp)
        size = float(-score[j] / norm2[j])
        out.append(SensorTest(lvdt=lvdt, effect=kind, z=z, p_value=p,
                              log10_p_value=logp / math.log(10.0), estimate=size,
                              std=float(math.sqrt(var[j]) / norm2[j]),
                              unit="relative" if kind == "gain" else "mm over the session",
                              significant=bool(p < bonferroni)))
    return tuple(out), _geometry_test(fitted, param, per_leg, Q, e, alpha, serial)


def _geometry_test(fitted: ShoulderModel, param: Parameterization, per_leg: np.ndarray,
                   Q: np.ndarray, e: np.ndarray, alpha: float,
                   serial: np.ndarray | None = None) -> GeometryTest | None:
    missing = tuple(n for n in ("A1x", "A2x", "A2y") if n not in param.names)
    if not missing:
        return None
    C = per_leg @ fitted.parameterization(missing).T
    Cp = C - Q @ (Q.T @ C)
    step, *_ = np.linalg.lstsq(Cp, -e, rcond=None)
    if serial is None:
        stat = float(np.sum((Cp @ step) ** 2))
    else:                                   # s^T V^-1 s, V the score's covariance
        score = Cp.T @ e
        stat = float(score @ np.linalg.lstsq(_lagged_gram(Cp, serial), score, rcond=None)[0])
    logp = _chi2_logsf(stat, len(missing))
    p = math.exp(logp)
    return GeometryTest(params=missing, statistic=stat, dof=len(missing), p_value=p,
                        log10_p_value=logp / math.log(10.0),
                        estimate_mm=dict(zip(missing, (float(v) for v in step))),
                        significant=bool(p < alpha))


# -- for pose selection and the simulator ----------------------------------------------------

def pose_jacobian(counts: np.ndarray, model: ShoulderModel,
                  names: str | Iterable[str]) -> np.ndarray:
    """Per-pose rows of the reduced identification Jacobian at the model's values.

    Returns
    -------
    ndarray, shape (N, 1, n)
        ``de_k/dx`` in sigma units per parameter unit; stacking the rows of chosen poses
        gives the Jacobian whose ``(J^T J)^-1`` is the ML covariance on those poses.

    Raises
    ------
    ValueError
        For bad ``counts`` or ``names``.
    """
    volts = counts_to_volts(check_counts(counts, model), model)
    param = model.parameterization(
        parse_param_list(names) if isinstance(names, str) else tuple(names))
    t = reduced_terms(model, param, param.x0, volts)
    return t.jacobian()[:, None, :]


def identification_terms(counts: np.ndarray, model: ShoulderModel,
                         names: str | Iterable[str]) -> tuple[np.ndarray, None]:
    """:func:`pose_jacobian` and no residual covariance: the reduced residuals are
    whitened (unit noise), for :func:`calib.estimate.identifiability`."""
    return pose_jacobian(counts, model, names), None


def cramer_rao(model_true: ShoulderModel, R_true: np.ndarray,
               names: str | Iterable[str]) -> np.ndarray:
    """Cramer-Rao bound on the covariance of ``names`` for given true orientations.

    The Fisher information of all four legs (Gaussian A/D noise ``sigma_V``, the model's)
    with the three orientation coordinates of every pose as nuisance parameters,
    eliminated by the Schur complement: ``(sum_k g_k g_k^T)^-1``, ``g_k`` the reduced
    row at the truth (noise-free).

    Parameters
    ----------
    model_true : ShoulderModel
        The true parameters.
    R_true : ndarray, shape (N, 3, 3)
        The true orientations (``SimulatedSession.R_true``).

    Returns
    -------
    ndarray, shape (n, n)
        mm^2 (and mm/V squared for gains).
    """
    R = np.asarray(R_true, dtype=float)
    if R.ndim != 3 or R.shape[1:] != (3, 3):
        raise ValueError(f"R_true: expected shape (N, 3, 3), got {R.shape}")
    param = model_true.parameterization(
        parse_param_list(names) if isinstance(names, str) else tuple(names))
    full = model_true.full_vector()
    geom = model_true.geometry()
    d = kinematics.inverse_kinematics(geom, R)
    volts = (d - full[I_D0]) / full[I_S]
    _, jac_w, jac_p = leg_residuals(model_true, full, volts, R)
    assert jac_w is not None and jac_p is not None
    g = np.einsum("nk,nkp->np", left_null(jac_w), jac_p) @ param.T
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.linalg.pinv(g.T @ g, rcond=1e-14, hermitian=True)
