"""The acquisition loop: driver -> live values -> recorder, one sample at a time.

One thread reads the driver at the board's rate (the driver's ``read`` blocks until
a frame arrives), swaps in a new calibration between two samples when one is
pending, tags the sample with the calibration in force, updates the live state and
offers the sample to the recorder's queue, which never blocks. (Lengths, orientation
and consistency are derived from the tagged samples in vectorised batches by the
recorder, and on demand for ``status``/``tail``: :mod:`daq.live`.) It
pings the systemd watchdog itself on every pass, so a loop stuck in a driver read
stops the pings and systemd restarts the service. Driver events (reconnects, bus
errors), gaps in the board's sequence and CRC errors go to the log and, while
recording, to ``/daq/log``.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any, Callable

from drivers.base import Driver, DriverIOError

from .live import ActiveCalibration, CalibrationSwitch, LiveState
from .recorder import Recorder

__all__ = ["AcquisitionLoop"]

log = logging.getLogger(__name__)

#: Driver counters reported as events when they grow (checked once a second).
_COUNTERS = ("crc_errors", "invalid", "bus_errors")


class AcquisitionLoop:
    """Runs in its own thread; :meth:`stop` ends it after the current read.

    Parameters
    ----------
    driver : Driver
        Open driver; the loop reads it but does not close it.
    switch : CalibrationSwitch
        The calibration in force; each sample is tagged with it.
    live : LiveState
    recorder : Recorder
    watchdog : callable
        Called on every pass (``Notifier.watchdog``; it rate-limits itself).
    read_timeout : float
        Seconds a read may wait before the loop passes again (pings, swaps).
    """

    def __init__(self, driver: Driver, switch: CalibrationSwitch, live: LiveState,
                 recorder: Recorder,
                 watchdog: Callable[[], Any] = lambda: None, read_timeout: float = 0.25) -> None:
        self.driver = driver
        self.switch = switch
        self.live = live
        self.recorder = recorder
        self.watchdog = watchdog
        self.read_timeout = read_timeout
        self.first_sample = threading.Event()
        self.errors = 0
        self.last_error: str | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="acquisition", daemon=True)
        self._counters = {k: 0 for k in _COUNTERS}
        self._next_check_ns = 0
        self._last_sample_ns: int | None = None
        self._quiet_warned = False

    def start(self) -> None:
        self._thread.start()

    def request_stop(self) -> None:
        """Ask the loop to end after the current read (without waiting for it)."""
        self._stop.set()

    def stop(self, timeout: float = 5.0) -> bool:
        """End the loop and wait up to ``timeout`` s for it; True when it has ended.

        A read blocked in the driver returns only when the driver is closed
        (:meth:`Daemon.shutdown` closes it first)."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout)
        return not self._thread.is_alive()

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    def swap_calibration(self, cal: ActiveCalibration) -> None:
        """Use ``cal`` from the next sample on; it is logged when it takes effect."""
        self.switch.swap(cal)

    def event(self, level: str, message: str, t_wall_ns: int | None = None) -> None:
        """Log an event and put it on ``/daq/log`` of the open session."""
        log.log(logging.getLevelName(level.upper()) if level != "fatal" else logging.CRITICAL,
                message)
        self.recorder.log(level, message, t_wall_ns)

    def _run(self) -> None:
        backoff = 0.1
        while not self._stop.is_set():
            self.watchdog()
            try:
                self._pass()
                backoff = 0.1
            except DriverIOError as exc:
                if self._stop.is_set():      # the driver was closed under a read to stop
                    break
                self._error(f"driver: {exc}")
                self._stop.wait(backoff)
                backoff = min(backoff * 2, 2.0)
            except Exception as exc:  # noqa: BLE001 - the loop must outlive any one sample
                if self._stop.is_set():
                    break
                self._error(f"acquisition loop: {type(exc).__name__}: {exc}")
                log.debug("loop error", exc_info=True)
                self._stop.wait(0.1)

    def _error(self, text: str) -> None:
        self.errors += 1
        if text != self.last_error:          # the same error repeating is one line
            self.event("error", text)
        self.last_error = text

    def _pass(self) -> None:
        cal = self.switch.take_swap()
        if cal is not None:               # the recorder puts it on /daq/log, in sample order
            log.info("calibration %s now in force (%s)", cal.label, cal.source)
            self.recorder.calibration_changed(cal.version, cal.json_text, cal.label)
        sample = self.driver.read(self.read_timeout)
        for ev in self.driver.pop_events():
            self.recorder.log(ev.level, ev.message, ev.t_wall_ns)
        now = time.monotonic_ns()
        if now >= self._next_check_ns:
            self._check_counters()
            self._next_check_ns = now + 1_000_000_000
        if sample is None:
            last = self._last_sample_ns
            if last is not None and not self._quiet_warned and now - last > 2_000_000_000:
                self._quiet_warned = True
                self.event("warning", f"no samples for {(now - last) / 1e9:.1f} s "
                                      f"from {self.driver.describe()}")
            return
        self._last_sample_ns = now
        if self._quiet_warned:
            self._quiet_warned = False
            self.event("info", "samples flowing again")
        self.live.update(sample, self.switch.current)
        self.recorder.offer(sample, self.switch.current)
        if sample.gap:
            self.event("warning", f"gap: {sample.gap} sample(s) missing before seq {sample.seq}",
                       sample.t_wall_ns)
        self.last_error = None
        if not self.first_sample.is_set():  # Event.set takes a Condition: once, not per sample
            self.first_sample.set()

    def _check_counters(self) -> None:
        stats = self.driver.stats
        for key in _COUNTERS:
            value = getattr(stats, key, 0)
            grew = value - self._counters[key]
            if grew > 0:
                self.event("warning", f"{grew} {key.replace('_', ' ')} in the last second "
                                      f"({value} in all)")
            self._counters[key] = value
