"""The board's sample instants, estimated from its counter and the host's arrival times.

Why: the MCAP log time is the acquisition time (spec section 3), but the host only
sees when a frame arrives, late by a delay that varies with the load (serial
transmission, USB polling, scheduling): arrival intervals jitter by milliseconds, with
outliers of a hundred. The board samples on its own crystal, so sample ``k`` (counted
by ``seq``, gaps included) is taken at ``s_k = s_0 + k P`` with a period ``P`` off its
nominal ``1 / rate_hz`` by the crystal's drift (tens of ppm), and arrives at
``a_k = s_k + d_k`` with ``d_k >= d_min >= 0``: delays are never negative. The arrivals
therefore lie on or above the line ``s_k + d_min``, and the line that best supports
them from below, an edge of the lower convex hull of the points ``(k, a_k)``, estimates
it (as clock models that translate device time stamps do, e.g. the convex-hull skew
estimators of network clock synchronisation). The log time is then the sample instant
plus the smallest delay, a constant, and its jitter is what the line's small
adjustments add.

:class:`ClockModel` keeps the lowest arrival of each second of samples (a bucket) for
the last :data:`WINDOW_S` seconds; when a bucket closes it refits the line to the lower
hull of those minima (:func:`envelope_line`: the hull edge above the window's middle,
the line that minimises the summed distance to the points it stays below). An estimate
is the line at ``k``; when a refit moves the line, the difference is slewed out
instead of jumping: at :data:`SLEW` of a period per sample, or a bucket's share of it
per sample when it is larger (a board far from nominal: the first fits move the line
by tens of ms, out within a few seconds). Estimates never go backwards and are never
later than the arrival itself.

The slope is the board's own period, within :data:`MAX_SKEW` of the nominal one (a rate
3 % off nominal, either way):
a crystal is off by 100 ppm at most, but a board configured for 19.6 Hz, a divider off
by one or an RC oscillator are real. :attr:`ClockModel.rate_hz` is the rate measured
(once :data:`RATE_BUCKETS` buckets are in), kept across re-anchors as the start of the
next line; :meth:`ClockModel.rate_note` says once when it is more than
:data:`RATE_NOTE` off nominal (the driver logs it).

The model re-anchors (starts afresh, as at the first sample) when told to
(:meth:`ClockModel.reset`: the driver does after a reconnect, a silence, or a ``seq``
that jumped); by itself when, once a bucket has closed, a frame arrives more than half
a period before the instant the line gives it (that cannot be a delay, so the count
went wrong: a board that restarted and counts again from an earlier ``seq``); and
when the lower envelope drifts away: :data:`DRIFT_BUCKETS` buckets in a row whose
lowest arrival is more than :data:`DRIFT` of a period above the line (a board beyond
the slope's bounds). Within the first bucket an early frame only lowers the line: the
anchor itself may have come late. A backlog read at once after a (re)open (a replug's
burst) is stamped at the board's period back from its newest frame
(:meth:`ClockModel.update_burst`), not at its arrivals microseconds apart.

Pure: nothing here reads a clock; the arrays in, the estimates out.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["ClockModel", "estimate_times", "lower_hull", "envelope_line",
           "BUCKET_S", "WINDOW_S", "MAX_SKEW", "SLEW", "DRIFT", "DRIFT_BUCKETS",
           "RATE_BUCKETS", "RATE_NOTE"]

#: Seconds of samples whose lowest arrival is one point of the envelope.
BUCKET_S = 1.0
#: Seconds of buckets the line is fitted to (the drift it follows changes slower).
WINDOW_S = 60.0
#: The largest period error believed, relative: a board's rate within 3 % of nominal
#: (its period then 3.1 % off), with a margin.
MAX_SKEW = 0.035
#: How much of a period a refit may move an estimate per sample at least (the slew's
#: rate for small corrections; a large one goes at a bucket's share per sample).
SLEW = 500e-6
#: A bucket's lowest arrival this far (of a period) above the line is the envelope
#: drifting away; :data:`DRIFT_BUCKETS` of them in a row re-anchor the model.
DRIFT = 0.25
DRIFT_BUCKETS = 3
#: Buckets in the window before the slope is taken as the board's measured rate.
RATE_BUCKETS = 10
#: A measured rate off nominal by more than this (relative) is reported once.
RATE_NOTE = 1e-3


def lower_hull(x: ArrayLike, y: ArrayLike) -> NDArray[np.intp]:
    """Indices of the lower convex hull of the points (x, y), x increasing (Andrew's
    monotone chain); collinear points are dropped."""
    xs = np.asarray(x, dtype=float).tolist()     # the loop is scalar: Python floats
    ys = np.asarray(y, dtype=float).tolist()
    hull: list[int] = []
    for i in range(len(xs)):
        while len(hull) >= 2:
            o, a = hull[-2], hull[-1]
            cross = (xs[a] - xs[o]) * (ys[i] - ys[o]) - (ys[a] - ys[o]) * (xs[i] - xs[o])
            if cross > 0:                    # a counter-clockwise turn: a stays
                break
            hull.pop()
        hull.append(i)
    return np.array(hull, dtype=np.intp)


def envelope_line(x: ArrayLike, y: ArrayLike, slope: float, max_skew: float = MAX_SKEW
                  ) -> tuple[float, float]:
    """``(intercept, slope)`` of the line below every point (x, y) that minimises the
    summed distance to them: the lower hull's edge above the mean of ``x``.

    ``slope`` is the nominal one; a hull slope more than ``max_skew`` (relative) off it
    is clamped, and the clamped line is put through the lowest point. With a single
    point the slope is the nominal one.
    """
    xs = np.asarray(x, dtype=float)
    ys = np.asarray(y, dtype=float)
    lo, hi = sorted((slope * (1.0 - max_skew), slope * (1.0 + max_skew)))
    beta = slope
    if len(xs) >= 2:
        rest = ys - slope * xs               # the same hull, sheared: small numbers
        h = lower_hull(xs, rest)
        if len(h) >= 2:
            edge = int(np.clip(np.searchsorted(xs[h], xs.mean(), side="right") - 1,
                               0, len(h) - 2))
            i, j = h[edge], h[edge + 1]
            beta = slope + float((rest[j] - rest[i]) / (xs[j] - xs[i]))
    beta = min(max(beta, lo), hi)
    return float(np.min(ys - beta * xs)), beta


class ClockModel:
    """Sample instants from (sample index, arrival) pairs, one sample at a time.

    ``rate_hz``: the board's nominal rate. :meth:`update` takes the sample's index
    (counting every sample the board made, missing ones included: the driver adds each
    gap) and its arrival time in ns on one clock, and returns the estimated instant on
    that clock, in ns.
    """

    def __init__(self, rate_hz: float, *, bucket_s: float = BUCKET_S,
                 window_s: float = WINDOW_S) -> None:
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"rate_hz: {rate_hz!r} is not a positive rate")
        self.period_ns = 1e9 / rate_hz
        self.bucket = max(1, round(bucket_s * rate_hz))        # samples per bucket
        self._minima: deque[tuple[int, float]] = deque(maxlen=max(2, round(window_s / bucket_s)))
        self._step = SLEW * self.period_ns
        self._tolerance = 0.5 * self.period_ns
        self.anchors = 0                     # times the model (re)started
        self._last_ns: int | None = None     # the last estimate: they never go back
        self._measured: float | None = None  # the board's period, ns, once measured
        self._noted: float | None = None     # the period last reported by rate_note
        self.reset()

    def reset(self) -> None:
        """Start afresh at the next sample (its arrival becomes the anchor)."""
        self._k0: int | None = None          # index and arrival of the anchor
        self._a0 = 0
        self._minima.clear()
        self._bucket_id = 0
        self._bucket_min: tuple[int, float] = (0, 0.0)
        self._alpha = 0.0                    # the line, relative to the anchor: ns
        self._beta = self._measured or self.period_ns    # ns per sample
        self._corr = 0.0                     # what is left to slew out, ns
        self._drifting = 0                   # buckets in a row above the line by DRIFT

    @property
    def anchoring(self) -> bool:
        """True when the next sample starts the model afresh (the first, after a reset)."""
        return self._k0 is None

    def update(self, index: int, arrival_ns: int) -> int:
        """The estimated instant of sample ``index``, which arrived at ``arrival_ns``."""
        if self._k0 is None:
            return self._anchor(index, arrival_ns)
        k = index - self._k0
        x = float(arrival_ns - self._a0)
        line = self._alpha + self._beta * k
        if k < 0 or (self._minima and x < line - self._tolerance):   # cannot be a delay
            return self._anchor(index, arrival_ns)
        bucket = k // self.bucket
        if bucket != self._bucket_id:
            closed = self._bucket_min
            self._minima.append(closed)
            self._bucket_id, self._bucket_min = bucket, (k, x)
            self._refit(k)
            above = closed[1] - (self._alpha + self._beta * closed[0])
            self._drifting = self._drifting + 1 if above > DRIFT * self._beta else 0
            if self._drifting >= DRIFT_BUCKETS:      # the envelope drifted away: afresh
                self._restart(self._k0 + closed[0], self._a0 + round(closed[1]))
                return self.update(index, arrival_ns)  # from its last bucket's lowest
            line = self._alpha + self._beta * k
        elif x - self._beta * k < self._bucket_min[1] - self._beta * self._bucket_min[0]:
            self._bucket_min = (k, x)
        if x < line:                         # lower than the envelope: lower it now
            self._alpha -= line - x
            self._corr += line - x
            line = x
        corr = self._corr
        # slew toward the line; an estimate held back by its arrival slews from there
        step = max(self._step, abs(corr) / self.bucket)
        corr = min(math.copysign(max(abs(corr) - step, 0.0), corr), x - line)
        self._corr = corr
        estimate = self._a0 + round(line + corr)
        last = self._last_ns
        if last is not None and estimate < last:
            estimate = last
        self._last_ns = estimate
        return estimate

    def _restart(self, index: int, arrival_ns: int) -> None:
        """Start afresh with the line through (``index``, ``arrival_ns``)."""
        self.reset()
        self.anchors += 1
        self._k0, self._a0 = index, arrival_ns

    def _anchor(self, index: int, arrival_ns: int) -> int:
        self._restart(index, arrival_ns)
        estimate = arrival_ns if self._last_ns is None else max(arrival_ns, self._last_ns)
        self._last_ns = estimate
        return estimate

    def _refit(self, k: int) -> None:
        """Fit the line to the bucket minima; keep the estimate at ``k`` continuous.
        With one bucket the slope stays (the rate measured before, else the nominal)."""
        ks, xs = zip(*self._minima)
        before = self._alpha + self._beta * k + self._corr
        if len(ks) >= 2:
            self._alpha, self._beta = envelope_line(ks, xs, self.period_ns)
        else:
            self._alpha = xs[0] - self._beta * ks[0]
        if len(ks) >= RATE_BUCKETS:
            self._measured = self._beta
        self._corr = before - (self._alpha + self._beta * k)

    @property
    def rate_hz(self) -> float | None:
        """The board's rate as measured (None until :data:`RATE_BUCKETS` buckets)."""
        return None if self._measured is None else 1e9 / self._measured

    def rate_note(self) -> str | None:
        """Once per change: a line saying the measured rate is more than
        :data:`RATE_NOTE` off nominal (None otherwise, and for a rate said already)."""
        m = self._measured
        if m is None or abs(m / self.period_ns - 1.0) <= RATE_NOTE:
            return None
        if self._noted is not None and abs(m / self._noted - 1.0) <= RATE_NOTE:
            return None
        self._noted = m
        nominal, rate = 1e9 / self.period_ns, 1e9 / m
        off = 100.0 * (rate / nominal - 1.0)
        return (f"the board samples at {rate:.4g} Hz, {abs(off):.2f} % "
                f"{'faster' if off > 0 else 'slower'} than its nominal {nominal:g} Hz "
                f"(measured from its counter against the host's clock); log times follow it")

    def update_burst(self, index: Sequence[int], arrival_ns: Sequence[int]) -> list[int]:
        """:meth:`update` for frames read at once (a backlog): each stamped at the board's
        period back from the newest, which came closest to its instant (never later
        than its own arrival, never before an earlier estimate)."""
        if not index:
            return []
        last_k, last_a = index[-1], arrival_ns[-1]
        period = self._beta
        return [self.update(k, min(a, last_a - round((last_k - k) * period)))
                for k, a in zip(index, arrival_ns)]

    def run(self, index: Sequence[int] | NDArray[np.int64],
            arrival_ns: Sequence[int] | NDArray[np.int64]) -> NDArray[np.int64]:
        """:meth:`update` over arrays (as a driver would have called it), the estimates."""
        return np.fromiter((self.update(int(k), int(a)) for k, a in zip(index, arrival_ns)),
                           dtype=np.int64, count=len(index))


def estimate_times(index: ArrayLike, arrival_ns: ArrayLike, rate_hz: float) -> NDArray[np.int64]:
    """The sample instants of a whole recording, from a fresh :class:`ClockModel`."""
    return ClockModel(rate_hz).run(np.asarray(index, dtype=np.int64),
                                   np.asarray(arrival_ns, dtype=np.int64))
