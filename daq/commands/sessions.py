"""daqctl commands: ``sessions list|info|export|recover``.

They read ``state_dir/sessions`` directly (the index files and the MCAP files), so
they work with the daemon stopped. A session is named by its id, its name (the
newest of that name) or ``latest``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..errors import CliError
from . import config_of, require_dir

if TYPE_CHECKING:
    from ..session import SessionInfo

__all__ = ["register"]


def register(sub: "argparse._SubParsersAction[argparse.ArgumentParser]") -> None:
    """Add ``sessions`` and its subcommands to ``daqctl``."""
    p = sub.add_parser("sessions", help="list, inspect, export or recover recorded sessions",
                       description="Read the sessions in the state directory (no daemon needed).")
    ssub = p.add_subparsers(dest="sessions_command", metavar="SUBCOMMAND", required=True)

    ls = ssub.add_parser("list", help="every session, oldest first")
    _state_dir(ls)
    ls.add_argument("--json", action="store_true",
                    help="a JSON array: id, name, path, files, start_time, duration_s, "
                         "samples, status, ...")
    ls.set_defaults(func=cmd_list)

    info = ssub.add_parser("info", help="one session: index, channels, metadata, attachments")
    info.add_argument("session", metavar="SESSION", help="id, name or 'latest'")
    _state_dir(info)
    info.add_argument("--json", action="store_true", help="print JSON")
    info.set_defaults(func=cmd_info)

    ex = ssub.add_parser("export", help="write a session's raw samples as CSV (spec section 2)")
    ex.add_argument("session", metavar="SESSION",
                    help="a session id, name or 'latest', or an MCAP file")
    ex.add_argument("--csv", action="store_true", required=True,
                    help="CSV t_s,c1,c2,c3,c4 (the offline tools read it)")
    ex.add_argument("--out", metavar="FILE", help="default: <id>.csv in the current directory")
    ex.add_argument("--skip-damaged", action="store_true",
                    help="leave a damaged chunk's samples out (and say so) instead of refusing")
    _state_dir(ex)
    ex.set_defaults(func=cmd_export)

    rc = ssub.add_parser("recover",
                         help="make a cut-off or damaged session file complete and indexed",
                         description="Rewrite every intact record into a complete MCAP file "
                                     "(a damaged or cut-off chunk is left out). In place by "
                                     "default, keeping the original as FILE.damaged. Exit "
                                     "status 3 when data was lost, 0 when none was.")
    rc.add_argument("file", metavar="FILE", help="the MCAP file")
    rc.add_argument("--out", metavar="OUT", help="write the result here; leave FILE as it is")
    rc.add_argument("--json", action="store_true", help="print what was done as JSON")
    rc.set_defaults(func=cmd_recover)


def _state_dir(p: argparse.ArgumentParser) -> None:
    p.add_argument("--state-dir", metavar="DIR",
                   help="the daemon's state directory (default: from the configuration)")


def _sessions_dir(args: argparse.Namespace) -> Path:
    """``state_dir/sessions``; a state directory that does not exist is refused by name
    (it is a wrong --config or --state-dir, not a daemon that has recorded nothing)."""
    if getattr(args, "state_dir", None):
        state = Path(args.state_dir)
    else:
        state = config_of(args).paths.state_dir
    return require_dir(state, "state directory", args) / "sessions"


def _find(args: argparse.Namespace) -> "tuple[Path, SessionInfo]":
    from ..session import SessionError, find_session
    d = _sessions_dir(args)
    try:
        return d, find_session(d, args.session)
    except SessionError as exc:
        raise CliError(str(exc)) from None


def cmd_list(args: argparse.Namespace) -> int:
    from ..session import SessionError, list_sessions
    d = _sessions_dir(args)
    try:
        sessions = list_sessions(d)
    except SessionError as exc:
        raise CliError(str(exc)) from None
    if args.json:
        print(json.dumps([s.as_json(d) for s in sessions], indent=1))
        return 0
    if not sessions:
        print(f"no sessions in {d}")
        return 0
    print(f"{'id':<20} {'name':<24} {'start (UTC)':<24} {'duration':>9} {'samples':>8} "
          f"{'status':<10} files")
    for s in sessions:
        j = s.as_json(d)
        print(f"{s.id:<20} {s.name[:24]:<24} {j['start_time'] or '-':<24} "
              f"{s.duration_s:8.1f}s {s.samples:>8} {s.status:<10} {len(s.files)}")
    return 0


def cmd_info(args: argparse.Namespace) -> int:
    from ..mcapfile import McapFileError, read_mcap_file

    d, s = _find(args)
    out: dict[str, Any] = s.as_json(d)
    parts = []
    for f in out["files"]:
        part: dict[str, Any] = {"file": f}
        try:
            c = read_mcap_file(f, keep=lambda _cid: False)
        except McapFileError as exc:
            part["error"] = str(exc)
            parts.append(part)
            continue
        part["channels"] = c.topic_counts()
        part["chunks"] = c.chunks
        part["metadata"] = {m.name: dict(m.metadata) for m in c.metadata}
        part["attachments"] = [a.name for a in c.attachments]
        part["finished"] = c.finished
        problems = [str(x) for x in c.damage] + c.warnings
        if c.cut:
            problems.append(f"not finished: {c.cut}; 'daqctl sessions recover {f}' makes "
                            "it complete")
        if problems:
            part["problems"] = problems
        parts.append(part)
    out["parts"] = parts
    if args.json:
        print(json.dumps(out, indent=1))
        return 0
    print(f"session   {s.id}  ({s.name})\nstatus    {s.status}\n"
          f"start     {out['start_time']}\nduration  {s.duration_s:.2f} s\n"
          f"samples   {s.samples}  (writer-queue overflows {s.overflows})\n"
          f"driver    {s.driver}\nrobot     {s.robot_id}  operator {s.operator or '-'}\n"
          f"calib.    {'blueprint' if s.calibration_version is None else 'v%d' % s.calibration_version}")
    for p in parts:
        print(f"file      {p['file']}")
        if "error" in p:
            print(f"          {p['error']}")
            continue
        for topic, n in p["channels"].items():
            print(f"          {topic:<24} {n} messages")
        print(f"          {p['chunks']} chunks; attachments: {', '.join(p['attachments'])}")
        for problem in p.get("problems", []):
            print(f"          {problem}")
    return 0


def _export_source(args: argparse.Namespace) -> tuple[list[Path], str, str]:
    """``SESSION``: a file path, else a session id, name or ``latest``; returns the
    files, the name for the default output and a description for the CSV comment."""
    path = Path(args.session)
    if path.is_file() or path.suffix.lower() == ".mcap" or "/" in args.session:
        return [path], path.stem, f"file {path.name}"
    d, s = _find(args)
    return ([d / f for f in s.files], s.id,
            f"session {s.id} ({s.name}), driver {s.driver}")


def cmd_export(args: argparse.Namespace) -> int:
    from ..rawfile import RawFileError, read_parts, write_csv

    files, stem, what = _export_source(args)
    try:
        raw = read_parts(files, skip_damaged=args.skip_damaged)
    except RawFileError as exc:
        raise CliError(str(exc)) from None
    for w in raw.warnings:
        print(f"daqctl: warning: {w}", file=sys.stderr)
    out = Path(args.out) if args.out else Path.cwd() / f"{stem}.csv"
    try:
        write_csv(out, raw.t_s, raw.counts, comment=f"{what}, {len(raw)} samples")
    except OSError as exc:
        raise CliError(f"{out}: cannot write: {exc.strerror or type(exc).__name__}") from None
    print(f"wrote {len(raw)} samples to {out}")
    return 0


#: ``sessions recover`` exit code when data was lost (as the mcap CLI's recover).
EXIT_DATA_LOST = 3


def cmd_recover(args: argparse.Namespace) -> int:
    from ..session import SessionError, StateLock, list_sessions, recover_file

    src = Path(args.file).resolve()
    try:
        if args.out is None and StateLock.held(src.parent):
            for s in list_sessions(src.parent):
                if s.status == "recording" and src.name in s.files:
                    raise CliError(f"{args.file} belongs to session {s.id}, which daqd is "
                                   "recording now; stop it first, or recover a copy with --out")
        r = recover_file(args.file, args.out)
    except SessionError as exc:
        raise CliError(str(exc)) from None
    except OSError as exc:
        raise CliError(f"{exc.filename or args.file}: {exc.strerror or exc}") from None
    if args.json:
        print(json.dumps({"path": str(r.path), "backup": str(r.backup) if r.backup else None,
                          "messages": r.messages, "raw_samples": r.raw_samples,
                          "already_complete": r.already_complete, "stopped": r.stopped,
                          "data_lost": r.data_lost,
                          "damage": [str(x) for x in r.damage]}))
    elif r.already_complete:
        print(f"{args.file} is complete and intact; nothing to recover")
    else:
        print(f"recovered {r.raw_samples} samples ({r.messages} messages) into {r.path}"
              + (f"; damaged original kept as {r.backup}" if r.backup else ""))
        if r.stopped:
            print(f"  ({'data lost' if r.data_lost else 'no message lost'}: {r.stopped})",
                  file=sys.stderr)
    return EXIT_DATA_LOST if r.data_lost else 0
