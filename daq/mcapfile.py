"""The one MCAP read path: every record checked, damage located, a cut-off file read to its cut.

Export, recalibrate (through :mod:`daq.rawfile`), ``sessions info`` and ``sessions
recover`` all read MCAP through :func:`read_mcap_file`, so a damaged or cut-off file
is treated the same way everywhere.

Why not ``mcap.reader``: its readers trust the file. They do not check chunk CRCs
unless asked, stop at the first bad record (losing every chunk after it), allocate
what a damaged length field says, and the seeking reader refuses a file without a
summary. Here the whole file is read into memory once (sessions are MBs; nothing is
ever allocated beyond the file's size, except a chunk's decompressed size, which is
bounded), and then:

* **finished file** (footer, closing magic and a summary whose CRC holds): each chunk,
  attachment and metadata record is read at the offset its index gives, so damage in
  one chunk loses that chunk only. A chunk whose header disagrees with its
  (CRC-checked) index, that does not decompress, or whose CRC fails is a
  :class:`Damage` with its offset, log-time range and message count from the index;
* **unfinished file** (killed writer, full disk) or a damaged summary: records are
  read in file order; a chunk that fails its checks is skipped as damage, and after
  a record that cannot be parsed reading resumes at the next chunk that passes its
  CRC. A last record cut short is the file's *cut*, not damage.

Chunk-level damage is always detected (zstd chunks carry a CRC of their contents);
records outside chunks have no CRC except attachments, whose CRC is checked too.

Channel definitions lost with a damaged chunk. daqd's writers put the schema and
channel records in the first chunk only (repeating ~1.3 kB of schemas in every 0.75 s
chunk would more than double the file), and a finished file repeats them in its
summary. When an unfinished file's first chunk is damaged, the intact later chunks hold
messages of channel ids never defined: for a file of daqd's (header profile or library),
each such id is given the channel of daqd's fixed registration order
(:data:`daq.schemas.CHANNELS`, then an on-demand channel), but only when every one of
its messages fits that channel's schema, and a warning says so (:func:`_adopt_channels`).
"""

from __future__ import annotations

import io
import json
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile
from mcap.opcode import Opcode
from mcap.records import (Attachment, AttachmentIndex, Channel, Chunk, ChunkIndex, DataEnd,
                          Footer, Header, Message, MessageIndex, Metadata, MetadataIndex,
                          Schema, Statistics)

from .errors import DaqError
from .schemas import CHANNELS, ON_DEMAND_CHANNELS, PROFILE, iso_time, schema_bytes
from .schemas import Channel as LayoutChannel

__all__ = ["MCAP_MAGIC", "McapFileError", "Damage", "McapContents", "read_mcap_file",
           "is_complete", "has_footer", "error_line"]

#: The 8 bytes every MCAP file starts (and a finished one ends) with.
MCAP_MAGIC = b"\x89MCAP0\r\n"

#: Largest decompressed chunk believed from an unchecked header (a finished file's
#: chunk sizes come from its CRC-checked index instead).
_CHUNK_LIMIT = 1 << 30

_DATA_CRC_WARNING = ("{}: the data section fails its CRC (damage outside the chunks' own "
                     "checks: an index or a metadata record; no message lost)")

_HEAD = struct.Struct("<BQ")                  # opcode, record length
_MESSAGE_HEAD = struct.Struct("<HIQQ")        # channel id, sequence, log time, publish time
_FOOTER_SIZE = 1 + 8 + 8 + 8 + 4          # opcode, length, summary_start, offset_start, crc
_RECORD_HEAD = 9                          # opcode and length


class McapFileError(DaqError, ValueError):
    """A file that is not MCAP at all or cannot be read; one line naming it."""


def _iso(t_ns: int | None) -> str:
    return "?" if t_ns is None else iso_time(t_ns)


