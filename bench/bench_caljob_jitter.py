"""Acquisition jitter while a live recalibration's worker fits, before and after a change.

Run ``.venv/bin/python -m bench.bench_caljob_jitter`` (about 6 minutes) or ``--quick``;
``--before REV`` (default ``f79bd64``, main before the worker took one BLAS thread and
the unit allowed setpriority) and ``--after REV`` (default ``HEAD``) are run from
``git archive``; ``--rounds N`` (3) alternates the two, so that other load on this shared machine falls
on both alike; ``--write-docs`` replaces the "## Calibration worker and acquisition
jitter" section of docs/benchmarks.md.

Each run is a real ``daqd`` on the sim driver in real time (20 Hz), inside the seccomp
filter ``daqd.service`` asks for (built from that revision's own unit by
``tests/sandbox.py``, as systemd 252 builds it; without seccomp, plain),
recording one session: a quiet window, then a ``recalibrate --live`` job fitting
offsets and geometry that ends at its duration with a decision of seconds. From the
session (read through :mod:`daq.mcapfile`, CRCs checked) and its
``/calibration/progress`` records, three windows by log time:

- ``no job``: the quiet recording before the job started;
- ``job, selecting``: the job's progress records say ``running`` (pose selection);
- ``job, fitting``: they say ``deciding`` (a fit of the decision runs; with a target
  of 0.001 mm an accepted fit is followed by more motion and another fit, so a run
  has several).

In each, the arrival intervals of ``/lvdt/raw`` (the ``arrival`` stamp: when the
acquisition loop read the sample; log times come from the board's clock, so the
recording itself is unaffected) as ``|interval - 50 ms|`` p50/p99/max, and samples
missing (seq). The worker's niceness and thread count are read from ``/proc`` while it
selects poses.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
#: The seccomp launcher of daqd.service (tests/sandbox.py), run as a script.
LAUNCHER = ROOT / "tests" / "sandbox.py"

from daq.harness import Daqd
from daq.mcapfile import read_mcap_file

from .publish import machine, raw_arrivals, write_section

TITLE = "## Calibration worker and acquisition jitter"
FINAL = ("accepted", "refused", "cancelled", "failed")
PERIOD_NS = 50_000_000


def export(rev: str, into: Path) -> Path:
    """The tree of ``rev`` (``git archive``) in ``into``."""
    into.mkdir(parents=True)
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", rev], check=True,
                             capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive, check=True)
    return into


def sandbox(tree: Path, work: Path) -> list[str]:
    """The launcher argv that puts a program under ``tree``'s daqd.service filter, or []
    where seccomp is not available (tests/sandbox.py, run as a script both to build the
    policy from the unit and to launch)."""
    built = subprocess.run([sys.executable, str(LAUNCHER), "--policy-of",
                            str(tree / "systemd" / "daqd.service")],
                           capture_output=True, text=True)
    if built.returncode != 0:                  # no systemd-analyze: run without the filter
        return []
    path = work / f"policy-{tree.name}.json"
    path.write_text(built.stdout)
    argv = [sys.executable, str(LAUNCHER), str(path)]
    trial = subprocess.run([*argv, sys.executable, "-c", "pass"], capture_output=True)
    return argv if trial.returncode == 0 else []


def proc_fields(pid: int) -> list[str]:
    return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()


def worker_of(pid: int) -> int | None:
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            kids = [int(x) for x in (task / "children").read_text().split()]
        except OSError:
            continue
        for kid in kids:
            try:
                if b"spawn_main" in Path(f"/proc/{kid}/cmdline").read_bytes():
                    return kid
            except OSError:
                pass
    return None


def one_run(tree: Path, launcher: list[str], work: Path, quiet_s: float,
            job_s: float) -> dict:
    """One daqd of ``tree``: quiet window, then a job; the session's windows."""
    run_dir = Path(tempfile.mkdtemp(prefix="dqj", dir="/tmp"))
    state = work / f"state-{tree.name}-{time.monotonic_ns()}"
    state.mkdir()
    (run_dir / "run").mkdir()
    daqd = Daqd(state, text='[driver]\nname = "sim"\nseed = 11\n[driver.truth]\n'
                f'd03 = 100.7\nS3 = 3.731\n[paths]\nstate_dir = "{state}"\n'
                f'runtime_dir = "{run_dir / "run"}"\n',
                state=state, socket=run_dir / "run" / "daqd.sock",
                command=[*launcher, sys.executable, "-m", "daq.daemon"],
                env={"PYTHONPATH": str(tree), "OPENBLAS_NUM_THREADS": None,
                     "OMP_NUM_THREADS": None, "MKL_NUM_THREADS": None},
                cwd=tree, stop_timeout=60.0)
    worker: dict = {}
    with daqd.start(timeout=60.0):
        info = daqd.call("record_start", name="jitter")
        time.sleep(quiet_s)
        daqd.call("recalibrate_start", params="offsets,geometry", duration_s=job_s,
                  target_sigma_mm=0.001, replaced=3, gains={"S3": 3.731})
        while True:
            st = daqd.call("recalibrate_status")
            if st["state"] == "running" and not worker:
                kid = worker_of(daqd.pid)
                if kid is not None:
                    status = Path(f"/proc/{kid}/status").read_text()
                    worker = {"nice": int(proc_fields(kid)[16]),
                              "threads": int(re.search(r"^Threads:\s+(\d+)", status,
                                                       re.M).group(1))}
            if st["state"] in FINAL:
                break
            time.sleep(0.5)
        time.sleep(1.0)
        daqd.call("record_stop")
        drops = daqd.call("status")["drops"]
    from daq.session import find_session
    parts = find_session(state / "sessions", info["id"]).files  # the job finished a part
    windows = session_windows([state / "sessions" / f for f in parts])
    return {"windows": windows, "worker": worker, "drops": drops, "job": st["state"],
            "kept": st["kept_poses"], "sandboxed": bool(launcher)}


