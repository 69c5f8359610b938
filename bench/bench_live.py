"""CPU of the live derivation per recorder batch: 15 samples, 0.75 s at 20 Hz.

The session writer derives each batch with ``daq.daemon.derive.derive``: counts -> lengths
(eq. 3), forward kinematics warm-started from the previous batch's last pose, then
quaternion and Z-Y-Z angles. This times the three stages with ``time.thread_time``
per batch, back to back (warm caches) and with the writer's 0.75 s sleep between
batches (cold caches: what the daemon pays), plus the whole ``derive`` call.
``--against REV`` also times ``calib/sensors.py`` and ``calib/kinematics.py`` as of a
git revision in the same run, interleaved, and prints new/old ratios and how far the
two disagree. Prints a markdown section; ``--write-docs`` puts it in docs/benchmarks.md.

    .venv/bin/python -m bench.bench_live [--quick] [--against REV] [--write-docs]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
import types
from pathlib import Path

import numpy as np

import calib.kinematics
import calib.sensors
from calib.model import default_model
from calib.simulate import simulate
from daq.daemon.calibration_in_force import ActiveCalibration, load_active_calibration
from daq.daemon.derive import derive

from .publish import machine, write_section

ROOT = Path(__file__).resolve().parents[1]
PER_BATCH = 15                     # 0.75 s at 20 Hz: the recorder's chunk
SLEEP_S = 0.75
STAGES = ("lengths (eq. 3)", "forward kinematics", "quaternion + Z-Y-Z")


def load_at(rev: str) -> types.SimpleNamespace:
    """``calib.sensors`` and ``calib.kinematics`` as of git revision ``rev``, as fresh
    modules inside the ``calib`` package (their relative imports resolve to today's)."""
    mods = {}
    for name in ("sensors", "kinematics"):
        path = f"calib/{name}.py"
        src = subprocess.run(["git", "show", f"{rev}:{path}"], cwd=ROOT, check=True,
                             capture_output=True, text=True).stdout
        mod = types.ModuleType(f"calib._{name}_at_{rev.replace('~', '_').replace('^', '_')}")
        mod.__package__ = "calib"
        mod.__file__ = f"{rev}:{path}"
        sys.modules[mod.__name__] = mod
        exec(compile(src, mod.__file__, "exec"), mod.__dict__)
        mods[name] = mod
    return types.SimpleNamespace(**mods)


class Impl:
    """One version of the three stages, run batch after batch as ``derive`` runs them."""

    def __init__(self, label: str, sensors: types.ModuleType, kinematics: types.ModuleType,
                 cal: ActiveCalibration) -> None:
        self.label, self.s, self.k, self.cal = label, sensors, kinematics, cal
        self.start: np.ndarray | None = None
        self.out: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []

    def batch(self, counts: np.ndarray) -> tuple[float, float, float]:
        """Thread CPU seconds of each stage for one batch, warm-started (cold the first time)."""
        cal, n = self.cal, len(counts)
        t0 = time.thread_time()
        lengths = self.s.lengths_from_counts(np.asarray(counts, dtype=float), cal.model)
        t1 = time.thread_time()
        init = None if self.start is None else np.broadcast_to(self.start, (n, 3, 3))
        fk = self.k.forward_kinematics(cal.geometry, lengths, weights=cal.weights, R_init=init)
        t2 = time.thread_time()
        q, z = self.k.to_quaternion_and_zyz_deg(fk.R)
        t3 = time.thread_time()
        self.start = fk.R[-1]
        self.out.append((fk.R, fk.consistency_mm, q, z))
        return t1 - t0, t2 - t1, t3 - t2


def run_derive(cal: ActiveCalibration, batches: list[np.ndarray], sleep_s: float) -> list[float]:
    """Thread CPU seconds of whole ``daq.daemon.derive.derive`` calls, warm-started."""
    out, start = [], None
    for b in batches:
        if sleep_s:
            time.sleep(sleep_s)
        t0 = time.thread_time()
        _, start = derive(cal, b, start)
        out.append(time.thread_time() - t0)
    return out


def measure(impls: list[Impl], batches: list[np.ndarray], passes: int, cold: int
            ) -> dict[str, dict[str, np.ndarray]]:
    """Per impl, ``warm`` (passes x batches, 3) and ``cold`` (cold batches, 3) seconds.

    The versions take turns going first, so that neither always runs after the other.
    """
    res: dict[str, dict[str, list]] = {i.label: {"warm": [], "cold": []} for i in impls}
    for p in range(passes):                          # back to back: one version at a time
        for impl in impls[::-1] if p % 2 else impls:
            impl.start, impl.out = None, []
            res[impl.label]["warm"] += [impl.batch(b) for b in batches]
    for impl in impls:
        impl.start, impl.out = None, []
    for k, b in enumerate(batches[:cold]):           # interleaved, each after a sleep
        for impl in impls[::-1] if k % 2 else impls:
            time.sleep(SLEEP_S)
            res[impl.label]["cold"].append(impl.batch(b))
    return {k: {kind: np.array(v) for kind, v in d.items()} for k, d in res.items()}


def disagreement(a: Impl, b: Impl) -> dict[str, float]:
    """Largest differences between two versions' outputs over the cold run's batches."""
    def mx(i: int, wrap: bool = False) -> float:
        d = np.concatenate([x[i] - y[i] for x, y in zip(a.out, b.out)]).ravel()
        if wrap:
            d = (d + 180.0) % 360.0 - 180.0
        return float(np.abs(d).max())
    return {"R": mx(0), "consistency_mm": mx(1), "quaternion": mx(2), "zyz_deg": mx(3, True)}


def table(res: dict, derive_us: dict[str, float]) -> str:
    labels = list(res)
    med = {lab: {kind: np.median(v[kind], axis=0) * 1e6 for kind in ("warm", "cold")}
           for lab, v in res.items()}
    head = ["stage"]
    for kind in ("warm", "cold"):
        head += [f"{kind} {lab} (us)" for lab in labels]
        if len(labels) == 2:
            head.append(f"{kind} new/old")
    rows = []
    for s, name in enumerate(STAGES + ("sum",)):
        row = [name]
        for kind in ("warm", "cold"):
            vals = [med[lab][kind][s] if s < 3 else med[lab][kind].sum() for lab in labels]
            row += [f"{v:.0f}" for v in vals]
            if len(labels) == 2:
                row.append(f"{vals[1] / vals[0]:.2f}")
        rows.append(row)
    row = ["`daq.daemon.derive.derive` (this tree)"]
    for kind in ("warm", "cold"):
        row += ["" for _ in labels[:-1]] + [f"{derive_us[kind]:.0f}"]
        if len(labels) == 2:
            row.append("")
    rows.append(row)
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="fewer passes and cold batches (~30 s)")
    p.add_argument("--against", metavar="REV", help="also time calib/ as of this git revision")
    p.add_argument("--write-docs", action="store_true",
                   help="replace the '## Live derivation' section of docs/benchmarks.md")
    args = p.parse_args()
    passes, cold = (3, 12) if args.quick else (20, 40)

    model = default_model()
    cal = load_active_calibration(Path("/nonexistent"), model)
    counts = simulate(model, 60, seed=5).counts
    batches = [counts[i:i + PER_BATCH] for i in range(0, len(counts), PER_BATCH)]
    impls = []
    if args.against:
        old = load_at(args.against)
        impls.append(Impl("old", old.sensors, old.kinematics, cal))
    impls.append(Impl("new" if args.against else "this tree", calib.sensors, calib.kinematics, cal))
    res = measure(impls, batches, passes, cold)
    derive_us = {"warm": np.median(np.concatenate(
                     [run_derive(cal, batches, 0.0) for _ in range(passes)])) * 1e6,
                 "cold": np.median(run_derive(cal, batches[:cold], SLEEP_S)) * 1e6}

    against = f" --against {args.against}" if args.against else ""
    text = (f"## Live derivation\n\n"
            f"`bench/bench_live.py{' --quick' if args.quick else ''}{against}`, "
            f"{time.strftime('%Y-%m-%d', time.gmtime())}, {machine()}.\n\n"
            f"The session writer's `daq.daemon.derive.derive` per batch of {PER_BATCH} samples "
            f"(0.75 s at 20 Hz), thread CPU, median (warm: {passes} x {len(batches)} batches "
            f"back to back; cold: {cold} batches, each after a {SLEEP_S} s sleep, as in the "
            f"daemon){', old = calib/ as of ' + args.against if args.against else ''}.\n\n"
            + table(res, derive_us) + "\n")
    if args.against:
        d = disagreement(impls[0], impls[1])
        text += ("\nLargest new - old difference over the cold batches: "
                 + ", ".join(f"{k} {v:.1e}" for k, v in d.items()) + ".\n")
    print(text)
    if args.write_docs:
        write_section("## Live derivation", text)


if __name__ == "__main__":
    main()
