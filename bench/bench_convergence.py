"""Convergence of the ML calibration from wrong starting offsets and gains.

One simulated data set (Table-1 truth, 450 samples spread over 10 minutes, the
hardest case: fewest poses). The reference is the fit started at the truth: the
global optimum. For each error size, ``--starts`` random start points (offsets off by
up to the size in each LVDT, uniformly; gains off by up to the relative size when
fitted; fitted geometry at the blueprint, fixed parameters true) are fitted by the
default ``fit_ml`` (multi-start) and by a single start (``starts=1``). Success: the fit ends within 0.1 sigma of the
reference. Also counted: fits that reach the inverse-point twin (same cost, far away,
see docs/ml.md) and fits whose result says two starts disagree.

    .venv/bin/python -m bench.bench_convergence [--quick] [--starts N] [--out FILE]
"""

from __future__ import annotations

import argparse
import datetime as dt
import sys
import time

import numpy as np

from calib import ml
from calib.model import GAINS, OFFSETS, default_model, parse_param_list
from calib.simulate import TABLE1_TRUTH, simulate

from .publish import machine

CASES = [  # (params, offset error mm, relative gain error)
    ("offsets,geometry", 5.0, 0.0),
    ("offsets,geometry", 10.0, 0.0),
    ("offsets,geometry", 20.0, 0.0),
    ("offsets,gains", 20.0, 0.01),
    ("offsets,gains", 20.0, 0.02),
    ("offsets,geometry,gains", 20.0, 0.02),
]


def run(n_starts: int, seed: int) -> list[dict]:
    model = default_model()
    ses = simulate(model, 600.0, truth=TABLE1_TRUTH, seed=seed)
    idx = np.linspace(0, len(ses.counts) - 1, 450).round().astype(int)
    counts, truth = ses.counts[idx], ses.truth
    rng = np.random.default_rng(seed + 1)
    rows = []
    for spec, off_mm, gain_rel in CASES:
        names = parse_param_list(spec)
        ref = ml.fit_ml(counts, truth, names, starts=1)
        out = {"params": spec, "offset_mm": off_mm, "gain_rel": gain_rel, "n": n_starts,
               "multi": 0, "single": 0, "twin_multi": 0, "twin_single": 0,
               "disagree": 0, "time_multi": [], "time_single": []}
        for k in range(n_starts):
            change = {n: truth.values[n] + rng.uniform(-off_mm, off_mm) for n in OFFSETS}
            if gain_rel:
                change.update({n: truth.values[n] * (1 + rng.uniform(-gain_rel, gain_rel))
                               for n in GAINS})
            if "A1x" in names:                      # fitted geometry starts at the blueprint
                change.update({n: model.values[n] for n in ("A1x", "A2x", "A2y")})
            start = truth.with_values(change)
            for kind, starts in (("multi", 4), ("single", 1)):
                t0 = time.perf_counter()
                res = ml.fit_ml(counts, start, names, starts=starts)
                out[f"time_{kind}"].append(time.perf_counter() - t0)
                dz = np.abs(res.x - ref.x) / ref.std
                same_cost = abs(res.diagnostics.chi2.statistic
                                - ref.diagnostics.chi2.statistic) < 1e-3
                if res.success and np.all(dz < 0.1):
                    out[kind] += 1
                elif res.success and same_cost:
                    out[f"twin_{kind}"] += 1
                if kind == "multi" and res.diagnostics.starts.disagree:
                    out["disagree"] += 1
            print(f"  {spec} +-{off_mm} mm, {gain_rel:.0%}: {k + 1}/{n_starts}",
                  file=sys.stderr, end="\r")
        print(file=sys.stderr)
        rows.append(out)
    return rows


def report(rows: list[dict], quick: bool) -> str:
    lines = ["### Convergence from wrong offsets and gains", "",
             f"`bench/bench_convergence.py{' --quick' if quick else ''}`, "
             f"{dt.datetime.now(dt.timezone.utc):%Y-%m-%d %H:%M} UTC, {machine()}.", "",
             "450 samples spread over 10 minutes (Table-1 truth); starts with every offset "
             "off by a uniform random amount up to the size, gains (when fitted) likewise "
             "in relative terms, fitted geometry at the blueprint. Success: within 0.1 sigma of "
             "the fit started at the truth. \"twin\": the inverse-point optimum (same cost, "
             "far away; docs/ml.md). \"disagree\": the result reported that its starts "
             "reached different optima the data cannot tell apart.", "",
             "| parameters | offset error | gain error | starts | default (4 starts) | "
             "single start | twin (default / single) | disagree reported | median time "
             "(default / single) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(
            f"| {r['params']} | +-{r['offset_mm']:g} mm | "
            f"{'+-' + format(r['gain_rel'], '.0%') if r['gain_rel'] else '-'} | {r['n']} | "
            f"{r['multi'] / r['n']:.0%} | {r['single'] / r['n']:.0%} | "
            f"{r['twin_multi']} / {r['twin_single']} | {r['disagree']} | "
            f"{np.median(r['time_multi']):.2f} s / {np.median(r['time_single']):.2f} s |")
    lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="10 starts per case")
    ap.add_argument("--starts", type=int, default=100)
    ap.add_argument("--seed", type=int, default=2024)
    ap.add_argument("--out", help="also write the section to this file")
    args = ap.parse_args(argv)
    rows = run(10 if args.quick else args.starts, args.seed)
    text = report(rows, args.quick)
    print(text)
    if args.out:
        with open(args.out, "w", encoding="utf-8") as fh:
            fh.write(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
