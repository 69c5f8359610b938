"""Autonomous calibration: the joint proposes its own correction from operating data.

The drift watch (the fourth LVDT's closure residual, ``docs/calibration.md``) says
*that* an LVDT's offset or gain moved and which one; this module turns that into a
correction, with no special motion and no person:

- **Collecting.** :class:`PoseCollector` keeps a bounded informative set of recent
  operating poses: the live guide's exchange (:class:`calib.guide.PoseGuide` on the four
  offsets) with ageing, so that poses older than a window (default 24 h) leave first,
  whatever their worth. The poses are numbered by their time in nanoseconds.
- **When to fit.** :class:`AutoCalibrator` takes the watch's verdicts. When one names an
  LVDT, the poses from before it are forgotten (they were taken under the old truth: a
  fit on a mix lands between the two) and the fit waits until the poses collected since
  identify that one parameter (its offset, or its gain when the watch says gain) to
  :data:`DEFAULT_TARGET_MM` even with any other LVDT's offset or gain fitted beside it
  (the Cramer-Rao bound of the pair): one parameter is well identified even by the
  limited motion of a task, but legs 2 and 3 mirror each other and need a varied minute
  to tell apart. A task that cannot narrow it further (the set full, no progress over
  :data:`PLATEAU_S`) is fitted as it is.
- **The fit** (:func:`propose`) is :func:`calib.recalibrate` on those poses, starting
  from the calibration in force, fitting that parameter alone (an offset's gain is held
  at the active value, given as a bench gain, so the ``moved`` rule does not take a slip
  for a replaced sensor), through every gate unchanged.
- **A proposal** is an accepted fit that differs from the calibration in force by more
  than :data:`PROPOSAL_Z` combined sigma (the fit's and the active version's own
  1-sigma). Where the poses cannot identify the move (the parameter's 1-sigma, or its
  1-sigma with another LVDT's offset or gain fitted beside it, too large to tell), no
  proposal: the reason says what motion would settle it, in the guide's words.

Pure computation: no thread, no file. The daemon's calibration worker feeds it and
writes what it returns (:class:`Outcome`) to the store.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Iterable, Mapping

import numpy as np

from .decision import Decision, recalibrate
from .gates import SigmaLimits
from .guide import DEFAULT_CAPACITY, PoseGuide
from .reduced import reduced_terms
from .model import GAINS, OFFSETS, PARAMETER_NAMES, ShoulderModel
from .sensors import counts_to_volts

__all__ = ["DEFAULT_WINDOW_S", "DEFAULT_TARGET_MM", "PROPOSAL_Z", "MAX_WAIT_S", "RETRY_S",
           "PLAUSIBLE_MM", "IDLE_STRIDE", "OUTCOMES", "Suspect", "PoseCollector", "Outcome", "propose",
           "AutoCalibrator"]

#: Poses older than this (seconds) leave the collected set first.
DEFAULT_WINDOW_S = 24 * 3600.0
#: The 1-sigma (mm; a gain's: the length error at full scale) the named parameter must
#: reach on the poses since the verdict, with any other LVDT's offset or gain fitted
#: beside it, before it is fitted: a 0.2 mm move then stands out by 4 sigma.
DEFAULT_TARGET_MM = 0.05
#: An accepted fit is a proposal beyond this many combined sigma from the active value.
PROPOSAL_Z = 3.0
#: Seconds after a verdict by which the fit is made however far the 1-sigma is from
#: the target (then often with the reason that the data do not identify it).
MAX_WAIT_S = 300.0
#: ... and sooner, once the set is full and that 1-sigma has narrowed by less than
#: :data:`PLATEAU_GAIN` over the last :data:`PLATEAU_S` seconds: a task that repeats
#: itself adds no more.
PLATEAU_S = 30.0
PLATEAU_GAIN = 0.05
#: Seconds after a fit that did not identify the move (or that a gate refused) before the
#: same verdict starts another: time for the motion the reason asked for.
RETRY_S = 600.0
#: The largest move (mm; a gain's at full scale) :attr:`Outcome.plausible` allows: beyond
#: it a person must look before a proposal becomes active.
PLAUSIBLE_MM = 1.0
#: While no fit is pending, one sample in this many is offered to the collector: poses
#: 50 ms apart are near copies, and a verdict forgets every pose from before it anyway
#: (the outcomes are the same to the last digit, tests/test_auto.py), so the idle set
#: costs a quarter (``docs/benchmarks.md``, "Autonomous calibration in daqd"). Once a
#: verdict names an LVDT, every sample.
IDLE_STRIDE = 4
#: What :func:`propose` can conclude.
OUTCOMES = ("proposed", "unchanged", "refused", "unidentified")

_NS = 1_000_000_000
_HYPOTHESES = OFFSETS + GAINS


@dataclass(frozen=True)
class Suspect:
    """What the drift watch named: an LVDT (1..4), whether its ``offset`` or ``gain``
    moved, and the verdict's numbers (``calibration`` is the label it was judged under)."""

    lvdt: int
    effect: str = "offset"
    calibration: str = ""
    z: float | None = None
    estimate_mm: float | None = None

    def __post_init__(self) -> None:
        if self.lvdt not in (1, 2, 3, 4):
            raise ValueError(f"lvdt: expected 1..4, got {self.lvdt!r}")
        if self.effect not in ("offset", "gain"):
            raise ValueError(f"effect: expected 'offset' or 'gain', got {self.effect!r}")

    @property
    def param(self) -> str:
        """The parameter to fit: ``d02`` for LVDT 2's offset, ``S2`` for its gain."""
        return (OFFSETS if self.effect == "offset" else GAINS)[self.lvdt - 1]

    @classmethod
    def from_verdict(cls, verdict: Mapping[str, Any]) -> "Suspect | None":
        """From the watch's verdict as ``status --json`` shows it (``calibration_health``):
        None unless it is ``suspect`` and names an LVDT and an effect."""
        lvdt, effect = verdict.get("suspect_lvdt"), verdict.get("effect")
        if verdict.get("status") != "suspect" or lvdt is None or effect is None:
            return None
        return cls(int(lvdt), str(effect), str(verdict.get("calibration", "")),
                   verdict.get("z"), verdict.get("estimate_mm"))


