"""What ``daqctl recalibrate --live`` shows while the job runs.

On a terminal, a block of a few lines redrawn in place: the time and poses, one line
per fitted parameter (its predicted 1-sigma against the target, as a bar), one for
the workspace coverage, and the next move on lines of its own, wrapped at word
boundaries to the terminal's width (read again at every redraw, and at once on
SIGWINCH). The hint that tells the technician where to move is the point of the
guided procedure, so no line is ever cut: a long one wraps.

Without a terminal (a pipe, a log file): one line when something the operator acts on
changes (phase, a 1-sigma as printed, coverage, the next move), at most one every
:data:`PLAIN_EVERY_S` seconds.
"""

from __future__ import annotations

import io
import math
import os
import shutil
import signal
import sys
import textwrap
from types import FrameType
from typing import Any, TextIO

__all__ = ["Screen", "PlainLog", "screen_lines", "progress_line", "fit_terminal",
           "terminal_width", "PLAIN_EVERY_S"]

#: Seconds between two progress lines without a terminal, at the least.
PLAIN_EVERY_S = 5.0


def _sigma(p: dict[str, Any]) -> str:
    s = p.get("sigma")
    return "?" if s is None else (f"{s:.3f}" if p.get("unit") == "mm" else f"{s:.4f}")


def _phase(st: dict[str, Any]) -> str | None:
    return ("deciding on the kept poses" if st.get("phase", st.get("state")) == "deciding"
            else None)


def progress_line(st: dict[str, Any]) -> str:
    """Progress as one line (``daqctl status``, and the lines without a terminal)."""
    params = st.get("parameters") or []
    sigmas = " ".join(f"{p['name']} {_sigma(p)}" for p in params)
    target = st.get("target_sigma")
    parts = [f"{st.get('elapsed_s', 0.0):5.1f} s", f"{st.get('usable_poses', 0)} poses"]
    phase = _phase(st)
    if phase:
        parts.insert(0, phase + ":")
    if sigmas:
        parts.append(f"sigma {sigmas} (target {target:g} mm)")
    parts.append(f"coverage {100 * st.get('coverage', 0.0):.0f} %")
    if st.get("next_move"):
        parts.append(f"next: {st['next_move']}")
    return "  ".join(parts)


def _bar(sigma: float | None, target: float, width: int) -> str:
    """``[#####.....]``: the share of the way from nothing to the target (full at it)."""
    frac = 0.0 if sigma is None or not sigma > 0 else min(1.0, target / sigma)
    filled = int(math.floor(frac * width + 1e-9))
    return "[" + "#" * filled + "." * (width - filled) + "]"


def _wrap(text: str, width: int, first: str, rest: str) -> list[str]:
    """``text`` wrapped at spaces to lines shorter than ``width`` (a line as wide as the
    terminal would make it wrap by itself); a word longer than a line stays whole."""
    return textwrap.wrap(text, width=max(width - 1, len(first) + 1), initial_indent=first,
                         subsequent_indent=rest, break_long_words=False,
                         break_on_hyphens=False) or [first.rstrip()]


def terminal_width(out: TextIO) -> int:
    """The width of the terminal ``out`` writes to, as it is now (not ``$COLUMNS``,
    which a resize does not change), else ``shutil``'s answer (a pty nobody sized
    says 0)."""
    try:
        columns = os.get_terminal_size(out.fileno()).columns
    except (OSError, ValueError, AttributeError, io.UnsupportedOperation):
        columns = 0
    return columns if columns > 0 else shutil.get_terminal_size((80, 24)).columns


def fit_terminal(text: str, tty: bool, hang: int | None = None) -> str:
    """``text`` as printed: on a terminal each line wrapped at word boundaries to its
    width (indented as the line was, continuation two columns further, or ``hang``
    columns in: under the values of a ``label   value`` table); else as is."""
    if not tty:
        return text
    width = terminal_width(sys.stdout)
    out = []
    for line in text.split("\n"):
        indent = " " * (len(line) - len(line.lstrip(" ")))
        rest = " " * hang if hang is not None else indent + "  "
        out += _wrap(line.strip(" "), width, indent, rest) if line.strip() else [""]
    return "\n".join(out)


