"""daqctl ``calib show|list|diff|activate|rollback|migrate|import|report|identifiability``
(and ``proposals|accept|reject``, :mod:`.proposals`).

These read ``state_dir/calibrations`` (:mod:`calib.store`) without the daemon; a
change of the active version (``activate``, ``rollback``) is sent to a running
daemon as ``reload``, and what it answered is printed. A version is given as ``2``
or ``v2``. ``diff`` compares two versions parameter by parameter against their
combined 1-sigma; ``report`` draws a version's plots (:mod:`daq.cli.plots`, the
``[report]`` extra). ``migrate`` checks versions written before content hashes and
records their hashes (:meth:`calib.store.CalibrationStore.migrate_legacy`). ``import``
brings a version of another store in on purpose (a copy by hand is refused).
``identifiability`` asks how well a session would determine a parameter set, from the
starting point ``recalibrate`` would use.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import textwrap
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ...errors import CliError
from . import base_model, require_dir, warn
from .calstore import add_state_dir, notify_daemon, open_store, store_call
from .fitinput import FitStart, add_source_args, param_names, poses_arg, read_checked
from .proposals import add_parsers as add_proposal_parsers
from .proposals import auto_lines

if TYPE_CHECKING:
    from calib.store import CalibrationRecord, CalibrationStore

__all__ = ["register", "version_arg", "diff", "MOVED_SIGMA"]

#: A parameter moved between two versions when the change exceeds this many combined
#: standard deviations (``sqrt(sigma_a**2 + sigma_b**2)``; fixed parameters count 0).
MOVED_SIGMA = 3.0


def version_arg(text: str) -> int:
    """An argparse type: a calibration version, ``2`` or ``v2`` (as ``calib list`` shows it)."""
    from calib.store import parse_version
    try:
        return parse_version(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def register(sub: "argparse._SubParsersAction[argparse.ArgumentParser]") -> None:
    """Add ``calib`` to ``daqctl``."""
    c = sub.add_parser("calib", help="show, list, compare, activate or roll back calibrations",
                       description="Inspect the calibration store, switch its active version, "
                                   "and check the identifiability of a parameter set.")
    csub = c.add_subparsers(dest="calib_command", metavar="SUBCOMMAND", required=True)
    show = csub.add_parser("show", help="print a version (default: the active one)")
    show.add_argument("version", nargs="?", type=version_arg, metavar="VERSION")
    add_state_dir(show)
    show.add_argument("--json", action="store_true", help="print JSON (spec section 4)")
    show.set_defaults(func=cmd_show)

    ls = csub.add_parser("list", help="list every version, marking the active one",
                         description="Every version with its status (active, proposed, "
                                     "rejected, superseded, inactive, refused), when (UTC), "
                                     "how, its parent, from what and the offsets that moved, "
                                     "in the terminal's width (80 columns without one; "
                                     "--json has every field whole).")
    add_state_dir(ls)
    ls.add_argument("--json", action="store_true", help="print JSON")
    ls.set_defaults(func=cmd_list)

    df = csub.add_parser(
        "diff", help="compare two versions parameter by parameter",
        description="The parameters of A and B that changed or were fitted, the change "
                    f"and its combined 1-sigma; changes above {MOVED_SIGMA:g} combined sigma "
                    "are marked; where each gain came from; and both versions' provenance.")
    df.add_argument("a", type=version_arg, metavar="A")
    df.add_argument("b", type=version_arg, metavar="B")
    df.add_argument("--all", action="store_true",
                    help="also the fixed parameters that did not change")
    add_state_dir(df)
    df.add_argument("--json", action="store_true", help="print JSON")
    df.set_defaults(func=cmd_diff)

    act = csub.add_parser("activate", help="make VERSION the active calibration",
                          description="Point 'active' at VERSION (any version; an open "
                                      "proposal is accepted by it, as with calib accept); a "
                                      "running daemon is told to reload.")
    act.add_argument("version", type=version_arg, metavar="VERSION")
    add_state_dir(act)
    act.set_defaults(func=cmd_activate)

    add_proposal_parsers(csub, version_arg)

    rb = csub.add_parser("rollback", help="make the active version's parent active again",
                         description="Point 'active' at the parent of the active version "
                                     "(the one active when it was fitted); no file is "
                                     "deleted, and a running daemon is told to reload.")
    add_state_dir(rb)
    rb.set_defaults(func=cmd_rollback)

    mg = csub.add_parser(
        "migrate", help="check versions written before content hashes and record their hashes",
        description="A version written before content hashes (no sha256 key) is refused "
                    "until migrated: each one is checked (valid JSON, a valid record whose "
                    "number matches its name, every model parameter a finite number, "
                    "applicable to the model) and the SHA-256 of its bytes is recorded in "
                    "calibrations/legacy.sha256. The version files are not changed; an edit "
                    "after the migration is refused like any other. Every file looked at is "
                    "named; exit status 1 when one was refused.")
    mg.add_argument("--model", metavar="TOML",
                    help="model file (default: [robot] model of --config, else the blueprint)")
    mg.add_argument("--dry-run", action="store_true",
                    help="check and say what would be recorded; write nothing")
    add_state_dir(mg)
    mg.add_argument("--json", action="store_true", help="print JSON")
    mg.set_defaults(func=cmd_migrate)

    im = csub.add_parser(
        "import", help="bring in a version written by another store, on purpose",
        description="A version file written by another calibration store (another robot's) "
                    "is refused when copied into calibrations/ by hand. This brings FILE in "
                    "on purpose: it must be intact (its sha256 holds) and a valid record; it "
                    "becomes the next version of this store, its parent the active version, "
                    "with 'imported' naming its origin (store, version, sha256). It is not "
                    "made active: daqctl calib activate VERSION does that.")
    im.add_argument("file", metavar="FILE", help="the version file (vNNNN.json) to import")
    add_state_dir(im)
    im.add_argument("--json", action="store_true", help="print the new version as JSON")
    im.set_defaults(func=cmd_import)

    rp = csub.add_parser(
        "report", help="plots and a summary of a version (needs the [report] extra)",
        description="PNG plots and a Markdown summary: residuals per LVDT before (the "
                    "parent) and after, residuals over time, the poses over the tilt/swivel "
                    "workspace, parameter changes against the parent with error bars, the "
                    "correlation matrix and a held-out check (80 % fitted, 20 % tested).")
    rp.add_argument("version", type=version_arg, metavar="VERSION")
    rp.add_argument("--out", required=True, metavar="DIR", help="directory to write into")
    rp.add_argument("--model", metavar="TOML",
                    help="model file (default: [robot] model of --config, else the blueprint)")
    add_state_dir(rp)
    rp.set_defaults(func=cmd_report)

    ident = csub.add_parser(
        "identifiability", help="how well a session determines a parameter set",
        description="Observability indices (paper eqs. 12-14), predicted 1-sigma, weakest "
                    "directions and nearly dependent parameters, at the starting point a "
                    "recalibration would use.")
    add_source_args(ident, params_default="offsets")
    ident.add_argument("--poses", type=poses_arg, default="all", metavar="all|M",
                       help="every sample (default) or M poses selected as recalibrate would")
    ident.add_argument("--json", action="store_true", help="print JSON")
    ident.set_defaults(func=cmd_identifiability)


# -- calib show ----------------------------------------------------------------------

def _existing_store(args: argparse.Namespace) -> "CalibrationStore":
    """The store of a state directory that exists: a missing one is a wrong --config or
    --state-dir, named as such, not a store without versions."""
    store = open_store(args)
    require_dir(store.state_dir, "state directory", args)
    return store


def cmd_show(args: argparse.Namespace) -> int:
    store = _existing_store(args)
    if args.version is None:
        rec = store_call(store.active)
        if rec is None:
            raise CliError(f"{store.dir}: no active calibration (run daqctl recalibrate)")
    else:
        rec = store_call(store.get, args.version)
    if args.json:
        print(json.dumps(rec.to_dict(), indent=2))
        return 0
    active = store_call(store.active_version)
    fit = rec.fit or {}
    status = "active" if active == rec.version else None
    if rec.auto is not None:                  # a proposal's standing and decision
        status = store_call(store.status, rec.version)
    out = [f"calibration v{rec.version}" + (f" ({status})" if status else "")
           + f", created {rec.created}" + (f", parent v{rec.previous}" if rec.previous
                                           else ", first calibration"),
           f"  by: {rec.user or '?'} on {rec.host or '?'}, {rec.software_version or '?'}",
           *_imported_line(rec),
           *auto_lines(rec, status or "inactive",
                       store_call(store.decisions).get(rec.version) if rec.auto else None),
           f"  model: {rec.model_source}" + (f" (sha256 {rec.model_sha256[:12]})"
                                             if rec.model_sha256 else ""),
           f"  data: {_source(rec)}"]
    for f in rec.data_files:
        out.append(f"    {f.get('file')} (sha256 {str(f.get('sha256'))[:12]}, "
                   f"{f.get('bytes')} bytes): {_file_check(f)}")
    if rec.samples_used:
        out.append(f"  samples used: {_samples_line(rec)}")
    if fit:
        out.append(f"  fit: {fit.get('method')}, loss {fit.get('loss', 'linear')}, "
                   f"{fit.get('poses_used')} poses, residual RMS "
                   f"{_num(fit.get('residual_rms_mm'))} mm, sigma_min "
                   f"{_num(fit.get('sigma_min'))}, condition {_num(fit.get('condition'))}")
    if rec.replaced_lvdt:
        out.append(f"  replaced LVDT: {rec.replaced_lvdt}")
    if rec.forced_gates:
        out.append(f"  gates overridden with --force: {', '.join(rec.forced_gates)}")
    for n, v in rec.parameters.items():
        s = rec.std.get(n)
        mark = f" +- {s:.4f}" if s is not None else ""
        src = f"  ({rec.gain_label(n)})" if n in rec.gains else ""
        out.append(f"  {n:<5} {v:10.4f}{mark}{src}")
    out += [f"  note: {n}" for n in rec.notes]
    out.append(f"  sha256: {rec.sha256}")
    print("\n".join(out))
    return 0


def _imported_line(rec: "CalibrationRecord") -> list[str]:
    """Where an imported version came from (none for one fitted here)."""
    o = rec.imported
    if not o:
        return []
    return [f"  imported: v{o.get('version')} of store {o.get('store_id') or '(no store id)'}"
            f" (sha256 {str(o.get('sha256'))[:12]}, created {o.get('created')} by "
            f"{o.get('user') or '?'} on {o.get('host') or '?'}), from {o.get('file')}"
            + (", a proposal of that store's daemon" if o.get("auto") else "")]


def _file_check(entry: dict[str, Any]) -> str:
    """Whether a data file still holds what the version was fitted on (its SHA-256)."""
    from calib.files import sha256_file
    path = Path(str(entry.get("file")))
    try:
        size = path.stat().st_size
        now = sha256_file(path) if size == entry.get("bytes") else None
    except OSError as exc:
        return f"cannot be checked now: {exc.strerror or exc}"
    if now is not None and now == entry.get("sha256"):
        return "unchanged (sha256 checked)"
    return (f"CHANGED since the fit: now {size} bytes"
            + (f", sha256 {now[:12]}" if now is not None else ""))


def _samples_line(rec: "CalibrationRecord") -> str:
    """How many samples the fit used and where: rows of the data, log times."""
    used = rec.samples_used or {}
    runs = used.get("rows") or []
    out = f"{used.get('count')}"
    if runs:
        out += (f", rows {runs[0][0]}..{runs[-1][1]} in {len(runs)} run(s) "
                "(0-based, as recalibrate --from numbers them)")
    span = ((rec.fit or {}).get("capture") or {}).get("log_time_ns")
    if span:
        out += f", log times {_iso_ns(span[0])} .. {_iso_ns(span[1])}"
    elif used.get("t0_ns") is not None:
        out += f", row 0 at log time {_iso_ns(used['t0_ns'])}"
    return out


def _iso_ns(t_ns: int) -> str:
    from datetime import datetime, timezone
    t = datetime.fromtimestamp(t_ns // 1_000_000_000, timezone.utc)
    return t.strftime("%Y-%m-%dT%H:%M:%S") + f".{t_ns % 1_000_000_000 // 1_000_000:03d}Z"


def _num(v: Any) -> str:
    return f"{v:.4g}" if isinstance(v, (int, float)) else "?"


def _source(rec: "CalibrationRecord") -> str:
    """Where a version's data came from, short: the session id, else the file name(s)."""
    if rec.session_id:
        return f"session {rec.session_id}"
    if rec.data_files:                     # os.path: 10,000 versions in calib list
        return ",".join(os.path.basename(str(f.get("file"))) for f in rec.data_files)
    return Path(rec.data_source).name if rec.data_source else "-"


