"""Helpers the test modules share (not a test module: no test imports another).

The daqd process itself is :class:`daq.harness.Daqd` (the ``daqd`` fixture in
conftest.py); here are the readers and sample data several test files use.
"""

from __future__ import annotations

import fcntl
import json
import shutil
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest
from mcap.reader import make_reader

from calib.model import default_model
from daq.config import SessionSettings
from daq.harness import Daqd
from daq.daemon.calibration_in_force import ActiveCalibration
from daq.daemon.derive import Derived
from daq.daemon.recorder import Recorder
from daq.session import SessionContext
from drivers.base import Sample

JS_DIR = Path(__file__).resolve().parent / "js"


def messages(path: Path) -> dict[str, list]:
    """topic -> [(log_time, decoded JSON)], read with the mcap library's seeking reader."""
    out: dict[str, list] = {}
    with open(path, "rb") as f:
        for _schema, channel, msg in make_reader(f).iter_messages(log_time_order=False):
            out.setdefault(channel.topic, []).append((msg.log_time, json.loads(msg.data)))
    return out


def js_node() -> str:
    """node, with tests/js's packages (package.json, pinned by its lockfile) installed."""
    node, npm = shutil.which("node"), shutil.which("npm")
    if node is None or npm is None:
        pytest.fail("node and npm are needed to check sessions with @mcap/core and the "
                    "foxglove schemas (install Node.js 20); these checks are part of the "
                    "contract, not optional")
    wanted = json.loads((JS_DIR / "package.json").read_text())["dependencies"]
    # one install at a time: parallel test workers (pytest -n) share tests/js
    with open(JS_DIR / "node_modules.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not all((JS_DIR / "node_modules" / name).is_dir() for name in wanted):
            r = subprocess.run([npm, "install", "--no-audit", "--no-fund"], cwd=JS_DIR,
                               capture_output=True, text=True, timeout=600)
            assert r.returncode == 0, f"npm install in {JS_DIR} failed:\n{r.stderr}"
    return node


def node_summary(path: Path) -> dict:
    """The session as @mcap/core reads it (tests/js/read-session.mjs)."""
    node = js_node()
    r = subprocess.run([node, str(JS_DIR / "read-session.mjs"), str(path)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, f"@mcap/core could not read {path}:\n{r.stderr}"
    return json.loads(r.stdout)


CTX = SessionContext(robot_id="r1", operator="op", driver="test", config_text="[driver]\n",
                     calibration_version=None, calibration_json='{"version": null}')
DERIVED = Derived(lengths_mm=[97.0, 97.1, 97.2, 97.3], quaternion=[0.0, 0.0, 0.0, 1.0],
                  zyz_deg=[0.0, 0.0, 0.0], consistency_mm=0.02,
                  residual_mm=[0.01, -0.01, 0.0, 0.0], converged=True, calibration_version=None)


def samples(n: int, t0_ns: int = 1_800_000_000_000_000_000, seq0: int = 65530):
    """n samples 50 ms apart whose seq wraps at 65536."""
    return [Sample(counts=(2048 + i % 7, 2000, 1999, 4095), seq=(seq0 + i) % 65536,
                   status=0, t_mono_ns=10**9 + i * 50_000_000,
                   t_wall_ns=t0_ns + i * 50_000_000, gap=0) for i in range(n)]


BLUEPRINT = ActiveCalibration(default_model(), None, '{"version": null}', "blueprint")


def recorder(tmp_path, **settings) -> Recorder:
    ctx = lambda: SessionContext("r", "o", "test", "", None, BLUEPRINT.json_text)  # noqa: E731
    r = Recorder(tmp_path, SessionSettings(chunk_seconds=0.1, fsync="close", **settings), ctx)
    r.start_thread()
    return r


def read(path):
    out = {}
    with open(path, "rb") as f:
        for _s, ch, m in make_reader(f).iter_messages():
            out.setdefault(ch.topic, []).append(json.loads(m.data))
    return out


SIM = ('name = "sim"\nseed = 5\nspeed = 10.0\n\n[driver.truth]\nd03 = 100.7\nS3 = 3.731')


def wait_job(d: Daqd, states, timeout=60.0) -> dict:
    deadline = time.monotonic() + timeout
    while True:
        st = d.call("recalibrate_status")
        if st is not None and st["state"] in states:
            return st
        assert time.monotonic() < deadline, f"job still {st and st['state']}"
        time.sleep(0.1)


def doctor(path: Path) -> list[dict]:
    """The findings of ``pymcap-cli doctor`` on ``path``, and its summary last."""
    exe = shutil.which("pymcap-cli", path=str(Path(sys.executable).parent)) \
        or shutil.which("pymcap-cli")
    assert exe, "pymcap-cli is in the test extra: pip install -e '.[test]'"
    r = subprocess.run([exe, "doctor", str(path), "--format", "jsonl"], capture_output=True,
                       text=True, timeout=120)
    lines = [json.loads(ln) for ln in r.stdout.splitlines() if ln.startswith("{")]
    assert lines and lines[-1]["type"] == "summary", r.stdout + r.stderr
    errors = [f for f in lines if f.get("severity") == "error"]
    assert r.returncode == 0 and not errors and lines[-1]["errors"] == 0, \
        f"{path}: {errors or r.stderr}"
    return lines


def write_proposal(store, param: str = "d02", value: float | None = None,
                   std: float | None = None,
                   *, mode: str = "propose", session_id: str | None = None, poses: int = 412):
    """Write a proposal as daqd does (``store.write(activate=False, auto=...)``), on top of
    the active version: its ``auto`` from a real :class:`calib.auto.Outcome` (its
    ``evidence()`` and ``message(version)``) and the drift watch's verdict, with the
    numbers given instead of a fit (default: ``param`` moved 0.6 mm +- 0.02, a gain 0.6 %
    +- 0.05 %)."""
    import math

    import numpy as np

    from calib.auto import Outcome, Suspect
    from calib.drift import Verdict
    from calib.model import GAINS
    active = store.active()
    base = active.to_model(default_model()) if active is not None else default_model()
    label = f"v{active.version}" if active is not None else "blueprint"
    lvdt = int(param[1:])
    effect = "gain" if param in GAINS else "offset"
    was = base.values[param]
    value = (was * 1.006 if effect == "gain" else was + 0.6) if value is None else value
    std = (was * 0.0005 if effect == "gain" else 0.02) if std is None else std
    was_std = active.std.get(param, 0.0) if active is not None else 0.0
    # the watch's estimate is a length: a gain's at the window's RMS stroke (about 5 V)
    estimate = round((value - was) * (5.0 if effect == "gain" else 1.0), 3)
    suspect = Suspect(lvdt, effect, label, z=8.1, estimate_mm=estimate)
    outcome = Outcome(status="proposed", suspect=suspect, since=label, param=param,
                      active_value=was, active_std=was_std, value=value, std=std,
                      z=(value - was) / math.hypot(std, was_std), reason="", advice=None,
                      counts=np.zeros((poses, 4)), t_ns=np.arange(poses), std_fit=std * 0.9,
                      recalibrate_args=("--params", param))
    verdict = Verdict("suspect", lvdt, estimate, 60.0, f"LVDT {lvdt} moved?",
                      effect=effect, z=8.1, calibration=label).as_dict()
    return store.write(
        parameters=base.with_values({param: value}).as_dict(), std={param: std},
        identified=[param], fit={"method": "ml", "loss": "linear", "poses_used": poses,
                                 "residual_rms_mm": 0.004},
        model_source=base.source, session_id=session_id, samples_used=range(poses),
        gains_from=active, activate=False,
        auto=lambda version: {"source": "auto", "mode": mode, "verdict": verdict,
                              "evidence": outcome.evidence(),
                              "message": outcome.message(version)})


class Tmux:
    """A tmux server of the test's own (``-L``), one window of a given size."""

    def __init__(self, width: int, height: int, command: str) -> None:
        tmux = shutil.which("tmux")
        if tmux is None:
            pytest.fail("tmux is needed to test what a terminal shows (.ci/run installs "
                        "it; apt-get install tmux)")
        self.base = [tmux, "-L", f"daqtest-{uuid.uuid4().hex[:8]}", "-f", "/dev/null"]
        self.run("new-session", "-d", "-s", "t", "-x", str(width), "-y", str(height),
                 command)
        self.run("set-option", "-t", "t", "history-limit", "5000")

    def run(self, *args: str) -> str:
        return subprocess.run(self.base + list(args), check=True, capture_output=True,
                              text=True, timeout=30).stdout

    def screen(self) -> list[str]:
        return self.run("capture-pane", "-p", "-t", "t").split("\n")

    def history(self) -> str:
        return self.run("capture-pane", "-p", "-S", "-", "-t", "t")

    def resize(self, width: int, height: int) -> None:
        self.run("resize-window", "-t", "t", "-x", str(width), "-y", str(height))

    def close(self) -> None:
        subprocess.run(self.base + ["kill-server"], capture_output=True, timeout=30)
