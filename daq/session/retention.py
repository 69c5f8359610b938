"""Opt-in retention: the oldest sessions go first, never one a calibration was fitted from.

``[session] keep_days`` deletes finished sessions older than that; ``max_total_gb``
deletes the oldest finished sessions until the rest fit. A session is never deleted
while it is recording (or paused), nor when a calibration version in
``state_dir/calibrations/*.json`` names it: its id, or one of its files, anywhere in the
version's provenance (``session_id``, ``data_files``, ``data_source``...), so that every
version can be refitted from its data.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

from .index import SessionInfo, list_sessions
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


def protected_sessions(calibrations_dir: Path, sessions: list[SessionInfo]) -> set[str]:
    """Ids of the sessions some calibration version names (its id or one of its files).

    A version that cannot be read protects every session: retention must not guess.
    """
    texts: list[str] = []
    for p in sorted(Path(calibrations_dir).glob("*.json")):
        try:
            texts.extend(_strings(json.loads(p.read_text(encoding="utf-8"))))
        except (OSError, ValueError) as exc:
            log.warning("retention: %s unreadable (%s); keeping every session", p, exc)
            return {s.id for s in sessions}
    out = set()
    for s in sessions:
        names = [s.id, *s.files]
        if any(n in t for t in texts for n in names):
            out.add(s.id)
    return out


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
