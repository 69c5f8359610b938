"""Raw-sample files, data gates, the calibration store and ``daqctl recalibrate`` timed.

How long reading a long session takes before a fit starts (CSV and MCAP, complete
and truncated), the data gates and the post-fit sensor agreement, writing versions,
and one recalibration end to end split into its steps. Run
``.venv/bin/python -m bench.bench_rawfile [--quick] [--no-write]``; it rewrites the
``## Raw files, gates and the calibration store`` section of docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as dt
import io
import tempfile
import time
from pathlib import Path

from calib import estimate
from calib.model import default_model
from calib.quality import check_consistency, check_samples
from calib.simulate import simulate
from calib.store import CalibrationStore
from daq.cli.main import main as daqctl
from daq.rawfile import read_raw, write_csv, write_mcap

from .publish import machine, write_section

SECTION = "## Raw files, gates and the calibration store"


def best(fn, repeats: int) -> float:
    """Best wall time of ``repeats`` calls, seconds."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def run(quick: bool) -> tuple[list[tuple[str, str, str]], list[tuple[str, float]]]:
    model = default_model()
    minutes = (10,) if quick else (5, 60)
    repeats = 2 if quick else 3
    rows: list[tuple[str, str, str]] = []
    tmp = Path(tempfile.mkdtemp(prefix="bench-rawfile-"))
    for m in minutes:
        sim = simulate(model, 60.0 * m, seed=1, truth={"d03": 100.7})
        n = len(sim.t_s)
        csv, mc = tmp / f"s{m}.csv", tmp / f"s{m}.mcap"
        label = f"{m} min ({n:,} samples)"
        def timed(step: str, fn) -> None:  # noqa: ANN001 - a callable to time
            rows.append((label, step, f"{best(fn, repeats):.3f} s"))

        timed("write CSV", lambda: write_csv(csv, sim.t_s, sim.counts))
        timed("write MCAP", lambda: write_mcap(mc, sim.t_s, sim.counts, start_ns=0))
        timed("read CSV", lambda: read_raw(csv))
        timed("read MCAP", lambda: read_raw(mc))
        cut = tmp / f"cut{m}.mcap"
        data = mc.read_bytes()
        cut.write_bytes(data[: len(data) * 2 // 3])
        timed("read MCAP cut at 2/3", lambda: read_raw(cut))
        timed("data gates", lambda: check_samples(sim.counts, n_params=7))
        fitted = model.with_values({"d03": 100.7})
        timed("sensor agreement (post-fit)", lambda: check_consistency(sim.counts, fitted))
        rows.append((label, "file size CSV / MCAP",
                     f"{csv.stat().st_size / 1e6:.2f} / {mc.stat().st_size / 1e6:.2f} MB"))

    store = CalibrationStore(tmp / "state")
    k = 20 if quick else 100
    t0 = time.perf_counter()
    for _ in range(k):
        store.write(parameters=model.as_dict(), std={"d01": 0.01}, identified=["d01"],
                    fit={"method": "ml"})
    per = (time.perf_counter() - t0) / k
    rows.append(("store", f"write + activate a version ({k} in a row, fsync'ed)",
                 f"{1e3 * per:.2f} ms each"))
    rows.append(("store", "read the active version",
                 f"{1e3 * best(store.active, repeats):.2f} ms"))

    # one recalibration, step by step, on 5 minutes of motion
    sim = simulate(model, 300.0, seed=2, truth={"d03": 100.7})
    mc = tmp / "recal.mcap"
    write_mcap(mc, sim.t_s, sim.counts, start_ns=0)
    steps: list[tuple[str, float]] = []
    t0 = time.perf_counter()
    raw = read_raw(mc)
    steps.append(("read MCAP", time.perf_counter() - t0))
    t0 = time.perf_counter()
    report = check_samples(raw.counts, n_params=4, status=raw.status)
    steps.append(("data gates", time.perf_counter() - t0))
    t0 = time.perf_counter()
    result = estimate.fit(raw.counts[report.usable], model, "offsets")
    steps.append(("fit (ml, offsets, all samples)", time.perf_counter() - t0))
    t0 = time.perf_counter()
    check_consistency(raw.counts[report.usable], result.model)
    steps.append(("sensor agreement", time.perf_counter() - t0))
    t0 = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()):
        code = daqctl(["recalibrate", "--from", str(mc), "--state-dir", str(tmp / "s2"),
                       "--json"])
    assert code == 0
    steps.append(("daqctl recalibrate --json, whole command in-process",
                  time.perf_counter() - t0))
    return rows, steps


def render(rows, steps, quick: bool) -> str:
    now = dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    out = [SECTION, "",
           f"`bench/bench_rawfile.py{' --quick' if quick else ''}`, {now}, {machine()}; "
           "the machine was shared with other jobs. Best of 2-3 runs. Simulated hand "
           "motion at 20 Hz.", "",
           "| data | step | time |", "|---|---|---:|"]
    out += [f"| {a} | {b} | {c} |" for a, b, c in rows]
    out += ["", "One recalibration after an LVDT replacement (5 minutes, 6,000 samples, "
            "offsets):", "", "| step | time |", "|---|---:|"]
    out += [f"| {name} | {t:.3f} s |" for name, t in steps]
    out.append("")
    return "\n".join(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="10 minutes of samples, fewer repeats")
    ap.add_argument("--no-write", action="store_true", help="print only")
    args = ap.parse_args()
    rows, steps = run(args.quick)
    text = render(rows, steps, args.quick)
    print(text)
    if not args.no_write:
        write_section(SECTION, text)


if __name__ == "__main__":
    main()
