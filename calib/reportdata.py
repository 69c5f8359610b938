"""The numbers behind a calibration report: arrays in, a :class:`ReportData` out.

What a technician asks of a new calibration ("how do I know it is good?"), answered
from the session it was fitted on:

- the legs' residuals before (the parent calibration, or the model the fit started
  from) and after, per LVDT and over time: forward kinematics on all four legs
  (:func:`calib.kinematics.forward_kinematics`, weighted by the sensor noise) leaves
  each leg's predicted-minus-measured length, the paper's closure residual (eq. 4)
  seen per sensor, each beside the level the noise alone predicts for it (the hat
  matrix of the 3-DOF solve, :class:`Residuals`);
- before the fit, which LVDT's offset alone explains the disagreement
  (:class:`OffsetExplanation`): a replaced or moved LVDT stands out;
- the poses over the workspace (Z-Y-Z: swivel ``alpha``, tilt ``beta``), used or not;
- the parameter changes against the parent with their combined 1-sigma, and the
  correlation matrix of the identified set (from the stored covariance);
- a held-out check: the same fit on 80 % of the samples (time blocks, so that
  neighbouring samples do not leak into the test), and its residuals on the other
  20 %, against the in-sample residuals. A model that fits noise does worse on data
  it has not seen.

Plotting is :mod:`daq.cli.plots`'s job; this module only computes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Iterable, Mapping, Sequence

import numpy as np

from .kinematics import forward_kinematics, to_zyz_deg
from .model import ShoulderModel
from .sensors import lengths_from_counts

__all__ = ["Residuals", "OffsetExplanation", "HeldOut", "ParameterChange", "ReportData",
           "residuals", "held_out", "build_report", "HELD_OUT_BLOCKS"]

#: The samples are cut into this many time blocks; every fifth is held out (20 %).
HELD_OUT_BLOCKS = 10


@dataclass(frozen=True)
class Residuals:
    """Per-sample leg residuals under one model, and the level the model predicts.

    ``mm`` (N, 4) predicted minus measured leg lengths; ``sigma`` (N, 4) the same in
    units of each leg's noise (``noise_mm`` (4,)); ``zyz_deg`` (N, 3) the orientations;
    ``converged`` (N,); ``leverage`` (N, 4) the diagonal ``h_ii`` of the hat matrix of
    each pose's weighted 3-DOF solve from 4 legs.

    Why a per-leg residual is smaller than the noise: solving three angles from four
    noisy legs absorbs three of the four noise dimensions, so the residual is
    ``(I - H) eps`` with covariance ``sigma^2 (I - H)`` (linearised at the pose), and leg
    ``i``'s expected variance is ``sigma_i^2 (1 - h_ii)``. The ``h_ii`` of a pose add up
    to 3, so over the four legs ``(4 - 3) / 4`` of the noise variance is left: about
    half the noise as an RMS. The closure residual ``e = sqrt(sum_i (r_i / sigma_i)^2)``
    (eq. 4's single redundant equation in noise units; the summary's ``residual RMS``
    in mm is its RMS times the RMS leg noise) has expected RMS 1.
    """

    mm: np.ndarray
    sigma: np.ndarray
    zyz_deg: np.ndarray
    converged: np.ndarray
    leverage: np.ndarray
    noise_mm: np.ndarray

    @property
    def rms_mm(self) -> np.ndarray:
        """RMS residual per LVDT (4,), mm, over the converged poses."""
        ok = self.mm[self.converged]
        return np.sqrt(np.mean(ok ** 2, axis=0)) if len(ok) else np.full(4, np.nan)

    @property
    def expected_rms_mm(self) -> np.ndarray:
        """The RMS per LVDT (4,), mm, that the noise alone gives:
        ``sqrt(mean_k sigma_i^2 (1 - h_ki))`` over the converged poses."""
        free = 1.0 - self.leverage[self.converged]
        if not len(free):
            return np.full(4, np.nan)
        out: np.ndarray = self.noise_mm * np.sqrt(np.mean(free, axis=0))
        return out

    @property
    def sampling_rms_mm(self) -> np.ndarray:
        """The 1-sigma (4,), mm, of :attr:`rms_mm` from noise alone: leg ``i``'s squared
        residual in noise units has variance ``2 (1 - h_ki)^2`` (a normal variable of
        variance ``1 - h_ki``), independent from pose to pose."""
        free = 1.0 - self.leverage[self.converged]
        n = len(free)
        if not n:
            return np.full(4, np.nan)
        mean_sq = np.sqrt(2.0 * np.sum(free ** 2, axis=0)) / n      # of the mean square
        out: np.ndarray = self.noise_mm * mean_sq / (2.0 * np.sqrt(np.mean(free, axis=0)))
        return out

    @property
    def rms_sigma(self) -> float:
        """RMS of every leg's residual in noise units (expected: :attr:`expected_sigma`)."""
        ok = self.sigma[self.converged]
        return float(np.sqrt(np.mean(ok ** 2))) if len(ok) else math.nan

    @property
    def expected_sigma(self) -> float:
        """The noise's share left in the legs: ``sqrt(mean(1 - h))``, 0.5 for 4 legs."""
        free = 1.0 - self.leverage[self.converged]
        return float(np.sqrt(np.mean(free))) if free.size else math.nan

    @property
    def sampling_sigma(self) -> float:
        """The 1-sigma of :attr:`rms_sigma` from noise alone: each pose's sum of squares
        is chi-square with 1 degree of freedom (variance 2), so over ``n`` poses the
        RMS varies by ``sqrt(2 n) / (8 n expected)``."""
        n = int(self.converged.sum())
        e = self.expected_sigma
        return math.sqrt(2.0 * n) / (8.0 * n * e) if n and e > 0 else math.nan

    @property
    def closure_rms(self) -> float:
        """RMS closure residual ``e`` in noise units (expected 1)."""
        ok = self.sigma[self.converged]
        return float(np.sqrt(np.mean(np.sum(ok ** 2, axis=1)))) if len(ok) else math.nan

    def offset_explanations(self) -> "OffsetExplanation":
        """For each LVDT, the offset move that alone best explains these residuals, and
        the closure RMS left after it (:class:`OffsetExplanation`)."""
        ok = self.converged
        z, free = self.sigma[ok], 1.0 - self.leverage[ok]
        n = len(z)
        if not n:
            nan = np.full(4, np.nan)
            return OffsetExplanation(nan, nan, nan, math.nan)
        # r(d) = r - (I - H) e_i delta / sigma_i: least squares in delta, per LVDT
        info = np.sum(free, axis=0)                          # sum_k (1 - h_ki)
        safe = np.where(info > 0, info, np.inf)
        delta_sigma = np.sum(z, axis=0) / safe               # in units of the leg noise
        total = float(np.sum(z ** 2))
        left = np.maximum(total - delta_sigma ** 2 * info, 0.0)
        return OffsetExplanation(delta_mm=delta_sigma * self.noise_mm,
                                 std_mm=self.noise_mm / np.sqrt(safe),
                                 closure_rms_left=np.sqrt(left / n),
                                 closure_rms=math.sqrt(total / n))


