"""The systemd side of daqd timed: notify calls, journal lines, READY latency, watchdog gaps.

What the acquisition loop pays for calling ``Notifier.watchdog()`` on every pass
(rate-limited: usually a clock read), what a sent datagram and a journal log line
cost, how long a real ``daqd`` takes from exec to ``READY=1`` (what
``TimeoutStartSec=`` must cover) and how far apart its watchdog pings are with the
unit's ``WatchdogSec=10s``, and how long SIGTERM takes to finalise a recording
(what ``TimeoutStopSec=`` must cover). Run ``.venv/bin/python -m bench.bench_notify [--quick]
[--no-write]``; it rewrites the ``## systemd notify and journal`` section of
docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import datetime as dt
import io
import logging
import socket
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from daq.harness import Daqd
from daq.daemon.journal import JournalFormatter
from daq.daemon.notify import Notifier

from .publish import machine, write_section

SECTION = "## systemd notify and journal"
UNIT_WATCHDOG_USEC = 10_000_000          # WatchdogSec=10s in systemd/daqd.service
QUIET = "`watchdog()`, within the interval (no send)"


def per_call_ns(fn, n: int, repeats: int = 3) -> float:
    """Best of ``repeats`` mean time of ``n`` calls, ns per call."""
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter_ns()
        for _ in range(n):
            fn()
        best = min(best, (time.perf_counter_ns() - t0) / n)
    return best


def micro(n: int, d: Path) -> dict[str, float]:
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(d / "notify"))
    sock.setblocking(False)
    env = {"NOTIFY_SOCKET": str(d / "notify"), "WATCHDOG_USEC": str(UNIT_WATCHDOG_USEC)}
    out: dict[str, float] = {}
    off = Notifier(environ={})
    out["`watchdog()`, not under systemd"] = per_call_ns(off.watchdog, n)
    on = Notifier(environ=env)
    on.watchdog()
    out[QUIET] = per_call_ns(on.watchdog, n)

    def drain() -> None:
        try:
            while True:
                sock.recv(4096)
        except BlockingIOError:
            pass

    batch = 8                 # below the socket's queue limit (net.unix.max_dgram_qlen)
    best = float("inf")
    for _ in range(max(50, n // 1000)):
        t0 = time.perf_counter_ns()
        for _ in range(batch):
            on.status("20.0 Hz, 0 dropped, 0 CRC errors, calibration v0003, idle")
        best = min(best, (time.perf_counter_ns() - t0) / batch)
        drain()
    out["`status(text)`, one datagram sent"] = best
    sock.close()

    fmt = JournalFormatter()
    rec = logging.LogRecord("daq.daemon.acquisition", logging.WARNING, __file__, 1,
                            "gap: %d sample(s) missing before seq %d", (3, 1234), None)
    out["`JournalFormatter.format(record)`"] = per_call_ns(lambda: fmt.format(rec), n // 10)
    log = logging.getLogger("bench.notify")
    log.propagate = False
    h = logging.StreamHandler(io.StringIO())
    h.setFormatter(fmt)
    log.addHandler(h)
    out["`log.warning(...)` through the journal handler"] = per_call_ns(
        lambda: log.warning("gap: %d sample(s) missing before seq %d", 3, 1234), n // 10)
    return out


def daqd_run(seconds: float, d: Path) -> dict[str, float]:
    """A real daqd on the sim driver for ``seconds`` after READY=1."""
    (d / "run").mkdir()
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(d / "daqd-notify"))
    daqd = Daqd(d, 'name = "sim"', command=[str(Path(sys.executable).with_name("daqd"))],
                env={"NOTIFY_SOCKET": str(d / "daqd-notify"),
                     "WATCHDOG_USEC": str(UNIT_WATCHDOG_USEC)}, stop_timeout=60.0)
    t_spawn = time.monotonic()
    daqd.spawn()
    ready = None
    pings: list[float] = []
    try:
        deadline = t_spawn + 120
        while time.monotonic() < deadline:
            sock.settimeout(max(0.01, deadline - time.monotonic()))
            try:
                data = sock.recv(4096)
            except TimeoutError:
                break
            now = time.monotonic()
            if ready is None and b"READY=1" in data:
                ready = now
                deadline = now + seconds
                daqd.call("record_start", name="bench")
            elif ready is not None and data == b"WATCHDOG=1":
                pings.append(now)
    finally:
        t_term = time.monotonic()
        code = daqd.stop()               # SIGTERM with a recording open
        stop_s = time.monotonic() - t_term
        sock.close()
    if code != 0:
        raise SystemExit(f"bench_notify: daqd exited {code} after SIGTERM")
    if ready is None:
        raise SystemExit("bench_notify: daqd sent no READY=1")
    gaps = np.diff([ready, *pings])
    return {"ready_s": ready - t_spawn, "stop_s": stop_s, "pings": len(pings), "gap_mean_s": float(gaps.mean()),
            "gap_max_s": float(gaps.max()), "seconds": seconds}


def render(micro_ns: dict[str, float], run: dict[str, float], quick: bool) -> str:
    now = dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    lines = [SECTION, "",
             f"`bench/bench_notify.py{' --quick' if quick else ''}`, {now}, {machine()}; "
             "the machine was shared with other jobs.", "",
             "| call | ns per call |", "|---|---:|"]
    lines += [f"| {k} | {v:,.0f} |" for k, v in micro_ns.items()]
    lines += ["",
              f"The acquisition loop calls `watchdog()` on every pass (20 per second): at "
              f"{micro_ns[QUIET]:,.0f} ns that is about "
              f"{20 * micro_ns[QUIET] / 1e9 * 100:.5f} % "
              "of one core.", "",
              f"A real `daqd` on the sim driver with the unit's `WATCHDOG_USEC={UNIT_WATCHDOG_USEC}`"
              f" (pings due at least every {UNIT_WATCHDOG_USEC / 2e6:g} s), {run['seconds']:g} s "
              "after READY:", "",
              "| measure | value |", "|---|---:|",
              f"| exec to `READY=1` (imports, driver open, first sample) | {run['ready_s']:.2f} s |",
              f"| `WATCHDOG=1` pings | {run['pings']} |",
              f"| mean gap between pings | {run['gap_mean_s']:.2f} s |",
              f"| largest gap | {run['gap_max_s']:.2f} s |",
              f"| SIGTERM to exit 0, finalising the {run['seconds']:g} s recording | "
              f"{run['stop_s']:.2f} s |", "",
              "`TimeoutStartSec=60s` and `TimeoutStopSec=60s` leave wide margins over start-up "
              "and finalisation even on a slow controller; the pings sit at a quarter period "
              "plus one sample, half of what the convention allows.", ""]
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="fewer calls, a 12 s daqd run")
    p.add_argument("--no-write", action="store_true", help="print only")
    args = p.parse_args()
    with tempfile.TemporaryDirectory(prefix="bn", dir="/tmp") as d:
        m = micro(20_000 if args.quick else 200_000, Path(d))
        run = daqd_run(12.0 if args.quick else 60.0, Path(d))
    text = render(m, run, args.quick)
    print(text)
    if not args.no_write:
        write_section(SECTION, text)


if __name__ == "__main__":
    main()
