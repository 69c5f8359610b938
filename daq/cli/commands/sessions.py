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

from .. import colour
from ...errors import CliError
from ...schemas import iso_time
from . import config_of, human_bytes, human_duration, require_dir, session_label

if TYPE_CHECKING:
    from ...session import SessionInfo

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
    ex.add_argument("--csv", action="store_true",
                    help="CSV t_s,c1,c2,c3,c4, the header its first line (the default and "
                         "only format; csv.DictReader and the offline tools read it)")
    ex.add_argument("--metadata", action="store_true",
                    help="also write a '# session ...' comment line (id, name, driver, "
                         "samples) before the header; the spec's readers skip '#' lines")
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
    from ...session import SessionError, find_session
    d = _sessions_dir(args)
    try:
        return d, find_session(d, args.session)
    except SessionError as exc:
        raise CliError(str(exc)) from None


def _calibration(version: int | None) -> str:
    return "blueprint" if version is None else f"v{version}"


def _rate(n: int, span_s: float) -> float | None:
    """Messages per second over the time they span: n - 1 intervals (a 20 Hz board's
    samples give 20.00, whatever the recording's length)."""
    return (n - 1) / span_s if n > 1 and span_s > 0 else None


def _size(d: Path, s: "SessionInfo") -> int | None:
    """Bytes of the session's files (None when one is missing)."""
    try:
        return sum((d / f).stat().st_size for f in s.files)
    except OSError:
        return None


def cmd_list(args: argparse.Namespace) -> int:
    from ...session import SessionError, list_sessions
    d = _sessions_dir(args)
    try:
        sessions = list_sessions(d)
    except SessionError as exc:
        raise CliError(str(exc)) from None
    if args.json:
        print(json.dumps([{**s.as_json(d), "size_bytes": _size(d, s)} for s in sessions],
                         indent=1))
        return 0
    if not sessions:
        print(f"no sessions in {d}")
        return 0
    name_w = min(24, max(4, *(len(s.name) for s in sessions)))
    print(f"{'id':<16}  {'name':<{name_w}}  {'start (UTC)':<19}  {'duration':>10}  "
          f"{'samples':>8}  {'rate':>8}  {'size':>8}  parts  {'status':<10} calib.")
    for s in sessions:
        start = "-" if s.start_ns is None else iso_time(s.start_ns)[:19].replace("T", " ")
        r = _rate(s.samples, s.duration_s)
        rate = "-" if r is None else f"{r:.2f} Hz"
        status = s.status if s.status in ("complete",) else colour.fault(s.status)
        print(f"{s.id:<16}  {_cut(s.name, name_w):<{name_w}}  {start:<19}  "
              f"{human_duration(s.duration_s):>10}  {s.samples:>8}  {rate:>8}  "
              f"{human_bytes(_size(d, s)):>8}  {len(s.files):>5}  "
              f"{status:<10} {_calibration(s.calibration_version)}")
    return 0


def _cut(text: str, width: int) -> str:
    """``text`` in ``width`` columns, a cut one ending in an ellipsis."""
    return text if len(text) <= width else text[:width - 1] + "\u2026"


def _part(f: str) -> dict[str, Any]:
    """What one file of a session holds, every chunk checked (the JSON ``parts`` entry)."""
    from ...mcapfile import McapFileError, read_mcap_file
    from ...schemas import RAW_TOPIC
    part: dict[str, Any] = {"file": f}
    try:
        c = read_mcap_file(f, channels_of={RAW_TOPIC})
    except McapFileError as exc:
        part["error"] = str(exc)
        return part
    raw_times = [m.log_time for m in c.messages]
    part["samples"] = len(raw_times)
    part["raw_start_ns"] = min(raw_times) if raw_times else None
    part["raw_end_ns"] = max(raw_times) if raw_times else None
    part["channels"] = c.topic_counts()
    part["schemas"] = {ch.topic: c.schemas[ch.schema_id].name
                       for ch in c.channels.values() if ch.schema_id in c.schemas}
    part["chunks"] = c.chunks
    part["size_bytes"] = c.size
    part["compression"] = sorted(x or "none" for x in c.compression)
    part["chunk_bytes"] = c.chunk_bytes
    part["chunk_raw_bytes"] = c.chunk_raw_bytes
    part["start_ns"], part["end_ns"] = c.start_ns, c.end_ns
    part["metadata"] = {m.name: dict(m.metadata) for m in c.metadata}
    part["attachments"] = [a.name for a in c.attachments]
    part["calibrations"] = [{"name": a.name, "log_time_ns": a.log_time}
                            for a in c.attachments if a.name.startswith("calibration-")]
    part["finished"] = c.finished
    problems = [str(x) for x in c.damage] + c.warnings
    if c.cut:
        problems.append(f"not finished: {c.cut}; 'daqctl sessions recover {f}' makes "
                        "it complete")
    if problems:
        part["problems"] = problems
    return part


