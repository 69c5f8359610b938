"""Soak: daqd recording a serial board for a long time while faults strike at random times.

Run ``.venv/bin/python -m bench.bench_soak`` (the reference: one hour at 20 Hz, three
faults of each kind) or ``--duration S`` for a shorter run (the tests use 36 s with one
fault of each kind); ``--write-docs`` replaces the "## Soak" section of
docs/benchmarks.md with the result. Needs root for the disk fault (a tmpfs for the
state directory); without it that fault is reported as not injected.

The board is the emulator (:class:`drivers.emulator.BoardEmulator`) on a pty in this
process, with a fault schedule drawn from ``--seed``:

- ``unplug``: the pty and its link disappear for 2-8 s, then a new pty appears;
- ``garbage``: 5 s of noise bytes before 30 % of the frames;
- ``corrupt``: 5 s with 20 % of the frames sent with one bit flipped;
- ``disk``: the state directory's filesystem filled to 128 kB free for 10-20 s;

(below 10 minutes, the short setting: 2 s for unplug, garbage and corrupt, 4 s for disk)
- ``sighup``: ``kill -HUP`` (the configuration and calibration reloaded);
- ``kill9``: ``kill -9``, then a new daqd and a new recording, as systemd and an
  operator would.

Every sample the board made from the first recording's start to the final stop is
*expected*. Each is *recorded* (found in a session file, read back through the
product's one CRC-checked read path, :func:`daq.mcapfile.read_mcap_file`, with exactly
the counts the board sent; a damaged or cut-off file is reported) or *lost*, and each loss gets its
reason from the emulator's sent log (corrupted or cut on the wire: by design; not sent
because the board was unplugged) or from the fault whose window it fell in. A recorded
sample whose counts differ from what was sent is *wrong*: there must be none. RSS and
open file descriptors of each daqd are read from /proc at its start and its end.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from daq.harness import Daqd
from daq.mcapfile import read_mcap_file
from daq.schemas import RAW_TOPIC
from drivers.emulator import BoardEmulator, EmulatorFaults, frames_from_simulation

from .publish import machine, write_section

KINDS = ("unplug", "garbage", "corrupt", "disk", "sighup", "kill9")
#: After a fault's window, losses this much later still belong to it (a reopen, a restart).
MARGIN_S = 3.0
SEQ_MODULUS = 65536
#: A sample the board sent this shortly before the stop may still be on its way.
STOP_FLIGHT_NS = 200_000_000


@dataclasses.dataclass
class Fault:
    kind: str
    at_s: float                 # when it is due, after the first recording started
    duration_s: float           # 0 for sighup and kill9 (their window ends when service is back)
    start_s: float | None = None  # when it began (later than at_s if the one before overran)
    end_s: float | None = None  # when it was over (kill9: the new recording started)
    note: str = ""


def schedule(duration_s: float, per_kind: int, rng: np.random.Generator) -> list[Fault]:
    """``per_kind`` faults of each kind at random, non-overlapping times."""
    kinds = [k for k in KINDS for _ in range(per_kind)]
    rng.shuffle(kinds)
    short = duration_s < 600                          # the tests' setting: brief faults
    lengths = {"unplug": lambda: 2.0 if short else float(rng.uniform(2, 8)),
               "garbage": lambda: 2.0 if short else 5.0,
               "corrupt": lambda: 2.0 if short else 5.0,
               "disk": lambda: 4.0 if short else float(rng.uniform(10, 20)),
               "sighup": lambda: 0.0, "kill9": lambda: 0.0}
    durations = [lengths[k]() for k in kinds]
    calm = 3.0 if short else 6.0                      # after each fault
    busy = sum(durations) + calm * len(kinds)
    slack = duration_s - 4.0 - busy
    if slack < 0:
        raise SystemExit(f"--duration {duration_s:g} is too short for {len(kinds)} faults "
                         f"(needs {busy + 4:.0f} s)")
    # random start times: the slack cut at random points, one fault in each gap
    cuts = np.sort(rng.uniform(0, slack, len(kinds)))
    out, t = [], 2.0
    prev = 0.0
    for kind, dur, cut in zip(kinds, durations, cuts):
        t += cut - prev
        prev = cut
        out.append(Fault(kind, round(t, 2), round(dur, 2)))
        t += dur + calm
    return out


class SoakBoard(BoardEmulator):
    """The emulator with faults switched on and off at given times, from its own thread
    (so the pty is only ever touched by the thread that streams on it)."""

    def __init__(self, *args: Any, **kw: Any) -> None:
        super().__init__(*args, **kw)
        self.base_faults = self.faults
        self._lock = threading.Lock()
        self._pending: list[tuple[str, EmulatorFaults | None]] = []

    def command(self, what: str, faults: EmulatorFaults | None = None) -> None:
        """``faults`` (new fault rates), ``unplug`` or ``plug``, done before the next frame."""
        with self._lock:
            self._pending.append((what, faults))

    def _send(self, frame: Any) -> None:
        if self._pending:
            with self._lock:
                todo, self._pending = self._pending, []
            for what, faults in todo:
                if what == "faults" and faults is not None:
                    self.faults = faults
                elif what == "unplug" and self.pty.plugged:
                    self.pty.unplug()
                    self._out.clear()
                    self._record(event="unplug", link=str(self.pty.link))
                elif what == "plug" and not self.pty.plugged:
                    self.pty.plug()
                    self._record(event="replug", link=str(self.pty.link), tty=self.pty.tty)
        super()._send(frame)


class SoakDaqd(Daqd):
    """A daqd started until sampling, and what /proc says about it at its start and its
    end (just before its SIGTERM or its kill -9)."""

    def __init__(self, work: Path, config: Path, state: Path, sock: Path, log: Path) -> None:
        super().__init__(work, config=config, state=state, socket=sock, log=log,
                         stop_timeout=60.0)
        self.start(timeout=60.0)
        self.t_start = time.monotonic()
        self.usage_at_start = proc_usage(self.pid)
        self.usage_at_end: dict[str, int] | None = None

    def call(self, cmd: str, **kw: Any) -> Any:
        return super().call(cmd, timeout=30, **kw)

    def finish(self, sig: int) -> None:
        self.usage_at_end = proc_usage(self.pid)      # a daqd about to be killed too
        self.t_end = time.monotonic()
        self.stop(sig)


def proc_usage(pid: int) -> dict[str, int]:
    """Resident memory (kB) and open descriptors of ``pid``."""
    rss = next(int(line.split()[1]) for line in Path(f"/proc/{pid}/status").read_text()
               .splitlines() if line.startswith("VmRSS:"))
    return {"rss_kb": rss, "fds": len(os.listdir(f"/proc/{pid}/fd"))}


@contextlib.contextmanager
def state_filesystem(path: Path, size_mb: int) -> Iterator[bool]:
    """A tmpfs of ``size_mb`` at ``path`` when we may mount one (root); yields whether."""
    path.mkdir(parents=True, exist_ok=True)
    mounted = os.geteuid() == 0 and subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size_mb}m", "tmpfs", str(path)],
        capture_output=True).returncode == 0
    try:
        yield mounted
    finally:
        if mounted:
            subprocess.run(["umount", "-l", str(path)], capture_output=True)


def fill(path: Path, leave_bytes: int) -> Path:
    """A ballast file leaving ``leave_bytes`` free on ``path``'s filesystem."""
    ballast = path / "ballast.bin"
    st = os.statvfs(path)
    size = max(st.f_bavail * st.f_frsize - leave_bytes, 0)
    with open(ballast, "wb") as fh:
        block = b"\0" * (1 << 20)
        while size > 0:
            n = fh.write(block[:min(size, len(block))])
            size -= n
    return ballast


