"""The ADC board's wire formats (spec section 5): encoders and incremental parsers.

Pure code over bytes, no I/O, so it can be fuzzed. A parser object is fed chunks
as they arrive (:meth:`StreamParser.feed`) and keeps the incomplete tail between
calls; it returns the intact frames, in order, and counts what it threw away in its
:class:`ParseCounts`. A stream may start mid-frame. Resynchronisation is always one
byte past a rejected start (sync ``A5 5A`` or ``$``), so a false sync inside a
corrupted frame cannot swallow the good frame that follows it.

CAN payloads (5.3) are decoded by :class:`Lvdt53Layout` (the built-in bit packing) or
by :class:`DbcLayout` (any layout a DBC file describes, via cantools).
"""

from __future__ import annotations

import binascii
import re
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Protocol

from .base import Frame

__all__ = [
    "FrameError", "ParseCounts", "StreamParser", "BinaryParser", "AsciiParser", "AutoParser",
    "make_parser", "FRAMINGS", "encode_binary", "encode_ascii", "crc16_ccitt_false",
    "nmea_checksum", "BINARY_SYNC", "BINARY_FRAME_LEN", "CanLayout", "Lvdt53Layout",
    "DbcLayout", "encode_can", "FIELDS",
]

BINARY_SYNC = b"\xa5\x5a"
BINARY_FRAME_LEN = 15
_BINARY_BODY = struct.Struct("<HHHHHB")          # seq, c1..c4, status (bytes 2..12)
_COUNT_MAX = 4095
_STATUS_RESERVED = 0xF0
#: Longest ASCII line a board can send (``$LVDT,65535,4095,4095,4095,4095,15*XX\r\n``
#: is 40 bytes); a ``$`` with no line end within this many bytes is a broken line.
ASCII_MAX_LINE = 64
FRAMINGS = ("binary", "ascii", "auto")
#: The fields every layout yields, in :class:`Frame` order.
FIELDS = ("c1", "c2", "c3", "c4", "seq", "status")


class FrameError(ValueError):
    """A frame that is well delimited but cannot be data (bad count, reserved bits)."""


