"""daqctl ``calib show|list|activate|identifiability``: the calibration store, read offline.

These read ``state_dir/calibrations`` (:mod:`calib.store`) without the daemon; a
change of the active version is sent to a running daemon as ``reload``. A version
is given as ``2`` or ``v2``. ``identifiability`` asks how well a session would
determine a parameter set, from the starting point ``recalibrate`` would use.
"""

from __future__ import annotations

import argparse
import json
from typing import Any

from ..errors import CliError
from .calibration import (_add_source_args, _add_state_dir, _notify_daemon, _param_names,
                          _poses_arg, _read_checked, _Start, _store, _store_call, _warn)

__all__ = ["register", "version_arg"]


def version_arg(text: str) -> int:
    """An argparse type: a calibration version, ``2`` or ``v2`` (as ``calib list`` shows it)."""
    digits = text[1:] if text[:1] in ("v", "V") else text
    if not digits.isdigit() or int(digits) < 1:
        raise argparse.ArgumentTypeError(
            f"expected a version such as 2 or v2, got {text!r}")
    return int(digits)


def register(sub: "argparse._SubParsersAction[argparse.ArgumentParser]") -> None:
    """Add ``calib`` to ``daqctl``."""
    c = sub.add_parser("calib", help="show, list or activate calibration versions",
                       description="Inspect the calibration store and the identifiability "
                                   "of a parameter set.")
    csub = c.add_subparsers(dest="calib_command", metavar="SUBCOMMAND", required=True)
    show = csub.add_parser("show", help="print a version (default: the active one)")
    show.add_argument("version", nargs="?", type=version_arg, metavar="VERSION")
    _add_state_dir(show)
    show.add_argument("--json", action="store_true", help="print JSON (spec section 4)")
    show.set_defaults(func=cmd_show)

    ls = csub.add_parser("list", help="list every version, marking the active one")
    _add_state_dir(ls)
    ls.add_argument("--json", action="store_true", help="print JSON")
    ls.set_defaults(func=cmd_list)

    act = csub.add_parser("activate", help="make VERSION the active calibration (rollback)")
    act.add_argument("version", type=version_arg, metavar="VERSION")
    _add_state_dir(act)
    act.set_defaults(func=cmd_activate)

    ident = csub.add_parser(
        "identifiability", help="how well a session determines a parameter set",
        description="Observability indices (paper eqs. 12-14), predicted 1-sigma, weakest "
                    "directions and nearly dependent parameters, at the starting point a "
                    "recalibration would use.")
    _add_source_args(ident, params_default="offsets")
    ident.add_argument("--poses", type=_poses_arg, default="all", metavar="all|M",
                       help="every sample (default) or M poses selected as recalibrate would")
    ident.add_argument("--json", action="store_true", help="print JSON")
    ident.set_defaults(func=cmd_identifiability)


# -- calib show / list / activate ----------------------------------------------------

def cmd_show(args: argparse.Namespace) -> int:
    store = _store(args)
    if args.version is None:
        rec = _store_call(store.active)
        if rec is None:
            raise CliError(f"{store.dir}: no active calibration (run daqctl recalibrate)")
    else:
        rec = _store_call(store.get, args.version)
    if args.json:
        print(json.dumps(rec.to_dict(), indent=2))
        return 0
    active = _store_call(store.active_version)
    fit = rec.fit or {}
    out = [f"calibration v{rec.version}" + (" (active)" if active == rec.version else "")
           + f", created {rec.created}" + (f", previous v{rec.previous}" if rec.previous
                                           else ""),
           f"  model: {rec.model_source}", f"  data: {rec.data_source}"]
    if fit:
        out.append(f"  fit: {fit.get('method')}, {fit.get('poses_used')} poses, residual RMS "
                   f"{_num(fit.get('residual_rms_mm'))} mm, sigma_min "
                   f"{_num(fit.get('sigma_min'))}, condition {_num(fit.get('condition'))}")
    for n, v in rec.parameters.items():
        s = rec.std.get(n)
        mark = f" +- {s:.4f}" if s is not None else ""
        out.append(f"  {n:<5} {v:10.4f}{mark}")
    out += [f"  note: {n}" for n in rec.notes]
    print("\n".join(out))
    return 0


def _num(v: Any) -> str:
    return f"{v:.4g}" if isinstance(v, (int, float)) else "?"


def cmd_list(args: argparse.Namespace) -> int:
    """Every version; an unreadable one is listed with its error (exit code 1)."""
    from calib.store import StoreError
    store = _store(args)
    versions = _store_call(store.versions)
    active = _store_call(store.active_version)
    rows: list[dict[str, Any]] = []
    for v in versions:
        try:
            rec = store.get(v)
        except StoreError as exc:
            rows.append({"version": v, "active": v == active, "error": str(exc)})
            continue
        fit = rec.fit or {}
        rows.append({"version": v, "active": v == active, "created": rec.created,
                     "identified": list(rec.identified), "method": fit.get("method"),
                     "residual_rms_mm": fit.get("residual_rms_mm"),
                     "data_source": rec.data_source})
    code = 1 if any("error" in r for r in rows) else 0
    if args.json:
        print(json.dumps({"active": active, "versions": rows}, indent=2))
        return code
    if not rows:
        print(f"no calibrations in {store.dir}")
    for r in rows:
        mark = "*" if r["active"] else " "
        if "error" in r:
            print(f"{mark} v{r['version']:<4} unreadable: {r['error']}")
            continue
        print(f"{mark} v{r['version']:<4} {r['created']}  "
              f"{r['method'] or '-':<5} rms {_num(r['residual_rms_mm'])} mm  "
              f"{','.join(r['identified'])}  {r['data_source'] or ''}")
    return code


def cmd_activate(args: argparse.Namespace) -> int:
    """Point ``active`` at a version; also the repair for a damaged pointer."""
    from calib.store import StoreError
    store = _store(args)
    try:
        before = store.active_version()
        was = f"v{before}" if before else "none"
    except StoreError:
        was = "unreadable"
    rec = _store_call(store.activate, args.version)
    reloaded = _notify_daemon(args, store.state_dir, rec.version)
    print(f"active calibration: v{rec.version} (was {was})"
          + (f"; {reloaded}" if reloaded else ""))
    return 0


# -- identifiability -----------------------------------------------------------------

def cmd_identifiability(args: argparse.Namespace) -> int:
    start = _Start(args)
    names = _param_names(args.params)
    raw, report, warnings = _read_checked(args, names, start.model)
    from calib import estimate
    try:
        ident = estimate.identifiability(raw.counts[report.usable], start.model, names,
                                         method=args.method, poses=args.poses)
    except ValueError as exc:
        raise CliError(f"{raw.source}: {exc}") from None
    _warn(warnings)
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
