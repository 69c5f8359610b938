"""Colour for daqctl's refusals, warnings and faults, on a terminal only.

One home for the decision (https://no-color.org): colour only when the stream is a
terminal, ``$NO_COLOR`` is unset or empty and ``$TERM`` is not ``dumb``; a pipe, a file or
a log never receives escape sequences. The text is the same either way, so what a script
matches does not depend on where it runs.
"""

from __future__ import annotations

import os
import sys
from typing import TextIO

__all__ = ["enabled", "paint", "refusal", "warning", "fault", "ok"]

#: SGR codes per kind of line: refusals bold red, faults red, warnings yellow, good green.
_CODES = {"refusal": "1;31", "fault": "31", "warning": "33", "ok": "32"}


def enabled(stream: TextIO) -> bool:
    """Whether ``stream`` should get colour: a terminal, no ``NO_COLOR``, no dumb TERM."""
    if os.environ.get("NO_COLOR") or os.environ.get("TERM") == "dumb":
        return False
    isatty = getattr(stream, "isatty", None)
    try:
        return bool(isatty and isatty())
    except ValueError:          # a closed stream
        return False


def paint(text: str, kind: str, stream: TextIO) -> str:
    """``text`` wrapped in the colour of ``kind`` when ``stream`` takes colour."""
    if not enabled(stream):
        return text
    return f"\x1b[{_CODES[kind]}m{text}\x1b[0m"


def refusal(message: str, stream: TextIO | None = None) -> None:
    """Print ``daqctl: <message>``, the one line of a refused or failed command."""
    out = stream or sys.stderr
    print(paint(f"daqctl: {message}", "refusal", out), file=out)


def warning(message: str, stream: TextIO | None = None) -> None:
    """Print ``daqctl: warning: <message>``: the command goes on, but look at this."""
    out = stream or sys.stderr
    print(paint(f"daqctl: warning: {message}", "warning", out), file=out)


def fault(text: str, stream: TextIO | None = None) -> str:
    """``text`` coloured as a fault (stale data, drops, errors) for ``stream`` (stdout)."""
    return paint(text, "fault", stream or sys.stdout)


def ok(text: str, stream: TextIO | None = None) -> str:
    """``text`` coloured as healthy for ``stream`` (stdout)."""
    return paint(text, "ok", stream or sys.stdout)
