"""Which of the daemon's counters are moving, and what that says is wrong.

A counter's total (``crc_errors 12``) says little on a daemon that has run for weeks;
what it did in the last few seconds says what is wrong now. :class:`CounterWatch`
keeps a few readings of every counter (the driver's, the writer queue's, the loop's)
and reports the increase over the last ``window_s``; :func:`problems` turns a pattern
of increases into the one line an operator can act on, e.g. bytes arriving while no
frame is valid: a wrong framing or baud rate. ``daqctl status``, the ``STATUS=`` line
and the journal show them.
"""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass

__all__ = ["CounterWatch", "Movement", "Problem", "problems", "COUNTER_NAMES", "NO_VALID_FRAMES"]

#: How each counter reads in a sentence ("3 CRC errors"); others read as their key.
COUNTER_NAMES = {
    "frames": "frames", "gaps": "gaps", "missing": "missing samples",
    "crc_errors": "CRC errors", "invalid": "invalid frames", "bytes_skipped": "bytes skipped",
    "reconnects": "reconnects", "bus_errors": "bus errors", "faults": "faulted samples",
    "queue_overflows": "writer-queue overflows", "loop_errors": "loop errors",
    "writer_deaths": "session-writer restarts",
}

NO_VALID_FRAMES = "bytes arriving but no valid frames: check framing and baud rate"


@dataclass(frozen=True)
class Movement:
    """The increase of each counter over the last ``span_s`` seconds (only those that
    grew); ``window_s`` is the span asked for (``span_s`` is shorter just after start)."""

    span_s: float
    grew: dict[str, int]
    window_s: float


class CounterWatch:
    """Readings of a set of counters over a sliding window; thread-safe.

    :meth:`observe` is called every few seconds (the daemon's status tick) and on
    each ``status`` request; :meth:`movement` compares the counters now with the
    oldest reading kept, which is at least ``window_s`` old once the daemon has run
    that long (before that, the first reading: the counters at start).
    """

    def __init__(self, window_s: float = 10.0) -> None:
        self.window_s = window_s
        self._lock = threading.Lock()
        self._readings: deque[tuple[float, dict[str, int]]] = deque()

    def observe(self, now_s: float, counters: dict[str, int]) -> None:
        with self._lock:
            self._readings.append((now_s, dict(counters)))
            # keep one reading at least window_s old as the baseline, none older
            while len(self._readings) > 1 and self._readings[1][0] <= now_s - self.window_s:
                self._readings.popleft()

    def movement(self, now_s: float, counters: dict[str, int]) -> Movement:
        """What grew since the baseline reading (and :meth:`observe` ``counters``)."""
        self.observe(now_s, counters)
        with self._lock:
            t0, base = self._readings[0]
        grew = {k: v - base.get(k, 0) for k, v in counters.items() if v > base.get(k, 0)}
        return Movement(round(now_s - t0, 1), grew, self.window_s)


@dataclass(frozen=True)
class Problem:
    """One thing wrong: ``kind`` stays the same while it lasts (the journal logs it when
    it appears and when it is gone), ``message`` is the line an operator reads."""

    kind: str
    message: str


def problems(moved: Movement) -> list[Problem]:
    """What the movement says is wrong, most telling first."""
    out: list[Problem] = []
    grew = moved.grew
    if grew.get("bytes_skipped") and not grew.get("frames"):
        out.append(Problem("no_valid_frames", NO_VALID_FRAMES))
    elif grew.get("crc_errors") or grew.get("invalid"):
        bad = grew.get("crc_errors", 0) + grew.get("invalid", 0)
        out.append(Problem("bad_frames", f"{bad} bad frame(s) in the last {moved.span_s:g} s: "
                                         "check the cable, the baud rate and electrical noise"))
    elif not grew.get("frames") and moved.span_s >= moved.window_s:
        out.append(Problem("no_frames", f"no frames in the last {moved.span_s:g} s: is the "
                                        "board powered, connected and sending?"))
    if grew.get("queue_overflows"):
        out.append(Problem("queue_overflows",
                           f"{grew['queue_overflows']} sample(s) dropped by the writer queue "
                           f"in the last {moved.span_s:g} s: the disk is not keeping up"))
    if grew.get("writer_deaths"):
        out.append(Problem("writer_died",
                           f"the session writer thread died {grew['writer_deaths']} time(s) "
                           f"in the last {moved.span_s:g} s and was restarted (the journal "
                           "says why)"))
    return out
