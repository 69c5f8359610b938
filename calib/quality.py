"""Data gates before a fit: is there enough good, varied data to calibrate from?

A calibration fitted on a dead or clipped channel, or on a shoulder that hardly
moved, is wrong and looks right. These gates look at the raw counts alone, before
any fit, and say what is wrong in numbers a technician can act on, naming the
channel as ``LVDT n``:

- dead: a channel whose counts do not vary (peak to peak within ``dead_ptp_counts``)
  while another moves (if none moves, the arm rested: too little motion);
- stuck: one exact count value held by more than ``stuck_fraction`` of the samples
  while another channel moves over ``min_span_fraction`` of the range (with 40 mV of
  A/D noise, about 8 counts rms, a live channel rarely repeats a value more than a
  few per cent of the time; on a quieter converter all four hold still at rest);
- saturated: more than ``saturated_fraction`` of samples at 0 or the top count (a
  sensor mounted off its range; a few clipped samples at the workspace's edge are
  only left out);
- faults: more than ``fault_fraction`` of samples with the channel's status bit set
  (spec 5.1: bit i-1 = channel i);
- too few samples, or too few distinct poses for the number of parameters: each
  pose adds one redundant equation (four sensors, three degrees of freedom; paper
  section 3.2), so ``m`` poses bound the rank of the identification Jacobian by ``m``;
- too little motion: a channel whose 5th-95th percentile span covers less than
  ``min_span_fraction`` of the A/D range (information grows with pose diversity,
  not with samples taken at rest; paper section 4.1.3);
- unresponsive: a channel that barely varies (under a quarter of that span) while
  another covers three times it: a live but detached sensor, or a floating input.

Samples with a clipped count or a fault bit, below those limits, are left out of
the fit (``usable``) with a warning. The functions are pure: they report, and the
caller (``daq``) decides to refuse.

After a fit, :func:`check_consistency` measures how well the calibrated model makes
the four sensors agree on every sample (whatever the estimator), so that a fit that
converged on a wrong premise (a wrong bench gain) can be refused too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from .gates import FLAG_SIGMA

if TYPE_CHECKING:
    from .model import ShoulderModel

__all__ = ["QualityLimits", "ChannelStats", "Problem", "QualityReport", "check_samples",
           "distinct_poses", "required_poses", "Consistency", "check_consistency",
           "consistency_of"]


@dataclass(frozen=True)
class QualityLimits:
    """Thresholds of the gates (see the module docstring for their reasons)."""

    dead_ptp_counts: int = 2
    stuck_fraction: float = 0.25
    saturated_fraction: float = 0.10
    fault_fraction: float = 0.02
    min_span_fraction: float = 0.10
    #: Samples within this many counts of a pose's first sample on every channel
    #: belong to that pose: 64 counts is about 1.2 mm of leg, 8 times the A/D noise.
    pose_radius_counts: int = 64
    min_extra_poses: int = 10


@dataclass(frozen=True)
class ChannelStats:
    """What the gates saw on one channel (``lvdt`` is 1..4), counts."""

    lvdt: int
    min: int
    max: int
    p5: float
    p95: float
    mode: int
    mode_fraction: float
    saturated_fraction: float
    fault_fraction: float

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


@dataclass(frozen=True)
class Problem:
    """One reason to refuse: ``kind`` (dead, stuck, saturated, fault, samples, poses,
    motion), the channel (1..4) when it concerns one, a one-line message and the
    numbers that decided it."""

    kind: str
    message: str
    lvdt: int | None = None
    values: dict[str, float] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "lvdt": self.lvdt, "message": self.message,
                "values": dict(self.values)}


@dataclass(frozen=True)
class QualityReport:
    """The gates' verdict on a set of samples.

    Attributes
    ----------
    problems : tuple of Problem
        Reasons to refuse; empty when the data may be fitted.
    warnings : tuple of str
        Tolerated defects (a few clipped or faulted samples left out).
    usable : ndarray, shape (N,), bool
        Samples to fit: no count at a rail, no fault bit.
    channels : tuple of ChannelStats
        Per-channel statistics over all samples.
    samples, poses, poses_required : int
        Usable samples, distinct poses among them, and the poses the parameter
        count calls for.
    """

    problems: tuple[Problem, ...]
    warnings: tuple[str, ...]
    usable: np.ndarray
    channels: tuple[ChannelStats, ...]
    samples: int
    poses: int
    poses_required: int

    @property
    def ok(self) -> bool:
        return not self.problems

    def summary(self) -> str:
        """All problems on one line (empty when ok)."""
        return "; ".join(p.message for p in self.problems)

    def to_dict(self) -> dict[str, Any]:
        return {"ok": self.ok, "problems": [p.to_dict() for p in self.problems],
                "warnings": list(self.warnings), "samples": self.samples,
                "poses": self.poses, "poses_required": self.poses_required,
                "channels": [c.to_dict() for c in self.channels]}


def required_poses(n_params: int, limits: QualityLimits = QualityLimits()) -> int:
    """Distinct poses needed to fit ``n_params`` parameters: ``max(2n, n + extra)``."""
    return max(2 * n_params, n_params + limits.min_extra_poses)


def distinct_poses(counts: np.ndarray,
                   radius_counts: int = QualityLimits.pose_radius_counts) -> int:
    """Number of distinct poses in time-ordered samples.

    A pose starts at a sample and holds every following sample within
    ``radius_counts`` of it on all four channels (Chebyshev distance); the first
    sample beyond starts the next. Samples at rest stay in one pose (the A/D noise
    is far below the radius), motion makes a new pose every ``radius_counts`` of
    travel on some leg.

    Parameters
    ----------
    counts : array, shape (N, 4)
        In acquisition order.
    """
    rows = np.asarray(counts, dtype=np.int64).tolist()
    if not rows:
        return 0
    r = int(radius_counts)
    a0, a1, a2, a3 = rows[0]
    poses = 1
    for c0, c1, c2, c3 in rows:
        if abs(c0 - a0) > r or abs(c1 - a1) > r or abs(c2 - a2) > r or abs(c3 - a3) > r:
            a0, a1, a2, a3 = c0, c1, c2, c3
            poses += 1
    return poses


def _stuck_value(c: np.ndarray, j: int, values: np.ndarray, freq: np.ndarray,
                 fraction: float, span_min: float) -> tuple[int, float, float] | None:
    """A count that channel ``j`` holds in more than ``fraction`` of the samples while
    another channel moves over ``span_min`` (5th-95th percentile): ``(value, fraction,
    span)``, or None. All four holding still together is the shoulder at rest (on a
    quiet converter), not a stuck channel."""
    n = len(c)
    for k in np.argsort(-freq):
        if freq[k] <= fraction * n:
            return None
        held = np.delete(c[c[:, j] == values[k]], j, axis=1)
        p5, p95 = np.percentile(held, [5, 95], axis=0)
        moved = float(np.max(p95 - p5))
        if moved >= span_min:
            return int(values[k]), float(freq[k] / n), moved
    return None


def _pct(x: float) -> str:
    return f"{100.0 * x:.1f} %"


def check_samples(counts: np.ndarray, *, n_params: int, counts_max: int,
                  status: np.ndarray | None = None,
                  limits: QualityLimits = QualityLimits()) -> QualityReport:
    """Run every gate on raw samples.

    Parameters
    ----------
    counts : array, shape (N, 4), integer
        Raw A/D counts of LVDT 1..4.
    n_params : int
        Number of parameters to identify.
    counts_max : int
        Top count of the converter (``ShoulderModel.counts_max``).
    status : array, shape (N,), optional
        Status bits per sample (bit i-1 = channel i fault).
    limits : QualityLimits

    Returns
    -------
    QualityReport

    Raises
    ------
    ValueError
        For arrays of the wrong shape.
    """
    c = np.asarray(counts)
    if c.ndim != 2 or c.shape[1] != 4:
        raise ValueError(f"counts: expected shape (N, 4), got {c.shape}")
    if n_params < 1:
        raise ValueError(f"n_params: expected a positive integer, got {n_params}")
    n = c.shape[0]
    if status is None:
        faults = np.zeros((n, 4), dtype=bool)
    else:
        st = np.asarray(status, dtype=np.int64)
        if st.shape != (n,):
            raise ValueError(f"status: expected shape ({n},), got {st.shape}")
        faults = ((st[:, None] >> np.arange(4)) & 1).astype(bool)
    rail = (c <= 0) | (c >= counts_max)
    usable: np.ndarray = ~np.any(rail | faults, axis=1)

    problems: list[Problem] = []
    warnings: list[str] = []
    stats: list[ChannelStats] = []
    need = required_poses(n_params, limits)
    if n == 0:
        return QualityReport(
            problems=(Problem("samples", f"no samples (need at least {need})", None,
                              {"samples": 0, "required": need}),),
            warnings=(), usable=usable, channels=(), samples=0, poses=0, poses_required=need)

    span_min = limits.min_span_fraction * (counts_max + 1)
    spans = np.diff(np.percentile(c, [5, 95], axis=0), axis=0)[0]
    moving = spans >= span_min          # a dead channel is told apart from a resting arm
    cu = c[usable]
    channel_bad = [False] * 4
    for j in range(4):
        col = c[:, j]
        values, freq = np.unique(col, return_counts=True)
        k = int(np.argmax(freq))
        s = ChannelStats(
            lvdt=j + 1, min=int(col.min()), max=int(col.max()),
            p5=float(np.percentile(cu[:, j], 5)) if len(cu) else float("nan"),
            p95=float(np.percentile(cu[:, j], 95)) if len(cu) else float("nan"),
            mode=int(values[k]), mode_fraction=float(freq[k] / n),
            saturated_fraction=float(rail[:, j].mean()),
            fault_fraction=float(faults[:, j].mean()))
        stats.append(s)
        name = f"LVDT {j + 1}"
        ptp = s.max - s.min
        if ptp <= limits.dead_ptp_counts and moving.any():
            problems.append(Problem(
                "dead", f"{name} is dead: all {n} samples within {ptp} counts "
                f"({s.min}..{s.max}) while LVDT {int(np.argmax(spans)) + 1} moved over "
                f"{spans.max():.0f}", j + 1,
                {"ptp_counts": ptp, "min": s.min, "max": s.max, "samples": n}))
        elif s.saturated_fraction > limits.saturated_fraction:
            problems.append(Problem(
                "saturated", f"{name} is saturated: {_pct(s.saturated_fraction)} of "
                f"samples at 0 or {counts_max} (limit {_pct(limits.saturated_fraction)})",
                j + 1, {"saturated_fraction": s.saturated_fraction,
                        "limit": limits.saturated_fraction}))
        elif stuck := _stuck_value(c, j, values, freq, limits.stuck_fraction, span_min):
            value, fraction, moved = stuck
            problems.append(Problem(
                "stuck", f"{name} is stuck: {_pct(fraction)} of samples read exactly "
                f"{value} counts while another LVDT moved over {moved:.0f} (limit "
                f"{_pct(limits.stuck_fraction)})", j + 1,
                {"value": value, "fraction": fraction, "limit": limits.stuck_fraction,
                 "others_span_counts": moved}))
        elif s.fault_fraction > limits.fault_fraction:
            problems.append(Problem(
                "fault", f"{name} reports a fault (status bit {j}) in "
                f"{_pct(s.fault_fraction)} of samples (limit {_pct(limits.fault_fraction)})",
                j + 1, {"fault_fraction": s.fault_fraction, "limit": limits.fault_fraction}))
        else:
            continue
        channel_bad[j] = True

    dropped = int(n - usable.sum())
    if dropped and not problems:
        warnings.append(f"left out {dropped} of {n} samples with a count at 0 or "
                        f"{counts_max} or a channel fault bit")
    m = int(usable.sum())
    poses = distinct_poses(cu, limits.pose_radius_counts)
    if m < need:
        problems.append(Problem(
            "samples", f"too few samples: {m} usable, need at least {need} for "
            f"{n_params} parameters", None,
            {"samples": m, "required": need, "n_params": n_params}))
    elif poses < need:
        problems.append(Problem(
            "poses", f"too few distinct poses: {poses} among {m} samples, need at least "
            f"{need} for {n_params} parameters (move the shoulder through its workspace)",
            None, {"poses": poses, "required": need, "n_params": n_params}))
    used = np.array([s.p95 - s.p5 for s in stats]) if m else np.zeros(4)
    widest = int(np.argmax(used))
    low = []
    for j, s in enumerate(stats):
        span = float(used[j])
        if not m or channel_bad[j] or span >= span_min:
            continue
        if used[widest] >= 3 * span_min and span < span_min / 4:
            problems.append(Problem(
                "unresponsive", f"LVDT {j + 1} does not follow the motion: it spans "
                f"{span:.0f} counts while LVDT {widest + 1} spans {used[widest]:.0f} "
                "(5th to 95th percentile; a detached core or a broken cable?)", j + 1,
                {"span_counts": span, "widest_span_counts": float(used[widest])}))
        else:
            low.append((j + 1, span))
    if low:
        names = ", ".join(str(i) for i, _ in low)
        spans_text = ", ".join(f"{v:.0f}" for _, v in low)
        verb = "spans" if len(low) == 1 else "span"
        problems.append(Problem(
            "motion", f"too little motion: LVDT {names} {verb} {spans_text} counts between "
            f"the 5th and 95th percentiles, need {span_min:.0f} "
            f"({_pct(limits.min_span_fraction)} of the A/D range)",
            min(low, key=lambda item: item[1])[0],
            {**{f"span_counts_lvdt{i}": v for i, v in low}, "required": span_min}))
    return QualityReport(problems=tuple(problems), warnings=tuple(warnings), usable=usable,
                         channels=tuple(stats), samples=m, poses=poses, poses_required=need)


@dataclass(frozen=True)
class Consistency:
    """How well a calibrated model explains samples: the redundant-sensor disagreement.

    With four LVDTs on three degrees of freedom, each sample's best orientation
    leaves one residual ``e_k`` (sigma units: the legs weighted by their A/D noise,
    paper section 3.2's closed loop). For a right model ``e_k`` is standard normal.

    Attributes
    ----------
    rms_sigma : float
        RMS of ``e_k`` over the samples within ``flag_sigma``; about 1 when the model
        and the A/D noise are right.
    rms_mm : float
        The same, times the RMS leg noise, mm.
    samples, flagged : int
        Samples used, and samples beyond ``flag_sigma`` (left out of the RMS).
    """

    rms_sigma: float
    rms_mm: float
    samples: int
    flagged: int

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def check_consistency(counts: np.ndarray, model: "ShoulderModel",
                      flag_sigma: float = FLAG_SIGMA) -> Consistency:
    """The redundant-sensor disagreement of ``model`` on ``counts`` (after a fit).

    A fit may converge and still leave the sensors disagreeing (a wrong bench gain,
    a slipping sensor, too few poses for the parameters): this measures it on every
    sample, whatever the method.

    Parameters
    ----------
    counts : array, shape (N, 4)
        Raw counts (the usable samples).
    model : ShoulderModel
        The calibrated model.
    flag_sigma : float
        Samples with ``|e_k|`` above this are counted as flagged and left out.
    """
    from .reduced import reduced_terms
    from .sensors import counts_to_volts

    param = model.parameterization(("d01",))
    terms = reduced_terms(model, param, param.x0, counts_to_volts(counts, model),
                          with_jac=False)
    return consistency_of(terms.e, model, flag_sigma)


def consistency_of(e: np.ndarray, model: "ShoulderModel",
                   flag_sigma: float = FLAG_SIGMA) -> Consistency:
    """:class:`Consistency` from the residuals ``e_k`` (sigma units) of ``model`` on the
    samples: what :func:`check_consistency` computes, when a fit already has them."""
    keep = np.isfinite(e) & (np.abs(e) <= flag_sigma)
    rms = float(np.sqrt(np.mean(e[keep] ** 2))) if keep.any() else float("inf")
    leg_mm = float(np.sqrt(np.mean(model.noise_mm ** 2)))
    return Consistency(rms_sigma=rms, rms_mm=rms * leg_mm, samples=int(keep.sum()),
                       flagged=int((~keep).sum()))


#: Seconds of the newest motion whose sensor agreement the verdict of a fit gives.
RECENT_S = 10.0


def recent_agreement(counts: np.ndarray, model: "ShoulderModel",
                     status: np.ndarray | None = None,
                     seconds: float = RECENT_S) -> dict[str, Any] | None:
    """The sensors' agreement under ``model`` over the last ``seconds`` of motion (the
    samples given, newest last; clipped and flagged ones left out): the RMS of the
    closure residual in mm beside the level the A/D noise predicts for it (its RMS
    leg noise: a right model leaves ``e_k`` standard normal, paper section 3.2), so
    one unlucky sample is not the verdict. None when no sample is usable."""
    c = np.asarray(counts, dtype=np.int64).reshape(-1, 4)
    ok = np.all((c > 0) & (c < model.counts_max), axis=1)
    if status is not None:
        ok &= np.asarray(status).reshape(len(c)) == 0
    if not ok.any():
        return None
    every = check_consistency(c[ok], model, flag_sigma=math.inf)   # none left out
    return {"seconds": float(seconds), "samples": every.samples,
            "flagged": check_consistency(c[ok], model).flagged,
            "rms_mm": every.rms_mm, "rms_sigma": every.rms_sigma,
            "noise_mm": float(np.sqrt(np.mean(model.noise_mm ** 2)))}