# -- calib list ----------------------------------------------------------------------

def _changed_offsets(rec: "CalibrationRecord", parent: "CalibrationRecord | None"
                     ) -> dict[str, float]:
    """Offsets that moved against the parent by more than :data:`MOVED_SIGMA`."""
    from calib.model import OFFSETS
    if parent is None:
        return {}
    return {r["name"]: r["change"] for r in diff(parent, rec)
            if r["name"] in OFFSETS and r["moved"]}


def cmd_list(args: argparse.Namespace) -> int:
    """Every version with a header row; a refused one is listed with its error (exit 1)."""
    from calib.store import StoreError
    store = _existing_store(args)
    summaries = store_call(store.summaries)        # verified, cached for 10,000 versions
    active = store_call(store.active_version)
    statuses = store_call(store.statuses, summaries)
    records: dict[int, CalibrationRecord] = {}
    rows: list[dict[str, Any]] = []
    for v, rec in summaries.items():
        if isinstance(rec, StoreError):
            rows.append({"version": v, "active": v == active, "status": statuses[v],
                         "error": str(rec)})
            continue
        records[v] = rec
        fit = rec.fit or {}
        parent = records.get(rec.previous) if rec.previous else None
        rows.append({"version": v, "active": v == active, "status": statuses[v],
                     "created": rec.created,
                     "method": fit.get("method"), "loss": fit.get("loss"),
                     "source": _source(rec), "parent": rec.previous,
                     "changed_offsets": (None if rec.previous and parent is None
                                         else _changed_offsets(rec, parent)),
                     "identified": list(rec.identified),
                     "residual_rms_mm": fit.get("residual_rms_mm"),
                     "data_source": rec.data_source, "session_id": rec.session_id})
    code = 1 if any("error" in r for r in rows) else 0
    if args.json:
        print(json.dumps({"active": active, "versions": rows}, indent=2))
        return code
    if not rows:
        print(f"no calibrations in {store.dir}")
        return code
    from ..jobscreen import terminal_width
    width = terminal_width(sys.stdout) if sys.stdout.isatty() else LIST_WIDTH  # once
    print("\n".join(_list_lines(rows, width, f"{store.dir}/")))
    return code


