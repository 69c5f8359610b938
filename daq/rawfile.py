"""Raw LVDT samples from files: a CSV (spec section 2) or an MCAP session (spec section 3).

Every command that reads a session (``recalibrate``, ``calib identifiability``) goes
through :func:`read_raw`, so a CSV and an MCAP holding the same samples give the
same arrays and hence the same calibration, to the last digit. Bad input never
becomes data: it is a :class:`RawFileError` whose message is one line naming the
file and, for a CSV, ``line N`` (for an MCAP, the message index and log time).

A session cut short (daemon killed, disk full) has no MCAP summary; it is read in
order with the non-seeking :class:`mcap.stream_reader.StreamReader` up to the cut,
and the returned samples carry a warning saying so.

The writers (:func:`write_csv`, :func:`write_mcap`) serve ``daqctl simulate``; the
MCAP one is deliberately minimal (one channel, inline JSON schema, zstd chunks).
"""

from __future__ import annotations

import io
import json
import math
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
import numpy as np

from .errors import DaqError

__all__ = ["RawSamples", "RawFileError", "read_raw", "read_csv", "read_mcap", "read_parts",
           "write_csv", "write_mcap", "detect_format",
           "RAW_TOPIC", "CSV_COLUMNS", "MCAP_MAGIC", "COUNTS_MAX"]

#: MCAP topic of the raw samples (spec section 3).
RAW_TOPIC = "/lvdt/raw"
#: Required CSV columns, in the spec's order (section 2); ``seq`` and ``status`` may follow.
CSV_COLUMNS = ("t_s", "c1", "c2", "c3", "c4")
_CSV_OPTIONAL = ("seq", "status")
#: The 8 bytes every MCAP file starts (and ends) with.
MCAP_MAGIC = b"\x89MCAP0\r\n"
#: Largest valid 12-bit count.
COUNTS_MAX = 4095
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


# -- format detection ----------------------------------------------------------------

def detect_format(path: str | os.PathLike) -> str:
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


def read_raw(path: str | os.PathLike) -> RawSamples:
    """Read a CSV or an MCAP session, whichever the file is (see :func:`detect_format`).

    Raises
    ------
    RawFileError
        One line naming the file and what is wrong where.
    """
    return read_mcap(path) if detect_format(path) == "mcap" else read_csv(path)


def read_parts(paths: list[str | os.PathLike]) -> RawSamples:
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
    parts = [read_raw(p) for p in paths]
    if len(parts) == 1:
        return parts[0]
    csv = [r.source for r in parts if r.start_ns is None]
    if csv:
        raise RawFileError(f"{csv[0]}: a part of a split session must be MCAP")
    log_ns = np.concatenate([r.start_ns + np.rint(r.t_s * 1e9).astype(np.int64)
                             for r in parts])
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


def read_csv(path: str | os.PathLike) -> RawSamples:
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
        line = p.read_bytes()[:exc.start].count(b"\n") + 1
        raise RawFileError(f"{p}: line {line}: not UTF-8 text (is it a CSV file?)") from None
    except OSError as exc:
        raise RawFileError(f"{p}: cannot read: {exc.strerror or exc}") from None

    columns: list[str] | None = None
    rows: list[list[int]] = []
    times: list[float] = []
    lineno = 0
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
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


