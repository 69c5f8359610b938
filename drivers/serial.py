"""The ``serial`` driver: the board on a serial port, spec 5.1 (binary) or 5.2 (ASCII).

The port is opened exclusively (pyserial's ``flock``). Bytes go through an
incremental parser of :mod:`drivers.framing`, which resynchronises and counts what it
rejects. When the port fails (a USB adapter unplugged: the device node and its
``/dev/serial/by-id`` link vanish, and may come back as another node behind the same
link), the driver reopens the configured path with exponential backoff inside
:meth:`read` (the loop of :class:`~drivers.reconnect.ReconnectingDriver`), emitting an
event on loss and on recovery; the samples lost meanwhile show as a gap on the next
sample. Bytes the OS buffered before an open are kept
(pyserial would discard them), so they come late, stamped when read, rather than not
at all.

``[driver]`` keys: ``port`` (required), ``baudrate`` (115200), ``framing``
(``binary`` | ``ascii`` | ``auto``; default ``binary``), ``rate_hz`` (20, the board's
nominal rate, to tell a seq wrap from an outage), ``exclusive`` (true),
``reconnect_min_s`` (0.1) and ``reconnect_max_s`` (2) for the backoff, ``wait_for_port``
(false: a port that cannot be opened at start is an error; true: keep trying),
``flush_on_open`` (false: bytes the port held before the first open are kept, see
:class:`_Port`; true: discarded, as pyserial does).

pyserial opens and configures the port, but :meth:`read` does its own reading: one
``select`` on the port and on the pipe :meth:`close` writes, with the time left to the
deadline, then one ``os.read`` of what is there. pyserial's read loop costs two
selects, two reads and two ioctls per frame and polls in Python-level timeouts: at
the board's 20 Hz, a quarter of the driver's CPU (``bench/bench_driver_cpu.py``). A
frame is returned as soon as its last byte is in; ``close()`` from another thread
ends a blocked read at once, also one waiting to reconnect.
"""

from __future__ import annotations

import os
import select
from collections import deque
from typing import Any, Mapping

import serial as pyserial

from .base import DriverConfigError, DriverIOError, Frame, check_keys
from .framing import FRAMINGS, make_parser
from .reconnect import (RECONNECT_MAX_S, RECONNECT_MIN_S, ReconnectingDriver,
                        check_rate_and_backoff)

__all__ = ["SerialDriver"]

#: The most one ``os.read`` of the port takes, bytes (a frame is 15, a line about 40).
_READ_BYTES = 4096


class _Port(pyserial.Serial):  # type: ignore[misc]  # pyserial ships no type hints
    """pyserial's port, optionally opened without discarding what the OS buffered.

    pyserial flushes the input on open. What a port holds before it is opened can
    only have come from the board (a USB adapter holds nothing; a pty holds what its
    master wrote), so by default it is kept: those samples arrive late, stamped when
    read, but none is lost. ``flush_on_open`` restores pyserial's flush for the first
    open; a reopen after an outage never flushes (that would drop samples the board
    sent while the driver was backing off).
    """

    keep_input_on_open = False
    _opening = False

    def open(self) -> None:
        self._opening = True
        try:
            super().open()
        finally:
            self._opening = False

    def _reset_input_buffer(self) -> None:
        if self._opening and self.keep_input_on_open:
            return
        super()._reset_input_buffer()