#: The width ``calib list`` fits its table to when stdout is not a terminal.
LIST_WIDTH = 80
_HEAD = ["", "VERSION", "STATUS", "CREATED (UTC)", "METHOD", "PARENT"]
_SEP = "  "
_CUT = "..."


def _list_lines(rows: list[dict[str, Any]], width: int, store_dir: str) -> list[str]:
    """The ``calib list`` table in ``width`` columns: one line per version when it fits,
    else a second line under STATUS with the SOURCE and the OFFSETS CHANGED (folded
    under their own column when they are wider than what is left; a long file name cut
    with an ellipsis to leave them room, a session id only when not even one offset
    would fit beside it). A refused version's message (the store directory left out of
    its paths) is folded under itself."""
    good = [r for r in rows if "error" not in r]
    cells = [_HEAD] + [_list_cells(r) for r in good]
    w = [max(map(len, column)) for column in zip(*cells)]
    w[:2] = [1, max([w[1]] + [len(f"v{r['version']}") for r in rows])]   # refused too
    sources = ["SOURCE"] + [_list_source(r) for r in good]
    changes = [["OFFSETS CHANGED"]] + [_list_changes(r) for r in good]
    src_w = max(map(len, sources))
    chg_w = max(len(" ".join(c)) for c in changes)
    status_at = w[0] + 1 + w[1] + len(_SEP)
    first_w = status_at + sum(w[2:]) + len(_SEP) * (len(w) - 3)
    one_line = first_w + len(_SEP) + src_w + len(_SEP) + chg_w <= width
    indent = first_w + len(_SEP) if one_line else status_at
    # a file name gives way to the offsets, a session id only to the widest one of them
    keep_w = max([len("SOURCE")] + [len(str(r["session_id"])) for r in good
                                    if r["session_id"]])
    pair_w = max(len(p) for c in changes for p in c)
    src_w = min(src_w, max(width - indent - len(_SEP) - chg_w, keep_w),
                max(width - indent - len(_SEP) - pair_w, 12))
    room = width - indent - src_w - len(_SEP)
    first = f"{{:<{w[0]}}} {{:<{w[1]}}}" + _SEP + _SEP.join(f"{{:<{n}}}" for n in w[2:])
    second = ("" if one_line else "\n" + " " * indent) + f"{{:<{src_w}}}" + _SEP + "{}"
    fmt = first + (_SEP if one_line else "") + second
    under = "\n" + " " * (indent + src_w + len(_SEP))
    out = []
    good_rows = iter(zip(cells, sources, changes))
    for r in [None, *rows]:
        if r is None or "error" not in r:
            c, source, change = next(good_rows)
            if len(source) > src_w:
                source = source[:src_w - len(_CUT)] + _CUT
            text = " ".join(change)
            out.append(fmt.format(*c, source, text if len(text) <= room
                                  else under.join(_fold(change, room))))
            continue
        head = f"{'*' if r['active'] else '':<{w[0]}} {'v' + str(r['version']):<{w[1]}}"
        out += textwrap.wrap("refused: " + str(r["error"]).replace(store_dir, ""),
                             width=max(width, status_at + 20),
                             initial_indent=f"{head:<{status_at}}",
                             subsequent_indent=" " * (status_at + len("refused: ")),
                             break_on_hyphens=False)
    return [line.rstrip() for line in "\n".join(out).split("\n")]


