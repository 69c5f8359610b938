"""Monte Carlo of the maximum-likelihood calibration against the Cramer-Rao bound.

For each case (450 poses spread over a 10-minute session, 5,000 consecutive samples),
``--sets`` simulated data sets with the Table-1 truth (new motion and noise each),
fitted from the blueprint by ``ml`` and by ``paper`` (``calib.paper.fit_paper``) for
``offsets,geometry``. Per parameter: the RMS error of each method, the RMS Cramer-Rao
standard deviation over the same sets, their ratio, the mean reported std. Then the
calibration time of ``ml`` for 450, 5,000 and 72,000 samples (one hour), all samples,
with peak memory. Prints a Markdown section for docs/benchmarks.md.

    .venv/bin/python -m bench.bench_ml [--quick] [--sets N] [--out FILE]
"""

from __future__ import annotations

import argparse
import datetime as dt
import sys
import time
import tracemalloc

import numpy as np

from calib import ml
from calib.observability import scaled_conditioning
from calib.model import default_model, parse_param_list
from calib.simulate import TABLE1_TRUTH, simulate

from .publish import machine

NAMES = parse_param_list("offsets,geometry")
CASES = {  # label -> (seconds simulated, samples used, how, outlier fraction)
    "450 spread": (600.0, 450, "spread", 0.0),
    "5,000": (250.0, 5000, "consecutive", 0.0),
    "5,000, 1 % outliers, soft_l1": (250.0, 5000, "consecutive", 0.01),
}


def _data(model, seconds: float, n: int, how: str, outliers: float, seed: int):
    """Counts, true orientations and truth; ``outliers``: that fraction of samples gets
    one channel replaced by a uniformly random count."""
    ses = simulate(model, seconds, truth=TABLE1_TRUTH, seed=seed)
    if how == "spread":
        idx = np.linspace(0, len(ses.counts) - 1, n).round().astype(int)
    else:
        idx = np.arange(n)
    counts = ses.counts[idx].copy()
    if outliers:
        rng = np.random.default_rng(seed)
        k = int(round(outliers * n))
        rows = rng.choice(n, k, replace=False)
        counts[rows, rng.integers(0, 4, k)] = rng.integers(0, model.counts_max + 1, k)
    return counts, ses.R_true[idx], ses.truth


def _paper():
    try:
        from calib.paper import fit_paper
    except ImportError:
        return None
    return fit_paper


def monte_carlo(sets: int, seed0: int, cases: list[str]) -> dict:
    model = default_model()
    fit_paper = _paper()
    out = {}
    for label in cases:
        secs, n, how, outliers = CASES[label]
        err = {"ml": [], "paper": []}
        rep = {"ml": [], "paper": []}
        fails = {"ml": 0, "paper": 0}
        crb_var, times = [], {"ml": [], "paper": []}
        for s in range(sets):
            counts, R, truth = _data(model, secs, n, how, outliers, seed0 + s)
            x_true = truth.vector(NAMES)
            crb_var.append(np.diag(ml.cramer_rao(truth, R, NAMES)))
            loss = "soft_l1" if outliers else "linear"
            methods = {"ml": lambda c: ml.fit_ml(c, model, NAMES, loss=loss)}
            if fit_paper is not None and not outliers:     # plain least squares only
                methods["paper"] = lambda c: fit_paper(c, model, NAMES)
            for name, fit in methods.items():
                t0 = time.perf_counter()
                res = fit(counts)
                times[name].append(time.perf_counter() - t0)
                if not res.success:
                    fails[name] += 1
                    continue
                err[name].append(res.x - x_true)
                rep[name].append(res.std)
            print(f"  {label}: set {s + 1}/{sets}", file=sys.stderr, end="\r")
        print(file=sys.stderr)
        crb = np.sqrt(np.mean(crb_var, axis=0))
        row = {"crb": crb, "fails": fails, "sets": sets,
               "time": {k: float(np.median(v)) for k, v in times.items() if v}}
        for name in ("ml", "paper"):
            if err[name]:
                e = np.array(err[name])
                row[name] = {"rms": np.sqrt(np.mean(e ** 2, axis=0)), "bias": e.mean(axis=0),
                             "reported": np.sqrt(np.mean(np.square(rep[name]), axis=0))}
        out[label] = row
    return out


def identifiability(seconds: tuple[float, ...] = (300.0, 3600.0)) -> str:
    """Markdown table: sigma_min, condition and Cramer-Rao std per parameter set.

    Gains among the parameters (docs/ml.md, "Gains as parameters"). One session of
    hand motion, Table-1 truth; the reduced Jacobian at the truth.
    """
    model = default_model()
    ses = simulate(model, max(seconds), truth=TABLE1_TRUTH, seed=3)
    truth = ses.truth
    lines = ["| parameters | seconds | sigma_min | condition | std d0 (mm) | std S (mm/V) |",
             "|---|---|---|---|---|---|"]
    for spec in ("offsets", "offsets,geometry", "offsets,gains", "offsets,geometry,gains",
                 "offsets,geometry,gains,k"):
        names = parse_param_list(spec)
        for secs in seconds:
            n = int(secs * model.rate_hz)
            std = np.sqrt(np.diag(ml.cramer_rao(truth, ses.R_true[:n], names)))
            smin, cond, _, _ = scaled_conditioning(
                ml.pose_jacobian(ses.counts[:n], truth, names)[:, 0])
            d0 = np.mean([s for nm, s in zip(names, std) if nm.startswith("d0")])
            s_ = [s for nm, s in zip(names, std) if nm.startswith("S")]
            lines.append(f"| {spec} | {secs:g} | {smin:.3g} | {cond:.3g} | {d0:.4f} | "
                         + (f"{np.mean(s_):.4f}" if s_ else "-") + " |")
    return "\n".join(lines) + "\n"


