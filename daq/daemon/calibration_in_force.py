"""The calibration in force: which model the live values use, and its swap.

:class:`ActiveCalibration` is the model the daemon derives lengths and orientations
with, its store version (None: the blueprint) and the JSON each session attaches so
that it explains itself; :func:`load_active_calibration` reads the store's active
version (:mod:`calib.store`), :func:`no_calibration` stands in when the active one was
refused. :class:`CalibrationSwitch` holds the one in force and one waiting: the control
thread swaps, the acquisition loop takes the swap between two samples, so every sample
is tagged with exactly one calibration.
"""

from __future__ import annotations

import json
import threading
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from calib.model import Geometry, ShoulderModel, default_model, load_file
from calib.store import CalibrationStore

__all__ = ["ActiveCalibration", "CalibrationSwitch", "load_active_calibration",
           "load_base_model", "no_calibration"]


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
