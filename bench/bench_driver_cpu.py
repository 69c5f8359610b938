"""CPU per sample of the ``serial`` and ``sim`` drivers at the board's 20 Hz.

daqd must stay under 1 % of one core while recording, and at 20 Hz every wake-up
counts, so this measures what one sample costs the thread that reads it
(``time.thread_time``), in the daemon's loop (``read(0.25)`` then ``pop_events()``):

1. Floors on this machine: a ``time.sleep(0.05)`` loop and a
   ``lock.acquire(timeout=0.05)`` loop (the cost of a wake-up), and a bare
   ``select`` + ``os.read`` loop on the emulator's pty (the least a serial read costs).
2. ``serial`` (binary framing) on the pty of ``daqctl emulate-board --seed 3`` running
   in another process, and ``sim`` in real time, both at 20 Hz.
3. ``sim`` with ``realtime = false``: the generation cost per sample alone (no waiting).
4. The clock model alone (:class:`drivers.clock.ClockModel`, which ``Driver.read`` runs
   for every sample): ``update`` over a recorded-like stream at 20 Hz, refits included.

``--against REV`` also loads ``drivers/serial.py`` and ``drivers/sim.py`` as they were
at git revision ``REV`` (with today's ``drivers/base.py``) and measures them in the same
run, interleaved round by round, so a change shows as a ratio on the same noisy machine.
Run ``.venv/bin/python -m bench.bench_driver_cpu [--quick] [--against HEAD~1]``
(about 3 minutes; ``--quick`` about 1). ``--write-docs`` puts the table in
docs/benchmarks.md ("## Driver CPU").
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import re
import select
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from types import ModuleType
from typing import Callable

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

import drivers.serial  # noqa: E402
import drivers.sim  # noqa: E402
from drivers.clock import ClockModel
from drivers.emulator import EmulatorProcess

from .publish import machine, write_section

RATE = 20.0


def module_at(rev: str, name: str) -> ModuleType:
    """``drivers/<name>.py`` as it was at ``rev``, imported inside today's package."""
    src = subprocess.run(["git", "-C", str(ROOT), "show", f"{rev}:drivers/{name}.py"],
                         capture_output=True, text=True, check=True).stdout
    modname = f"drivers._{name}_at_{re.sub(r'[^0-9A-Za-z]', '_', rev)}"
    spec = importlib.util.spec_from_loader(modname, loader=None)
    mod = importlib.util.module_from_spec(spec)
    mod.__package__ = "drivers"
    sys.modules[modname] = mod
    exec(compile(src, f"{rev}:drivers/{name}.py", "exec"), mod.__dict__)  # noqa: S102
    return mod


def cpu_per_wake(loop: Callable[[], int], seconds: float) -> float:
    """Thread CPU per unit ``loop()`` reports (a sample, a wake-up) over ``seconds``, us."""
    end = time.monotonic() + seconds
    units = 0
    c0 = time.thread_time()
    while time.monotonic() < end:
        units += loop()
    return (time.thread_time() - c0) / max(units, 1) * 1e6


def sleep_floor(seconds: float) -> float:
    return cpu_per_wake(lambda: time.sleep(1 / RATE) or 1, seconds)


def lock_floor(seconds: float) -> float:
    lock = threading.Lock()
    lock.acquire()
    return cpu_per_wake(lambda: lock.acquire(timeout=1 / RATE) or 1, seconds)