def write_csv(path: str | os.PathLike, t_s: np.ndarray, counts: np.ndarray,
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
    _atomic_write(Path(path), ("\n".join(lines) + "\n").encode("utf-8"))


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


def _atomic_write(path: Path, data: bytes) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


# -- MCAP ----------------------------------------------------------------------------

def read_mcap(path: str | os.PathLike) -> RawSamples:
    """Read the ``/lvdt/raw`` messages of an MCAP session (spec section 3).

    Records are read in file order, so a file cut short (no summary, no footer, no
    closing magic) yields its samples up to the last complete chunk, with a warning.

    Raises
    ------
    RawFileError
        For a file that is not MCAP, is corrupt before its end, has no ``/lvdt/raw``
        channel or no samples, or holds a message that is not a valid raw sample
        (naming its index and log time).
    """
    from mcap.stream_reader import CRCValidationError, StreamReader

    p = Path(path)
    try:
        data = p.read_bytes()        # sessions are MBs; a damaged length field then never
    except OSError as exc:           # makes the library allocate what the file lacks
        raise RawFileError(f"{p}: cannot read: {exc.strerror or exc}") from None
    if not data.startswith(MCAP_MAGIC):
        raise RawFileError(f"{p}: not an MCAP file (bad magic bytes)")
    size = len(data)
    stream = io.BytesIO(data)
    reader = StreamReader(stream, validate_crcs=True)
    collected = _Collector(p)
    warnings: list[str] = []
    complete = False
    try:
        for record in reader.records:
            complete = collected.take(record) or complete
    except CRCValidationError as exc:
        raise RawFileError(f"{p}: corrupt MCAP at byte {stream.tell()}: {exc}") from None
    except RawFileError:
        raise
    except Exception as exc:  # noqa: BLE001 - any failure of the parser on these bytes
        # A file cut short stops inside its last record and lacks the closing magic;
        # a failure before the end, or in a file the writer finished, is damage.
        if stream.tell() < size or data.endswith(MCAP_MAGIC):
            raise RawFileError(f"{p}: corrupt MCAP at byte {stream.tell()} of {size}: "
                               f"{_reason(exc)}") from None
        if not collected.messages:
            raise RawFileError(f"{p}: truncated MCAP with no complete {RAW_TOPIC} "
                               f"message (cut at byte {size})") from None
        warnings.append(f"{p}: MCAP truncated at byte {size} (no summary, the writer "
                        f"did not finish); read {len(collected.messages)} samples up "
                        "to the cut")
    else:
        if not complete:
            warnings.append(f"{p}: MCAP has no footer; read up to its end")
    return collected.samples(tuple(warnings))


def _reason(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    return text or type(exc).__name__


class _Collector:
    """Keeps the schemas, the raw channel and its messages while records stream by."""

    def __init__(self, path: Path):
        self.path = path
        self.channels: dict[int, object] = {}
        self.topics: set[str] = set()
        self.messages: list[tuple[int, bytes]] = []

    def take(self, record: object) -> bool:
        """Consume one record; True once the footer is seen."""
        from mcap.records import Channel, Footer, Message

        if isinstance(record, Channel):
            self.topics.add(record.topic)
            if record.topic == RAW_TOPIC:
                if record.message_encoding != "json":
                    raise RawFileError(f"{self.path}: channel {RAW_TOPIC} has message "
                                       f"encoding {record.message_encoding!r}, expected "
                                       "'json'")
                self.channels[record.id] = record
        elif isinstance(record, Message):
            if record.channel_id in self.channels:
                self.messages.append((record.log_time, record.data))
        elif isinstance(record, Footer):
            return True
        return False

    def samples(self, warnings: tuple[str, ...]) -> RawSamples:
        p = self.path
        if not self.channels:
            found = ", ".join(sorted(self.topics)) or "none"
            raise RawFileError(f"{p}: no {RAW_TOPIC} channel (topics found: {found})")
        if not self.messages:
            raise RawFileError(f"{p}: channel {RAW_TOPIC} has no messages")
        n = len(self.messages)
        log_ns = np.empty(n, dtype=np.int64)
        counts = np.empty((n, 4), dtype=np.int64)
        seq = np.empty(n, dtype=np.int64)
        status = np.zeros(n, dtype=np.int64)
        any_status = False
        docs = _parse_all([data for _, data in self.messages])
        for i, (t, data) in enumerate(self.messages):
            where = f"{p}: message {i} of {RAW_TOPIC} (log time {t} ns)"
            s, c, st = _check_message(_parse(data, where) if docs is None else docs[i], where)
            log_ns[i], counts[i], seq[i] = t, c, s
            if st is not None:
                status[i] = st
                any_status = True
        order = np.argsort(log_ns, kind="stable")
        log_ns, counts, seq, status = log_ns[order], counts[order], seq[order], status[order]
        start = int(log_ns[0])
        return RawSamples(t_s=(log_ns - start).astype(np.float64) / 1e9, counts=counts,
                          seq=seq, status=status if any_status else None, source=str(p),
                          format="mcap", start_ns=start, warnings=warnings)


def _parse_all(datas: list[bytes]) -> list | None:
    """Every message parsed in one ``json.loads`` (several times faster than one call
    each), or None when some message is not valid JSON on its own: then each is parsed
    alone, so that the bad one is named."""
    try:
        docs = json.loads(b"[" + b",".join(datas) + b"]")
    except (ValueError, UnicodeDecodeError):
        return None
    return docs if len(docs) == len(datas) else None


def _parse(data: bytes, where: str) -> object:
    try:
        return json.loads(data)
    except (ValueError, UnicodeDecodeError) as exc:
        raise RawFileError(f"{where}: not valid JSON: {_reason(exc)}") from None


def _check_message(msg: object, where: str) -> tuple[int, list[int], int | None]:
    if not isinstance(msg, dict):
        raise RawFileError(f"{where}: expected a JSON object, got {type(msg).__name__}")
    seq, counts, status = msg.get("seq"), msg.get("counts"), msg.get("status")
    if not _is_int(seq) or seq < 0:
        raise RawFileError(f"{where}: key seq: expected a non-negative integer, got {seq!r}")
    if (not isinstance(counts, list) or len(counts) != 4
            or not all(_is_int(c) and 0 <= c <= COUNTS_MAX for c in counts)):
        raise RawFileError(f"{where}: key counts: expected 4 integers 0..{COUNTS_MAX}, "
                           f"got {counts!r}")
    if status is not None and (not _is_int(status) or not 0 <= status <= 255):
        raise RawFileError(f"{where}: key status: expected an integer 0..255, got {status!r}")
    return seq, counts, status


def _is_int(v: object) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def write_mcap(path: str | os.PathLike, t_s: np.ndarray, counts: np.ndarray, *,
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
    from mcap.writer import CompressionType, Writer

    from .schemas import TOPICS, schema_bytes

    t, c = _check_samples(t_s, counts)
    n = len(t)
    seq_v = (np.arange(n) % 65536) if seq is None else np.asarray(seq, dtype=np.int64)
    log_ns = int(start_ns) + np.rint(t * 1e9).astype(np.int64)
    p = Path(path)
    fd, tmp = tempfile.mkstemp(dir=p.parent, prefix=f".{p.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            writer = Writer(f, chunk_size=chunk_size, compression=CompressionType.ZSTD)
            writer.start(profile="", library="shoulder-daq daq.rawfile")
            raw = TOPICS[RAW_TOPIC]                # the daemon's own schema for the topic
            schema_id = writer.register_schema(
                name=raw.schema_name, encoding=SchemaEncoding.JSONSchema,
                data=schema_bytes(raw))
            channel_id = writer.register_channel(
                topic=RAW_TOPIC, message_encoding=MessageEncoding.JSON, schema_id=schema_id,
                metadata={})
            st = np.zeros(n, dtype=np.int64) if status is None else np.asarray(status)
            for i, (lt, sq, row, sb) in enumerate(zip(log_ns.tolist(), seq_v.tolist(),
                                                      c.tolist(), st.tolist())):
                msg = {"seq": sq, "counts": row, "status": int(sb), "gap": 0}
                writer.add_message(channel_id, log_time=lt, publish_time=lt, sequence=i,
                                   data=json.dumps(msg, separators=(",", ":")).encode())
            writer.finish()
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, p)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
