"""Session files: the MCAP writer (split, crash-safe chunks), the session index, reading back.

A session is one MCAP file, or several parts when split by duration or size, in
``state_dir/sessions/``, plus a small JSON index beside it (``<id>.json``) that the
``daqctl sessions`` commands read without the daemon. Channels and schemas are those
of :mod:`daq.schemas`; every raw sample gets one message on each derived channel, all
with the sample's acquisition time as log time.

Crash safety. ``mcap.Writer`` keeps the open chunk in memory, so the recorder
calls :meth:`SessionWriter.flush` every ``chunk_seconds``, which closes the chunk
and, with ``fsync = "chunk"``, fsyncs the file: a kill -9 or a power cut loses at
most the samples of the last ``chunk_seconds``. Such a file has no summary;
:func:`recover_file` rebuilds a complete, indexed file from the records before the cut.
"""

from __future__ import annotations

import dataclasses
import fcntl
import json
import os
import re
import socket
import struct
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Attachment, Channel, Chunk, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer

from . import __version__
from .errors import DaqError
from .payloads import SAMPLE_TOPICS, sample_messages
from .schemas import CHANNELS, LOG_LEVELS, TOPICS, schema_bytes, time_obj

__all__ = ["SessionError", "SessionInfo", "StateLock", "SplitPolicy", "SessionWriter", "RecoverResult",
           "check_name", "new_session_id", "list_sessions", "load_info", "find_session",
           "write_info", "recover_file", "recover_leftovers", "iter_raw", "is_complete",
           "PROFILE"]

#: MCAP header profile of our session files (not a registered ROS profile).
PROFILE = "shoulder-daq"

#: How often (ns) an open session's index is rewritten with its progress.
INDEX_PERIOD_NS = 5_000_000_000

#: Compact JSON for message payloads; one encoder for all (``json.dumps`` with
#: ``separators=`` builds a new one per call, six times a sample).
_encode_json = json.JSONEncoder(separators=(",", ":")).encode

_NAME_RE = re.compile(r"[^\x00-\x1f\x7f/\\]{1,80}")
_ID_RE = re.compile(r"\d{8}T\d{6}Z(-\d+)?")


class SessionError(DaqError):
    """A session that cannot be written, found or read; the message names it."""


def check_name(name: str) -> str:
    """A session name is a label: 1-80 printable characters, no ``/`` or ``\\``.

    Raises
    ------
    ValueError
        Saying what is wrong with it.
    """
    if not isinstance(name, str) or not _NAME_RE.fullmatch(name) or name.strip() in ("", ".", ".."):
        raise ValueError(f"session name {name!r}: expected 1-80 printable characters, "
                         "no '/' or '\\' (it is a label, not a path)")
    return name


# -- the index ----------------------------------------------------------------------------

@dataclass
class SessionInfo:
    """What ``sessions list`` shows, kept in ``<id>.json`` beside the MCAP file(s).

    ``files``: MCAP file names relative to the sessions directory, in order.
    ``status``: ``recording`` (open, or left by a crash), ``complete`` or
    ``recovered``. Times are ns since the epoch (log times of the first and last
    raw sample); ``samples`` counts raw samples; ``overflows`` samples the writer
    queue dropped.
    """

    id: str
    name: str
    files: list[str]
    status: str = "recording"
    start_ns: int | None = None
    end_ns: int | None = None
    samples: int = 0
    overflows: int = 0
    driver: str = ""
    robot_id: str = ""
    operator: str = ""
    calibration_version: int | None = None
    created_ns: int = field(default_factory=time.time_ns)

    @property
    def duration_s(self) -> float:
        if self.start_ns is None or self.end_ns is None:
            return 0.0
        return (self.end_ns - self.start_ns) / 1e9

    def as_json(self, sessions_dir: Path) -> dict[str, Any]:
        """The ``sessions list --json`` object: ``path`` (first file) and ``files``
        as absolute paths, times also in ISO 8601."""
        d = dataclasses.asdict(self)
        paths = [str(sessions_dir / f) for f in self.files]
        d["files"] = paths
        d["path"] = paths[0] if paths else None
        d["start_time"] = _iso(self.start_ns)
        d["duration_s"] = round(self.duration_s, 6)
        return d


