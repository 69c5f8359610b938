"""Benchmarks of daqd: CPU at 20 Hz, timestamp jitter, MCAP writing against a bare mcap loop.

Run ``.venv/bin/python -m bench.bench_daemon`` (10 minutes of acquisition) or with
``--quick`` (30 s); ``--write-docs`` replaces the "## Daemon" section of
docs/benchmarks.md with the results.

1. A real ``daqd`` process on the ``sim`` driver records a session for the whole
   window; its CPU time (user + system, from ``/proc/PID/stat``) over the window is
   the daemon's cost at the board's 20 Hz, as a percentage of one core. The sim
   driver simulates the shoulder inside the daemon, so its own cost is measured
   alone, and the daemon is measured again on the serial driver against the board
   emulator in another process (the configuration of a real controller), and once
   more on the sim driver with the process pinned to one CPU (what ``CPUAffinity=``
   does under systemd).
2. Timestamp jitter: the recorded log times of ``/lvdt/raw`` against the board's
   period. "interval" is ``|t[k+1] - t[k] - 50 ms|``; "schedule" is the distance of
   each stamp from the best straight line ``t0 + k * T`` (what a consumer fitting the
   clock sees). p50/p99/max in ms.
3. MCAP writing: samples per second through :class:`daq.session.SessionWriter` (five
   JSON messages a sample, a chunk closed every ``chunk_seconds`` of samples as the
   recorder does at 20 Hz, no fsync) against a bare loop over ``mcap.writer.Writer`` writing the same
   five messages into default 1 MiB chunks; the ratio is the overhead.
   The per-sample cost of the live derivation (eq. 3 plus warm-started forward
   kinematics) is reported beside it.
4. The recorder's own work, without sleeping: its queue fed 20 Hz of simulated samples
   and drained a chunk at a time as its thread does (derive, write, close the chunk,
   fsync), CPU from ``time.thread_time``, per second of data, for several
   ``chunk_seconds``: the deterministic part of "recording" in 1; and the same batches
   with the thread asleep ``chunk_seconds`` between them, as in the daemon, where
   every batch starts with cold caches.
5. kill -9: trials at random times during a recording, each recovered; the seconds
   of samples lost.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from daq.harness import Daqd
from daq.daemon.calibration_in_force import load_active_calibration
from daq.daemon.derive import derive
from daq.config import SessionSettings
from daq.rawfile import read_raw
from daq.session import SessionContext, SessionWriter

from .publish import machine, write_section

#: Samples per chunk (and per derivation batch) at 20 Hz with the default chunk_seconds.
PER_CHUNK = round(SessionSettings().chunk_seconds * 20)

CLK_TCK = os.sysconf("SC_CLK_TCK")


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK          # utime + stime


def bench_daemon(seconds: float, work: Path, fsync: str = "chunk",
                 driver: str = 'name = "sim"\nseed = 11', cpu: int | None = None) -> dict:
    with _start_daqd(work, driver, fsync, cpu) as daqd:
        time.sleep(2.0)                                   # start-up imports are not the cost
        c0, w0 = cpu_seconds(daqd.pid), time.monotonic()
        time.sleep(min(10.0, seconds / 3))
        idle = (cpu_seconds(daqd.pid) - c0) / (time.monotonic() - w0)
        info = daqd.call("record_start", name="bench", duration_s=seconds)
        c0, w0 = cpu_seconds(daqd.pid), time.monotonic()
        while daqd.call("status")["recording"]["recording"]:
            time.sleep(1.0)
        rec = (cpu_seconds(daqd.pid) - c0) / (time.monotonic() - w0)
        status = daqd.call("status")
    t = read_raw(Path(info["path"])).log_ns
    period = 1e9 / 20.0
    dt = np.diff(t)
    interval = np.abs(dt - period) / 1e6
    k = np.arange(len(t))
    fit = np.polyfit(k, (t - t[0]).astype(float), 1)
    schedule = np.abs((t - t[0]) - np.polyval(fit, k)) / 1e6
    return {"fsync": fsync, "cpu_idle_pct": 100 * idle, "cpu_recording_pct": 100 * rec, "samples": len(t),
            "seconds": seconds, "drops": status["drops"],
            "interval_ms": [float(np.percentile(interval, q)) for q in (50, 99)] + [float(interval.max())],
            "schedule_ms": [float(np.percentile(schedule, q)) for q in (50, 99)] + [float(schedule.max())],
            "period_fit_ms": fit[0] / 1e6}


def bench_serial_board(seconds: float, work: Path, fsync: str) -> dict:
    """daqd on the serial driver, the board emulated in another process on a pty:
    the daemon's own CPU with a real driver (no simulation in the process)."""
    from drivers.emulator import EmulatorProcess

    sub = work / "serial"
    sub.mkdir()
    link = sub / "ttyBOARD"
    with EmulatorProcess(link, ["--framing", "binary", "--seed", "11"]):
        return bench_daemon(seconds, sub, fsync, f'name = "serial"\nport = "{link}"')


