"""daqctl ``calib proposals|accept|reject``: the versions the daemon proposed (issue 20).

With ``[calibration] auto`` on, daqd writes a correction it found in operating data
as a version with an ``auto`` key, not active (:mod:`calib.store`, "Proposals"). These
commands list the open ones with their evidence, accept one (it becomes active and a
running daemon is told to reload, as ``calib activate`` does) or reject one (it stays
in the store, marked rejected). :func:`auto_lines` is what ``calib show`` prints of a
version's auto provenance.
"""

from __future__ import annotations

import argparse
import json
import sys
import textwrap
from typing import TYPE_CHECKING, Any

from . import require_dir
from .calstore import add_state_dir, notify_daemon, open_store, store_call

if TYPE_CHECKING:
    from calib.store import CalibrationRecord

__all__ = ["add_parsers", "auto_lines", "evidence_line", "verdict_line"]


def add_parsers(csub: "argparse._SubParsersAction[argparse.ArgumentParser]",
                version_arg: Any) -> None:
    """``calib proposals``, ``calib accept N``, ``calib reject N`` (``version_arg``: the
    argparse type of a version, ``2`` or ``v2``)."""
    pr = csub.add_parser(
        "proposals", help="the open proposals the daemon made from operating data",
        description="Versions daqd wrote with [calibration] auto on, not active, still "
                    "open: an auto version neither accepted nor rejected, whose parent is "
                    "the active version and that no newer proposal on its parameter set "
                    "superseded. Each with its evidence: what moved, by how much +- 1-sigma, "
                    "z, the drift watch's verdict, the session it was fitted from and the "
                    "one-line message.")
    add_state_dir(pr)
    pr.add_argument("--json", action="store_true", help="print JSON")
    pr.set_defaults(func=cmd_proposals)

    ac = csub.add_parser(
        "accept", help="make an open proposal the active calibration",
        description="Record the acceptance (when, by whom) and make VERSION active; a "
                    "running daemon is told to reload, as with calib activate. Only an "
                    "open proposal (see calib proposals); calib activate makes any version "
                    "active.")
    ac.add_argument("version", type=version_arg, metavar="VERSION")
    add_state_dir(ac)
    ac.set_defaults(func=cmd_accept)

    rj = csub.add_parser(
        "reject", help="mark an open proposal rejected (the active version stays)",
        description="Record that VERSION, an open proposal, is rejected (when, by whom, "
                    "why); it stays in the store and can still be activated on purpose with "
                    "calib activate.")
    rj.add_argument("version", type=version_arg, metavar="VERSION")
    rj.add_argument("--reason", default="", metavar="TEXT",
                    help="why, kept with the decision (one line, at most 1000 characters)")
    add_state_dir(rj)
    rj.set_defaults(func=cmd_reject)


def _num(v: Any, fmt: str) -> str:
    return format(v, fmt) if isinstance(v, (int, float)) and not isinstance(v, bool) else "?"


def evidence_line(evidence: dict[str, Any]) -> str:
    """What moved: ``d02 97.0000 -> 97.5800 mm: +0.5800 +- 0.0200 mm, z +29.0, 412 poses``."""
    unit = evidence.get("unit") or ""
    return (f"{evidence.get('param', '?')} {_num(evidence.get('active'), '.4f')} -> "
            f"{_num(evidence.get('value'), '.4f')} {unit}: "
            f"{_num(evidence.get('change'), '+.4f')} +- {_num(evidence.get('std'), '.4f')} "
            f"{unit}, z {_num(evidence.get('z'), '+.1f')}, {evidence.get('poses', '?')} poses")


def verdict_line(verdict: dict[str, Any]) -> str:
    """The drift watch's verdict: ``suspect LVDT 2 (offset), z 8.10, estimate +0.550 mm,
    under v6``."""
    lvdt = verdict.get("suspect_lvdt")
    named = f" LVDT {lvdt} ({verdict.get('effect') or '?'})" if lvdt is not None else ""
    return (f"{verdict.get('status', '?')}{named}, z {_num(verdict.get('z'), '.2f')}, "
            f"estimate {_num(verdict.get('estimate_mm'), '+.3f')} mm, under "
            f"{verdict.get('calibration') or '?'}")


