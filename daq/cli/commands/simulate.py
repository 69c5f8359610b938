"""daqctl ``simulate``: a simulated session written as a CSV or MCAP file.

The shoulder moved by hand through its workspace (:mod:`calib.simulate`), with the
model's A/D noise and quantisation, seeded: the same seed gives the same file
(CSV byte for byte; MCAP up to its start time).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from ...errors import CliError
from . import base_model, positive_float

__all__ = ["register"]


def register(sub: "argparse._SubParsersAction[argparse.ArgumentParser]") -> None:
    """Add ``simulate`` to ``daqctl``."""
    s = sub.add_parser("simulate", help="write a simulated session (CSV or MCAP)",
                       description="Simulate the shoulder moved by hand through its "
                                   "workspace and write the raw samples.")
    s.add_argument("--seconds", type=positive_float, required=True, metavar="S")
    s.add_argument("--out", required=True, metavar="FILE.{csv,mcap}")
    s.add_argument("--truth", metavar="NAME=VALUE,...", default="",
                   help="true parameters that differ from the model, e.g. d03=98.3,S3=3.731")
    s.add_argument("--seed", type=int, default=0, metavar="N")
    s.add_argument("--model", metavar="TOML",
                   help="model file (default: [robot] model of --config, else the blueprint)")
    s.set_defaults(func=cmd_simulate)


def cmd_simulate(args: argparse.Namespace) -> int:
    import time

    from calib.model import ModelError
    from calib.simulate import parse_truth, simulate
    from ...rawfile import write_csv, write_mcap

    out = Path(args.out)
    kind = out.suffix.lower().lstrip(".")
    if kind not in ("csv", "mcap"):
        raise CliError(f"--out {out}: expected a file name ending in .csv or .mcap")
    model = base_model(args)
    try:
        truth = parse_truth(args.truth)
        session = simulate(model, args.seconds, truth=truth, seed=args.seed)
    except (ValueError, ModelError) as exc:
        raise CliError(f"--truth: {exc}") from None
    if len(session.t_s) == 0:
        raise CliError(f"--seconds {args.seconds:g}: shorter than one sample at "
                       f"{model.rate_hz:g} Hz")
    described = ",".join(f"{n}={v:g}" for n, v in truth.items()) or "the model"
    try:
        if kind == "csv":
            write_csv(out, session.t_s, session.counts,
                      comment=f"simulated by daqctl simulate: truth {described}, seed "
                              f"{args.seed}, model {model.source}")
        else:
            write_mcap(out, session.t_s, session.counts, start_ns=time.time_ns())
    except OSError as exc:
        raise CliError(f"--out {out}: cannot write: {exc.strerror or exc}") from None
    print(f"wrote {len(session.t_s)} samples ({args.seconds:g} s at {model.rate_hz:g} Hz) "
          f"to {out} (truth: {described}; seed {args.seed})")
    return 0