def screen_lines(st: dict[str, Any], width: int) -> list[str]:
    """The block for a job's status at a terminal ``width`` columns wide."""
    width = max(width, 1)
    lines = _wrap(f"{st.get('elapsed_s', 0.0):.1f} s of motion, "
                  f"{st.get('usable_poses', 0)} usable poses, {st.get('kept_poses', 0)} "
                  "kept" + (f"; {_phase(st)}" if _phase(st) else ""), width, "", "  ")
    params = st.get("parameters") or []
    bar = max(5, min(20, width - 45))
    for p in params:
        unit = p.get("unit", "mm")
        target = p.get("target", st.get("target_sigma") or 0.0)
        tgt = f"{target:.3f}" if unit == "mm" else f"{target:.4f}"
        done = " ok" if p.get("sigma") is not None and p["sigma"] <= target else ""
        lines += _wrap(f"{p['name']:<4} 1-sigma {_sigma(p):>6} {unit}, target {tgt}  "
                       f"{_bar(p.get('sigma'), target, bar)}{done}", width, "", "     ")
    lines += _wrap(f"coverage {100 * st.get('coverage', 0.0):.0f} % of the workspace "
                   "(cells with 5 poses or more)", width, "", "  ")
    if st.get("next_move"):
        lines += _wrap(st["next_move"], width, "next: ", "      ")
    return lines


class Screen:
    """The block on a terminal, redrawn in place.

    The cursor is left at the end of the block's last line; a redraw goes back up to
    its first line (every line is shorter than the width, so one line is one row) and
    clears to the end of the screen. After a resize (SIGWINCH, or a width that changed
    since the last draw) terminals reflow what they show each in their own way, so the
    block is drawn again from the top of a cleared screen.
    """

    def __init__(self, out: TextIO) -> None:
        self.out = out
        self._drawn: list[str] = []
        self._width_drawn = 0
        self._last: dict[str, Any] | None = None
        self.resized = False
        self._old: Any = None

    def __enter__(self) -> "Screen":
        try:
            self._old = signal.signal(signal.SIGWINCH, self._on_winch)
        except ValueError:                      # not the main thread: width per redraw
            self._old = None
        return self

    def __exit__(self, *exc: object) -> None:
        if self._old is not None:
            signal.signal(signal.SIGWINCH, self._old)

    def _on_winch(self, _sig: int, _frame: FrameType | None) -> None:
        self.resized = True

    def draw(self, st: dict[str, Any] | None = None) -> None:
        """Draw ``st`` (or the last status again, after a resize)."""
        self.resized = False
        if st is not None:
            self._last = st
        if self._last is None:
            return
        width = terminal_width(self.out)
        lines = screen_lines(self._last, width)
        back = self._back() if width == self._width_drawn else "\x1b[H\x1b[J"
        self.out.write((back if self._drawn else "") + "\n".join(lines))
        self.out.flush()
        self._drawn, self._width_drawn = lines, width

    def _back(self) -> str:
        """Back to the first line of what was drawn, and clear from there down."""
        up = len(self._drawn) - 1
        return "\r" + (f"\x1b[{up}A" if up > 0 else "") + "\x1b[J"

    def clear(self) -> None:
        """Take the block away (the summary replaces it)."""
        if self._drawn:
            self.out.write(self._back())
            self.out.flush()
        self._drawn = []


class PlainLog:
    """Progress lines without a terminal: when something changes, at most one every
    :data:`PLAIN_EVERY_S` seconds."""

    def __init__(self, out: TextIO) -> None:
        self.out = out
        self._key: tuple[Any, ...] | None = None
        self._at = -math.inf

    @staticmethod
    def _changes(st: dict[str, Any]) -> tuple[Any, ...]:
        return (_phase(st), tuple(_sigma(p) for p in st.get("parameters") or []),
                round(100 * st.get("coverage", 0.0)), st.get("next_move"))

    def show(self, st: dict[str, Any], now: float) -> bool:
        """Print ``st``'s line if due (``now``: monotonic seconds); True if printed."""
        key = self._changes(st)
        if not st.get("parameters") or key == self._key or now - self._at < PLAIN_EVERY_S:
            return False
        print(progress_line(st), file=self.out, flush=True)
        self._key, self._at = key, now
        return True
