"""What a fit starts from and what it reads, as the commands take them: the model and
the active version (:class:`FitStart`), the bench gains, the parameter list, the poses,
and the raw samples of ``--from`` checked by the data gates. ``recalibrate`` (offline and
``--live``) and ``calib identifiability`` share these."""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import TYPE_CHECKING

from calib.estimators import METHODS

from ...errors import CliError
from . import base_model
from .calstore import add_state_dir, open_store, state_dir, store_call

if TYPE_CHECKING:  # heavy modules load only when a command runs
    from calib.model import ShoulderModel
    from calib.quality import QualityReport

    from ...rawfile import RawSamples

__all__ = ["poses_arg", "parse_gains", "param_names", "add_source_args", "FitStart",
           "read_source", "read_source_files", "read_checked"]


def poses_arg(text: str) -> str | int:
    """An argparse type for ``--poses``: ``all`` or a positive number of poses."""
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


def param_names(text: str) -> tuple[str, ...]:
    """``--params``: parameter names and groups, a bad one as a refusal."""
    from calib.model import parse_param_list
    try:
        return parse_param_list(text)
    except ValueError as exc:
        raise CliError(f"--params: {exc}") from None


def add_source_args(p: argparse.ArgumentParser, params_default: str | None,
                    source_required: bool = True) -> None:
    """``--from``, ``--model``, ``--params``, ``--method``, ``--gains`` and
    ``--state-dir``: what a fit reads and starts from."""
    p.add_argument("--from", dest="source", required=source_required, metavar="FILE",
                   help="raw samples: a CSV (t_s,c1,c2,c3,c4) or an MCAP session file, or "
                        "a recorded session's id, name or 'latest' (all its parts)")
    p.add_argument("--model", metavar="TOML",
                   help="model file (default: [robot] model of --config, else the blueprint)")
    p.add_argument("--params", metavar="LIST", default=params_default,
                   required=params_default is None,
                   help="parameters to fit: names and groups offsets (d01..d04), geometry "
                        "(A1x,A2x,A2y), gains, k" + (" (default offsets)" if params_default
                                                     else ""))
    p.add_argument("--method", choices=METHODS, default=METHODS[0],
                   help="ml: maximum likelihood, every sensor noisy (default); paper: the "
                        "1994 estimator (eq. 4)")
    p.add_argument("--gains", metavar="S1,S2,S3,S4",
                   help="bench-measured gains in mm/V (four values, or S3=3.731 items)")
    add_state_dir(p)


class FitStart:
    """The starting point of a fit: model, active version, and the bench gains given."""

    def __init__(self, args: argparse.Namespace):
        from calib.model import ModelError
        self.base = base_model(args)
        self.store = open_store(args)
        self.active = active = store_call(self.store.active)
        try:
            self.active_model = active.to_model(self.base) if active else self.base
        except ModelError as exc:
            assert active is not None
            raise CliError(f"{self.store.path(active.version)}: {exc}") from None
        self.gains = parse_gains(args.gains) if args.gains else {}
        #: The model with the bench gains applied (what a fit starts from).
        self.model = self.active_model.with_values(self.gains)


def read_source(args: argparse.Namespace) -> "RawSamples":
    """``--from``: a CSV or MCAP file, else a recorded session's id, name or ``latest``
    in the state directory (all its parts)."""
    return read_source_files(args)[0]


def read_source_files(args: argparse.Namespace
                      ) -> tuple["RawSamples", list[Path], str | None]:
    """:func:`read_source`, with the files read and the session id (None for a file),
    for the version's provenance."""
    from ...rawfile import RawFileError, read_parts, read_raw
    path = Path(args.source)
    skip = bool(getattr(args, "skip_damaged", False))
    try:
        if path.exists() or path.suffix.lower() in (".csv", ".mcap") or "/" in args.source:
            return read_raw(path, skip_damaged=skip), [path], None
        from ...session.index import SessionError, find_session   # a file needs neither
        sessions = state_dir(args) / "sessions"
        try:
            info = find_session(sessions, args.source)
        except SessionError:
            raise CliError(f"{args.source}: no such file, nor a session of that id or name "
                           f"in {sessions}") from None
        files = [sessions / f for f in info.files]
        return read_parts(files, skip_damaged=skip), files, info.id
    except RawFileError as exc:
        raise CliError(str(exc)) from None


def read_checked(args: argparse.Namespace, names: tuple[str, ...], model: "ShoulderModel"
                 ) -> tuple["RawSamples", "QualityReport", list[str]]:
    """Read the raw samples of ``--from`` and run the data gates; refuse on any problem.

    Returns the samples, the gates' report and the warnings to print if the command
    succeeds (a refusal is one line, without them).
    """
    from calib.quality import check_samples
    raw = read_source(args)
    report = check_samples(raw.counts, n_params=len(names), counts_max=model.counts_max,
                           status=raw.status)
    if not report.ok:
        raise CliError(f"{raw.source}: refused: {report.summary()}")
    return raw, report, list(raw.warnings) + [f"{raw.source}: {w}" for w in report.warnings]