def _list_cells(r: dict[str, Any]) -> list[str]:
    """A version's cells on the first line of ``calib list``: CREATED to the minute."""
    created = str(r["created"])
    if len(created) >= 16 and created[10] == "T" and created.endswith("Z"):
        created = f"{created[:10]} {created[11:16]}"
    return ["*" if r["active"] else "", f"v{r['version']}", r["status"], created,
            r["method"] or "-", f"v{r['parent']}" if r["parent"] else "-"]


def _list_source(r: dict[str, Any]) -> str:
    """The session id (the header says SOURCE; a file name has its extension)."""
    return str(r["session_id"] or r["source"])


def _list_changes(r: dict[str, Any]) -> list[str]:
    """The offsets that moved, one ``d02 +0.562`` each (``?``: the parent was refused)."""
    changed = r["changed_offsets"]
    if changed is None:
        return ["?"]
    if r["parent"] is None:
        return ["(first)"]
    return [f"{n} {d:+.3f}" for n, d in changed.items()] or ["none"]


def _fold(words: list[str], room: int) -> list[str]:
    """``words`` joined by spaces into lines of at most ``room`` columns (one at least)."""
    lines = [words[0]]
    for word in words[1:]:
        if len(lines[-1]) + 1 + len(word) <= room:
            lines[-1] += " " + word
        else:
            lines.append(word)
    return lines