def bare_read(link: Path, seconds: float) -> float:
    """select + os.read on the pty, per wake (one 15-byte frame at 20 Hz)."""
    fd = os.open(link, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    try:
        def once() -> int:
            select.select([fd], [], [], 0.25)
            os.read(fd, 4096)
            return 1
        cpu_per_wake(once, 0.5)                     # drain what queued before the open
        return cpu_per_wake(once, seconds)
    finally:
        os.close(fd)


def daemon_loop(drv) -> Callable[[], int]:
    """One pass of daq.daemon.acquisition's loop: a sample (or a timeout), then the events."""
    def once() -> int:
        s = drv.read(0.25)
        drv.pop_events()
        return s is not None
    return once


def serial_cpu(cls, link: Path, seconds: float) -> float:
    drv = cls.from_config({"port": str(link), "rate_hz": RATE})
    try:
        cpu_per_wake(daemon_loop(drv), 0.5)         # the bytes queued before the open
        return cpu_per_wake(daemon_loop(drv), seconds)
    finally:
        drv.close()


def sim_cpu(cls, seconds: float) -> float:
    with cls(seed=3, rate_hz=RATE) as drv:
        return cpu_per_wake(daemon_loop(drv), seconds)


def sim_generation(cls, n: int) -> float:
    """Thread CPU per sample with ``realtime = false`` (generation only), us."""
    with cls(seed=3, rate_hz=RATE, realtime=False) as drv:
        drv.read(0)                                 # imports and model set-up
        c0 = time.thread_time()
        for _ in range(n):
            drv.read(0)
            drv.pop_events()
        return (time.thread_time() - c0) / n * 1e6


def clock_update(n: int) -> float:
    """Thread CPU per ``ClockModel.update``, us, over ``n`` samples at 20 Hz with
    exponential delays (a refit every 20 samples)."""
    rng = np.random.default_rng(0)
    arrival = (10**12 + np.arange(n) * 1e9 / RATE + rng.exponential(2e6, n)).astype(np.int64)
    pairs = list(zip(range(n), arrival.tolist()))
    model = ClockModel(RATE)
    c0 = time.thread_time()
    for k, a in pairs:
        model.update(k, a)
    return (time.thread_time() - c0) / n * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer rounds, shorter windows")
    ap.add_argument("--against", metavar="REV",
                    help="also measure drivers/serial.py and drivers/sim.py as at git REV")
    ap.add_argument("--write-docs", action="store_true",
                    help="replace the '## Driver CPU' section of docs/benchmarks.md")
    args = ap.parse_args()
    rounds, seconds, n_gen = (2, 4.0, 2_000) if args.quick else (4, 8.0, 10_000)

    variants = {"current": (drivers.serial.SerialDriver, drivers.sim.SimDriver)}
    if args.against:
        variants[args.against] = (module_at(args.against, "serial").SerialDriver,
                                  module_at(args.against, "sim").SimDriver)
    rows: dict[str, list[float]] = {}

    def add(label: str, value: float) -> None:
        rows.setdefault(label, []).append(value)
        print(f"  {label:34s} {value:8.1f} us", flush=True)

    print(f"{machine()}; {rounds} rounds of {seconds:g} s at {RATE:g} Hz", flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        link = Path(tmp) / "usb-LVDT_ADC-if00"
        with EmulatorProcess(link, ["--framing", "binary", "--rate", str(RATE),
                                    "--seed", "3"]):
            for r in range(rounds):
                print(f"round {r + 1}:", flush=True)
                add("floor: time.sleep(0.05)", sleep_floor(seconds / 2))
                add("floor: lock.acquire(timeout=0.05)", lock_floor(seconds / 2))
                add("floor: select + os.read on the pty", bare_read(link, seconds))
                order = list(variants.items())
                for name, (serial_cls, sim_cls) in order[::1 if r % 2 == 0 else -1]:
                    add(f"serial read, {name}", serial_cpu(serial_cls, link, seconds))
                    add(f"sim read, {name}", sim_cpu(sim_cls, seconds))
                    add(f"sim generation only, {name}", sim_generation(sim_cls, n_gen))
                add("clock model update only", clock_update(n_gen * 2))

    med = {label: float(np.median(v)) for label, v in rows.items()}
    lines = ["## Driver CPU\n",
             f"`bench/bench_driver_cpu.py{' --quick' if args.quick else ''}"
             f"{' --against ' + args.against if args.against else ''}`, "
             f"{time.strftime('%Y-%m-%d', time.gmtime())}, {machine()}.\n",
             f"Thread CPU per sample at {RATE:g} Hz in the daemon's loop (`read(0.25)` then "
             f"`pop_events()`), median of {rounds} rounds of {seconds:g} s; the floors are this "
             f"machine's cost of a wake-up and of the least a serial read can do.\n",
             "| what | us per sample | % of one core at 20 Hz |", "|---|---|---|"]
    lines += [f"| {label} | {v:.1f} | {v * RATE / 1e4:.3f} |" for label, v in med.items()]
    if args.against:
        lines += ["", f"current / {args.against}, median of the per-round ratios: "
                  + ", ".join(f"{what} {np.median(np.array(rows[f'{what}, current']) / np.array(rows[f'{what}, {args.against}'])):.2f}"
                              for what in ("serial read", "sim read", "sim generation only"))
                  + "."]
    text = "\n".join(lines) + "\n"
    print("\n" + text)
    if args.write_docs:
        write_section("## Driver CPU", text)


if __name__ == "__main__":
    main()