def _totals(parts: list[dict[str, Any]]) -> dict[str, Any]:
    """The session as ``mcap info`` sums a file: sizes, compression, per-topic counts and
    rates over the time the messages span; the raw samples' rate over the time they
    span (as the session's own rate: one number for one thing on one screen)."""
    from ...schemas import RAW_TOPIC
    ok = [p for p in parts if "error" not in p]
    starts = [p["start_ns"] for p in ok if p["start_ns"] is not None]
    ends = [p["end_ns"] for p in ok if p["end_ns"] is not None]
    span_s = (max(ends) - min(starts)) / 1e9 if starts and ends else 0.0
    raw_starts = [p["raw_start_ns"] for p in ok if p["raw_start_ns"] is not None]
    raw_ends = [p["raw_end_ns"] for p in ok if p["raw_end_ns"] is not None]
    raw_span_s = (max(raw_ends) - min(raw_starts)) / 1e9 if raw_starts and raw_ends else 0.0
    topics: dict[str, dict[str, Any]] = {}
    for p in ok:
        for topic, n in p["channels"].items():
            t = topics.setdefault(topic, {"messages": 0, "schema": p["schemas"].get(topic)})
            t["messages"] += n
    for topic, t in topics.items():
        r = _rate(t["messages"], raw_span_s if topic == RAW_TOPIC else span_s)
        t["rate_hz"] = None if r is None else round(r, 3)
    raw = sum(p["chunk_raw_bytes"] for p in ok)
    packed = sum(p["chunk_bytes"] for p in ok)
    return {"size_bytes": sum(p.get("size_bytes", 0) for p in ok),
            "chunk_bytes": packed, "chunk_raw_bytes": raw,
            "compression_ratio": round(raw / packed, 2) if packed else None,
            "compression": sorted({c for p in ok for c in p["compression"]}),
            "messages": sum(t["messages"] for t in topics.values()),
            "message_span_s": round(span_s, 6), "topics": topics,
            "calibrations": [c for p in ok for c in p["calibrations"]]}


def _from_files(s: "SessionInfo", parts: list[dict[str, Any]]) -> "SessionInfo":
    """``s`` with its samples and times from its files' ``/lvdt/raw`` messages."""
    import dataclasses
    ok = [p for p in parts if "error" not in p]
    starts = [int(p["raw_start_ns"]) for p in ok if p["raw_start_ns"] is not None]
    ends = [int(p["raw_end_ns"]) for p in ok if p["raw_end_ns"] is not None]
    return dataclasses.replace(s, files=list(s.files), samples=sum(int(p["samples"]) for p in ok),
                               start_ns=min(starts) if starts else None,
                               end_ns=max(ends) if ends else None)


def cmd_info(args: argparse.Namespace) -> int:
    d, s = _find(args)
    parts = [_part(str(d / f)) for f in s.files]
    from_files = s.status == "recording" and any("error" not in p for p in parts)
    if from_files:                       # the index lags (kill -9): count the files' samples
        s = _from_files(s, parts)
    out: dict[str, Any] = s.as_json(d)
    out["from_files"] = from_files
    out["parts"] = parts
    out["totals"] = _totals(parts)
    if args.json:
        print(json.dumps(out, indent=1))
        return 0
    print("\n".join(_info_lines(s, out)))
    return 0


def _duration(seconds: float) -> str:
    """``19.950 s``; ``5m 00.1s (300.050 s)`` when minutes make it easier to read."""
    exact = f"{seconds:.3f} s"
    return exact if seconds < 60 else f"{human_duration(seconds)} ({exact})"


