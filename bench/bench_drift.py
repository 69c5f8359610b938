"""The drift watch (calib/drift.py, run by daq/daemon/health.py): false alarms over an hour, time to name a 0.3 mm shift.

1. No false alarm: an hour of simulated hand motion judged under (a) the true model
   and (b) a calibration fitted from a separate 5-minute session (its own errors of a
   few hundredths of a mm), evaluated once a second as the daemon does; counted: any
   ``suspect`` verdict.
2. Time to name: a minute of motion under a right calibration, then one LVDT's offset
   moves by +0.3 mm (each of the four, several seeds); the seconds of motion after the
   move until the verdict names that LVDT, and any verdict naming another.
3. Cost: CPU of the watch thread per second of data, and of ``on_sample`` (what the
   20 Hz loop pays).

Prints a markdown section; ``--write-docs`` puts it in docs/benchmarks.md.

    .venv/bin/python -m bench.bench_drift [--quick] [--write-docs]
"""

from __future__ import annotations

import argparse
import tempfile
import time

import numpy as np

from calib.estimate import fit
from calib.model import default_model
from calib.simulate import simulate
from calib.drift import MIN_MOTION_S, WINDOW_S, Z_OK, Z_SUSPECT, DriftWindow
from daq.daemon.calibration_in_force import ActiveCalibration, load_active_calibration
from daq.daemon.health import DriftWatch
from daq.daemon.listeners import TaggedSample
from drivers.base import Sample

from .publish import machine, write_section

STEP = 20                                  # samples per evaluation: 1 s at 20 Hz


def _run(cal: ActiveCalibration, counts: np.ndarray, window: DriftWindow | None = None):
    w = window or DriftWindow(cal.model, cal.label)
    verdicts = []
    for i in range(0, len(counts), STEP):
        w.add(counts[i:i + STEP])
        verdicts.append(w.verdict())
    return w, verdicts


def false_alarms(model, seconds: float) -> list[tuple[str, int, float, float]]:
    truth = load_active_calibration(tempfile.mkdtemp(), model)
    cal_session = simulate(model, 300.0, seed=901)
    fitted = fit(cal_session.counts, model, ("d01", "d02", "d03", "d04"), poses="all")
    calibrated = ActiveCalibration(fitted.model, 1, "{}", "v1 (5-minute fit)")
    err = max(abs(fitted.model.values[n] - model.values[n]) for n in fitted.names)
    out = []
    s = simulate(model, seconds, seed=902)
    for name, cal in (("true model", truth), (f"fitted (max offset error {err:.3f} mm)",
                                              calibrated)):
        t0 = time.process_time()
        _, verdicts = _run(cal, s.counts)
        cpu = time.process_time() - t0
        z = max(v.z or 0.0 for v in verdicts)
        out.append((name, sum(v.status == "suspect" for v in verdicts), z, cpu / seconds))
    return out


def time_to_name(model, seeds: int) -> tuple[list[float], int, int]:
    cal = load_active_calibration(tempfile.mkdtemp(), model)
    times, wrong, missed = [], 0, 0
    for lvdt in (1, 2, 3, 4):
        name = f"d0{lvdt}"
        for k in range(seeds):
            before = simulate(model, 60.0, seed=1000 + 10 * lvdt + k)
            after = simulate(model, 90.0, seed=2000 + 10 * lvdt + k,
                             truth={name: model.values[name] + 0.3})
            w, _ = _run(cal, before.counts)
            named_at = None
            kept = 0
            for i in range(0, len(after.counts), STEP):
                kept += w.add(after.counts[i:i + STEP])
                v = w.verdict()
                if v.suspect_lvdt not in (None, lvdt):
                    wrong += 1
                if v.suspect_lvdt == lvdt:
                    named_at = kept / model.rate_hz
                    break
            if named_at is None:
                missed += 1
            else:
                times.append(named_at)
    return times, wrong, missed


def loop_cost(model) -> tuple[float, float]:
    cal = load_active_calibration(tempfile.mkdtemp(), model)
    s = simulate(model, 120.0, seed=5)
    watch = DriftWatch(lambda level, msg: None)
    items = [TaggedSample(Sample(counts=tuple(int(x) for x in c), seq=i, status=0,
                                 t_mono_ns=i, t_wall_ns=i), cal)
             for i, c in enumerate(s.counts)]
    runs = []
    for _ in range(5):                     # the least disturbed of five runs of 2000
        t0 = time.perf_counter_ns()
        for it in items[:2000]:
            watch.on_sample(it)
        runs.append((time.perf_counter_ns() - t0) / 2000)
        watch._box.drain()
    per_sample_ns = min(runs)
    t0 = time.thread_time()
    for i in range(0, len(items), STEP):
        for it in items[i:i + STEP]:
            watch.on_sample(it)
        watch.step()
    per_second = (time.thread_time() - t0) / (len(items) / model.rate_hz)
    return per_sample_ns, per_second


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="5 minutes and 1 seed per LVDT")
    ap.add_argument("--write-docs", action="store_true")
    a = ap.parse_args()
    model = default_model()
    seconds = 300.0 if a.quick else 3600.0
    seeds = 1 if a.quick else 5
    alarms = false_alarms(model, seconds)
    times, wrong, missed = time_to_name(model, seeds)
    per_sample_ns, per_second = loop_cost(model)
    lines = [
        "## Drift watch",
        "",
        f"{machine()}; {time.strftime('%Y-%m-%d')}; `bench/bench_drift.py`"
        + (" --quick" if a.quick else "") + ". Window "
        f"{WINDOW_S:g} s of motion, verdicts after {MIN_MOTION_S:g} s, suspect above z = "
        f"{Z_SUSPECT:g} (ok again below {Z_OK:g}); evaluated once a second.",
        "",
        f"False alarms over {seconds / 60:.0f} minutes of simulated hand motion:",
        "",
        "| calibration in force | suspect verdicts | largest z | watch CPU per s of data |",
        "|---|---|---|---|",
    ]
    for name, n, z, cpu in alarms:
        lines.append(f"| {name} | {n} of {int(seconds)} | {z:.1f} | {1e3 * cpu:.1f} ms |")
    t = np.array(times)
    lines += [
        "",
        f"A +0.3 mm offset shift in one LVDT after a minute of motion under a right "
        f"calibration ({4 * seeds} runs, each LVDT {seeds}x): named after "
        + (f"{t.min():.1f} / {np.median(t):.1f} / {t.max():.1f} s of motion (min / median / "
           f"max)" if len(t) else "never")
        + f"; {missed} runs not named within 90 s; {wrong} verdicts naming another LVDT.",
        "",
        f"What the 20 Hz loop pays: `on_sample` {per_sample_ns:.0f} ns per sample (one "
        f"`deque.append`; the least disturbed of five runs); the watch thread "
        f"{1e3 * per_second:.1f} ms of CPU per second of data (thread time, batches of "
        f"{STEP}).",
    ]
    text = "\n".join(lines) + "\n"
    print(text)
    if a.write_docs:
        write_section("## Drift watch", text)


if __name__ == "__main__":
    main()
