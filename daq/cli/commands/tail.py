"""daqctl ``tail``: the newest sample, its age and the calibration in force, until Ctrl-C.

On a terminal a full-screen view is redrawn in place (as ``can.viewer`` does); in a pipe,
with ``--plain`` or ``--json``, a line for the newest sample at each refresh (every
``--interval`` seconds, when a new one came: a subsample of the board's rate). Nothing old is shown as live: a
sample older than :data:`STALE_S` is marked stale, and while none arrive the view (or a
line every :data:`SILENT_EVERY_S` seconds) says ``no samples for N s``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Any, Sequence, TextIO

from .. import colour
from ...errors import CliError
from . import not_running, socket_path

__all__ = ["cmd_tail", "sample_line", "screen_lines", "STALE_S"]

#: A sample older than this is not presented as live (20 Hz boards: 20 samples missed).
STALE_S = 1.0
#: While no sample arrives, plain output says so this often (the first time after STALE_S).
SILENT_EVERY_S = 5.0

HEADER = (f"{'seq':>6} {'c1':>5} {'c2':>5} {'c3':>5} {'c4':>5} | "
          f"{'d1':>7} {'d2':>7} {'d3':>7} {'d4':>7} mm | "
          f"{'alpha':>7} {'beta':>6} {'gamma':>7} deg | consist. mm | {'age s':>6} calib.")


def calibration_label(v: dict[str, Any]) -> str:
    version = v.get("calibration_version")
    return "blueprint" if version is None else f"v{version}"


def sample_line(v: dict[str, Any], out: TextIO) -> str:
    """One plain line for the live snapshot ``v`` (a sample), stale ones marked."""
    line = (f"{v['seq']:>6} " + " ".join(f"{x:>5}" for x in v["counts"])
            + " | " + " ".join(f"{x:7.2f}" for x in v["lengths_mm"])
            + " | " + f"{v['zyz_deg'][0]:7.1f} {v['zyz_deg'][1]:6.1f} "
            f"{v['zyz_deg'][2]:7.1f} | {v['consistency_mm']:11.3f} | "
            f"{v['age_s']:6.2f} {calibration_label(v)}")
    if not v["converged"]:
        line += colour.paint("  (not converged)", "warning", out)
    if v["age_s"] > STALE_S:
        line += colour.fault(f"  STALE: {v['age_s']:.1f} s old", out)
    return line


def silent_line(seconds: float, out: TextIO) -> str:
    return colour.fault(f"no samples for {seconds:.0f} s", out)


def screen_lines(v: dict[str, Any], silent_s: float, out: TextIO) -> list[str]:
    """The full-screen view of the snapshot ``v``; ``silent_s``: since the last new sample."""
    now = time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime())
    lines = [f"daqctl tail   {now} UTC   {v.get('samples', 0)} samples, "
             f"{v.get('rate_hz', 0.0):.2f} Hz   (Ctrl-C to quit)", ""]
    if "seq" not in v:
        return lines + [silent_line(silent_s, out) + " (none since daqd started)"]
    age = v["age_s"]
    age_text = f"age {age:.2f} s"
    lines.append(f"sample       seq {v['seq']}   "
                 + (colour.fault(age_text + "  STALE", out) if age > STALE_S else age_text)
                 + f"   calibration {calibration_label(v)}")
    lines.append(f"{'':12} " + " ".join(f"{'LVDT ' + str(i + 1):>9}" for i in range(4)))
    lines.append(f"{'counts':12} " + " ".join(f"{x:>9}" for x in v["counts"]))
    lines.append(f"{'length mm':12} " + " ".join(f"{x:9.2f}" for x in v["lengths_mm"]))
    if v.get("residual_mm") is not None:
        lines.append(f"{'residual mm':12} " + " ".join(f"{x:9.3f}" for x in v["residual_mm"]))
    a, b, g = v["zyz_deg"]
    lines.append(f"{'orientation':12} alpha {a:7.1f}  beta {b:6.1f}  gamma {g:7.1f} deg "
                 "(Z-Y-Z)")
    converged = "" if v["converged"] else colour.paint("  not converged", "warning", out)
    lines.append(f"{'consistency':12} {v['consistency_mm']:.3f} mm{converged}")
    if v.get("gap"):
        lines.append(colour.fault(f"{'gap':12} {v['gap']} sample(s) missing before it", out))
    if silent_s > STALE_S:
        lines += ["", silent_line(silent_s, out)]
    return lines


class _Screen:
    """The terminal's alternate screen, redrawn in place; restored on exit."""

    def __init__(self, out: TextIO) -> None:
        self.out = out

    def __enter__(self) -> "_Screen":
        self.out.write("\x1b[?1049h\x1b[?25l")          # alternate screen, hide cursor
        return self

    def draw(self, lines: Sequence[str]) -> None:
        self.out.write("\x1b[H" + "".join(f"{ln}\x1b[K\n" for ln in lines) + "\x1b[J")
        self.out.flush()

    def __exit__(self, *exc: object) -> None:
        self.out.write("\x1b[?25h\x1b[?1049l")
        self.out.flush()


def cmd_tail(args: argparse.Namespace) -> int:
    from ...control import ControlClient, ControlError, DaemonNotRunning

    out = sys.stdout
    full_screen = not (args.json or args.plain) and out.isatty()
    sock = socket_path(args)
    try:
        with ControlClient(sock) as c:
            if full_screen:
                with _Screen(out) as screen:
                    _follow_screen(c, args, screen)
            else:
                _follow_lines(c, args, out)
    except DaemonNotRunning:
        raise not_running(args, sock) from None
    except ControlError as exc:
        raise CliError(str(exc)) from None
    except KeyboardInterrupt:
        return 0
    return 0


def _follow_lines(c: Any, args: argparse.Namespace, out: TextIO) -> None:
    if not args.json:
        print(HEADER, file=out)
    n, last_seq = 0, None
    last_new = time.monotonic()
    said_silent = 0.0                    # the silence (s) last reported, 0: not yet
    while args.count is None or n < args.count:
        v = c.call("live")
        now = time.monotonic()
        if "seq" in v and v["seq"] != last_seq:
            last_seq, n, said_silent = v["seq"], n + 1, 0.0
            last_new = now - v["age_s"]
            print(json.dumps(v) if args.json else sample_line(v, out), file=out)
            out.flush()
        else:
            silent = now - last_new
            due = STALE_S if said_silent == 0.0 else said_silent + SILENT_EVERY_S
            if silent >= due:
                said_silent = silent
                print(json.dumps({"no_samples_s": round(silent, 1)}) if args.json
                      else silent_line(silent, out), file=out)
                out.flush()
        time.sleep(args.interval)


def _follow_screen(c: Any, args: argparse.Namespace, screen: _Screen) -> None:
    n, last_seq = 0, None
    last_new = time.monotonic()
    while args.count is None or n < args.count:
        v = c.call("live")
        now = time.monotonic()
        if "seq" in v and v["seq"] != last_seq:
            last_seq, n = v["seq"], n + 1
            last_new = now - v["age_s"]
        screen.draw(screen_lines(v, now - last_new, screen.out))
        time.sleep(args.interval)
