"""Drift statistics: do the four LVDTs still agree under one calibration?

The fourth sensor makes the joint check itself (the paper's redundancy, section 2).
At each pose the four lengths over-determine the three orientation angles, so after
solving the orientation (all four legs, weighted by their noise) one scalar closure
residual is left: ``e`` in units of the A/D noise (:func:`calib.reduced.reduced_terms`,
the maximum-likelihood estimator's own residual). Under a right calibration ``e`` is
standard normal noise. An LVDT whose offset (or gain) has moved since the
calibration shifts ``e`` by ``g . delta``, with ``g`` the derivative of ``e`` with
respect to that offset (or gain) at that pose: a different pattern over the
workspace for each LVDT, so a window of varied poses tells which one it is.

Over a sliding window of recent *motion* (a sample is kept only when the joint has
turned by :data:`MIN_STEP_DEG` since the last one kept: a joint at rest adds no
information and would let one pose dominate) :class:`DriftWindow` fits each
one-parameter hypothesis (d01..d04, S1..S4) by least squares and scores it:

- ``delta_j = -sum(g_j e) / sum(g_j g_j)`` (mm, or mm/V for a gain), the move that best
  explains the residuals: the parameter's true value minus the calibrated one, the
  correction a recalibration would make;
- ``z_j = sqrt(chi2 reduction / s^2)``, ``s^2`` the residual variance left after the best
  hypothesis, never below 1 (the A/D noise): a board noisier than the model cannot make
  noise look like a drift.

``suspect`` when the best ``z`` exceeds :data:`Z_SUSPECT` and the move is larger than
:data:`MIN_OFFSET_MM` (:data:`MIN_GAIN_FRACTION`): a calibration's own 1-sigma of a few
hundredths of a mm, seen through a long window, is not a drift. The LVDT is named when
its hypothesis explains what every other LVDT's cannot, and not the reverse (a nested
test of each pair, :data:`Z_NAME`, :data:`Z_EXTRA`), in :data:`NAME_PERSIST` verdicts in
a row; back to ``ok`` below :data:`Z_OK` (hysteresis); ``unknown`` until
:data:`MIN_MOTION_S` of motion are in the window.

A window judges one calibration, a model and its label (``v3``): under another one a
new window starts. Pure computation on arrays (no threads, no clock); the daemon's
drift watch (``daq/daemon/health.py``) runs it off the acquisition loop, the bench directly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from .model import GAINS, OFFSETS, Parameterization, ShoulderModel
from .reduced import reduced_terms
from .sensors import counts_to_volts

__all__ = ["DriftWindow", "Verdict", "WINDOW_S", "SUFFIXES_S", "MIN_MOTION_S", "MIN_STEP_DEG",
           "Z_SUSPECT", "Z_OK", "MIN_OFFSET_MM", "MIN_GAIN_FRACTION", "Z_NAME", "Z_EXTRA",
           "NAME_PERSIST"]

#: Seconds of motion the window holds (at the model's rate): long enough to separate
#: the four LVDTs, short enough that a calibration's own error (0.02-0.05 mm) stays
#: far below the alarm.
WINDOW_S = 60.0
#: The spans (seconds of the newest motion) judged besides the whole window.
SUFFIXES_S = (10.0, 20.0, 40.0, WINDOW_S)
#: No verdict before this much motion is in the window.
MIN_MOTION_S = 8.0
#: A sample joins the window when the joint has turned this far since the last one kept.
MIN_STEP_DEG = 0.2
#: Alarm and all-clear thresholds on the best hypothesis' z (hysteresis).
Z_SUSPECT = 6.0
Z_OK = 4.0
#: The smallest moves reported as a drift.
MIN_OFFSET_MM = 0.1
MIN_GAIN_FRACTION = 0.003
#: Naming an LVDT: fitted together with any other LVDT's offset or gain, its own must
#: still add z above Z_NAME, and the other's must add less than Z_EXTRA.
Z_NAME = 4.0
Z_EXTRA = 3.0
#: ... in this many verdicts in a row (seconds): just after a move, a span holding poses
#: from before and after it can single out the wrong LVDT for a moment.
NAME_PERSIST = 3
_HYPOTHESES = OFFSETS + GAINS


@dataclass(frozen=True)
class Verdict:
    """The watch's state, as ``status --json`` shows it (``calibration_health``).

    ``status``: ``ok``, ``suspect`` or ``unknown``; ``suspect_lvdt`` 1..4 or None;
    ``effect`` ``offset`` or ``gain`` for the named LVDT; ``estimate_mm`` the best
    hypothesis' move, true minus calibrated (for a gain: the length error it makes at
    the window's RMS stroke); ``z`` its score; ``window_s`` seconds of motion in the
    window; ``calibration`` the label of the calibration it was judged under.
    """

    status: str
    suspect_lvdt: int | None
    estimate_mm: float | None
    window_s: float
    message: str
    effect: str | None = None
    z: float | None = None
    calibration: str = ""

    def as_dict(self) -> dict[str, Any]:
        return {"status": self.status, "suspect_lvdt": self.suspect_lvdt,
                "estimate_mm": None if self.estimate_mm is None
                else round(self.estimate_mm, 3),
                "window_s": round(self.window_s, 1), "message": self.message,
                "effect": self.effect, "z": None if self.z is None else round(self.z, 2),
                "calibration": self.calibration}


class DriftWindow:
    """The window of recent motion under one calibration, and its verdict.

    Pure computation (no threads): :meth:`add` a batch of raw counts, read
    :meth:`verdict`. ``model`` is the calibration in force, ``label`` how the verdicts
    name it (``v3``).
    """

    def __init__(self, model: ShoulderModel, label: str, *,
                 window_s: float = WINDOW_S, remedy: str | None = None) -> None:
        self.model = model
        self.label = label
        #: What a suspect verdict's message says to do (default: recalibrate, naming
        #: the LVDT); daqd with ``[calibration] auto`` on points at its own correction.
        self.remedy = remedy
        self.param = Parameterization.build(model, _HYPOTHESES)
        self.capacity = max(1, int(round(window_s * model.rate_hz)))
        self._e = np.zeros(0)
        self._g = np.zeros((0, len(_HYPOTHESES)))
        self._v = np.zeros((0, 4))
        self._last_R: np.ndarray | None = None
        self._state = "unknown"
        self._candidate: tuple[int, str] | None = None    # the LVDT and effect last told apart
        self._seen = 0                                     # in that many verdicts in a row

    @property
    def poses(self) -> int:
        return len(self._e)

    @property
    def motion_s(self) -> float:
        return self.poses / self.model.rate_hz

    def add(self, counts: np.ndarray) -> int:
        """Derive a batch of samples (N, 4) and keep those where the joint moved;
        returns how many were kept."""
        counts = np.asarray(counts, dtype=float).reshape(-1, 4)
        if len(counts) == 0:
            return 0
        volts = counts_to_volts(counts, self.model)
        start = None if self._last_R is None else np.broadcast_to(self._last_R, (len(counts), 3, 3))
        t = reduced_terms(self.model, self.param, self.param.x0, volts,
                          R_init=None if start is None else np.ascontiguousarray(start),
                          cold_check=True)
        assert t.jac is not None
        ok = t.inner_converged & np.isfinite(t.e) & np.all(np.isfinite(t.jac), axis=1)
        keep = []
        last = self._last_R
        cos_step = math.cos(math.radians(MIN_STEP_DEG))
        for i in np.flatnonzero(ok):
            R = t.R[i]
            if last is None or (np.trace(last.T @ R) - 1.0) / 2.0 < cos_step:
                keep.append(i)
                last = R
        if last is not None:
            self._last_R = last.copy()
        if not keep:
            return 0
        k = np.asarray(keep)
        self._e = np.concatenate([self._e, t.e[k]])[-self.capacity:]
        self._g = np.concatenate([self._g, t.jac[k]])[-self.capacity:]
        self._v = np.concatenate([self._v, volts[k]])[-self.capacity:]
        return len(k)

    def verdict(self) -> Verdict:
        """The state now (with hysteresis between calls).

        Judged over the last :data:`SUFFIXES_S` seconds of motion as well as the whole
        window, taking the span that shows the strongest disagreement: a move that
        happened inside the window is seen sooner, and without the poses from before
        it, in a shorter span.
        """
        label = self.label
        if self.motion_s < MIN_MOTION_S:
            self._state = "unknown"
            return Verdict("unknown", None, None, self.motion_s,
                           f"not enough motion yet under {label}: {self.motion_s:.0f} of "
                           f"{MIN_MOTION_S:g} s", calibration=label)
        rate = self.model.rate_hz
        spans = sorted({min(self.poses, int(round(t * rate))) for t in SUFFIXES_S
                        if t * rate <= self.poses or t == SUFFIXES_S[-1]})
        j = max((self._judge(n) for n in spans if n >= MIN_MOTION_S * rate),
                key=lambda x: x.z)
        name = _HYPOTHESES[j.best]
        lvdt = int(name[-1])
        alarm = j.z > Z_SUSPECT and j.big
        clear = j.z < Z_OK or not j.big
        span_s = j.poses / rate
        candidate = (lvdt, j.effect) if j.named else None
        self._seen = self._seen + 1 if candidate and candidate == self._candidate else 1
        self._candidate = candidate
        named = candidate is not None and self._seen >= NAME_PERSIST
        if alarm or (self._state == "suspect" and not clear):
            self._state = "suspect"
            what = (f"LVDT {lvdt}'s {j.effect}" if named else
                    "one LVDT (not yet clear which; keep moving the joint)")
            how = (f"{100 * j.delta / self.model.values[name]:+.2f} % "
                   f"({j.estimate_mm:+.2f} mm at the RMS stroke)" if j.effect == "gain"
                   else f"{j.estimate_mm:+.2f} mm")
            return Verdict("suspect", lvdt if named else None, j.estimate_mm, span_s,
                           f"the four LVDTs disagree under {label} beyond the A/D noise "
                           f"(z = {j.z:.1f} over the last {span_s:.0f} s of motion): most "
                           f"likely {what} moved by {how}; " + (self.remedy or (
                               "recalibrate (daqctl recalibrate"
                               f"{' --replaced ' + str(lvdt) if named else ''})")),
                           effect=j.effect if named else None, z=j.z, calibration=label)
        self._state = "ok"
        return Verdict("ok", None, j.estimate_mm, self.motion_s,
                       f"the four LVDTs agree under {label} within the A/D noise over "
                       f"{self.motion_s:.0f} s of motion (largest z {j.z:.1f}, {name})",
                       z=j.z, calibration=label)

    def _judge(self, n: int) -> "_Judgement":
        """The hypotheses fitted to the newest ``n`` poses of the window."""
        e, g, v = self._e[-n:], self._g[-n:], self._v[-n:]
        a = g.T @ e                                         # (8,)
        gram = g.T @ g                                      # (8, 8)
        b = np.diag(gram)
        safe = np.where(b > 0, b, 1.0)
        reduction = np.where(b > 0, a * a / safe, 0.0)
        best = int(np.argmax(reduction))
        s2 = max(1.0, (float(e @ e) - float(reduction[best])) / max(n - 1, 1))
        delta = float(-a[best] / safe[best])
        name = _HYPOTHESES[best]
        if name in GAINS:
            stroke = float(np.sqrt(np.mean(v[:, int(name[-1]) - 1] ** 2)))
            big = abs(delta) / self.model.values[name] > MIN_GAIN_FRACTION
            estimate, effect = delta * stroke, "gain"
        else:
            big, estimate, effect = abs(delta) > MIN_OFFSET_MM, delta, "offset"
        return _Judgement(n, best, math.sqrt(float(reduction[best]) / s2), delta, estimate,
                          effect, big, _named(best, a, gram, s2))


@dataclass(frozen=True)
class _Judgement:
    """One span's best hypothesis: its index, z, move, whether it is large enough to be
    a drift and whether its LVDT is told apart from the others."""

    poses: int
    best: int
    z: float
    delta: float
    estimate_mm: float
    effect: str
    big: bool
    named: bool


def _named(best: int, a: np.ndarray, gram: np.ndarray, s2: float) -> bool:
    """Whether the best hypothesis' LVDT is told apart from every other LVDT: with each
    other LVDT's offset or gain ``j`` fitted together with ``best``, ``j`` adds nothing
    (z below :data:`Z_EXTRA`) and ``best`` adds what ``j`` cannot explain (z above
    :data:`Z_NAME`). Legs 2 and 3 mirror each other (their offsets' patterns correlate
    at about 0.98), so a plain comparison of the single fits would name the wrong one
    of the two by chance."""
    lvdt = _HYPOTHESES[best][-1]
    for j, h in enumerate(_HYPOTHESES):
        if h[-1] == lvdt:
            continue
        M = gram[np.ix_([best, j], [best, j])]
        v = a[[best, j]]
        det = M[0, 0] * M[1, 1] - M[0, 1] ** 2
        if not det > 1e-12 * M[0, 0] * M[1, 1]:
            return False
        both = float(v @ np.linalg.solve(M, v))
        extra_j = max(both - a[best] ** 2 / M[0, 0], 0.0) / s2
        extra_best = max(both - a[j] ** 2 / M[1, 1], 0.0) / s2
        if extra_j > Z_EXTRA ** 2 or extra_best < Z_NAME ** 2:
            return False
    return True
