"""End-to-end time and memory of ``daqctl recalibrate --from``, against a bare import.

Run ``.venv/bin/python -m bench.bench_recalibrate`` (a few minutes; ``--repeat N``,
default 5) and ``--write-docs`` to replace the "## Recalibrate end to end" section of
docs/benchmarks.md. Both ratios are measured in the same run, on the same machine:

- the reference: a fresh ``python -c "import numpy, scipy.optimize, mcap.reader"``;
- 450 samples (a replaced LVDT 3, five minutes of motion thinned to 450 samples, an
  MCAP session), ``daqctl recalibrate --from FILE --gains S3=3.731`` (the documented
  procedure) and without ``--gains`` (LVDT 3 is then taken as replaced and its gain
  fitted: a second fit);
- 72,000 samples (an hour at 20 Hz, MCAP), with ``--gains S3=3.731``; its peak RSS.

Each command is a new process (process start to exit), run alternately with the
reference ``--repeat`` times; the ratios are of the medians (wall clock) and of the
CPU time (user + sys), which a shared machine disturbs less. The measured processes
run with Python's bytecode cache on, as an installed daqctl does (see :func:`run`).
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from calib.model import default_model
from calib.simulate import simulate
from daq.rawfile import write_mcap

from .publish import machine, publish

SECTION = "## Recalibrate end to end"
DAQCTL = Path(sys.executable).with_name("daqctl")
REFERENCE = [sys.executable, "-c", "import numpy, scipy.optimize, mcap.reader"]
TRUTH = {"d03": 100.7, "S3": 3.731}


def run(argv: list[str]) -> tuple[float, float, int]:
    """One process: wall seconds, CPU seconds (user + sys), peak RSS in kB.

    With Python's bytecode cache on (``PYTHONDONTWRITEBYTECODE`` dropped): the warm-up
    run caches calib/ and daq/ as pip does at install, and as the reference's numpy and
    scipy are; otherwise every start would compile them from source first.
    """
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    env["DAQD_CONFIG"] = os.devnull
    t = time.perf_counter()
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t
    proc.returncode = os.waitstatus_to_exitcode(status)
    err = proc.stderr.read().decode() if proc.stderr else ""
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(map(str, argv))}: exit {proc.returncode}: {err}")
    return wall, usage.ru_utime + usage.ru_stime, usage.ru_maxrss


def sessions(d: Path) -> tuple[Path, Path]:
    model = default_model()
    s = simulate(model, 300.0, seed=33, truth=TRUTH)
    idx = np.linspace(0, len(s.t_s) - 1, 450).round().astype(int)
    small = d / "s450.mcap"
    write_mcap(small, s.t_s[idx], s.counts[idx], start_ns=1_765_000_000_000_000_000)
    s = simulate(model, 3600.0, seed=34, truth=TRUTH)
    big = d / "s72k.mcap"
    write_mcap(big, s.t_s, s.counts, start_ns=1_765_000_000_000_000_000)
    return small, big


def measure(repeat: int) -> str:
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        small, big = sessions(d)
        cases = {
            "450 samples, --gains S3=3.731": [str(small), "--gains", "S3=3.731"],
            "450 samples, no --gains (gain fitted)": [str(small)],
            "72,000 samples, --gains S3=3.731": [str(big), "--gains", "S3=3.731"],
        }
        times: dict[str, list[tuple[float, float, int]]] = {"reference": []}
        times.update({k: [] for k in cases})
        run(REFERENCE)                                   # warm the file cache and .pyc
        for k, argv in cases.items():
            run([str(DAQCTL), "recalibrate", "--from", *argv, "--dry-run",
                 "--state-dir", str(d / "warm")])
        for i in range(repeat):
            times["reference"].append(run(REFERENCE))
            for k, argv in cases.items():
                state = d / f"state-{i}-{len(times[k])}"
                times[k].append(run([str(DAQCTL), "recalibrate", "--from", *argv,
                                     "--state-dir", str(state)]))
                shutil.rmtree(state, ignore_errors=True)
    ref_wall = statistics.median(t[0] for t in times["reference"])
    ref_cpu = statistics.median(t[1] for t in times["reference"])
    ratio = {k: statistics.median(t[0] for t in times[k]) / ref_wall for k in cases}
    small, big = "450 samples, --gains S3=3.731", "72,000 samples, --gains S3=3.731"
    big_rss = max(t[2] for t in times[big]) / 1024

    def verdict(ok: bool) -> str:
        return "met" if ok else "**not met**"

    targets = (f"Targets: 450 samples {verdict(ratio[small] <= 1.3)} ({ratio[small]:.2f}x "
               f"of 1.3x); 72,000 samples {verdict(ratio[big] <= 4.5)} ({ratio[big]:.2f}x of "
               f"4.5x), RSS {verdict(big_rss < 300)} ({big_rss:.0f} MB of 300 MB).")
    rows = [f"| reference: `python -c \"import numpy, scipy.optimize, mcap.reader\"` | "
            f"{ref_wall:.2f} s | {ref_cpu:.2f} s | 1 | 1 | "
            f"{max(t[2] for t in times['reference']) / 1024:.0f} MB |"]
    for k in cases:
        wall = statistics.median(t[0] for t in times[k])
        cpu = statistics.median(t[1] for t in times[k])
        rss = max(t[2] for t in times[k]) / 1024
        rows.append(f"| `daqctl recalibrate`, {k} | {wall:.2f} s | {cpu:.2f} s | "
                    f"**{wall / ref_wall:.2f}** | {cpu / ref_cpu:.2f} | {rss:.0f} MB |")
        print(rows[-1], flush=True)
    now = dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    return "\n".join([
        SECTION, "",
        f"`bench/bench_recalibrate.py --repeat {repeat}`, {now}, {machine()}; the "
        "machine was shared with other jobs (the CPU ratio is the steadier one). Each "
        "row is a new process from start to exit, run alternately with the reference; "
        "medians of the runs, peak RSS the largest. Python's bytecode cache is on for "
        "every measured process: the warm-up run caches calib/ and daq/ as an installed "
        "daqctl has them (pip compiles at install) and as the reference's numpy and scipy "
        "are (runs before 15:20 UTC on 2026-12-17 had PYTHONDONTWRITEBYTECODE=1 from the "
        "environment, so every daqctl start compiled calib/ and daq/ from source). "
        "Targets (issue 10): 450 samples within 1.3x the reference, 72,000 samples within "
        "4.5x and under 300 MB.", "",
        "| command | wall | CPU | wall ratio | CPU ratio | peak RSS |",
        "|---|---:|---:|---:|---:|---:|", *rows, "", targets, ""])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--write-docs", action="store_true")
    args = ap.parse_args()
    text = measure(args.repeat)
    publish(SECTION, text.splitlines(), args.write_docs)
    return 0


if __name__ == "__main__":
    sys.exit(main())
