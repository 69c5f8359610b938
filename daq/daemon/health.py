"""Drift watch: do the four LVDTs still agree under the calibration in force?

The daemon's side of the drift statistics (:mod:`calib.drift`: the closure residual of
the redundant fourth LVDT over a window of recent motion, each LVDT's offset and gain
tried as the explanation): :class:`DriftWatch` keeps one :class:`~calib.drift.DriftWindow`
for the calibration in force and starts a new one when the calibration changes;
:meth:`DriftWatch.status` gives a verdict only under the calibration in force it is
asked about, never one judged under the one before (``unknown`` until the new window
has :data:`~calib.drift.MIN_MOTION_S` of motion). A change of state goes to the
journal and ``/daq/log``.

Where the work happens: the acquisition loop only appends each tagged sample to a
bounded :class:`~daq.daemon.listeners.Mailbox` (:meth:`DriftWatch.on_sample`); the watch's own
thread drains it every :data:`PERIOD_S` and derives the batch in one vectorised call, so
the 20 Hz loop pays one ``deque.append`` per sample.
"""

from __future__ import annotations

import logging
import threading
from typing import Any, Callable

import numpy as np

from calib.drift import MIN_MOTION_S, WINDOW_S, DriftWindow, Verdict

from .listeners import Listener, Mailbox, TaggedSample
from .calibration_in_force import ActiveCalibration

__all__ = ["DriftWatch", "PERIOD_S"]

log = logging.getLogger("daq.health")  # the journal's name, kept when the module moved

#: Seconds between two evaluations (the watch thread's period).
PERIOD_S = 1.0


class DriftWatch(Listener):
    """The daemon's drift watch: a listener whose own thread keeps a :class:`DriftWindow`
    for the calibration in force.

    Parameters
    ----------
    report : callable(level, message)
        Where a change of state goes (the loop's ``event``: the journal and ``/daq/log``).
    window_s : float
        Seconds of motion in the window.
    remedy : str, optional
        What a suspect verdict says to do (:class:`~calib.drift.DriftWindow`'s).
    """

    name = "drift watch"

    def __init__(self, report: Callable[[str, str], None], *, window_s: float = WINDOW_S,
                 period_s: float = PERIOD_S, remedy: str | None = None) -> None:
        self.report = report
        self.remedy = remedy
        self.window_s = window_s
        self.period_s = period_s
        self._box: Mailbox[TaggedSample] = Mailbox(capacity=int(60 / period_s * 100))
        #: The window and the calibration it judges.
        self._window: tuple[ActiveCalibration, DriftWindow] | None = None
        self._verdict = Verdict("unknown", None, None, 0.0, "no samples yet")
        #: The calibration ``_verdict`` was judged under (set with it, one assignment).
        self._judged: tuple[Verdict, ActiveCalibration | None] = (self._verdict, None)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="drift-watch", daemon=True)
        self.errors = 0

    def on_sample(self, item: TaggedSample) -> None:
        self._box.put(item)

    def start(self) -> None:
        self._thread.start()

    def stop(self, timeout: float = 5.0) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout)

    def status(self, current: ActiveCalibration | None = None) -> dict[str, Any]:
        """``calibration_health`` for ``status``: the verdict, if it was judged under
        ``current`` (the calibration in force that ``status`` names), else ``unknown``:
        just after a swap the window starts again, and the old verdict would name a
        calibration no longer in force."""
        verdict, cal = self._judged
        if current is not None and cal is not current:
            why = ("no samples yet" if cal is None else
                   f"the calibration changed from {cal.label}: window restarting")
            verdict = Verdict("unknown", None, None, 0.0,
                              f"{why} under {current.label}, {MIN_MOTION_S:g} s of motion "
                              "needed", calibration=current.label)
        return verdict.as_dict()

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            try:
                self.step()
            except Exception as exc:  # noqa: BLE001 - the watch must never stop the daemon
                self.errors += 1
                if self.errors == 1:
                    log.exception("drift watch: %s", exc)

    def step(self) -> Verdict:
        """Derive what arrived since the last step and update the verdict."""
        items = self._box.drain()
        i = 0
        while i < len(items):                # runs of samples under one calibration
            cal = items[i].cal
            j = i
            while j < len(items) and items[j].cal is cal:
                j += 1
            if self._window is None or self._window[0] is not cal:
                self._window = (cal, DriftWindow(cal.model, cal.label, window_s=self.window_s,
                                                 remedy=self.remedy))
            self._window[1].add(np.array([it.sample.counts for it in items[i:j]]))
            i = j
        if self._window is not None:
            cal, window = self._window
            self._set(window.verdict(), cal)
        return self._verdict

    def _set(self, new: Verdict, cal: ActiveCalibration) -> None:
        old = self._verdict
        self._verdict = new
        self._judged = (new, cal)
        if new.status != old.status or (new.status == "suspect"
                                        and new.suspect_lvdt != old.suspect_lvdt):
            level = "warning" if new.status == "suspect" else "info"
            self.report(level, f"calibration health: {new.status}: {new.message}")
