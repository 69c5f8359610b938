"""The acquisition loop: driver -> listeners, one sample at a time.

One thread reads the driver at the board's rate (the driver's ``read`` blocks until
a frame arrives), swaps in a new calibration between two samples when one is
pending, tags the sample with the calibration in force and hands the one
:class:`~daq.daemon.listeners.TaggedSample` to every subscribed listener (the live state,
the recorder, the calibration worker, ...: :mod:`daq.daemon.listeners`), none of which may
block. (Lengths, orientation and consistency are derived from the tagged samples in
vectorised batches by the recorder, and on demand for ``status``/``tail``:
:mod:`daq.daemon.derive`.) It pings the systemd watchdog itself on every pass, so a loop
stuck in a driver read stops the pings and systemd restarts the service. Driver
events (reconnects, bus errors), gaps in the board's sequence and CRC errors go to
the log and to every listener (the recorder puts them on ``/daq/log``).
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any, Callable, Iterable

from drivers.base import Driver, DriverIOError

from .listeners import CalibrationChange, Listener, LogEvent, TaggedSample
from .calibration_in_force import ActiveCalibration, CalibrationSwitch

__all__ = ["AcquisitionLoop"]

log = logging.getLogger("daq.acquisition")  # the journal's name, kept when the module moved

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
    listeners : iterable of Listener
        The first subscribers (more come and go with :meth:`add_listener`).
    watchdog : callable
        Called on every pass (``Notifier.watchdog``; it rate-limits itself).
    read_timeout : float
        Seconds a read may wait before the loop passes again (pings, swaps).
    """

    def __init__(self, driver: Driver, switch: CalibrationSwitch,
                 listeners: Iterable[Listener] = (),
                 watchdog: Callable[[], Any] = lambda: None, read_timeout: float = 0.25) -> None:
        self.driver = driver
        self.switch = switch
        # replaced, never mutated: the loop reads the tuple once a pass without a lock
        self._listeners: tuple[Listener, ...] = tuple(listeners)
        self._subscribe_lock = threading.Lock()
        self.listener_errors = 0
        self._failing: set[str] = set()    # listeners whose error was logged once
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

    def add_listener(self, listener: Listener) -> None:
        """Subscribe ``listener`` from the next sample on (from any thread)."""
        with self._subscribe_lock:
            self._listeners = (*self._listeners, listener)

    def remove_listener(self, listener: Listener) -> None:
        """Unsubscribe ``listener``; it gets nothing after the current pass."""
        with self._subscribe_lock:
            self._listeners = tuple(x for x in self._listeners if x is not listener)

    @property
    def listeners(self) -> tuple[Listener, ...]:
        return self._listeners

    def swap_calibration(self, cal: ActiveCalibration) -> None:
        """Use ``cal`` from the next sample on; it is logged when it takes effect."""
        self.switch.swap(cal)

    def event(self, level: str, message: str, t_wall_ns: int | None = None) -> None:
        """Log an event and hand it to every listener (``/daq/log`` of the open
        session); from any thread."""
        log.log(logging.getLevelName(level.upper()) if level != "fatal" else logging.CRITICAL,
                message)
        self._publish_event(LogEvent(level, message, t_wall_ns or time.time_ns()))

    def _publish_event(self, ev: LogEvent) -> None:
        for listener in self._listeners:
            try:
                listener.on_event(ev)
            except Exception as exc:  # noqa: BLE001 - one bad listener must not stop the rest
                self._listener_failed(listener, exc)

    def _listener_failed(self, listener: Listener, exc: Exception) -> None:
        """Count a listener's exception; log it (with its traceback) once per listener."""
        self.listener_errors += 1
        if listener.name not in self._failing:
            self._failing.add(listener.name)
            log.error("listener %s failed (%s: %s); it keeps being called, further "
                      "failures are only counted", listener.name, type(exc).__name__, exc,
                      exc_info=exc)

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
                text = f"acquisition loop: {type(exc).__name__}: {exc}"
                if text != self.last_error:  # a bug: on record with its traceback, once
                    log.error("internal error in the acquisition loop", exc_info=exc)
                self._error(text)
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
            change = CalibrationChange(cal, time.time_ns())
            for listener in self._listeners:
                try:
                    listener.on_calibration(change)
                except Exception as exc:  # noqa: BLE001 - see _listener_failed
                    self._listener_failed(listener, exc)
        sample = self.driver.read(self.read_timeout)
        for ev in self.driver.pop_events():
            self._publish_event(LogEvent(ev.level, ev.message, ev.t_wall_ns))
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
        last = self._last_sample_ns
        self._last_sample_ns = now
        if self._quiet_warned:
            self._quiet_warned = False
            away = (now - last) / 1e9 if last is not None else 0.0
            self.event("info", f"samples flowing again after {away:.1f} s without any")
        item = TaggedSample(sample, self.switch.current)
        for listener in self._listeners:
            try:
                listener.on_sample(item)
            except Exception as exc:  # noqa: BLE001 - see _listener_failed
                self._listener_failed(listener, exc)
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
