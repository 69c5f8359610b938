"""``daqctl demo``: the product's main job, end to end, on the simulated shoulder.

It does what a technician does after replacing an LVDT: start the daemon, move the
arm around while a session records, stop, recalibrate from the recording. Here the
"arm" is the ``sim`` driver with LVDT 3 replaced (true ``d03`` = 100.7 mm where the
blueprint says 97.0), so the result can be checked against the truth. Nothing is
hidden: the configuration, the daemon's log, the session and the calibration are
ordinary files in the work directory, and the commands printed can be rerun by hand.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from .control import ControlError, request
from .errors import CliError

__all__ = ["run_demo", "DEMO_TRUTH"]

#: The replaced sensor: true offset of LVDT 3, mm.
DEMO_TRUTH = {"d03": 100.7}

_CONFIG = """\
# daqd configuration written by 'daqctl demo'. See examples/daqd.toml for every key.
[driver]
name = "sim"              # the simulated shoulder, streamed in real time at 20 Hz
seed = 7
[driver.truth]            # the simulated hardware: LVDT 3 was replaced
d03 = {d03}

[paths]
state_dir = "state"       # sessions/ and calibrations/ (relative to this file)
runtime_dir = "run"       # the control socket

[robot]
id = "demo-shoulder"
operator = "daqctl demo"
"""


def _say(text: str) -> None:
    print(text, flush=True)


def _wait_for_daemon(sock: Path, proc: subprocess.Popen, log: Path, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise CliError(f"daqd exited with code {proc.returncode} at start; see {log}")
        try:
            st = request(sock, "status", timeout=2.0)
            if st["samples"] > 0:
                return
        except ControlError:
            pass
        time.sleep(0.2)
    raise CliError(f"daqd did not start acquiring within {timeout:g} s; see {log}")


def run_demo(seconds: float = 60.0, workdir: str | os.PathLike | None = None) -> int:
    """Run the demo; 0 when the recalibration succeeded, else the failing step's code.

    Raises
    ------
    CliError
        A step that failed, naming it and where its log is.
    """
    work = Path(workdir) if workdir else Path(tempfile.mkdtemp(prefix="daqd-demo-"))
    work.mkdir(parents=True, exist_ok=True)
    cfg = work / "daqd.toml"
    cfg.write_text(_CONFIG.format(d03=DEMO_TRUTH["d03"]), encoding="utf-8")
    state, sock, log = work / "state", work / "run" / "daqd.sock", work / "daqd.log"
    _say(f"1. configuration  {cfg}\n   (sim driver; the simulated LVDT 3 reads as if its "
         f"offset were d03 = {DEMO_TRUTH['d03']} mm, the blueprint says 97.0)")
    env = dict(os.environ)
    env.pop("NOTIFY_SOCKET", None)
    with open(log, "ab") as logf:
        proc = subprocess.Popen([sys.executable, "-m", "daq.daemon", "--config", str(cfg)],
                                stdout=logf, stderr=logf, env=env)
    try:
        _say(f"2. daqd started   pid {proc.pid}, log {log}")
        _wait_for_daemon(sock, proc, log, timeout=30.0)
        info = request(sock, "record_start", name="demo", duration_s=float(seconds))
        _say(f"3. recording      {info['path']}\n   ({seconds:g} s of simulated hand motion; "
             f"'daqctl --config {cfg} tail' shows it live)")
        t0 = time.monotonic()
        next_line = t0 + 10.0
        while True:
            time.sleep(1.0)
            rec = request(sock, "status", timeout=5.0)["recording"]
            if not rec["recording"]:
                break
            if sys.stdout.isatty():
                print(f"\r   {rec['samples']:6d} samples, {rec['duration_s']:5.1f} s", end="",
                      flush=True)
            elif time.monotonic() >= next_line:
                _say(f"   {rec['samples']:6d} samples, {rec['duration_s']:5.1f} s")
                next_line += 10.0
            if time.monotonic() - t0 > seconds + 30:
                raise CliError("the recording did not end by itself; see " + str(log))
        if sys.stdout.isatty():
            print()
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
    _say(f"4. daqd stopped   exit code {proc.returncode}")
    from .session import find_session
    s = find_session(state / "sessions", "demo")
    mcap = state / "sessions" / s.files[0]
    _say(f"   session {s.id}: {s.samples} samples, {s.duration_s:.1f} s, status {s.status}")
    argv = ["recalibrate", "--from", str(mcap), "--state-dir", str(state)]
    _say(f"5. recalibrating  daqctl {' '.join(argv)}")
    from .cli import main as daqctl
    code = daqctl(argv)
    if code != 0:
        _say(f"   recalibration refused (exit {code}); the reason is printed above. A longer "
             f"recording ('--seconds 120') gives it more poses.")
        return code
    _say(f"6. done. Everything is in {work}:\n"
         f"   daqctl --config {cfg} sessions list\n"
         f"   daqctl --config {cfg} calib show\n"
         f"   (expected: d03 close to {DEMO_TRUTH['d03']} mm, the others close to 97.0)")
    return 0