def run_soak(duration_s: float, per_kind: int, seed: int, rate_hz: float, work: Path,
             split_s: float, keep: bool = False) -> dict[str, Any]:
    """The soak in ``work``; ``keep``: copy the sessions to ``work/sessions`` before the
    state's tmpfs goes (with the sent log and daqd.log, all of it can be looked at)."""
    rng = np.random.default_rng(seed)
    faults = schedule(duration_s, per_kind, rng)
    state, run_dir, link = work / "state", work / "run", work / "ttyBOARD"
    sent_path, log_path = work / "sent.jsonl", work / "daqd.log"
    config = work / "daqd.toml"
    with state_filesystem(state, 256) as tmpfs:
        config.write_text(
            f'[driver]\nname = "serial"\nport = "{link}"\n\n[paths]\nstate_dir = "{state}"\n'
            f'runtime_dir = "{run_dir}"\n\n[robot]\nid = "soak"\n\n'
            f"[session]\nsplit_duration_s = {split_s:g}\n", encoding="utf-8")
        sent_log = open(sent_path, "w", encoding="utf-8")
        board = SoakBoard(frames_from_simulation(seed=seed, rate_hz=rate_hz), "binary", link,
                          rate_hz, seed=seed, sent_log=sent_log)
        board.open()
        streamer = threading.Thread(target=board.run, name="board", daemon=True)
        streamer.start()
        daemons = [SoakDaqd(work, config, state, run_dir / "daqd.sock", log_path)]
        restarts: list[str] = []
        t0 = time.monotonic()
        t0_wall = time.time_ns()
        daemons[-1].call("record_start", name="soak")
        try:
            for f in faults:
                while time.monotonic() < t0 + f.at_s:
                    time.sleep(0.05)
                f.start_s = round(time.monotonic() - t0, 2)
                inject(f, board, daemons, state, tmpfs, config, log_path, run_dir, restarts)
                f.end_s = round(time.monotonic() - t0, 2)
            # the last fault gets its calm too, even if faults overran the duration
            until = max(t0 + duration_s, time.monotonic() + (3.0 if duration_s < 600 else 6.0))
            while time.monotonic() < until:
                time.sleep(0.2)
            _ensure_recording(daemons[-1], restarts, "the end")
            t_stop_wall = time.time_ns()
            daemons[-1].call("record_stop")
            daemons[-1].finish(signal.SIGTERM)
        finally:
            board.stop()
            streamer.join(10)
            sent_log.close()
            for d in daemons:
                d.close()
        result = account(state / "sessions", sent_path, faults, t0_wall, t_stop_wall, rate_hz)
        if keep:
            shutil.copytree(state / "sessions", work / "sessions")
    result.update({
        "duration_s": duration_s, "rate_hz": rate_hz, "seed": seed, "tmpfs": tmpfs,
        "faults": [dataclasses.asdict(f) for f in faults],
        "daemons": [{"start": d.usage_at_start, "end": d.usage_at_end,
                     "lived_s": round(d.t_end - d.t_start, 1)} for d in daemons],
        "bench_restarted_recording": restarts,
        "journal": journal_counts(log_path),
    })
    return result


