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
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, TypeVar

from .. import colour
from ..errors import CliError
from . import positive_float

if TYPE_CHECKING:  # heavy modules load only when a command runs
    import numpy as np
    from calib.model import ShoulderModel
    from calib.quality import Consistency, QualityReport
    from calib.result import CalibResult
    from calib.store import CalibrationRecord, CalibrationStore

    from ..config import DaemonConfig
    from ..rawfile import RawSamples

__all__ = ["register", "refusal", "parse_gains", "MAX_CONDITION", "MAX_DISAGREEMENT_SIGMA",
           "MAX_FLAGGED", "MAX_REDUCED_CHI2", "MIN_GLITCHES", "METHODS", "LOSSES"]

#: Refuse a fit whose column-scaled condition number (eq. 14) exceeds this: "condition
#: numbers of up to 1000 are acceptable in the present case" (paper, section 5; with
#: all parameters it found more than 10000 and erroneous results). Offsets over a few
#: minutes of motion give about 10, offsets and geometry 20-40.
MAX_CONDITION = 1000.0
#: Refuse a calibration that leaves the four LVDTs disagreeing by more than this
#: (RMS, in units of the A/D noise; 1 is a perfect model) on the usable samples, or
#: that leaves more than :data:`MAX_FLAGGED` of them beyond 5 sigma.
MAX_DISAGREEMENT_SIGMA = 2.0
MAX_FLAGGED = 0.05
#: Samples beyond 5 sigma from which a linear-loss fit warns (a right model gives one
#: in about two million).
MIN_GLITCHES = 3
#: A failed ML chi-square test refuses the fit when a per-sensor test singles out an
#: LVDT, or when the reduced chi-square exceeds this (residuals twice the model's
#: noise, as :data:`MAX_DISAGREEMENT_SIGMA`); below it, with no sensor singled out, the
#: board is taken to be noisier than the model says: the fit is kept, its standard
#: deviations scaled by ``sqrt(reduced chi-square)``, with a warning.
MAX_REDUCED_CHI2 = MAX_DISAGREEMENT_SIGMA ** 2
METHODS = ("ml", "paper")
LOSSES = ("linear", "soft_l1", "huber")


# -- argument types ------------------------------------------------------------------

def _poses_arg(text: str) -> str | int:
    if text == "all":
        return "all"
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected 'all' or a number of poses, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive number of poses, got {value}")
    return value


def parse_gains(text: str) -> dict[str, float]:
    """``--gains``: four gains ``S1,S2,S3,S4`` or named ones ``S3=3.731``, mm/V.

    Raises
    ------
    CliError
        Naming the bad item.
    """
    items = [s.strip() for s in text.split(",") if s.strip()]
    out: dict[str, float] = {}
    named = any("=" in s for s in items)
    if not named and len(items) != 4:
        raise CliError(f"--gains: expected four gains S1,S2,S3,S4 (mm/V) or NAME=VALUE "
                       f"items, got {len(items)} value(s) in {text!r}")
    for i, item in enumerate(items):
        if named:
            name, sep, value = (s.strip() for s in item.partition("="))
            if not sep or name not in ("S1", "S2", "S3", "S4"):
                raise CliError(f"--gains: item {item!r}: expected S1..S4=VALUE")
        else:
            name, value = f"S{i + 1}", item
        try:
            gain = float(value)
        except ValueError:
            raise CliError(f"--gains: {name} = {value!r} is not a number") from None
        if not (math.isfinite(gain) and gain > 0):
            raise CliError(f"--gains: {name} = {value} must be a positive number of mm/V")
        out[name] = gain
    return out


# -- registration --------------------------------------------------------------------

def register(sub: argparse._SubParsersAction) -> None:
    """Add ``recalibrate`` to ``daqctl``."""
    p = sub.add_parser(
        "recalibrate", help="fit a new calibration from a recorded session",
        description="Fit LVDT offsets (and other parameters) from a CSV or MCAP session and "
                    "write calibration version N+1. Parameters not fitted come from the "
                    "active calibration (or the model).")
    _add_source_args(p, params_default="offsets")
    p.add_argument("--poses", type=_poses_arg, metavar="all|M",
                   help="fit on every sample ('all') or on M selected poses "
                        "(default: the method's choice, shown in the summary)")
    p.add_argument("--loss", choices=LOSSES, default="linear",
                   help="per-pose loss: linear (maximum likelihood) or a robust one")
    p.add_argument("--max-condition", type=positive_float, default=MAX_CONDITION,
                   metavar="C", help=f"refuse a fit above this condition number "
                                     f"(default {MAX_CONDITION:g})")
    p.add_argument("--dry-run", action="store_true",
                   help="fit, check and print, but write no version")
    p.add_argument("--json", action="store_true",
                   help="print the version written as JSON (spec section 4)")
    p.set_defaults(func=cmd_recalibrate)



