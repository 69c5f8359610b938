"""Benchmarks of the paper's estimator and of pose selection.

Run ``.venv/bin/python -m bench.bench_calibration`` (a few minutes) or with
``--quick`` (under a minute, few repetitions); ``--write-docs`` replaces the
"## Calibration and pose selection" section of docs/benchmarks.md with the results.

1. Time: the paper's fit (offsets + geometry, every sample, from the blueprint) on
   450, 5,000 and 20,000 samples; pose selection of 50 poses from 450, 5,000 and
   20,000 candidates (Jacobian blocks and search separately), with the sigma_min and
   condition reached against the best of 1,000 random subsets.
2. Honesty: the issue's case (Table-1 truth, 450 samples spread over 7.5 minutes,
   ``method="paper"``, ``poses="all"``) repeated on independent simulated data sets:
   empirical spread against the mean reported std, bias, and how often the truth is
   within 2 and 3 reported sigma.
3. Errors in variables: the same true poses (5,000 spread samples) with fresh noise,
   at 40 and 80 mV: the paper's bias, which grows with the square of the noise and
   does not shrink with more samples.
4. The sub-chain margin below which poses are excluded (``min_margin``): honesty,
   accuracy and poses kept, at 450 and 5,000 samples.
5. Convergence: offsets started up to 5, 10 and 20 mm off the truth (uniform, every
   LVDT), geometry at the blueprint: how often the fit succeeds and lands within 4
   reported sigma of the truth.
"""

from __future__ import annotations

import argparse
import datetime as dt
import time

import numpy as np

from calib import estimate, paper
from calib.model import default_model, parse_param_list
from calib.poses import select_poses, subset_observability
from calib.sensors import volts_from_lengths, volts_to_counts
from calib.simulate import TABLE1_TRUTH, simulate

from .publish import machine, write_section

SECTION = "## Calibration and pose selection"
OG = parse_param_list("offsets,geometry")
TRUTH = np.array([TABLE1_TRUTH[n] for n in OG])


