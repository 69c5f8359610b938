"""The gates of calib.recalibrate on random bad sessions: does a wrong calibration get in?

Run ``.venv/bin/python -m bench.bench_gates`` (about ten minutes; ``--seeds N`` per
kind, default 20) or ``--quick`` (5 seeds); ``--write-docs`` replaces the
"## Recalibration gates" section of docs/benchmarks.md with the results.

Every seed draws a new session of each kind, with the replaced LVDT, its offset and
the size of the defect drawn at random:

- ``short``: 1.5 to 8 s of motion;
- ``little motion``: 60 s with tilt and swivel limited to 3 to 12 degrees;
- ``wild samples``: 60 s, 0.5 to 2 % of samples with one channel at a random count;
- ``gain off, not given``: 60 s, the new LVDT's gain 0.3 to 1 % off, offsets fitted;
- ``gain off, --replaced``: the same with ``replaced=N`` (its gain fitted too);
- ``gain typo``: 60 s, the bench gain given ten times too large or small;
- ``good``: 60 s of motion with a replaced offset.

A *wrong acceptance* is an accepted calibration with a fitted parameter more than
4 reported sigma from the truth, or a 1-sigma above the ``--max-sigma`` limit. The
report counts accepted, refused (by gate) and wrong acceptances per kind, and
whether each refusal named an LVDT or a gain.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import datetime as dt
import sys
import time
from typing import Callable

import numpy as np

from calib.decision import Decision, recalibrate
from calib.gates import SigmaLimits
from calib.model import ShoulderModel, default_model
from calib.simulate import SimulatedShoulder

from .publish import machine, write_section

SECTION = "## Recalibration gates"
RATE = 20.0


@dataclasses.dataclass(frozen=True)
class Case:
    """One session and how to recalibrate from it."""

    counts: np.ndarray
    truth: dict[str, float]
    gains: dict[str, float] | None = None
    replaced: int | None = None


def _replacement(model: ShoulderModel, rng: np.random.Generator) -> tuple[int, dict[str, float]]:
    n = int(rng.integers(1, 5))
    return n, {f"d0{n}": model.values[f"d0{n}"] + float(rng.uniform(-5.0, 5.0))}


def _session(model: ShoulderModel, truth: dict[str, float], seconds: float, seed: int,
             limit_deg: float | None = None) -> np.ndarray:
    true = model.with_values(truth)
    if limit_deg is not None:
        true = dataclasses.replace(true, tilt_max_deg=limit_deg, swivel_max_deg=limit_deg)
    return SimulatedShoulder(true, seed=seed).take(int(round(seconds * RATE))).counts


def short(model: ShoulderModel, rng: np.random.Generator, seed: int) -> Case:
    _, truth = _replacement(model, rng)
    return Case(_session(model, truth, float(rng.uniform(1.5, 8.0)), seed), truth)


def little(model: ShoulderModel, rng: np.random.Generator, seed: int) -> Case:
    _, truth = _replacement(model, rng)
    return Case(_session(model, truth, 60.0, seed, float(rng.uniform(3.0, 12.0))), truth)


def wild(model: ShoulderModel, rng: np.random.Generator, seed: int) -> Case:
    _, truth = _replacement(model, rng)
    c = _session(model, truth, 60.0, seed).copy()
    k = rng.choice(len(c), int(len(c) * rng.uniform(0.005, 0.02)), replace=False)
    c[k, int(rng.integers(0, 4))] = rng.integers(1, model.counts_max, len(k))
    return Case(c, truth)


def _gain_off(model: ShoulderModel, rng: np.random.Generator, seed: int) -> tuple[Case, int]:
    n, truth = _replacement(model, rng)
    sign = 1.0 if rng.random() < 0.5 else -1.0
    truth[f"S{n}"] = model.values[f"S{n}"] * (1.0 + sign * float(rng.uniform(0.003, 0.01)))
    return Case(_session(model, truth, 60.0, seed), truth), n


def gain_not_given(model: ShoulderModel, rng: np.random.Generator, seed: int) -> Case:
    return _gain_off(model, rng, seed)[0]


def gain_replaced(model: ShoulderModel, rng: np.random.Generator, seed: int) -> Case:
    case, n = _gain_off(model, rng, seed)
    return dataclasses.replace(case, replaced=n)


def typo(model: ShoulderModel, rng: np.random.Generator, seed: int) -> Case:
    n, truth = _replacement(model, rng)
    gain = model.values[f"S{n}"] * (1.0 + float(rng.uniform(-0.01, 0.01)))
    truth[f"S{n}"] = gain
    wrong = gain * (10.0 if rng.random() < 0.5 else 0.1)
    return Case(_session(model, truth, 60.0, seed), truth, gains={f"S{n}": round(wrong, 3)})


def good(model: ShoulderModel, rng: np.random.Generator, seed: int) -> Case:
    _, truth = _replacement(model, rng)
    return Case(_session(model, truth, 60.0, seed), truth)


KINDS: dict[str, Callable[[ShoulderModel, np.random.Generator, int], Case]] = {
    "short (1.5-8 s)": short,
    "little motion (3-12 deg)": little,
    "wild samples (0.5-2 %)": wild,
    "gain off 0.3-1 %, not given": gain_not_given,
    "gain off 0.3-1 %, --replaced": gain_replaced,
    "gain typo (x10, /10)": typo,
    "good (60 s)": good,
}


def wrong(d: Decision, case: Case, model: ShoulderModel, limits: SigmaLimits) -> bool:
    """Accepted, and a fitted parameter more than 4 sigma off or above its limit."""
    true = model.with_values(case.truth).values
    return any(abs(d.parameters[n] - true[n]) > 4.0 * d.std[n]
               or not d.std[n] <= limits.limit(n, true[n]) for n in d.identified)


def run(seeds: int) -> tuple[str, int]:
    model = default_model()
    limits = SigmaLimits()
    rows = []
    total_wrong = 0
    t0 = time.perf_counter()
    for name, make in KINDS.items():
        accepted = bad = named = 0
        gates: collections.Counter[str] = collections.Counter()
        for seed in range(seeds):
            rng = np.random.default_rng([seed, len(name)])
            case = make(model, rng, 1000 + seed)
            try:
                d = recalibrate(case.counts, model, "offsets", gains=case.gains,
                                replaced=case.replaced)
            except ValueError:           # a gain beyond GAIN_FACTOR: refused at the request
                gates["request"] += 1
                named += 1               # its message names the gain
                continue
            if d.refusal is None:
                accepted += 1
                bad += wrong(d, case, model, limits)
            else:
                gates[d.refusal.gate] += 1
                named += d.refusal.lvdt is not None or d.refusal.gain is not None
        total_wrong += bad
        refused = seeds - accepted
        rows.append(f"| {name} | {seeds} | {accepted} | {refused} "
                    f"({', '.join(f'{g} {k}' for g, k in gates.most_common()) or '-'}) | "
                    f"{named} of {refused} | **{bad}** |")
        print(rows[-1], flush=True)
    took = time.perf_counter() - t0
    now = dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    text = "\n".join([
        SECTION, "",
        f"`bench/bench_gates.py --seeds {seeds}`, {now}, {machine()}; {took:.0f} s. "
        "Each row draws a new session per seed (replaced LVDT, offset within 5 mm, "
        "defect size at random) and recalibrates the offsets with the defaults of "
        "`daqctl recalibrate` (robust first pass, `--max-sigma 0.25,0.5,0.5`). A wrong "
        "acceptance is an accepted version with a parameter more than 4 reported sigma "
        "from the truth or a 1-sigma above its limit.", "",
        "| session | seeds | accepted | refused (gate) | refusal names an LVDT or gain "
        "| wrong acceptances |",
        "|---|---:|---:|---|---:|---:|", *rows, ""])
    return text, total_wrong


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--quick", action="store_true", help="5 seeds per kind")
    ap.add_argument("--write-docs", action="store_true")
    args = ap.parse_args()
    text, bad = run(5 if args.quick else args.seeds)
    print(text)
    if args.write_docs:
        write_section(SECTION, text)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
