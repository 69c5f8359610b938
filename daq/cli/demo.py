"""``daqctl demo``: the product's main job, end to end, on the simulated shoulder.

It does what a technician does after replacing an LVDT: with the daemon running,
``daqctl recalibrate --live --replaced 3`` and move the arm where the progress line
says until the job stops by itself. Here the "arm" is the ``sim`` driver with LVDT 3
replaced (true ``d03`` = 100.7 mm where the blueprint says 97.0, bench gain 3.731
mm/V), so the result can be checked against the truth: the live leg lengths before
and after, and whether the offsets that were not touched moved beyond 3 combined
sigma (the old calibration's and the new one's, as ``calib diff`` judges: an honest
1-sigma is exceeded by a third of the offsets that did not move). Nothing is hidden: the
configuration, the daemon's log, the capture session and the calibration are
ordinary files in the work directory, and the commands printed can be rerun by hand.
"""

from __future__ import annotations

import math
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from .jobscreen import fit_terminal
from ..control import request
from ..errors import CliError
from ..harness import Daqd, DaqdError

__all__ = ["run_demo", "DEMO_TRUTH", "untouched_report", "truth_report"]

#: The replaced sensor: true offset and bench gain of LVDT 3.
DEMO_TRUTH = {"d03": 100.7, "S3": 3.731}
#: The LVDT the demo replaced.
REPLACED = 3

_CONFIG = """\
# daqd configuration written by 'daqctl demo'. See examples/daqd.toml for every key.
[driver]
name = "sim"              # the simulated shoulder, streamed at 20 Hz
seed = 1
speed = {speed}           # 1: real time; more: the same samples, faster
[driver.truth]            # the simulated hardware: LVDT 3 was replaced
d03 = {d03}
S3 = {S3}

[paths]
state_dir = "state"       # sessions/ and calibrations/ (relative to this file)
runtime_dir = "run"       # the control socket

[robot]
id = "demo-shoulder"
operator = "daqctl demo"
"""


def _say(text: str) -> None:
    print(fit_terminal(text, sys.stdout.isatty()), flush=True)


def _lengths(sock: Path, seconds: float = 3.0) -> str:
    """The newest sample's leg lengths, and the sensors' disagreement as an RMS over the
    samples of the next ``seconds`` beside the level the A/D noise alone gives (one
    sample's disagreement is one draw of that noise: 0.01 or 0.25 mm, by luck)."""
    from calib.model import default_model
    seen: dict[int, float] = {}
    deadline = time.monotonic() + seconds
    live = request(sock, "live", timeout=5.0)
    while time.monotonic() < deadline:
        live = request(sock, "live", timeout=5.0)
        seen[live["seq"]] = live["consistency_mm"]
        time.sleep(0.05)
    rms = math.sqrt(sum(v * v for v in seen.values()) / len(seen))
    noise = math.sqrt(sum(float(v) ** 2 for v in default_model().noise_mm) / 4)
    d = " ".join(f"{v:7.2f}" for v in live["lengths_mm"])
    version = live["calibration_version"]
    return (f"d1..d4 = {d} mm (calibration {f'v{version}' if version else 'blueprint'});\n"
            f"   the four LVDTs disagree by {rms:.3f} mm RMS over {len(seen)} samples "
            f"where the A/D noise alone gives {noise:.3f} mm")


def untouched_report(job: dict[str, Any], replaced: int) -> list[str]:
    """For every fitted offset but the replaced one: how far it moved against 3 times the
    combined 1-sigma of the calibration it started from and the new one (the
    threshold of ``calib diff``: 1 sigma is exceeded by chance a third of the time)."""
    rec = job["version"]
    before = job["started_from"]
    out = []
    for name in rec["identified"]:
        if not name.startswith("d0") or name == f"d0{replaced}":
            continue
        moved = rec["parameters"][name] - before["parameters"][name]
        old = before["std"].get(name, 0.0)
        combined = math.hypot(old, rec["std"][name])
        verdict = "beyond" if abs(moved) > 3.0 * combined else "within"
        whose = (f"v{before['version']}'s and the new one's combined" if old else
                 "the new version's, the blueprint has none")
        out.append(f"   {name} moved {moved:+.3f} mm = {abs(moved) / combined:.1f} sigma "
                   f"(1-sigma {combined:.3f} mm: {whose}): {verdict} 3 sigma")
    return out


def truth_report(job: dict[str, Any]) -> str:
    """The replaced offset against the simulated truth, in its 1-sigma."""
    rec = job["version"]
    got, s = rec["parameters"]["d03"], rec["std"]["d03"]
    z = abs(got - DEMO_TRUTH["d03"]) / s
    return (f"   d03 = {got:.3f} +- {s:.3f} mm, {z:.1f} sigma from the true "
            f"{DEMO_TRUTH['d03']} mm (an honest 1-sigma: within 2 sigma 19 runs in 20)")


def run_demo(seconds: float = 300.0, workdir: str | os.PathLike[str] | None = None,
             speed: float = 1.0) -> int:
    """Run the demo; 0 when the live recalibration was accepted, else 1.

    ``seconds``: the job's ``--duration``; ``speed``: the simulated shoulder's pace.

    Raises
    ------
    CliError
        A step that failed, naming it and where its log is.
    """
    work = Path(workdir) if workdir else Path(tempfile.mkdtemp(prefix="daqd-demo-"))
    work.mkdir(parents=True, exist_ok=True)
    cfg = work / "daqd.toml"
    _say(f"1. configuration  {cfg}\n   (sim driver; LVDT 3 was replaced: its offset is "
         f"d03 = {DEMO_TRUTH['d03']} mm where the blueprint says 97.0, its bench gain "
         f"{DEMO_TRUTH['S3']} mm/V)")
    daqd = Daqd(work, text=_CONFIG.format(speed=speed, **DEMO_TRUTH))
    sock, log = daqd.socket, daqd.log
    try:
        daqd.start(timeout=30.0)
    except DaqdError as e:
        raise CliError(str(e)) from None
    try:
        _say(f"2. daqd started   pid {daqd.pid}, log {log}")
        _say(f"3. live lengths before: {_lengths(sock)}")
        argv = ["--config", str(cfg), "recalibrate", "--live", "--replaced", str(REPLACED),
                "--gains", f"S3={DEMO_TRUTH['S3']}", "--duration", f"{seconds:g}"]
        _say(f"4. recalibrating  daqctl {' '.join(argv)}\n   (the simulated hand moves "
             "by itself; at the machine you would move where 'next:' says)")
        from .main import main as daqctl
        code = daqctl(argv)
        job = request(sock, "recalibrate_status", timeout=5.0)
        if code != 0 or job is None or job["state"] != "accepted":
            _say(f"   the recalibration was not accepted (exit {code}); the reason is "
                 f"printed above. A longer one ('--seconds 600') gives it more poses.")
            return 1
        time.sleep(0.5)                        # a sample under the new calibration
        _say(f"5. live lengths after:  {_lengths(sock)}")
        _say("6. the replaced offset against the truth the simulation used:")
        _say(truth_report(job))
        _say("   the offsets not replaced (they check that nothing else moved):")
        for line in untouched_report(job, REPLACED):
            _say(line)
    finally:
        stopped = daqd.stop(timeout=30.0)
    _say(f"7. done (daqd stopped, exit code {stopped}). Everything is in {work}:\n"
         f"   daqctl --config {cfg} sessions list      # the capture session\n"
         f"   daqctl --config {cfg} calib show         # the version the job wrote")
    return 0
