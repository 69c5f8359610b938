"""Headroom: the ``sim`` and ``serial`` drivers at 1 kHz (50 times the board's rate).

``serial``: the emulator (another process) streams binary frames at 1 kHz over a pty
with a sent log; this process reads them in the daemon's loop (``read(0.25)`` then
``pop_events()``) for a while and matches every sample against the log: a sample the
emulator sent intact, or had to hold back, that never arrived is lost. ``sim``: the
simulated shoulder in real time at 1 kHz; lost is what its gaps add up to, and it
must keep up (no lag above 20 ms by the end). Both once on a quiet machine and once
with every core busy (one busy-looping process per core). For each: the reading
thread's CPU, the log time's interval jitter (drivers/clock.py), and the resident
memory (VmRSS) and open file descriptors of this process after the driver opened and
before it closed.

Run ``.venv/bin/python -m bench.bench_headroom [--seconds 60] [--quick]`` (``--quick``:
15 s per run); ``--write-docs`` replaces "## Headroom" in docs/benchmarks.md.
"""

from __future__ import annotations

import datetime as dt
import gc
import os
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from drivers.base import open_driver
from drivers.emulator import EmulatorProcess, read_sent_log

from .bench_drivers import against_sent_log
from .load import CONDITIONS, CORES, machine_as, timed_run_args
from .publish import machine, publish

SECTION = "## Headroom"
RATE = 1000.0
#: From this far into a run the log-time jitter is counted again ("settled"): the
#: frames the pty held before the open arrive at once, and their instants with them.
SETTLE_S = 5.0


def rss_kib() -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise RuntimeError("no VmRSS in /proc/self/status")


def open_fds() -> int:
    return len(os.listdir("/proc/self/fd"))


class Received:
    """What the run needs of each sample, in arrays allocated before it starts (so the
    memory measured is the driver's, not a growing list of samples)."""

    def __init__(self, capacity: int) -> None:
        self.n = 0                           # np.full writes every page: resident now
        self.seq = np.full(capacity, -1, dtype=np.int64)
        self.counts = np.full((capacity, 4), -1, dtype=np.int64)
        self.gap = np.full(capacity, -1, dtype=np.int64)
        self.t_mono = np.full(capacity, -1, dtype=np.int64)
        self.arrival = np.full(capacity, -1, dtype=np.int64)

    def add(self, s: Any) -> None:
        i = self.n
        self.seq[i], self.counts[i], self.gap[i] = s.seq, s.counts, s.gap
        self.t_mono[i], self.arrival[i] = s.t_mono_ns, s.arrival_mono_ns
        self.n = i + 1

    def samples(self) -> list[Any]:
        """Stand-ins with the fields bench_drivers.against_sent_log reads."""
        return [SimpleNamespace(seq=int(self.seq[i]), counts=tuple(self.counts[i].tolist()),
                                arrival_wall_ns=0) for i in range(self.n)]


def read_for(drv: Any, seconds: float) -> dict[str, Any]:
    """The daemon's loop for ``seconds``: samples, thread CPU, RSS and fds at both ends."""
    got = Received(int(seconds * RATE * 1.5) + 1000)
    gc.collect()
    start = {"rss": rss_kib(), "fds": open_fds()}
    c0 = time.thread_time()
    t0 = time.monotonic()
    end = t0 + seconds
    while time.monotonic() < end:
        s = drv.read(0.25)
        drv.pop_events()
        if s is not None:
            got.add(s)
    cpu = (time.thread_time() - c0) / (time.monotonic() - t0)
    return {"got": got, "cpu": cpu, "start": start, "end": {"rss": rss_kib(), "fds": open_fds()},
            "stats": drv.stats.as_dict()}


def jitter_p99_us(got: Received, first_s: float = 0.0) -> float:
    """p99 of the log time's |interval - 1 ms|, us, from ``first_s`` into the run."""
    t = got.t_mono[:got.n]
    contiguous = (got.gap[1:got.n] == 0) & (t[1:] - t[0] >= first_s * 1e9)
    iv = np.diff(t)[contiguous].astype(float)
    return float(np.percentile(np.abs(iv - 1e9 / RATE), 99) / 1e3)