@dataclass(frozen=True)
class Damage:
    """A damaged stretch of a file: what was lost and where.

    ``offset``/``length``: the bytes that could not be used; ``start_ns``/``end_ns``:
    the log-time range of the messages in them, and ``messages`` their number (None
    when the file's indexes cannot say, e.g. in an unfinished file).
    """

    path: Path
    offset: int
    length: int
    what: str
    reason: str
    start_ns: int | None = None
    end_ns: int | None = None
    messages: int | None = None

    def __str__(self) -> str:
        lost = "messages lost: unknown" if self.messages is None \
            else f"{self.messages} message(s) lost"
        span = "" if self.start_ns is None else \
            f", log time {_iso(self.start_ns)} to {_iso(self.end_ns)}"
        return (f"{self.path}: damaged {self.what} at byte {self.offset} "
                f"({self.length} bytes{span}, {lost}): {self.reason}")


@dataclass
class McapContents:
    """What :func:`read_mcap_file` found, all of it checked.

    ``messages``: the kept messages (see ``keep``), in file order; ``counts``: messages
    read per channel id (all of them, kept or not). ``finished``: the file has a
    footer and a summary whose CRC holds. ``cut``: why an unfinished file ends where it
    does ("" for a finished one); ``cut_bytes``: bytes of its last, incomplete record;
    ``cut_lost``: that record held data (a chunk, a message...; not an index).
    ``damage``: chunks and records that failed their checks. ``warnings``: problems
    that lost no message (a damaged summary, rebuilt by ``sessions recover``).
    ``chunk_bytes``/``chunk_raw_bytes``: the read chunks' compressed and uncompressed
    sizes (their ratio is the compression); ``start_ns``/``end_ns``: the first and last
    log time of the messages read (None: none). ``undefined``: messages left out because
    their channel's definition was lost with a damaged chunk and could not be inferred.
    """

    path: Path
    size: int
    header: Header | None = None
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    messages: list[Message] = field(default_factory=list)
    counts: dict[int, int] = field(default_factory=dict)
    metadata: list[Metadata] = field(default_factory=list)
    attachments: list[Attachment] = field(default_factory=list)
    chunks: int = 0
    compression: set[str] = field(default_factory=set)
    statistics: Statistics | None = None
    finished: bool = False
    cut: str = ""
    cut_bytes: int = 0
    cut_lost: bool = False
    damage: list[Damage] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    chunk_bytes: int = 0
    chunk_raw_bytes: int = 0
    start_ns: int | None = None
    end_ns: int | None = None
    undefined: int = 0

    @property
    def messages_lost(self) -> list[Damage]:
        """The damage that lost messages (a chunk, or records past an unreadable one);
        a damaged attachment or metadata record loses none."""
        return [d for d in self.damage if d.what not in ("attachment", "metadata")]

    @property
    def data_lost(self) -> bool:
        """True when some message in the file could not be read (damage, or a record
        cut short at the end)."""
        return bool(self.messages_lost) or self.cut_lost or self.undefined > 0

    def topic_counts(self) -> dict[str, int]:
        """Messages read per topic."""
        out: dict[str, int] = {}
        for cid, n in self.counts.items():
            ch = self.channels.get(cid)
            topic = ch.topic if ch is not None else f"<channel {cid}>"
            out[topic] = out.get(topic, 0) + n
        return out

    def channel_ids(self, topic: str) -> set[int]:
        return {cid for cid, ch in self.channels.items() if ch.topic == topic}


def has_footer(path: str | Path) -> bool:
    """True when the file ends as a finished MCAP file does: a footer record and the
    closing magic (its last 37 bytes, read without the rest: the cheap check at start-up
    of every part an index calls complete; :func:`is_complete` reads every record)."""
    tail = _FOOTER_SIZE + len(MCAP_MAGIC)
    try:
        with open(path, "rb") as f:
            size = f.seek(0, io.SEEK_END)
            if size < len(MCAP_MAGIC) + tail:
                return False
            f.seek(size - tail)
            data = f.read(tail)
    except OSError:
        return False
    opcode, length = _HEAD.unpack_from(data)
    summary_start = struct.unpack_from("<Q", data, _RECORD_HEAD)[0]
    return (data.endswith(MCAP_MAGIC) and opcode == Opcode.FOOTER
            and length == _FOOTER_SIZE - _RECORD_HEAD and summary_start < size)


def is_complete(path: str | Path) -> bool:
    """True when the file is finished (footer, summary with a valid CRC) and intact."""
    try:
        c = read_mcap_file(path, keep=lambda _cid: False)
    except McapFileError:
        return False
    return c.finished and not c.damage


