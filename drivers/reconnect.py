"""Devices that go away and come back: the wait-and-reopen loop, and its schedule.

A board behind a USB adapter or a CAN interface can vanish (unplugged, bus-off) and
return. :class:`ReconnectingDriver` owns what that takes, once for every such
driver, as python-can's ``BusABC.recv`` owns its deadline: the loop in
:meth:`ReconnectingDriver._read_internal` reads until a frame or the deadline, and
when the device fails it is closed, an event is emitted, and it is reopened with
exponential backoff (:class:`Backoff`); the wait between attempts and a poll in
progress both end at once when :meth:`Driver.close` is called from another thread.
A backend supplies only ``_open`` (the device, or :class:`DriverIOError`), ``_poll``
(up to one frame from an open device) and ``_shut`` (close it quietly).

The schedule: the first reopen comes ``min_s`` after the loss, each failure doubles
the wait up to ``max_s``, and a success reports how long the device was away. With
``wait_for_port`` / ``wait_for_bus`` a device that cannot be opened at start counts
as lost from then on, and the first reopen is tried at once.
"""

from __future__ import annotations

import abc
import math
import os
import select
import threading
import time
from typing import Any, Callable, Generic, Mapping, TypeVar

from .base import Driver, DriverConfigError, DriverIOError, Frame

__all__ = ["ReconnectingDriver", "Backoff", "check_rate_and_backoff", "RECONNECT_MIN_S",
           "RECONNECT_MAX_S"]

#: Defaults of the ``reconnect_min_s`` and ``reconnect_max_s`` keys, s.
RECONNECT_MIN_S = 0.1
RECONNECT_MAX_S = 2.0

T = TypeVar("T")
D = TypeVar("D")


class Backoff:
    """When to try reopening a lost device; times are ``time.monotonic()`` seconds.

    ``next_attempt``: the earliest time of the next reopen; ``lost_at``: when the
    device was lost, None while it is open.
    """

    def __init__(self, min_s: float, max_s: float) -> None:
        self.min_s, self.max_s = float(min_s), float(max_s)
        self.delay_s = self.min_s
        self.next_attempt = 0.0
        self.lost_at: float | None = None

    def open_or_wait(self, open_device: Callable[[], T], wait: bool) -> tuple[T | None, str]:
        """The first open: ``(device, "")``, or with ``wait`` ``(None, why it failed)``.

        Without ``wait`` the :class:`DriverIOError` propagates. A device not opened
        counts as lost now, with its first reopen due at once.
        """
        try:
            return open_device(), ""
        except DriverIOError as exc:
            if not wait:
                raise
            self.lost_at = time.monotonic()
            return None, str(exc)

    def lost(self) -> None:
        """The device failed now: the first reopen is due ``min_s`` from now."""
        self.lost_at = time.monotonic()
        self.delay_s = self.min_s
        self.next_attempt = self.lost_at + self.delay_s

    def failed(self, now: float) -> None:
        """A reopen at ``now`` failed: double the wait, at most ``max_s``."""
        self.delay_s = min(self.delay_s * 2.0, self.max_s)
        self.next_attempt = now + self.delay_s

    def reopened(self, now: float) -> float:
        """A reopen at ``now`` succeeded; the seconds the device was away."""
        away = now - (self.lost_at or now)
        self.lost_at = None
        return away


def check_rate_and_backoff(config: Mapping[str, Any]) -> None:
    """Reject a ``rate_hz``, ``reconnect_min_s`` or ``reconnect_max_s`` that is not a
    finite positive number, and a minimum above the maximum, naming the key.
    """
    for key in ("rate_hz", "reconnect_min_s", "reconnect_max_s"):
        v = config.get(key)
        if v is not None and not (math.isfinite(v) and v > 0):
            raise DriverConfigError(f"driver.{key}: {v!r} must be a positive number")
    lo = config.get("reconnect_min_s", RECONNECT_MIN_S)
    hi = config.get("reconnect_max_s", RECONNECT_MAX_S)
    if lo > hi:
        raise DriverConfigError(f"driver.reconnect_min_s: {lo!r} exceeds "
                                f"driver.reconnect_max_s = {hi!r}")


