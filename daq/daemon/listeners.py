"""What the acquisition loop hands its consumers, and how they take it without stalling it.

The loop (:mod:`daq.daemon.acquisition`) knows no consumer by name: the live state, the
recorder, the calibration worker, the drift watch and the live view are each a
:class:`Listener` (as python-can's ``Listener`` is to its ``Notifier``), subscribed
with :meth:`AcquisitionLoop.add_listener`. The loop calls a listener in its own
thread for every sample, so a listener must return at once: it copies what it needs
into a :class:`Mailbox` (a bounded deque: one C call, never a wait; a full one drops
the item and counts it) and its own thread drains that at its own pace.

The items are small frozen dataclasses that say what they carry: :class:`TaggedSample`
(a sample and the calibration it was taken under; one object per sample, shared by
every listener), :class:`LogEvent` (a line for ``/daq/log``) and
:class:`CalibrationChange` (a calibration that came into force, in sample order).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import TYPE_CHECKING, Generic, TypeVar

from drivers.base import Sample

if TYPE_CHECKING:
    from .calibration_in_force import ActiveCalibration

__all__ = ["CalibrationChange", "Listener", "LogEvent", "Mailbox", "TaggedSample"]


@dataclass(frozen=True, slots=True)
class TaggedSample:
    """A sample and the calibration in force when it arrived."""

    sample: Sample
    cal: ActiveCalibration


@dataclass(frozen=True, slots=True)
class LogEvent:
    """A line for the log and ``/daq/log``: level (``info``, ``warning``, ``error``,
    ``fatal``), text, wall-clock time in ns."""

    level: str
    message: str
    t_wall_ns: int


@dataclass(frozen=True, slots=True)
class CalibrationChange:
    """A calibration that came into force between two samples, at ``t_wall_ns``."""

    cal: ActiveCalibration
    t_wall_ns: int


class Listener:
    """A consumer of the loop's samples and events. Every method must return at once.

    :meth:`on_sample` and :meth:`on_calibration` are called in the acquisition thread,
    in sample order; :meth:`on_event` from any thread (the loop's driver events and
    the daemon's own lines). An exception from a listener is counted and logged by
    the loop, never lets it stop. The defaults ignore the item.
    """

    #: Shown in ``status`` and in the loop's log when the listener fails.
    name = "listener"

    def on_sample(self, item: TaggedSample) -> None:
        """A new sample."""

    def on_event(self, event: LogEvent) -> None:
        """A line for ``/daq/log``."""

    def on_calibration(self, change: CalibrationChange) -> None:
        """A calibration came into force before the next sample."""


T = TypeVar("T")


class Mailbox(Generic[T]):
    """A bounded, lock-free hand-off from the loop to one consumer thread.

    ``deque.append`` and ``popleft`` are atomic and cost the producer one C call (a
    ``queue.Queue.put`` is a Condition, a lock and a notify in Python, per item); the
    consumer polls (:meth:`drain`) at its own period instead of being woken per item.
    """

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self.overflows = 0                 # items dropped because the box was full
        self._q: deque[T] = deque()

    def put(self, item: T) -> bool:
        """Append ``item``; False (and counted) when the box is full."""
        if len(self._q) >= self.capacity:
            self.overflows += 1
            return False
        self._q.append(item)
        return True

    def put_always(self, item: T) -> None:
        """Append past the bound: a control item (a stop request), never a sample."""
        self._q.append(item)

    def drain(self, limit: int | None = None) -> list[T]:
        """Everything queued so far (at most ``limit`` items), oldest first (items
        appended meanwhile stay)."""
        q = self._q
        n = len(q) if limit is None else min(len(q), limit)
        return [q.popleft() for _ in range(n)]

    def __len__(self) -> int:
        return len(self._q)
