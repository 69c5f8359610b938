"""Driver benchmarks: parser throughput, and the highest rate each driver sustains.

1. Parsers (drivers.framing): frames per second through ``feed`` in 4 KiB chunks,
   for clean streams and for streams with noise and corrupted frames between good ones,
   and CAN payload decoding (built-in layout and cantools via the shipped DBC).
2. Drivers end to end: the emulator (another process) streams at increasing rates
   through a pty (serial binary, serial ASCII) or as an SLCAN adapter (can), and this
   process reads with the driver for a few seconds. A rate is *sustained* when, between
   the first and last sample received, every sample the emulator sent was delivered
   (sent log vs received) and the emulator never had to hold back (``unsent``). The
   ``sim`` driver is sustained when it delivers ``rate x duration`` samples on time
   (no lag above 20 ms by the end of the run).

3. Latency at the board's 20 Hz: from the emulator writing a frame to the driver
   returning its sample, per path.

Run ``.venv/bin/python -m bench.bench_drivers`` (about 4 minutes; ``--quick``: about
one and a half) and it rewrites the ``## Drivers`` section of docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import datetime as dt
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

import drivers.can as drivers_can  # noqa: E402
import drivers.serial as drivers_serial  # noqa: E402
from drivers.base import Frame, open_driver
from drivers.emulator import EmulatorProcess, read_sent_log
from drivers.framing import (AsciiParser, AutoParser, BinaryParser, DbcLayout,
                             Lvdt53Layout, encode_ascii, encode_binary, encode_can)
from .publish import machine, publish, write_section

SECTION = "## Drivers"
AGAINST = "## Drivers against an earlier revision"


def make_frames(n: int) -> list[Frame]:
    rng = np.random.default_rng(1)
    c = rng.integers(0, 4096, (n, 4)).tolist()
    return [Frame(tuple(c[k]), k % 65536, k % 16) for k in range(n)]


def noisy(encoded: list[bytes], forbidden: int) -> bytes:
    """Every 10th frame corrupted (one byte), 5..20 noise bytes before every 5th."""
    rng = np.random.default_rng(2)
    out = bytearray()
    for k, b in enumerate(encoded):
        if k % 5 == 0:
            g = rng.integers(0, 256, int(rng.integers(5, 21)), dtype=np.uint8)
            out += g[g != forbidden].tobytes()
        if k % 10 == 3:
            b = bytearray(b)
            b[len(b) // 2] ^= 0x01
        out += b
    return bytes(out)


def parse_rate(make_parser, stream: bytes, repeats: int) -> tuple[float, int]:
    best = 0.0
    frames = 0
    for _ in range(repeats):
        p = make_parser()
        t = time.perf_counter()
        frames = 0
        for i in range(0, len(stream), 4096):
            frames += len(p.feed(stream[i:i + 4096]))
        best = max(best, frames / (time.perf_counter() - t))
    return best, frames


def bench_parsers(n: int, repeats: int) -> list[tuple[str, float]]:
    fs = make_frames(n)
    binary = [encode_binary(f) for f in fs]
    ascii_ = [encode_ascii(f) for f in fs]
    rows = []
    for label, cls, data in [
        ("binary, clean", BinaryParser, b"".join(binary)),
        ("binary, noise + 10% corrupted", BinaryParser, noisy(binary, 0xA5)),
        ("ascii, clean", AsciiParser, b"".join(ascii_)),
        ("ascii, noise + 10% corrupted", AsciiParser, noisy(ascii_, ord("$"))),
        ("auto (binary stream)", AutoParser, b"".join(binary)),
    ]:
        rate, _ = parse_rate(cls, data, repeats)
        rows.append((label, rate))
    payloads = [encode_can(f) for f in fs]
    for label, layout in [("can, built-in 5.3 layout", Lvdt53Layout()),
                          ("can, cantools (lvdt-adc.dbc)",
                           DbcLayout(ROOT / "drivers" / "lvdt-adc.dbc", 0x181))]:
        best = 0.0
        for _ in range(repeats):
            m = n if isinstance(layout, Lvdt53Layout) else n // 10
            t = time.perf_counter()
            for d in payloads[:m]:
                layout.decode(d)
            best = max(best, m / (time.perf_counter() - t))
        rows.append((label, best))
    return rows


def run_driver(kind: str, rate: float, seconds: float, tmp: Path,
               baud: int | None = None, driver_cls: type | None = None) -> dict:
    """Stream at ``rate`` for ``seconds``; what was received against what was sent
    (:func:`against_sent_log`). ``driver_cls``: the driver class to use instead of the
    installed one (``--against``)."""
    link, log = tmp / f"link-{kind}-{rate:g}", tmp / f"sent-{kind}-{rate:g}.jsonl"
    framing = {"serial-binary": "binary", "serial-ascii": "ascii", "can-slcan": "slcan"}[kind]
    if kind == "can-slcan":
        cfg = {"name": "can", "interface": "slcan", "channel": str(link), "rate_hz": rate,
               "bus_options": {"sleep_after_open": 0.0}}
    else:
        cfg = {"name": "serial", "port": str(link), "framing": framing, "rate_hz": rate}
    got = []
    extra = ["--baud", str(baud)] if baud else []
    with EmulatorProcess(link, ["--framing", framing, "--rate", str(rate),
                                "--sent-log", str(log), *extra]):
        drv = (open_driver(cfg) if driver_cls is None else
               driver_cls.from_config({k: v for k, v in cfg.items() if k != "name"}))
        with drv:
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                s = drv.read(0.2)
                if s is not None:
                    got.append(s)
            stats = drv.stats.as_dict()
    r = against_sent_log(got, read_sent_log(log), 256 if kind == "can-slcan" else 65536)
    return dict(r, stats=stats)


def against_sent_log(got: list, log: list[dict], mod: int) -> dict:
    """Each received sample matched to its sent-log entry (seq and counts, walking
    forward); between two matches, an entry sent intact or held back (``unsent``) is a
    loss. ``latency_s``: host arrival minus the emulator's send time, per sample."""
    entries = [e for e in log if "seq" in e]
    lost = unsent = 0
    latency = []
    i = None
    for s in got:
        j = i + 1 if i is not None else 0
        while not (entries[j]["seq"] % mod == s.seq and tuple(entries[j]["counts"]) == s.counts):
            j += 1
        if i is not None:
            between = entries[i + 1:j]
            unsent += sum(1 for e in between if e["fate"] == "unsent")
            lost += sum(1 for e in between if e["fate"] in ("sent", "unsent"))
        latency.append((s.arrival_wall_ns - entries[j]["t_ns"]) * 1e-9)
        i = j
    return {"received": len(got), "lost": lost, "unsent": unsent,
            "latency_s": np.array(latency)}


