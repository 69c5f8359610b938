"""daqctl commands that talk to a running daemon: ``status``, ``record``, ``tail``, ``reload``,
and ``demo`` (which starts one).

They reach ``daqd`` over its control socket (``runtime_dir/daqd.sock`` of the same
configuration file, :mod:`daq.control`). Without a daemon they exit 1 with one line
saying so.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Any

from .. import colour
from ...errors import CliError
from . import config_of, daemon_call, human_bytes, positive_float, session_label

__all__ = ["register"]


def register(sub: "argparse._SubParsersAction[argparse.ArgumentParser]") -> None:
    """Add ``status``, ``record``, ``tail``, ``reload`` and ``demo`` to ``daqctl``."""
    p = sub.add_parser("status", help="what the daemon is doing",
                       description="Driver and port, achieved rate, what is wrong (PROBLEM "
                                   "lines), every counter that is not zero and how much it "
                                   "grew lately, active calibration, recording state and "
                                   "disk space.")
    p.add_argument("--json", action="store_true", help="print the daemon's JSON object")
    p.set_defaults(func=cmd_status)

    r = sub.add_parser("record", help="start or stop recording a session")
    rsub = r.add_subparsers(dest="record_command", metavar="SUBCOMMAND", required=True)
    start = rsub.add_parser("start", help="start a session (returns once it has begun)")
    start.add_argument("--name", metavar="N", help="a label for the session (not a path)")
    start.add_argument("--duration", type=positive_float, metavar="S",
                       help="stop by itself after S seconds")
    start.add_argument("--split-duration", type=positive_float, metavar="S",
                       help="start a new file every S seconds")
    start.add_argument("--split-size", type=positive_float, metavar="MB",
                       help="start a new file every MB megabytes")
    start.add_argument("--wait", action="store_true",
                       help="follow the recording to its end with a progress line (elapsed "
                            "of total, samples, drops); Ctrl-C then stops it and finishes "
                            "the file")
    start.add_argument("--json", action="store_true", help="print the session as JSON")
    start.set_defaults(func=cmd_record_start)
    stop = rsub.add_parser("stop", help="finish the session being recorded")
    stop.add_argument("--json", action="store_true", help="print the session as JSON")
    stop.set_defaults(func=cmd_record_stop)

    t = sub.add_parser("tail", help="live values in the terminal",
                       description="Counts, lengths, orientation and the consistency residual "
                                   "of the newest sample, with its age and the calibration "
                                   "in force, until Ctrl-C. On a terminal a full-screen view "
                                   "updated in place; otherwise a line for the newest "
                                   "sample at each refresh (--interval: one line every 0.5 s "
                                   "of a 20 Hz board, the samples in between not shown; "
                                   "'sessions export' has every one). A sample older than "
                                   "1 s is marked STALE, and while none arrive it says 'no "
                                   "samples for N s'.")
    t.add_argument("--interval", type=positive_float, default=0.5, metavar="S",
                   help="seconds between refreshes (default 0.5)")
    t.add_argument("--count", type=int, metavar="N", help="stop after N samples")
    t.add_argument("--plain", action="store_true",
                   help="lines (the newest sample at each refresh) even on a terminal")
    t.add_argument("--json", action="store_true",
                   help="one JSON object a line: the live snapshot, or {\"no_samples_s\": N} "
                        "while none arrive")
    t.set_defaults(func=_tail)

    rl = sub.add_parser("reload", help="make the daemon load the active calibration now")
    rl.set_defaults(func=cmd_reload)

    d = sub.add_parser(
        "demo", help="the main job on the simulator: a guided live recalibration",
        description="Start daqd on the sim driver (a shoulder whose LVDT 3 was replaced: "
                    "true d03 = 100.7 mm instead of the blueprint's 97, bench gain 3.731 "
                    "mm/V), run 'daqctl recalibrate --live --replaced 3' with its progress "
                    "line, and show the live leg lengths before and after and whether the "
                    "other offsets moved. Prints where everything is.")
    d.add_argument("--seconds", type=positive_float, default=300.0, metavar="S",
                   help="the recalibration's --duration: at most this many seconds of "
                        "motion (default 300; it usually stops by itself within a minute)")
    d.add_argument("--speed", type=positive_float, default=1.0, metavar="X",
                   help="run the simulated shoulder X times faster than real time (the "
                        "same samples; default 1)")
    d.add_argument("--workdir", metavar="DIR",
                   help="where to put the configuration, state and socket "
                        "(default: a new temporary directory, kept)")
    d.set_defaults(func=cmd_demo)


# -- helpers ----------------------------------------------------------------------------

def _tail(args: argparse.Namespace) -> int:
    """``daqctl tail`` (:mod:`daq.cli.commands.tail`, imported when it runs)."""
    from .tail import cmd_tail
    return cmd_tail(args)


#: ``daqctl status``'s label column ("cal. health  "): a long value continues under it.
LABEL_COLUMNS = 13


def _counters_line(counters: dict[str, int], moving: dict[str, Any]) -> str:
    """Every counter that is not zero, and by how much each grew lately: "1203 frames
    (+200 in 10 s), 6618 bytes skipped (+1240 in 10 s)"."""
    from ...diagnosis import COUNTER_NAMES
    grew = moving["grew"]
    parts = [f"{v} {COUNTER_NAMES.get(k, k.replace('_', ' '))}"
             + (f" (+{grew[k]} in {moving['span_s']:g} s)" if grew.get(k) else "")
             for k, v in counters.items() if v]
    if not any(v for k, v in counters.items() if k != "frames"):
        parts.append("no errors, drops or faults")
    return ", ".join(parts)