def _add_state_dir(p: argparse.ArgumentParser) -> None:
    p.add_argument("--state-dir", metavar="DIR",
                   help="daemon state directory holding calibrations/ (default: [paths] "
                        "state_dir of --config, else /var/lib/daqd)")


def _add_source_args(p: argparse.ArgumentParser, params_default: str | None) -> None:
    p.add_argument("--from", dest="source", required=True, metavar="FILE",
                   help="raw samples: a CSV (t_s,c1,c2,c3,c4) or an MCAP session file, or "
                        "a recorded session's id, name or 'latest' (all its parts)")
    p.add_argument("--model", metavar="TOML",
                   help="model file (default: [robot] model of --config, else the blueprint)")
    p.add_argument("--params", metavar="LIST", default=params_default,
                   required=params_default is None,
                   help="parameters to fit: names and groups offsets (d01..d04), geometry "
                        "(A1x,A2x,A2y), gains, k" + (" (default offsets)" if params_default
                                                     else ""))
    p.add_argument("--method", choices=METHODS, default="ml",
                   help="ml: maximum likelihood, every sensor noisy (default); paper: the "
                        "1994 estimator (eq. 4)")
    p.add_argument("--gains", metavar="S1,S2,S3,S4",
                   help="bench-measured gains in mm/V (four values, or S3=3.731 items)")
    _add_state_dir(p)


# -- shared steps --------------------------------------------------------------------

def _config(args: argparse.Namespace) -> "DaemonConfig":
    from ..config import ConfigError, load_config
    try:
        return load_config(args.config)
    except ConfigError as exc:
        raise CliError(str(exc)) from None


def _state_dir(args: argparse.Namespace) -> Path:
    if getattr(args, "state_dir", None):
        return Path(args.state_dir)
    return _config(args).paths.state_dir


def _store(args: argparse.Namespace) -> "CalibrationStore":
    from calib.store import CalibrationStore
    return CalibrationStore(_state_dir(args))


def _load_model(path: str | Path | None) -> "ShoulderModel":
    from calib.model import ModelError, default_model, load_file
    try:
        return load_file(path) if path else default_model()
    except ModelError as exc:
        raise CliError(str(exc)) from None


def _base_model(args: argparse.Namespace) -> "ShoulderModel":
    """``--model``, else the daemon's ``[robot] model``, else the blueprint."""
    if args.model:
        return _load_model(args.model)
    return _load_model(_config(args).robot.model)


_T = TypeVar("_T")


def _store_call(fn: Callable[..., _T], *args: Any) -> _T:
    """``fn(*args)``, a store call, with a :class:`StoreError` as a one-line CliError."""
    from calib.store import StoreError
    try:
        return fn(*args)
    except StoreError as exc:
        raise CliError(str(exc)) from None


class _Start:
    """The starting point of a fit: model, active version, gains and notes."""

    def __init__(self, args: argparse.Namespace):
        from calib.model import ModelError
        self.base = _base_model(args)
        self.store = _store(args)
        self.active = _store_call(self.store.active)
        try:
            self.model = self.active.to_model(self.base) if self.active else self.base
        except ModelError as exc:
            raise CliError(f"{self.store.path(self.active.version)}: {exc}") from None
        self.notes: list[str] = []
        if args.gains:
            gains = parse_gains(args.gains)
            self.model = self.model.with_values(gains)
            self.notes.append("bench gains given with --gains: " + ", ".join(
                f"{n} = {v:g} mm/V" for n, v in gains.items()))


def _param_names(text: str) -> tuple[str, ...]:
    from calib.model import parse_param_list
    try:
        return parse_param_list(text)
    except ValueError as exc:
        raise CliError(f"--params: {exc}") from None


def _read_source(args: argparse.Namespace) -> "RawSamples":
    """``--from``: a CSV or MCAP file, else a recorded session's id, name or ``latest``
    in the state directory (all its parts)."""
    from ..rawfile import RawFileError, read_parts, read_raw
    from ..session import SessionError, find_session
    path = Path(args.source)
    try:
        if path.exists() or path.suffix.lower() in (".csv", ".mcap") or "/" in args.source:
            return read_raw(path)
        sessions = _state_dir(args) / "sessions"
        try:
            info = find_session(sessions, args.source)
        except SessionError:
            raise CliError(f"{args.source}: no such file, nor a session of that id or name "
                           f"in {sessions}") from None
        return read_parts([sessions / f for f in info.files])
    except RawFileError as exc:
        raise CliError(str(exc)) from None


