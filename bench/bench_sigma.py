"""Is the reported 1-sigma honest? z-scores of every fitted parameter over many seeds.

Run ``.venv/bin/python -m bench.bench_sigma`` (60 seeds per case, about 20 minutes)
or ``--seeds 5``; ``--cases`` picks cases by number; ``--write-docs`` replaces the
"## Honesty of the reported 1-sigma" section of docs/benchmarks.md with the results.

The issue's case on the simulator: LVDT 3 replaced (true ``d03`` = 100.7 mm where the
blueprint says 97.0, true ``S3`` = 3.731 mm/V), the model otherwise exact, the fit
started from the blueprint, ``replaced=3`` (all four offsets fitted). Per case and
seed, ``z = (estimate - truth) / sigma`` of every fitted parameter, ``sigma`` the
1-sigma :func:`calib.recalibrate` reports (its ``Decision.std``; for a refused fit
the estimator's own, which is what the refusal quoted). An honest sigma gives z of
standard deviation 1 and about 0.27 % beyond 3. The cases:

1. offline, 40 s of the simulator's random hand motion, ``S3`` given (defaults:
   robust first pass, then plain ML);
2. the same with ``loss="linear"`` (plain ML on every sample, where the std should
   be the Cramer-Rao bound);
3. offline, 300 s, ``S3`` given;
4. offline, 40 s, ``S3`` not given (fitted: the replaced LVDT's gain);
5. live, ``S3`` given: the worker's loop (:mod:`daq.daemon.calworker`) offline -- a
   :class:`calib.guide.PoseGuide` fed 0.25 s batches of the 20 Hz stream, a decision
   on its kept poses once every predicted 1-sigma reaches 0.05 mm, again
   :data:`daq.daemon.calworker.RETRY_S` later after re-linearising when the fit's own 1-sigma
   is still above it, the last at 300 s;
6. live, ``S3`` fitted (the guide keeps at most 1200 poses, so this one selects);
7. case 1 with the A/D noise correlated in time (``noise_corr=0.8``: an AR(1) of the
   same rms, as a low-pass filter in the signal conditioning gives), where the
   1-sigma for independent residuals is about 2.5 times too small.
8. the motion of the demo's seed 7 (whose live job put d01 at -3.3 sigma and d04 at
   +3.0) with fresh noise per seed: whether that outlier is the motion's or the draw's.

Next to the z-scores, the suspects' numbers: the mean reported std over the
Cramer-Rao bound at the true orientations of the poses fitted (the linearisation),
the reduced chi-square (the noise scale), the residuals' autocorrelation at lags 1
and 1-5 in capture order (noise correlated in time; white noise gives 0 with a
spread of ``1/sqrt(N)``), and the mean z (bias: selection or model error). The
Mahalanobis statistic ``z^T C^-1 z`` (full covariance) summed over seeds is chi2 with
(parameters x seeds) degrees of freedom for an honest covariance. The last column
is the std of z had the covariance assumed independent residuals (``(J^T J)^-1``,
before :func:`calib.ml.serial_covariance`): it differs only where that correction
fired.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as dt
import sys
import time
from typing import Any, Callable

import numpy as np
from scipy import special

from calib.decision import Decision, fitted_params, recalibrate
from calib.guide import DEFAULT_CAPACITY, DEFAULT_TARGET_MM, PoseGuide
from calib.ml import cramer_rao
from calib.model import ShoulderModel, default_model
from calib.sensors import volts_from_lengths, volts_to_counts
from calib.simulate import SimulatedShoulder
from daq.daemon.calworker import RETRY_S

from .publish import machine, publish

SECTION = "## Honesty of the reported 1-sigma"
TRUTH = {"d03": 100.7, "S3": 3.731}
REPLACED = 3
RATE = 20.0
BATCH = 5                        # 0.25 s at 20 Hz, as the daemon forwards them
DURATION_S = 300.0               # the live job's default --duration


@dataclasses.dataclass(frozen=True)
class Outcome:
    """One seed's fit: z per fitted parameter and the suspects' numbers."""

    names: tuple[str, ...]
    z: np.ndarray                 # (n,)
    z_independent: np.ndarray     # (n,) with the 1-sigma for independent residuals
    serial_applied: bool          # the serial-correlation test fired
    mahalanobis: float            # z^T C^-1 z with the reported covariance
    std_over_crb: np.ndarray      # (n,)
    reduced_chi2: float
    acf1: float                   # residual autocorrelation at lag 1, capture order
    acf1_5: float                 # mean over lags 1-5
    poses: int
    seconds: float
    accepted: bool


def _acf(e: np.ndarray, lags: int) -> np.ndarray:
    e = e - e.mean()
    den = float(np.dot(e, e))
    return np.array([float(np.dot(e[:-k], e[k:])) / den for k in range(1, lags + 1)])


def outcome(d: Decision, truth: ShoulderModel, R_true: np.ndarray, seconds: float
            ) -> Outcome | None:
    """z-scores of a decision against the truth; ``R_true`` the true orientations of the
    counts given to :func:`recalibrate` (None when no fit was made)."""
    res = d.result
    if res is None or not res.success:
        return None
    names = res.names
    cov = d.covariance             # the estimator's own when refused (no scaling then)
    std = np.sqrt(np.diag(cov))
    err = np.array([res.model.values[n] - truth.values[n] for n in names])
    rows = np.asarray(d.rows_used, dtype=int)
    crb = np.sqrt(np.diag(cramer_rao(truth, R_true[rows], names)))
    chi2 = res.diagnostics.chi2
    e = np.asarray(res.residuals) if res.residuals is not None else np.zeros(0)
    acf = _acf(e, 5) if len(e) > 10 else np.full(5, np.nan)
    serial = res.diagnostics.serial
    inflation = np.asarray(serial.inflation) if serial is not None else np.ones(len(names))
    return Outcome(names=names, z=err / std, z_independent=err * inflation / std,
                   serial_applied=bool(serial is not None and serial.significant),
                   mahalanobis=float(err @ np.linalg.solve(cov, err)),
                   std_over_crb=std / crb,
                   reduced_chi2=float(chi2.reduced) if chi2 is not None else float("nan"),
                   acf1=float(acf[0]), acf1_5=float(np.mean(acf)), poses=len(rows),
                   seconds=seconds, accepted=d.accepted)


def offline(seconds: float, gains: dict[str, float] | None, loss: str | None = None,
            noise_corr: float = 0.0) -> Callable[[int], Outcome | None]:
    """A recorded session of ``seconds`` recalibrated as ``daqctl recalibrate --from``."""
    def run(seed: int) -> Outcome | None:
        model = default_model()
        sim = SimulatedShoulder(model.with_values(TRUTH), seed=seed, noise_corr=noise_corr)
        s = sim.take(int(round(seconds * RATE)))
        d = recalibrate(s.counts, model, "offsets", replaced=REPLACED, gains=gains,
                        loss=loss)
        return outcome(d, sim.truth, s.R_true, seconds)
    return run


def fixed_motion(motion_seed: int, seconds: float, gains: dict[str, float] | None
                 ) -> Callable[[int], Outcome | None]:
    """The motion of ``motion_seed``'s first ``seconds`` every time, fresh A/D noise per
    seed: is one motion's outlier the estimator's or the noise draw's?"""
    def run(seed: int) -> Outcome | None:
        model = default_model()
        sim = SimulatedShoulder(model.with_values(TRUTH), seed=motion_seed)
        s = sim.take(int(round(seconds * RATE)))
        rng = np.random.default_rng(np.random.SeedSequence([seed, 0xA0]))
        volts = volts_from_lengths(s.lengths_mm, sim.truth) + rng.normal(
            0.0, sim.noise_V_rms, s.lengths_mm.shape)
        d = recalibrate(volts_to_counts(volts, sim.truth), model, "offsets",
                        replaced=REPLACED, gains=gains)
        return outcome(d, sim.truth, s.R_true, seconds)
    return run