class PoseCollector:
    """A bounded informative set of recent operating poses, with ageing.

    The exchange is the live guide's on the four offsets (what a full refit would
    identify); poses older than ``window_s`` are removed before new ones are offered.
    Memory is ``capacity`` poses whatever the length of the motion.
    """

    def __init__(self, model: ShoulderModel, *, capacity: int = DEFAULT_CAPACITY,
                 window_s: float = DEFAULT_WINDOW_S) -> None:
        if not (math.isfinite(window_s) and window_s > 0):
            raise ValueError(f"window_s must be a positive number of seconds, got {window_s!r}")
        self.window_s = float(window_s)
        self.capacity = int(capacity)
        self._guide = PoseGuide(model, OFFSETS, capacity=capacity)
        self.model = model
        self.aged = 0

    def add(self, counts: np.ndarray, t_ns: np.ndarray, status: np.ndarray | None = None
            ) -> int:
        """Offer samples (N, 4) taken at monotonic times ``t_ns`` (N,) in acquisition
        order, after ageing out the poses older than the window before the newest;
        returns how many were usable."""
        t = np.asarray(t_ns, dtype=np.int64).reshape(-1)
        if len(t) == 0:
            return 0
        self.aged += self._guide.discard_before(int(t[-1]) - int(self.window_s * _NS))
        return self._guide.add(counts, status, index=t)

    def forget_before(self, t_ns: int) -> int:
        """Remove the poses taken before ``t_ns``; returns how many."""
        return self._guide.discard_before(int(t_ns))

    def relinearize(self, model: ShoulderModel) -> None:
        """A new calibration in force: the exchange values poses at it from now on."""
        self._guide.relinearize(model)
        self.model = model

    @property
    def counts(self) -> np.ndarray:
        """The kept poses' counts (K, 4), oldest first."""
        return self._guide.kept_counts

    @property
    def t_ns(self) -> np.ndarray:
        """The kept poses' times (K,), increasing."""
        return self._guide.kept_index

    @property
    def kept(self) -> int:
        return len(self._guide.kept_index)

    @property
    def usable(self) -> int:
        return self._guide.usable


