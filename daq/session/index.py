"""Session names and the session index: ``<id>.json`` beside each session's MCAP file(s).

The ``daqctl sessions`` commands read the index without the daemon; a session is
found by its id, its name (the newest of that name) or ``latest``.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from calib.files import atomic_write

from ..errors import DaqError
from ..schemas import iso_time

__all__ = ["SessionError", "SessionInfo", "check_name", "new_session_id", "list_sessions",
           "load_info", "find_session", "write_info"]

_ID_RE = re.compile(r"\d{8}T\d{6}Z(-\d+)?")


class SessionError(DaqError):
    """A session that cannot be written, found or read; the message names it."""


def check_name(name: str) -> str:
    """A session name is a label: 1-80 printable characters, no ``/`` or ``\\``, no
    leading or trailing space, and never something that names another session (an id
    such as ``20261217T120000Z``, or ``latest``).

    Printable as :meth:`str.isprintable` says: no control or format characters (a
    bidirectional override), no lone surrogates (one once left an unreadable index
    that broke ``sessions list``), no separators but the plain space.

    Raises
    ------
    ValueError
        Saying what is wrong with it.
    """
    what = f"session name {name!r}"
    if not isinstance(name, str) or not 1 <= len(name) <= 80:
        raise ValueError(f"{what}: expected 1-80 characters (it is a label, not a path)")
    if not name.isprintable() or "/" in name or "\\" in name:
        raise ValueError(f"{what}: expected printable characters, no '/' or '\\' (it is "
                         "a label, not a path)")
    if name != name.strip() or name in (".", ".."):
        raise ValueError(f"{what}: no leading or trailing spaces, not '.' or '..'")
    if name == "latest" or _ID_RE.fullmatch(name):
        raise ValueError(f"{what}: it would name another session ('latest' and session "
                         "ids are how sessions are found)")
    return name


@dataclass
class SessionInfo:
    """What ``sessions list`` shows, kept in ``<id>.json`` beside the MCAP file(s).

    ``files``: MCAP file names relative to the sessions directory, in order.
    ``status``: ``recording`` (open, or left by a crash), ``paused`` (waiting for disk
    space), ``complete``, ``recovered``, ``failed`` (a writer error ended it) or
    ``incomplete`` (stopped while a full disk kept a part from being finished: completed
    when space returns, or at the next start). Times are ns since the epoch (log times of the first and last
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
        d["start_time"] = None if self.start_ns is None else iso_time(self.start_ns)
        d["duration_s"] = round(self.duration_s, 6)
        return d


def write_info(sessions_dir: Path, info: SessionInfo) -> None:
    """Write the index file atomically (a reader sees the old or the new one)."""
    atomic_write(sessions_dir / f"{info.id}.json", json.dumps(dataclasses.asdict(info), indent=1))


def _printable(v: Any) -> Any:
    """A string from an old index as something a terminal can show (a lone surrogate
    written before names were checked becomes ``\\ud800``)."""
    if isinstance(v, str):
        return v.encode("utf-8", "backslashreplace").decode("utf-8")
    return v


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
        return SessionInfo(**{k: _printable(v) for k, v in doc.items() if k in names})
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
    out: list[SessionInfo] = []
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
    for s in sessions:                     # an id first: a name never hides one
        if s.id == key:
            return s
    if key == "latest" and sessions:
        return sessions[-1]
    for s in reversed(sessions):
        if s.name == key:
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
