"""The session writer: raw and derived messages, events, split parts, crash-safe chunks.

Channels and schemas are those of :mod:`daq.schemas`; every raw sample gets one
message on each derived channel, all with the sample's acquisition time as log time.

Crash safety. ``mcap.Writer`` keeps the open chunk in memory, so the recorder calls
:meth:`SessionWriter.flush` every ``chunk_seconds``, which closes the chunk and, with
``fsync = "chunk"``, fsyncs the file: a kill -9 or a power cut loses at most the
samples of the last ``chunk_seconds``. Such a file has no summary;
:func:`daq.session.recover.recover_file` rebuilds a complete, indexed file from it.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import socket
import time
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer

from .. import __version__
from ..config import MIN_SPLIT_DURATION_S, MIN_SPLIT_SIZE_MB
from ..payloads import SAMPLE_TOPICS, log_message, sample_messages
from ..schemas import CHANNELS, PROFILE, TOPICS, schema_bytes
from .index import SessionInfo, check_name, new_session_id, write_info

log = logging.getLogger(__name__)

__all__ = ["PROFILE", "SplitPolicy", "SessionContext", "SessionWriter", "check_split",
           "remove_stale_reserves"]

#: Bytes kept free for the index while a session is open (see ``_make_reserve``).
RESERVE_BYTES = 64 * 1024

#: How often (ns) an open session's index is rewritten with its progress.
INDEX_PERIOD_NS = 5_000_000_000

#: Compact JSON for on-demand topics' payloads (samples and events are formatted by
#: :mod:`daq.payloads`).
_encode_json = json.JSONEncoder(separators=(",", ":")).encode


def remove_stale_reserves(sessions_dir: Path) -> None:
    """Delete the disk-space reserves (``.<id>.reserve``) a killed daemon left: call
    only when no session is open (at daemon start)."""
    try:
        names = os.listdir(sessions_dir)
    except OSError:
        return
    for name in names:
        if name.startswith(".") and name.endswith(".reserve"):
            try:
                (Path(sessions_dir) / name).unlink()
                log.info("removed %s, left by a session that did not finish", name)
            except OSError as exc:
                log.warning("cannot remove %s: %s", name, exc.strerror or exc)


@dataclass(frozen=True)
class SplitPolicy:
    """Start a new part after ``duration_s`` of samples or ``size_mb`` of file (0 = never)."""

    duration_s: float = 0.0
    size_mb: float = 0.0

    @property
    def enabled(self) -> bool:
        return self.duration_s > 0 or self.size_mb > 0


def check_split(split: SplitPolicy) -> SplitPolicy:
    """``split`` if its limits are off (0) or sane (a part per half second or per 100 kB
    at most: ``--split-size 0.000001`` once made one file per sample).

    Raises
    ------
    ValueError
        Naming the limit.
    """
    if 0 < split.duration_s < MIN_SPLIT_DURATION_S:
        raise ValueError(f"split duration {split.duration_s:g} s: expected 0 (off) or at "
                         f"least {MIN_SPLIT_DURATION_S:g} s")
    if 0 < split.size_mb < MIN_SPLIT_SIZE_MB:
        raise ValueError(f"split size {split.size_mb:g} MB: expected 0 (off) or at least "
                         f"{MIN_SPLIT_SIZE_MB:g} MB")
    return split


@dataclass(frozen=True)
class SessionContext:
    """What every part of a session records about itself (metadata and attachment)."""

    robot_id: str
    operator: str
    driver: str
    config_text: str
    calibration_version: int | None
    calibration_json: str
    #: the ``foxglove`` metadata record (Foxglove's data platform files recordings by
    #: device): ``deviceName`` (empty: the host name), ``deviceId`` (empty: none)
    device_name: str = ""
    device_id: str = ""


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
        The session's label (checked by :func:`~daq.session.index.check_name`).
    context : SessionContext
        Metadata and the calibration in force.
    split : SplitPolicy
    chunk_size_kb, fsync
        See :class:`daq.config.SessionSettings`.
    """

    def __init__(self, sessions_dir: Path, name: str | None, context: SessionContext, *,
                 split: SplitPolicy = SplitPolicy(), chunk_size_kb: int = 256,
                 fsync: str = "chunk", start_ns: int | None = None) -> None:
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
        self._last_index_ns = time.monotonic_ns()
        self.fsync = fsync
        self._writer: Writer | None = None
        self._file: IO[bytes] | None = None
        self._channel_ids: dict[str, int] = {}
        self._sample_channel_ids: tuple[int, ...] = ()   # in sample_messages' order
        self._part_start_ns: int | None = None
        self._clock0: tuple[int, int] | None = None      # (wall, monotonic) of sample 1
        self._synced_size = 0                            # file size at the last flush
        self._synced: tuple[int, int | None] = (0, None)   # (samples, end_ns) then
        self._pending_logs: list[tuple[str, str, int, str]] = []   # while no part is open
        self._reserve = self.sessions_dir / f".{sid}.reserve"
        self.closed = False

    # -- lifecycle ----------------------------------------------------------------------------
    def open(self) -> None:
        """Create the first part and the index (status ``recording``).

        Raises
        ------
        OSError
            The files cannot be created; nothing is left behind.
        """
        try:
            self._open_part(time.time_ns())
            self._make_reserve()
        except BaseException:
            if self._file is not None:
                self._file.close()
                self._file = self._writer = None
            for name in [f"{self.info.id}.json", *self.info.files, self._reserve.name]:
                (self.sessions_dir / name).unlink(missing_ok=True)
            raise

    def _part_name(self, index: int) -> str:
        if self.split.enabled or index > 1:   # a part after a pause for disk space too
            return f"{self.info.id}-{index:03d}.mcap"
        return f"{self.info.id}.mcap"

    def _open_part(self, t_ns: int) -> None:
        name = self._part_name(len(self.info.files) + 1)
        self._synced_size = 0                          # nothing of this part is durable yet
        self._synced = (self.info.samples, self.info.end_ns)
        self.info.files.append(name)
        try:
            write_info(self.sessions_dir, self.info)   # the index first: a crash leaves a trace
            self._file = open(self.sessions_dir / name, "xb")
        except BaseException:
            self.info.files.pop()                      # no such part (the disk is full)
            raise
        w = Writer(self._file, chunk_size=self.chunk_size, compression=CompressionType.ZSTD,
                   enable_data_crcs=True)     # covers indexes and metadata too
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
        device = {"deviceName": c.device_name or socket.gethostname()}
        if c.device_id:
            device["deviceId"] = c.device_id
        w.add_metadata("foxglove", device)
        self._attach_calibration(c.calibration_version, c.calibration_json, t_ns)
        self._part_start_ns = None
        self._sync()
        pending, self._pending_logs = self._pending_logs, []
        for level, message, t, who in pending:
            self.write_log(level, message, t, who)

    def _open_writer(self) -> Writer:
        if self._writer is None:
            raise RuntimeError(f"session {self.info.id}: no part is open")
        return self._writer

    def _attach_calibration(self, version: int | None, text: str, t_ns: int) -> None:
        name = ("calibration-blueprint.json" if version is None
                else f"calibration-v{version:04d}.json")
        self._open_writer().add_attachment(create_time=t_ns, log_time=t_ns, name=name,
                                           media_type="application/json", data=text.encode())

    def close(self, status: str = "complete") -> SessionInfo:
        """Finish the open part (summary and indexes) and mark the session ``status``."""
        if self.closed:
            return self.info
        self.closed = True
        self._finish_part()
        self.info.status = status
        write_info(self.sessions_dir, self.info)
        self.release_reserve()
        return self.info

    def _finish_part(self) -> None:
        """Summary, footer, fsync, close. When a write fails (ENOSPC in the summary, or
        in the flush of ``close()`` itself) the part stays open as it was, so that
        :meth:`abandon_part` can cut it back to its last flush: a file whose summary
        was half written is one the plain mcap library cannot read."""
        if self._writer is None or self._file is None:
            return
        self._writer.finish()  # type: ignore[no-untyped-call]
        self._file.flush()
        os.fsync(self._file.fileno())
        f, self._file, self._writer = self._file, None, None
        f.close()                             # flushed already: nothing left to fail

    # -- messages -----------------------------------------------------------------------------
    def write_sample(self, sample: Any, derived: Any) -> None:
        """One raw sample and its four derived messages, all at the sample's log time.

        The log time is the first sample's wall-clock instant plus the monotonic time
        since (ns since the epoch): a clock step during a session (NTP) cannot make
        log times go backwards or jump. The instants are the board's, estimated by the
        driver (``Sample.t_mono_ns``); the raw message also carries the arrival.

        ``sample``: a :class:`drivers.base.Sample`; ``derived``: a
        :class:`daq.daemon.derive.Derived`.
        """
        t = self.log_time(sample)
        self._maybe_split(t)
        if self._part_start_ns is None:
            self._part_start_ns = t
        if self.info.start_ns is None:
            self.info.start_ns = t
        self.info.end_ns = t
        self.info.samples += 1
        seq = int(sample.seq)
        add, ids, sq = self._open_writer().add_message, self._sample_channel_ids, seq & 0xFFFFFFFF
        for channel_id, data in zip(ids, sample_messages(seq, sample.counts, sample.status,
                                                         sample.gap, t, derived,
                                                         sample.delay_ns)):
            add(channel_id, log_time=t, data=data, publish_time=t, sequence=sq)

    def log_time(self, sample: Any) -> int:
        """The log time :meth:`write_sample` gives ``sample`` (ns since the epoch)."""
        if self._clock0 is None:
            self._clock0 = (int(sample.t_wall_ns), int(sample.t_mono_ns))
        return self._clock0[0] + (int(sample.t_mono_ns) - self._clock0[1])

    def write_log(self, level: str, message: str, t_ns: int, name: str = "daqd") -> None:
        """An event on ``/daq/log`` (``level``: debug, info, warning, error, fatal);
        while no part is open (a pause for disk space) it goes into the next part."""
        if t_ns <= 0:
            t_ns = time.time_ns()
        if self._writer is None and not self.closed:
            if len(self._pending_logs) < 1000:
                self._pending_logs.append((level, message, t_ns, name))
            return
        data = log_message(level, message, t_ns, name)
        self._open_writer().add_message(self._channel_ids["/daq/log"], log_time=t_ns,
                                        data=data, publish_time=t_ns, sequence=0)

    def write_message(self, topic: str, t_ns: int, payload: dict[str, Any]) -> None:
        """A message on an on-demand channel (``schemas.ON_DEMAND_CHANNELS``), which is
        registered in the open part when its first message comes."""
        w = self._open_writer()
        if topic not in self._channel_ids:
            ch = TOPICS[topic]
            sid = w.register_schema(ch.schema_name, SchemaEncoding.JSONSchema, schema_bytes(ch))
            self._channel_ids[topic] = w.register_channel(topic, MessageEncoding.JSON, sid)
        w.add_message(self._channel_ids[topic], log_time=t_ns, publish_time=t_ns, sequence=0,
                      data=_encode_json(payload).encode())

    def write_calibration(self, version: int | None, text: str, t_ns: int) -> None:
        """Attach a calibration that came into force during the session."""
        self.context = dataclasses.replace(self.context, calibration_version=version,
                                           calibration_json=text)
        if self._writer is not None:          # else the next part attaches it
            self._attach_calibration(version, text, t_ns)

    # -- durability and splitting ---------------------------------------------------------
    def flush(self) -> None:
        """Write the open chunk to the file now (and fsync with ``fsync = "chunk"``)."""
        if self._writer is None:
            return
        self._writer.flush()  # type: ignore[no-untyped-call]
        self._sync()
        now = time.monotonic_ns()
        if now - self._last_index_ns >= INDEX_PERIOD_NS:      # 'sessions list' while recording
            write_info(self.sessions_dir, self.info)
            self._last_index_ns = now

    def _sync(self) -> None:
        if self._file is None:
            return
        self._file.flush()
        if self.fsync == "chunk":
            os.fsync(self._file.fileno())
        self._synced_size = self._file.tell()
        self._synced = (self.info.samples, self.info.end_ns)

    # -- pauses for disk space ------------------------------------------------------------
    @property
    def part_open(self) -> bool:
        return self._writer is not None

    def end_part(self) -> None:
        """Finish the open part (summary, index: a complete file); the session goes on
        in a new part at :meth:`new_part`."""
        self._finish_part()

    def abandon_part(self) -> tuple[Path, int] | None:
        """After a failed write (ENOSPC): cut the open part back to its last flush (a
        file that ends at a record boundary, readable and recoverable), close it, and
        return it with the number of samples cut off with it (the session's count and
        end go back to that flush); :meth:`new_part` goes on in a new file. None: no
        part was open. Never raises for a file object already closed."""
        if self._file is None:
            return None
        path = self.current_file
        assert path is not None
        f, self._file, self._writer = self._file, None, None
        cut = self.info.samples - self._synced[0]
        self.info.samples, self.info.end_ns = self._synced
        if self._synced_size == 0:                # cut before its header was durable:
            try:                                  # no part at all, not a 0-byte one
                f.close()
            except OSError:
                pass
            path.unlink(missing_ok=True)
            self.info.files.pop()
            return None
        if f.closed:                              # closed by a failed close(): cut by path
            try:
                os.truncate(path, self._synced_size)
            except OSError as exc:
                log.error("cutting %s back to its last chunk: %s", path, exc)
            return path, cut
        fd = f.fileno()
        try:
            os.ftruncate(fd, self._synced_size)       # frees the half-written chunk
        finally:
            # what is still in Python's buffer must not reach the file when it closes:
            # point the descriptor at /dev/null first (closing it instead could let
            # another thread's new file take its number before the buffer is flushed)
            null = os.open(os.devnull, os.O_WRONLY)
            os.dup2(null, fd)
            os.close(null)
            try:
                f.close()
            except OSError:
                pass
        return path, cut

    def new_part(self, t_ns: int) -> None:
        """Open the next part (after :meth:`end_part` or :meth:`abandon_part`)."""
        if self._writer is None and not self.closed:
            self._open_part(t_ns)
            self._make_reserve()

    def _make_reserve(self) -> None:
        """A small file kept beside an open session, deleted when the disk is full, so
        that the index can still say so (a full file system has no page for it)."""
        try:
            with open(self._reserve, "wb") as f:
                f.write(b"\0" * RESERVE_BYTES)
        except OSError:
            self._reserve.unlink(missing_ok=True)

    def release_reserve(self) -> None:
        self._reserve.unlink(missing_ok=True)

    def write_index(self, status: str) -> None:
        """Rewrite the index now with ``status`` (``recording``, ``paused``...)."""
        self.info.status = status
        write_info(self.sessions_dir, self.info)

    def _maybe_split(self, t_ns: int) -> None:
        if not self.split.enabled or self._part_start_ns is None or self._file is None:
            return
        too_long = (self.split.duration_s > 0
                    and t_ns - self._part_start_ns >= self.split.duration_s * 1e9)
        too_big = (self.split.size_mb > 0
                   and self._file.tell() >= self.split.size_mb * 1e6)
        if too_long or too_big:
            self._finish_part()
            self._open_part(t_ns)
            log.info("session %s split (%s): part %d is %s", self.info.id,
                     f"{self.split.duration_s:g} s" if too_long else f"{self.split.size_mb:g} MB",
                     len(self.info.files), self.info.files[-1])

    @property
    def current_file(self) -> Path | None:
        return self.sessions_dir / self.info.files[-1] if self.info.files else None