def timing(repeats: int) -> list[tuple[int, float, float, float, float, float]]:
    """``ml`` on all samples: (samples, best and median wall seconds, CPU seconds of the
    best run, peak traced MB, max error / std). The best of the repeats is the one least
    disturbed by other jobs on a shared machine."""
    model = default_model()
    rows = []
    for n, secs in ((450, 600.0), (5000, 250.0), (72000, 3600.0)):
        ses = simulate(model, secs, truth=TABLE1_TRUTH, seed=99)
        counts = ses.counts if n != 450 else ses.counts[
            np.linspace(0, len(ses.counts) - 1, 450).round().astype(int)]
        ts, cpu = [], []
        for _ in range(repeats):
            t0, c0 = time.perf_counter(), time.process_time()
            res = ml.fit_ml(counts, model, NAMES)
            ts.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
        tracemalloc.start()
        ml.fit_ml(counts, model, NAMES)
        peak = tracemalloc.get_traced_memory()[1] / 2 ** 20
        tracemalloc.stop()
        z = np.max(np.abs(res.x - ses.truth.vector(NAMES)) / res.std)
        best = int(np.argmin(ts))
        rows.append((n, ts[best], float(np.median(ts)), cpu[best], peak, float(z)))
    return rows


def report(mc: dict, tm: list, quick: bool) -> str:
    lines = ["## Maximum-likelihood calibration", "",
             f"`bench/bench_ml.py{' --quick' if quick else ''}`, "
             f"{dt.datetime.now(dt.timezone.utc):%Y-%m-%d %H:%M} UTC, {machine()}.", "",
             "Table-1 truth, `offsets,geometry`, every fit started from the blueprint. "
             "\"450 spread\": 450 samples evenly spaced over a 10-minute simulated "
             "session (the paper's 450 poses were spread over the workspace; 450 "
             "consecutive samples at 20 Hz barely move). \"5,000\": 250 s of consecutive "
             "samples. CRB: the Cramer-Rao standard deviation, RMS over the same data "
             "sets. ratio = RMS error / CRB. Errors in mm. With outliers: 1 % of the "
             "samples have one channel replaced by a random count; `ml` with "
             "`loss=\"soft_l1\"` (then rejection beyond 5 sigma), the paper's method "
             "has no robust loss.", ""]
    for label, row in mc.items():
        has_paper = "paper" in row
        lines.append(f"### {label} ({row['sets']} data sets; failed fits: ml "
                     f"{row['fails']['ml']}" + (f", paper {row['fails']['paper']}"
                                               if has_paper else "") + ")")
        lines.append("")
        head = "| parameter | CRB std | ml RMS | ml ratio | ml bias | ml reported std |"
        sep = "|---|---|---|---|---|---|"
        if has_paper:
            head += " paper RMS | paper ratio | paper bias |"
            sep += "---|---|---|"
        lines += [head, sep]
        for j, n in enumerate(NAMES):
            mlr = row["ml"]
            cells = [n, f"{row['crb'][j]:.4f}", f"{mlr['rms'][j]:.4f}",
                     f"{mlr['rms'][j] / row['crb'][j]:.2f}", f"{mlr['bias'][j]:+.4f}",
                     f"{mlr['reported'][j]:.4f}"]
            if has_paper:
                p = row["paper"]
                cells += [f"{p['rms'][j]:.4f}", f"{p['rms'][j] / row['crb'][j]:.2f}",
                          f"{p['bias'][j]:+.4f}"]
            lines.append("| " + " | ".join(cells) + " |")
        t = row["time"]
        lines += ["", "Median time per fit: " + ", ".join(f"{k} {v:.2f} s" for k, v in t.items())
                  + ".", ""]
    if tm:
        lines += ["### Calibration time, `ml`, all samples", "",
                  "| samples | wall time, best / median | CPU time (best run) | peak traced "
                  "memory | max abs error / reported std |", "|---|---|---|---|---|"]
        for n, t, tmed, c, peak, z in tm:
            lines.append(f"| {n:,} | {t:.2f} s / {tmed:.2f} s | {c:.2f} s | {peak:.0f} MB | "
                         f"{z:.2f} |")
        lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="10 data sets, one timing run")
    ap.add_argument("--sets", type=int, default=100)
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--only", choices=("mc", "timing", "identifiability"),
                    help="run one part only")
    ap.add_argument("--case", action="append", choices=list(CASES),
                    help="Monte Carlo case (repeatable; default all)")
    ap.add_argument("--out", help="also write the section to this file")
    args = ap.parse_args(argv)
    sets = 10 if args.quick else args.sets
    if args.only == "identifiability":
        print(identifiability())
        return 0
    mc = monte_carlo(sets, args.seed, args.case or list(CASES)) if args.only != "timing" else {}
    tm = timing(1 if args.quick else 5) if args.only != "mc" else []
    text = report(mc, tm, args.quick)
    print(text)
    if args.out:
        with open(args.out, "w", encoding="utf-8") as fh:
            fh.write(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
