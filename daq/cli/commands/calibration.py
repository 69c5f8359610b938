"""daqctl ``recalibrate``: fit a new calibration version from a recorded session.

It runs offline, without the daemon: it reads a raw-sample file (CSV or MCAP,
:mod:`daq.rawfile`), checks it (:mod:`calib.quality`), fits (:func:`calib.estimate.fit`)
and writes a calibration version (:mod:`calib.store`). Every refusal is one line on
stderr with the numbers that decided it, exit code 1, and no version written.

The starting point of a fit is the active calibration applied to the model
(``--model``, else ``[robot] model`` of the configuration, else the blueprint), then
the bench gains of ``--gains``; parameters not fitted keep those values.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from calib.estimators import LOSSES
from calib.gates import FORCEABLE, MAX_CONDITION, SigmaLimits

from ...errors import CliError
from . import positive_float, warn
from .calstore import notify_daemon, store_call
from .fitinput import FitStart, add_source_args, param_names, poses_arg, read_source_files

if TYPE_CHECKING:  # heavy modules load only when a command runs
    from calib.decision import Decision
    from calib.model import ShoulderModel
    from calib.store import CalibrationRecord

    from ...rawfile import RawSamples

__all__ = ["register", "render_summary"]

#: ``--max-sigma`` as given on the command line: offsets mm, geometry mm, gains %.
MAX_SIGMA = (SigmaLimits.offsets_mm, SigmaLimits.geometry_mm,
             100.0 * SigmaLimits.gains_relative)


# -- argument types ------------------------------------------------------------------

def _lvdt_arg(text: str) -> int:
    if text not in ("1", "2", "3", "4"):
        raise argparse.ArgumentTypeError(f"expected an LVDT number 1..4, got {text!r}")
    return int(text)


def _max_sigma_arg(text: str) -> tuple[float, float, float]:
    """``--max-sigma 0.25,0.5,0.5``: offsets mm, geometry mm, gains %; fewer values keep
    the defaults of the rest."""
    items = [s.strip() for s in text.split(",")]
    if not 1 <= len(items) <= 3:
        raise argparse.ArgumentTypeError(f"expected up to three numbers, got {text!r}")
    out = list(MAX_SIGMA)
    for i, item in enumerate(items):
        try:
            out[i] = positive_float(item)
        except argparse.ArgumentTypeError:
            raise argparse.ArgumentTypeError(
                f"expected positive numbers OFF[,GEOM[,GAIN%]], got {text!r}") from None
    return out[0], out[1], out[2]


def _force_arg(text: str) -> tuple[str, ...]:
    gates = tuple(s.strip() for s in text.split(",") if s.strip())
    bad = [g for g in gates if g not in FORCEABLE]
    if bad or not gates:
        raise argparse.ArgumentTypeError(
            f"expected gates among {', '.join(FORCEABLE)}, got {text!r}")
    return gates


# -- registration --------------------------------------------------------------------

def register(sub: "argparse._SubParsersAction[argparse.ArgumentParser]") -> None:
    """Add ``recalibrate`` to ``daqctl``."""
    p = sub.add_parser(
        "recalibrate", help="fit a new calibration from a recorded session",
        description="Fit LVDT offsets (and other parameters) from a CSV or MCAP session and "
                    "write calibration version N+1. Parameters not fitted come from the "
                    "active calibration (or the model).")
    add_source_args(p, params_default="offsets", source_required=False)
    p.add_argument("--poses", type=poses_arg, metavar="all|M",
                   help="fit on every sample ('all') or on M selected poses "
                        "(default: the method's choice, shown in the summary)")
    p.add_argument("--loss", choices=LOSSES, default=None,
                   help="linear: keep every sample (plain maximum likelihood); default "
                        "for ml: a robust first pass excludes samples beyond 5 sigma, then "
                        "plain maximum likelihood on the rest")
    p.add_argument("--replaced", type=_lvdt_arg, metavar="N",
                   help="LVDT N was replaced: fit all four offsets and, with no --gains "
                        "for it, its gain when the data identify it")
    p.add_argument("--max-sigma", type=_max_sigma_arg, default=MAX_SIGMA,
                   metavar="OFF[,GEOM[,GAIN%]]",
                   help="refuse a fit with a 1-sigma above these: mm for offsets, mm for "
                        "the geometry, per cent for gains (default 0.25,0.5,0.5)")
    p.add_argument("--max-condition", type=positive_float, default=MAX_CONDITION,
                   metavar="C", help=f"refuse a fit above this condition number "
                                     f"(default {MAX_CONDITION:g})")
    p.add_argument("--force", type=_force_arg, default=(), metavar="GATE[,GATE]",
                   help="accept although these gates refuse (recorded in the version): "
                        + ", ".join(FORCEABLE) + "; never bad data")
    p.add_argument("--report", metavar="DIR",
                   help="also write PNG plots and a summary of the fit into DIR, refused or "
                        "not (needs the [report] extra)")
    p.add_argument("--skip-damaged", action="store_true",
                   help="leave a damaged MCAP chunk's samples out (and say so) instead of "
                        "refusing the session")
    p.add_argument("--dry-run", action="store_true",
                   help="fit, check and print, but write no version")
    p.add_argument("--json", action="store_true",
                   help="print the version written as JSON (spec section 4); with --live "
                        "only the job's final record")
    live = p.add_argument_group(
        "live recalibration (by the running daqd, from the motion you make now)")
    live.add_argument("--live", action="store_true",
                      help="ask daqd to recalibrate from live motion: it records the "
                           "capture, shows the progress and where to move next, stops by "
                           "itself and decides (instead of --from)")
    live.add_argument("--cancel", action="store_true",
                      help="stop daqd's running calibration job; nothing is written")
    live.add_argument("--target-sigma", type=positive_float, metavar="MM",
                      help="stop when every fitted parameter's 1-sigma is at most this "
                           "(default 0.05 mm)")
    live.add_argument("--duration", type=positive_float, metavar="S",
                      help="stop after this many seconds of motion at the latest "
                           "(default 300)")
    p.set_defaults(func=cmd_recalibrate)


# -- recalibrate ---------------------------------------------------------------------

def cmd_recalibrate(args: argparse.Namespace) -> int:
    """Parse, call :func:`calib.decision.recalibrate`, print (and write the version)."""
    modes = [m for m, on in (("--from", args.source is not None), ("--live", args.live),
                             ("--cancel", args.cancel)) if on]
    if len(modes) != 1:
        raise CliError("recalibrate: give one of --from FILE, --live or --cancel"
                       + (f" (got {' and '.join(modes)})" if modes else ""))
    if args.live or args.cancel:
        from .live_recalibrate import run
        return run(args)
    start = FitStart(args)
    names = param_names(args.params)
    raw, files, session_id = read_source_files(args)
    from calib.decision import recalibrate
    try:
        decision = recalibrate(
            raw.counts, start.active_model, names, status=raw.status, method=args.method,
            loss=args.loss, poses=args.poses, gains=start.gains, replaced=args.replaced,
            max_sigma=SigmaLimits(args.max_sigma[0], args.max_sigma[1],
                                  args.max_sigma[2] / 100.0), max_condition=args.max_condition,
            force=args.force)
    except ValueError as exc:
        raise CliError(f"{raw.source}: cannot fit: {exc}") from None
    if decision.refusal is not None:
        end = "" if decision.refusal.gate == "data" else "; no version written"
        if args.report:
            end += f" (report: {_report(args, decision, raw, start)})"
        raise CliError(f"{raw.source}: {decision.refusal.message}{end}")
    result = decision.result
    assert result is not None
    fit = dict(decision.fit)
    fit["data"] = {"format": raw.format, **fit["data"]}
    fit.update(_verdict_numbers(raw, result.model))
    if start.active is not None:
        fit["started_from_version"] = start.active.version
    notes = list(raw.warnings) + list(decision.notes)
    make = start.store.draft if args.dry_run else start.store.write
    record = store_call(lambda: make(
        parameters=decision.parameters, std=dict(decision.std), identified=result.names,
        fit=fit, model_source=start.base.source,
        data_source=raw.source if "," in raw.source else str(Path(raw.source).resolve()),
        notes=notes, covariance=decision.covariance, bench_gains=start.gains,
        samples_used=list(decision.rows_used), t0_ns=raw.start_ns, data_files=files,
        session_id=session_id, replaced_lvdt=args.replaced, forced_gates=decision.forced,
        gains_from=start.active))
    reloaded = None if args.dry_run else notify_daemon(args, start.store.state_dir,
                                                        record.version)
    warn(list(raw.warnings) + [f"{raw.source}: {w}" for w in decision.warnings])
    report = _report(args, decision, raw, start, f"v{record.version}") if args.report else None
    if args.json:
        print(json.dumps(record.to_dict(), indent=2))
    else:
        from ..jobscreen import fit_terminal
        print(fit_terminal(render_summary(record, decision.start, start,
                                          written=not args.dry_run, reloaded=reloaded)
                           + (f"\n  report: {report}" if report else ""), sys.stdout.isatty()))
    return 0


def _verdict_numbers(raw: "RawSamples", model: "ShoulderModel") -> dict[str, Any]:
    """What the verdict says beyond the fit, as a live job records it: the sensors'
    agreement under the new model over the file's last seconds, and the workspace
    coverage of its samples."""
    from calib.guide import workspace_coverage
    from calib.quality import RECENT_S, recent_agreement
    last = raw.t_s >= raw.t_s[-1] - RECENT_S
    status = raw.status[last] if raw.status is not None else None
    return {"recent_agreement": recent_agreement(raw.counts[last], model, status),
            "coverage": round(workspace_coverage(model, raw.counts, raw.status), 3)}


def _report(args: argparse.Namespace, decision: "Decision", raw: "RawSamples",
            start: FitStart, after: str | None = None) -> Path:
    """``--report DIR``: the fit's plots and summary (:mod:`daq.cli.plots`); ``after`` names
    the version written (None: refused)."""
    from ..plots import ReportError, report_decision
    try:
        return report_decision(decision, raw, Path(args.report),
                               f"v{start.active.version}" if start.active else "model",
                               after_name=after, replaced_lvdt=args.replaced)
    except ReportError as exc:
        raise CliError(f"--report {args.report}: {exc}") from None


def render_summary(record: "CalibrationRecord", before: "ShoulderModel", start: FitStart, *,
                   written: bool, reloaded: str | None) -> str:
    """The readable recalibration summary: where the version went, the data and method,
    then the verdict (:func:`.verdict.verdict_lines`, as a live job's end says it)."""
    from ..verdict import start_label, verdict_lines
    fit = record.fit or {}
    data = fit.get("data", {})
    store = start.store
    prev = f"previous v{record.previous}" if record.previous else "first calibration"
    head = (f"calibration v{record.version} written to {store.path(record.version).absolute()} "
            f"(active; {prev})" if written else
            f"calibration not written (--dry-run); it would be v{record.version} ({prev})")
    out = [head,
           f"  data: {record.data_source} ({data.get('samples_in_file')} samples, "
           f"{data.get('samples_usable')} usable, {data.get('distinct_poses')} distinct poses)",
           f"  method: {fit.get('method')}, loss {fit.get('loss', 'linear')}; poses: "
           f"{fit.get('poses', 'as the method chose')}, {fit.get('poses_used')} used"]
    active = start.active
    out += verdict_lines(record.to_dict(), before.as_dict(),
                         dict(active.std) if active is not None else {},
                         start_label(active.version if active is not None else None))
    out += [f"  note: {n}" for n in record.notes]
    if reloaded:
        out.append(f"  {reloaded}")
    return "\n".join(out)
