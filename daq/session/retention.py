"""Opt-in retention: the oldest sessions go first, never one a calibration was fitted from.

``[session] keep_days`` deletes finished sessions older than that; ``max_total_gb``
deletes the oldest finished sessions until the rest fit. A session is never deleted
while it is recording (or paused), nor when a calibration version in
``state_dir/calibrations/*.json`` names it: its id, or one of its files, anywhere in the
version's provenance (``session_id``, ``data_files``, ``data_source``...), so that every
version can be refitted from its data.
"""

from __future__ import annotations

import logging
import os
import re
import stat
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

from calib.store import StoreError, read_json

from .index import _ID_RE, SessionInfo, list_sessions
from .recover import UNFINISHED

__all__ = ["Removed", "protected_sessions", "apply_retention"]

log = logging.getLogger(__name__)

_OPEN = UNFINISHED


@dataclass(frozen=True)
class Removed:
    """A session retention deleted, and why (``age`` or ``size``)."""

    id: str
    reason: str
    bytes: int


def _strings(doc: Any) -> Iterator[str]:
    if isinstance(doc, str):
        yield doc
    elif isinstance(doc, dict):
        for v in doc.values():
            yield from _strings(v)
    elif isinstance(doc, list):
        for v in doc:
            yield from _strings(v)


#: A session id anywhere in a string (a file name holds its session's id).
_ID_IN_TEXT = re.compile(_ID_RE.pattern)

#: File -> ((inode, size, mtime, ctime), the session ids it names): versions never
#: change, so each is read once per daemon, not at every session's end (10,000 versions).
_named: dict[Path, tuple[tuple[int, int, int, int], frozenset[str]]] = {}


def _ids_named_by(p: Path) -> frozenset[str]:
    """The session ids a version file names (with and without a ``-N`` suffix: a
    suffix may be a session's or a part's), read through the store's bounded reader.

    Raises
    ------
    StoreError, OSError
        It cannot be read (naming it).
    """
    st = os.lstat(p)
    key = (st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns)
    hit = _named.get(p)
    if hit is not None and hit[0] == key:
        return hit[1]
    ids: set[str] = set()
    for text in _strings(read_json(p)):       # nesting bounded by the reader
        for m in _ID_IN_TEXT.finditer(text):
            ids.update((m.group(0), m.group(0).split("-")[0]))
    _named[p] = (key, frozenset(ids))
    return _named[p][1]


def protected_sessions(calibrations_dir: Path, sessions: list[SessionInfo]) -> set[str]:
    """Ids of the sessions some calibration version names (its id or one of its files).

    A version that cannot be read protects every session (retention must not guess);
    what is not a regular file (a FIFO, a directory) is no version: skipped. Both are
    said, naming the file; neither blocks or raises.
    """
    named: set[str] = set()
    unreadable = False
    for p in sorted(Path(calibrations_dir).glob("*.json")):
        try:
            if not stat.S_ISREG(os.lstat(p).st_mode):
                log.warning("retention: %s is not a regular file (not a version): skipped", p)
                continue
            named |= _ids_named_by(p)
        except FileNotFoundError:
            continue
        except (OSError, StoreError) as exc:
            log.warning("retention: %s; keeping every session", exc)
            unreadable = True
    return {s.id for s in sessions if unreadable or s.id in named}


def _size(sessions_dir: Path, s: SessionInfo) -> int:
    total = 0
    for f in s.files:
        try:
            total += (sessions_dir / f).stat().st_size
        except OSError:
            pass
    return total


def apply_retention(sessions_dir: Path, calibrations_dir: Path, *, keep_days: float,
                    max_total_gb: float, now_ns: int | None = None) -> list[Removed]:
    """Delete what ``keep_days`` and ``max_total_gb`` rule out (0 = that rule off), oldest
    first; returns what was removed. Each removal is logged."""
    if keep_days <= 0 and max_total_gb <= 0:
        return []
    now = time.time_ns() if now_ns is None else now_ns
    sessions = list_sessions(sessions_dir)                     # oldest first
    keep = protected_sessions(calibrations_dir, sessions)
    sizes = {s.id: _size(sessions_dir, s) for s in sessions}
    total = sum(sizes.values())
    limit = max_total_gb * 1e9
    removed: list[Removed] = []
    for s in sessions:
        if s.status in _OPEN or s.id in keep:
            continue
        reason = ""
        if keep_days > 0 and now - s.created_ns > keep_days * 86400e9:
            reason = "age"
        elif max_total_gb > 0 and total > limit:
            reason = "size"
        if not reason:
            continue
        for name in s.files:                             # and recover's originals
            for p in [sessions_dir / name, *sessions_dir.glob(f"{name}.damaged*")]:
                p.unlink(missing_ok=True)
        (sessions_dir / f"{s.id}.json").unlink(missing_ok=True)   # the index last
        total -= sizes[s.id]
        removed.append(Removed(s.id, reason, sizes[s.id]))
        log.info("retention: deleted session %s (%s, %d bytes; keep_days %g, "
                 "max_total_gb %g)", s.id, "older than keep_days" if reason == "age"
                 else "over max_total_gb", sizes[s.id], keep_days, max_total_gb)
    return removed