@dataclass(frozen=True)
class OffsetExplanation:
    """Which LVDT's offset, moved alone, explains a model's residuals (before a fit).

    ``delta_mm`` (4,) the best move of each LVDT's offset (true minus the model's: the
    correction a recalibration of that offset alone would make) and ``std_mm`` its
    1-sigma; ``closure_rms_left`` (4,) the closure residual's RMS (noise units) with
    that move applied, against ``closure_rms`` without: a moved or replaced LVDT's
    move brings it down to about 1 (the noise) where the others' cannot.
    """

    delta_mm: np.ndarray
    std_mm: np.ndarray
    closure_rms_left: np.ndarray
    closure_rms: float


def _leverage(J: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Hat-matrix diagonal (N, 4) of the weighted least-squares solve of each pose's
    3 angles from 4 lengths: ``h = diag(W J (J^T W^2 J)^-1 J^T W)``, ``J`` (N, 4, 3) the
    length Jacobian (:class:`calib.kinematics.ForwardResult`), ``w`` (4,) 1/sigma."""
    Jw = J * w[None, :, None]
    G = np.einsum("nia,nib->nab", Jw, Jw)
    ok = np.linalg.det(G) > 1e-12 * np.einsum("naa->n", G) ** 3
    G[~ok] = np.eye(3)
    X = np.linalg.solve(G, np.swapaxes(Jw, 1, 2))        # (N, 3, 4)
    h: np.ndarray = np.einsum("nia,nai->ni", Jw, X)
    h[~ok] = np.nan
    return h


def residuals(counts: np.ndarray, model: ShoulderModel) -> Residuals:
    """Leg residuals of raw counts (N, 4) under ``model`` (forward kinematics, all legs)."""
    lengths = lengths_from_counts(np.asarray(counts, dtype=float).reshape(-1, 4), model)
    noise = np.asarray(model.noise_mm, dtype=float)
    fk = forward_kinematics(model.geometry(), lengths, weights=1.0 / noise)
    h = _leverage(fk.length_jacobian, 1.0 / noise)
    converged = fk.converged & np.all(np.isfinite(h), axis=1)
    return Residuals(fk.residual_mm, fk.residual_mm / noise, to_zyz_deg(fk.R), converged,
                     h, noise)


@dataclass(frozen=True)
class HeldOut:
    """The 80/20 check: in-sample and held-out RMS leg residual, in noise units, each
    beside the level the model predicts.

    ``ratio`` = held-out / in-sample; ``parameters`` the 80 % fit's values of the
    identified set; ``train``/``test`` sample counts. ``in_sample_expected`` and
    ``held_out_expected``: :attr:`Residuals.expected_sigma` on each part, the first
    lowered by ``sqrt(1 - k / n)`` (a fit of ``k`` parameters to ``n`` poses absorbs
    ``k`` of their ``n`` redundant equations), the second raised by ``sqrt(1 + k / n)``
    (the fitted parameters' own error); ``*_sampling`` their 1-sigma from noise alone.
    """

    train: int
    test: int
    in_sample_sigma: float
    held_out_sigma: float
    parameters: dict[str, float]
    message: str = ""
    in_sample_expected: float = math.nan
    held_out_expected: float = math.nan
    in_sample_sampling: float = math.nan
    held_out_sampling: float = math.nan

    @property
    def ratio(self) -> float:
        return self.held_out_sigma / self.in_sample_sigma if self.in_sample_sigma else math.nan


def held_out(counts: np.ndarray, start: ShoulderModel, names: Sequence[str], *,
             method: str = "ml", loss: str = "linear") -> HeldOut:
    """Fit ``names`` on 80 % of ``counts`` (N, 4) from ``start`` and test on the rest.

    The samples are cut into :data:`HELD_OUT_BLOCKS` consecutive blocks and every fifth
    block is held out, so the test samples are not interleaved with training ones.

    Raises
    ------
    ValueError
        Fewer than :data:`HELD_OUT_BLOCKS` samples.
    """
    from .estimate import fit
    c = np.asarray(counts).reshape(-1, 4)
    if len(c) < HELD_OUT_BLOCKS:
        raise ValueError(f"held-out check: {len(c)} samples, need {HELD_OUT_BLOCKS}")
    block = (np.arange(len(c)) * HELD_OUT_BLOCKS) // len(c)
    test = block % 5 == 4
    result = fit(c[~test], start, tuple(names), method=method, poses="all", loss=loss)
    if not result.success:
        return HeldOut(int((~test).sum()), int(test.sum()), math.nan, math.nan, {},
                       f"the 80 % fit did not converge: {result.message}")
    model = result.model
    inside, outside = residuals(c[~test], model), residuals(c[test], model)
    k, n = len(names), max(int(inside.converged.sum()), 1)
    shrink, grow = math.sqrt(max(1.0 - k / n, 0.0)), math.sqrt(1.0 + k / n)
    return HeldOut(int((~test).sum()), int(test.sum()), inside.rms_sigma, outside.rms_sigma,
                   {n: float(model.values[n]) for n in names},
                   in_sample_expected=inside.expected_sigma * shrink,
                   held_out_expected=outside.expected_sigma * grow,
                   in_sample_sampling=inside.sampling_sigma * shrink,
                   held_out_sampling=outside.sampling_sigma * grow)


@dataclass(frozen=True)
class ParameterChange:
    """One identified parameter: before, after, change and combined 1-sigma."""

    name: str
    before: float
    after: float
    sigma_after: float
    sigma_before: float = 0.0

    @property
    def change(self) -> float:
        return self.after - self.before

    @property
    def sigma(self) -> float:
        return math.hypot(self.sigma_after, self.sigma_before)

    @property
    def z(self) -> float:
        """The change in units of its combined 1-sigma (NaN when both are fixed)."""
        return self.change / self.sigma if self.sigma > 0 else math.nan


@dataclass(frozen=True)
class ReportData:
    """Everything a report shows (see the module docstring)."""

    t_s: np.ndarray
    used: np.ndarray
    before: Residuals
    after: Residuals | None
    changes: tuple[ParameterChange, ...]
    correlation: np.ndarray | None
    names: tuple[str, ...]
    held_out: HeldOut | None
    notes: tuple[str, ...] = field(default=())
    replaced_lvdt: int | None = None

    @property
    def explanations(self) -> OffsetExplanation:
        """:meth:`Residuals.offset_explanations` of the model before the fit."""
        return self.before.offset_explanations()


def build_report(counts: np.ndarray, t_s: np.ndarray, before: ShoulderModel,
                 after: ShoulderModel | None, names: Sequence[str], *,
                 used_rows: Iterable[int] | None = None,
                 std_after: Mapping[str, float] | None = None,
                 std_before: Mapping[str, float] | None = None,
                 covariance: Sequence[Sequence[float]] | np.ndarray | None = None,
                 method: str = "ml", loss: str = "linear",
                 check_held_out: bool = True, replaced_lvdt: int | None = None
                 ) -> ReportData:
    """The report's numbers for a calibration ``after`` (None: a fit that failed)
    against ``before``, on the samples it was fitted from.

    Parameters
    ----------
    counts : array, shape (N, 4)
        The session's raw counts; ``t_s`` (N,) their times, s.
    used_rows : ints, optional
        The rows the fit used (default: all); only they are fitted in the held-out check.
    covariance : array, shape (k, k), optional
        Of ``names``; gives the correlation matrix.
    replaced_lvdt : int, optional
        The LVDT replaced before this fit (``--replaced``): the report marks it.
    """
    c = np.asarray(counts).reshape(-1, 4)
    t = np.asarray(t_s, dtype=float).reshape(-1)
    used = np.zeros(len(c), dtype=bool)
    if used_rows is None:
        used[:] = True
    else:
        rows = np.asarray(list(used_rows), dtype=int)
        used[rows[(rows >= 0) & (rows < len(c))]] = True
    names = tuple(names)
    notes: list[str] = []
    res_before = residuals(c, before)
    res_after = residuals(c, after) if after is not None else None
    changes: tuple[ParameterChange, ...] = ()
    if after is not None:
        sa, sb = std_after or {}, std_before or {}
        changes = tuple(ParameterChange(n, float(before.values[n]), float(after.values[n]),
                                        float(sa.get(n, 0.0)), float(sb.get(n, 0.0)))
                        for n in names)
    corr = None
    if covariance is not None and len(names):
        cov = np.asarray(covariance, dtype=float)
        s = np.sqrt(np.clip(np.diag(cov), 0.0, None))
        with np.errstate(divide="ignore", invalid="ignore"):
            corr = np.where(np.outer(s, s) > 0, cov / np.outer(s, s), np.nan)
    check = None
    if check_held_out and after is not None and names:
        try:
            check = held_out(c[used], before, names, method=method, loss=loss)
        except ValueError as exc:
            notes.append(str(exc))
    return ReportData(t, used, res_before, res_after, changes, corr, names, check,
                      tuple(notes), replaced_lvdt)