def _start_daqd(work: Path, driver: str, fsync: str, cpu: int | None = None) -> Daqd:
    """A ``daqd`` on ``work`` with its own state, once it has a sample.

    ``cpu``: pin the process (all its threads) to that CPU, as systemd's
    ``CPUAffinity=`` would."""
    pin = [] if cpu is None else ["taskset", "--cpu-list", str(cpu)]
    return Daqd(work, driver, f'\n[session]\nfsync = "{fsync}"\n',
                command=[*pin, sys.executable, "-m", "daq.daemon"]).start()


def bench_kill9(trials: int, work: Path, seed: int = 1) -> list[float]:
    """Seconds of samples lost by a kill -9 during a recording, per trial.

    Each trial records for a random 2-5 s, kills the daemon with SIGKILL, recovers
    the file (:func:`daq.session.recover_file`) and compares the samples in it with
    the samples the board made before the kill (the clock from the first log time)."""
    from daq.session import recover_file

    rng = np.random.default_rng(seed)
    lost = []
    for k in range(trials):
        sub = work / f"kill{k}"
        sub.mkdir()
        daqd = _start_daqd(sub, 'name = "sim"\nseed = 11', "chunk")
        try:
            info = daqd.call("record_start", name="kill9")
            time.sleep(rng.uniform(2.0, 5.0))
        finally:
            t_kill = time.time_ns()
            daqd.stop(signal.SIGKILL)
        fixed = sub / "fixed.mcap"
        recover_file(info["path"], fixed)
        t = read_raw(fixed).log_ns.tolist()
        lost.append(max((t_kill - t[0]) / 50e6 - len(t), 0.0) / 20.0)
    return lost


def bench_driver_alone(seconds: float) -> float:
    """CPU (% of one core) of the sim driver read in a bare loop: the share of the
    daemon's cost that is the simulated board itself (a real board costs less)."""
    from drivers.base import open_driver

    drv = open_driver({"name": "sim", "seed": 11})
    try:
        t0, c0 = time.monotonic(), time.process_time()
        while time.monotonic() - t0 < seconds:
            drv.read(0.25)
        return 100 * (time.process_time() - c0) / (time.monotonic() - t0)
    finally:
        drv.close()


class _Sample:
    __slots__ = ("counts", "seq", "status", "t_mono_ns", "t_wall_ns", "gap", "delay_ns")

    def __init__(self, counts, seq, t_ns):
        self.counts, self.seq, self.status, self.gap, self.delay_ns = counts, seq, 0, 0, 0
        self.t_mono_ns = self.t_wall_ns = t_ns


