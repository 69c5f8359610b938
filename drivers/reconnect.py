"""Reopening a lost device with exponential backoff (the serial and can drivers).

A driver that loses its device (an unplugged USB adapter, a bus-off controller)
keeps the schedule in a :class:`Backoff`: the first reopen comes ``min_s`` after the
loss, each failure doubles the wait up to ``max_s``, and a success reports how long
the device was away. With ``wait_for_port`` / ``wait_for_bus`` a device that cannot be
opened at start counts as lost from then on, and the first reopen is tried at once.
"""

from __future__ import annotations

import math
import time
from typing import Any, Callable, Mapping, TypeVar

from .base import DriverConfigError, DriverIOError

__all__ = ["Backoff", "check_rate_and_backoff", "RECONNECT_MIN_S", "RECONNECT_MAX_S"]

#: Defaults of the ``reconnect_min_s`` and ``reconnect_max_s`` keys, s.
RECONNECT_MIN_S = 0.1
RECONNECT_MAX_S = 2.0

T = TypeVar("T")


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