def _information(model: ShoulderModel, counts: np.ndarray) -> np.ndarray:
    """``G^T G`` (8, 8) of the poses' reduced rows for d01..d04, S1..S4 at ``model``
    (sigma units: its inverse is the Cramer-Rao covariance, eq. 4's implicit loop)."""
    if len(counts) == 0:
        return np.zeros((len(_HYPOTHESES), len(_HYPOTHESES)))
    param = model.parameterization(_HYPOTHESES)
    t = reduced_terms(model, param, param.x0, counts_to_volts(counts, model))
    assert t.jac is not None
    ok = t.inner_converged & np.all(np.isfinite(t.jac), axis=1)
    G = t.jac[ok]
    return np.asarray(G.T @ G)


def _alone(info: np.ndarray, j: int) -> float:
    """1-sigma of hypothesis ``j`` fitted alone (inf when the poses say nothing)."""
    return 1.0 / math.sqrt(info[j, j]) if info[j, j] > 0 else math.inf


def _beside(info: np.ndarray, j: int, k: int) -> float:
    """1-sigma of hypothesis ``j`` fitted together with ``k``."""
    M = info[np.ix_([j, k], [j, k])]
    det = M[0, 0] * M[1, 1] - M[0, 1] ** 2
    if not det > 1e-12 * M[0, 0] * M[1, 1]:
        return math.inf
    return math.sqrt(M[1, 1] / det)


def _worst_beside(info: np.ndarray, j: int) -> float:
    """The largest 1-sigma of hypothesis ``j`` with another LVDT's offset or gain beside it."""
    lvdt = _HYPOTHESES[j][-1]
    return max(_beside(info, j, k) for k, q in enumerate(_HYPOTHESES) if q[-1] != lvdt)


def _held_spread(model: ShoulderModel, param: str, active_std: Mapping[str, float],
                 counts: np.ndarray) -> float:
    """The 1-sigma the held parameters' own (the active version's ``active_std``) give a
    fit of ``param`` alone on ``counts``: ``sqrt(sum (dp/dq sigma_q)^2)``, with
    ``dp/dq = -(g_p . g_q) / (g_p . g_p)`` from the poses' reduced rows (first order,
    correlations between the held parameters left out)."""
    held = [n for n, v in active_std.items()
            if n != param and n in PARAMETER_NAMES and float(v) > 0]
    if not held or len(counts) == 0:
        return 0.0
    names = (param, *held)
    par = model.parameterization(names)
    t = reduced_terms(model, par, par.x0, counts_to_volts(counts, model))
    assert t.jac is not None
    G = t.jac[t.inner_converged & np.all(np.isfinite(t.jac), axis=1)]
    gp = G[:, 0] @ G[:, 0]
    if not gp > 0:
        return 0.0
    dp_dq = -(G[:, 0] @ G[:, 1:]) / gp
    sig = np.array([float(active_std[n]) for n in held])
    return float(np.sqrt(np.sum((dp_dq * sig) ** 2)))


def _target(model: ShoulderModel, param: str, target_mm: float) -> float:
    """``target_mm`` in the parameter's unit (a gain's: the same length at full scale)."""
    return target_mm / max(abs(v) for v in model.adc_range_V) if param in GAINS else target_mm


def _advice(model: ShoulderModel, params: Iterable[str], counts: np.ndarray) -> str | None:
    """The guide's words for the motion that would identify ``params`` best."""
    guide = PoseGuide(model, tuple(params))
    guide.add(counts)
    move = guide.state().next_move
    return move.words if move is not None else None


