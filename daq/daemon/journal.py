"""Logging to stderr in the form journald understands, or readable on a terminal.

Under systemd, stderr is a stream into journald, which reads a leading ``<N>``
(syslog priority, 0 emerg .. 7 debug) as the line's priority and stamps the time
itself. One line is one journal entry, so a message's newlines (tracebacks,
multi-line reprs) are escaped as ``\\n`` to keep each event whole. On a terminal
the same records get a timestamp and the level name instead, tracebacks as usual.

Detection follows systemd.exec(5): journald sets ``$JOURNAL_STREAM`` to the
``device:inode`` of the stream it connected; it applies when it matches stderr
(so a daemon whose stderr was redirected elsewhere gets plain lines).
"""

from __future__ import annotations

import logging
import os
import sys
from typing import IO, Mapping

__all__ = ["setup_logging", "JournalFormatter", "TerminalFormatter", "stderr_is_journal",
           "syslog_priority"]


def syslog_priority(levelno: int) -> int:
    """The syslog priority for a logging level: CRITICAL 2, ERROR 3, WARNING 4,
    INFO 6, DEBUG 7; custom levels between INFO and WARNING are notice, 5."""
    if levelno >= logging.CRITICAL:
        return 2
    if levelno >= logging.ERROR:
        return 3
    if levelno >= logging.WARNING:
        return 4
    if levelno > logging.INFO:
        return 5
    if levelno >= logging.INFO:
        return 6
    return 7


def stderr_is_journal(stream: IO[str] | None = None,
                      environ: Mapping[str, str] | None = None) -> bool:
    """True when ``stream`` (default stderr) is the journald stream ``$JOURNAL_STREAM`` names."""
    env = os.environ if environ is None else environ
    value = env.get("JOURNAL_STREAM", "")
    if not value:
        return False
    stream = sys.stderr if stream is None else stream
    try:
        dev, ino = (int(part) for part in value.split(":", 1))
        st = os.fstat(stream.fileno())
    except (ValueError, OSError, AttributeError):
        return False
    return (st.st_dev, st.st_ino) == (dev, ino)


class JournalFormatter(logging.Formatter):
    """``<N>logger: message`` on one line; newlines (tracebacks too) written as ``\\n``
    and backslashes doubled, so the escaping can be undone."""

    def __init__(self) -> None:
        super().__init__("%(name)s: %(message)s")

    def format(self, record: logging.LogRecord) -> str:
        text = super().format(record)       # includes exc_info and stack_info
        text = text.replace("\\", "\\\\").replace("\r", "\\r").replace("\n", "\\n")
        return f"<{syslog_priority(record.levelno)}>{text}"


class TerminalFormatter(logging.Formatter):
    """``2026-12-14 06:30:00,123 WARNING daq.daemon: message`` for a person reading."""

    def __init__(self) -> None:
        super().__init__("%(asctime)s %(levelname)s %(name)s: %(message)s")


class _Handler(logging.StreamHandler[IO[str]]):
    """Our handler, so that a second :func:`setup_logging` replaces it."""


def setup_logging(level: int | str = logging.INFO, journal: bool | None = None,
                  stream: IO[str] | None = None) -> logging.Handler:
    """Send the root logger to ``stream`` (stderr) in journal or terminal form.

    Parameters
    ----------
    level : int or str
        Root logger level (``"DEBUG"``, ``logging.INFO``...).
    journal : bool, optional
        Force priority-prefixed lines (True) or the terminal form (False); by
        default detected with :func:`stderr_is_journal`.
    stream : text stream, optional
        Where to write; default ``sys.stderr``.

    Returns
    -------
    logging.Handler
        The installed handler (replacing one from an earlier call).

    Raises
    ------
    ValueError
        For a level name logging does not know.
    """
    if isinstance(level, str):
        named = logging.getLevelName(level.upper())
        if not isinstance(named, int):
            raise ValueError(f"unknown log level {level!r} "
                             "(expected DEBUG, INFO, WARNING, ERROR or CRITICAL)")
        level = named
    if journal is None:
        journal = stderr_is_journal(stream)
    handler = _Handler(stream)      # StreamHandler(None) writes to sys.stderr
    handler.setFormatter(JournalFormatter() if journal else TerminalFormatter())
    root = logging.getLogger()
    for old in [h for h in root.handlers if isinstance(h, _Handler)]:
        root.removeHandler(old)
        old.close()
    root.addHandler(handler)
    root.setLevel(level)
    return handler