def _auto_line(auto: dict[str, Any]) -> str:
    """``[calibration] auto``: the open proposal (what to do about it), else the last
    outcome (an unidentified move: the motion that would settle it), else what it does."""
    if auto.get("problem"):
        return colour.fault(f"auto         {auto['mode']}: {auto['problem']}")
    proposal, last, pending = auto.get("proposal"), auto.get("last"), auto.get("pending")
    if proposal:
        return f"auto         {proposal['message']}"
    if last:
        return f"auto         {last['message']}"
    if pending:
        return (f"auto         {auto['mode']}: {pending['param']} to be fitted once the "
                f"poses since the drift watch named it identify it ({auto['poses']} kept)")
    return f"auto         {auto['mode']}: {auto['poses']} operating poses kept, nothing to fit"


# -- commands -----------------------------------------------------------------------------

def cmd_status(args: argparse.Namespace) -> int:
    st = daemon_call(args, "status")
    if args.json:
        print(json.dumps(st, indent=1))
        return 0
    rec = st["recording"]
    lines = [
        f"daqd {st['version']} (pid {st['pid']}), up {st['uptime_s']:.0f} s",
        f"driver       {st['driver']}",
        f"rate         {st['rate_hz']:.2f} Hz ({st['samples']} samples)",
        *(colour.fault(f"PROBLEM      {p}") for p in st["problems"]),
        f"counters     {_counters_line(st['counters'], st['moving'])}",
        f"calibration  {st['calibration']['label']}",
    ]
    if st["calibration"].get("problem"):
        lines.append(colour.fault(f"  refused    {st['calibration']['problem']}"))
    health = st.get("calibration_health")
    if health:
        lines.append(f"cal. health  {health['status']}: {health['message']}")
    auto = st.get("auto") or {}
    if auto.get("mode", "off") != "off":
        lines.append(_auto_line(auto))
    if rec["recording"]:
        lines.append(f"recording    {session_label(rec['id'], rec['name'])}: {rec['samples']} samples, "
                     f"{rec['duration_s']:.1f} s" + (f" of {rec['limit_s']:g} s"
                                                     if rec.get("limit_s") else "")
                     + f", {rec['file']}")
    else:
        lines.append("recording    no" + (f" (last: {rec['last_session']})"
                                          if rec.get("last_session") else ""))
    if rec.get("paused"):
        lines.append(colour.fault(f"  paused     {rec['paused']}"))
    elif rec.get("last_error"):
        lines.append(colour.fault(f"writer error {rec['last_error']}"))
    from .live_recalibrate import job_line
    job = job_line(st.get("calibration_job"))
    if job:
        lines.append(job)
    lines.append(f"disk         {human_bytes(st['disk']['free_bytes'])} free in {st['state_dir']}")
    from ..jobscreen import fit_terminal
    print(fit_terminal("\n".join(lines), sys.stdout.isatty(), hang=LABEL_COLUMNS))
    return 0