def session_windows(files: list[Path]) -> dict:
    """Arrival intervals (ns, each with the log time of its second sample) and seq
    steps per window."""
    raw = raw_arrivals(files)
    a, t, s = raw["arrival"], raw["log_time"], raw["seq"]
    progress = []
    for f in files:
        c = read_mcap_file(f, channels_of={"/calibration/progress"})
        assert not c.data_lost, f"{f}: {c.damage}"
        progress += [(m.log_time, json.loads(m.data)["state"]) for m in c.messages]
    progress.sort()
    job_start = progress[0][0]
    # each progress record (every 0.5 s) says what the worker is doing until the next
    when = np.array([lt for lt, _ in progress], dtype=np.int64)
    what = [state for _, state in progress]
    label = np.full(len(t), "", dtype=object)
    label[t < job_start] = "no job"
    k = np.searchsorted(when, t, side="right") - 1
    inside = (k >= 0) & (k < len(when) - 1)
    for i in np.flatnonzero(inside):
        label[i] = {"running": "job, selecting", "deciding": "job, fitting"}.get(what[k[i]], "")
    out = {}
    for name in ("no job", "job, selecting", "job, fitting"):
        sel = np.flatnonzero(label[1:] == name)          # intervals ending in the window
        out[name] = {"intervals": (np.diff(a)[sel]).tolist(),
                     "missing": int(np.sum((np.diff(s)[sel] % 65536) - 1)),
                     "seconds": len(sel) * PERIOD_NS / 1e9}
    return out


def summary(runs: list[dict]) -> dict:
    """Per window: all rounds' intervals pooled."""
    out = {}
    for name in runs[0]["windows"]:
        iv = np.concatenate([np.array(r["windows"][name]["intervals"], dtype=np.int64)
                             for r in runs])
        dev = np.abs(iv - PERIOD_NS) / 1e6 if len(iv) else np.full(1, np.nan)
        out[name] = {"n": int(len(iv)), "p50": float(np.percentile(dev, 50)),
                     "p99": float(np.percentile(dev, 99)), "max": float(dev.max()),
                     "missing": sum(r["windows"][name]["missing"] for r in runs),
                     "seconds": sum(r["windows"][name]["seconds"] for r in runs)}
    return out


