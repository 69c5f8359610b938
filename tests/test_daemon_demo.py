"""``daqctl demo``: daemon on the sim driver, a guided live recalibration of the replaced
LVDT 3, live lengths before and after, the untouched offsets checked."""

from __future__ import annotations

import json
import re
import subprocess
import sys


def test_demo_recalibrates_the_replaced_sensor_live(tmp_path):
    r = subprocess.run([sys.executable, "-m", "daq.cli", "demo", "--speed", "10",
                        "--workdir", str(tmp_path)], capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stdout + r.stderr
    out = r.stdout
    assert "daqd stopped, exit code 0" in out
    assert re.search(r"^ *[0-9.]+ s  [0-9]+ poses  sigma d01 ", out, re.M)  # plain lines
    before = re.search(r"lengths before: .* disagree by ([0-9.]+) mm", out)
    after = re.search(r"lengths after: .* disagree by ([0-9.]+) mm \(calibration 1\)", out)
    assert before and after
    # 3.7 mm off on one leg before; noise level (about 0.15 mm a leg) after
    assert float(before.group(1)) > 1.0 and float(after.group(1)) < 0.6
    untouched = re.findall(r"(d0[124]) moved ([-+][0-9.]+) mm \([0-9.]+ sigma\): "
                           r"(within|beyond) 3 combined sigma, the combined 1-sigma "
                           r"([0-9.]+) mm", out)
    assert sorted(u[0] for u in untouched) == ["d01", "d02", "d04"]
    for _, moved, verdict, combined in untouched:    # the verdict is the numbers' own
        assert verdict == ("beyond" if abs(float(moved)) > 3 * float(combined) else "within")
    sessions = json.loads(subprocess.run(
        [sys.executable, "-m", "daq.cli", "--config", str(tmp_path / "daqd.toml"), "sessions",
         "list", "--json"], capture_output=True, text=True, timeout=60).stdout)
    assert len(sessions) == 1 and sessions[0]["status"] == "complete"
    active = json.loads(subprocess.run(
        [sys.executable, "-m", "daq.cli", "calib", "show", "--json", "--state-dir",
         str(tmp_path / "state")], capture_output=True, text=True, timeout=60).stdout)
    p, std = active["parameters"], active["std"]
    assert active["version"] == 1 and p["S3"] == 3.731
    assert abs(p["d03"] - 100.7) < 3 * std["d03"] and std["d03"] <= 0.05
    # 4 sigma, the bound for a wrong version: the 1-sigma is honest, but the poses
    # decided on depend on timing (the window the worker takes in real time), and d01
    # and d04 are correlated -0.92, so one unlucky window moves both (the demo's former
    # seed 7 put them at -3.3 and +3.0 sigma; bench/bench_sigma.py)
    for name in ("d01", "d02", "d04"):
        assert abs(p[name] - 97.0) < 4 * std[name]