def _read_checked(args: argparse.Namespace, names: tuple[str, ...], model: "ShoulderModel"
                  ) -> tuple["RawSamples", "QualityReport", list[str]]:
    """Read the raw samples of ``--from`` and run the data gates; refuse on any problem.

    Returns the samples, the gates' report and the warnings to print if the command
    succeeds (a refusal is one line, without them).
    """
    from calib.quality import check_samples
    raw = _read_source(args)
    report = check_samples(raw.counts, n_params=len(names), counts_max=model.counts_max,
                           status=raw.status)
    if not report.ok:
        raise CliError(f"{raw.source}: refused: {report.summary()}")
    return raw, report, list(raw.warnings) + [f"{raw.source}: {w}" for w in report.warnings]


def _warn(warnings: list[str]) -> None:
    for w in warnings:
        colour.warning(w)


def refusal(result: "CalibResult", consistency: "Consistency | None",
            max_condition: float) -> str | None:
    """Why a fit must not become a calibration (one line), or None when it may.

    Refused: not converged (diverged, ill-conditioned, too few poses, out of
    iterations); condition number above ``max_condition``; a non-finite standard
    deviation; the ML chi-square test failing (residuals larger than the model's A/D
    noise explains: a slipping sensor, a wrong gain or geometry) with an LVDT singled
    out or a reduced chi-square above :data:`MAX_REDUCED_CHI2`; the fitted model
    leaving the sensors disagreeing on the samples by more than
    :data:`MAX_DISAGREEMENT_SIGMA` or flagging more than :data:`MAX_FLAGGED` of them.
    """
    numbers = (f"residual RMS {result.residual_rms_mm:.4g} mm, sigma_min "
               f"{result.sigma_min:.3g}, condition {result.condition:.4g}, "
               f"{result.iterations} iterations")
    if not result.success:
        return f"fit failed ({result.fit_dict()['status']}): {result.message}; {numbers}"
    if not result.condition <= max_condition:
        return (f"fit refused: ill-conditioned: condition number {result.condition:.4g} "
                f"above the limit {max_condition:g} (sigma_min {result.sigma_min:.3g}); "
                "these data cannot separate the parameters (see daqctl calib "
                "identifiability)")
    bad = [n for n, s in zip(result.names, result.std) if not math.isfinite(float(s))]
    if bad:
        return f"fit refused: no finite standard deviation for {', '.join(bad)}; {numbers}"
    hint = _suspect(result)
    hint = f"; {hint}" if hint else ""
    chi2 = result.diagnostics.get("chi2")
    if _chi2_failed(chi2) and (hint or not chi2["reduced"] <= MAX_REDUCED_CHI2):
        if not hint:
            geometry = _geometry_advice(result)
            hint = (f"; no sensor stands out: {geometry + ' or ' if geometry else ''}a board "
                    f"noisier than {result.model.noise_V_rms * 1e3:g} mV (set [adc] "
                    "noise_V_rms in the model file)")
        return (f"fit refused: chi-square test failed: {chi2['statistic']:.1f} for "
                f"{chi2['dof']} degrees of freedom (reduced {chi2['reduced']:.3f}, p = "
                f"{chi2['p_value']:.2g} < {chi2['alpha']:g}): the residuals exceed the "
                f"model's A/D noise{hint}; {numbers}")
    if consistency is not None:
        c = consistency
        frac = c.flagged / max(c.samples + c.flagged, 1)
        if not c.rms_sigma <= MAX_DISAGREEMENT_SIGMA or frac > MAX_FLAGGED:
            fewer = (f"; it was fitted on {result.poses_used} of {result.samples} samples: "
                     "try --poses all" if result.poses_used < result.samples else "")
            return (f"fit refused: the fitted model leaves the LVDTs disagreeing by "
                    f"{c.rms_sigma:.2f} sigma RMS ({c.rms_mm:.3f} mm) with {c.flagged} of "
                    f"{c.samples + c.flagged} samples beyond 5 sigma (limits "
                    f"{MAX_DISAGREEMENT_SIGMA:g} sigma, {100 * MAX_FLAGGED:g} %): a wrong "
                    f"gain, a slipping sensor or too few poses{hint}{fewer}; {numbers}")
    return None


def _chi2_failed(chi2: Any) -> bool:
    return isinstance(chi2, dict) and chi2.get("consistent") is False


