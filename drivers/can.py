"""The ``can`` driver: the board on a CAN bus through python-can (spec 5.3).

Any python-can interface works by configuration alone (``socketcan``, ``slcan``,
``pcan``, ``kvaser``, ``virtual``, ...): ``interface``, ``channel`` and ``bitrate`` go
to :class:`can.Bus`, and ``bus_options`` carries the interface's own keyword
arguments (``tty_baudrate``, ``sleep_after_open`` for slcan, ``receive_own_messages``
...). Payloads are decoded by the built-in 5.3 layout, or by the message of a DBC
file (``dbc``, optionally ``message`` and ``signals``) for a board with another layout.

Frames are read in the caller's thread (no :class:`can.Notifier`, whose thread dies on
the first exception). Error frames (bus-off included), changes of the controller's
``state`` (for interfaces that track it: error-passive, bus-off) and exceptions from
``recv`` are counted in ``bus_errors`` and reported as events, at most one per second
with the count in between; an exception also reopens the bus with backoff, which is how
an adapter that went away or a bus-off controller comes back.

``[driver]`` keys: ``interface`` (required), ``channel`` (required), ``bitrate``
(500000), ``frame_id`` (0x181), ``extended_id`` (false), ``dbc``, ``message``,
``signals`` (table: field -> DBC signal name), ``rate_hz`` (20), ``bus_options``
(table), ``reconnect_min_s`` (0.1), ``reconnect_max_s`` (2), ``wait_for_bus`` (false:
an interface that cannot be opened at start is an error; true: keep trying).
"""

from __future__ import annotations

import math
import time
from typing import Any, Mapping

import can

from .base import Driver, DriverConfigError, DriverIOError, Frame, check_keys
from .framing import CanLayout, DbcLayout, FrameError, Lvdt53Layout
from .reconnect import (RECONNECT_MAX_S, RECONNECT_MIN_S, Backoff,
                        check_rate_and_backoff)

__all__ = ["CanDriver"]

#: SocketCAN error-frame class bits (linux/can/error.h) worth naming.
_CAN_ERR_BUSOFF = 0x40
_CAN_ERR_CRTL = 0x04
_EVENT_INTERVAL_S = 1.0