def bench_writer(n: int, work: Path) -> dict:
    from calib.model import default_model
    from calib.simulate import simulate
    from mcap.well_known import MessageEncoding, SchemaEncoding
    from mcap.writer import CompressionType, Writer

    from daq.schemas import CHANNELS, schema_bytes, time_obj

    model = default_model()
    counts = simulate(model, n / 20.0, seed=3).counts.tolist()
    cal = load_active_calibration(work / "no-state", model)
    t0 = time.perf_counter()
    derived = [derive(cal, [c])[0][0] for c in counts[:500]]
    derive_one_us = (time.perf_counter() - t0) / 500 * 1e6
    t0 = time.perf_counter()
    derived, start = [], None
    for i in range(0, n, PER_CHUNK):
        values, start = derive(cal, counts[i:i + PER_CHUNK], start)
        derived.extend(values)
    derive_us = (time.perf_counter() - t0) / n * 1e6
    base_t = time.time_ns()
    samples = [_Sample(tuple(c), i % 65536, base_t + i * 50_000_000) for i, c in enumerate(counts)]
    ctx = SessionContext("bench", "", "bench", "", None, cal.json_text)

    def ours() -> float:
        d = work / f"w{time.monotonic_ns()}"
        w = SessionWriter(d, "bench", ctx, fsync="close")
        w.open()
        t = time.perf_counter()
        for i, (s, dv) in enumerate(zip(samples, derived)):
            w.write_sample(s, dv)
            if i % PER_CHUNK == PER_CHUNK - 1:    # the recorder closes a chunk every chunk_seconds
                w.flush()
        w.close()
        return n / (time.perf_counter() - t)

    def bare() -> float:
        path = work / f"b{time.monotonic_ns()}.mcap"
        t = time.perf_counter()
        with open(path, "wb") as f:
            w = Writer(f, compression=CompressionType.ZSTD)
            w.start()
            ids = {}
            for ch in CHANNELS:
                sid = w.register_schema(ch.schema_name, SchemaEncoding.JSONSchema, schema_bytes(ch))
                ids[ch.topic] = w.register_channel(ch.topic, MessageEncoding.JSON, sid)
            for s, dv in zip(samples, derived):
                tt = s.t_wall_ns
                q = dict(zip("xyzw", dv.quaternion))
                for topic, payload in (
                        ("/lvdt/raw", {"seq": s.seq, "counts": list(s.counts), "status": 0, "gap": 0}),
                        ("/lvdt/length", {"seq": s.seq, "lengths_mm": dv.lengths_mm}),
                        ("/shoulder/tf", {"timestamp": time_obj(tt), "parent_frame_id": "base",
                                          "child_frame_id": "end_plate",
                                          "translation": {"x": 0.0, "y": 0.0, "z": 0.0},
                                          "rotation": q}),
                        ("/shoulder/orientation", {"seq": s.seq, "quaternion": q,
                                                   "zyz_deg": dict(zip(("alpha", "beta", "gamma"),
                                                                       dv.zyz_deg)),
                                                   "converged": True}),
                        ("/shoulder/consistency", {"seq": s.seq, "consistency_mm": dv.consistency_mm,
                                                   "residual_mm": dv.residual_mm,
                                                   "calibration_version": None})):
                    w.add_message(ids[topic], tt, json.dumps(payload, separators=(",", ":")).encode(),
                                  tt, s.seq)
            w.finish()
        return n / (time.perf_counter() - t)

    ours_rate = max(ours() for _ in range(3))
    bare_rate = max(bare() for _ in range(3))
    return {"n": n, "ours_samples_s": ours_rate, "bare_samples_s": bare_rate,
            "ratio": bare_rate / ours_rate, "derive_us": derive_us,
            "derive_one_us": derive_one_us}


def bench_recorder(seconds: float, work: Path, chunks_s: tuple[float, ...] = (0.5, 0.75, 1.0),
                   cold_seconds: float = 30.0) -> dict:
    """CPU (% of one core) of the recorder's work on 20 Hz data for each chunk_seconds,
    with fsync after every chunk: thread time of queueing (``on_sample``) + derive + write +
    close + fsync.

    Back to back (warm caches) for every ``chunks_s``; and for the default
    chunk_seconds, ``cold_seconds`` of data with the thread asleep between batches as
    in the daemon (each batch then starts with cold caches)."""
    from calib.model import default_model
    from calib.simulate import simulate

    from daq.daemon.listeners import TaggedSample
    from daq.daemon.recorder import Recorder, RecordRequest

    model = default_model()
    counts = simulate(model, seconds, seed=5).counts.tolist()
    cal = load_active_calibration(work / "no-state", model)
    t0 = time.time_ns()
    samples = [_Sample(tuple(c), i % 65536, t0 + i * 50_000_000) for i, c in enumerate(counts)]

    def run(chunk_s: float, n: int, pause: bool) -> float:
        per = round(chunk_s * 20)
        rec = Recorder(work / f"rec{per}{'c' if pause else ''}",
                       SessionSettings(chunk_seconds=chunk_s, fsync="chunk"),
                       lambda: SessionContext("bench", "", "sim", "", None, cal.json_text))
        rec.start(RecordRequest(name="cost"))
        cpu = 0.0
        for k in range(0, n, per):
            if pause:
                time.sleep(chunk_s)
            c = time.thread_time()
            for s in samples[k:k + per]:
                rec.on_sample(TaggedSample(s, cal))
            items = rec._q.drain()
            with rec._lock:
                rec._handle(items)
            cpu += time.thread_time() - c
        with rec._lock:
            rec._finish("complete")
        return 100 * cpu / (n / 20.0)

    warm = {chunk_s: run(chunk_s, len(samples), False) for chunk_s in chunks_s}
    default = SessionSettings().chunk_seconds
    cold = run(default, min(len(samples), int(cold_seconds * 20)), True)
    return {"seconds": seconds, "cpu": warm, "cold_cpu": cold, "cold_seconds": cold_seconds}