def live(gains: dict[str, float] | None) -> Callable[[int], Outcome | None]:
    """The calibration worker's loop (daq/daemon/calworker.py) on the simulated stream."""
    def run(seed: int) -> Outcome | None:
        model = default_model()
        sim = SimulatedShoulder(model.with_values(TRUTH), seed=seed)
        start = model.with_values(gains) if gains else model
        names = fitted_params("offsets", REPLACED, gains)
        guide = PoseGuide(start, names, target_mm=DEFAULT_TARGET_MM,
                          capacity=DEFAULT_CAPACITY)
        R_parts: list[np.ndarray] = []
        n, next_decision_s = 0, 0.0
        d: Decision | None = None
        while True:
            s = sim.take(BATCH)
            R_parts.append(s.R_true)
            guide.add(s.counts, index=np.arange(n, n + BATCH))
            n += BATCH
            elapsed = n / RATE
            final = elapsed >= DURATION_S
            if not ((guide.state().done and elapsed >= next_decision_s) or final):
                continue
            index = guide.kept_index
            d = recalibrate(guide.kept_counts, model, "offsets", gains=gains,
                            replaced=REPLACED)
            reached = d.accepted and all(d.std[k] <= t for k, t in zip(names, guide.targets))
            if reached or final or not d.accepted:
                break
            guide.relinearize(start.with_values({k: d.parameters[k] for k in names}),
                              d.sigma_over_bound)
            next_decision_s = elapsed + RETRY_S
        R_kept = np.concatenate(R_parts)[index]
        return outcome(d, sim.truth, R_kept, n / RATE)
    return run


