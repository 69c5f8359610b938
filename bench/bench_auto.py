"""Autonomous calibration (calib.auto) offline over simulated streams: false proposals,
slips found and corrected, a gain named as a gain.

The chain the daemon will run, at 20 Hz, one second at a time: the drift watch
(``calib.drift.DriftWindow``) judges the newest second under the calibration in force
and :class:`calib.auto.AutoCalibrator` collects the same samples and takes the
verdict; an outcome is counted when it returns one. The calibration in force is v1,
fitted (offsets, ``calib.recalibrate``) from 5 minutes of hand motion at the true
values, with its own errors and 1-sigma.

1. No drift: ``--hours`` of hand motion and of task motion (the sim driver's
   ``motion = "task"``): proposals (the goal is 0), any other outcome, suspect verdicts.
2. Offset slips of 0.2, 0.3 and 0.6 mm on each LVDT in turn, ``--seeds`` seeds each, for
   each motion: a minute under the truth, then the slip; whether the proposal names the
   LVDT, its value within 3 sigma of the truth, the seconds of motion from the slip to
   the proposal (median, 90th percentile), within ``--limit`` seconds.
3. A gain change of +1 % on each LVDT (``--seeds`` seeds): named as a gain.
4. False alarms forced: no drift, and after 30 s a verdict naming each LVDT's offset
   and gain in turn (``--seeds`` seeds): what the proposer makes of it (the goal: no
   proposal; the watch raised none in the runs of part 1, so this is the proposer's
   own 3-sigma test at work).

Prints a markdown section; ``--write-docs`` puts it in docs/benchmarks.md.

    .venv/bin/python -m bench.bench_auto [--hours H] [--seeds N] [--write-docs]
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass

import numpy as np

from calib import recalibrate
from calib.auto import AutoCalibrator, Outcome
from calib.model import GAINS, OFFSETS, ShoulderModel, default_model
from calib.simulate import SimulatedShoulder, simulate
from calib.drift import DriftWindow

from .publish import machine, write_section

STEP = 20                         # samples per evaluation: 1 s at 20 Hz, as the daemon
NS_PER_SAMPLE = 50_000_000        # 20 Hz
SLIPS_MM = (0.2, 0.3, 0.6)
GAIN_CHANGE = 0.01
MOTIONS = ("hand", "task")


@dataclass
class Active:
    """The calibration in force: its model, 1-sigma and label."""

    model: ShoulderModel
    std: dict[str, float]
    label: str


def calibration_v1(model: ShoulderModel, seed: int = 901) -> Active:
    """v1: the four offsets fitted from 5 minutes of hand motion at the true values."""
    s = simulate(model, 300.0, seed=seed)
    d = recalibrate(s.counts, model, "offsets")
    assert d.accepted, d.refusal
    assert d.result is not None
    fitted = d.result.model
    return Active(fitted, dict(d.std), "v1")


class Chain:
    """The watch and the auto-calibrator over one stream, a second at a time.

    ``lean``: the collector is fed only while a fit is pending. The outcomes are the
    same (a verdict forgets every pose before it), the CPU is the watch's alone: for the
    long runs with no drift.
    """

    def __init__(self, active: Active, lean: bool = False) -> None:
        self.window = DriftWindow(active.model, active.label)
        self.auto = AutoCalibrator(active.model, active.label, active_std=active.std)
        self.lean = lean
        self.k = 0
        self.suspect = 0
        self.cpu_auto = 0.0

    def second(self, counts: np.ndarray) -> Outcome | None:
        t = (self.k + np.arange(len(counts), dtype=np.int64)) * NS_PER_SAMPLE
        self.k += len(counts)
        self.window.add(counts)
        v = self.window.verdict()
        self.suspect += v.status == "suspect"
        c0 = time.process_time()
        out = None
        if not self.lean or self.auto.pending is not None:
            out = self.auto.add(counts, t)
        self.auto.on_verdict(v.as_dict(), int(t[-1]) + NS_PER_SAMPLE)   # before the next
        self.cpu_auto += time.process_time() - c0
        return out


def no_drift(active: Active, motion: str, hours: float, seed: int, lean: bool = False
             ) -> dict:
    """Hours of motion at the truth: every outcome counted (``lean``: see :class:`Chain`)."""
    sim = SimulatedShoulder(default_model(), seed=seed, motion=motion)
    chain = Chain(active, lean)
    seconds = int(round(hours * 3600))
    outcomes: list[Outcome] = []
    c0 = time.process_time()
    block = np.empty((0, 4), dtype=np.int64)
    for i in range(seconds):
        if not len(block):                          # a minute at a time: less overhead
            block = sim.take(60 * STEP).counts
        counts, block = block[:STEP], block[STEP:]
        out = chain.second(counts)
        if out is not None:
            outcomes.append(out)
            print(f"{motion} {i} s: {out.message(2)}", flush=True)
        if (i + 1) % 3600 == 0:
            print(f"{motion}: {(i + 1) // 3600} h, {chain.suspect} suspect verdicts, "
                  f"{len(outcomes)} outcomes, {time.process_time() - c0:.0f} s CPU", flush=True)
    return {"motion": motion, "seconds": seconds, "suspect": chain.suspect,
            "proposals": sum(o.proposed for o in outcomes),
            "outcomes": [o.status for o in outcomes],
            "cpu_per_s": (time.process_time() - c0) / max(seconds, 1),
            "auto_cpu_per_s": chain.cpu_auto / max(seconds, 1)}


def after_a_change(active: Active, motion: str, truth: dict[str, float], seed: int,
                   limit_s: float, before_s: float = 60.0
                   ) -> tuple[float | None, Outcome | None, list[Outcome]]:
    """A minute under the truth, then ``truth``: the seconds of motion from the change
    to the first proposal (None: none within ``limit_s``), the proposal, and every
    outcome before it (the chain goes on after one that is not a proposal, as the
    daemon's would: the watch may name another LVDT next)."""
    model = default_model()
    chain = Chain(active)
    outcomes: list[Outcome] = []
    before = SimulatedShoulder(model, seed=seed, motion=motion)
    for _ in range(int(before_s)):
        out = chain.second(before.take(STEP).counts)
        if out is not None:                         # a false alarm before the change
            outcomes.append(out)
            if out.proposed:
                return -1.0, out, outcomes
    after = SimulatedShoulder(model.with_values(truth), seed=seed + 100_000, motion=motion)
    for i in range(int(limit_s)):
        out = chain.second(after.take(STEP).counts)
        if out is not None:
            outcomes.append(out)
            if out.proposed:
                return float(i + 1), out, outcomes[:-1]
    return None, None, outcomes


def slips(active: Active, motion: str, seeds: int, limit_s: float) -> list[dict]:
    model = default_model()
    rows = []
    for size in SLIPS_MM:
        for lvdt in (1, 2, 3, 4):
            name = OFFSETS[lvdt - 1]
            truth_value = float(model.values[name]) + size
            for k in range(seeds):
                seed = 10_000 * lvdt + 100 * int(size * 10) + k
                t, out, before = after_a_change(active, motion, {name: truth_value}, seed,
                                                limit_s)
                rows.append(_row(size, lvdt, name, truth_value, t, out, before))
    return rows


def gains(active: Active, motion: str, seeds: int, limit_s: float) -> list[dict]:
    model = default_model()
    rows = []
    for lvdt in (1, 2, 3, 4):
        name = GAINS[lvdt - 1]
        truth_value = float(model.values[name]) * (1.0 + GAIN_CHANGE)
        for k in range(seeds):
            t, out, before = after_a_change(active, motion, {name: truth_value},
                                            50_000 + 10 * lvdt + k, limit_s)
            rows.append(_row(GAIN_CHANGE, lvdt, name, truth_value, t, out, before))
    return rows


def forced_alarms(active: Active, motion: str, seeds: int, limit_s: float) -> list[str]:
    """No drift; after 30 s a verdict names an LVDT's offset or gain: the outcome's status
    (``none`` within ``limit_s``) for each hypothesis and seed."""
    model = default_model()
    out = []
    for k in range(seeds):
        for lvdt in (1, 2, 3, 4):
            for effect in ("offset", "gain"):
                sim = SimulatedShoulder(model, seed=70_000 + 100 * k + 10 * lvdt
                                        + (effect == "gain"), motion=motion)
                auto = AutoCalibrator(active.model, "v1", active_std=active.std)
                got = "none"
                for i in range(int(30 + limit_s)):
                    t = (20 * i + np.arange(STEP, dtype=np.int64)) * NS_PER_SAMPLE
                    o = auto.add(sim.take(STEP).counts, t)
                    if o is not None:
                        got = o.status
                        break
                    if i == 29:
                        auto.on_verdict({"status": "suspect", "suspect_lvdt": lvdt,
                                         "effect": effect, "calibration": "v1"},
                                        int(t[-1]) + NS_PER_SAMPLE)
                out.append(got)
    return out


def _row(size: float, lvdt: int, name: str, truth: float, t: float | None,
         out: Outcome | None, before: list[Outcome]) -> dict:
    ok = out is not None and out.proposed and out.param == name
    z = (out.value - truth) / out.std if ok and out and out.value is not None and out.std \
        else None
    row = {"size": size, "lvdt": lvdt, "param": name, "t": t,
           "status": None if out is None else out.status,
           "named": None if out is None else out.param, "right": ok,
           "z_truth": z, "std": None if out is None else out.std,
           "message": None if out is None else out.message(2),
           "before": [f"{o.status} {o.param}" for o in before],
           "before_messages": [o.message() for o in before]}
    print("ROW", json.dumps(row), flush=True)      # a long run cut short keeps its rows
    return row


def _times(rows: list[dict]) -> str:
    t = np.array([r["t"] for r in rows if r["right"]])
    if not len(t):
        return "-"
    return f"{np.median(t):.0f} / {np.percentile(t, 90):.0f} s"


def _summary(rows: list[dict]) -> str:
    n = len(rows)
    right = [r for r in rows if r["right"]]
    within = sum(abs(r["z_truth"]) <= 3.0 for r in right)
    others: dict[str, int] = {}
    for r in rows:
        if not r["right"]:
            key = ("none in time" if r["status"] is None else
                   f"{r['status']} {r['named']}" if r["named"] != r["param"] else r["status"])
            others[key] = others.get(key, 0) + 1
    for r in rows:
        for b in r["before"]:
            others[f"first {b}"] = others.get(f"first {b}", 0) + 1
    worst = max((abs(r["z_truth"]) for r in right), default=float("nan"))
    sig = max((r["std"] for r in right), default=float("nan"))
    rest = ", ".join(f"{v} {k}" for k, v in sorted(others.items())) or "-"
    return (f"{len(right)} of {n} | {within} of {len(right)} (worst {worst:.1f}) | "
            f"{sig:.3g} | {_times(rows)} | {rest}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hours", type=float, default=0.25,
                    help="simulated hours of no drift per motion (the issue: 100)")
    ap.add_argument("--seeds", type=int, default=2, help="seeds per slip and LVDT (issue: 20)")
    ap.add_argument("--limit", type=float, default=300.0,
                    help="seconds of motion after a change to wait for an outcome")
    ap.add_argument("--motions", default=",".join(MOTIONS))
    ap.add_argument("--parts", default="calm,slips,gains,alarms",
                    help="which of: calm (no drift), slips, gains, alarms (forced)")
    ap.add_argument("--lean", action="store_true",
                    help="no drift: feed the collector only while a fit is pending (the "
                         "same outcomes, the watch's CPU alone)")
    ap.add_argument("--write-docs", action="store_true")
    a = ap.parse_args()
    motions, parts = a.motions.split(","), a.parts.split(",")
    active = calibration_v1(default_model())
    err = max(abs(active.model.values[n] - default_model().values[n]) for n in OFFSETS)
    t0 = time.time()
    lines = [
        "## Autonomous calibration",
        "",
        f"{machine()}; {time.strftime('%Y-%m-%d')}; `bench/bench_auto.py --hours {a.hours:g} "
        f"--seeds {a.seeds} --limit {a.limit:g} --motions {a.motions} --parts {a.parts}"
        f"{' --lean' if a.lean else ''}`. "
        "Offline: the drift watch (`calib.drift.DriftWindow`) and "
        "`calib.auto.AutoCalibrator` over simulated 20 Hz streams, a second at a time. In "
        "force: v1, the four offsets fitted from 5 minutes of hand motion (largest offset "
        f"error {err:.3f} mm). Task motion: the sim driver's `motion = \"task\"` with its "
        "default waypoints (a 9.3 s cycle over half of the workspace).",
    ]
    if "calm" in parts:
        lines += [
            "",
            "No drift:",
            "",
            "| motion | simulated | proposals | other outcomes | suspect verdicts | CPU per s of data (watch + auto) | auto alone |",
            "|---|---|---|---|---|---|---|",
        ]
        for m in motions:
            c = no_drift(active, m, a.hours, seed=7 + MOTIONS.index(m), lean=a.lean)
            print(c, flush=True)
            other = ", ".join(sorted(set(c["outcomes"]) - {"proposed"})) or "none"
            lines.append(
                f"| {m} | {c['seconds'] / 3600:g} h | **{c['proposals']}** | "
                f"{len(c['outcomes']) - c['proposals']} ({other}) | {c['suspect']} | "
                f"{1e3 * c['cpu_per_s']:.1f} ms | {1e3 * c['auto_cpu_per_s']:.1f} ms |")
    every: dict[str, list[dict]] = {}
    if "slips" in parts:
        lines += [
            "",
            f"Offset slips after a minute of motion under v1 ({a.seeds} seeds per size and "
            f"LVDT; times in seconds of motion from the slip to the proposal, within "
            f"{a.limit:g} s):",
            "",
            "| motion | slip | proposals naming the LVDT | within 3 sigma of the truth (worst) | largest 1-sigma (mm) | time median / p90 | otherwise |",
            "|---|---|---|---|---|---|---|",
        ]
        for m in motions:
            rows = slips(active, m, a.seeds, a.limit)
            every[m] = rows
            for size in SLIPS_MM:
                lines.append(f"| {m} | {size:g} mm | "
                             + _summary([r for r in rows if r["size"] == size]) + " |")
            print(m, "slips done", time.time() - t0, flush=True)
    if "gains" in parts:
        lines += [
            "",
            f"A gain change of +{100 * GAIN_CHANGE:g} % on each LVDT in turn ({a.seeds} "
            "seeds each): proposals naming the gain (S1..S4):",
            "",
            "| motion | proposals naming the gain | within 3 sigma of the truth (worst) | largest 1-sigma (mm/V) | time median / p90 | otherwise |",
            "|---|---|---|---|---|---|",
        ]
        for m in motions:
            rows = gains(active, m, a.seeds, a.limit)
            every[m + " gain"] = rows
            lines.append(f"| {m} | " + _summary(rows) + " |")
    if "alarms" in parts:
        lines += ["", f"False alarms forced (no drift; after 30 s a verdict naming each LVDT's "
                  f"offset and gain in turn, {a.seeds} seeds): outcomes", "",
                  "| motion | fits | proposals | outcomes |", "|---|---|---|---|"]
        for m in motions:
            got = forced_alarms(active, m, a.seeds, a.limit)
            print("ALARMS", m, json.dumps(got), flush=True)
            counts = {k: got.count(k) for k in sorted(set(got))}
            lines.append(f"| {m} | {len(got)} | **{got.count('proposed')}** | "
                         + ", ".join(f"{v} {k}" for k, v in counts.items()) + " |")
    examples = [r["message"] for rows in every.values() for r in rows if r["right"]][:1]
    if examples:
        lines += ["", f"What a technician reads: \"{examples[0]}\"."]
    lines += ["", f"Run time {time.time() - t0:.0f} s."]
    text = "\n".join(lines) + "\n"
    print(text)
    for key, rows in every.items():
        for r in rows:
            if not r["right"]:
                print(key, r)
    if a.write_docs:
        write_section("## Autonomous calibration", text)


if __name__ == "__main__":
    main()
