"""The driver contract: one abstract base, plugins found by entry point.

Modelled on python-can's ``BusABC``: a backend implements ``_read_internal`` and
returns a :class:`Frame` (what the board sent) or None on timeout; the public
:meth:`Driver.read` in the base stamps arrival times, works out gaps from the board's
sequence counter and turns the arrival into the board's sample instant
(:mod:`drivers.clock`), so every driver reports them the same way. Backends
register in the entry-point group ``daq.drivers`` (ours do too, in pyproject.toml),
are imported only when named, and validate their own ``[driver]`` keys.
"""

from __future__ import annotations

import abc
import logging
import threading
import time
import warnings
from collections import deque
from dataclasses import dataclass, field
from importlib.metadata import entry_points
from typing import Any, ClassVar, Mapping

from .clock import ClockModel

__all__ = [
    "Frame", "Sample", "DriverStats", "DriverEvent", "Driver",
    "DriverError", "DriverNotAvailable", "DriverConfigError", "DriverIOError",
    "available_drivers", "load_driver", "open_driver", "check_keys",
]

log = logging.getLogger(__name__)

ENTRY_POINT_GROUP = "daq.drivers"


# -- errors ---------------------------------------------------------------------------

class DriverError(Exception):
    """Base of every driver failure at run time."""


class DriverNotAvailable(DriverError):
    """No plugin of that name, or its module failed to import."""


class DriverConfigError(DriverError, ValueError):
    """A bad ``[driver]`` key or value; the message names the key."""


class DriverIOError(DriverError, OSError):
    """The device went away or failed (unplugged adapter, bus-off, closed pty)."""


# -- records --------------------------------------------------------------------------

@dataclass(frozen=True, slots=True)
class Frame:
    """One intact frame as the board sent it: four counts, ``seq`` and ``status``."""

    counts: tuple[int, int, int, int]
    seq: int
    status: int


@dataclass(frozen=True, slots=True)
class Sample:
    """A frame with the instant the board took it and what is known of the gap before it.

    ``t_mono_ns``: the sample instant on ``time.monotonic_ns()``'s clock, estimated
    from ``seq`` and the arrival times (:mod:`drivers.clock`; for intervals);
    ``t_wall_ns``: the same instant on ``time.time_ns()``'s clock (the log time);
    ``gap``: samples missing between the previous sample and this one (0 when
    contiguous), never filled in; ``delay_ns``: how much later the host read it
    (>= 0), so the arrival is ``t_mono_ns + delay_ns``.
    """

    counts: tuple[int, int, int, int]
    seq: int
    status: int
    t_mono_ns: int
    t_wall_ns: int
    gap: int = 0
    delay_ns: int = 0

    @property
    def arrival_mono_ns(self) -> int:
        """``time.monotonic_ns()`` when the host read it."""
        return self.t_mono_ns + self.delay_ns

    @property
    def arrival_wall_ns(self) -> int:
        """``time.time_ns()`` when the host read it."""
        return self.t_wall_ns + self.delay_ns


@dataclass
class DriverStats:
    """Counters a driver keeps; ``daqctl status`` shows them."""

    frames: int = 0
    gaps: int = 0              # gap events
    missing: int = 0           # samples missing in all gaps
    crc_errors: int = 0        # frames failing their CRC or checksum
    invalid: int = 0           # well-framed but invalid (count > 4095, reserved bits)
    bytes_skipped: int = 0     # bytes discarded while resynchronising
    reconnects: int = 0
    bus_errors: int = 0
    faults: int = 0            # samples with a non-zero status

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


@dataclass(frozen=True, slots=True)
class _Counted:
    """A frame read, before the clock stamps it (:meth:`Driver.read`)."""

    frame: Frame
    t_mono: int
    t_wall: int
    gap: int
    index: int
    reset: bool


@dataclass(frozen=True)
class DriverEvent:
    """Something worth a line in the session log (``/daq/log``): reconnect, bus error..."""

    level: str                 # "info" | "warning" | "error"
    message: str
    t_wall_ns: int = field(default_factory=time.time_ns)


# -- the base class ---------------------------------------------------------------------