def run_sim(rate: float, seconds: float) -> dict:
    with open_driver({"name": "sim", "rate_hz": rate}) as drv:
        t0 = time.monotonic_ns()
        n = int(rate * seconds)
        late = []
        for k in range(n):
            s = drv.read(1.0)
            late.append((s.arrival_mono_ns - t0) * 1e-9 - k / rate)
    tail = late[-max(1, n // 10):]
    return {"received": n, "mean_late_s": float(np.mean(late)),
            "sustained": max(tail) < 0.02}       # no growing lag by the end


def highest(kind: str, rates: list[float], seconds: float, tmp: Path, baud: int | None = None,
            driver_cls: type | None = None, tag: str = "") -> tuple[float, str]:
    """The highest of ``rates`` (increasing) sustained without loss on path ``kind``,
    and a note on the first rate that was not."""
    ok = 0.0
    for rate in rates:
        r = run_driver(kind, rate, seconds, tmp, baud=baud, driver_cls=driver_cls)
        print(f"  {kind:14s} {baud or '':>6} {rate:8g} Hz{tag}: received {r['received']}, "
              f"lost {r['lost']}, unsent {r['unsent']}", flush=True)
        expected = rate * seconds
        if r["lost"] == 0 and r["received"] >= 0.95 * expected:
            ok = rate
        elif r["lost"]:
            return ok, (f"at {rate:g} Hz: {r['lost']} lost of {r['received'] + r['lost']}, "
                        f"{r['unsent']} of them held back by the emulator (the reader fell "
                        "behind, its 64 KiB queue overflowed)")
        else:
            why = "the line is full" if baud else "falling behind"
            return ok, (f"at {rate:g} Hz: no loss, but {r['received']} of {expected:.0f} "
                        f"arrived in time ({why})")
    return ok, f"no loss up to the highest rate tried ({rates[-1]:g} Hz)"


def against(rev: str, rates: list[float], seconds: float, tmp: Path,
            rounds: int) -> list[tuple[str, list[float], list[float]]]:
    """Highest lossless rate of the serial (binary) and can (slcan) paths, with today's
    drivers/serial.py and drivers/can.py and with those of git ``rev`` (inside today's
    package, as bench_driver_cpu.py loads them), alternating, ``rounds`` times."""
    from .bench_driver_cpu import module_at
    classes = {"serial-binary": (drivers_serial.SerialDriver,
                                 module_at(rev, "serial").SerialDriver),
               "can-slcan": (drivers_can.CanDriver, module_at(rev, "can").CanDriver)}
    rows = []
    for kind, (current, old) in classes.items():
        now, then = [], []
        for r in range(rounds):
            pair = [(now, current, ""), (then, old, f" {rev}")]
            for out, cls, tag in pair[::1 if r % 2 == 0 else -1]:
                out.append(highest(kind, rates, seconds, tmp, driver_cls=cls, tag=tag)[0])
        rows.append((kind, now, then))
    return rows


def sweep(rates: list[float], seconds: float, tmp: Path,
          line_rates: dict[str, list[float]]) -> dict[str, tuple[float, str]]:
    """Highest lossless rate per path; ``line_rates``: per serial framing, the rates
    tried over a 115200-baud line (``--baud``)."""
    best: dict[str, tuple[float, str]] = {}
    plans = [(kind, rates, None) for kind in ("serial-binary", "serial-ascii", "can-slcan")]
    plans += [(kind, r, 115200) for kind, r in line_rates.items()]
    for kind, kind_rates, baud in plans:
        label = kind if baud is None else f"{kind}@{baud}"
        best[label] = highest(kind, kind_rates, seconds, tmp, baud)
    ok = 0.0
    note = ""
    for rate in rates:
        r = run_sim(rate, min(seconds, 2.0))
        print(f"  sim            {rate:8g} Hz: mean lateness {r['mean_late_s'] * 1e3:.2f} ms",
              flush=True)
        if r["sustained"]:
            ok = rate
        else:
            note = f"falls behind at {rate:g} Hz (lag > 20 ms by the end)"
            break
    best["sim"] = (ok, note or f"on time up to the highest rate tried ({rates[-1]:g} Hz)")
    return best


def latencies(rate: float, seconds: float, tmp: Path) -> list[tuple[str, int, np.ndarray]]:
    """Send-to-arrival latency per path at ``rate`` (the board's own 20 Hz by default)."""
    rows = []
    for kind in ("serial-binary", "serial-ascii", "can-slcan"):
        r = run_driver(kind, rate, seconds, tmp)
        lat = r["latency_s"]
        print(f"  {kind:14s} {rate:g} Hz: latency median {np.median(lat) * 1e3:.2f} ms, "
              f"p99 {np.percentile(lat, 99) * 1e3:.2f} ms over {len(lat)}", flush=True)
        rows.append((kind, r["lost"], lat))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer frames, rates and seconds")
    ap.add_argument("--no-write", action="store_true", help="print only")
    ap.add_argument("--against", metavar="REV",
                    help="only the serial and can sustained rates, today's drivers against "
                         "those of git REV, alternating; rewrites '## Drivers against REV'")
    args = ap.parse_args()
    if args.against:
        main_against(args.against, args.quick, not args.no_write)
        return
    n, repeats = (20_000, 2) if args.quick else (100_000, 3)
    rates = ([200, 1000, 5000, 20000] if args.quick
             else [200, 500, 1000, 2000, 5000, 10000, 20000, 50000])
    seconds = 1.5 if args.quick else 3.0

    print("parsers:", flush=True)
    prow = bench_parsers(n, repeats)
    for label, rate in prow:
        print(f"  {label:32s} {rate:12,.0f} frames/s", flush=True)
    print("drivers:", flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        print("latency at the board's rate:", flush=True)
        lat = latencies(20.0, 4.0 if args.quick else 10.0, Path(tmp))
        line_rates = ({"serial-binary": [500, 700, 800], "serial-ascii": [200, 300, 380]}
                      if args.quick else
                      {"serial-binary": [500, 650, 700, 740, 800],
                       "serial-ascii": [200, 280, 320, 340, 360, 380]})
        best = sweep(rates, seconds, Path(tmp), line_rates)

    lines = [
        SECTION,
        "",
        f"`bench/bench_drivers.py{' --quick' if args.quick else ''}`, "
        f"{dt.datetime.now(dt.timezone.utc):%Y-%m-%d %H:%M} UTC, {machine()}; "
        "the machine was shared with other jobs, so rates are lower bounds.",
        "",
        f"Parser throughput (best of {repeats}, {n:,} frames, 4 KiB chunks; noisy streams: "
        "noise before every 5th frame, every 10th frame corrupted):",
        "",
        "| parser | frames/s |",
        "|---|---:|",
        *[f"| {label} | {rate:,.0f} |" for label, rate in prow],
        "",
        "Latency at the board's 20 Hz, from the emulator writing a frame (its sent log's "
        "`t_ns`) to the driver returning the sample (`arrival_wall_ns`), emulator in another "
        "process:",
        "",
        "| path | samples | lost | median | p99 | max |",
        "|---|---:|---:|---:|---:|---:|",
        *[f"| {kind} | {len(v)} | {lost} | {np.median(v) * 1e3:.2f} ms | "
          f"{np.percentile(v, 99) * 1e3:.2f} ms | {v.max() * 1e3:.2f} ms |"
          for kind, lost, v in lat],
        "",
        f"Highest rate sustained without loss ({seconds:g} s per rate; emulator in another "
        f"process; rates tried: {', '.join(f'{r:g}' for r in rates)} Hz):",
        "",
        "| driver | path | sustained | note |",
        "|---|---|---:|---|",
        f"| serial (binary) | pty | {best['serial-binary'][0]:,.0f} Hz | "
        f"{best['serial-binary'][1]} |",
        f"| serial (ascii) | pty | {best['serial-ascii'][0]:,.0f} Hz | "
        f"{best['serial-ascii'][1]} |",
        f"| can | slcan over pty | {best['can-slcan'][0]:,.0f} Hz | {best['can-slcan'][1]} |",
        f"| serial (binary) | pty paced at 115200 baud | "
        f"{best['serial-binary@115200'][0]:,.0f} Hz | {best['serial-binary@115200'][1]} |",
        f"| serial (ascii) | pty paced at 115200 baud | "
        f"{best['serial-ascii@115200'][0]:,.0f} Hz | {best['serial-ascii@115200'][1]} |",
        f"| sim | in-process, real time | {best['sim'][0]:,.0f} Hz | {best['sim'][1]} |",
        "",
        "A pty has no baud rate; the emulator's `--baud 115200` paces it like the board's "
        "line, where binary frames top out at 768/s (15 bytes of 10 bits) and ASCII lines at "
        "290-350/s (40-33 bytes). A 500 kbit/s CAN bus carries about 4,000 8-byte "
        "frames/s. The board sends 20/s.",
        "",
    ]
    text = "\n".join(lines)
    print(text)
    if not args.no_write:
        write_section(SECTION, text)


def main_against(rev: str, quick: bool, write: bool) -> None:
    rates = [250, 500, 1000, 2000, 5000, 10000, 20000]
    seconds, rounds = (1.5, 1) if quick else (3.0, 3)
    with tempfile.TemporaryDirectory() as tmp:
        rows = against(rev, rates, seconds, Path(tmp), rounds)
    publish(AGAINST, [
        AGAINST, "",
        f"`bench/bench_drivers.py --against {rev}{' --quick' if quick else ''}`, "
        f"{dt.datetime.now(dt.timezone.utc):%Y-%m-%d %H:%M} UTC, {machine()}; the machine "
        "was shared with other jobs. The highest rate sustained without loss (as in "
        f"\"## Drivers\", {seconds:g} s per rate, rates tried: "
        f"{', '.join(f'{r:g}' for r in rates)} Hz), today's drivers/serial.py and "
        f"drivers/can.py against those of {rev} loaded inside today's package (so both "
        "run today's base class and its clock model), alternating, "
        f"{rounds} round{'s' if rounds > 1 else ''}:", "",
        f"| path | today | {rev} |", "|---|---|---|",
        *[f"| {kind} | {', '.join(f'{v:g}' for v in now)} Hz | "
          f"{', '.join(f'{v:g}' for v in then)} Hz |" for kind, now, then in rows], ""],
        write)


if __name__ == "__main__":
    main()