def inject(f: Fault, board: SoakBoard, daemons: list[SoakDaqd], state: Path, tmpfs: bool,
           config: Path, log_path: Path, run_dir: Path, restarts: list[str]) -> None:
    d = daemons[-1]
    if f.kind == "unplug":
        board.command("unplug")
        time.sleep(f.duration_s)
        board.command("plug")
    elif f.kind in ("garbage", "corrupt"):
        burst = (dataclasses.replace(board.base_faults, garbage_rate=0.3) if f.kind == "garbage"
                 else dataclasses.replace(board.base_faults, corrupt_rate=0.2))
        board.command("faults", burst)
        time.sleep(f.duration_s)
        board.command("faults", board.base_faults)
    elif f.kind == "sighup":
        assert d.proc is not None
        d.proc.send_signal(signal.SIGHUP)
        time.sleep(1.0)
    elif f.kind == "kill9":
        d.finish(signal.SIGKILL)
        time.sleep(1.0)                                  # systemd's RestartSec, shortened
        daemons.append(SoakDaqd(config.parent, config, state, run_dir / "daqd.sock", log_path))
        daemons[-1].call("record_start", name="soak-after-kill9")
    elif f.kind == "disk":
        if not tmpfs:
            f.note = "not injected: a tmpfs for the state directory needs root"
            return
        ballast = fill(state, 128 << 10)
        time.sleep(f.duration_s)
        ballast.unlink()
        time.sleep(2.0)                                  # a resume by itself, if it does
        _ensure_recording(d, restarts, f"disk fault at {f.at_s:g} s")
    if f.kind in ("unplug", "garbage", "corrupt"):
        _ensure_recording(d, restarts, f"{f.kind} fault at {f.at_s:g} s")


def _ensure_recording(d: Daqd, restarts: list[str], after: str) -> None:
    """Restart the recording if a fault ended it (the report says when that was needed)."""
    if not d.call("status")["recording"]["recording"]:
        restarts.append(after)
        d.call("record_start", name="soak-restarted")