def read_mcap_file(path: str | Path, keep: Callable[[int], bool] | None = None,
                   channels_of: set[str] | None = None) -> McapContents:
    """Read and check every record of an MCAP file.

    Parameters
    ----------
    keep : callable, optional
        ``keep(channel_id)``: whether to keep that channel's messages in
        :attr:`McapContents.messages` (default: all). Counting needs no keeping.
    channels_of : set of str, optional
        Shorthand for ``keep``: keep the messages of these topics.

    Raises
    ------
    McapFileError
        The file cannot be read or does not start with the MCAP magic.
    """
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise McapFileError(f"{p}: cannot read: {exc.strerror or exc}") from None
    if not data.startswith(MCAP_MAGIC):
        raise McapFileError(f"{p}: not an MCAP file (bad magic bytes)")
    out = McapContents(path=p, size=len(data))
    reader = _Reader(data, out, keep, channels_of)
    if not reader.read_indexed():
        reader.read_linear()
    if any(cid not in out.channels for cid in out.counts):
        _adopt_channels(out, channels_of)
    return out


class _ExactBytes(io.BytesIO):
    """A record body whose reads never come up short: a length field that runs past
    the record is an error, not a silently shorter field."""

    def read(self, n: int | None = -1) -> bytes:
        data = super().read(n)
        if n is not None and n >= 0 and len(data) < n:
            raise EOFError
        return data


