"""What the live view costs daqd, and what a slow viewer does to it.

Run ``.venv/bin/python -m bench.bench_liveview`` (60 s per case) or ``--quick`` (20 s);
``--rounds N`` (3) runs the cases N times in turn, so that other load on the machine
falls on every case alike, and reports each figure's median over the rounds;
``--write-docs`` replaces the "## Live view" section of docs/benchmarks.md.

A real ``daqd`` on the sim driver records a session for each case's whole window:

- ``alone``: no subscriber (the baseline);
- ``viewer``: ``daqd-foxglove`` and one WebSocket client (``foxglove.sdk.v1``)
  subscribed to every topic and reading as fast as it can;
- ``slow viewer``: the same client subscribed to every topic but never reading after
  the first message (its TCP window fills; foxglove-sdk's backlog must absorb it);
- ``stalled subscriber``: a client of daqd's own ``subscribe`` stream that never reads
  (daqd must drop it, not wait for it).

For each: CPU of daqd and of the bridge (user + system from ``/proc/PID/stat`` over
the window, % of one core); the acquisition loop's timing from the session's
``/lvdt/raw`` arrival stamps (``|interval - 50 ms|``, p50/p99/max in ms: what the
loop's thread saw); samples missing and writer-queue overflows; messages the viewer
received against those recorded.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from daq.control import request
from daq.harness import Daqd

from .publish import machine, raw_arrivals, write_section


def cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_for(pred, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > deadline:
            raise RuntimeError(f"timed out waiting for {what}")
        time.sleep(0.05)


class Viewer(threading.Thread):
    """A Foxglove WebSocket client subscribed to every channel, counting /lvdt/raw."""

    def __init__(self, port: int, slow: bool) -> None:
        super().__init__(daemon=True)
        self.port, self.slow = port, slow
        self.raw = 0
        self.messages = 0
        self.ready = threading.Event()
        self.stop_flag = threading.Event()

    def run(self) -> None:
        try:
            asyncio.run(self._main())
        except Exception:  # noqa: BLE001 - the bridge stopped at the end of the case
            pass

    async def _main(self) -> None:
        import websockets
        async with websockets.connect(f"ws://127.0.0.1:{self.port}",
                                      subprotocols=["foxglove.sdk.v1"], max_size=None,
                                      max_queue=1 if self.slow else 1024) as ws:
            channels: dict[int, str] = {}
            while len(channels) < 6:
                msg = json.loads(await ws.recv())
                if msg["op"] == "advertise":
                    channels.update({c["id"]: c["topic"] for c in msg["channels"]})
            await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                {"id": cid, "channelId": cid} for cid in channels]}))
            raw_id = next(c for c, t in channels.items() if t == "/lvdt/raw")
            self.ready.set()
            while not self.stop_flag.is_set():
                if self.slow and self.messages:
                    await asyncio.sleep(0.2)       # never reads again: the window fills
                    continue
                try:
                    frame = await asyncio.wait_for(ws.recv(), 0.2)
                except asyncio.TimeoutError:
                    continue
                if isinstance(frame, bytes) and frame[0] == 1:
                    self.messages += 1
                    if int.from_bytes(frame[1:5], "little") == raw_id:
                        self.raw += 1


def run_case(work: Path, case: str, seconds: float) -> dict:
    port = free_port()
    cfg = work / f"{case.replace(' ', '-')}.toml"
    daqd = Daqd(work, text=f'[driver]\nname = "sim"\nseed = 1\n[paths]\n'
                f'state_dir = "state-{port}"\nruntime_dir = "run-{port}"\n'
                f'[foxglove]\nlisten = "127.0.0.1:{port}"\n',
                config=cfg, state=work / f"state-{port}",
                socket=work / f"run-{port}" / "daqd.sock", log=work / f"{port}.log").start()
    sock = daqd.socket
    bridge = viewer = stalled = None
    try:
        if case in ("viewer", "slow viewer"):
            with open(daqd.log, "ab") as log:
                bridge = subprocess.Popen([sys.executable, "-m", "daq.liveview",
                                           "--config", str(cfg)], stdout=log, stderr=log)
            wait_for(lambda: request(sock, "status")["live_stream"]["subscribers"] == 1, 30,
                     "the bridge")
            viewer = Viewer(port, slow=case == "slow viewer")
            viewer.start()
            viewer.ready.wait(30)
        elif case == "stalled subscriber":
            stalled = socket.socket(socket.AF_UNIX)
            stalled.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
            stalled.connect(str(sock))
            stalled.sendall(b'{"cmd": "subscribe"}\n')      # and never reads
        time.sleep(1.0)
        c0 = cpu_s(daqd.pid), (cpu_s(bridge.pid) if bridge else 0.0), time.monotonic()
        info = request(sock, "record_start", name=case, duration_s=seconds)
        time.sleep(seconds + 1.5)
        c1 = cpu_s(daqd.pid), (cpu_s(bridge.pid) if bridge else 0.0), time.monotonic()
        st = request(sock, "status")
    finally:
        if viewer is not None:
            viewer.stop_flag.set()
        if bridge is not None:
            bridge.terminate()
            bridge.wait(10)
        daqd.stop()
        if stalled is not None:
            stalled.close()
    arrivals = raw_arrivals([Path(info["path"])])["arrival"]
    n_raw = len(arrivals)
    dev = np.abs(np.diff(arrivals) - 50e6) / 1e6
    wall = c1[2] - c0[2]
    return {"case": case, "daqd_cpu": 100 * (c1[0] - c0[0]) / wall,
            "bridge_cpu": 100 * (c1[1] - c0[1]) / wall if bridge else None,
            "p50": float(np.percentile(dev, 50)), "p99": float(np.percentile(dev, 99)),
            "max": float(dev.max()), "samples": n_raw, "missing": st["drops"]["missing"],
            "overflows": st["drops"]["queue_overflows"],
            "stream": st["live_stream"],
            "viewer_raw": viewer.raw if viewer else None}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="20 s per case instead of 60")
    ap.add_argument("--rounds", type=int, default=3, help="the cases this many times (3)")
    ap.add_argument("--write-docs", action="store_true")
    args = ap.parse_args()
    seconds = 20.0 if args.quick else 60.0
    cases = ("alone", "viewer", "slow viewer", "stalled subscriber")
    load0 = os.getloadavg()[0]
    runs: dict[str, list[dict]] = {c: [] for c in cases}
    with tempfile.TemporaryDirectory(prefix="bench-liveview-") as tmp:
        for _ in range(args.rounds):
            for c in cases:
                runs[c].append(run_case(Path(tmp), c, seconds))
    load1 = os.getloadavg()[0]

    def med(rs: list[dict], key: str) -> float:
        return float(np.median([r[key] for r in rs]))

    lines = ["| case | daqd CPU % | bridge CPU % | loop p50 / p99 / max ms (median) | "
             "p99 of each round | missing | overflows | stream dropped | "
             "viewer /lvdt/raw per s |",
             "|---|---|---|---|---|---|---|---|---|"]
    for c in cases:
        rs = runs[c]
        per_round = ", ".join(f"{r['p99']:.1f}" for r in rs)
        bridge = "-" if rs[0]["bridge_cpu"] is None else f"{med(rs, 'bridge_cpu'):.1f}"
        viewer = "-" if rs[0]["viewer_raw"] is None else \
            f"{float(np.median([r['viewer_raw'] for r in rs])) / (seconds + 2.5):.1f}"
        lines.append(f"| {c} | {med(rs, 'daqd_cpu'):.1f} | {bridge} | "
                     f"{med(rs, 'p50'):.2f} / {med(rs, 'p99'):.2f} / {med(rs, 'max'):.1f} | "
                     f"{per_round} | "
                     f"{sum(r['missing'] for r in rs)} | {sum(r['overflows'] for r in rs)} | "
                     f"{sum(r['stream']['dropped'] for r in rs)} | {viewer} |")
    text = ("## Live view\n\n"
            f"`bench/bench_liveview.py{' --quick' if args.quick else ''} --rounds "
            f"{args.rounds}`, {time.strftime('%Y-%m-%d', time.gmtime())}, {machine()}; "
            f"load average {load0:.1f} at the start, {load1:.1f} at the end (other work "
            f"on the machine). {seconds:g} s recorded per case, daqd on the sim driver at "
            "20 Hz; the cases in turn, each figure the median over the rounds. CPU: user "
            "+ system over the window, % of one core. Loop: `|interval - 50 ms|` of the "
            "recorded `/lvdt/raw` arrival stamps, i.e. when the acquisition thread read "
            "each sample. \"stream dropped\": items daqd's live stream dropped, summed "
            "over the rounds (a full mailbox, or what a subscriber dropped for not "
            "reading for 2 s never got). \"viewer\": `/lvdt/raw` messages the WebSocket "
            "client received per second (the slow one reads one message, then stops).\n\n"
            + "\n".join(lines) + "\n")
    print(text)
    if args.write_docs:
        write_section("## Live view", text)


if __name__ == "__main__":
    main()