def _verdict(pct: float) -> str:
    return f"met ({pct:.2f} %)" if pct < 1.0 else f"missed ({pct:.2f} %)"


def markdown(d: dict, w: dict, drv: float, ser: dict, pin: dict, rc: dict,
             lost: list[float], quick: bool) -> str:
    iv, sc = d["interval_ms"], d["schedule_ms"]
    rows = "".join(f"| {k:g}{' (default)' if round(k * 20) == PER_CHUNK else ''} | {v:.3f} |\n"
                   for k, v in rc["cpu"].items())
    return f"""## Daemon

`bench/bench_daemon.py{' --quick' if quick else ''}`, {time.strftime('%Y-%m-%d', time.gmtime())}, {machine()}.
The machine is shared with other jobs (load average {os.getloadavg()[0]:.1f} on 2 cores at the
end of the run), so CPU and jitter are upper bounds: under load every wake-up costs more.

A `daqd` process on the `sim` driver at 20 Hz (`fsync = "{d['fsync']}"`), recording one session of {d['seconds']:g} s
({d['samples']} samples; drops: {d['drops']['missing']} missing, {d['drops']['queue_overflows']} queue overflows).

| measure | value |
|---|---|
| CPU of the sim driver alone, read in a bare loop (the simulated board's share) | {drv:.2f} % of one core |
| CPU, acquiring, not recording | {d['cpu_idle_pct']:.2f} % of one core |
| CPU, acquiring and recording (target < 1 %) | {d['cpu_recording_pct']:.2f} % of one core |
| CPU, serial driver on the emulated board (pty, {ser['seconds']:g} s), not recording | {ser['cpu_idle_pct']:.2f} % of one core |
| CPU, serial driver on the emulated board, recording | {ser['cpu_recording_pct']:.2f} % of one core |
| CPU, sim driver, the process pinned to one CPU ({pin['seconds']:g} s), not recording | {pin['cpu_idle_pct']:.2f} % of one core |
| CPU, sim driver, pinned to one CPU, recording | {pin['cpu_recording_pct']:.2f} % of one core |
| log-time interval deviation from 50 ms, p50 / p99 / max | {iv[0]:.3f} / {iv[1]:.3f} / {iv[2]:.3f} ms |
| log time vs fitted schedule t0 + k*T, p50 / p99 / max | {sc[0]:.3f} / {sc[1]:.3f} / {sc[2]:.3f} ms |
| fitted period T | {d['period_fit_ms']:.4f} ms |

MCAP writing, {w['n']} samples (5 JSON messages each), zstd chunks, best of 3, no fsync:

| writer | samples/s |
|---|---|
| bare loop over `mcap.writer.Writer`, same messages | {w['bare_samples_s']:,.0f} |
| `daq.session.SessionWriter`, a chunk closed every {PER_CHUNK} samples ({PER_CHUNK / 20:g} s at 20 Hz) | {w['ours_samples_s']:,.0f} |
| overhead ratio (bare / ours) | {w['ratio']:.2f} |

Live derivation (eq. 3 + forward kinematics on four legs): {w['derive_one_us']:.0f} us for one
sample alone, {w['derive_us']:.0f} us per sample in the warm-started batches of {PER_CHUNK} the recorder uses
({PER_CHUNK / 20:g} s at 20 Hz), i.e. {w['derive_us'] * 20 / 1e4:.2f} % of one core at 20 Hz instead of
{w['derive_one_us'] * 20 / 1e4:.2f} %. Writing needs {20 / w['ours_samples_s'] * 100:.3f} % of one core
at 20 Hz; the rest of the daemon's CPU is the per-sample wake-ups of the driver and the loop,
the sim driver's own simulation, and the chunk close and fsync every {PER_CHUNK / 20:g} s.

The recorder's work alone (queue, derivation, writing, chunk close, fsync; thread CPU time,
no sleeping, {rc['seconds']:g} s of 20 Hz data), by `chunk_seconds`:

| chunk_seconds | recorder CPU, % of one core |
|---|---|
{rows}
The same work at the default chunk_seconds with the thread asleep between batches, as in the
daemon ({rc['cold_seconds']:g} s of data): {rc['cold_cpu']:.3f} % of one core, {rc['cold_cpu'] / rc['cpu'][PER_CHUNK / 20]:.2f} times
the back-to-back figure: each batch starts with cold caches.

kill -9 during a recording (`fsync = "chunk"`, chunk_seconds {PER_CHUNK / 20:g}), {len(lost)} trials at random
times, then `recover`: seconds of samples lost, min / median / max
{min(lost):.2f} / {float(np.median(lost)):.2f} / {max(lost):.2f} (the design bound: chunk_seconds plus the
time to write one chunk).

Reading: recording adds {d['cpu_recording_pct'] - d['cpu_idle_pct']:.2f} % of one core to acquiring; the recorder's
work back to back is {rc['cpu'].get(PER_CHUNK / 20, float('nan')):.2f} % and {rc['cold_cpu']:.2f} % with cold caches, as it runs in the
daemon. The < 1 % target, on this machine: {_verdict(d['cpu_idle_pct'])} acquiring and {_verdict(d['cpu_recording_pct'])} recording
on the sim driver; {_verdict(ser['cpu_idle_pct'])} acquiring and {_verdict(ser['cpu_recording_pct'])} recording on the serial driver.
Pinning the process to one CPU (`CPUAffinity=` in a drop-in, docs/systemd.md) keeps its threads,
which Python's GIL runs one at a time anyway, on warm caches: recording then costs
{pin['cpu_recording_pct'] / d['cpu_recording_pct']:.2f} times as much as unpinned on this machine.
"""


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="30 s of acquisition instead of 10 min")
    p.add_argument("--seconds", type=float, help="acquisition window (overrides --quick)")
    p.add_argument("--fsync", choices=("chunk", "close"), default="chunk",
                   help="the daemon's [session] fsync policy (default chunk, the default)")
    p.add_argument("--write-docs", action="store_true",
                   help="replace the '## Daemon' section of docs/benchmarks.md")
    args = p.parse_args()
    seconds = args.seconds or (30.0 if args.quick else 600.0)
    with tempfile.TemporaryDirectory(prefix="bench-daqd-") as tmp:
        work = Path(tmp)
        w = bench_writer(2000 if args.quick else 20000, work)
        drv = bench_driver_alone(10.0 if args.quick else 30.0)
        d = bench_daemon(seconds, work, args.fsync)
        ser = bench_serial_board(20.0 if args.quick else 120.0, work, args.fsync)
        pinned = work / "pinned"
        pinned.mkdir()
        pin = bench_daemon(20.0 if args.quick else 120.0, pinned, args.fsync,
                           cpu=max(os.sched_getaffinity(0)))
        rc = bench_recorder(30.0 if args.quick else 300.0, work,
                            cold_seconds=10.0 if args.quick else 60.0)
        lost = bench_kill9(3 if args.quick else 10, work)
    section = markdown(d, w, drv, ser, pin, rc, lost, args.quick)
    print(section)
    if args.write_docs:
        write_section("## Daemon", section)
    return 0


if __name__ == "__main__":
    sys.exit(main())