class _Reader:
    def __init__(self, data: bytes, out: McapContents, keep: Callable[[int], bool] | None,
                 topics: set[str] | None) -> None:
        self.data = data
        self.out = out
        self._keep = keep
        self._topics = topics

    # -- helpers --------------------------------------------------------------------------
    def keeps(self, channel_id: int) -> bool:
        if self._topics is not None:
            ch = self.out.channels.get(channel_id)
            # a channel not (yet) defined: kept until _adopt_channels decides
            return ch is None or ch.topic in self._topics
        return self._keep is None or self._keep(channel_id)

    def record_at(self, pos: int, end: int | None = None) -> tuple[int, bytes, int]:
        """(opcode, body, next position) of the record at ``pos``; EOFError when the
        record runs past ``end`` (default: the file's end)."""
        end = len(self.data) if end is None else end
        if pos + _RECORD_HEAD > end:
            raise EOFError
        opcode = self.data[pos]
        (length,) = struct.unpack_from("<Q", self.data, pos + 1)
        nxt = pos + _RECORD_HEAD + length
        if nxt > end:
            raise EOFError
        return opcode, self.data[pos + _RECORD_HEAD:nxt], nxt

    @staticmethod
    def parse(opcode: int, body: bytes) -> Any:
        """The record of ``opcode`` in ``body``, or None for an opcode we skip; any
        exception when the body is not a valid record of that kind."""
        s = ReadDataStream(_ExactBytes(body))
        rec: Any
        try:
            if opcode == Opcode.MESSAGE:
                rec = Message.read(s, len(body))
            else:
                reader = _RECORD_READERS.get(opcode)
                if reader is None:
                    return None
                rec = reader(s)
        except (EndOfFile, EOFError, OverflowError, MemoryError, struct.error) as exc:
            raise ValueError(f"a length field runs past the end of its record "
                             f"({type(exc).__name__})") from None
        except UnicodeDecodeError:
            raise ValueError("a string field is not UTF-8") from None
        if opcode == Opcode.ATTACHMENT:
            (crc,) = struct.unpack_from("<I", body, len(body) - 4)
            if crc != 0 and zlib.crc32(body[:-4]) != crc:
                raise ValueError("attachment CRC mismatch")
        return rec

    def take(self, rec: Any) -> None:
        """Keep a record read outside a chunk, or one of a chunk's records."""
        out = self.out
        if isinstance(rec, Schema):
            out.schemas.setdefault(rec.id, rec)
        elif isinstance(rec, Channel):
            out.channels.setdefault(rec.id, rec)
        elif isinstance(rec, Message):
            out.counts[rec.channel_id] = out.counts.get(rec.channel_id, 0) + 1
            t = rec.log_time
            if out.start_ns is None or t < out.start_ns:
                out.start_ns = t
            if out.end_ns is None or t > out.end_ns:
                out.end_ns = t
            if self.keeps(rec.channel_id):
                out.messages.append(rec)
        elif isinstance(rec, Metadata):
            out.metadata.append(rec)
        elif isinstance(rec, Attachment):
            out.attachments.append(rec)
        elif isinstance(rec, Header):
            out.header = rec

    def chunk_records(self, chunk: Chunk, size_limit: int) -> list[Any]:
        """The records of a chunk, after checking its size and CRC (ValueError if not)."""
        if chunk.uncompressed_size > size_limit:
            raise ValueError(f"implausible uncompressed size {chunk.uncompressed_size}")
        if chunk.compression == "zstd":
            import zstandard
            declared = zstandard.frame_content_size(chunk.data)
            if declared >= 0 and declared != chunk.uncompressed_size:
                raise ValueError("compressed frame size does not match the chunk header")
            raw = zstandard.ZstdDecompressor().decompress(
                chunk.data, max_output_size=chunk.uncompressed_size)
        elif chunk.compression == "lz4":
            import lz4.frame
            raw = lz4.frame.decompress(chunk.data)
        elif chunk.compression == "":
            raw = chunk.data
        else:
            raise ValueError(f"unknown compression {chunk.compression[:20]!r}")
        if len(raw) != chunk.uncompressed_size:
            raise ValueError("decompressed size does not match the chunk header")
        if chunk.uncompressed_crc != 0 and zlib.crc32(raw) != chunk.uncompressed_crc:
            raise ValueError("CRC mismatch")
        records: list[Any] = []
        pos = 0
        unpack_head, unpack_msg = _HEAD.unpack_from, _MESSAGE_HEAD.unpack_from
        while pos < len(raw):
            if pos + _RECORD_HEAD > len(raw):
                raise ValueError("record cut short inside the chunk")
            opcode, length = unpack_head(raw, pos)
            body = pos + _RECORD_HEAD
            nxt = body + length
            if nxt > len(raw):
                raise ValueError("record cut short inside the chunk")
            if opcode == Opcode.MESSAGE:       # the bulk: unpacked here, not record by record
                if length < _MESSAGE_HEAD.size:
                    raise ValueError("message record too short")
                records.append((*unpack_msg(raw, body), raw, body + _MESSAGE_HEAD.size, nxt))
            elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL):
                records.append(self.parse(opcode, raw[body:nxt]))
            pos = nxt
        return records

    def take_chunk(self, chunk: Chunk, size_limit: int) -> None:
        """Take a chunk's records, all or none (:meth:`chunk_records` checks it first)."""
        out = self.out
        counts, keep = out.counts, self.keeps
        t0, t1 = out.start_ns, out.end_ns
        for rec in self.chunk_records(chunk, size_limit):
            if isinstance(rec, tuple):
                cid, seq, log_time, publish_time, raw, a, b = rec
                counts[cid] = counts.get(cid, 0) + 1
                if t0 is None or log_time < t0:
                    t0 = log_time
                if t1 is None or log_time > t1:
                    t1 = log_time
                if keep(cid):
                    out.messages.append(Message(channel_id=cid, log_time=log_time,
                                                data=raw[a:b], publish_time=publish_time,
                                                sequence=seq))
            else:
                self.take(rec)
        out.start_ns, out.end_ns = t0, t1
        out.chunks += 1
        out.compression.add(chunk.compression)
        out.chunk_bytes += len(chunk.data)
        out.chunk_raw_bytes += chunk.uncompressed_size

    # -- a finished file, through its summary -------------------------------------------
    def read_indexed(self) -> bool:
        """Read a finished file through its summary; False when it has none that holds."""
        data, out = self.data, self.out
        foot = len(data) - len(MCAP_MAGIC) - _FOOTER_SIZE
        if foot < len(MCAP_MAGIC) or not data.endswith(MCAP_MAGIC) or data[foot] != Opcode.FOOTER:
            return False
        length, summary_start, _offset_start, crc = struct.unpack_from("<QQQI", data, foot + 1)
        if length != _FOOTER_SIZE - _RECORD_HEAD or not len(MCAP_MAGIC) <= summary_start <= foot:
            return False
        if summary_start == 0 or crc == 0:
            return False                     # nothing to check the summary against
        if zlib.crc32(data[summary_start:foot + _FOOTER_SIZE - 4]) != crc:
            out.warnings.append(f"{out.path}: the summary fails its CRC; read the file in "
                                "order instead ('daqctl sessions recover' rebuilds it)")
            return False
        chunk_indexes: list[ChunkIndex] = []
        other: list[tuple[int, int, str]] = []          # (offset, length, what)
        pos = summary_start
        try:
            while pos < foot:
                opcode, body, pos = self.record_at(pos, foot)
                rec = self.parse(opcode, body)
                if isinstance(rec, ChunkIndex):
                    chunk_indexes.append(rec)
                elif isinstance(rec, (Schema, Channel)):
                    self.take(rec)
                elif isinstance(rec, Statistics):
                    out.statistics = rec
                elif isinstance(rec, AttachmentIndex):
                    other.append((rec.offset, rec.length, "attachment"))
                elif isinstance(rec, MetadataIndex):
                    other.append((rec.offset, rec.length, "metadata"))
        except Exception:  # noqa: BLE001 - a summary that passed its CRC but does not parse
            out.warnings.append(f"{out.path}: the summary does not parse; read the file in "
                                "order instead")
            out.schemas.clear()
            out.channels.clear()
            out.statistics = None
            return False
        out.finished = True
        try:
            opcode, body, _ = self.record_at(len(MCAP_MAGIC))
            if opcode == Opcode.HEADER:
                self.take(self.parse(opcode, body))
        except Exception as exc:  # noqa: BLE001 - no message is in the header
            out.warnings.append(f"{out.path}: the header record is damaged ({error_line(exc)})")
        for ci in sorted(chunk_indexes, key=lambda c: c.chunk_start_offset):
            self._indexed_chunk(ci)
        for offset, length, what in sorted(other):
            try:
                opcode, body, nxt = self.record_at(offset)
                if nxt - offset != length:
                    raise ValueError("record length disagrees with the index")
                rec = self.parse(opcode, body)
                if not isinstance(rec, Attachment if what == "attachment" else Metadata):
                    raise ValueError(f"no {what} record at the indexed offset")
                self.take(rec)
            except Exception as exc:  # noqa: BLE001 - damage: report it, read the rest
                out.damage.append(Damage(out.path, offset, length, what, error_line(exc),
                                         messages=0))
        if not out.damage:                   # else the damage found explains a mismatch
            self._check_data_section(summary_start)
        return True

    def _check_data_section(self, summary_start: int) -> None:
        """The data section's CRC (in the DataEnd record before the summary), when the
        writer kept one: it also covers what has no CRC of its own (message indexes,
        metadata). A mismatch the chunk checks do not explain loses no message, so it
        is a warning (``sessions recover`` rewrites the file)."""
        at = summary_start - (_RECORD_HEAD + 4)
        if at < len(MCAP_MAGIC) or self.data[at] != Opcode.DATA_END:
            return
        (crc,) = struct.unpack_from("<I", self.data, at + _RECORD_HEAD)
        if crc != 0 and zlib.crc32(self.data[:at]) != crc:
            self.out.warnings.append(_DATA_CRC_WARNING.format(self.out.path))

    def _indexed_chunk(self, ci: ChunkIndex) -> None:
        out = self.out
        try:
            opcode, body, nxt = self.record_at(ci.chunk_start_offset)
            if opcode != Opcode.CHUNK or nxt - ci.chunk_start_offset != ci.chunk_length:
                raise ValueError("chunk record disagrees with its index")
            chunk = self.parse(opcode, body)
            if (chunk.uncompressed_size != ci.uncompressed_size
                    or chunk.compression != ci.compression
                    or len(chunk.data) != ci.compressed_size
                    or chunk.message_start_time != ci.message_start_time
                    or chunk.message_end_time != ci.message_end_time):
                raise ValueError("chunk header disagrees with its index")
            self.take_chunk(chunk, ci.uncompressed_size)
        except Exception as exc:  # noqa: BLE001 - damage: report it, read the other chunks
            out.damage.append(Damage(
                out.path, ci.chunk_start_offset, ci.chunk_length, "chunk", error_line(exc),
                ci.message_start_time, ci.message_end_time, self._indexed_count(ci)))

    def _indexed_count(self, ci: ChunkIndex) -> int | None:
        """Messages in a chunk, from its message index records (None if unreadable)."""
        n = 0
        try:
            for offset in ci.message_index_offsets.values():
                opcode, body, _ = self.record_at(offset)
                rec = self.parse(opcode, body)
                if not isinstance(rec, MessageIndex):
                    return None
                n += len(rec.records)
        except Exception:  # noqa: BLE001
            return None
        return n

    # -- an unfinished or damaged file, in file order ---------------------------------------
    def read_linear(self) -> None:
        data, out = self.data, self.out
        pos = len(MCAP_MAGIC)
        pending: Damage | None = None        # a damaged chunk whose message indexes follow
        while pos < len(data):
            try:
                opcode, body, nxt = self.record_at(pos)
            except EOFError:
                resume = self._next_good_chunk(pos + 1)
                if resume is not None:          # data follows: a damaged length, no cut
                    self._flush_pending(pending)
                    pending = None
                    out.damage.append(Damage(out.path, pos, resume - pos, "record",
                                             "its length field runs past the end of the "
                                             "file, and intact chunks follow"))
                    pos = resume
                    continue
                out.cut_bytes = len(data) - pos
                out.cut_lost = data[pos] not in _INDEX_OPCODES
                out.cut = self._cut_text(pos)
                break
            try:
                rec = self.parse(opcode, body)
            except Exception as exc:  # noqa: BLE001 - an unparsable record: resync
                resume = self._next_good_chunk(pos + 1)
                end = resume if resume is not None else len(data)
                self._flush_pending(pending)
                pending = None
                out.damage.append(Damage(out.path, pos, end - pos, "record", error_line(exc)))
                if resume is None:
                    break
                pos = resume
                continue
            if isinstance(rec, MessageIndex) and pending is not None:
                pending = Damage(pending.path, pending.offset, pending.length, pending.what,
                                 pending.reason, pending.start_ns, pending.end_ns,
                                 (pending.messages or 0) + len(rec.records))
                pos = nxt
                continue
            self._flush_pending(pending)
            pending = None
            if isinstance(rec, Chunk):
                try:
                    self.take_chunk(rec, _chunk_limit(len(rec.data)))
                except Exception as exc:  # noqa: BLE001 - damage: skip the chunk
                    pending = Damage(out.path, pos, nxt - pos, "chunk", error_line(exc),
                                     rec.message_start_time, rec.message_end_time, None)
            elif isinstance(rec, DataEnd):
                if rec.data_section_crc != 0 and zlib.crc32(data[:pos]) != rec.data_section_crc \
                        and not out.damage:
                    out.warnings.append(_DATA_CRC_WARNING.format(out.path))
                pos = nxt
                break                          # the summary is not trusted: stop here
            elif isinstance(rec, Footer):
                break
            else:
                self.take(rec)
            pos = nxt
        self._flush_pending(pending)
        if not out.cut and not out.warnings:
            out.cut = ("truncated after its last complete record (no summary: its writer "
                       "did not finish)")

    def _flush_pending(self, pending: Damage | None) -> None:
        if pending is not None:
            self.out.damage.append(pending)

    def _cut_text(self, pos: int) -> str:
        data = self.data
        text = f"truncated at byte {len(data)}: its last record (from byte {pos}) is incomplete"
        if data[pos] == Opcode.CHUNK and pos + _RECORD_HEAD + 16 <= len(data):
            t0, t1 = struct.unpack_from("<QQ", data, pos + _RECORD_HEAD)
            text += f" (a chunk of log time {_iso(t0)} to {_iso(t1)})"
        return text

    def _next_good_chunk(self, start: int) -> int | None:
        """The offset of the next chunk record after ``start`` that passes its checks."""
        data = self.data
        pos = data.find(bytes([Opcode.CHUNK]), start)
        while pos >= 0:
            try:
                opcode, body, _ = self.record_at(pos)
                chunk = self.parse(opcode, body)
                self.chunk_records(chunk, _chunk_limit(len(chunk.data)))
                return pos
            except Exception:  # noqa: BLE001 - not a chunk here
                pos = data.find(bytes([Opcode.CHUNK]), pos + 1)
        return None


