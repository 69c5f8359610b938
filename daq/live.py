"""Live values: each sample's leg lengths, orientation and consistency residual.

For every sample, with the calibration in force when it arrived: counts -> lengths
by eq. 3 (``calib.sensors``), lengths -> orientation by forward kinematics on all
four legs (``calib.kinematics``, weighted by the inverse sensor sigmas), and the
redundant sensor's disagreement (``consistency_mm``, ``residual_mm``: the paper's
closed-loop residual, eq. 4, seen live).

Where the work happens, and why. The acquisition loop only tags each sample with
the calibration in force (:class:`CalibrationSwitch`, swapped between two samples)
and stores it in :class:`LiveState`. The recorder derives the samples of each
``chunk_seconds`` window in one vectorised call (:func:`derive`, warm-started from
the previous window's last pose): forward kinematics costs about the same for ten
poses as for one, so this is several times cheaper than one call per sample and
keeps the daemon near its CPU budget. ``daqctl
status``/``tail`` derive the newest sample on demand, in the control thread.
"""

from __future__ import annotations

import json
import threading
import time
from collections import deque
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from calib.kinematics import forward_kinematics, to_quaternion_and_zyz_deg
from calib.model import Geometry, ShoulderModel, default_model, load_file
from calib.sensors import lengths_from_counts
from calib.store import CalibrationStore

from .listeners import Listener, TaggedSample

__all__ = ["ActiveCalibration", "Derived", "derive", "CalibrationSwitch", "LiveState",
           "load_active_calibration", "load_base_model", "no_calibration"]

@dataclass(frozen=True)
class ActiveCalibration:
    """The model used for live values, its version (None: the blueprint, no
    calibration yet) and the JSON attached to sessions so that each explains itself."""

    model: ShoulderModel
    version: int | None
    json_text: str
    source: str

    @cached_property
    def geometry(self) -> Geometry:
        return self.model.geometry()

    @cached_property
    def weights(self) -> np.ndarray:
        """Inverse one-sigma length noise per leg, 1/mm: forward-kinematics weights."""
        weights: np.ndarray = 1.0 / self.model.noise_mm
        return weights

    @property
    def label(self) -> str:
        if self.version is not None:
            return f"v{self.version}"
        return ("blueprint (no calibration yet)" if self.source == self.model.source
                else "none (the active calibration was refused; blueprint model for live "
                     "values)")


def load_base_model(path: Path | None) -> ShoulderModel:
    """The shoulder model TOML named by ``[robot] model``, or the built-in blueprint."""
    return default_model() if path is None else load_file(path)


def _blueprint(base: ShoulderModel) -> ActiveCalibration:
    doc = {"version": None, "source": base.source, "parameters": base.as_dict(),
           "note": "no calibration yet: the blueprint model"}
    return ActiveCalibration(base, None, json.dumps(doc, indent=1), base.source)


def no_calibration(base: ShoulderModel, why: str) -> ActiveCalibration:
    """No calibration in force because the active one was refused (``why``): live values
    come from the blueprint model, and sessions record raw counts and say so."""
    doc = {"version": None, "source": base.source, "parameters": base.as_dict(),
           "note": f"no calibration in force: {why}"}
    return ActiveCalibration(base, None, json.dumps(doc, indent=1), "none")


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


#: A warm-started pose whose legs disagree by more than this (mm), or that did not
#: converge, is solved again from its sub-chain start (a fast move, a bad sample).
_RESTART_MM = 5.0


def derive(cal: ActiveCalibration, counts: np.ndarray, start: np.ndarray | None = None
           ) -> tuple[list[Derived], np.ndarray]:
    """Live values of a batch of samples under one calibration.

    Vectorised: forward kinematics costs about the same for ten poses as for one
    (numpy call overhead dominates), so the recorder derives what arrived in the last
    ``chunk_seconds`` at once. With ``start`` (the last orientation of the previous
    batch) every pose starts there, a third cheaper than from the sub-chain
    solutions; poses that do not converge from it or end far off are solved again
    from their sub-chains.

    Parameters
    ----------
    cal : ActiveCalibration
    counts : array, shape (N, 4)
        Raw counts.
    start : array, shape (3, 3), optional
        Starting orientation for every pose.

    Returns
    -------
    list of Derived, and the last pose's rotation matrix, shape (3, 3)
    """
    model = cal.model
    lengths = lengths_from_counts(np.asarray(counts, dtype=float).reshape(-1, 4), model)
    n = len(lengths)
    if start is None:
        res = forward_kinematics(cal.geometry, lengths, weights=cal.weights)
        R, cons, resid, conv = res.R, res.consistency_mm, res.residual_mm, res.converged
    else:
        res = forward_kinematics(cal.geometry, lengths, weights=cal.weights,
                                 R_init=np.broadcast_to(start, (n, 3, 3)))
        R, cons, resid, conv = res.R, res.consistency_mm, res.residual_mm, res.converged
        redo = np.flatnonzero(~conv | (cons > _RESTART_MM))
        if redo.size:
            cold = forward_kinematics(cal.geometry, lengths[redo], weights=cal.weights)
            better = cold.converged | (cold.consistency_mm < cons[redo])
            take = redo[better]
            R, cons, resid, conv = R.copy(), cons.copy(), resid.copy(), conv.copy()
            R[take], cons[take] = cold.R[better], cold.consistency_mm[better]
            resid[take], conv[take] = cold.residual_mm[better], cold.converged[better]
    quat, zyz = to_quaternion_and_zyz_deg(R)
    q, z = quat.tolist(), zyz.tolist()
    c, r, ok, lens = cons.tolist(), resid.tolist(), conv.tolist(), lengths.tolist()
    return ([Derived(lens[i], q[i], z[i], c[i], r[i], ok[i], cal.version) for i in range(n)],
            R[-1])


class CalibrationSwitch:
    """The calibration in force, and one waiting to be swapped in between two samples.

    The control thread calls :meth:`swap`; the acquisition loop calls
    :meth:`take_swap` before each read, so every sample is tagged with exactly one
    calibration.
    """

    def __init__(self, calibration: ActiveCalibration) -> None:
        self.current = calibration
        self._pending: ActiveCalibration | None = None
        self._lock = threading.Lock()
        self._taken = threading.Condition(self._lock)

    def swap(self, calibration: ActiveCalibration) -> None:
        with self._lock:
            self._pending = calibration

    def take_swap(self) -> ActiveCalibration | None:
        """Apply a pending swap now; the new calibration, or None if there was none."""
        if self._pending is None:
            return None
        with self._lock:
            cal, self._pending = self._pending, None
            if cal is not None:
                self.current = cal
            self._taken.notify_all()
        return cal

    def wait_taken(self, timeout_s: float) -> bool:
        """Wait until the loop has taken the pending swap (True), at most ``timeout_s``
        (False: it is still pending, e.g. the loop waits on a driver reconnecting), so
        that a reload's answer and the ``status`` after it name the same calibration."""
        with self._lock:
            return self._taken.wait_for(lambda: self._pending is None, timeout_s)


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
