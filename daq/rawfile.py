"""Raw LVDT samples from files: a CSV (spec section 2) or an MCAP session (spec section 3).

Every command that reads a session (``recalibrate``, ``calib identifiability``) goes
through :func:`read_raw`, so a CSV and an MCAP holding the same samples give the
same arrays and hence the same calibration, to the last digit. Bad input never
becomes data: it is a :class:`RawFileError` whose message is one line naming the
file and, for a CSV, ``line N`` (for an MCAP, the message index and log time).

MCAP is read by :mod:`daq.mcapfile` (the one read path, every chunk CRC-checked). A
session cut short (daemon killed, disk full) is read up to the cut, and the returned
samples carry a warning saying so; a damaged chunk is refused, or left out with a
warning when the caller asks (``skip_damaged``).

The writers (:func:`write_csv`, :func:`write_mcap`) serve ``daqctl simulate``; the
MCAP one is deliberately minimal (one channel, inline JSON schema, zstd chunks).
"""

from __future__ import annotations

import json
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from calib.files import atomic_file, atomic_write

from .errors import DaqError
from .mcapfile import MCAP_MAGIC, McapFileError, error_line, read_mcap_file
from .schemas import COUNTS_MAX, RAW_TOPIC

__all__ = ["RawSamples", "RawFileError", "read_raw", "read_csv", "read_mcap", "read_parts",
           "write_csv", "write_mcap", "detect_format",
           "RAW_TOPIC", "CSV_COLUMNS", "MCAP_MAGIC", "COUNTS_MAX"]

#: Required CSV columns, in the spec's order (section 2); ``seq`` and ``status`` may follow.
CSV_COLUMNS = ("t_s", "c1", "c2", "c3", "c4")
_CSV_OPTIONAL = ("seq", "status")


class RawFileError(DaqError, ValueError):
    """A raw-sample file that cannot be used; the message is one line naming the file."""


@dataclass(frozen=True)
class RawSamples:
    """Raw samples read from a file.

    Attributes
    ----------
    t_s : ndarray, shape (N,), float64
        Seconds since the first sample (CSV: as written; MCAP: log time minus the
        first log time).
    counts : ndarray, shape (N, 4), int64
        Raw A/D counts of LVDT 1..4, each 0..4095.
    seq : ndarray, shape (N,), int64, or None
        The board's sequence counter, when the file has it.
    status : ndarray, shape (N,), int64, or None
        Status bits (bit i-1 = channel i fault), when the file has them.
    source : str
        The file it came from.
    format : str
        ``"csv"`` or ``"mcap"``.
    start_ns : int or None
        Log time of the first sample, ns since the Unix epoch (MCAP only).
    warnings : tuple of str
        Things the reader tolerated (a truncated session), one line each.
    """

    t_s: np.ndarray
    counts: np.ndarray
    seq: np.ndarray | None
    status: np.ndarray | None
    source: str
    format: str
    start_ns: int | None = None
    warnings: tuple[str, ...] = ()

    def __len__(self) -> int:
        return int(self.counts.shape[0])

    @property
    def log_ns(self) -> np.ndarray | None:
        """Log times, int64 ns since the epoch (MCAP only)."""
        if self.start_ns is None:
            return None
        log_ns: np.ndarray = self.start_ns + np.rint(self.t_s * 1e9).astype(np.int64)
        return log_ns


# -- format detection ----------------------------------------------------------------

def detect_format(path: str | os.PathLike[str]) -> str:
    """``"mcap"`` for a file starting with the MCAP magic or named ``*.mcap``, else ``"csv"``.

    Content first: an MCAP session named ``.csv`` is still read as MCAP. A ``.mcap``
    file without the magic is read as MCAP too, and refused as such.

    Raises
    ------
    RawFileError
        When the file cannot be opened.
    """
    p = Path(path)
    try:
        with open(p, "rb") as f:
            head = f.read(len(MCAP_MAGIC))
    except OSError as exc:
        raise RawFileError(f"{p}: cannot read: {exc.strerror or exc}") from None
    return "mcap" if head == MCAP_MAGIC or p.suffix.lower() == ".mcap" else "csv"


