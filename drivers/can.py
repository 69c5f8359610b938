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
``recv`` are counted in ``bus_errors``; error frames and state changes are reported as
events, at most one per second with the count in between. An exception also reopens
the bus with backoff (the loop of :class:`~drivers.reconnect.ReconnectingDriver`), which
is how an adapter that went away or a bus-off controller comes back.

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

from .base import DriverConfigError, DriverIOError, Frame, check_keys
from .framing import CanLayout, DbcLayout, FrameError, Lvdt53Layout
from .reconnect import (RECONNECT_MAX_S, RECONNECT_MIN_S, ReconnectingDriver,
                        check_rate_and_backoff)

__all__ = ["CanDriver"]

#: SocketCAN error-frame class bits (linux/can/error.h) worth naming.
_CAN_ERR_BUSOFF = 0x40
_CAN_ERR_CRTL = 0x04
_EVENT_INTERVAL_S = 1.0
#: The longest one ``recv`` waits, s: python-can cannot wake it, so this bounds how long
#: a close() from another thread waits for a read on a silent bus to end.
_RECV_MAX_S = 0.2


class CanDriver(ReconnectingDriver[can.BusABC]):
    """The board on a CAN bus, through any python-can interface."""

    name = "can"
    KEYS: dict[str, type | tuple[type, ...]] = {"interface": str, "channel": (str, int), "bitrate": int, "frame_id": int,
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
        self._pending_errors = 0
        self._last_event = -math.inf
        self._state = can.BusState.ACTIVE
        self._next_state_check = 0.0
        super().__init__(f"{interface}:{channel}", rate_hz=rate_hz,
                         reconnect_min_s=reconnect_min_s, reconnect_max_s=reconnect_max_s,
                         wait_for_device=wait_for_bus)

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
        state = "" if self.connected else " (reconnecting)"
        layout = (f" dbc {self.layout.path.name}" if isinstance(self.layout, DbcLayout) else "")
        return (f"can {self.interface}:{self.channel} {self.bitrate} bit/s "
                f"id {self.frame_id:#x}{layout}{state}")

    # -- the bus: open, poll, shut -----------------------------------------------------------
    def _open(self) -> can.BusABC:
        try:
            return can.Bus(interface=self.interface, channel=self.channel, bitrate=self.bitrate,
                           **self._bus_options)
        except can.CanInterfaceNotImplementedError as exc:
            raise DriverConfigError(f"driver.interface: {self.interface!r} unusable here: "
                                    f"{exc}") from exc
        except (can.CanError, OSError, ValueError, TypeError) as exc:
            raise DriverIOError(f"cannot open {self.interface} channel "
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

    def _error_frame(self, msg: can.Message) -> None:
        cls = msg.arbitration_id
        kind = ("bus-off" if cls & _CAN_ERR_BUSOFF else
                "controller problem" if cls & _CAN_ERR_CRTL else "error frame")
        self._bus_error(f"{kind} (class {cls:#x}, data {bytes(msg.data).hex(' ')})")

    def _check_state(self, bus: can.BusABC, now: float) -> None:
        """Report changes of the controller state (error-passive, bus-off), once a second.

        Interfaces that do not track it (``state`` raises or stays ACTIVE) cost nothing.
        """
        if now < self._next_state_check:
            return
        self._next_state_check = now + _EVENT_INTERVAL_S
        try:
            state = bus.state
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

    def _poll(self, device: can.BusABC, timeout: float | None) -> Frame | None:
        self._check_state(device, time.monotonic())
        try:
            msg = device.recv(_RECV_MAX_S if timeout is None else min(timeout, _RECV_MAX_S))
        except ValueError:                     # a garbled line from a serial adapter
            self.stats.invalid += 1
            return None
        except (can.CanError, OSError) as exc:
            raise DriverIOError(str(exc)) from exc
        if msg is None:
            return None
        if msg.is_error_frame:
            self._error_frame(msg)
            return None
        if (msg.arbitration_id != self.frame_id or msg.is_extended_id != self.extended_id
                or msg.is_remote_frame):
            return None                        # other traffic on the bus
        try:
            return self.layout.decode(bytes(msg.data))
        except FrameError:
            self.stats.invalid += 1
            return None

    def _lost(self, exc: DriverIOError) -> None:
        """A failed interface is a bus error too (docs/drivers.md, the counters)."""
        self.stats.bus_errors += 1

    def _shut(self, device: can.BusABC) -> None:
        try:
            device.shutdown()
        except (can.CanError, OSError):
            pass
