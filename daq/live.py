"""Live values: each sample's leg lengths, orientation and consistency residual.

The acquisition loop calls :meth:`Deriver.derive` once per sample with the
calibration in force: counts -> lengths by eq. 3 (``calib.sensors``), lengths ->
orientation by forward kinematics on all four legs (``calib.kinematics``, weighted
by the inverse sensor sigmas, warm-started from the previous pose so one sample
costs a few Gauss-Newton steps), and the redundant sensor's disagreement
(``consistency_mm``, ``residual_mm``; the paper's closed-loop residual, eq. 4, seen
live). A new calibration is swapped in between two samples (:meth:`Deriver.swap`).

:class:`LiveState` is what ``daqctl status`` and ``daqctl tail`` read: the last
sample and its values, the achieved rate, counters. Readers copy it under a lock
held for a copy only.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from calib.kinematics import forward_kinematics
from calib.model import ShoulderModel, default_model, load_file
from calib.sensors import lengths_from_counts
from calib.store import CalibrationStore

__all__ = ["ActiveCalibration", "Derived", "Deriver", "LiveState", "load_active_calibration",
           "load_base_model"]

log = logging.getLogger(__name__)

#: A warm-started solution this far off (mm) is retried from the sub-chain start.
_RESTART_MM = 5.0


@dataclass(frozen=True)
class ActiveCalibration:
    """The model used for live values, its version (None: the blueprint, no
    calibration yet) and the JSON attached to sessions so that each explains itself."""

    model: ShoulderModel
    version: int | None
    json_text: str
    source: str

    @property
    def label(self) -> str:
        return "blueprint (no calibration yet)" if self.version is None else f"v{self.version}"


def load_base_model(path: Path | None) -> ShoulderModel:
    """The shoulder model TOML named by ``[robot] model``, or the built-in blueprint."""
    return default_model() if path is None else load_file(path)


def _blueprint(base: ShoulderModel) -> ActiveCalibration:
    doc = {"version": None, "source": base.source, "parameters": base.as_dict(),
           "note": "no calibration yet: the blueprint model"}
    return ActiveCalibration(base, None, json.dumps(doc, indent=1), base.source)


def load_active_calibration(state_dir: Path, base: ShoulderModel) -> ActiveCalibration:
    """The active version in ``state_dir/calibrations`` applied to ``base``, or the
    blueprint when there is none.

    Raises
    ------
    calib.store.StoreError
        An unreadable version or pointer: the caller decides (at start: refuse; on
        reload: keep the one in force).
    """
    store = CalibrationStore(state_dir)
    record = store.active()
    if record is None:
        return _blueprint(base)
    return ActiveCalibration(record.to_model(base), int(record.version),
                             json.dumps(record.to_dict(), indent=1),
                             str(store.path(record.version)))


@dataclass(frozen=True, slots=True)
class Derived:
    """One sample's live values, as plain floats ready for JSON.

    ``lengths_mm`` (4) eq. 3; ``quaternion`` (x, y, z, w) and ``zyz_deg`` (alpha,
    beta, gamma) of the end plate in the base frame; ``consistency_mm`` the weighted
    RMS misfit of the four legs; ``residual_mm`` (4) predicted minus measured
    lengths; ``converged`` whether forward kinematics converged;
    ``calibration_version`` None for the blueprint.
    """

    lengths_mm: list[float]
    quaternion: list[float]
    zyz_deg: list[float]
    consistency_mm: float
    residual_mm: list[float]
    converged: bool
    calibration_version: int | None


class Deriver:
    """Computes :class:`Derived` values sample by sample with the active calibration."""

    def __init__(self, calibration: ActiveCalibration) -> None:
        self._pending: ActiveCalibration | None = None
        self._lock = threading.Lock()
        self._set(calibration)

    def _set(self, cal: ActiveCalibration) -> None:
        self.calibration = cal
        self._geom = cal.model.geometry()
        self._weights = 1.0 / cal.model.noise_mm
        self._R: np.ndarray | None = None

    def swap(self, calibration: ActiveCalibration) -> None:
        """Use ``calibration`` from the next sample on (thread-safe)."""
        with self._lock:
            self._pending = calibration

    def take_swap(self) -> ActiveCalibration | None:
        """Apply a pending swap now (between two samples); the new calibration or None."""
        if self._pending is None:
            return None
        with self._lock:
            cal, self._pending = self._pending, None
        if cal is not None:
            self._set(cal)
        return cal

    def derive(self, counts: tuple[int, int, int, int]) -> Derived:
        """The live values for one sample's counts."""
        model = self.calibration.model
        lengths = lengths_from_counts(np.asarray(counts, dtype=float)[None, :], model)
        res = forward_kinematics(self._geom, lengths, weights=self._weights, R_init=self._R)
        if self._R is not None and (not res.converged[0] or res.consistency_mm[0] > _RESTART_MM):
            cold = forward_kinematics(self._geom, lengths, weights=self._weights)
            if cold.consistency_mm[0] < res.consistency_mm[0]:
                res = cold
        self._R = res.R if res.converged[0] else None
        return Derived(lengths_mm=lengths[0].tolist(), quaternion=res.quaternion[0].tolist(),
                       zyz_deg=res.zyz_deg[0].tolist(),
                       consistency_mm=float(res.consistency_mm[0]),
                       residual_mm=res.residual_mm[0].tolist(),
                       converged=bool(res.converged[0]),
                       calibration_version=self.calibration.version)


class LiveState:
    """The newest sample and its values, the achieved rate and counters (thread-safe).

    The loop calls :meth:`update` per sample; readers call :meth:`snapshot`, which
    copies under the lock and formats outside it.
    """

    def __init__(self, window: int = 100) -> None:
        self._lock = threading.Lock()
        self._times: deque[int] = deque(maxlen=window)
        self._sample: Any = None
        self._derived: Derived | None = None
        self.samples = 0
        self.started_mono_ns = time.monotonic_ns()

    def update(self, sample: Any, derived: Derived) -> None:
        with self._lock:
            self._sample = sample
            self._derived = derived
            self._times.append(sample.t_mono_ns)
            self.samples += 1

    def rate_hz(self) -> float:
        """Samples per second over the last window (0 before two samples)."""
        with self._lock:
            times = list(self._times)
        now = time.monotonic_ns()
        if len(times) < 2 or now - times[-1] > 2e9:     # nothing for 2 s: not acquiring
            return 0.0
        return (len(times) - 1) / ((times[-1] - times[0]) / 1e9)

    def snapshot(self) -> dict[str, Any]:
        """The newest values as a JSON-ready dict (empty values before the first sample)."""
        with self._lock:
            s, d, n = self._sample, self._derived, self.samples
        out: dict[str, Any] = {"samples": n, "rate_hz": round(self.rate_hz(), 3)}
        if s is None or d is None:
            return out
        out.update({"seq": s.seq, "counts": list(s.counts), "status": s.status,
                    "t_wall_ns": s.t_wall_ns, "age_s": round((time.monotonic_ns() - s.t_mono_ns) / 1e9, 3),
                    "lengths_mm": d.lengths_mm, "quaternion": d.quaternion,
                    "zyz_deg": d.zyz_deg, "consistency_mm": d.consistency_mm,
                    "residual_mm": d.residual_mm, "converged": d.converged,
                    "calibration_version": d.calibration_version})
        return out
