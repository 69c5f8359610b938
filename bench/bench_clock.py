"""Log-time jitter: the board's clock model (drivers/clock.py) against the arrival times.

The emulator (``daqctl emulate-board``, another process) streams binary frames at
20 Hz over a pty; this process reads them with the ``serial`` driver in the daemon's
loop (``read(0.25)`` then ``pop_events()``) for a while, once on a quiet machine and
once with every core busy (one busy-looping process per core, started and stopped
here). For each sample it keeps the arrival (``Sample.arrival_mono_ns``) and the log
time (``Sample.t_mono_ns``, the estimated instant), and reports, for both:

- interval jitter: ``|interval - 50 ms|`` between consecutive samples (gaps left out),
  median, p99 and max;
- the deviation from the board's schedule: sample k is due at ``t0 + k / rate`` on the
  emulator's monotonic clock (the host's), so ``t_k - k / rate`` should be constant;
  its spread around the median, p99 and max.

Each is given for the whole run and for the run after its first 10 s (the model's
first fit). Run ``.venv/bin/python -m bench.bench_clock [--seconds 180] [--quick]``
(``--quick``: 30 s per condition; about 7 minutes without); ``--write-docs`` replaces
"## Board clock" in docs/benchmarks.md.

``--against REV``: instead, a board at 20 Hz and one at 19.6 Hz (the emulator's
``--rate``; the driver is told 20 Hz) on a quiet machine, and the clock model of
today and of git ``REV`` run over the same recorded (index, arrival) pairs; besides
the figures above, the lower envelope of arrival minus log time (its largest
per-second minimum after 10 s: how far the log times lag the board). Rewrites "## Board
clock against an earlier revision".
"""

from __future__ import annotations

import datetime as dt
import tempfile
import time
from pathlib import Path

import numpy as np

from drivers.base import open_driver
from drivers.clock import ClockModel
from drivers.emulator import EmulatorProcess

from .load import CONDITIONS, CORES, machine_as, timed_run_args
from .publish import machine, publish

SECTION = "## Board clock"
AGAINST = "## Board clock against an earlier revision"
RATE = 20.0
BOARD_RATES = (20.0, 19.6)
SETTLE_S = 10.0


def record(seconds: float, tmp: Path, label: str, board_rate: float = RATE
           ) -> dict[str, np.ndarray | int]:
    """Samples read for ``seconds`` from a board sending at ``board_rate``: index (gaps
    counted), arrival and log time, ns."""
    link = tmp / f"usb-{label}"
    index, arrival, log_time = [], [], []
    with EmulatorProcess(link, ["--framing", "binary", "--rate", str(board_rate), "--seed",
                                "6"]):
        with open_driver({"name": "serial", "port": str(link), "rate_hz": RATE}) as drv:
            k = -1
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                s = drv.read(0.25)
                drv.pop_events()
                if s is None:
                    continue
                k += s.gap + 1
                index.append(k)
                arrival.append(s.arrival_mono_ns)
                log_time.append(s.t_mono_ns)
            anchors = drv.clock.anchors
            missing = drv.stats.missing
    return {"index": np.array(index), "arrival": np.array(arrival, dtype=np.int64),
            "log": np.array(log_time, dtype=np.int64), "anchors": anchors, "missing": missing}


def figures(index: np.ndarray, t: np.ndarray, first_s: float = 0.0, rate: float = RATE
            ) -> dict[str, float]:
    """Interval jitter and schedule deviation of times ``t`` (ns) of a board at
    ``rate``, in ms."""
    keep = (t - t[0]) >= first_s * 1e9
    index, t = index[keep], t[keep]
    period = 1e9 / rate
    steps = np.diff(index)
    iv = np.diff(t)[steps == 1].astype(float)
    jitter = np.abs(iv - period) / 1e6
    dev = (t - index * period).astype(float)
    dev = np.abs(dev - np.median(dev)) / 1e6
    return {"n": float(len(iv)), "j50": float(np.median(jitter)),
            "j99": float(np.percentile(jitter, 99)), "jmax": float(jitter.max()),
            "d99": float(np.percentile(dev, 99)), "dmax": float(dev.max())}


def envelope_lag(index: np.ndarray, arrival: np.ndarray, t: np.ndarray, rate: float,
                 first_s: float = SETTLE_S) -> float:
    """The largest per-second minimum of arrival minus log time after ``first_s``, ms."""
    second = index // int(round(rate))
    lag = (arrival - t) / 1e6
    keep = second >= first_s
    return float(max(lag[keep & (second == s)].min() for s in np.unique(second[keep])))