# -- calib diff ----------------------------------------------------------------------

def diff(a: "CalibrationRecord", b: "CalibrationRecord") -> list[dict[str, Any]]:
    """Every parameter of ``a`` and ``b``: both values, the change ``b - a``, its combined
    1-sigma (``sqrt(sa**2 + sb**2)``, a fixed parameter's sigma taken as 0, the two fits
    taken as independent), ``z`` = change / combined sigma, and ``moved``: the change
    exceeds :data:`MOVED_SIGMA` combined sigma (or a fixed-in-both parameter changed);
    for a gain, ``source_a``/``source_b`` (:meth:`CalibrationRecord.gain_label`);
    ``unchanged``: fixed in both at the same value and, for a gain, the model's in both
    (``calib diff`` without ``--all`` leaves these out; a bench gain is always shown)."""
    from calib.model import GAINS, PARAMETER_NAMES
    out = []
    for n in PARAMETER_NAMES:
        va, vb = a.parameters.get(n), b.parameters.get(n)
        if va is None or vb is None:
            continue
        sa, sb = a.std.get(n), b.std.get(n)
        combined = math.hypot(sa or 0.0, sb or 0.0)
        change = vb - va
        z = change / combined if combined > 0 else None
        moved = abs(z) > MOVED_SIGMA if z is not None else abs(change) > 1e-9
        row = {"name": n, "a": va, "b": vb, "change": change, "std_a": sa, "std_b": sb,
               "sigma_combined": combined if combined > 0 else None, "z": z, "moved": moved}
        if n in GAINS:
            row.update(source_a=a.gain_label(n), source_b=b.gain_label(n))
        row["unchanged"] = (sa is None and sb is None and change == 0
                            and row.get("source_a", "model") == "model"
                            and row.get("source_b", "model") == "model")
        out.append(row)
    return out