class ReconnectingDriver(Driver, Generic[D]):
    """A driver whose device (of type ``D``) may fail and come back; see the module.

    A subclass sets what ``_open`` needs, then calls this ``__init__`` last: it opens
    the device (or, with ``wait_for_device``, starts waiting for it) before anything
    else is allocated, so a failed open leaves nothing to close. ``label`` names the
    device in events (``serial: /dev/ttyUSB0 lost (...)``).
    """

    READS_AHEAD = True                        # _read_internal(0): a poll of what is in

    def __init__(self, label: str, *, rate_hz: float, reconnect_min_s: float,
                 reconnect_max_s: float, wait_for_device: bool) -> None:
        self.label = label
        self._backoff = Backoff(reconnect_min_s, reconnect_max_s)
        self._device: D | None
        self._device, first_failure = self._backoff.open_or_wait(self._open, wait_for_device)
        #: Readable once close() was called: a backend's ``_poll`` may select on it.
        self._wake_fd, self._wake_w = os.pipe()
        self._io_lock = threading.Lock()            # hands the device over, see close
        self._reading = False
        super().__init__(rate_hz=rate_hz)
        if self._device is None:
            self.emit("warning", f"{self.name}: {first_failure}; waiting for it")

    @property
    def connected(self) -> bool:
        """Whether the device is open now (False while waiting to reopen it)."""
        return self._device is not None

    # -- what a backend supplies -----------------------------------------------------------
    @abc.abstractmethod
    def _open(self) -> D:
        """Open the device.

        Raises
        ------
        DriverIOError
            It cannot be opened now (retried with backoff).
        """

    @abc.abstractmethod
    def _poll(self, device: D, timeout: float | None) -> Frame | None:
        """Up to one intact frame within ``timeout`` s (None: no limit; 0: only what is
        there), or None. Returning None early is fine (the loop calls again until its
        deadline); a backend that can should also wake when :attr:`_wake_fd` is readable.

        Raises
        ------
        DriverIOError
            The device failed: it is shut, and reopened with backoff.
        """

    @abc.abstractmethod
    def _shut(self, device: D) -> None:
        """Close the device, ignoring its errors (it may be gone already)."""

    def _lost(self, exc: DriverIOError) -> None:
        """Called when the device failed, after it was shut (drop partial input, count)."""

    # -- the loop ------------------------------------------------------------------------
    def _read_internal(self, timeout: float | None) -> Frame | None:
        with self._io_lock:
            if self._is_shutdown:
                return None
            self._reading = True
        try:
            return self._read_or_reconnect(timeout)
        finally:
            with self._io_lock:
                self._reading = False
                if self._is_shutdown:         # close() came meanwhile and left it to us
                    self._release()

    def _read_or_reconnect(self, timeout: float | None) -> Frame | None:
        deadline = math.inf if timeout is None else time.monotonic() + timeout
        while not self._is_shutdown:
            now = time.monotonic()
            left = max(deadline - now, 0.0)
            device = self._device
            if device is None:
                if now >= self._backoff.next_attempt:
                    self._reopen(now)
                if self._device is None:
                    wait = self._backoff.next_attempt - now
                    if left < wait:           # the deadline comes first
                        if left > 0.0:
                            self._pause(left)
                        return None
                    self._pause(wait)
                continue
            try:
                frame = self._poll(device, None if timeout is None else left)
            except DriverIOError as exc:
                if not self._is_shutdown:     # not close() shutting it from under us
                    self._lose(device, exc)
                continue
            if frame is not None:
                return frame
            if left == 0.0 or time.monotonic() >= deadline:
                return None
        return None

    def _pause(self, seconds: float) -> None:
        """Wait ``seconds``, or less if close() comes meanwhile."""
        select.select([self._wake_fd], [], [], max(seconds, 0.0))

    def _lose(self, device: D, exc: DriverIOError) -> None:
        self._shut(device)
        self._device = None
        self._backoff.lost()
        self.emit("warning", f"{self.name}: {self.label} lost ({exc}); reconnecting")
        self._lost(exc)

    def _reopen(self, now: float) -> None:
        try:
            self._device = self._open()
        except DriverIOError:
            self._backoff.failed(now)
            return
        self.stats.reconnects += 1
        away = self._backoff.reopened(now)
        self.emit("info", f"{self.name}: {self.label} reopened after {away:.1f} s")

    # -- closing -------------------------------------------------------------------------
    def _close_internal(self) -> None:
        """Release the device now, or, if a read is under way in another thread, wake
        it and let it release the device on its way out: closing a device under a
        thread blocked on it neither wakes it nor stops it reading whatever file reuses
        the descriptor next.
        """
        with self._io_lock:
            if self._reading:
                os.write(self._wake_w, b"x")
            else:
                self._release()

    def _release(self) -> None:
        """Shut the device and close the wake pipe; a second call does nothing."""
        if self._device is not None:
            self._shut(self._device)
            self._device = None
        if self._wake_fd >= 0:
            os.close(self._wake_fd)
            os.close(self._wake_w)
            self._wake_fd = self._wake_w = -1