def _info_lines(s: "SessionInfo", out: dict[str, Any]) -> list[str]:
    tot = out["totals"]
    status = s.status if s.status == "complete" else colour.fault(s.status)
    ratio = (f"; chunks {human_bytes(tot['chunk_raw_bytes'])} in "
             f"{human_bytes(tot['chunk_bytes'])} ({'/'.join(tot['compression'])}, ratio "
             f"{tot['compression_ratio']:.1f}x)" if tot["compression_ratio"] else "")
    r = _rate(s.samples, s.duration_s)
    rate = "" if r is None else f" at {r:.2f} Hz"
    changes: list[str] = []                  # each part attaches the one in force: once
    for c in tot["calibrations"]:
        label = c["name"].removeprefix("calibration-").removesuffix(".json")
        if not changes or not changes[-1].startswith(label + " "):
            changes.append(f"{label} from {iso_time(c['log_time_ns'])[11:23]}")
    cals = ", ".join(changes)
    lines = [
        f"session      {session_label(s.id, s.name)}",
        f"status       {status}",
        f"files        {len(s.files)} part(s), {human_bytes(tot['size_bytes'])}{ratio}",
        f"start        {out['start_time'] or '-'}",
        f"end          {'-' if s.end_ns is None else iso_time(s.end_ns)}",
        f"duration     {_duration(s.duration_s)}",
        f"samples      {s.samples}{rate}; writer-queue overflows "
        + (colour.fault(str(s.overflows)) if s.overflows else "0"),
        f"driver       {s.driver}",
        f"robot        {s.robot_id}, operator {s.operator or '-'}",
        f"calibration  {_calibration(s.calibration_version)} at the start"
        + (f" (attached: {cals})" if cals else ""),
        f"messages     {tot['messages']} on {len(tot['topics'])} topics",
    ]
    width = max([24, *(len(t) for t in tot["topics"])])
    for topic, t in tot["topics"].items():
        rate_t = "-" if t["rate_hz"] is None else f"{t['rate_hz']:.2f} Hz"
        lines.append(f"  {topic:<{width}} {t['messages']:>8} msgs  {rate_t:>9}  "
                     f"{t['schema'] or '?'}")
    for i, p in enumerate(out["parts"], 1):
        lines.append(f"part {i}       {p['file']}")
        if "error" in p:
            lines.append("             " + colour.fault(p["error"]))
            continue
        span = ("" if p["start_ns"] is None else
                f", {iso_time(p['start_ns'])[11:23]} to {iso_time(p['end_ns'])[11:23]}")
        lines.append(f"             {human_bytes(p['size_bytes'])}, {p['chunks']} chunks, "
                     f"{'complete' if p['finished'] else colour.fault('not finished')}{span}; "
                     f"attachments: {', '.join(p['attachments']) or '-'}")
        for problem in p.get("problems", []):
            lines.append("             " + colour.fault(problem))
    return lines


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
    from ...rawfile import RawFileError, read_parts, write_csv

    files, stem, what = _export_source(args)
    try:
        raw = read_parts(files, skip_damaged=args.skip_damaged)
    except RawFileError as exc:
        raise CliError(str(exc)) from None
    for w in raw.warnings:
        print(f"daqctl: warning: {w}", file=sys.stderr)
    out = Path(args.out) if args.out else Path.cwd() / f"{stem}.csv"
    try:
        write_csv(out, raw.t_s, raw.counts,
                  comment=f"{what}, {len(raw)} samples" if args.metadata else None)
    except OSError as exc:
        raise CliError(f"{out}: cannot write: {exc.strerror or type(exc).__name__}") from None
    print(f"wrote {len(raw)} samples to {out}")
    return 0


#: ``sessions recover`` exit code when data was lost (as the mcap CLI's recover).
EXIT_DATA_LOST = 3


def cmd_recover(args: argparse.Namespace) -> int:
    from ...session import (SessionError, StateLock, list_sessions, recover_file,
                           reindex_recovered)

    src = Path(args.file).resolve()
    try:
        if args.out is None and StateLock.held(src.parent):
            for s in list_sessions(src.parent):
                if s.status == "recording" and src.name in s.files:
                    raise CliError(f"{args.file} belongs to session {s.id}, which daqd is "
                                   "recording now; stop it first, or recover a copy with --out")
        r = recover_file(args.file, args.out)
        session = (reindex_recovered(src.parent, src.name)
                   if args.out is None and not r.already_complete else None)
    except SessionError as exc:
        raise CliError(str(exc)) from None
    except OSError as exc:
        raise CliError(f"{exc.filename or args.file}: {exc.strerror or exc}") from None
    if args.json:
        print(json.dumps({"path": str(r.path), "backup": str(r.backup) if r.backup else None,
                          "messages": r.messages, "raw_samples": r.raw_samples,
                          "already_complete": r.already_complete, "stopped": r.stopped,
                          "data_lost": r.data_lost,
                          "damage": [str(x) for x in r.damage],
                          "session": session.id if session is not None else None}))
    elif r.already_complete:
        print(f"{args.file} is complete and intact; nothing to recover")
    else:
        print(f"recovered {r.raw_samples} samples ({r.messages} messages) into {r.path}"
              + (f"; damaged original kept as {r.backup}" if r.backup else ""))
        if session is not None:
            print(f"session {session.id} ({session.name}): index updated, {session.samples} "
                  "samples, status recovered")
        if r.stopped:
            print(f"  ({'data lost' if r.data_lost else 'no message lost'}: {r.stopped})",
                  file=sys.stderr)
    return EXIT_DATA_LOST if r.data_lost else 0
