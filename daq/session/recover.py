"""Recovery: a cut-off or damaged session file rewritten complete and indexed.

What can be read is read by :func:`daq.mcapfile.read_mcap_file` (the one read path,
every chunk CRC-checked); every intact record is written again, a damaged chunk or a
record cut short is left out and reported.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

from mcap.writer import CompressionType, IndexType, Writer

from calib.files import atomic_file

from .. import __version__
from ..mcapfile import MCAP_MAGIC, Damage, McapContents, McapFileError, has_footer, read_mcap_file
from ..schemas import PROFILE, RAW_TOPIC
from .index import SessionError, SessionInfo, list_sessions, write_info
from .writer import remove_stale_reserves

__all__ = ["RecoverResult", "UNFINISHED", "recover_file", "recover_leftovers",
           "reindex_recovered"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RecoverResult:
    """What :func:`recover_file` did.

    ``messages`` in the result (``raw_samples`` of them on ``/lvdt/raw``) and their
    log-time span; where the output and the damaged original are; ``stopped``: why
    reading ended early ("" when the file was read to its end); ``damage``: chunks
    left out. ``data_lost``: some message of the original could not be kept (the
    ``sessions recover`` exit code 3). ``already_complete``: nothing needed doing.
    """

    path: Path
    backup: Path | None
    messages: int
    raw_samples: int
    start_ns: int | None
    end_ns: int | None
    stopped: str
    already_complete: bool = False
    data_lost: bool = False
    damage: tuple[Damage, ...] = field(default=())


def _raw_span(c: McapContents) -> tuple[int, int | None, int | None]:
    raw = c.channel_ids(RAW_TOPIC)
    times = [m.log_time for m in c.messages if m.channel_id in raw]
    return len(times), (min(times) if times else None), (max(times) if times else None)


def recover_file(path: str | os.PathLike[str], out: str | os.PathLike[str] | None = None
                 ) -> RecoverResult:
    """Rewrite a cut-off or damaged session file as a complete, indexed one.

    Every intact schema, channel, message, metadata and attachment record is
    rewritten; a damaged chunk, or one cut in half, is left out. With ``out`` the
    result goes there and ``path`` is left alone; otherwise it replaces ``path`` and
    the original is kept as ``<name>.damaged`` (``.damaged.1``, ... if that exists).
    A finished, intact file is left as it is.

    Raises
    ------
    SessionError
        The file does not exist or is not MCAP at all.
    """
    src = Path(path)
    if not src.is_file():
        raise SessionError(f"{src}: no such file")
    try:
        c = read_mcap_file(src)
    except McapFileError as exc:
        raise SessionError(str(exc)) from None
    raw, t0, t1 = _raw_span(c)
    if c.finished and not c.damage and not c.warnings:
        return RecoverResult(src, None, len(c.messages), raw, t0, t1, "", already_complete=True)
    stopped = "; ".join([c.cut] * bool(c.cut) + [str(d) for d in c.damage] + c.warnings)
    dst = Path(out) if out is not None else src
    backup = None
    with atomic_file(dst) as f:
        if out is None:                      # keep the original before it is replaced
            backup = _free_name(src.with_name(src.name + ".damaged"))
            os.link(src, backup)
        n = _rewrite(c, f, src.name, stopped)
    lost = c.data_lost or n < len(c.messages)
    return RecoverResult(dst, backup, n, raw, t0, t1, stopped, data_lost=lost,
                         damage=tuple(c.damage))


#: Bounds of a recovered file's chunk size (uncompressed bytes).
_MIN_CHUNK, _MAX_CHUNK = 4096, 1 << 20


def _free_name(path: Path) -> Path:
    """``path``, or ``path.1``, ``path.2``... whichever does not exist yet."""
    k, candidate = 0, path
    while candidate.exists():
        k += 1
        candidate = path.with_name(f"{path.name}.{k}")
    return candidate


def _rewrite(c: McapContents, f: BinaryIO, source: str, stopped: str) -> int:
    """Write every record of ``c`` to ``f`` as a finished MCAP file; the messages kept."""
    # an empty summary group is an error to MCAP checkers: only the groups there are
    kinds = IndexType.METADATA                                     # 'recovery' at least
    if c.attachments:
        kinds |= IndexType.ATTACHMENT
    if c.messages:
        kinds |= IndexType.CHUNK | IndexType.MESSAGE
    # chunks as large as the original's (uncompressed): damage to the result later loses
    # as little as damage to the original would have, not the whole file in one chunk
    chunk = c.chunk_raw_bytes // c.chunks if c.chunks else _MAX_CHUNK
    w = Writer(f, chunk_size=min(max(chunk, _MIN_CHUNK), _MAX_CHUNK),
               compression=CompressionType.ZSTD, index_types=kinds, enable_data_crcs=True,
               repeat_schemas=bool(c.schemas), repeat_channels=bool(c.channels))
    w.start(profile=PROFILE, library=f"daqd-recover/{__version__}")
    schema_ids = {sid: w.register_schema(s.name, s.encoding, s.data)
                  for sid, s in sorted(c.schemas.items())}
    channel_ids = {cid: w.register_channel(ch.topic, ch.message_encoding,
                                           schema_ids.get(ch.schema_id, 0), dict(ch.metadata))
                   for cid, ch in sorted(c.channels.items())}
    for m in c.metadata:
        w.add_metadata(m.name, dict(m.metadata))
    for a in c.attachments:
        w.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
    n = 0
    for msg in c.messages:
        if msg.channel_id in channel_ids:
            w.add_message(channel_ids[msg.channel_id], msg.log_time, msg.data,
                          msg.publish_time, msg.sequence)
            n += 1
    w.add_metadata("recovery", {"source": source, "stopped": stopped,
                                "software_version": __version__})
    w.finish()  # type: ignore[no-untyped-call]
    return n


#: Index statuses of a session a daemon did not finish: ``incomplete`` is one stopped
#: while a full disk kept a part from being completed.
UNFINISHED = ("recording", "paused", "incomplete")


def recover_leftovers(sessions_dir: Path) -> list[tuple[SessionInfo, list[RecoverResult]]]:
    """Recover every session an earlier run did not finish: marked ``recording``,
    ``paused`` or ``incomplete``, or marked finished with a part that does not end in a
    footer (a summary a full disk cut short: :func:`~daq.mcapfile.has_footer`, which
    reads a part's last bytes only). Stale disk-space reserves go too.

    Call only when no daemon is writing (at daemon start). Each such session's parts
    are recovered in place and its index updated (status ``recovered``, sample count
    and times from the files). A session that cannot be recovered now (a full disk, a
    part that is not MCAP) is said and left as it is: it never stops the start.
    """
    remove_stale_reserves(sessions_dir)
    done = []
    for info in list_sessions(sessions_dir):
        if info.status not in UNFINISHED:
            cut = [f for f in info.files if (sessions_dir / f).exists()
                   and not has_footer(sessions_dir / f)]
            if not cut:
                continue
            log.warning("session %s is indexed '%s' but %s has no footer (cut by a full "
                        "disk?): recovering it", info.id, info.status, ", ".join(cut))
        try:
            done.append(_recover_session(sessions_dir, info))
        except (OSError, SessionError) as exc:  # a full disk must not stop the start
            log.error("could not recover session %s left unfinished by an earlier run: %s;"
                      " it stays '%s' and is recovered at the next start", info.id,
                      getattr(exc, "strerror", None) or exc, info.status)
    return done


def _recover_session(sessions_dir: Path, info: SessionInfo
                 ) -> tuple[SessionInfo, list[RecoverResult]]:
    """Recover the parts of one session left open and update its index. A part with
    fewer bytes than the MCAP magic holds nothing: it is removed, not refused."""
    results = []
    for name in info.files:
        p = sessions_dir / name
        if not p.exists():
            continue
        if p.stat().st_size < len(MCAP_MAGIC):
            log.warning("%s: %d bytes, no MCAP record in it: removed", p, p.stat().st_size)
            p.unlink()
            continue
        results.append(recover_file(p))
    _write_recovered(sessions_dir, info, [(r.raw_samples, r.start_ns, r.end_ns)
                                          for r in results])
    return info, results


def reindex_recovered(sessions_dir: Path, file_name: str) -> SessionInfo | None:
    """After ``sessions recover`` rewrote ``file_name`` in place: the session it belongs to
    (unless still ``recording`` or ``paused``: the daemon's start recovers those) gets its
    samples and times recounted from its files and the status ``recovered``, so that
    ``sessions list`` never counts samples the damage took. None: no such session."""
    for info in list_sessions(sessions_dir):
        if file_name not in info.files or info.status in UNFINISHED:
            continue
        spans = []
        for name in info.files:
            try:
                spans.append(_raw_span(read_mcap_file(sessions_dir / name,
                                                      channels_of={RAW_TOPIC})))
            except McapFileError:                # a part gone or unreadable: no samples
                continue
        _write_recovered(sessions_dir, info, spans)
        return info
    return None


def _write_recovered(sessions_dir: Path, info: SessionInfo,
                     spans: list[tuple[int, int | None, int | None]]) -> None:
    """``info`` marked ``recovered`` with the totals of its parts' (samples, first, last
    log time), its missing parts dropped, written."""
    starts = [a for _, a, _ in spans if a is not None]
    ends = [b for _, _, b in spans if b is not None]
    info.status, info.samples = "recovered", sum(n for n, _, _ in spans)
    info.start_ns, info.end_ns = min(starts, default=None), max(ends, default=None)
    info.files = [f for f in info.files if (sessions_dir / f).exists()]
    write_info(sessions_dir, info)