def _adopt_channels(out: McapContents, topics: set[str] | None) -> None:
    """Give messages whose channel was never defined (its records were in a damaged
    chunk) the channel daqd's writers register under that id, when the file is daqd's
    and every kept message of that id fits the channel's schema; leave out (and count
    in ``undefined``) the rest. Says which channels were inferred."""
    h = out.header
    ours = h is None or h.profile == PROFILE or h.library.startswith(("daqd", "shoulder-daq"))
    known_topics = {ch.topic for ch in out.channels.values()}
    by_id: dict[int, list[Message]] = {}
    for m in out.messages:
        if m.channel_id not in out.channels:
            by_id.setdefault(m.channel_id, []).append(m)
    inferred: list[str] = []
    for cid, msgs in sorted(by_id.items()):
        candidates = ([CHANNELS[cid - 1]] if 1 <= cid <= len(CHANNELS)
                      else list(ON_DEMAND_CHANNELS))
        fits = [ch for ch in candidates if ch.topic not in known_topics
                and all(_fits(ch, m.data) for m in msgs)] if ours else []
        if len(fits) != 1:
            continue
        ch = fits[0]
        same = out.schemas.get(cid)
        sid = cid if same is None or same.name == ch.schema_name else max(out.schemas) + 1
        out.schemas[sid] = Schema(id=sid, name=ch.schema_name, encoding="jsonschema",
                                  data=schema_bytes(ch))
        out.channels[cid] = Channel(id=cid, topic=ch.topic, message_encoding="json",
                                    schema_id=sid, metadata={})
        known_topics.add(ch.topic)
        inferred.append(f"{cid} ({ch.topic}, {len(msgs)} messages)")
    if inferred:
        out.warnings.append(
            f"{out.path}: the definition of channel(s) {', '.join(inferred)} was in damaged "
            "data; taken from daqd's channel layout (daq/schemas.py), every message checked "
            "against its schema")
    lost = {cid: n for cid, n in out.counts.items() if cid not in out.channels}
    if lost:
        out.undefined = sum(lost.values())
        out.warnings.append(
            f"{out.path}: {out.undefined} message(s) of channel(s) "
            f"{', '.join(map(str, sorted(lost)))} left out: their definition was in damaged "
            "data and they fit no channel of daqd's")
    out.messages = [m for m in out.messages if m.channel_id in out.channels
                    and (topics is None or out.channels[m.channel_id].topic in topics)]