@dataclass(frozen=True, eq=False)
class Outcome:
    """What :func:`propose` concluded, with the evidence.

    ``status`` is one of :data:`OUTCOMES`: ``proposed`` (an accepted fit beyond
    :data:`PROPOSAL_Z` combined sigma: :attr:`parameters` is the proposed version),
    ``unchanged`` (accepted, within it: the alarm is not confirmed), ``refused`` (a gate
    refused: ``decision.refusal`` says which) or ``unidentified`` (the poses cannot tell
    the move; ``advice`` is the motion that would). ``param`` moved from
    ``active_value`` (+- ``active_std``, the active version's 1-sigma) to ``value``
    (+- ``std``), ``z`` combined sigma. ``std_fit`` is the fit's own 1-sigma
    (``decision.std``), with every other parameter held at the active value; ``std``
    adds what the active version's 1-sigma of those held parameters makes of it
    (their errors shift a one-parameter fit): the 1-sigma to store and to compare with. ``counts`` (K, 4) and ``t_ns`` (K,) are the poses
    fitted, oldest first (what the proposal's session holds); :attr:`rows` those the fit
    used, as indices into them. ``recalibrate_args`` are the ``daqctl recalibrate``
    options that reproduce the fit from that session.
    """

    status: str
    suspect: Suspect
    since: str
    param: str
    active_value: float
    active_std: float
    value: float | None
    std: float | None
    z: float | None
    reason: str
    advice: str | None
    counts: np.ndarray
    t_ns: np.ndarray
    decision: Decision | None = None
    std_fit: float | None = None
    recalibrate_args: tuple[str, ...] = ()
    notes: tuple[str, ...] = field(default_factory=tuple)

    @property
    def proposed(self) -> bool:
        return self.status == "proposed"

    @property
    def unit(self) -> str:
        return "mm/V" if self.param in GAINS else "mm"

    @property
    def change(self) -> float | None:
        return None if self.value is None else self.value - self.active_value

    @property
    def rows(self) -> tuple[int, ...]:
        return self.decision.rows_used if self.decision is not None else ()

    @property
    def parameters(self) -> dict[str, float]:
        """Every model parameter of the fitted calibration (empty without a fit)."""
        d = self.decision
        return d.parameters if d is not None and d.accepted else {}

    def plausible(self, bound_mm: float = PLAUSIBLE_MM) -> bool:
        """Whether the move is at most ``bound_mm`` (a gain's: the length change at the
        converter's full scale): what ``auto = "activate"`` may apply without a person."""
        if self.change is None:
            return False
        if self.param in GAINS:
            assert self.decision is not None
            vmax = max(abs(v) for v in self.decision.start.adc_range_V)
            return abs(self.change) * vmax <= bound_mm
        return abs(self.change) <= bound_mm

    def _move(self) -> str:
        assert self.value is not None and self.std is not None and self.change is not None
        if self.param in GAINS:
            return (f"{self.param} {100 * self.change / self.active_value:+.2f} % "
                    f"({self.value:.4f} +- {self.std:.4f} mm/V)")
        return f"{self.param} {self.change:+.2f} +- {self.std:.2f} mm"

    def message(self, version: int | None = None) -> str:
        """One line for a technician: for a proposal stored as ``version``, "v7 proposed:
        d02 +0.58 +- 0.02 mm since v6 (LVDT 2 slipped?); accept with daqctl calib accept
        7"; otherwise why there is none."""
        n = self.suspect.lvdt
        if self.proposed:
            why = (f"LVDT {n} slipped?" if self.param in OFFSETS
                   else f"LVDT {n}'s gain changed?")
            head = f"v{version}" if version is not None else "a new version"
            tail = (f"; accept with daqctl calib accept {version}" if version is not None
                    else "")
            return f"{head} proposed: {self._move()} since {self.since} ({why}){tail}"
        return f"no proposal for {self.param} under {self.since}: {self.reason}"

    def evidence(self) -> dict[str, Any]:
        """The numbers as JSON (provenance, ``calib proposals``)."""
        def r(x: float | None) -> float | None:
            return None if x is None else float(x)
        return {"status": self.status, "param": self.param, "lvdt": self.suspect.lvdt,
                "effect": self.suspect.effect, "since": self.since, "unit": self.unit,
                "active": r(self.active_value), "active_std": r(self.active_std),
                "value": r(self.value), "std": r(self.std), "std_fit": r(self.std_fit),
                "change": r(self.change),
                "z": r(self.z), "poses": int(len(self.counts)), "rows": list(self.rows),
                "reason": self.reason, "advice": self.advice,
                "verdict": {"z": self.suspect.z, "estimate_mm": self.suspect.estimate_mm,
                            "calibration": self.suspect.calibration},
                "recalibrate_args": list(self.recalibrate_args)}


