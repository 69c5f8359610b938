"""What ``[calibration] auto`` costs daqd, and the headline case end to end.

Run ``.venv/bin/python -m bench.bench_auto_daemon`` (60 s per case, 3 rounds) or
``--quick`` (20 s, 1 round); ``--write-docs`` replaces the "## Autonomous calibration
in daqd" section of docs/benchmarks.md.

A real ``daqd`` on the sim driver at 20 Hz in real time, v1 in force (the four offsets
fitted with ``daqctl recalibrate --from`` a minute of simulated hand motion at the true
values), the arm at the true values, records a session over each case's window:

- ``off``: ``auto = "off"`` (the baseline);
- ``propose``: ``auto = "propose"``: its worker process collecting (one sample in four
  offered while no fit is pending: the set is full after four minutes, and the window
  starts once it is), no drift, so no fit.

For each: CPU of daqd and of its child processes (the worker, multiprocessing's
resource tracker), user + system from ``/proc/PID/stat`` over the window, % of one
core; the acquisition loop's timing from the session's ``/lvdt/raw`` arrival stamps
(``|interval - 50 ms|``, p50/p99/max in ms); samples missing, writer-queue overflows.
The cases run in turn, each figure the median over the rounds.

The headline: v1 in force, LVDT 2's offset 0.6 mm off (``[driver.truth] d02 =
97.6``), ``auto = "propose"``, the sim at ``speed = 8``: seconds of motion from the
start to the proposal (``status``'s ``auto.proposal``), its d02 and 1-sigma against the
truth, per seed.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from calib.auto import IDLE_STRIDE
from calib.guide import DEFAULT_CAPACITY
from daq.control import request
from daq.harness import Daqd

from .bench_liveview import cpu_s
from .publish import machine, raw_arrivals, write_section


def make_v1(work: Path) -> Path:
    """A state directory with v1: the offsets fitted from a minute at the true values
    (tests/test_daemon_auto.py's too)."""
    cli = [sys.executable, "-m", "daq.cli"]
    subprocess.run([*cli, "simulate", "--seconds", "60", "--seed", "1", "--out",
                    work / "minute.mcap"], check=True, capture_output=True, timeout=120)
    subprocess.run([*cli, "recalibrate", "--from", work / "minute.mcap", "--state-dir",
                    work / "v1"], check=True, capture_output=True, timeout=120)
    return work / "v1"


def children(pid: int) -> list[int]:
    out = subprocess.run(["ps", "-o", "pid=", "--ppid", str(pid)], capture_output=True,
                         text=True).stdout
    return [int(p) for p in out.split()]


def tree_cpu_s(pid: int, pids: list[int]) -> float:
    return cpu_s(pid) + sum(cpu_s(p) for p in pids)


def run_case(work: Path, v1: Path, case: str, seconds: float, n: int) -> dict:
    case_dir = work / f"{case}-{n}"
    shutil.copytree(v1, case_dir / "state")
    daqd = Daqd(case_dir, driver='name = "sim"\nseed = 5',
                extra=f'\n[calibration]\nauto = "{case}"\n').start()
    try:
        # idle, one sample in IDLE_STRIDE is offered: the set is full after 4 minutes
        deadline = time.monotonic() + 120 + IDLE_STRIDE * DEFAULT_CAPACITY / 20.0
        while case != "off" and request(daqd.socket, "status")["auto"]["poses"] < DEFAULT_CAPACITY:
            assert time.monotonic() < deadline, "the collected set did not fill"
            time.sleep(1.0)
        kids = children(daqd.pid)
        c0, w0, t0 = cpu_s(daqd.pid), tree_cpu_s(daqd.pid, kids) - cpu_s(daqd.pid), \
            time.monotonic()
        info = request(daqd.socket, "record_start", name=case, duration_s=seconds)
        time.sleep(seconds + 1.5)
        c1, w1, t1 = cpu_s(daqd.pid), tree_cpu_s(daqd.pid, kids) - cpu_s(daqd.pid), \
            time.monotonic()
        st = request(daqd.socket, "status")
    finally:
        daqd.stop()
    arrivals = raw_arrivals([Path(info["path"])])["arrival"]
    dev = np.abs(np.diff(arrivals) - 50e6) / 1e6
    wall = t1 - t0
    return {"daqd": 100 * (c1 - c0) / wall, "workers": 100 * (w1 - w0) / wall,
            "p50": float(np.percentile(dev, 50)), "p99": float(np.percentile(dev, 99)),
            "max": float(dev.max()), "missing": st["drops"]["missing"],
            "overflows": st["drops"]["queue_overflows"], "fits": st["auto"].get("fits", {})}


def headline(work: Path, v1: Path, seed: int) -> dict:
    case_dir = work / f"slip-{seed}"
    shutil.copytree(v1, case_dir / "state")
    daqd = Daqd(case_dir, driver=f'name = "sim"\nseed = {seed}\nspeed = 8\n'
                                 '[driver.truth]\nd02 = 97.6',
                extra='\n[calibration]\nauto = "propose"\n').start()
    try:
        deadline = time.monotonic() + 120
        named_s = None                         # when the drift watch named LVDT 2
        while not (st := request(daqd.socket, "status"))["auto"]["proposal"]:
            assert time.monotonic() < deadline, st["auto"]
            if named_s is None and (st["calibration_health"] or {}).get("suspect_lvdt") == 2:
                named_s = st["samples"] / 20.0
            time.sleep(0.25)
        version = st["auto"]["proposal"]["version"]
        doc = json.loads(daqd.ctl("calib", "show", str(version), "--json").stdout)
    finally:
        daqd.stop()
    d02, sigma = doc["parameters"]["d02"], doc["std"]["d02"]
    return {"seed": seed, "motion_s": st["samples"] / 20.0, "named_s": named_s, "d02": d02, "sigma": sigma,
            "z": (d02 - 97.6) / sigma, "message": st["auto"]["proposal"]["message"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="20 s per case, 1 round")
    ap.add_argument("--rounds", type=int, default=None, help="the cases this many times (3)")
    ap.add_argument("--seeds", type=int, default=3, help="headline runs (3)")
    ap.add_argument("--write-docs", action="store_true")
    args = ap.parse_args()
    seconds = 20.0 if args.quick else 60.0
    rounds = args.rounds or (1 if args.quick else 3)
    cases = ("off", "propose")
    load0 = os.getloadavg()[0]
    runs: dict[str, list[dict]] = {c: [] for c in cases}
    with tempfile.TemporaryDirectory(prefix="bench-auto-daemon-") as tmp:
        work = Path(tmp)
        v1 = make_v1(work)
        for n in range(rounds):
            for c in cases:
                runs[c].append(run_case(work, v1, c, seconds, n))
        slips = [headline(work, v1, seed) for seed in range(11, 11 + args.seeds)]
    load1 = os.getloadavg()[0]

    def med(rs: list[dict], key: str) -> float:
        return float(np.median([r[key] for r in rs]))

    lines = ["| auto | daqd CPU % | worker processes CPU % | total % | loop p50 / p99 / "
             "max ms (median) | p99 of each round | missing | overflows | fits |",
             "|---|---|---|---|---|---|---|---|---|"]
    for c in cases:
        rs = runs[c]
        total = float(np.median([r["daqd"] + r["workers"] for r in rs]))
        per_round = ", ".join(f"{r['p99']:.1f}" for r in rs)
        lines.append(f"| {c} | {med(rs, 'daqd'):.2f} | {med(rs, 'workers'):.2f} | "
                     f"{total:.2f} | {med(rs, 'p50'):.2f} / {med(rs, 'p99'):.2f} / "
                     f"{med(rs, 'max'):.1f} | {per_round} | "
                     f"{sum(r['missing'] for r in rs)} | {sum(r['overflows'] for r in rs)} | "
                     f"{sum(sum(r['fits'].values()) for r in rs)} |")
    extra = [p["daqd"] + p["workers"] - o["daqd"] - o["workers"]
             for p, o in zip(runs["propose"], runs["off"])]
    lines += ["", "The extra of `auto = \"propose\"` over `\"off\"` (worker included), "
              "round by round: " + ", ".join(f"{e:+.2f}" for e in extra) + " % of a core "
              "(the issue's bound: 1 %)."]
    slip_lines = ["| seed | the watch named LVDT 2 (s) | motion to the proposal (s) | "
                  "d02 (mm) | 1-sigma (mm) | z against 97.6 |", "|---|---|---|---|---|---|"]
    slip_lines += [f"| {s['seed']} | "
                   + ("-" if s["named_s"] is None else f"{s['named_s']:.0f}")
                   + f" | {s['motion_s']:.0f} | {s['d02']:.4f} | "
                   f"{s['sigma']:.4f} | {s['z']:+.2f} |" for s in slips]
    text = ("## Autonomous calibration in daqd\n\n"
            f"`bench/bench_auto_daemon.py{' --quick' if args.quick else ''}`, "
            f"{time.strftime('%Y-%m-%d', time.gmtime())}, {machine()}; load average "
            f"{load0:.1f} at the start, {load1:.1f} at the end (other work on the "
            f"machine). daqd on the sim driver at 20 Hz in real time, v1 in force, no "
            f"drift; {seconds:g} s recorded per case after the auto-calibrator's set is "
            f"full, the cases in turn, {rounds} round(s), each figure the median. CPU: "
            "user + system over the window, % of one core; the worker processes are "
            "daqd's children (the auto-calibrator's worker at nice 10 and "
            "multiprocessing's resource tracker). Loop: `|interval - 50 ms|` of the "
            "recorded `/lvdt/raw` arrival stamps.\n\n" + "\n".join(lines) + "\n\n"
            "The headline end to end: v1 in force, LVDT 2's offset 0.6 mm off (`d02 = "
            "97.6`), `auto = \"propose\"`, the sim at `speed = 8`; seconds of motion "
            "from daqd's start (the watch's window included) to the proposal, and the "
            "proposed version's d02 and 1-sigma (the fit's own with the spread of the "
            "parameters held at v1's values):\n\n" + "\n".join(slip_lines) + "\n\n"
            f"What a technician reads: \"{slips[0]['message']}\".\n")
    print(text)
    if args.write_docs:
        write_section("## Autonomous calibration in daqd", text)


if __name__ == "__main__":
    main()
