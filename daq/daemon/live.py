"""The daemon's live status: the newest sample, its calibration, the achieved rate.

:class:`LiveState` is a listener of the acquisition loop that ``daqctl status`` and
``tail`` read through the control socket; it derives the newest sample's live values
(:func:`daq.daemon.derive.derive`) only when asked, in the asking thread, so watching costs
the loop nothing.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from typing import Any

import numpy as np

from .calibration_in_force import ActiveCalibration
from .derive import Derived, derive
from .listeners import Listener, TaggedSample

__all__ = ["LiveState"]


class LiveState(Listener):
    """The newest sample, the calibration it was taken under, the achieved rate.

    A listener of the loop: :meth:`on_sample` is a few assignments under a lock; the
    live values are derived when someone asks (:meth:`snapshot`, for ``daqctl tail``
    and ``status``), in the asking thread, so watching costs the loop nothing.
    """

    def __init__(self, window: int = 100) -> None:
        self._lock = threading.Lock()
        self._times: deque[int] = deque(maxlen=window)
        self._sample: Any = None
        self._cal: ActiveCalibration | None = None
        self._cache: tuple[Any, Derived] | None = None
        self.samples = 0

    name = "live"

    def on_sample(self, item: TaggedSample) -> None:
        with self._lock:
            self._sample = item.sample
            self._cal = item.cal
            self._times.append(item.sample.t_mono_ns)
            self.samples += 1

    def rate_hz(self) -> float:
        """Samples per second over the last window (0 before two samples, or when
        nothing came for 2 s)."""
        with self._lock:
            times = list(self._times)
        now = time.monotonic_ns()
        if len(times) < 2 or now - times[-1] > 2e9:
            return 0.0
        return (len(times) - 1) / ((times[-1] - times[0]) / 1e9)

    def snapshot(self) -> dict[str, Any]:
        """The newest values as a JSON-ready dict (just counters before the first sample)."""
        with self._lock:
            s, cal, n, cache = self._sample, self._cal, self.samples, self._cache
        out: dict[str, Any] = {"samples": n, "rate_hz": round(self.rate_hz(), 3)}
        if s is None or cal is None:
            return out
        if cache is not None and cache[0] is s:
            d = cache[1]
        else:
            d = derive(cal, np.array([s.counts]))[0][0]
            with self._lock:
                self._cache = (s, d)
        out.update({"seq": s.seq, "counts": list(s.counts), "status": s.status,
                    "gap": s.gap, "t_wall_ns": s.t_wall_ns,
                    "age_s": round((time.monotonic_ns() - s.t_mono_ns) / 1e9, 3),
                    "lengths_mm": d.lengths_mm, "quaternion": d.quaternion,
                    "zyz_deg": d.zyz_deg, "consistency_mm": d.consistency_mm,
                    "residual_mm": d.residual_mm, "converged": d.converged,
                    "calibration_version": d.calibration_version})
        return out