def _noise_scale(result: "CalibResult") -> tuple[float, str | None]:
    """A mild chi-square failure with no sensor singled out: more noise than modelled.

    Returns the factor ``sqrt(reduced chi-square)`` by which to scale the standard
    deviations (the noise the residuals show instead of the model's) and a note
    saying so; ``(1.0, None)`` when the test passed.
    """
    chi2 = result.diagnostics.get("chi2")
    if not _chi2_failed(chi2):
        return 1.0, None
    factor = math.sqrt(chi2["reduced"])
    mv = result.model.noise_V_rms * 1e3
    return factor, (
        f"the residuals are {100 * (factor - 1):.0f} % larger than the model's A/D noise "
        f"explains (reduced chi-square {chi2['reduced']:.3f}, p = {chi2['p_value']:.2g}) and "
        f"no sensor stands out, so the board is taken to be noisier than {mv:g} mV: the "
        f"standard deviations are scaled by {factor:.3f} (set [adc] noise_V_rms in the "
        "model file to the board's noise)")


def _suspect(result: "CalibResult") -> str:
    """The ML per-sensor test that explains most, as advice ("" when none is significant)."""
    tests = [t for t in result.diagnostics.get("sensor_tests") or [] if t.get("significant")]
    if not tests:
        return ""
    t = max(tests, key=lambda t: abs(t["z"]))
    n = t["lvdt"]
    if t["effect"] == "gain":
        gain = result.model.values[f"S{n}"] * (1.0 + t["estimate"])
        geometry = _geometry_advice(result)
        return (f"most likely LVDT {n}'s gain: the data say {100 * t['estimate']:+.2f} % "
                f"(about {gain:.3f} mm/V, z = {t['z']:.1f}): give its bench gain with "
                f"--gains S{n}=VALUE or fit it with --params offsets,S{n}"
                + (f"; or, if that gain is known, {geometry}" if geometry else ""))
    return (f"most likely LVDT {n} slipping: its offset drifts by {t['estimate']:+.2f} mm "
            f"over the session (z = {t['z']:.1f}); check its mounting")


def _geometry_advice(result: "CalibResult") -> str:
    """Advice to fit the geometry too, when it was not (a base off the blueprint looks
    like a small gain error to the per-sensor tests)."""
    from calib.model import GROUPS
    if set(GROUPS["geometry"]) <= set(result.names):
        return ""
    return "a base geometry off the blueprint (try --params offsets,geometry)"


def _notify_daemon(args: argparse.Namespace, state_dir: Path) -> bool:
    """Ask a running daemon to reload its calibration; best effort, never fails.

    Only when the version went into the daemon's own state directory.
    """
    from ..config import ConfigError, load_config
    from ..control import ControlError, request
    try:
        paths = load_config(args.config).paths
    except ConfigError:
        return False
    if paths.state_dir.resolve() != state_dir.resolve() or not paths.socket_path.exists():
        return False
    try:
        request(paths.socket_path, "reload", timeout=2.0)
    except (ControlError, OSError, ValueError):
        return False
    return True


# -- recalibrate ---------------------------------------------------------------------

def cmd_recalibrate(args: argparse.Namespace) -> int:
    start = _Start(args)
    names = _param_names(args.params)
    raw, report, warnings = _read_checked(args, names, start.model)
    counts = raw.counts[report.usable]
    if isinstance(args.poses, int) and args.poses > len(counts):
        raise CliError(f"--poses {args.poses}: only {len(counts)} usable samples in "
                       f"{raw.source}")
    if isinstance(args.poses, int) and args.poses < report.poses_required:
        raise CliError(f"--poses {args.poses}: too few poses for {len(names)} parameters "
                       f"(need at least {report.poses_required})")
    from calib import estimate
    try:
        result = estimate.fit(counts, start.model, names, method=args.method,
                              poses=args.poses, loss=args.loss)
    except ValueError as exc:
        raise CliError(f"{raw.source}: cannot fit: {exc}") from None
    consistency = None
    if result.success:
        from calib.quality import check_consistency
        consistency = check_consistency(counts, result.model)
    why = refusal(result, consistency, args.max_condition)
    if why:
        raise CliError(f"{raw.source}: {why}; no version written")

    noted = []
    factor, noisy = _noise_scale(result)
    if noisy:
        result.std = result.std * factor
        noted.append(noisy)
    advice = _suspect(result)
    if advice:
        noted.append(f"the ML per-sensor test is significant: {advice}")
    if consistency.flagged >= MIN_GLITCHES and args.loss == "linear":
        noted.append(f"{consistency.flagged} samples disagree by more than 5 sigma "
                     "(glitches?); a robust fit (--loss soft_l1) is less affected by them")
    start.notes += list(raw.warnings) + noted
    warnings += [f"{raw.source}: {n}" for n in noted]
    fit = _file_rows(result.fit_dict(), report.usable)
    fit["consistency"] = consistency.to_dict()
    fit["data"] = {"format": raw.format, "samples_in_file": len(raw),
                   "samples_usable": report.samples, "distinct_poses": report.poses}
    if start.active is not None:
        fit["started_from_version"] = start.active.version
    make = start.store.draft if args.dry_run else start.store.write
    record = _store_call(lambda: make(
        parameters=result.parameters, std=result.std_by_name, identified=result.names,
        fit=fit, model_source=start.base.source,
        data_source=raw.source if "," in raw.source else str(Path(raw.source).resolve()),
        notes=start.notes))
    reloaded = not args.dry_run and _notify_daemon(args, start.store.state_dir)
    _warn(warnings)
    if args.json:
        print(json.dumps(record.to_dict(), indent=2))
    else:
        print(render_summary(record, start.model, result, start.store,
                             written=not args.dry_run, reloaded=reloaded))
    return 0


