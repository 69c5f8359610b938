"""The numbers behind a calibration report: arrays in, a :class:`ReportData` out.

What a technician asks of a new calibration ("how do I know it is good?"), answered
from the session it was fitted on:

- the legs' residuals before (the parent calibration, or the model the fit started
  from) and after, per LVDT and over time: forward kinematics on all four legs
  (:func:`calib.kinematics.forward_kinematics`, weighted by the sensor noise) leaves
  each leg's predicted-minus-measured length, the paper's closure residual (eq. 4)
  seen per sensor;
- the poses over the workspace (Z-Y-Z: swivel ``alpha``, tilt ``beta``), used or not;
- the parameter changes against the parent with their combined 1-sigma, and the
  correlation matrix of the identified set (from the stored covariance);
- a held-out check: the same fit on 80 % of the samples (time blocks, so that
  neighbouring samples do not leak into the test), and its residuals on the other
  20 %, against the in-sample residuals. A model that fits noise does worse on data
  it has not seen.

Plotting is :mod:`daq.report`'s job; this module only computes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Iterable, Mapping, Sequence

import numpy as np

from .kinematics import forward_kinematics, to_zyz_deg
from .model import ShoulderModel
from .sensors import lengths_from_counts

__all__ = ["Residuals", "HeldOut", "ParameterChange", "ReportData", "residuals",
           "held_out", "build_report", "HELD_OUT_BLOCKS"]

#: The samples are cut into this many time blocks; every fifth is held out (20 %).
HELD_OUT_BLOCKS = 10


@dataclass(frozen=True)
class Residuals:
    """Per-sample leg residuals under one model.

    ``mm`` (N, 4) predicted minus measured leg lengths; ``sigma`` (N, 4) the same in
    units of each leg's noise; ``zyz_deg`` (N, 3) the orientations; ``converged`` (N,).
    """

    mm: np.ndarray
    sigma: np.ndarray
    zyz_deg: np.ndarray
    converged: np.ndarray

    @property
    def rms_mm(self) -> np.ndarray:
        """RMS residual per LVDT (4,), mm, over the converged poses."""
        ok = self.mm[self.converged]
        return np.sqrt(np.mean(ok ** 2, axis=0)) if len(ok) else np.full(4, np.nan)

    @property
    def rms_sigma(self) -> float:
        ok = self.sigma[self.converged]
        return float(np.sqrt(np.mean(ok ** 2))) if len(ok) else math.nan


def residuals(counts: np.ndarray, model: ShoulderModel) -> Residuals:
    """Leg residuals of raw counts (N, 4) under ``model`` (forward kinematics, all legs)."""
    lengths = lengths_from_counts(np.asarray(counts, dtype=float).reshape(-1, 4), model)
    noise = np.asarray(model.noise_mm, dtype=float)
    fk = forward_kinematics(model.geometry(), lengths, weights=1.0 / noise)
    return Residuals(fk.residual_mm, fk.residual_mm / noise, to_zyz_deg(fk.R), fk.converged)


@dataclass(frozen=True)
class HeldOut:
    """The 80/20 check: in-sample and held-out RMS residual, in noise units.

    ``ratio`` = held-out / in-sample (near 1: the fit generalises); ``parameters`` the
    80 % fit's values of the identified set; ``train``/``test`` sample counts.
    """

    train: int
    test: int
    in_sample_sigma: float
    held_out_sigma: float
    parameters: dict[str, float]
    message: str = ""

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
    return HeldOut(int((~test).sum()), int(test.sum()), residuals(c[~test], model).rms_sigma,
                   residuals(c[test], model).rms_sigma,
                   {n: float(model.values[n]) for n in names})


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


def build_report(counts: np.ndarray, t_s: np.ndarray, before: ShoulderModel,
                 after: ShoulderModel | None, names: Sequence[str], *,
                 used_rows: Iterable[int] | None = None,
                 std_after: Mapping[str, float] | None = None,
                 std_before: Mapping[str, float] | None = None,
                 covariance: Sequence[Sequence[float]] | np.ndarray | None = None,
                 method: str = "ml", loss: str = "linear",
                 check_held_out: bool = True) -> ReportData:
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
                      tuple(notes))