def propose(counts: np.ndarray, t_ns: np.ndarray, active: ShoulderModel, since: str,
            suspect: Suspect, *, active_std: Mapping[str, float] | None = None,
            z_min: float = PROPOSAL_Z, max_sigma: SigmaLimits = SigmaLimits()) -> Outcome:
    """Fit the suspect's one parameter on operating poses and decide whether it is a
    proposal.

    Parameters
    ----------
    counts, t_ns : ndarray
        The poses (K, 4) and their times (K,), taken since the verdict (the collector's).
    active : ShoulderModel
        The calibration in force (the starting point; every other parameter keeps it).
    since : str
        Its label (``"v6"``), for the messages.
    suspect : Suspect
        What the drift watch named.
    active_std : mapping, optional
        The active version's 1-sigma by name (missing: 0, a blueprint's).
    z_min : float
        Combined sigma beyond which an accepted fit is a proposal.
    max_sigma : SigmaLimits
        The gates' limits; also the 1-sigma beyond which the move counts as not
        identified.
    """
    p = suspect.param
    j = _HYPOTHESES.index(p)
    c = np.asarray(counts).reshape(-1, 4)
    unit = "mm/V" if p in GAINS else "mm"
    limit = max_sigma.limit(p, float(active.values[p]))
    info = _information(active, c)
    out = Outcome("unidentified", suspect, since, p, float(active.values[p]),
                  float((active_std or {}).get(p, 0.0)), None, None, None, "", None, c,
                  np.asarray(t_ns, dtype=np.int64).reshape(-1))

    def unidentified(why: str, params: tuple[str, ...]) -> Outcome:
        advice = _advice(active, params, c)
        return dataclasses.replace(out, status="unidentified", advice=advice, reason=(
            why + (f"; motion that would settle it: {advice}" if advice else "")))

    alone = _alone(info, j)
    if not alone <= limit:
        return unidentified(f"the {len(c)} poses collected do not identify {p}: fitted "
                            f"alone it would be known to +- {alone:.3g} {unit} (limit "
                            f"{max_sigma.describe(p)})", (p,))
    gains: dict[str, float] | None = None
    notes: tuple[str, ...] = ()
    if p in OFFSETS:
        gain = GAINS[suspect.lvdt - 1]
        gains = {gain: float(active.values[gain])}
        notes = (f"{gain} held at the active {gains[gain]!r} mm/V (given as a bench gain): "
                 "the drift watch named an offset, not a replaced sensor",)
    decision = recalibrate(c, active, p, gains=gains, max_sigma=max_sigma)
    out = dataclasses.replace(out, decision=decision, notes=notes, recalibrate_args=(
        ("--params", p) + (("--gains", ",".join(f"{k}={v!r}" for k, v in gains.items()))
                           if gains else ())))
    if decision.refusal is not None:
        return dataclasses.replace(out, status="refused", reason=decision.refusal.message)
    value, std_fit = float(decision.parameters[p]), float(decision.std[p])
    spread = _held_spread(active, p, active_std or {}, c[list(decision.rows_used)])
    std = math.hypot(std_fit, spread)
    change = value - out.active_value
    combined = math.hypot(std, out.active_std)
    z = change / combined if combined > 0 else math.copysign(math.inf, change)
    out = dataclasses.replace(out, value=value, std=std, std_fit=std_fit, z=z)
    if not abs(z) > z_min:
        return dataclasses.replace(out, status="unchanged", reason=(
            f"{p} fitted alone on {len(decision.rows_used)} poses is {value:.4g} +- "
            f"{std:.2g} {unit}, within {z_min:g} combined sigma of {since}'s "
            f"{out.active_value:.4g} (z = {z:+.1f}): the drift watch's alarm is not "
            "confirmed"))
    # told apart from the other LVDTs: with any other's offset or gain fitted beside it,
    # the move must still stand out by z_min (the decision's 1-sigma over the bound
    # scales the bound's)
    scale = std_fit / alone
    for k, q in enumerate(_HYPOTHESES):
        if q[-1] == p[-1]:
            continue
        s = math.hypot(_beside(info, j, k) * scale, spread)
        if not abs(change) / math.hypot(s, out.active_std) > z_min:
            kind = "gain" if q in GAINS else "offset"
            return unidentified(
                f"the {len(c)} poses collected cannot tell LVDT {p[-1]}'s {suspect.effect} "
                f"from LVDT {q[-1]}'s {kind}: {p} {change:+.3g} +- {std:.2g} {unit} fitted "
                f"alone, +- {s:.2g} {unit} with {q} fitted beside it", (p, q))
    return dataclasses.replace(out, status="proposed",
                               reason=f"{p} {change:+.3g} {unit}, z = {z:+.1f}")


