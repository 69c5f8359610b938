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
    agree = r"\s+the four LVDTs disagree by ([0-9.]+) mm RMS over (\d+) samples where the " \
            r"A/D noise alone gives ([0-9.]+) mm"
    before = re.search(r"lengths before: .*\(calibration blueprint\);" + agree, out)
    after = re.search(r"lengths after: .*\(calibration v1\);" + agree, out)
    assert before and after, out
    # an RMS over many samples (one sample is one draw of the noise), beside the noise's
    # level: 3.7 mm off on one leg before; that level (about 0.15 mm) after
    assert int(before.group(2)) >= 10 and int(after.group(2)) >= 10
    noise = float(after.group(3))
    assert float(before.group(1)) > 5 * noise and float(after.group(1)) < 1.5 * noise
    # the verdict, as recalibrate --from says it (tests/test_cli_calib_e2e.py)
    assert "verdict: accepted, every gate passed" in out
    agreement = re.search(r"sensor agreement over the last 10 s \((\d+) samples\): RMS "
                          r"([0-9.]+) mm where the A/D noise predicts ([0-9.]+) mm", out)
    assert agreement and int(agreement.group(1)) >= 100
    assert "old: the blueprint, no calibration yet" in out and "coverage " in out
    assert "((" not in out and "cancelled: cancelled" not in out
    truth = re.search(r"d03 = ([0-9.]+) \+- ([0-9.]+) mm, ([0-9.]+) sigma from the true "
                      r"100.7 mm", out)
    got, s, z = (float(truth.group(i)) for i in (1, 2, 3)) if truth else (0.0, 1.0, -1.0)
    assert abs(z - abs(got - 100.7) / s) < 0.1, out   # the number printed is the numbers'
    untouched = re.findall(r"(d0[124]) moved ([-+][0-9.]+) mm = [0-9.]+ sigma \(1-sigma "
                           r"([0-9.]+) mm: the new version's, the blueprint has none\): "
                           r"(within|beyond) 3 sigma", out)
    assert sorted(u[0] for u in untouched) == ["d01", "d02", "d04"], out
    for _, moved, combined, verdict in untouched:    # the verdict is the numbers' own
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