def _fits(ch: LayoutChannel, data: bytes) -> bool:
    """The payload is a JSON object with the keys ``ch``'s schema requires and, if the
    schema allows no others, no others."""
    try:
        doc = json.loads(data)
    except (ValueError, UnicodeDecodeError):
        return False
    if not isinstance(doc, dict):
        return False
    schema = ch.schema
    if not set(schema.get("required", ())) <= doc.keys():
        return False
    return schema.get("additionalProperties", True) is not False \
        or doc.keys() <= schema["properties"].keys()


def _chunk_limit(compressed: int) -> int:
    return min(_CHUNK_LIMIT, 256 * compressed + (1 << 20))


def error_line(exc: BaseException) -> str:
    """The first line of an exception's message, or its type when it has none."""
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    return text or type(exc).__name__


#: Records that only index others: cutting one short loses no data.
_INDEX_OPCODES = frozenset({Opcode.MESSAGE_INDEX, Opcode.CHUNK_INDEX, Opcode.ATTACHMENT_INDEX,
                            Opcode.METADATA_INDEX, Opcode.STATISTICS, Opcode.SUMMARY_OFFSET,
                            Opcode.DATA_END, Opcode.FOOTER})

_RECORD_READERS: dict[int, Callable[[ReadDataStream], Any]] = {
    Opcode.HEADER: Header.read, Opcode.FOOTER: Footer.read, Opcode.SCHEMA: Schema.read,
    Opcode.CHANNEL: Channel.read, Opcode.CHUNK: Chunk.read,
    Opcode.MESSAGE_INDEX: MessageIndex.read, Opcode.CHUNK_INDEX: ChunkIndex.read,
    Opcode.ATTACHMENT: Attachment.read, Opcode.ATTACHMENT_INDEX: AttachmentIndex.read,
    Opcode.STATISTICS: Statistics.read, Opcode.METADATA: Metadata.read,
    Opcode.METADATA_INDEX: MetadataIndex.read, Opcode.DATA_END: DataEnd.read,
}