def crc16_ccitt_false(data: bytes) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no final xor)."""
    return binascii.crc_hqx(data, 0xFFFF)


def nmea_checksum(body: bytes) -> int:
    """XOR of every byte of ``body`` (the bytes between ``$`` and ``*``)."""
    x = 0
    for b in body:
        x ^= b
    return x


def _check_frame(counts: tuple[int, ...], seq: int, status: int, seq_max: int) -> None:
    """Raise FrameError unless every field is in range (spec 5.1 / 5.2)."""
    for i, c in enumerate(counts, 1):
        if not 0 <= c <= _COUNT_MAX:
            raise FrameError(f"c{i} = {c} outside 0..{_COUNT_MAX}")
    if not 0 <= seq <= seq_max:
        raise FrameError(f"seq = {seq} outside 0..{seq_max}")
    if not 0 <= status <= 0xFF or status & _STATUS_RESERVED:
        raise FrameError(f"status = {status:#x} has reserved bits 4..7 set")


# -- encoders (the board's side; the emulator and the tests use them) -------------------

def encode_binary(frame: Frame) -> bytes:
    """Spec 5.1: the 15-byte binary frame for ``frame``."""
    _check_frame(frame.counts, frame.seq, frame.status, 0xFFFF)
    body = _BINARY_BODY.pack(frame.seq, *frame.counts, frame.status)
    return BINARY_SYNC + body + struct.pack("<H", crc16_ccitt_false(body))


def encode_ascii(frame: Frame) -> bytes:
    """Spec 5.2: ``$LVDT,<seq>,<c1>,<c2>,<c3>,<c4>,<status>*XX\\r\\n``."""
    _check_frame(frame.counts, frame.seq, frame.status, 0xFFFF)
    body = "LVDT,{},{},{},{},{},{}".format(frame.seq, *frame.counts, frame.status).encode()
    return b"$" + body + b"*%02X\r\n" % nmea_checksum(body)


# -- stream parsers -----------------------------------------------------------------------

@dataclass
class ParseCounts:
    """What a parser rejected. Field names match :class:`drivers.base.DriverStats`.

    ``crc_errors``: frames failing their CRC (binary) or checksum (ASCII);
    ``invalid``: frames whose check passed but whose fields cannot be data, and ASCII
    lines too malformed to check; ``bytes_skipped``: every byte not part of an
    accepted frame (noise, rejected frames, a tail dropped by :meth:`reset`).
    """

    crc_errors: int = 0
    invalid: int = 0
    bytes_skipped: int = 0


class StreamParser(Protocol):
    """What the serial driver needs of a framing."""

    counts: ParseCounts
    name: str

    def feed(self, data: bytes) -> list[Frame]:
        """Append ``data``; return the frames completed by it, in order."""

    def reset(self) -> None:
        """Forget the buffered tail (the link was cut); count it as skipped."""


class BinaryParser:
    """Incremental parser of spec 5.1 frames."""

    name = "binary"

    def __init__(self) -> None:
        self.counts = ParseCounts()
        self._buf = bytearray()

    def feed(self, data: bytes) -> list[Frame]:
        buf = self._buf
        buf += data
        out: list[Frame] = []
        pos = 0
        n = len(buf)
        counts = self.counts
        unpack = _BINARY_BODY.unpack_from
        crc = binascii.crc_hqx
        while True:
            i = buf.find(BINARY_SYNC, pos)
            if i < 0:
                # keep a trailing A5: it may be the first half of the next sync
                keep = n - 1 if n > pos and buf[n - 1] == 0xA5 else n
                counts.bytes_skipped += keep - pos
                pos = keep
                break
            counts.bytes_skipped += i - pos
            pos = i
            if n - i < BINARY_FRAME_LEN:
                break
            if crc(buf[i + 2:i + 13], 0xFFFF) != buf[i + 13] | (buf[i + 14] << 8):
                counts.crc_errors += 1
                counts.bytes_skipped += 1
                pos = i + 1
                continue
            seq, c1, c2, c3, c4, status = unpack(buf, i + 2)
            if (c1 | c2 | c3 | c4) > _COUNT_MAX or status & _STATUS_RESERVED:
                counts.invalid += 1
                counts.bytes_skipped += 1
                pos = i + 1
                continue
            out.append(Frame((c1, c2, c3, c4), seq, status))
            pos = i + BINARY_FRAME_LEN
        del buf[:pos]
        return out

    def reset(self) -> None:
        self.counts.bytes_skipped += len(self._buf)
        self._buf.clear()


#: Fields are plain decimal digits (leading zeros allowed); ranges are checked after.
_ASCII_LINE = re.compile(rb"\$(LVDT,(\d+),(\d+),(\d+),(\d+),(\d+),(\d+))\*([0-9A-F]{2})\r\n")
_ASCII_CHECKED = re.compile(rb"\$([^$*\r\n]*)\*([0-9A-F]{2})\r\n")


class AsciiParser:
    """Incremental parser of spec 5.2 lines.

    A line runs from ``$`` to ``\\n``; another ``$`` before the ``\\n`` means the first
    line was cut short, so parsing restarts at that ``$``. A line whose checksum
    matches but whose fields are not six decimal numbers in range is ``invalid``, as
    is one not ending ``*XX\r\n`` with upper-case hex digits: the board never sends
    those, and accepting them would let a flipped bit (``A`` -> ``a``) through.
    """

    name = "ascii"

    def __init__(self) -> None:
        self.counts = ParseCounts()
        self._buf = bytearray()

    def feed(self, data: bytes) -> list[Frame]:
        buf = self._buf
        buf += data
        out: list[Frame] = []
        pos = 0
        n = len(buf)
        counts = self.counts
        while True:
            i = buf.find(b"$", pos)
            if i < 0:
                counts.bytes_skipped += n - pos
                pos = n
                break
            counts.bytes_skipped += i - pos
            pos = i
            end = buf.find(b"\n", i + 1, i + ASCII_MAX_LINE)
            nxt = buf.find(b"$", i + 1, end if end >= 0 else i + ASCII_MAX_LINE)
            if nxt >= 0:                       # cut short by the next line's start
                counts.invalid += 1
                counts.bytes_skipped += nxt - i
                pos = nxt
                continue
            if end < 0:
                if n - i < ASCII_MAX_LINE:     # may still be arriving
                    break
                counts.invalid += 1
                counts.bytes_skipped += 1
                pos = i + 1
                continue
            frame = self._line(bytes(buf[i:end + 1]))
            if frame is None:
                counts.bytes_skipped += end + 1 - i
            else:
                out.append(frame)
            pos = end + 1
        del buf[:pos]
        return out

    def _line(self, line: bytes) -> Frame | None:
        checked = _ASCII_CHECKED.fullmatch(line)
        if checked is None:
            self.counts.invalid += 1
            return None
        if nmea_checksum(checked.group(1)) != int(checked.group(2), 16):
            self.counts.crc_errors += 1
            return None
        m = _ASCII_LINE.fullmatch(line)
        if m is None:
            self.counts.invalid += 1
            return None
        seq, c1, c2, c3, c4, status = (int(g) for g in m.groups()[1:7])
        try:
            _check_frame((c1, c2, c3, c4), seq, status, 0xFFFF)
        except FrameError:
            self.counts.invalid += 1
            return None
        return Frame((c1, c2, c3, c4), seq, status)

    def reset(self) -> None:
        self.counts.bytes_skipped += len(self._buf)
        self._buf.clear()


class AutoParser:
    """Detects the framing: the first of binary or ASCII to yield an intact frame wins.

    Until then both parsers see every byte; afterwards only the winner does, and its
    counts become this parser's. Bytes consumed before detection (by the winner) are
    counted there. A false detection needs a CRC or checksum collision on noise.
    """

    name = "auto"

    def __init__(self) -> None:
        self._candidates: tuple[BinaryParser | AsciiParser, ...] = (BinaryParser(), AsciiParser())
        self._chosen: BinaryParser | AsciiParser | None = None

    @property
    def detected(self) -> str | None:
        """``"binary"``, ``"ascii"``, or None before the first intact frame."""
        return self._chosen.name if self._chosen else None

    @property
    def counts(self) -> ParseCounts:
        if self._chosen is not None:
            return self._chosen.counts
        # before detection every byte so far is unaccounted for by both: report the binary view
        return self._candidates[0].counts

    def feed(self, data: bytes) -> list[Frame]:
        if self._chosen is not None:
            return self._chosen.feed(data)
        for parser in self._candidates:
            frames = parser.feed(data)
            if frames:
                self._chosen = parser
                return frames
        return []

    def reset(self) -> None:
        for parser in (self._chosen,) if self._chosen else self._candidates:
            parser.reset()


def make_parser(framing: str) -> BinaryParser | AsciiParser | AutoParser:
    """A fresh parser for ``framing`` (one of :data:`FRAMINGS`)."""
    parsers: dict[str, type[BinaryParser | AsciiParser | AutoParser]] = {
        "binary": BinaryParser, "ascii": AsciiParser, "auto": AutoParser}
    try:
        return parsers[framing]()
    except KeyError:
        raise ValueError(f"framing {framing!r}: expected one of {', '.join(FRAMINGS)}") from None


# -- CAN payloads ------------------------------------------------------------------------

class CanLayout(Protocol):
    """How a CAN payload maps to a frame."""

    #: Where ``seq`` wraps (2**bits of its signal).
    seq_modulus: int

    def decode(self, data: bytes) -> Frame:
        """The frame in ``data``; FrameError if it cannot be data."""


class Lvdt53Layout:
    """The board's own layout (spec 5.3): 4 x 12-bit Intel counts, seq u8, status u8."""

    seq_modulus = 256
    dlc = 8

    def decode(self, data: bytes) -> Frame:
        if len(data) != 8:
            raise FrameError(f"wrong data size: {len(data)} instead of 8 bytes")
        v = int.from_bytes(data, "little")
        status = v >> 56
        if status & _STATUS_RESERVED:
            raise FrameError(f"status = {status:#x} has reserved bits 4..7 set")
        return Frame((v & 0xFFF, (v >> 12) & 0xFFF, (v >> 24) & 0xFFF, (v >> 36) & 0xFFF),
                     (v >> 48) & 0xFF, status)