class SerialDriver(ReconnectingDriver[pyserial.Serial]):
    """The board behind a serial port (a USB adapter, a UART, a pseudo-terminal)."""

    name = "serial"
    seq_modulus = 65536
    KEYS: dict[str, type | tuple[type, ...]] = {
        "port": str, "baudrate": int, "framing": str, "rate_hz": (int, float),
        "exclusive": bool, "reconnect_min_s": (int, float), "reconnect_max_s": (int, float),
        "wait_for_port": bool, "flush_on_open": bool}

    def __init__(self, port: str, *, baudrate: int = 115200, framing: str = "binary",
                 rate_hz: float = 20.0, exclusive: bool = True,
                 reconnect_min_s: float = RECONNECT_MIN_S,
                 reconnect_max_s: float = RECONNECT_MAX_S, wait_for_port: bool = False,
                 flush_on_open: bool = False) -> None:
        self.port = port
        self.baudrate = baudrate
        self.framing = framing
        self.exclusive = exclusive
        self._parser = make_parser(framing)
        self._pending: deque[Frame] = deque()
        self._keep_input = not flush_on_open       # the first open only: see _Port
        super().__init__(port, rate_hz=rate_hz, reconnect_min_s=reconnect_min_s,
                         reconnect_max_s=reconnect_max_s, wait_for_device=wait_for_port)

    @classmethod
    def from_config(cls, config: Mapping[str, Any]) -> "SerialDriver":
        check_keys(cls.name, config, cls.KEYS)
        if "port" not in config:
            raise DriverConfigError("driver.port: missing (the serial device, e.g. "
                                    "/dev/serial/by-id/usb-...)")
        if not config["port"]:
            raise DriverConfigError("driver.port: empty")
        baud = config.get("baudrate", 115200)
        if baud not in pyserial.Serial.BAUDRATES and not 50 <= baud <= 12_000_000:
            raise DriverConfigError(f"driver.baudrate: {baud!r} is not a baud rate")
        framing = config.get("framing", "binary")
        if framing not in FRAMINGS:
            raise DriverConfigError(
                f"driver.framing: {framing!r} is not one of {', '.join(FRAMINGS)}")
        check_rate_and_backoff(config)
        return cls(config["port"], **{k: v for k, v in config.items() if k != "port"})

    def describe(self) -> str:
        framing = self.framing
        detected = getattr(self._parser, "detected", None)
        if detected:
            framing += f"->{detected}"
        state = "" if self.connected else " (disconnected)"
        return f"serial {self.port} {self.baudrate} baud {framing}{state}"

    # -- the device: open, poll, shut -------------------------------------------------------
    def _open(self) -> pyserial.Serial:
        """Open the port, keeping what the OS buffered except at a first open with
        ``flush_on_open`` (see :class:`_Port`)."""
        port = _Port(None, self.baudrate, exclusive=self.exclusive)
        port.port = self.port
        port.keep_input_on_open, self._keep_input = self._keep_input, True
        try:
            port.open()
        except (pyserial.SerialException, OSError, ValueError) as exc:
            raise DriverIOError(f"cannot open {self.port}: {exc}") from exc
        return port

    def _poll(self, device: pyserial.Serial, timeout: float | None) -> Frame | None:
        if not self._pending:
            data = self._read_port(device, timeout)
            if data:
                self._pending.extend(self._parser.feed(data))
                self._sync_counts()
        return self._pending.popleft() if self._pending else None

    def _read_port(self, ser: pyserial.Serial, wait: float | None) -> bytes:
        """What the port holds within ``wait`` s (None: until it holds something), or
        b"" on timeout and on close(). Python retries EINTR itself (PEP 475).

        Raises
        ------
        DriverIOError
            The port failed (EIO: a pty whose board side closed; readable but empty:
            a USB adapter unplugged, as pyserial reports it).
        """
        fd = ser.fd
        try:
            ready, _, _ = select.select([fd, self._wake_fd], [], [], wait)
            if fd not in ready:               # timed out, or close() wrote the wake pipe
                return b""
            data = os.read(fd, _READ_BYTES)
        except BlockingIOError:               # readable, then drained: nothing after all
            return b""
        except OSError as exc:
            raise DriverIOError(str(exc)) from exc
        if not data:
            raise DriverIOError("readable but no data (device disconnected?)")
        return data

    def _shut(self, device: pyserial.Serial) -> None:
        try:
            device.close()
        except (pyserial.SerialException, OSError):
            pass

    def _lost(self, exc: DriverIOError) -> None:
        """Drop the partial frame: the next port's bytes do not continue it."""
        self._parser.reset()
        self._sync_counts()

    def _sync_counts(self) -> None:
        c = self._parser.counts
        st = self.stats
        st.crc_errors, st.invalid, st.bytes_skipped = c.crc_errors, c.invalid, c.bytes_skipped