def _print_session(info: dict[str, Any], as_json: bool, verb: str) -> None:
    if as_json:
        print(json.dumps(info, indent=1))
    else:
        print(f"{verb} session {session_label(info['id'], info['name'])}: {info['path']}"
              + (f", {info['samples']} samples, {info['duration_s']:.1f} s"
                 if info.get("samples") else ""))


def cmd_record_start(args: argparse.Namespace) -> int:
    kw: dict[str, Any] = {}
    if args.name is not None:
        kw["name"] = args.name
    if args.duration is not None:
        kw["duration_s"] = args.duration
    if args.split_duration is not None:
        kw["split_duration_s"] = args.split_duration
    if args.split_size is not None:
        kw["split_size_mb"] = args.split_size
    info = daemon_call(args, "record_start", **kw)
    if args.wait:
        return _wait_for_end(args, info)
    _print_session(info, args.json, "recording")
    return 0


#: Without a terminal, ``record start --wait`` prints a progress line this often.
PLAIN_PROGRESS_EVERY_S = 5.0


def _progress(rec: dict[str, Any], dropped: int, out: Any) -> str:
    total = f" of {rec['limit_s']:g}" if rec.get("limit_s") else ""
    drops = f"{dropped} drop(s)"
    return (f"{rec['id']}: {rec['duration_s']:.1f}{total} s, {rec['samples']} samples, "
            + (colour.fault(drops, out) if dropped else drops)
            + (f", {rec['parts']} parts" if rec.get("parts", 1) > 1 else ""))


def _drops(st: dict[str, Any]) -> int:
    return int(st["drops"]["missing"]) + int(st["drops"]["queue_overflows"])


def _wait_for_end(args: argparse.Namespace, info: dict[str, Any]) -> int:
    """Follow the session ``info`` until it ends (``--duration``, or stopped elsewhere);
    Ctrl-C stops it. Drops are the daemon's missing samples and queue overflows since it
    began. The finished session is printed as ``record stop`` prints it."""
    out = sys.stdout
    tty = out.isatty() and not args.json
    st = daemon_call(args, "status")
    base = _drops(st)
    if not args.json:
        print(f"recording session {session_label(info['id'], info['name'])}: {info['path']}"
              + ("" if tty else "; Ctrl-C stops it"), file=out)
    last_print = 0.0
    try:
        while True:
            st = daemon_call(args, "status")
            rec = st["recording"]
            if not rec.get("recording") or rec.get("id") != info["id"]:
                break
            now = time.monotonic()
            if args.json:
                pass
            elif tty:
                out.write("\r" + _progress(rec, _drops(st) - base, out)
                          + "  (Ctrl-C stops it)\x1b[K")
                out.flush()
            elif now - last_print >= PLAIN_PROGRESS_EVERY_S:
                last_print = now
                print(_progress(rec, _drops(st) - base, out), file=out, flush=True)
            time.sleep(0.5)
    except KeyboardInterrupt:
        if tty:
            out.write("\n")
        _print_session(daemon_call(args, "record_stop", timeout=60.0), args.json, "finished")
        return 0
    if tty:
        out.write("\n")
    _print_session(_finished(args, info), args.json, "finished")
    return 0


def _finished(args: argparse.Namespace, info: dict[str, Any]) -> dict[str, Any]:
    """The index entry of a session that ended by itself (as ``sessions list --json``)."""
    from ...session import SessionError, find_session
    d = config_of(args).paths.sessions_dir
    try:
        return dict(find_session(d, info["id"]).as_json(d))
    except SessionError as exc:
        raise CliError(f"session {info['id']} ended, but its index cannot be read: {exc}"
                       ) from None


def cmd_record_stop(args: argparse.Namespace) -> int:
    _print_session(daemon_call(args, "record_stop", timeout=60.0), args.json, "finished")
    return 0


def cmd_reload(args: argparse.Namespace) -> int:
    r = daemon_call(args, "reload")
    print(f"calibration {r['label']} in force" if r.get("in_force") else
          f"calibration {r['label']} loaded; in force from the acquisition loop's next pass")
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from ..demo import run_demo
    return run_demo(seconds=args.seconds, workdir=args.workdir, speed=args.speed)