class Driver(abc.ABC):
    """Abstract driver. Subclasses open their device, then call ``super().__init__``.

    ``seq_modulus``: where the board's counter wraps (65536 serial, 256 CAN).
    ``rate_hz``: the nominal rate, used to tell a wrap from a long outage.
    """

    name: ClassVar[str] = "abstract"
    seq_modulus: int = 65536
    #: See :meth:`_gap`: how far (in seconds of samples) a seq may run ahead of the clock.
    SEQ_JUMP_S: ClassVar[float] = 60.0
    #: A silence longer than this (s) re-anchors the clock model: across it the count may
    #: be ambiguous (CAN's counter wraps in 12.8 s at 20 Hz), the board may have restarted.
    REANCHOR_S: ClassVar[float] = 1.0
    #: At a (re)anchor, frames already waiting are read at once, up to this many seconds
    #: of them: a backlog, stamped at the board's period (:meth:`ClockModel.update_burst`).
    #: Only for a backend that sets :attr:`READS_AHEAD`: its ``_read_internal(0)`` returns
    #: what was received already, at once (the serial and CAN ones do).
    BACKLOG_S: ClassVar[float] = 60.0
    READS_AHEAD: ClassVar[bool] = False
    _is_shutdown: bool = True

    def __init__(self, rate_hz: float = 20.0) -> None:
        self.rate_hz = float(rate_hz)
        self.stats = DriverStats()
        self._events: deque[DriverEvent] = deque(maxlen=1000)
        self._events_lock = threading.Lock()
        self._last: tuple[int, int] | None = None          # (seq, arrival t_mono_ns)
        self.clock = ClockModel(self.rate_hz)
        self._ahead: deque[Sample] = deque()    # a backlog's samples, stamped, not yet read
        self._index = 0                 # samples the board made since the first, gaps too
        self._reconnects_seen = 0
        self._is_shutdown = False

    # -- to implement -------------------------------------------------------------------
    @classmethod
    @abc.abstractmethod
    def from_config(cls, config: Mapping[str, Any]) -> "Driver":
        """Build from the ``[driver]`` table without ``name``; check every key first.

        Raises
        ------
        DriverConfigError
            Naming the unknown key or the bad value.
        """

    @abc.abstractmethod
    def _read_internal(self, timeout: float | None) -> Frame | None:
        """Block up to ``timeout`` s for the next intact frame; None on timeout.

        Raises
        ------
        DriverIOError
            When the device is gone and the driver does not recover by itself.
        """

    def describe(self) -> str:
        """One line for ``daqctl status``: driver and port."""
        return self.name

    def _close_internal(self) -> None:
        """Release the device. Called once."""

    # -- shared behaviour -----------------------------------------------------------------
    def read(self, timeout: float | None = None) -> Sample | None:
        """The next sample, with its instant on the board, or None if none came within
        ``timeout``.

        ``timeout``: seconds; None waits for ever, 0 polls. Drivers that recover from
        a lost device (serial, can) keep returning None while they reconnect.

        Raises
        ------
        DriverIOError
            The device failed in a way the driver does not recover from.
        """
        if self._ahead:
            return self._ahead.popleft()
        frame = self._read_internal(timeout)
        if frame is None:
            return None
        burst = [self._count(frame)]
        if self.READS_AHEAD and (burst[0].reset or self.clock.anchoring):   # waiting with it
            while len(burst) < self.BACKLOG_S * self.rate_hz:
                more = self._read_internal(0)
                if more is None:
                    break
                burst.append(self._count(more))
        start = 0
        for i in range(1, len(burst) + 1):     # stamped in runs between re-anchors
            if i == len(burst) or burst[i].reset:
                run = burst[start:i]
                if run[0].reset:
                    self.clock.reset()             # a replug, a silence, a restart
                stamps = self.clock.update_burst([c.index for c in run],
                                                 [c.t_mono for c in run])
                self._ahead.extend(self._sample(c, t) for c, t in zip(run, stamps))
                start = i
        note = self.clock.rate_note()
        if note is not None:
            self.emit("warning", note)
        return self._ahead.popleft()

    def _count(self, frame: Frame) -> "_Counted":
        """A frame as it arrives: its arrival, the gap before it, its index, and whether
        the clock must start afresh at it."""
        t_mono = time.monotonic_ns()
        t_wall = time.time_ns()
        last = self._last
        gap, counted = self._gap(frame.seq, t_mono)
        reset = (not counted or self.stats.reconnects != self._reconnects_seen
                 or (last is not None and t_mono - last[1] > self.REANCHOR_S * 1e9))
        self._reconnects_seen = self.stats.reconnects
        self._last = (frame.seq, t_mono)
        self._index += gap + 1
        return _Counted(frame, t_mono, t_wall, gap, self._index, reset)

    def _sample(self, c: "_Counted", t_sample: int) -> Sample:
        delay = c.t_mono - t_sample
        st = self.stats
        st.frames += 1
        if c.frame.status:
            st.faults += 1
        if c.gap:
            st.gaps += 1
            st.missing += c.gap
        return Sample(c.frame.counts, c.frame.seq, c.frame.status, t_sample, c.t_wall - delay,
                      c.gap, delay)

    def _gap(self, seq: int, t_mono: int) -> tuple[int, bool]:
        """Samples missing before ``seq``, and whether they were counted (rather than
        estimated from the clock): the count congruent to the seq step that best
        matches the elapsed time (a counter wraps quickly on CAN).

        Across a silence longer than a wrap the count of wraps comes from the clock. A
        step more than :attr:`SEQ_JUMP_S` seconds' worth of samples beyond what the
        elapsed time allows cannot be a gap (samples do not come faster than the
        rate): the board's counter restarted or jumped. The gap is then estimated
        from the clock alone, and an event says so.
        """
        if self._last is None:
            return 0, True
        last_seq, last_t = self._last
        m = self.seq_modulus
        step = (seq - last_seq) % m or m          # a repeated seq means a full wrap
        expected = (t_mono - last_t) * 1e-9 * self.rate_hz
        if expected > m:                            # longer than a wrap: use the clock
            step += m * int(round((expected - step) / m))
            return max(step - 1, 0), False
        if step > expected + self.SEQ_JUMP_S * self.rate_hz:
            estimate = max(int(round(expected)) - 1, 0)
            self.emit("warning", f"seq jumped from {last_seq} to {seq} after "
                                 f"{expected / self.rate_hz:.2f} s (board restarted?); "
                                 f"gap estimated from the clock: {estimate}")
            return estimate, False
        return max(step - 1, 0), True

    def emit(self, level: str, message: str) -> None:
        """Record an event for the session log (thread-safe)."""
        getattr(log, level)(message)
        with self._events_lock:
            self._events.append(DriverEvent(level, message))

    def pop_events(self) -> list[DriverEvent]:
        """Events since the last call, oldest first."""
        if not self._events:          # the usual case, once per sample: skip the lock
            return []
        with self._events_lock:
            out = list(self._events)
            self._events.clear()
        return out

    def close(self) -> None:
        """Release the device; safe to call twice."""
        if not self._is_shutdown:
            self._is_shutdown = True
            self._close_internal()

    def __enter__(self) -> "Driver":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        if not self._is_shutdown:
            warnings.warn(f"driver {self.name} was not closed", ResourceWarning, stacklevel=2)
            try:
                self.close()
            except Exception:  # noqa: BLE001 - best effort in a finaliser
                pass