def best_time(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def spread(n: int, seed: int) -> np.ndarray:
    """n samples spread over the workspace: every k-th of a 20 Hz session."""
    step = 20 if n <= 1000 else 4 if n <= 5000 else 1
    s = simulate(default_model(), n * step / 20.0, truth=TABLE1_TRUTH, seed=seed)
    return s.counts[::step][:n]


def timing(quick: bool) -> list[str]:
    model = default_model()
    rows = ["| N | paper fit, every sample | poses used | pose Jacobian | selection of 50 "
            "| sigma_min (selected / best of 1,000 random / all) | condition (selected) "
            "| exchanges |",
            "|---|---|---|---|---|---|---|---|"]
    rng = np.random.default_rng(0)
    for n in (450, 5000, 20000):
        counts = spread(n, seed=7)
        repeat = 1 if quick or n > 5000 else 3
        res = {}
        t_fit = best_time(lambda: res.setdefault("r", paper.fit_paper(counts, model, OG)), repeat)
        r = res["r"]
        t_jac = best_time(lambda: res.setdefault("J", paper.pose_jacobian(counts, model, OG)),
                          repeat)
        J = res["J"]
        t_sel = best_time(lambda: res.setdefault("s", select_poses(J, 50)), repeat)
        sel = res["s"]
        subsets = np.array([rng.choice(n, 50, replace=False) for _ in range(1000)])
        random_best = subset_observability(J, subsets)[0].max()
        every = subset_observability(J, np.arange(n)[None])[0][0]
        rows.append(f"| {n:,} | {t_fit:.2f} s ({r.iterations} it, {r.message.split(':')[0]}) "
                    f"| {r.poses_used:,} | {t_jac:.2f} s | {t_sel:.2f} s "
                    f"| {sel.sigma_min:.3f} / {random_best:.3f} / {every:.3f} "
                    f"| {sel.condition:.1f} | {sel.exchanges} |")
        print(rows[-1], flush=True)
    return rows


def honesty(reps: int) -> tuple[list[str], dict]:
    model = default_model()
    est, std, used = [], [], []
    for k in range(reps):
        r = estimate.fit(spread(450, 5000 + k), model, OG, method="paper", poses="all")
        est.append(r.x)
        std.append(r.std)
        used.append(r.poses_used)
    est, std = np.array(est), np.array(std)
    z = np.abs(est - TRUTH) / std
    bias = est.mean(axis=0) - TRUTH
    se = est.std(axis=0, ddof=1) / np.sqrt(reps)
    ratio = est.std(axis=0, ddof=1) / std.mean(axis=0)
    rows = ["| parameter | truth | bias (± s.e.) | mean reported std | empirical spread "
            "| spread / std | within 2 sigma | within 3 sigma |",
            "|---|---|---|---|---|---|---|---|"]
    for i, n in enumerate(OG):
        rows.append(f"| {n} | {TRUTH[i]:.1f} | {bias[i]:+.3f} (± {se[i]:.3f}) "
                    f"| {std[:, i].mean():.3f} | {est[:, i].std(ddof=1):.3f} | {ratio[i]:.2f} "
                    f"| {np.mean(z[:, i] < 2):.0%} | {np.mean(z[:, i] < 3):.0%} |")
    summary = {"reps": reps, "ratio_min": ratio.min(), "ratio_max": ratio.max(),
               "poses_used": float(np.mean(used))}
    print("\n".join(rows), flush=True)
    return rows, summary


def honesty_selected(reps: int) -> list[str]:
    """The paper's own procedure: the method's default, 50 selected poses of 450."""
    model = default_model()
    est, std = [], []
    for k in range(reps):
        r = estimate.fit(spread(450, 6000 + k), model, OG, method="paper")
        est.append(r.x)
        std.append(r.std)
    est, std = np.array(est), np.array(std)
    z = np.abs(est - TRUTH) / std
    ratio = est.std(axis=0, ddof=1) / std.mean(axis=0)
    rms = np.sqrt(np.mean((est - TRUTH) ** 2, axis=0))
    rows = ["| parameter | RMS error | mean reported std | spread / std | within 2 sigma "
            "| within 3 sigma |", "|---|---|---|---|---|---|"]
    for i, n in enumerate(OG):
        rows.append(f"| {n} | {rms[i]:.3f} | {std[:, i].mean():.3f} | {ratio[i]:.2f} "
                    f"| {np.mean(z[:, i] < 2):.0%} | {np.mean(z[:, i] < 3):.0%} |")
    print("\n".join(rows), flush=True)
    return rows


def eiv_bias(reps: int) -> list[str]:
    """Fixed true poses, fresh noise: bias vs noise level and vs sample count."""
    model = default_model()
    truth = model.with_values(TABLE1_TRUTH)
    s = simulate(model, 5000 * 4 / 20.0, truth=TABLE1_TRUTH, seed=77)
    d_all = s.lengths_mm[::4][:5000]
    rows = ["| samples | noise | mean bias, per parameter (d01 d02 d03 d04 A1x A2x A2y) "
            "| mean reported std | max abs bias / std |",
            "|---|---|---|---|---|"]
    rng = np.random.default_rng(3)
    for n in (450, 5000):
        d = d_all[:: len(d_all) // n][:n]
        for noise in (0.040, 0.080):
            est, std = [], []
            for _ in range(reps):
                v = volts_from_lengths(d, truth) + rng.normal(0.0, noise, d.shape)
                m = model if noise == model.noise_V_rms else _with_noise(model, noise)
                r = paper.fit_paper(volts_to_counts(v, truth), m, OG)
                est.append(r.x)
                std.append(r.std)
            est, std = np.array(est), np.array(std)
            bias = est.mean(axis=0) - TRUTH
            rows.append(f"| {n:,} | {noise * 1000:.0f} mV | "
                        + " ".join(f"{b:+.3f}" for b in bias)
                        + f" | {std.mean():.3f} | {np.max(np.abs(bias) / std.mean(axis=0)):.2f} |")
            print(rows[-1], flush=True)
    return rows


def _with_noise(model, noise):
    import dataclasses
    return dataclasses.replace(model, noise_V_rms=noise)


def margins(reps: int) -> list[str]:
    model = default_model()
    rows = ["| samples | min_margin | poses kept | spread / std (min-max over parameters) "
            "| RMS error, mean over parameters | mean reported std | max abs bias / std |",
            "|---|---|---|---|---|---|---|"]
    for n, count in ((450, reps), (5000, max(reps // 4, 5))):
        sessions = [spread(n, 9000 + k) for k in range(count)]
        for mm in (0.001, 0.05, 0.1, 0.15, 0.2, 0.3):
            est, std, used = [], [], []
            for c in sessions:
                r = paper.fit_paper(c, model, OG, min_margin=mm)
                est.append(r.x)
                std.append(r.std)
                used.append(r.poses_used)
            est, std = np.array(est), np.array(std)
            ratio = est.std(axis=0, ddof=1) / std.mean(axis=0)
            rms = np.sqrt(np.mean((est - TRUTH) ** 2, axis=0)).mean()
            bias = np.abs(est.mean(axis=0) - TRUTH) / std.mean(axis=0)
            rows.append(f"| {n:,} ({count} sets) | {mm:g} | {np.mean(used):.0f} "
                        f"| {ratio.min():.2f}-{ratio.max():.2f} | {rms:.3f} mm "
                        f"| {std.mean():.3f} mm | {bias.max():.2f} |")
            print(rows[-1], flush=True)
    return rows


def convergence(starts: int) -> list[str]:
    model = default_model()
    sets = [spread(450, 4000 + k) for k in range(2)]
    rows = ["| offset error at the start | converged | within 4 sigma of the truth "
            "| iterations (median, max) | failures |", "|---|---|---|---|---|"]
    rng = np.random.default_rng(11)
    for err in (5.0, 10.0, 20.0):
        ok, near, its, fails = 0, 0, [], {}
        for k in range(starts):
            counts = sets[k % len(sets)]
            start = model.with_values({n: TABLE1_TRUTH[n] + rng.uniform(-err, err)
                                       for n in OG[:4]})
            r = paper.fit_paper(counts, start, OG)
            ok += r.success
            near += bool(r.success and np.all(np.abs(r.x - TRUTH) < 4 * r.std))
            its.append(r.iterations)
            if not r.success:
                key = r.message.split(":")[0]
                fails[key] = fails.get(key, 0) + 1
        why = ", ".join(f"{v} {k}" for k, v in fails.items()) or "none"
        rows.append(f"| +-{err:g} mm | {ok}/{starts} | {near}/{starts} "
                    f"| {int(np.median(its))}, {max(its)} | {why} |")
        print(rows[-1], flush=True)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="few repetitions (under a minute)")
    ap.add_argument("--write-docs", action="store_true",
                    help=f"replace the '{SECTION}' section of docs/benchmarks.md")
    args = ap.parse_args()
    reps_honest, reps_bias, reps_margin, starts = ((20, 8, 10, 6) if args.quick
                                                   else (200, 60, 100, 40))
    t0 = time.time()
    t_rows = timing(args.quick)
    h_rows, h = honesty(reps_honest)
    s_rows = honesty_selected(reps_honest // 2)
    b_rows = eiv_bias(reps_bias)
    m_rows = margins(reps_margin)
    c_rows = convergence(starts)
    when = dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    text = "\n".join([
        SECTION, "",
        f"`bench/bench_calibration.py{' --quick' if args.quick else ''}`, {when}, "
        f"{machine()} (shared with other jobs; times are the best of a few runs). "
        f"Total run {time.time() - t0:.0f} s.", "",
        "### Time against N (paper's method, offsets + geometry, from the blueprint)", "",
        "Samples spread over the workspace (every 20th, 4th or every sample of a 20 Hz "
        "session). The fit uses every sample; pose selection picks 50 "
        "(`select_poses`, greedy start + exchange) from the N candidates, with the "
        "paper's Jacobian at the blueprint. sigma_min is that of the column-scaled "
        "Jacobian (eq. 12); a pose subset can beat all N poses on it because sigma_min "
        "grows with the number of rows only through the scaling.", "",
        *t_rows, "",
        f"### Honesty of the reported std ({h['reps']} simulated data sets)", "",
        "Table-1 truth, 450 samples spread over 7.5 minutes, `fit(..., method='paper', "
        f"poses='all')` from the blueprint; on average {h['poses_used']:.0f} poses kept "
        "(the rest have a nearly singular sub-chain). The std is the sandwich covariance "
        "with the per-pose residual covariance from the sensor noise "
        "(docs/estimators.md).", "",
        *h_rows, "",
        f"The paper's own procedure, `fit(..., method='paper')` with its default of 50 "
        f"poses selected from the 450 ({reps_honest // 2} data sets):", "",
        *s_rows, "",
        "### Errors in variables: the paper's bias", "",
        f"The same true poses with fresh noise ({reps_bias} repetitions per row; the "
        "model's noise set to the simulated one). The bias does not shrink as the "
        "samples grow while the std does, so at 5,000 samples it exceeds the std; there, "
        "where it is measured well, twice the noise gives about four times the bias "
        "(second order in the noise). At 450 samples the bias is within its own "
        "Monte-Carlo error of about std / 8.", "",
        *b_rows, "",
        "### Excluding nearly singular sub-chains (`min_margin`, default "
        f"{paper.MIN_MARGIN:g})", "",
        *m_rows, "",
        f"### Convergence from wrong offsets ({starts} starts per row, 450 samples)", "",
        "A failure is reported as such (status and message), never as a converged fit.",
        "",
        *c_rows, "",
    ])
    print(text)
    if args.write_docs:
        write_section(SECTION, text)


if __name__ == "__main__":
    main()