def _provenance(rec: "CalibrationRecord") -> dict[str, Any]:
    fit = rec.fit or {}
    return {"version": rec.version, "created": rec.created, "parent": rec.previous,
            "host": rec.host, "user": rec.user, "software_version": rec.software_version,
            "model_source": rec.model_source, "model_sha256": rec.model_sha256,
            "method": fit.get("method"), "loss": fit.get("loss"),
            "identified": list(rec.identified), "residual_rms_mm": fit.get("residual_rms_mm"),
            "samples_used": (rec.samples_used or {}).get("count"),
            "data_source": rec.data_source, "data_files": list(rec.data_files),
            "session_id": rec.session_id, "replaced_lvdt": rec.replaced_lvdt,
            "forced_gates": list(rec.forced_gates), "notes": list(rec.notes),
            "sha256": rec.sha256}


def cmd_diff(args: argparse.Namespace) -> int:
    store = open_store(args)
    a, b = store_call(store.get, args.a), store_call(store.get, args.b)
    rows = diff(a, b)
    moved = [r["name"] for r in rows if r["moved"]]
    if args.json:
        print(json.dumps({"a": _provenance(a), "b": _provenance(b), "moved_sigma": MOVED_SIGMA,
                          "parameters": rows, "moved": moved}, indent=2))
        return 0
    out = []
    for tag, rec in (("A", a), ("B", b)):
        p = _provenance(rec)
        out.append(f"{tag}: v{rec.version}, {rec.created}, {p['method'] or '-'} "
                   f"(loss {p['loss'] or '-'}), from {_source(rec)}, parent "
                   f"{'v' + str(rec.previous) if rec.previous else '-'}, by {rec.user or '?'} "
                   f"on {rec.host or '?'}, {rec.software_version or '?'}, residual RMS "
                   f"{_num(p['residual_rms_mm'])} mm"
                   + (f", replaced LVDT {rec.replaced_lvdt}" if rec.replaced_lvdt else "")
                   + (f", forced {','.join(rec.forced_gates)}" if rec.forced_gates else ""))
    out.append(f"{'':2}{'param':<6}{'A':>11}{'B':>11}{'change':>11}{'sigma':>9}{'z':>8}")
    hidden = 0
    for r in rows:
        if r["unchanged"] and not args.all:
            hidden += 1
            continue
        sig = f"{r['sigma_combined']:.4f}" if r["sigma_combined"] else "fixed"
        z = f"{r['z']:+.1f}" if r["z"] is not None else ""
        src = ""
        if "source_a" in r:
            src = (f"  ({r['source_a']})" if r["source_a"] == r["source_b"]
                   else f"  ({r['source_a']} -> {r['source_b']})")
        out.append(f"{'!' if r['moved'] else ' '} {r['name']:<6}{r['a']:11.4f}{r['b']:11.4f}"
                   f"{r['change']:+11.4f}{sig:>9}{z:>8}{src}".rstrip())
    if hidden:
        out.append(f"  ({hidden} fixed parameters unchanged, not shown: --all shows them)")
    out.append(f"moved (> {MOVED_SIGMA:g} combined sigma, marked !): "
               + (", ".join(moved) or "none"))
    print("\n".join(out))
    return 0


# -- calib activate / rollback -------------------------------------------------------

def cmd_activate(args: argparse.Namespace) -> int:
    """Point ``active`` at a version; also the repair for a damaged pointer."""
    from calib.store import StoreError
    store = open_store(args)
    try:
        before = store.active_version()
        was = f"v{before}" if before else "none"
    except StoreError:
        was = "unreadable"
    try:
        proposed = store.status(args.version) == "proposed"
    except StoreError:                        # activate names it, or repairs the pointer
        proposed = False
    rec = store_call(store.activate, args.version)
    reloaded = notify_daemon(args, store.state_dir, rec.version)
    print(f"active calibration: v{rec.version} (was {was})"
          + (f"; proposal accepted, recorded in {store.dir / 'proposals'}" if proposed
             else "") + (f"; {reloaded}" if reloaded else ""))
    return 0