def _wrapped(lines: list[str]) -> list[str]:
    """Lines folded to the terminal (80 columns when not one), continued indented."""
    from ..jobscreen import terminal_width
    width = max(60, min(terminal_width(sys.stdout), 100) - 1)
    return [part for line in lines for part in textwrap.wrap(
        line, width, subsequent_indent="    ", break_long_words=False,
        break_on_hyphens=False)]


def auto_lines(rec: "CalibrationRecord", status: str,
               decision: dict[str, str] | None) -> list[str]:
    """The auto provenance of a version as ``calib show`` and ``calib proposals`` print it,
    folded to the terminal (none for a version not proposed by the daemon)."""
    a = rec.auto
    if a is None:
        return []
    out = [f"  auto: a proposal of daqd (mode {a.get('mode') or '?'}), status {status}"]
    if isinstance(a.get("evidence"), dict):
        out.append(f"  moved: {evidence_line(a['evidence'])}")
    if isinstance(a.get("verdict"), dict):
        out.append(f"  drift watch: {verdict_line(a['verdict'])}")
    args = (a.get("evidence") or {}).get("recalibrate_args")
    if rec.session_id and isinstance(args, list):
        out.append(f"  reproduce: daqctl recalibrate --from {rec.session_id} "
                   + " ".join(map(str, args)))
    if a.get("message"):
        out.append(f"  message: {a['message']}")
    if decision:
        out.append(f"  {decision.get('decision')} by {decision.get('by')} at "
                   f"{decision.get('at')}"
                   + (f": {decision['reason']}" if decision.get("reason") else ""))
    return _wrapped(out)


def _proposal_json(rec: "CalibrationRecord") -> dict[str, Any]:
    a = rec.auto or {}
    return {"version": rec.version, "status": "proposed", "created": rec.created,
            "parent": rec.previous, "identified": list(rec.identified),
            "parameters": {n: rec.parameters[n] for n in rec.identified},
            "std": {n: rec.std[n] for n in rec.identified if n in rec.std},
            "session_id": rec.session_id,
            "samples_used": (rec.samples_used or {}).get("count"),
            "data_files": list(rec.data_files), "mode": a.get("mode"),
            "message": a.get("message"), "evidence": a.get("evidence"),
            "verdict": a.get("verdict")}


def cmd_proposals(args: argparse.Namespace) -> int:
    """The open proposals, oldest first, with their evidence."""
    store = open_store(args)
    require_dir(store.state_dir, "state directory", args)
    open_ones = store_call(store.proposals)
    active = store_call(store.active_version)
    if args.json:
        print(json.dumps({"active": active,
                          "proposals": [_proposal_json(r) for r in open_ones]}, indent=2))
        return 0
    if not open_ones:
        print(f"no open proposals in {store.dir}")
        return 0
    blocks = []
    for rec in open_ones:
        head = [f"v{rec.version}, created {rec.created}, parent v{rec.previous} (active)",
                f"  from {'session ' + rec.session_id if rec.session_id else '?'}, "
                f"{(rec.samples_used or {}).get('count', '?')} rows fitted"]
        blocks.append("\n".join([*head, *auto_lines(rec, "open", None)[1:],
                                 f"  reject: daqctl calib reject {rec.version} "
                                 "--reason TEXT"]))
    print("\n\n".join(blocks))
    return 0


def cmd_accept(args: argparse.Namespace) -> int:
    """An open proposal becomes active; a running daemon reloads."""
    store = open_store(args)
    was = store_call(store.active_version)
    rec = store_call(store.accept, args.version)
    reloaded = notify_daemon(args, store.state_dir, rec.version)
    print(f"active calibration: v{rec.version} (was {'v' + str(was) if was else 'none'}); "
          f"proposal accepted, recorded in {store.dir / 'proposals'}"
          + (f"; {reloaded}" if reloaded else ""))
    return 0


def cmd_reject(args: argparse.Namespace) -> int:
    """An open proposal is marked rejected; nothing else changes."""
    store = open_store(args)
    rec = store_call(store.reject, args.version, args.reason)
    active = store_call(store.active_version)
    reason = " ".join(args.reason.split())
    print(f"v{rec.version} rejected" + (f" ({reason})" if reason else "")
          + f", recorded in {store.dir / 'proposals'}; the active calibration stays "
          + (f"v{active}" if active else "none"))
    return 0