CASES: dict[int, tuple[str, Callable[[int], Outcome | None]]] = {
    1: ("offline 40 s, S3 given", offline(40.0, {"S3": TRUTH["S3"]})),
    2: ("offline 40 s, S3 given, plain ML (loss linear)",
        offline(40.0, {"S3": TRUTH["S3"]}, loss="linear")),
    3: ("offline 300 s, S3 given", offline(300.0, {"S3": TRUTH["S3"]})),
    4: ("offline 40 s, S3 fitted", offline(40.0, None)),
    5: ("live (guide + worker loop), S3 given", live({"S3": TRUTH["S3"]})),
    6: ("live (guide + worker loop), S3 fitted", live(None)),
    7: ("offline 40 s, S3 given, noise correlated in time (AR(1), 0.8 from sample to sample)",
        offline(40.0, {"S3": TRUTH["S3"]}, noise_corr=0.8)),
    8: ("the demo's motion (seed 7, the 47 s case 5's worker loop decided on), fresh noise per seed",
        fixed_motion(7, 47.0, {"S3": TRUTH["S3"]})),
}


def summarise(runs: list[Outcome]) -> dict[str, Any]:
    """Per parameter: std, mean and RMS of z, fraction beyond 3, std/CRB; and the pooled
    numbers."""
    Z = np.array([r.z for r in runs])
    names = runs[0].names
    m = len(runs)
    total = float(sum(r.mahalanobis for r in runs))
    dof = Z.size
    # two-sided p-value of the summed Mahalanobis statistic against chi2(dof)
    upper = float(special.chdtrc(dof, total))
    p = min(1.0, 2.0 * min(upper, 1.0 - upper))
    corr = np.corrcoef(Z.T) if m > 2 else np.full((len(names),) * 2, np.nan)
    return {
        "names": names, "seeds": m, "accepted": sum(r.accepted for r in runs),
        "std_z": Z.std(axis=0, ddof=1) if m > 1 else np.full(len(names), np.nan),
        "std_z_independent": (np.array([r.z_independent for r in runs]).std(axis=0, ddof=1)
                              if m > 1 else np.full(len(names), np.nan)),
        "serial_applied": sum(r.serial_applied for r in runs),
        "mean_z": Z.mean(axis=0), "beyond3": np.mean(np.abs(Z) > 3.0, axis=0),
        "std_over_crb": np.mean([r.std_over_crb for r in runs], axis=0),
        "mahalanobis": total, "dof": dof, "p": p,
        "reduced_chi2": float(np.nanmean([r.reduced_chi2 for r in runs])),
        "acf1": float(np.nanmean([r.acf1 for r in runs])),
        "acf1_spread": float(np.nanstd([r.acf1 for r in runs])),
        "acf1_5": float(np.nanmean([r.acf1_5 for r in runs])),
        "poses": float(np.median([r.poses for r in runs])),
        "seconds": float(np.median([r.seconds for r in runs])),
        "corr_d01_d04": float(corr[names.index("d01"), names.index("d04")]),
        "max_abs_z": float(np.max(np.abs(Z))),
    }