def cmd_rollback(args: argparse.Namespace) -> int:
    """The active version's parent becomes active: a new pointer, nothing deleted."""
    store = open_store(args)
    was, now = store_call(store.rollback)
    reloaded = notify_daemon(args, store.state_dir, now.version)
    print(f"active calibration: v{now.version} (rolled back from v{was.version}, its "
          "parent; no version deleted)" + (f"; {reloaded}" if reloaded else ""))
    return 0


# -- calib migrate -------------------------------------------------------------------

def cmd_migrate(args: argparse.Namespace) -> int:
    """Check the legacy versions (no content hash) and record their hashes; exit 1 when
    one was refused (it stays refused)."""
    from calib.store import LEGACY_SUMS_NAME
    store = _existing_store(args)
    model = base_model(args)

    def within_model(rec: "CalibrationRecord") -> None:
        rec.to_model(model)                  # ModelError (a ValueError) names the value

    done = store_call(store.migrate_legacy, within_model, args.dry_run)
    refused = [m for m in done if m.error]
    if args.json:
        print(json.dumps({"dry_run": args.dry_run, "sums": str(store.dir / LEGACY_SUMS_NAME),
                          "versions": [{"version": m.version, "file": str(m.path),
                                        "sha256": m.sha256 or None, "error": m.error or None}
                                       for m in done]}, indent=2))
    elif not done:
        print(f"{store.dir}: every version has its content hash; nothing to migrate")
    for m in [] if args.json else done:
        if m.error:
            print(f"{m.path}: refused: {m.error}")
        else:
            print(f"{m.path}: checked; sha256 {m.sha256[:12]}... "
                  + ("would be recorded" if args.dry_run else
                     f"recorded in {store.dir / LEGACY_SUMS_NAME}"))
    if not args.dry_run and any(m.sha256 for m in done):
        active = store_call(store.active_version)
        if active is not None and any(m.version == active and m.sha256 for m in done):
            reloaded = notify_daemon(args, store.state_dir, active)
            if reloaded and not args.json:
                print(reloaded)
    if refused:
        raise CliError(f"{len(refused)} version(s) refused, not recorded: they stay refused "
                       "(daqctl calib activate another version, or recalibrate)")
    return 0


# -- calib import --------------------------------------------------------------------

def cmd_import(args: argparse.Namespace) -> int:
    """A version of another store becomes the next version of this one (not active)."""
    store = _existing_store(args)
    rec = store_call(store.import_version, args.file)
    if args.json:
        print(json.dumps(rec.to_dict(), indent=2))
        return 0
    o = rec.imported or {}
    print(f"imported {args.file} as v{rec.version} (v{o.get('version')} of store "
          f"{o.get('store_id') or '(no store id)'}; parent "
          f"{'v' + str(rec.previous) if rec.previous else '-'}); not active: "
          f"daqctl calib activate {rec.version} puts it in force")
    return 0


# -- calib report --------------------------------------------------------------------

def cmd_report(args: argparse.Namespace) -> int:
    from ..plots import ReportError, report_version
    store: CalibrationStore = open_store(args)
    rec = store_call(store.get, args.version)
    parent = store_call(store.get, rec.previous) if rec.previous else None
    try:
        written = report_version(rec, parent, base_model(args), Path(args.out))
    except ReportError as exc:
        raise CliError(str(exc)) from None
    print(f"report of v{rec.version} written to {written}")
    return 0


# -- identifiability -----------------------------------------------------------------

def cmd_identifiability(args: argparse.Namespace) -> int:
    start = FitStart(args)
    names = param_names(args.params)
    raw, report, warnings = read_checked(args, names, start.model)
    from calib import estimate
    try:
        ident = estimate.identifiability(raw.counts[report.usable], start.model, names,
                                         method=args.method, poses=args.poses)
    except ValueError as exc:
        raise CliError(f"{raw.source}: {exc}") from None
    warn(warnings)
    if args.json:
        doc = ident.to_dict()
        doc["method"] = args.method
        doc["data_source"] = raw.source
        print(json.dumps(doc, indent=2))
    else:
        print(f"{raw.source}: {report.samples} usable samples, {report.poses} distinct "
              f"poses, method {args.method}")
        print(ident.render())
    return 0