def read_raw(path: str | os.PathLike[str], *, skip_damaged: bool = False) -> RawSamples:
    """Read a CSV or an MCAP session, whichever the file is (see :func:`detect_format`).

    ``skip_damaged``: see :func:`read_mcap`.

    Raises
    ------
    RawFileError
        One line naming the file and what is wrong where.
    """
    if detect_format(path) == "mcap":
        return read_mcap(path, skip_damaged=skip_damaged)
    return read_csv(path)


def read_parts(paths: Sequence[str | os.PathLike[str]], *,
               skip_damaged: bool = False) -> RawSamples:
    """Read the MCAP parts of one split session as one set of samples, in log-time order.

    ``t_s`` counts from the first sample of all parts; ``source`` lists the parts.

    Raises
    ------
    RawFileError
        As :func:`read_mcap`, for the first part that cannot be read, or when a part
        is not an MCAP session.
    """
    if not paths:
        raise ValueError("read_parts: no files given")
    parts = [read_raw(p, skip_damaged=skip_damaged) for p in paths]
    if len(parts) == 1:
        return parts[0]
    csv = [r.source for r in parts if r.start_ns is None]
    if csv:
        raise RawFileError(f"{csv[0]}: a part of a split session must be MCAP")
    log_ns = np.concatenate([r.log_ns for r in parts])
    order = np.argsort(log_ns, kind="stable")
    start = int(log_ns[order[0]])
    status = None
    if any(r.status is not None for r in parts):
        status = np.concatenate([r.status if r.status is not None
                                 else np.zeros(len(r), dtype=np.int64) for r in parts])[order]
    return RawSamples(
        t_s=(log_ns[order] - start).astype(np.float64) / 1e9,
        counts=np.concatenate([r.counts for r in parts])[order],
        seq=np.concatenate([r.seq for r in parts])[order], status=status,
        source=",".join(r.source for r in parts), format="mcap", start_ns=start,
        warnings=tuple(w for r in parts for w in r.warnings))


# -- CSV -----------------------------------------------------------------------------