def render(args: argparse.Namespace, results: dict[str, list[dict]]) -> str:
    before, after = summary(results["before"]), summary(results["after"])
    wb, wa = results["before"][0]["worker"], results["after"][0]["worker"]
    sand = all(r["sandboxed"] for rs in results.values() for r in rs)
    rows = []
    for label, s in (("before", before), ("after", after)):
        for name, w in s.items():
            rows.append(f"| {label} | {name} | {w['seconds']:.0f} s | {w['n']} | "
                        f"{w['p50']:.2f} / {w['p99']:.2f} / {w['max']:.2f} | {w['missing']} |")
    ratio = {lab: s["job, fitting"]["p99"] / s["no job"]["p99"]
             for lab, s in (("before", before), ("after", after))}
    drops = [r["drops"] for rs in results.values() for r in rs]
    return f"""{TITLE}

`bench/bench_caljob_jitter.py{' --quick' if args.quick else ''} --rounds {args.rounds}`,
{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, {machine()}; the machine shared
with other work (load average {os.getloadavg()[0]:.1f} at the end). Both revisions in one run,
alternating, {args.rounds} daqd runs each, every one
{'inside the seccomp filter of its own `daqd.service` (as systemd 252 builds it)' if sand else 'without the seccomp filter (not available here)'}:
`before` is `{args.before}` (the worker's OpenBLAS with a thread per core, and the unit
refusing its `setpriority`), `after` `{args.after}` (one BLAS/OpenMP thread, nice 10
allowed). Each run: a real daqd on the sim driver at 20 Hz, a {args.quiet:g} s quiet
recording, then a `recalibrate --live` job fitting offsets and geometry for
at most {args.job:g} s (target 0.001 mm: it ends at its duration, or at a refusal).
The windows are by log time in the recording: `no job` the quiet recording before the
job; then by the job's progress records (every 0.5 s): `job, selecting` while they say
`running`, `job, fitting` while they say `deciding` (the fits of its decisions). Arrival interval minus 50 ms (what the acquisition loop saw; log times
come from the board's clock), pooled over the runs:

| revision | window | span | intervals | \\|interval - 50 ms\\| p50 / p99 / max (ms) | missing |
|---|---|---|---|---|---|
{chr(10).join(rows)}

p99 during the fit over p99 without a job: before {ratio['before']:.2f}, after
{ratio['after']:.2f}; after over before during the fit:
{after['job, fitting']['p99'] / before['job, fitting']['p99']:.2f} (p99). Jobs ended:
before {', '.join(r['job'] + f" ({r['kept']} poses kept)" for r in results['before'])};
after {', '.join(r['job'] + f" ({r['kept']} poses kept)" for r in results['after'])}.
The fit windows are short (the jobs' decisions take seconds), so their p99 is close
to their maximum; compare runs, not single figures. The worker while it selects poses
(from `/proc`): before nice {wb.get('nice')},
{wb.get('threads')} threads; after nice {wa.get('nice')}, {wa.get('threads')} thread(s).
The daemon's drop counters after each run: {json.dumps(drops)}.
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--before", default="f79bd64")
    ap.add_argument("--after", default="HEAD")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--write-docs", action="store_true")
    args = ap.parse_args()
    for attr in ("before", "after"):          # the text names commits, not HEAD
        setattr(args, attr, subprocess.run(
            ["git", "-C", str(ROOT), "rev-parse", "--short", getattr(args, attr)],
            check=True, capture_output=True, text=True).stdout.strip())
    args.quiet, args.job = (15.0, 20.0) if args.quick else (30.0, 70.0)
    results: dict[str, list[dict]] = {"before": [], "after": []}
    with tempfile.TemporaryDirectory() as d:
        work = Path(d)
        trees = {"before": export(args.before, work / "before"),
                 "after": export(args.after, work / "after")}
        launchers = {k: sandbox(t, work) for k, t in trees.items()}
        for i in range(args.rounds):
            for label in (("before", "after") if i % 2 == 0 else ("after", "before")):
                r = one_run(trees[label], launchers[label], work, args.quiet, args.job)
                print(label, json.dumps({k: v for k, v in r.items() if k != "windows"}),
                      {n: summary([r])[n] for n in r["windows"]}, flush=True)
                results[label].append(r)
    text = render(args, results)
    print(text)
    if args.write_docs:
        write_section(TITLE, text)


if __name__ == "__main__":
    main()
