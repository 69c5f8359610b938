"""``daqctl calib list`` on a store of 10,000 versions, and retention's scan of it.

Run ``.venv/bin/python -m bench.bench_store`` (a minute; ``--versions N``, default
10,000; ``--repeat N``, default 3) and ``--write-docs`` to replace the "## Calibration
store at scale" section of docs/benchmarks.md.

The store: one real version (``daqctl recalibrate`` of a simulated 450-sample session:
fit, covariance, provenance, as every version has them), then ``--versions`` of them
as a long calibration history would leave (each the parent of the next, d03 moving a
little, each sealed with its own sha256 and the store's id). Measured, each command a
new process from start to exit (wall, CPU and peak RSS, the median of ``--repeat``
runs): ``calib list`` once with no ``list.cache`` (every version verified, the cache
written), then ``calib list`` and ``calib list --json``; in process, retention's scan of every
version for the sessions they name (:func:`daq.session.retention.protected_sessions`),
the first time and again (versions never change: the second reads only their stat).
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

from calib.model import default_model
from calib.simulate import simulate
from calib.store import CalibrationStore, content_sha256
from daq.rawfile import write_mcap

from .bench_recalibrate import run  # one process: wall, CPU, peak RSS
from .publish import machine, publish

SECTION = "## Calibration store at scale"
DAQCTL = Path(sys.executable).with_name("daqctl")


def make_store(d: Path, n: int) -> CalibrationStore:
    """A store of ``n`` versions: a real fit, then copies of it as a history."""
    s = simulate(default_model(), 60.0, seed=5, truth={"d03": 100.7})
    src = d / "s.mcap"
    write_mcap(src, s.t_s, s.counts, start_ns=1_765_000_000_000_000_000)
    state = d / "state"
    run([str(DAQCTL), "recalibrate", "--from", str(src), "--state-dir", str(state)])
    store = CalibrationStore(state)
    first = json.loads(store.path(1).read_text())
    for v in range(2, n + 1):
        doc = dict(first, version=v, previous=v - 1,
                   parameters=dict(first["parameters"],
                                   d03=first["parameters"]["d03"] + 1e-4 * v))
        doc.pop("sha256")
        doc["sha256"] = content_sha256(doc)
        store.path(v).write_text(json.dumps(doc, indent=2) + "\n")
    store.activate(n)
    return store


def measure(n: int, repeat: int) -> list[str]:
    from daq.session.retention import protected_sessions
    with tempfile.TemporaryDirectory() as tmp:
        store = make_store(Path(tmp), n)
        size = sum(p.stat().st_size for p in store.dir.glob("v*.json"))
        rows = []
        cold = [str(DAQCTL), "calib", "list", "--state-dir", str(store.state_dir)]
        (store.dir / "list.cache").unlink(missing_ok=True)
        wall, cpu, rss = run(cold)
        rows.append(f"| `daqctl calib list` with no `list.cache` yet (every version "
                    f"verified; the cache written) | {wall:.2f} s | {cpu:.2f} s | "
                    f"{rss / 1024:.0f} MB |")
        print(rows[-1], flush=True)
        for argv in (["calib", "list"], ["calib", "list", "--json"]):
            cmd = [str(DAQCTL), *argv, "--state-dir", str(store.state_dir)]
            run(cmd)                                      # warm: file cache and .pyc
            runs = [run(cmd) for _ in range(repeat)]
            wall = statistics.median(r[0] for r in runs)
            cpu = statistics.median(r[1] for r in runs)
            rss = max(r[2] for r in runs) / 1024
            rows.append(f"| `daqctl {' '.join(argv)}` | {wall:.2f} s | {cpu:.2f} s | "
                        f"{rss:.0f} MB |")
            print(rows[-1], flush=True)
        for label in ("first scan", "again (unchanged versions)"):
            t = time.perf_counter()
            protected_sessions(store.dir, [])
            rows.append(f"| retention: every version's sessions, {label} | "
                        f"{time.perf_counter() - t:.2f} s | | |")
            print(rows[-1], flush=True)
    now = dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    return [SECTION, "",
            f"`bench/bench_store.py --versions {n} --repeat {repeat}`, {now}, {machine()}; "
            "the machine was shared with other jobs. A store of "
            f"{n:,} versions ({size / 1e6:.0f} MB: one real fit's version, copied as a "
            "history, each the parent of the next, each sealed). Commands: a new process "
            "each, start to exit, the median of the runs, the largest peak RSS. Target "
            "(issue 21): `calib list` under 1 s; with the load of the other jobs the CPU time "
            "(user + sys) is the steadier figure.", "",
            "| what | wall | CPU | peak RSS |", "|---|---:|---:|---:|", *rows, ""]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--versions", type=int, default=10_000)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--write-docs", action="store_true")
    args = ap.parse_args()
    publish(SECTION, measure(args.versions, args.repeat), args.write_docs)


if __name__ == "__main__":
    main()