def account(sessions: Path, sent_path: Path, faults: list[Fault], t0_wall: int,
            t_stop_wall: int, rate_hz: float) -> dict[str, Any]:
    """Expected, recorded, wrong and lost samples, each loss with its reason."""
    sent = [json.loads(line) for line in sent_path.read_text().splitlines() if line.strip()]
    samples = [e for e in sent if "seq" in e]
    events = [e for e in sent if "event" in e]
    t_sent = np.array([e["t_ns"] for e in samples], dtype=np.int64)
    recorded: dict[int, list[int]] = {}
    wrong = duplicates = 0
    files = sorted(p for p in sessions.rglob("*.mcap"))
    problems: list[str] = []          # damage, a cut, warnings: what a user would be told
    for path in files:
        c = read_mcap_file(path, channels_of={RAW_TOPIC})
        problems += [str(d) for d in c.damage] + c.warnings + [f"{path}: {c.cut}"] * bool(c.cut)
        for msg in c.messages:
            m = json.loads(msg.data)
            # the board sample nearest in time with this seq (seq wraps every 55 min)
            near = int(np.searchsorted(t_sent, msg.log_time))
            k = near - ((near - m["seq"]) % SEQ_MODULUS)
            if k + SEQ_MODULUS // 2 < near:
                k += SEQ_MODULUS
            if not 0 <= k < len(samples) or samples[k]["counts"] != m["counts"]:
                wrong += 1
                continue
            if k in recorded:
                duplicates += 1
            recorded[k] = m["counts"]
    bad_fate = sum(1 for k in recorded if samples[k]["fate"] != "sent")
    # expected: from the recording's first sample to the last one the board made before
    # the stop was asked for (the k-th sample the board made carries seq k mod 65536)
    first = min(recorded, default=0)
    expected = [k for k in range(first, len(samples)) if samples[k]["t_ns"] <= t_stop_wall]
    lost: Counter[str] = Counter()
    unexplained: list[float] = []
    for k in expected:
        if k in recorded:
            continue
        why = reason(samples[k], faults, t0_wall, t_stop_wall)
        lost[why] += 1
        if why.startswith("unexplained"):
            unexplained.append(round((samples[k]["t_ns"] - t0_wall) / 1e9, 2))
    return {"expected": len(expected), "recorded": sum(1 for k in expected if k in recorded),
            "wrong": wrong + bad_fate, "duplicates": duplicates,
            "lost": sum(lost.values()), "lost_by_reason": dict(lost.most_common()),
            "unexplained_at_s": unexplained[:50],
            "lost_before_each_kill": [_lost_before(f, expected, recorded, samples, t0_wall)
                                      for f in faults if f.kind == "kill9"],
            "files": len(files), "file_problems": problems, "board_events": len(events)}


def _lost_before(kill: Fault, expected: list[int], recorded: dict[int, list[int]],
                 samples: list[dict[str, Any]], t0_wall: int) -> int:
    """Samples the board sent before a kill -9, after the last one a session holds (and
    within 5 s), that no session holds: what the kill itself destroyed (the open chunk
    and the queue), not the restart, nor an earlier fault still going on (a recording
    paused for disk space until just before the kill)."""
    at_ns = t0_wall + int((kill.start_s or kill.at_s) * 1e9)
    since = max([at_ns - 5_000_000_000] + [samples[k]["t_ns"] for k in expected
                                           if k in recorded and samples[k]["t_ns"] < at_ns])
    return sum(1 for k in expected if since <= samples[k]["t_ns"] < at_ns
               and k not in recorded and samples[k]["fate"] == "sent")


def reason(entry: dict[str, Any], faults: list[Fault], t0_wall: int, t_stop_wall: int) -> str:
    """Why a sample the board made is not in any session."""
    fate = entry["fate"]
    if fate in ("corrupted", "truncated"):
        return f"{fate} on the wire (counted and skipped, by design)"
    if t_stop_wall - entry["t_ns"] < STOP_FLIGHT_NS:
        return "on the line when the stop came (the stop ends at the last sample read)"
    t = (entry["t_ns"] - t0_wall) / 1e9
    for f in faults:
        start = f.start_s if f.start_s is not None else f.at_s
        end = f.end_s if f.end_s is not None else start + f.duration_s
        if start - 1.0 <= t <= end + MARGIN_S:
            what = {"unplug": "board unplugged", "garbage": "garbage burst",
                    "corrupt": "corruption burst", "disk": "disk full",
                    "sighup": "SIGHUP", "kill9": "kill -9 and restart"}[f.kind]
            return f"{what} (fault at {start:g} s)" + (" (not sent)" if fate == "unsent"
                                                        else "")
    return "unexplained" + (" (not sent: the pty was full)" if fate == "unsent" else "")


def journal_counts(log: Path) -> dict[str, int]:
    """How many journal lines said each thing the issue asks to be said."""
    text = log.read_text(errors="replace")
    needles = {"start": "starting (pid", "stop": "stopping on SIG", "lost": " lost (",
               "found": "reopened after", "flowing again": "samples flowing again after",
               "recording start": "recording session", "recording split": " split (",
               "recording stop": " samples in ",
               "recovered": "recovered session"}
    return {k: text.count(v) for k, v in needles.items()}


