"""``daqctl demo``: daemon on the sim driver, a recording, a recalibration from it."""

from __future__ import annotations

import json
import subprocess
import sys


def test_demo_records_and_recalibrates_the_replaced_sensor(tmp_path):
    r = subprocess.run([sys.executable, "-m", "daq.cli", "demo", "--seconds", "15",
                        "--workdir", str(tmp_path)], capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "daqd stopped   exit code 0" in r.stdout
    sessions = json.loads(subprocess.run(
        [sys.executable, "-m", "daq.cli", "--config", str(tmp_path / "daqd.toml"), "sessions",
         "list", "--json"], capture_output=True, text=True, timeout=60).stdout)
    assert len(sessions) == 1 and sessions[0]["status"] == "complete"
    assert abs(sessions[0]["samples"] - 300) <= 1
    active = json.loads(subprocess.run(
        [sys.executable, "-m", "daq.cli", "calib", "show", "--json", "--state-dir",
         str(tmp_path / "state")], capture_output=True, text=True, timeout=60).stdout)
    p, std = active["parameters"], active["std"]
    assert active["version"] == 1
    assert abs(p["d03"] - 100.7) < 5 * std["d03"] + 0.05          # the replaced sensor found
    for name in ("d01", "d02", "d04"):
        assert abs(p[name] - 97.0) < 5 * std[name] + 0.05