def run_case(case: int, seeds: int, first_seed: int = 0) -> tuple[dict[str, Any], int]:
    """The summary of ``seeds`` seeds of a case, and how many gave no fit."""
    _, fn = CASES[case]
    runs: list[Outcome] = []
    missing = 0
    for seed in range(first_seed, first_seed + seeds):
        o = fn(seed)
        if o is None:
            missing += 1
        else:
            runs.append(o)
    return summarise(runs), missing


def render(results: list[tuple[int, dict[str, Any], int]], seeds: int, took: float) -> str:
    now = dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    band = 1.96 / np.sqrt(2.0 * max(seeds - 1, 1))
    lines = [SECTION, "",
             f"`bench/bench_sigma.py --seeds {seeds}`, {now}, {machine()}; {took:.0f} s, "
             "the machine shared with other work.", "",
             "LVDT 3 replaced on the simulator (true d03 = 100.7 mm, S3 = 3.731 mm/V, the "
             "model otherwise exact), all four offsets fitted with `replaced=3` from the "
             "blueprint, seeds 0.. per case. z = (estimate - truth) / reported 1-sigma; "
             "honest: std of z 1 (95 % band for this many seeds "
             f"{1 - band:.2f}-{1 + band:.2f}), 0.27 % beyond 3. std/CRB: the reported "
             "1-sigma over the Cramer-Rao bound at the true orientations of the poses "
             "fitted. Mahalanobis: the sum over seeds of z^T C^-1 z (reported covariance), "
             "chi2 with parameters x seeds degrees of freedom, and its two-sided p-value. "
             "acf: the fit residuals' autocorrelation (capture order) at lag 1 and the "
             "mean over lags 1-5.", ""]
    for case, s, missing in results:
        name = CASES[case][0]
        lines += [f"### {case}. {name}", "",
                  f"{s['seeds']} fits ({s['accepted']} accepted"
                  + (f", {missing} without a fit" if missing else "")
                  + f"), median {s['poses']:.0f} poses over {s['seconds']:.0f} s; "
                  f"Mahalanobis {s['mahalanobis']:.0f} for {s['dof']} (p = {s['p']:.2f}); "
                  f"reduced chi-square {s['reduced_chi2']:.3f}; acf lag 1 "
                  f"{s['acf1']:+.3f} (spread {s['acf1_spread']:.3f}), lags 1-5 "
                  f"{s['acf1_5']:+.3f}; serial-correlation correction applied in "
                  f"{s['serial_applied']} of {s['seeds']}; corr(z d01, z d04) "
                  f"{s['corr_d01_d04']:+.2f}; largest |z| {s['max_abs_z']:.2f}.", "",
                  "| parameter | std of z | mean z | beyond 3 sigma | std/CRB | std of z, "
                  "independent-residual sigma |",
                  "|---|---:|---:|---:|---:|---:|"]
        for j, n in enumerate(s["names"]):
            lines.append(f"| {n} | {s['std_z'][j]:.2f} | {s['mean_z'][j]:+.2f} | "
                         f"{100 * s['beyond3'][j]:.1f} % | {s['std_over_crb'][j]:.3f} | "
                         f"{s['std_z_independent'][j]:.2f} |")
        lines.append("")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=60)
    ap.add_argument("--cases", default=",".join(map(str, CASES)),
                    help="case numbers, comma-separated (default all)")
    ap.add_argument("--write-docs", action="store_true")
    args = ap.parse_args()
    cases = [int(c) for c in args.cases.split(",")]
    t0 = time.perf_counter()
    results = []
    for case in cases:
        s, missing = run_case(case, args.seeds)
        results.append((case, s, missing))
        print(f"{case}. {CASES[case][0]}: std z {np.round(s['std_z'], 2)}, mean z "
              f"{np.round(s['mean_z'], 2)}, p {s['p']:.2f}, {time.perf_counter() - t0:.0f} s",
              flush=True)
    text = render(results, args.seeds, time.perf_counter() - t0)
    publish(SECTION, text.splitlines(), args.write_docs)
    return 0


if __name__ == "__main__":
    sys.exit(main())