def against(rev: str, seconds: float, tmp: Path) -> list[str]:
    """Today's clock model and ``rev``'s over the same arrivals; the section's lines."""
    from .bench_driver_cpu import module_at
    models = [("today", ClockModel), (rev, module_at(rev, "clock").ClockModel)]
    lines = [
        AGAINST, "",
        f"`bench/bench_clock.py --against {rev} --seconds {seconds:g}`, "
        f"{dt.datetime.now(dt.timezone.utc):%Y-%m-%d %H:%M} UTC, {machine()}; the machine "
        "was shared with other jobs. The emulator streams binary frames over a pty at the "
        f"board's rate, the serial driver (told {RATE:g} Hz) reads them for {seconds:g} s; "
        f"both clock models run over the same recorded (index, arrival) pairs. From "
        f"{SETTLE_S:g} s on, in ms: jitter, |interval - the board's period|; schedule, the "
        "spread of `t_k - k x period`; envelope lag, the largest per-second minimum of "
        "arrival minus log time (it stays near the smallest delay when the model follows "
        "the board).", "",
        "| board | model | jitter p50 | jitter p99 | jitter max | schedule p99 | "
        "schedule max | envelope lag max |",
        "|---|---|---:|---:|---:|---:|---:|---:|"]
    for rate in BOARD_RATES:
        print(f"board at {rate:g} Hz: {seconds:g} s", flush=True)
        r = record(seconds, tmp, f"rate-{rate:g}", board_rate=rate)
        index, arrival = r["index"], r["arrival"]
        assert isinstance(index, np.ndarray) and isinstance(arrival, np.ndarray)
        for name, model in models:
            t = model(RATE).run(index, arrival)
            f = figures(index, t, SETTLE_S, rate)
            lag = envelope_lag(index, arrival, t, rate)
            lines.append(f"| {rate:g} Hz | {name} | {f['j50']:.4f} | {f['j99']:.4f} | "
                         f"{f['jmax']:.3f} | {f['d99']:.4f} | {f['dmax']:.3f} | {lag:.2f} |")
            print("  " + lines[-1], flush=True)
    return lines + [""]


def main() -> None:
    args, seconds = timed_run_args(__doc__ or "", SECTION, 180.0, 30.0, lambda ap: (
        ap.add_argument("--against", metavar="REV", help="today's clock model against "
                        "git REV's on boards at 20 and 19.6 Hz (see the module doc)")))
    if args.against:
        with tempfile.TemporaryDirectory() as tmp:
            publish(AGAINST, against(args.against, seconds, Path(tmp)), args.write_docs)
        return
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for condition in CONDITIONS:
            print(f"{condition}: {seconds:g} s at {RATE:g} Hz", flush=True)
            with machine_as(condition):
                r = record(seconds, Path(tmp), condition)
            for what in ("arrival", "log"):
                for first in (0.0, SETTLE_S):
                    f = figures(r["index"], r[what], first)  # type: ignore[arg-type]
                    rows.append((condition, what, first, f, r["anchors"], r["missing"]))
                    print(f"  {what:8s} from {first:4g} s: intervals {f['n']:.0f}, jitter "
                          f"p50 {f['j50']:.4f} p99 {f['j99']:.4f} max {f['jmax']:.3f} ms; "
                          f"schedule p99 {f['d99']:.4f} max {f['dmax']:.3f} ms", flush=True)

    names = {"arrival": "arrival (what the log time was)", "log": "log time (clock model)"}
    lines = [
        SECTION, "",
        f"`bench/bench_clock.py{' --quick' if args.quick else f' --seconds {seconds:g}'}`, "
        f"{dt.datetime.now(dt.timezone.utc):%Y-%m-%d %H:%M} UTC, {machine()}; the machine "
        "was shared with other jobs. The emulator streams binary frames at 20 Hz over a "
        "pty (another process); the serial driver reads them in the daemon's loop, "
        f"{seconds:g} s quiet, then {seconds:g} s with {CORES} busy-looping processes "
        "(every core busy). In ms: jitter, |interval - 50 ms| between consecutive samples; "
        "schedule, the spread of `t_k - k x 50 ms` around its median (on the board's own "
        "schedule it is a constant); \"from 10 s\": after the model's first fits. The "
        "log time's worst intervals in the whole run are its first: the first frame "
        "anchors the model and may itself have come late, the early frames after it lower "
        "the line, and a log time is never later than its arrival (the frames a pty held "
        "before the open are read at once and stamped at the board's period).", "",
        "| machine | times | from | intervals | jitter p50 | jitter p99 | jitter max | "
        "schedule p99 | schedule max |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for condition, what, first, f, _, _ in rows:
        lines.append(f"| {condition} | {names[what]} | {first:g} s | {f['n']:.0f} | "
                     f"{f['j50']:.4f} | {f['j99']:.4f} | {f['jmax']:.3f} | "
                     f"{f['d99']:.4f} | {f['dmax']:.3f} |")
    anchors = {c: a for c, _, _, _, a, _ in rows}
    missing = {c: m for c, _, _, _, _, m in rows}
    lines += ["", "Re-anchors of the model: " + ", ".join(
        f"{c} {a} (samples missing: {missing[c]})" for c, a in anchors.items()) + ".", ""]
    publish(SECTION, lines, args.write_docs)


if __name__ == "__main__":
    main()