class AutoCalibrator:
    """The collector and the proposer as one state machine, for the calibration worker.

    Feed every batch of samples (:meth:`add`) and every verdict of the drift watch
    (:meth:`on_verdict`); :meth:`add` returns an :class:`Outcome` when a fit was made.
    One proposal (or confirmation that nothing moved) per parameter under one
    calibration: the watch keeps saying ``suspect`` until the calibration changes. A fit
    that could not identify the move, or that a gate refused, is tried again on the same
    verdict after :data:`RETRY_S`. :meth:`activate` when a new calibration is in force
    starts again.
    """

    def __init__(self, model: ShoulderModel, label: str, *,
                 active_std: Mapping[str, float] | None = None,
                 capacity: int = DEFAULT_CAPACITY, window_s: float = DEFAULT_WINDOW_S,
                 target_mm: float = DEFAULT_TARGET_MM, max_wait_s: float = MAX_WAIT_S,
                 z_min: float = PROPOSAL_Z, max_sigma: SigmaLimits = SigmaLimits(),
                 idle_stride: int = IDLE_STRIDE) -> None:
        if isinstance(idle_stride, bool) or not (isinstance(idle_stride, int)
                                                 and idle_stride >= 1):
            raise ValueError(f"idle_stride must be a whole number >= 1, got {idle_stride!r}")
        self.collector = PoseCollector(model, capacity=capacity, window_s=window_s)
        self.idle_stride = idle_stride
        self._idle_offered = 0               # samples seen while idle: the stride's phase
        self.target_mm = float(target_mm)
        self.max_wait_s = float(max_wait_s)
        self.z_min = float(z_min)
        self.max_sigma = max_sigma
        self.pending: tuple[Suspect, int] | None = None
        self._latest_ns: int | None = None
        self._trail: list[tuple[int, float]] = []      # (t_ns, worst 1-sigma) while pending
        self.activate(model, label, active_std, relinearize=False)

    def activate(self, model: ShoulderModel, label: str,
                 active_std: Mapping[str, float] | None = None, *,
                 relinearize: bool = True) -> None:
        """A calibration is in force (``label``, its 1-sigma ``active_std``): what was
        pending or decided under the previous one is dropped; the poses stay."""
        self.model, self.label = model, label
        self.active_std = dict(active_std or {})
        self.pending = None
        self.decided: dict[str, tuple[str, int]] = {}     # param -> (status, t_ns)
        self.last: Outcome | None = None
        if relinearize:
            self.collector.relinearize(model)

    def on_verdict(self, verdict: Mapping[str, Any], t_ns: int | None = None) -> None:
        """The watch's verdict (``Verdict.as_dict()``) at ``t_ns`` (default: the newest
        sample's time). One naming an LVDT under this calibration starts a fit: the
        poses from before it are forgotten. ``ok`` cancels a pending fit."""
        if verdict.get("status") == "ok":
            self.pending = None
            return
        s = Suspect.from_verdict(verdict)
        if s is None or (s.calibration and s.calibration != self.label):
            return
        now = t_ns if t_ns is not None else self._latest_ns
        if now is None or (self.pending and self.pending[0].param == s.param):
            return
        status, then = self.decided.get(s.param, ("", 0))
        if status in ("proposed", "unchanged") or (status and now - then < RETRY_S * _NS):
            return
        self.collector.forget_before(now)
        self.pending = (s, int(now))
        self._trail = []

    def add(self, counts: np.ndarray, t_ns: np.ndarray, status: np.ndarray | None = None
            ) -> Outcome | None:
        """Collect a batch (while nothing is pending, one sample in ``idle_stride``); the
        outcome of a fit when one was due."""
        t = np.asarray(t_ns, dtype=np.int64).reshape(-1)
        if self.pending is None and self.idle_stride > 1:
            take = (self._idle_offered + np.arange(len(t))) % self.idle_stride == 0
            self._idle_offered += len(t)
            self.collector.add(np.asarray(counts).reshape(-1, 4)[take], t[take],
                               None if status is None else np.asarray(status)[take])
        else:
            self.collector.add(counts, t, status)
        if len(t):
            self._latest_ns = int(t[-1])
        if self.pending is None or self._latest_ns is None:
            return None
        s, since_ns = self.pending
        waited = (self._latest_ns - since_ns) / _NS
        c = self.collector.counts
        if waited < self.max_wait_s and not self._ready(s.param, c):
            return None
        self.pending = None
        out = propose(c, self.collector.t_ns, self.model, self.label, s,
                      active_std=self.active_std, z_min=self.z_min, max_sigma=self.max_sigma)
        self.decided[s.param] = (out.status, self._latest_ns)
        self.last = out
        return out

    def _ready(self, param: str, counts: np.ndarray) -> bool:
        """The poses since the verdict identify ``param`` to the target beside any other
        LVDT's offset or gain, or the set is full and no longer narrows it."""
        worst = _worst_beside(_information(self.model, counts), _HYPOTHESES.index(param))
        if worst <= _target(self.model, param, self.target_mm):
            return True
        assert self._latest_ns is not None
        now = self._latest_ns
        self._trail.append((now, worst))
        horizon = now - int(PLATEAU_S * _NS)
        while len(self._trail) > 1 and self._trail[1][0] <= horizon:
            self._trail.pop(0)
        then_t, then = self._trail[0]
        return (self.collector.kept >= self.collector.capacity and then_t <= horizon
                and not worst < (1.0 - PLATEAU_GAIN) * then)

    def status(self) -> dict[str, Any]:
        """For ``status --json``: the poses kept, what is pending, the last outcome."""
        s = self.pending
        last = self.last
        return {"poses": self.collector.kept, "calibration": self.label,
                "last": None if last is None else {"status": last.status,
                                                   "param": last.param,
                                                   "message": last.message()},
                "pending": None if s is None else {
                    "param": s[0].param, "lvdt": s[0].lvdt, "effect": s[0].effect,
                    "since_s": None if self._latest_ns is None
                    else (self._latest_ns - s[1]) / _NS}}