def _file_rows(fit: dict[str, Any], usable: "np.ndarray") -> dict[str, Any]:
    """Sample indices in ``fit`` as rows of the file (0-based), not of the usable samples.

    The estimator numbers the samples it was given (those the gates kept), and the
    ML method its own poses; a reader wants the samples of the file.
    """
    import numpy as np
    rows = np.flatnonzero(usable)
    poses = rows[np.asarray(fit["pose_indices"], dtype=int)] if "pose_indices" in fit else rows
    if "pose_indices" in fit:
        fit["pose_indices"] = poses.tolist()
    if "excluded_indices" in fit:
        fit["excluded_indices"] = rows[np.asarray(fit["excluded_indices"], dtype=int)].tolist()
    flagged = fit.get("flagged")
    if isinstance(flagged, dict) and "samples" in flagged:
        flagged["samples"] = poses[np.asarray(flagged["samples"], dtype=int)].tolist()
    fit["indices"] = "rows of the data file, 0-based"
    return fit


def render_summary(record: "CalibrationRecord", before: "ShoulderModel",
                   result: "CalibResult", store: "CalibrationStore", *, written: bool,
                   reloaded: bool) -> str:
    """The readable recalibration summary: old -> new with 1-sigma, and the fit's numbers."""
    fit = record.fit or {}
    data = fit.get("data", {})
    prev = f"previous v{record.previous}" if record.previous else "first calibration"
    head = (f"calibration v{record.version} written to {store.path(record.version).absolute()} "
            f"(active; {prev})" if written else
            f"calibration not written (--dry-run); it would be v{record.version} ({prev})")
    out = [head,
           f"  data: {record.data_source} ({data.get('samples_in_file')} samples, "
           f"{data.get('samples_usable')} usable, {data.get('distinct_poses')} distinct poses)",
           f"  method: {fit.get('method')}, loss {fit.get('loss', 'linear')}; poses: "
           f"{fit.get('poses', 'as the method chose')}, {fit.get('poses_used')} used",
           "  parameter        old  ->      new     1-sigma    change"]
    old = before.as_dict()
    for n in record.identified:
        new, s = record.parameters[n], record.std.get(n, float("nan"))
        out.append(f"  {n:<9} {old[n]:10.4f} -> {new:10.4f}  +- {s:<8.4f} {new - old[n]:+9.4f}")
    gains = ", ".join(f"{record.parameters[g]:g}" for g in ("S1", "S2", "S3", "S4"))
    out.append(f"  gains S1..S4: {gains} mm/V" + ("" if any(
        g in record.identified for g in ("S1", "S2", "S3", "S4")) else " (fixed)"))
    out.append(f"  residual RMS {result.residual_rms_mm:.4f} mm, sigma_min "
               f"{result.sigma_min:.4g}, condition {result.condition:.4g}, "
               f"{result.iterations} iterations, {fit.get('status')}")
    chi2 = fit.get("chi2")
    if isinstance(chi2, dict) and chi2.get("dof"):
        out.append(f"  chi-square {chi2['statistic']:.1f} for {chi2['dof']} degrees of "
                   f"freedom (p = {chi2['p_value']:.3g}): consistent with the A/D noise")
    agree = fit.get("consistency")
    if agree:
        out.append(f"  sensor agreement on all {agree['samples'] + agree['flagged']} samples: "
                   f"{agree['rms_sigma']:.3f} sigma RMS ({agree['rms_mm']:.3f} mm), "
                   f"{agree['flagged']} beyond 5 sigma")
    out += [f"  note: {n}" for n in record.notes]
    if reloaded:
        out.append("  the running daemon was told to reload")
    return "\n".join(out)