# -- configuration helpers ----------------------------------------------------------------

def check_keys(driver: str, config: Mapping[str, Any],
               allowed: Mapping[str, type | tuple[type, ...]],
               prefix: str = "driver") -> None:
    """Reject keys not in ``allowed`` and values of the wrong type, naming the key.

    ``prefix`` is the table's dotted name in the file (``driver.faults`` for a sub-table).
    """
    for key, value in config.items():
        if key not in allowed:
            raise DriverConfigError(
                f"{prefix}.{key}: unknown key for driver {driver!r} "
                f"(expected one of: {', '.join(sorted(allowed))})")
        types = allowed[key]
        if isinstance(value, bool) and bool not in (types if isinstance(types, tuple) else (types,)):
            raise DriverConfigError(f"{prefix}.{key}: expected {_tname(types)}, got {value!r}")
        if not isinstance(value, types):
            raise DriverConfigError(f"{prefix}.{key}: expected {_tname(types)}, got {value!r}")


def _tname(types: type | tuple[type, ...]) -> str:
    ts = types if isinstance(types, tuple) else (types,)
    return " or ".join({int: "an integer", float: "a number", str: "a string",
                        bool: "true or false", dict: "a table", list: "a list"}.get(t, t.__name__)
                       for t in ts)


# -- plugins ----------------------------------------------------------------------------

def available_drivers() -> dict[str, str]:
    """Installed drivers: name -> "module:attr", from the entry-point group."""
    return {ep.name: ep.value for ep in entry_points(group=ENTRY_POINT_GROUP)}


def load_driver(name: str) -> type[Driver]:
    """The driver class registered as ``name``, imported now.

    Raises
    ------
    DriverNotAvailable
        No such plugin (the message lists what is installed), or its import failed.
    """
    eps = {ep.name: ep for ep in entry_points(group=ENTRY_POINT_GROUP)}
    if name not in eps:
        raise DriverNotAvailable(
            f"no driver named {name!r} (installed: {', '.join(sorted(eps)) or 'none'})")
    try:
        cls = eps[name].load()
    except Exception as exc:  # noqa: BLE001 - any import failure is "not available"
        raise DriverNotAvailable(
            f"driver {name!r} could not be loaded from {eps[name].value}: {exc}") from exc
    if not (isinstance(cls, type) and issubclass(cls, Driver)):
        raise DriverNotAvailable(f"driver {name!r} ({eps[name].value}) is not a Driver subclass")
    return cls


def open_driver(table: Mapping[str, Any]) -> Driver:
    """Open the driver a ``[driver]`` table names, passing it the other keys."""
    if "name" not in table:
        raise DriverConfigError("driver.name: missing (which driver to use)")
    name = table["name"]
    if not isinstance(name, str):
        raise DriverConfigError(f"driver.name: expected a string, got {name!r}")
    cls = load_driver(name)
    return cls.from_config({k: v for k, v in table.items() if k != "name"})