def encode_can(frame: Frame) -> bytes:
    """Spec 5.3: the 8 data bytes for ``frame`` (``seq`` taken modulo 256)."""
    _check_frame(frame.counts, frame.seq, frame.status, 0xFFFF)
    c1, c2, c3, c4 = frame.counts
    v = c1 | c2 << 12 | c3 << 24 | c4 << 36 | (frame.seq & 0xFF) << 48 | frame.status << 56
    return v.to_bytes(8, "little")


def _integer(value: object) -> int:
    """A raw (unscaled) signal value as the integer it is."""
    if not isinstance(value, (int, float)):
        raise FrameError(f"signal value {value!r} is not a number")
    return int(value)


class DbcLayout:
    """A layout read from a DBC file with cantools.

    Parameters
    ----------
    path
        The DBC file.
    frame_id
        The message's identifier; used to find it unless ``message`` names it.
    message
        The message's name in the DBC, if the identifier is not enough.
    signals
        Our field name (``c1..c4``, ``seq``, ``status``) -> the DBC's signal name, for
        fields whose signal is named otherwise.

    Raises
    ------
    ValueError
        The file cannot be read or parsed, the message is not in it, or a field has
        no signal; the message names the file and the thing missing.
    """

    def __init__(self, path: str | Path, frame_id: int | None = None, message: str | None = None,
                 signals: Mapping[str, str] | None = None) -> None:
        import cantools  # heavy: only when a DBC is configured
        from cantools.database.errors import UnsupportedDatabaseFormatError

        self.path = Path(path)
        try:
            db = cantools.database.load_file(str(self.path), database_format="dbc")
        except (OSError, UnsupportedDatabaseFormatError) as exc:
            raise ValueError(f"{self.path}: cannot read DBC file: {exc}") from None
        if not isinstance(db, cantools.database.can.Database):   # "dbc" gives a CAN one
            raise ValueError(f"{self.path}: not a CAN database")
        try:
            if message is not None:
                msg = db.get_message_by_name(message)
            elif frame_id is not None:
                msg = db.get_message_by_frame_id(frame_id)
            else:
                raise ValueError(f"{self.path}: which message? (give frame_id or message)")
        except KeyError:
            what = f"message {message!r}" if message is not None else f"frame id {frame_id:#x}"
            raise ValueError(f"{self.path}: no {what} (has: "
                             + ", ".join(f"{m.name} {m.frame_id:#x}" for m in db.messages)
                             + ")") from None
        names = {f: f for f in FIELDS}
        for key, sig in (signals or {}).items():
            if key not in names:
                raise ValueError(f"signals.{key}: not a field (expected one of "
                                 f"{', '.join(FIELDS)})")
            names[key] = sig
        have = {s.name: s for s in msg.signals}
        missing = [f"{f} (signal {s!r})" for f, s in names.items() if s not in have]
        if missing:
            raise ValueError(f"{self.path}: message {msg.name} lacks " + ", ".join(missing))
        self.message = msg
        self.frame_id: int = msg.frame_id
        self._names = tuple(names[f] for f in FIELDS)
        self.seq_modulus = 1 << have[names["seq"]].length

    def decode(self, data: bytes) -> Frame:
        try:
            raw = self.message.decode(bytes(data), decode_choices=False, scaling=False)
        except Exception as exc:  # noqa: BLE001 - cantools raises several kinds
            raise FrameError(f"{self.message.name}: {exc}") from None
        assert isinstance(raw, Mapping)       # not a container message: one signal dict
        c1, c2, c3, c4, seq, status = (_integer(raw[n]) for n in self._names)
        _check_frame((c1, c2, c3, c4), seq, status, self.seq_modulus - 1)
        return Frame((c1, c2, c3, c4), seq, status)