class CanDriver(Driver):
    """The board on a CAN bus, through any python-can interface."""

    name = "can"
    KEYS = {"interface": str, "channel": (str, int), "bitrate": int, "frame_id": int,
            "extended_id": bool, "dbc": str, "message": str, "signals": dict,
            "rate_hz": (int, float), "bus_options": dict, "reconnect_min_s": (int, float),
            "reconnect_max_s": (int, float), "wait_for_bus": bool}

    def __init__(self, interface: str, channel: str | int, *, bitrate: int = 500000,
                 frame_id: int | None = None, extended_id: bool = False,
                 layout: CanLayout | None = None, rate_hz: float = 20.0,
                 bus_options: Mapping[str, Any] | None = None,
                 reconnect_min_s: float = RECONNECT_MIN_S,
                 reconnect_max_s: float = RECONNECT_MAX_S, wait_for_bus: bool = False) -> None:
        self.interface = interface
        self.channel = channel
        self.bitrate = bitrate
        self.layout: CanLayout = layout or Lvdt53Layout()
        self.frame_id = (frame_id if frame_id is not None
                         else getattr(self.layout, "frame_id", 0x181))
        self.extended_id = extended_id
        self.seq_modulus = self.layout.seq_modulus
        self._bus_options = dict(bus_options or {})
        self._backoff = Backoff(reconnect_min_s, reconnect_max_s)
        self._pending_errors = 0
        self._last_event = -math.inf
        self._state = can.BusState.ACTIVE
        self._next_state_check = 0.0
        self._bus: can.BusABC | None
        self._bus, first_failure = self._backoff.open_or_wait(self._open, wait_for_bus)
        super().__init__(rate_hz=rate_hz)
        if self._bus is None:
            self.emit("warning", f"{first_failure}; waiting for it")

    @classmethod
    def from_config(cls, config: Mapping[str, Any]) -> "CanDriver":
        check_keys(cls.name, config, cls.KEYS)
        for key in ("interface", "channel"):
            if key not in config:
                raise DriverConfigError(f"driver.{key}: missing (e.g. interface = \"socketcan\", "
                                        f"channel = \"can0\")")
        if config["interface"] not in can.VALID_INTERFACES:
            raise DriverConfigError(
                f"driver.interface: {config['interface']!r} is not a python-can interface "
                f"(installed: {', '.join(sorted(can.VALID_INTERFACES))})")
        if not 0 < config.get("bitrate", 500000) <= 1_000_000:
            raise DriverConfigError(f"driver.bitrate: {config['bitrate']!r} is not a classic "
                                    "CAN bit rate (1..1000000)")
        ext = config.get("extended_id", False)
        fid = config.get("frame_id")
        if fid is not None and not 0 <= fid < (1 << (29 if ext else 11)):
            raise DriverConfigError(f"driver.frame_id: {fid:#x} does not fit a "
                                    f"{'29' if ext else '11'}-bit identifier")
        check_rate_and_backoff(config)
        if "dbc" in config:
            try:
                layout: CanLayout = DbcLayout(config["dbc"],
                                              frame_id=fid if fid is not None else 0x181,
                                              message=config.get("message"),
                                              signals=config.get("signals"))
            except ValueError as exc:
                raise DriverConfigError(f"driver.dbc: {exc}") from None
        else:
            for key in ("message", "signals"):
                if key in config:
                    raise DriverConfigError(f"driver.{key}: only meaningful with driver.dbc")
            layout = Lvdt53Layout()
        kwargs = {k: config[k] for k in ("bitrate", "extended_id", "rate_hz", "bus_options",
                                         "reconnect_min_s", "reconnect_max_s", "wait_for_bus")
                  if k in config}
        return cls(config["interface"], config["channel"], frame_id=fid, layout=layout, **kwargs)

    def describe(self) -> str:
        state = "" if self._bus is not None else " (reconnecting)"
        layout = (f" dbc {self.layout.path.name}" if isinstance(self.layout, DbcLayout) else "")
        return (f"can {self.interface}:{self.channel} {self.bitrate} bit/s "
                f"id {self.frame_id:#x}{layout}{state}")

    # -- the bus -------------------------------------------------------------------------
    def _open(self) -> can.BusABC:
        try:
            return can.Bus(interface=self.interface, channel=self.channel, bitrate=self.bitrate,
                           **self._bus_options)
        except can.CanInterfaceNotImplementedError as exc:
            raise DriverConfigError(f"driver.interface: {self.interface!r} unusable here: "
                                    f"{exc}") from exc
        except (can.CanError, OSError, ValueError, TypeError) as exc:
            raise DriverIOError(f"can: cannot open {self.interface} channel "
                                f"{self.channel!r}: {exc}") from exc

    def _bus_error(self, what: str) -> None:
        """Count a bus error; report it, coalescing bursts to one event per second."""
        self.stats.bus_errors += 1
        self._pending_errors += 1
        now = time.monotonic()
        if now - self._last_event >= _EVENT_INTERVAL_S:
            extra = (f" ({self._pending_errors - 1} more since the last report)"
                     if self._pending_errors > 1 else "")
            self.emit("warning", f"can: {what}{extra}")
            self._pending_errors = 0
            self._last_event = now

    def _lose(self, exc: BaseException) -> None:
        self._bus_error(f"{self.interface}:{self.channel} failed ({exc}); reopening")
        try:
            if self._bus is not None:
                self._bus.shutdown()
        except (can.CanError, OSError):
            pass
        self._bus = None
        self._backoff.lost()

    def _try_reopen(self, now: float) -> None:
        try:
            self._bus = self._open()
        except (DriverIOError, DriverConfigError):
            self._backoff.failed(now)
            return
        self.stats.reconnects += 1
        away = self._backoff.reopened(now)
        self.emit("info", f"can: {self.interface}:{self.channel} reopened after {away:.1f} s")

    def _error_frame(self, msg: can.Message) -> None:
        cls = msg.arbitration_id
        kind = ("bus-off" if cls & _CAN_ERR_BUSOFF else
                "controller problem" if cls & _CAN_ERR_CRTL else "error frame")
        self._bus_error(f"{kind} (class {cls:#x}, data {bytes(msg.data).hex(' ')})")

    def _check_state(self, now: float) -> None:
        """Report changes of the controller state (error-passive, bus-off), once a second.

        Interfaces that do not track it (``state`` raises or stays ACTIVE) cost nothing.
        """
        if now < self._next_state_check or self._bus is None:
            return
        self._next_state_check = now + _EVENT_INTERVAL_S
        try:
            state = self._bus.state
        except (NotImplementedError, can.CanError, OSError):
            return
        if state != self._state:
            if state == can.BusState.ACTIVE:
                self.emit("info", f"can: controller back to {state.name}")
            else:
                self._bus_error(f"controller {state.name}"
                                + (" (bus-off or error-passive)" if state == can.BusState.ERROR
                                   else ""))
            self._state = state

    def _read_internal(self, timeout: float | None) -> Frame | None:
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            if self._is_shutdown:             # closed from another thread: do not reopen
                return None
            now = time.monotonic()
            left = None if deadline is None else deadline - now
            if left is not None and left < 0:
                return None
            bus = self._bus
            if bus is None:
                if now >= self._backoff.next_attempt:
                    self._try_reopen(now)
                if self._bus is None:
                    next_attempt = self._backoff.next_attempt
                    wake = next_attempt if deadline is None else min(next_attempt, deadline)
                    time.sleep(max(wake - now, 0.0))
                    if timeout == 0:
                        return None
                continue
            self._check_state(now)
            try:
                msg = bus.recv(_EVENT_INTERVAL_S if left is None else min(left, _EVENT_INTERVAL_S))
            except ValueError:                 # a garbled line from a serial adapter
                self.stats.invalid += 1
                continue
            except (can.CanError, OSError) as exc:
                if self._is_shutdown:         # close() shut the bus from under us
                    return None
                self._lose(exc)
                continue
            if msg is None:
                if timeout == 0:
                    return None
                continue
            if msg.is_error_frame:
                self._error_frame(msg)
                continue
            if (msg.arbitration_id != self.frame_id or msg.is_extended_id != self.extended_id
                    or msg.is_remote_frame):
                continue                       # other traffic on the bus
            try:
                return self.layout.decode(bytes(msg.data))
            except FrameError:
                self.stats.invalid += 1

    def _close_internal(self) -> None:
        if self._bus is not None:
            try:
                self._bus.shutdown()
            except (can.CanError, OSError):
                pass
            self._bus = None