def run_serial(seconds: float, tmp: Path, label: str) -> dict[str, Any]:
    link, log = tmp / f"usb-{label}", tmp / f"sent-{label}.jsonl"
    with EmulatorProcess(link, ["--framing", "binary", "--rate", str(RATE), "--seed", "7",
                                "--sent-log", str(log)]):
        with open_driver({"name": "serial", "port": str(link), "rate_hz": RATE}) as drv:
            r = read_for(drv, seconds)
    closed = {"rss": rss_kib(), "fds": open_fds()}
    match = against_sent_log(r["got"].samples(), read_sent_log(log), 65536)
    return dict(r, lost=match["lost"], unsent=match["unsent"], closed=closed,
                expected=seconds * RATE, late=False)


def run_sim(seconds: float) -> dict[str, Any]:
    with open_driver({"name": "sim", "rate_hz": RATE, "seed": 7}) as drv:
        r = read_for(drv, seconds)
    closed = {"rss": rss_kib(), "fds": open_fds()}
    got = r["got"]
    n = got.n
    lost = int(got.gap[:n].sum())
    index = np.cumsum(got.gap[:n] + 1) - 1
    lag = (got.arrival[:n] - got.arrival[0]) / 1e9 - index / RATE
    lag -= lag.min()                              # the earliest sample: on time
    return dict(r, lost=lost, unsent=0, closed=closed, expected=seconds * RATE,
                late=bool(np.median(lag[-n // 10:]) > 0.02), lag_max=float(lag.max()))


def main() -> None:
    args, seconds = timed_run_args(__doc__ or "", SECTION, 60.0, 15.0)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for condition in CONDITIONS:
            for driver in ("sim", "serial"):
                print(f"{driver} {condition}: {seconds:g} s at {RATE:g} Hz", flush=True)
                with machine_as(condition):
                    r = run_sim(seconds) if driver == "sim" else \
                        run_serial(seconds, Path(tmp), condition)
                r["jitter_us"] = jitter_p99_us(r["got"])
                r["settled_us"] = jitter_p99_us(r["got"], SETTLE_S)
                rows.append((driver, condition, r))
                print(f"  received {r['got'].n} of ~{r['expected']:.0f}, lost {r['lost']} "
                      f"(unsent {r['unsent']}), late {r['late']}, CPU {r['cpu'] * 100:.1f} %, "
                      f"log-time jitter p99 {r['jitter_us']:.1f} us ({r['settled_us']:.1f} from "
                      f"{SETTLE_S:g} s); RSS {r['start']['rss']} -> "
                      f"{r['end']['rss']} KiB, fds {r['start']['fds']} -> {r['end']['fds']} "
                      f"-> {r['closed']['fds']} closed", flush=True)

    lines = [
        SECTION, "",
        f"`bench/bench_headroom.py{' --quick' if args.quick else f' --seconds {seconds:g}'}`, "
        f"{dt.datetime.now(dt.timezone.utc):%Y-%m-%d %H:%M} UTC, {machine()}; the machine "
        f"was shared with other jobs. {seconds:g} s per run at {RATE:g} Hz (the board sends "
        f"20 Hz) in the daemon's loop; \"loaded\": {CORES} busy-looping processes, every "
        "core busy. serial: the emulator in another process over a pty, every sample "
        "matched against its sent log (lost: sent intact or held back, never delivered). "
        "CPU: the reading thread's, as a share of one core. RSS and open descriptors of "
        "the reading process once the driver is open, at the end, and (fds) after close. "
        "Log-time jitter: |interval - 1 ms| of the clock model's instants; the frames a "
        "pty held before the open come at once (the emulator starts first), hence the "
        "figure from 5 s on.", "",
        "| driver | machine | received | lost | CPU | log-time jitter p99 (from 5 s) | "
        "RSS start -> end | fds start -> end -> closed |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for driver, condition, r in rows:
        lost = f"{r['lost']}" + (" (fell behind)" if r["late"] else "")
        lines.append(
            f"| {driver} | {condition} | {r['got'].n} | {lost} | {r['cpu'] * 100:.1f} % | "
            f"{r['jitter_us']:.1f} us ({r['settled_us']:.1f} us) | "
            f"{r['start']['rss'] / 1024:.1f} -> "
            f"{r['end']['rss'] / 1024:.1f} MiB | {r['start']['fds']} -> {r['end']['fds']} -> "
            f"{r['closed']['fds']} |")
    lines.append("")
    publish(SECTION, lines, args.write_docs)


if __name__ == "__main__":
    main()
