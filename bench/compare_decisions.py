"""Do two revisions of the fit take the same decisions? For changes meant to be speed only.

Run ``.venv/bin/python -m bench.compare_decisions --out new.json`` in one tree and
``--root OLD_TREE --out old.json`` for another (a ``git worktree`` of the revision
before), then ``--compare old.json new.json``: every session's decision (accepted or
the refusing gate, each estimate and 1-sigma, the notes) must agree, estimates and
sigmas to ``--tol`` (relative to the 1-sigma; default 1e-5, below what the fit's own
termination leaves free). About two minutes per
revision with the default ``--seeds 10``.

The sessions: each kind of bench_gates.py (short, little motion, wild samples, gain
off, gain typo, good; replaced LVDT, offset and defect drawn per seed) and five
minutes of motion thinned to 450 samples (the documented 450-pose procedure), with
the new LVDT's gain given and not given.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import subprocess
import sys
import time
from pathlib import Path
from typing import Any


#: The tree this script is in.
HERE = Path(__file__).resolve().parents[1]


def _decisions(seeds: int) -> dict[str, Any]:
    import numpy as np

    from calib.decision import recalibrate
    from calib.model import default_model
    from calib.simulate import simulate

    from . import bench_gates

    model = default_model()
    cases: list[tuple[str, Any]] = []
    for name, make in bench_gates.KINDS.items():
        for seed in range(seeds):
            cases.append((f"{name} #{seed}",
                          make(model, np.random.default_rng([seed, len(name)]), 1000 + seed)))
    for seed in range(max(1, seeds // 2)):
        s = simulate(model, 300.0, seed=50 + seed, truth={"d03": 100.7, "S3": 3.731})
        idx = np.linspace(0, len(s.t_s) - 1, 450).round().astype(int)
        for gains in ({"S3": 3.731}, None):
            cases.append((f"450 samples, gains {gains} #{seed}",
                          bench_gates.Case(s.counts[idx], {"d03": 100.7, "S3": 3.731},
                                           gains=gains)))
    out: dict[str, Any] = {}
    for key, case in cases:
        try:
            d = recalibrate(case.counts, model, "offsets", gains=case.gains,
                            replaced=case.replaced)
        except ValueError as exc:      # a request refused before any gate (a gain 10x off)
            out[key] = {"refusal": "ValueError", "message": str(exc), "parameters": {},
                        "std": {}, "notes": []}
            continue
        out[key] = {
            "refusal": None if d.refusal is None else d.refusal.gate,
            "message": None if d.refusal is None else d.refusal.message,
            "parameters": {n: d.parameters[n] for n in d.identified} if d.result else {},
            "std": dict(d.std), "notes": list(d.notes)}
    return out


def _compare(old: dict[str, Any], new: dict[str, Any], tol: float) -> list[str]:
    diffs = []
    for key in sorted(set(old) | set(new)):
        a, b = old.get(key), new.get(key)
        if a is None or b is None:
            diffs.append(f"{key}: only in {'new' if a is None else 'old'}")
            continue
        if a["refusal"] != b["refusal"]:
            diffs.append(f"{key}: refusal {a['refusal']} -> {b['refusal']}")
            continue
        if a["refusal"] is not None:          # the same gate; its fit is not kept
            if _rounded(a["message"]) != _rounded(b["message"]):
                diffs.append(f"{key}: {a['message']}\n  -> {b['message']}")
            continue
        if set(a["parameters"]) != set(b["parameters"]):
            diffs.append(f"{key}: fitted {sorted(a['parameters'])} -> {sorted(b['parameters'])}")
            continue
        for n, pa in a["parameters"].items():
            pb, sa, sb = b["parameters"][n], a["std"].get(n), b["std"].get(n)
            scale = sa if sa and math.isfinite(sa) else 1.0     # a refusal has no std
            if abs(pa - pb) > tol * scale or (sa is not None and sb is not None
                                               and abs(sa - sb) > tol * scale):
                diffs.append(f"{key}: {n} {pa:.9f} +- {sa} -> {pb:.9f} +- {sb} "
                             f"({abs(pa - pb) / scale:.2g} sigma)")
        if [_rounded(x) for x in a["notes"]] != [_rounded(x) for x in b["notes"]]:
            diffs.append(f"{key}: notes differ:\n  {a['notes']}\n  {b['notes']}")
    return diffs


def _rounded(text: str) -> str:
    """A note or message without its decimal numbers (compared as parameters and
    sigmas above; a printed value can sit at a rounding edge) and iteration counts
    (the path to the optimum is what a speed change changes)."""
    return re.sub(r"[-+]?\d+\.\d+|\d+ iterations", "#", text)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", type=Path, default=HERE,
                    help="the source tree whose calib/ takes the decisions")
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--out", type=Path)
    ap.add_argument("--compare", nargs=2, type=Path, metavar=("OLD", "NEW"))
    ap.add_argument("--tol", type=float, default=1e-5,
                    help="in sigma; the fit's own ftol (1e-12 of the cost) leaves an "
                         "estimate free by about sqrt(1e-12 N) sigma, 2e-5 at N = 450")
    args = ap.parse_args()
    if args.compare:
        old, new = (json.loads(p.read_text()) for p in args.compare)
        diffs = _compare(old, new, args.tol)
        print("\n".join(diffs) or f"the same decisions in all {len(old)} sessions "
                                   f"(to {args.tol:g} sigma)")
        return 1 if diffs else 0
    if args.out is None:
        ap.error("give --out FILE or --compare OLD NEW")
    if args.root.resolve() != HERE:
        # another tree's calib/: this script again in a child that finds that tree first
        # (-P: not the working directory) and this one's bench/ after it
        env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(args.root.resolve()), str(HERE)]))
        return subprocess.run([sys.executable, "-P", "-m", "bench.compare_decisions",
                               "--seeds", str(args.seeds), "--out", str(args.out.resolve())],
                              env=env, cwd=HERE).returncode
    t = time.perf_counter()
    result = _decisions(args.seeds)
    args.out.write_text(json.dumps(result, indent=1))
    print(f"{len(result)} decisions by {sys.modules['calib'].__file__} in "
          f"{time.perf_counter() - t:.0f} s -> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