def _parse_count(text: str, where: str, column: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise RawFileError(f"{where}: {column} = {text.strip()!r} is not an integer "
                           "count") from None
    if not 0 <= value <= COUNTS_MAX:
        raise RawFileError(f"{where}: {column} = {value} is outside the 12-bit range "
                           f"0..{COUNTS_MAX}")
    return value


def read_csv(path: str | os.PathLike[str]) -> RawSamples:
    """Read raw samples from a CSV file (spec section 2).

    The first line that is neither blank nor a ``#`` comment is the header; it must
    hold ``t_s,c1,c2,c3,c4`` (any order), optionally ``seq`` and ``status``.

    Raises
    ------
    RawFileError
        ``FILE: line N: ...`` for a missing or bad header, a wrong column count, a
        non-integer or out-of-range count, a bad time or one going backwards; or for a
        file without samples.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8-sig")          # a BOM from spreadsheet exports
    except UnicodeDecodeError as exc:
        bad = p.read_bytes()[:exc.start].count(b"\n") + 1
        raise RawFileError(f"{p}: line {bad}: not UTF-8 text (is it a CSV file?)") from None
    except OSError as exc:
        raise RawFileError(f"{p}: cannot read: {exc.strerror or exc}") from None

    columns: list[str] | None = None
    rows: list[list[int]] = []
    times: list[float] = []
    lineno = 0
    for lineno, text_line in enumerate(text.splitlines(), start=1):
        line = text_line.strip()
        if not line or line.startswith("#"):
            continue
        fields = [f.strip().strip('"').strip() for f in line.split(",")]
        where = f"{p}: line {lineno}"
        if columns is None:
            columns = _parse_header(fields, where)
            col_t = columns.index("t_s")
            col_int = [columns.index(c) for c in CSV_COLUMNS[1:]] + [
                columns.index(c) for c in _CSV_OPTIONAL if c in columns]
            int_names = [columns[i] for i in col_int]
            continue
        if len(fields) != len(columns):
            raise RawFileError(f"{where}: expected {len(columns)} columns "
                               f"({','.join(columns)}), got {len(fields)}")
        try:
            t = float(fields[col_t])
        except ValueError:
            raise RawFileError(f"{where}: t_s = {fields[col_t]!r} is not a number") from None
        if not math.isfinite(t):
            raise RawFileError(f"{where}: t_s = {fields[col_t]!r} is not a finite number")
        if times and t < times[-1]:
            raise RawFileError(f"{where}: time goes backwards: t_s = {t:g} after "
                               f"{times[-1]:g}")
        values = []
        for i, name in zip(col_int, int_names):
            if name in ("seq", "status"):
                values.append(_parse_field_int(fields[i], where, name))
            else:
                values.append(_parse_count(fields[i], where, name))
        times.append(t)
        rows.append(values)

    if columns is None:
        raise RawFileError(f"{p}: line {lineno + 1}: missing header "
                           f"{','.join(CSV_COLUMNS)} (file has no data lines)")
    if not rows:
        raise RawFileError(f"{p}: no samples after the header")
    table = np.array(rows, dtype=np.int64)
    has_seq, has_status = "seq" in columns, "status" in columns
    seq = table[:, 4] if has_seq else None
    status = table[:, 4 + has_seq] if has_status else None
    return RawSamples(t_s=np.array(times, dtype=np.float64), counts=table[:, :4].copy(),
                      seq=None if seq is None else seq.copy(),
                      status=None if status is None else status.copy(),
                      source=str(p), format="csv")


def _parse_header(fields: list[str], where: str) -> list[str]:
    names = [f.lower() for f in fields]
    missing = [c for c in CSV_COLUMNS if c not in names]
    if missing:
        if all(_looks_numeric(f) for f in fields):
            raise RawFileError(f"{where}: missing header line {','.join(CSV_COLUMNS)} "
                               "(found a data row)")
        raise RawFileError(f"{where}: header lacks column(s) {','.join(missing)} "
                           f"(expected {','.join(CSV_COLUMNS)})")
    unknown = [f for f in names if f not in CSV_COLUMNS + _CSV_OPTIONAL]
    if unknown:
        raise RawFileError(f"{where}: unknown column {unknown[0]!r} in the header "
                           f"(expected {','.join(CSV_COLUMNS)}, optionally seq,status)")
    if len(set(names)) != len(names):
        raise RawFileError(f"{where}: a column repeats in the header")
    return names


def _looks_numeric(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _parse_field_int(text: str, where: str, name: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise RawFileError(f"{where}: {name} = {text!r} is not an integer") from None
    if value < 0 or (name == "status" and value > 255):
        raise RawFileError(f"{where}: {name} = {value} is out of range")
    return value


def write_csv(path: str | os.PathLike[str], t_s: np.ndarray, counts: np.ndarray,
              *, comment: str | None = None) -> None:
    """Write samples as a spec section 2 CSV (atomically: temp file, then rename).

    Parameters
    ----------
    t_s : array, shape (N,)
        Seconds since the start, never decreasing.
    counts : array, shape (N, 4)
        Integer counts 0..4095.
    comment : str, optional
        Written as ``#`` lines before the header.
    """
    t, c = _check_samples(t_s, counts)
    lines = [f"# {ln}" for ln in (comment or "").splitlines()]
    lines.append(",".join(CSV_COLUMNS))
    lines.extend(f"{ti:.6f},{a},{b},{d},{e}" for ti, (a, b, d, e) in zip(t.tolist(), c.tolist()))
    atomic_write(path, "\n".join(lines) + "\n")


def _check_samples(t_s: np.ndarray, counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    t = np.asarray(t_s, dtype=np.float64)
    c = np.asarray(counts)
    if c.ndim != 2 or c.shape[1] != 4 or t.shape != (c.shape[0],):
        raise ValueError(f"expected t_s (N,) and counts (N, 4), got {t.shape} and {c.shape}")
    if not np.issubdtype(c.dtype, np.integer) or c.size and (c.min() < 0 or c.max() > COUNTS_MAX):
        raise ValueError(f"counts must be integers 0..{COUNTS_MAX}")
    if not np.all(np.isfinite(t)) or np.any(np.diff(t) < 0):
        raise ValueError("t_s must be finite and never decrease")
    return t, c.astype(np.int64)


# -- MCAP ----------------------------------------------------------------------------

def read_mcap(path: str | os.PathLike[str], *, skip_damaged: bool = False) -> RawSamples:
    """Read the ``/lvdt/raw`` messages of an MCAP session (spec section 3).

    Read by :func:`daq.mcapfile.read_mcap_file`, every chunk CRC-checked. A file cut
    short (no summary: the writer was killed or the disk filled) yields its samples up
    to the last complete chunk, with a warning. A damaged chunk is refused, naming
    its offset, log-time range and the messages lost; with ``skip_damaged`` its
    samples are left out and a warning says so.

    Raises
    ------
    RawFileError
        For a file that is not MCAP, is damaged (unless ``skip_damaged``), has no
        ``/lvdt/raw`` channel or no samples, or holds a message that is not a valid
        raw sample (naming its index and log time).
    """
    p = Path(path)
    try:
        c = read_mcap_file(p, channels_of={RAW_TOPIC})
    except McapFileError as exc:
        raise RawFileError(str(exc)) from None
    lost = c.messages_lost
    if lost and not skip_damaged:
        more = f" (and {len(lost) - 1} more damaged range(s))" if len(lost) > 1 else ""
        raise RawFileError(f"{lost[0]}{more}; --skip-damaged leaves the damaged "
                           "range(s) out")
    warnings = [f"{d}; skipped" if d in lost else str(d) for d in c.damage] + c.warnings
    raw = [ch for ch in c.channels.values() if ch.topic == RAW_TOPIC]
    for ch in raw:
        if ch.message_encoding != "json":
            raise RawFileError(f"{p}: channel {RAW_TOPIC} has message encoding "
                               f"{ch.message_encoding!r}, expected 'json'")
    if c.cut:
        if not c.messages:
            raise RawFileError(f"{p}: truncated MCAP with no complete {RAW_TOPIC} "
                               f"message (cut at byte {c.size})")
        warnings.append(f"{p}: MCAP {c.cut}; read {len(c.messages)} samples up to the cut")
    if not raw:
        found = ", ".join(sorted({ch.topic for ch in c.channels.values()})) or "none"
        raise RawFileError(f"{p}: no {RAW_TOPIC} channel (topics found: {found})")
    if not c.messages:
        raise RawFileError(f"{p}: channel {RAW_TOPIC} has no messages")
    return _samples(p, [(m.log_time, m.data) for m in c.messages], tuple(warnings))


def _samples(p: Path, messages: list[tuple[int, bytes]], warnings: tuple[str, ...]
             ) -> RawSamples:
    """The raw samples of ``(log_time, payload)`` pairs, checked, in log-time order."""
    n = len(messages)
    log_ns = np.fromiter((t for t, _ in messages), dtype=np.int64, count=n)
    datas = [data for _, data in messages]
    columns = _columns_by_layout(datas)
    docs: list[object] | None = None
    if columns is None:          # the messages differ in layout: parse them
        docs, booleans = _parse_all(datas)
        # numpy would take a JSON boolean for 1 or 0: with one anywhere, check one by one
        columns = _columns(docs) if docs is not None and not booleans else None
    if columns is None:          # something is wrong: check message by message, name it
        columns = _checked_one_by_one(p, messages, docs)
    counts, seq, status = columns
    order = np.argsort(log_ns, kind="stable")
    log_ns, counts, seq = log_ns[order], counts[order], seq[order]
    start = int(log_ns[0])
    return RawSamples(t_s=(log_ns - start).astype(np.float64) / 1e9, counts=counts,
                      seq=seq, status=status[order] if status is not None else None,
                      source=str(p), format="mcap", start_ns=start, warnings=warnings)


_Columns = tuple[np.ndarray, np.ndarray, "np.ndarray | None"]


#: Every byte but the digits as a space: what is left of a message is its integers.
_NUMBERS_ONLY = bytes(c if 0x30 <= c <= 0x39 else 0x20 for c in range(256))
_DIGIT_RUN = re.compile(rb"[0-9]+")
#: A JSON integer that fits int64: no sign, no leading zero, at most 18 digits.
_INTEGER = rb"(?:0|[1-9][0-9]{0,17})"


def _columns_by_layout(datas: list[bytes]) -> _Columns | None:
    """Counts, seq and status of every message at once when all are laid out as the
    first: the same bytes but for the digits of their integers (every writer of a file
    writes its messages so). None when they are not, or a value is out of range.

    The first message with its integers numbered 0, 1, ... in order, parsed as JSON,
    says which integer is ``seq``, which the counts and ``status``; one regular
    expression checks that every message is that layout with JSON integers in it (so
    each is valid JSON with those keys), and the numbers are read in one pass.
    """
    pieces = _DIGIT_RUN.split(datas[0])
    if any(b"\x00" in piece or b"-" in piece for piece in pieces):
        return None                  # a negative number, or bytes the separator needs
    numbered = b"".join(piece + str(i).encode() for i, piece in enumerate(pieces[:-1]))
    try:
        layout = json.loads(numbered + pieces[-1])
    except (ValueError, UnicodeDecodeError):
        return None
    if not isinstance(layout, dict):
        return None
    seq, counts, status = layout.get("seq"), layout.get("counts"), layout.get("status")
    if not (_is_int(seq) and isinstance(counts, list) and len(counts) == 4
            and all(_is_int(c) for c in counts) and (status is None or _is_int(status))):
        return None
    one = _INTEGER.join(re.escape(piece) for piece in pieces)
    blob = b"\x00".join(datas)
    if (blob.count(b"\x00") != len(datas) - 1
            or re.fullmatch(b"(?:" + one + b"\x00)*" + one, blob) is None):
        return None
    k = len(pieces) - 1
    numbers = np.fromstring(blob.translate(_NUMBERS_ONLY), dtype=np.int64, sep=" ")
    if numbers.size != k * len(datas):
        return None
    table = numbers.reshape(-1, k)
    c = table[:, counts]
    st = table[:, status] if status is not None else None
    if c.max() > COUNTS_MAX or (st is not None and st.max() > 255):
        return None
    return np.ascontiguousarray(c), table[:, seq].copy(), None if st is None else st.copy()


def _columns(docs: list[Any]) -> _Columns | None:
    """Counts, seq and status of every message at once, when all are valid; None when
    any is not (:func:`_checked_one_by_one` then names it): the checks of
    :func:`_check_message`, vectorised (an hour of samples is 72,000 messages). The
    messages hold no JSON boolean (the caller knows)."""
    try:
        seq = np.array([d["seq"] for d in docs])
        counts = np.array([d["counts"] for d in docs])
        given = [d.get("status") for d in docs]
    except (TypeError, KeyError, AttributeError, ValueError, OverflowError):
        return None
    n = len(docs)
    if (seq.shape != (n,) or seq.dtype.kind != "i" or counts.shape != (n, 4)
            or counts.dtype.kind != "i" or (n and (seq.min() < 0 or counts.min() < 0
                                                   or counts.max() > COUNTS_MAX))):
        return None
    status = None
    if any(v is not None for v in given):
        try:
            status = np.array([0 if v is None else v for v in given])
        except (TypeError, ValueError, OverflowError):
            return None
        if status.shape != (n,) or status.dtype.kind != "i" or status.min() < 0 \
                or status.max() > 255:
            return None
        status = status.astype(np.int64)
    return counts.astype(np.int64), seq.astype(np.int64), status


def _checked_one_by_one(p: Path, messages: list[tuple[int, bytes]],
                        docs: list[object] | None) -> _Columns:
    """:func:`_columns` message by message: the first bad one is a RawFileError naming
    its index and log time."""
    n = len(messages)
    counts = np.empty((n, 4), dtype=np.int64)
    seq = np.empty(n, dtype=np.int64)
    status = np.zeros(n, dtype=np.int64)
    any_status = False
    for i, (t, data) in enumerate(messages):
        where = f"{p}: message {i} of {RAW_TOPIC} (log time {t} ns)"
        s, c, st = _check_message(_parse(data, where) if docs is None else docs[i], where)
        counts[i], seq[i] = c, s
        if st is not None:
            status[i] = st
            any_status = True
    return counts, seq, status if any_status else None


def _parse_all(datas: list[bytes]) -> tuple[list[object] | None, bool]:
    """Every message parsed in one ``json.loads`` (several times faster than one call
    each), or None when some message is not valid JSON on its own: then each is parsed
    alone, so that the bad one is named. Also whether ``true`` or ``false`` occurs in
    any of them (a JSON boolean, or those letters in a string)."""
    blob = b"[" + b",".join(datas) + b"]"
    booleans = b"true" in blob or b"false" in blob
    try:
        docs = json.loads(blob)
    except (ValueError, UnicodeDecodeError):
        return None, booleans
    return (docs if len(docs) == len(datas) else None), booleans


def _parse(data: bytes, where: str) -> object:
    try:
        return json.loads(data)
    except (ValueError, UnicodeDecodeError) as exc:
        raise RawFileError(f"{where}: not valid JSON: {error_line(exc)}") from None


def _check_message(msg: object, where: str) -> tuple[int, list[int], int | None]:
    if not isinstance(msg, dict):
        raise RawFileError(f"{where}: expected a JSON object, got {type(msg).__name__}")
    seq, counts, status = msg.get("seq"), msg.get("counts"), msg.get("status")
    if not isinstance(seq, int) or isinstance(seq, bool) or not 0 <= seq < 1 << 63:
        raise RawFileError(f"{where}: key seq: expected a non-negative integer, got {seq!r}")
    if (not isinstance(counts, list) or len(counts) != 4
            or not all(_is_int(c) and 0 <= c <= COUNTS_MAX for c in counts)):
        raise RawFileError(f"{where}: key counts: expected 4 integers 0..{COUNTS_MAX}, "
                           f"got {counts!r}")
    if status is not None and (not isinstance(status, int) or isinstance(status, bool)
                               or not 0 <= status <= 255):
        raise RawFileError(f"{where}: key status: expected an integer 0..255, got {status!r}")
    return seq, counts, status


def _is_int(v: object) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def write_mcap(path: str | os.PathLike[str], t_s: np.ndarray, counts: np.ndarray, *,
               start_ns: int, seq: np.ndarray | None = None,
               status: np.ndarray | None = None, chunk_size: int = 64 * 1024) -> None:
    """Write samples as a minimal MCAP session: ``/lvdt/raw`` only, JSON, zstd chunks.

    The channel and its schema are the daemon's (:mod:`daq.schemas`), so a simulated
    file reads like a recorded one. Log time of sample i is
    ``start_ns + round(t_s[i] * 1e9)``; ``seq`` defaults to ``0, 1, 2, ...`` (wrapping
    at 65536 as the serial board's does), ``status`` to 0, ``gap`` is 0.

    Parameters
    ----------
    t_s : array, shape (N,)
        Seconds since the start, never decreasing.
    counts : array, shape (N, 4)
        Integer counts 0..4095.
    start_ns : int
        Log time of ``t_s = 0``, ns since the Unix epoch.
    seq, status : array, shape (N,), optional
    """
    from mcap.well_known import MessageEncoding, SchemaEncoding
    from mcap.writer import CompressionType, IndexType, Writer

    from .schemas import TOPICS, schema_bytes

    t, c = _check_samples(t_s, counts)
    n = len(t)
    seq_v = (np.arange(n) % 65536) if seq is None else np.asarray(seq, dtype=np.int64)
    log_ns = int(start_ns) + np.rint(t * 1e9).astype(np.int64)
    with atomic_file(path) as f:
        writer = Writer(f, chunk_size=chunk_size, compression=CompressionType.ZSTD,
                        # no attachment or metadata: no empty index groups for them
                        index_types=IndexType.CHUNK | IndexType.MESSAGE)
        writer.start(profile="", library="shoulder-daq daq.rawfile")
        raw = TOPICS[RAW_TOPIC]                # the daemon's own schema for the topic
        schema_id = writer.register_schema(
            name=raw.schema_name, encoding=SchemaEncoding.JSONSchema, data=schema_bytes(raw))
        channel_id = writer.register_channel(
            topic=RAW_TOPIC, message_encoding=MessageEncoding.JSON, schema_id=schema_id,
            metadata={})
        st = np.zeros(n, dtype=np.int64) if status is None else np.asarray(status)
        for i, (lt, sq, row, sb) in enumerate(zip(log_ns.tolist(), seq_v.tolist(),
                                                  c.tolist(), st.tolist())):
            msg = {"seq": sq, "counts": row, "status": int(sb), "gap": 0}
            writer.add_message(channel_id, log_time=lt, publish_time=lt, sequence=i,
                               data=json.dumps(msg, separators=(",", ":")).encode())
        writer.finish()  # type: ignore[no-untyped-call]