def markdown(r: dict[str, Any]) -> str:
    hours = r["duration_s"] / 3600
    kinds = Counter(f["kind"] for f in r["faults"])
    lines = [
        "## Soak",
        "",
        f"{machine()}; {time.strftime('%Y-%m-%d', time.gmtime())}; `bench/bench_soak.py "
        f"--duration {r['duration_s']:g} --seed {r['seed']}`: daqd on the serial driver "
        f"recording the board emulator at {r['rate_hz']:g} Hz for {r['duration_s'] / 60:.0f} "
        f"min ({hours:.2f} h; the reference setting is one hour), with "
        + ", ".join(f"{n} {k}" for k, n in kinds.items())
        + " at random times (faults described in the script's docstring)"
        + (f"; code of commit {r['commit']}" if r.get("commit") else "") + ".",
        "",
        "| samples | count |",
        "|---|---|",
        f"| expected (made by the board while a recording was asked for) | {r['expected']} |",
        f"| recorded (in a session file, the counts the board sent) | {r['recorded']} |",
        f"| wrong (recorded with other counts, or a corrupted frame) | {r['wrong']} |",
        f"| recorded twice | {r['duplicates']} |",
        f"| lost | {r['lost']} ({100 * r['lost'] / max(r['expected'], 1):.2f} %) |",
        "",
        "| lost because | samples |",
        "|---|---|",
        *(f"| {k} | {v} |" for k, v in r["lost_by_reason"].items()),
        "",
        "| fault | at s | lasted s (until service was back) | note |",
        "|---|---|---|---|",
        *(f"| {f['kind']} | {f['start_s']:g} | "
          f"{(f['end_s'] or f['start_s']) - f['start_s']:.1f} | {f['note']} |"
          for f in r["faults"]),
        "",
        "| daqd | lived s | RSS at start, kB | RSS at end, kB | fds at start | fds at end |",
        "|---|---|---|---|---|---|",
        *(f"| {i + 1} | {d['lived_s']:g} | {d['start']['rss_kb']} | "
          f"{d['end']['rss_kb'] if d['end'] else '(not read)'} | {d['start']['fds']} | "
          f"{d['end']['fds'] if d['end'] else '(not read)'} |"
          for i, d in enumerate(r["daemons"])),
        "",
        *([f"Samples each kill -9 itself destroyed (sent in the 5 s before it, in no session "
           f"after recovery): {', '.join(map(str, r['lost_before_each_kill']))}.", ""]
          if r.get("lost_before_each_kill") is not None else []),
        f"Session files read back: {r['files']}, every chunk CRC-checked; problems: "
        f"{'; '.join(r['file_problems']) or 'none'}.",
        "",
        f"Recordings the bench had to restart after a fault: "
        f"{', '.join(r['bench_restarted_recording']) or 'none'}. Journal lines: "
        + ", ".join(f"{k} {v}" for k, v in r["journal"].items()) + ".",
    ]
    return "\n".join(lines) + "\n"


def _exit_on_signal(signum: int, _frame: object) -> None:
    raise SystemExit(128 + signum)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--duration", type=float, default=3600.0, metavar="S",
                   help="seconds of recording (default 3600, the reference)")
    p.add_argument("--faults-per-kind", type=int, default=None, metavar="N",
                   help="faults of each kind (default 3 for an hour, 1 below 10 minutes)")
    p.add_argument("--rate", type=float, default=20.0, metavar="HZ")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--split", type=float, default=None, metavar="S",
                   help="split_duration_s of the sessions (default duration / 6)")
    p.add_argument("--json", metavar="FILE", help="write the result as JSON")
    p.add_argument("--work", metavar="DIR",
                   help="keep the sessions, the sent log and daqd's log in DIR (default: a "
                        "temporary directory, removed)")
    p.add_argument("--write-docs", action="store_true",
                   help="replace the '## Soak' section of docs/benchmarks.md")
    args = p.parse_args()
    # a background job ignores SIGINT: let SIGTERM unwind (daqd stopped, tmpfs unmounted)
    signal.signal(signal.SIGTERM, _exit_on_signal)
    per_kind = args.faults_per_kind or (3 if args.duration >= 600 else 1)
    with contextlib.ExitStack() as stack:
        work = (Path(args.work) if args.work
                else Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="soak-"))))
        work.mkdir(parents=True, exist_ok=True)
        r = run_soak(args.duration, per_kind, args.seed, args.rate, work,
                     args.split or max(args.duration / 6, 5.0), keep=bool(args.work))
    if args.json:
        Path(args.json).write_text(json.dumps(r, indent=1))
    md = markdown(r)
    print(md)
    if args.write_docs:
        write_section("## Soak", md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