def _iso(t_ns: int | None) -> str | None:
    if t_ns is None:
        return None
    sec, ns = divmod(t_ns, 1_000_000_000)
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(sec)) + f".{ns // 1_000_000:03d}Z"


def write_info(sessions_dir: Path, info: SessionInfo) -> None:
    """Write the index file atomically (a reader sees the old or the new one)."""
    path = sessions_dir / f"{info.id}.json"
    tmp = path.with_suffix(".json.tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(dataclasses.asdict(info), f, indent=1)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def load_info(path: Path) -> SessionInfo:
    """Read one index file.

    Raises
    ------
    SessionError
        Not readable or not an index.
    """
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
        names = {f.name for f in dataclasses.fields(SessionInfo)}
        return SessionInfo(**{k: v for k, v in doc.items() if k in names})
    except (OSError, ValueError, TypeError) as exc:
        raise SessionError(f"{path}: not a session index: {exc}") from None


def list_sessions(sessions_dir: Path) -> list[SessionInfo]:
    """All sessions in ``sessions_dir``, oldest first; unreadable index files skipped.

    A missing directory has no sessions.

    Raises
    ------
    SessionError
        The directory itself cannot be read (permission denied); the message names it.
    """
    out = []
    try:
        names = sorted(os.listdir(sessions_dir))
    except (FileNotFoundError, NotADirectoryError):
        return out
    except OSError as exc:
        raise SessionError(f"cannot read the sessions directory {exc.filename or sessions_dir}: "
                           f"{exc.strerror or exc}") from None
    for name in names:
        p = sessions_dir / name
        if p.suffix == ".json" and _ID_RE.fullmatch(p.stem):
            try:
                out.append(load_info(p))
            except SessionError:
                continue
    return sorted(out, key=lambda s: (s.created_ns, s.id))


def find_session(sessions_dir: Path, key: str) -> SessionInfo:
    """A session by id, by name (the newest of that name), or ``latest``.

    Raises
    ------
    SessionError
        No such session.
    """
    sessions = list_sessions(sessions_dir)
    if key == "latest" and sessions:
        return sessions[-1]
    for s in reversed(sessions):
        if s.id == key or s.name == key:
            return s
    raise SessionError(f"no session {key!r} in {sessions_dir} "
                       f"({len(sessions)} session(s); see 'daqctl sessions list')")


def new_session_id(sessions_dir: Path, t_ns: int) -> str:
    """``YYYYmmddTHHMMSSZ`` of the start, with ``-2``, ``-3``... if that is taken."""
    base = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime(t_ns // 1_000_000_000))
    sid, n = base, 1
    while (sessions_dir / f"{sid}.json").exists() or list(sessions_dir.glob(f"{sid}*.mcap")):
        n += 1
        sid = f"{base}-{n}"
    return sid


class StateLock:
    """An exclusive ``flock`` on the sessions directory, held by the daemon while it runs.

    It keeps a second daemon on the same ``state_dir`` from recovering (and so
    replacing) the file the first is writing, and lets ``daqctl sessions recover``
    refuse to touch a session that is being recorded.
    """

    def __init__(self, sessions_dir: Path) -> None:
        self.sessions_dir = Path(sessions_dir)
        self._fd: int | None = None

    def acquire(self) -> None:
        """Take the lock.

        Raises
        ------
        SessionError
            Another process (a running daqd) holds it.
        """
        self.sessions_dir.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.sessions_dir, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise SessionError(f"another daqd is using {self.sessions_dir}") from None
        self._fd = fd

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    @staticmethod
    def held(sessions_dir: Path) -> bool:
        """True when a running daemon holds the lock on ``sessions_dir``."""
        try:
            fd = os.open(sessions_dir, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
        except OSError:
            return False
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
            return False
        except BlockingIOError:
            return True
        finally:
            os.close(fd)


# -- writing --------------------------------------------------------------------------------

@dataclass(frozen=True)
class SplitPolicy:
    """Start a new part after ``duration_s`` of samples or ``size_mb`` of file (0 = never)."""

    duration_s: float = 0.0
    size_mb: float = 0.0

    @property
    def enabled(self) -> bool:
        return self.duration_s > 0 or self.size_mb > 0


@dataclass(frozen=True)
class SessionContext:
    """What every part of a session records about itself (metadata and attachment)."""

    robot_id: str
    operator: str
    driver: str
    config_text: str
    calibration_version: int | None
    calibration_json: str


class SessionWriter:
    """Writes one session: raw and derived messages, events, split parts, the index.

    Not thread-safe: one thread (the recorder) owns it. Open with :meth:`open`, feed
    :meth:`write_sample` and :meth:`write_log`, call :meth:`flush` regularly (each
    call closes a chunk), and :meth:`close` in a ``finally``.

    Parameters
    ----------
    sessions_dir : Path
        Where the files go (created if missing).
    name : str
        The session's label (checked by :func:`check_name`).
    context : SessionContext
        Metadata and the calibration in force.
    split : SplitPolicy
    chunk_size_kb, fsync
        See :class:`daq.config.SessionSettings`.
    chunk_seconds
        For writers that go sample by sample: :meth:`maybe_flush` closes the chunk
        when this much (monotonic) time passed since the last close. The daemon's
        recorder calls :meth:`flush` itself after each batch instead.
    """

    def __init__(self, sessions_dir: Path, name: str | None, context: SessionContext, *,
                 split: SplitPolicy = SplitPolicy(), chunk_size_kb: int = 256,
                 chunk_seconds: float = 0.75, fsync: str = "chunk",
                 start_ns: int | None = None) -> None:
        if name is not None:
            check_name(name)
        self.sessions_dir = Path(sessions_dir)
        self.sessions_dir.mkdir(parents=True, exist_ok=True)
        now = time.time_ns() if start_ns is None else start_ns
        sid = new_session_id(self.sessions_dir, now)
        self.info = SessionInfo(id=sid, name=sid if name is None else name, files=[],
                                driver=context.driver, robot_id=context.robot_id,
                                operator=context.operator,
                                calibration_version=context.calibration_version)
        self.context = context
        self.split = split
        self.chunk_size = chunk_size_kb * 1024
        self.chunk_ns = int(chunk_seconds * 1e9)
        self._last_flush_ns = time.monotonic_ns()
        self._last_index_ns = self._last_flush_ns
        self.fsync = fsync
        self._writer: Writer | None = None
        self._file = None
        self._channel_ids: dict[str, int] = {}
        self._sample_channel_ids: tuple[int, ...] = ()   # in sample_messages' order
        self._part_start_ns: int | None = None
        self._clock0: tuple[int, int] | None = None      # (wall, monotonic) of sample 1
        self.closed = False

    # -- lifecycle ----------------------------------------------------------------------------
    def open(self) -> None:
        """Create the first part and the index (status ``recording``)."""
        self._open_part(time.time_ns())

    def _part_name(self, index: int) -> str:
        if self.split.enabled:
            return f"{self.info.id}-{index:03d}.mcap"
        return f"{self.info.id}.mcap"

    def _open_part(self, t_ns: int) -> None:
        name = self._part_name(len(self.info.files) + 1)
        self.info.files.append(name)
        write_info(self.sessions_dir, self.info)       # the index first: a crash leaves a trace
        self._file = open(self.sessions_dir / name, "xb")
        w = Writer(self._file, chunk_size=self.chunk_size, compression=CompressionType.ZSTD)
        w.start(profile=PROFILE, library=f"daqd/{__version__}")
        self._writer = w
        self._channel_ids = {}
        for ch in CHANNELS:
            sid = w.register_schema(ch.schema_name, SchemaEncoding.JSONSchema, schema_bytes(ch))
            self._channel_ids[ch.topic] = w.register_channel(ch.topic, MessageEncoding.JSON, sid)
        self._sample_channel_ids = tuple(self._channel_ids[t] for t in SAMPLE_TOPICS)
        c = self.context
        w.add_metadata("session", {
            "id": self.info.id, "name": self.info.name, "part": str(len(self.info.files)),
            "robot_id": c.robot_id, "operator": c.operator, "host": socket.gethostname(),
            "software_version": __version__, "driver": c.driver, "config": c.config_text,
            "calibration_version": "blueprint" if c.calibration_version is None
            else str(c.calibration_version),
        })
        self._attach_calibration(c.calibration_version, c.calibration_json, t_ns)
        self._part_start_ns = None
        self._sync()

    def _attach_calibration(self, version: int | None, text: str, t_ns: int) -> None:
        name = "calibration-blueprint.json" if version is None else f"calibration-v{version:04d}.json"
        self._writer.add_attachment(create_time=t_ns, log_time=t_ns, name=name,
                         media_type="application/json", data=text.encode())

    def close(self, status: str = "complete") -> SessionInfo:
        """Finish the open part (summary and indexes) and mark the session ``status``."""
        if self.closed:
            return self.info
        self.closed = True
        self._finish_part()
        self.info.status = status
        write_info(self.sessions_dir, self.info)
        return self.info

    def _finish_part(self) -> None:
        if self._writer is None:
            return
        try:
            self._writer.finish()
            self._file.flush()
            os.fsync(self._file.fileno())
        finally:
            self._file.close()
            self._writer = None
            self._file = None

    # -- messages -----------------------------------------------------------------------------
    def _add(self, topic: str, t_ns: int, payload: dict[str, Any], seq: int = 0) -> None:
        data = _encode_json(payload).encode()
        self._writer.add_message(self._channel_ids[topic], log_time=t_ns, data=data,
                                 publish_time=t_ns, sequence=seq & 0xFFFFFFFF)

    def write_sample(self, sample: Any, derived: Any) -> None:
        """One raw sample and its four derived messages, all at the sample's log time.

        The log time is the first sample's wall-clock instant plus the monotonic time
        since (ns since the epoch): a clock step during a session (NTP) cannot make
        log times go backwards or jump. The instants are the board's, estimated by the
        driver (``Sample.t_mono_ns``); the raw message also carries the arrival.

        ``sample``: a :class:`drivers.base.Sample`; ``derived``: a
        :class:`daq.live.Derived`.
        """
        if self._clock0 is None:
            self._clock0 = (int(sample.t_wall_ns), int(sample.t_mono_ns))
        t = self._clock0[0] + (int(sample.t_mono_ns) - self._clock0[1])
        self._maybe_split(t)
        if self._part_start_ns is None:
            self._part_start_ns = t
        if self.info.start_ns is None:
            self.info.start_ns = t
        self.info.end_ns = t
        self.info.samples += 1
        seq = int(sample.seq)
        add, ids, sq = self._writer.add_message, self._sample_channel_ids, seq & 0xFFFFFFFF
        for channel_id, data in zip(ids, sample_messages(seq, sample.counts, sample.status,
                                                         sample.gap, t, derived,
                                                         sample.delay_ns)):
            add(channel_id, log_time=t, data=data, publish_time=t, sequence=sq)

    def write_log(self, level: str, message: str, t_ns: int, name: str = "daqd") -> None:
        """An event on ``/daq/log`` (``level``: debug, info, warning, error, fatal)."""
        if t_ns <= 0:
            t_ns = time.time_ns()
        self._add("/daq/log", t_ns, {"timestamp": time_obj(t_ns),
                                     "level": LOG_LEVELS.get(level, 0), "message": message,
                                     "name": name, "file": "", "line": 0})

    def write_message(self, topic: str, t_ns: int, payload: dict[str, Any]) -> None:
        """A message on an on-demand channel (``schemas.ON_DEMAND_CHANNELS``), which is
        registered in the open part when its first message comes."""
        if topic not in self._channel_ids:
            ch = TOPICS[topic]
            sid = self._writer.register_schema(ch.schema_name, SchemaEncoding.JSONSchema,
                                               schema_bytes(ch))
            self._channel_ids[topic] = self._writer.register_channel(topic, MessageEncoding.JSON,
                                                                     sid)
        self._add(topic, t_ns, payload)

    def write_calibration(self, version: int | None, text: str, t_ns: int) -> None:
        """Attach a calibration that came into force during the session."""
        self.context = dataclasses.replace(self.context, calibration_version=version,
                                           calibration_json=text)
        self._attach_calibration(version, text, t_ns)

    # -- durability and splitting ---------------------------------------------------------
    def maybe_flush(self, now_mono_ns: int | None = None) -> bool:
        """Close the open chunk if ``chunk_seconds`` passed since the last; True if it did."""
        now = time.monotonic_ns() if now_mono_ns is None else now_mono_ns
        if now - self._last_flush_ns < self.chunk_ns:
            return False
        self.flush()
        return True

    def flush(self) -> None:
        """Write the open chunk to the file now (and fsync with ``fsync = "chunk"``)."""
        if self._writer is None:
            return
        self._writer.flush()
        now = time.monotonic_ns()
        self._last_flush_ns = now
        self._sync()
        if now - self._last_index_ns >= INDEX_PERIOD_NS:      # 'sessions list' while recording
            write_info(self.sessions_dir, self.info)
            self._last_index_ns = now

    def _sync(self) -> None:
        self._file.flush()
        if self.fsync == "chunk":
            os.fsync(self._file.fileno())

    def _maybe_split(self, t_ns: int) -> None:
        if not self.split.enabled or self._part_start_ns is None:
            return
        too_long = (self.split.duration_s > 0
                    and t_ns - self._part_start_ns >= self.split.duration_s * 1e9)
        too_big = (self.split.size_mb > 0
                   and self._file.tell() >= self.split.size_mb * 1e6)
        if too_long or too_big:
            self._finish_part()
            self._open_part(t_ns)

    @property
    def current_file(self) -> Path | None:
        return self.sessions_dir / self.info.files[-1] if self.info.files else None


# -- reading back and recovering ------------------------------------------------------------

def is_complete(path: Path) -> bool:
    """True when the file ends with a footer and magic and its summary reads."""
    try:
        with open(path, "rb") as f:
            return make_reader(f).get_summary() is not None
    except (OSError, McapError, struct.error, ValueError, EOFError):
        return False


@dataclass(frozen=True)
class RecoverResult:
    """What :func:`recover_file` did: ``messages`` kept (``raw_samples`` of them on
    ``/lvdt/raw``), the log-time span, where the output and the damaged original are,
    and why reading stopped (``stopped``: empty when the file was read to its end)."""

    path: Path
    backup: Path | None
    messages: int
    raw_samples: int
    start_ns: int | None
    end_ns: int | None
    stopped: str
    already_complete: bool = False


def _salvage(path: Path) -> tuple[list[Any], str]:
    """Records readable before the cut, in file order, and why reading stopped."""
    records: list[Any] = []
    size = path.stat().st_size
    with open(path, "rb") as f:
        reader = StreamReader(f, emit_chunks=True, record_size_limit=size)
        try:
            for rec in reader.records:
                if isinstance(rec, Chunk):
                    if rec.uncompressed_size > 64 * size + 2**20:
                        return records, "chunk with an implausible size"
                    records.extend(breakup_chunk(rec, validate_crc=True))
                elif isinstance(rec, (Schema, Channel, Message, Metadata, Attachment)):
                    records.append(rec)
                elif isinstance(rec, Footer):
                    return records, ""
        except Exception as exc:  # noqa: BLE001 - any failure past here is the cut
            return records, f"{type(exc).__name__}: {exc}".strip(": ") or "truncated"
    return records, "end of file without a footer"


def recover_file(path: str | os.PathLike, out: str | os.PathLike | None = None) -> RecoverResult:
    """Turn a truncated session file into a complete, indexed one.

    Every schema, channel, message, metadata and attachment record before the cut is
    rewritten (a chunk cut in half is dropped whole: its CRC or its compression fails).
    With ``out`` the result goes there and ``path`` is left alone; otherwise it
    replaces ``path`` and the damaged original is kept as ``<name>.damaged``
    (``.damaged.1``, ... if that exists). A complete file is left as it is.

    Raises
    ------
    SessionError
        The file does not exist or is not MCAP at all.
    """
    src = Path(path)
    if not src.is_file():
        raise SessionError(f"{src}: no such file")
    if is_complete(src):
        return RecoverResult(src, None, 0, 0, None, None, "", already_complete=True)
    with open(src, "rb") as f:
        head = f.read(8)
    if head != b"\x89MCAP0\r\n":
        raise SessionError(f"{src}: not an MCAP file (bad magic {head!r})")
    records, stopped = _salvage(src)
    dst = Path(out) if out is not None else src.with_name(src.name + ".recovering")
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, int] = {}
    n = raw = 0
    t0 = t1 = None
    raw_channels: set[int] = set()
    with open(dst, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start(profile=PROFILE, library=f"daqd-recover/{__version__}")
        for rec in records:
            if isinstance(rec, Schema) and rec.id not in schema_ids:
                schema_ids[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
            elif isinstance(rec, Channel) and rec.id not in channel_ids:
                channel_ids[rec.id] = w.register_channel(
                    rec.topic, rec.message_encoding, schema_ids.get(rec.schema_id, 0),
                    dict(rec.metadata))
                if rec.topic == "/lvdt/raw":
                    raw_channels.add(rec.id)
            elif isinstance(rec, Message) and rec.channel_id in channel_ids:
                w.add_message(channel_ids[rec.channel_id], rec.log_time, rec.data,
                              rec.publish_time, rec.sequence)
                n += 1
                if rec.channel_id in raw_channels:
                    raw += 1
                    t0 = rec.log_time if t0 is None else min(t0, rec.log_time)
                    t1 = rec.log_time if t1 is None else max(t1, rec.log_time)
            elif isinstance(rec, Metadata):
                w.add_metadata(rec.name, dict(rec.metadata))
            elif isinstance(rec, Attachment):
                w.add_attachment(rec.create_time, rec.log_time, rec.name, rec.media_type,
                                 rec.data)
        w.add_metadata("recovery", {"source": src.name, "stopped": stopped,
                                    "software_version": __version__})
        w.finish()
        f.flush()
        os.fsync(f.fileno())
    backup = None
    if out is None:
        backup = src.with_name(src.name + ".damaged")
        k = 0
        while backup.exists():
            k += 1
            backup = src.with_name(f"{src.name}.damaged.{k}")
        os.link(src, backup)
        os.replace(dst, src)
        dst = src
    return RecoverResult(dst, backup, n, raw, t0, t1, stopped)


def recover_leftovers(sessions_dir: Path) -> list[tuple[SessionInfo, list[RecoverResult]]]:
    """Recover every session still marked ``recording`` (a daemon that did not stop).

    Call only when no daemon is writing (at daemon start). Each such session's parts
    are recovered in place and its index updated (status ``recovered``, sample count
    and times from the files).
    """
    done = []
    for info in list_sessions(sessions_dir):
        if info.status != "recording":
            continue
        results = []
        samples, t0, t1 = 0, None, None
        for name in info.files:
            p = sessions_dir / name
            if not p.exists():
                continue
            r = recover_file(p)
            results.append(r)
            if r.already_complete:
                stats = _raw_stats(p)
            else:
                stats = (r.raw_samples, r.start_ns, r.end_ns)
            samples += stats[0]
            t0 = stats[1] if t0 is None else (t0 if stats[1] is None else min(t0, stats[1]))
            t1 = stats[2] if t1 is None else (t1 if stats[2] is None else max(t1, stats[2]))
        info.status, info.samples, info.start_ns, info.end_ns = "recovered", samples, t0, t1
        info.files = [f for f in info.files if (sessions_dir / f).exists()]
        write_info(sessions_dir, info)
        done.append((info, results))
    return done


def _raw_stats(path: Path) -> tuple[int, int | None, int | None]:
    t0 = t1 = None
    n = 0
    for t_ns, _seq, _counts, _st in iter_raw([path]):
        n += 1
        t0 = t_ns if t0 is None else t0
        t1 = t_ns
    return n, t0, t1


def iter_raw(paths: list[Path]) -> Iterator[tuple[int, int, list[int], int]]:
    """``(log_time_ns, seq, counts, status)`` of every ``/lvdt/raw`` message, in order.

    Raises
    ------
    SessionError
        A file that cannot be read (truncated: recover it first).
    """
    for p in paths:
        try:
            with open(p, "rb") as f:
                reader = make_reader(f)
                for _schema, _channel, msg in reader.iter_messages(topics=["/lvdt/raw"],
                                                                    log_time_order=True):
                    d = json.loads(msg.data)
                    yield msg.log_time, int(d["seq"]), d["counts"], int(d.get("status", 0))
        except (McapError, struct.error, zlib.error, ValueError, KeyError, EOFError) as exc:
            raise SessionError(f"{p}: cannot read ({type(exc).__name__}: {exc}); "
                               f"if it was cut short, run 'daqctl sessions recover {p}'") from None
        except OSError as exc:
            raise SessionError(f"{p}: {exc.strerror or exc}") from None

