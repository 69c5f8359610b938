"""The drift watch in daqd (issue 11): on the sim driver with LVDT 2 off the blueprint by
0.6 mm and the blueprint in force, ``status --json`` turns to suspect, LVDT 2, within
90 s; with the true model it stays ok; a change of state reaches the journal and
``/daq/log``."""

from __future__ import annotations

import json
import time
from pathlib import Path

from daq.harness import Daqd
from support import messages

KEYS = {"status", "suspect_lvdt", "estimate_mm", "window_s", "message"}


def _health(daqd: Daqd) -> dict:
    return daqd.call("status")["calibration_health"]


def test_a_moved_offset_is_named_within_90_s(tmp_path):
    daqd = Daqd(tmp_path, driver='name = "sim"\nseed = 7\n[driver.truth]\nd02 = 97.6')
    try:
        daqd.start()
        t0 = time.monotonic()
        rec = json.loads(daqd.ctl("record", "start", "--json").stdout)
        first = _health(daqd)
        assert KEYS <= set(first) and first["status"] in ("unknown", "ok", "suspect")
        seen = []
        while time.monotonic() - t0 < 90:
            h = _health(daqd)
            seen.append(h["status"])
            if h["status"] == "suspect" and h["suspect_lvdt"] == 2:
                break
            assert h["status"] != "suspect" or h["suspect_lvdt"] in (None, 2), h
            time.sleep(0.5)
        took = time.monotonic() - t0
        assert h["status"] == "suspect" and h["suspect_lvdt"] == 2, (took, h, seen)
        assert 0.45 < h["estimate_mm"] < 0.75 and h["effect"] == "offset"
        assert 0 < h["window_s"] and "LVDT 2" in h["message"]
        assert json.loads(daqd.ctl("status", "--json").stdout)["calibration_health"][
            "suspect_lvdt"] == 2
        human = daqd.ctl("status").stdout
        assert "cal. health  suspect: " in human and "LVDT 2's offset" in human
        daqd.ctl("record", "stop")
        logged = [m["message"] for _, m in messages(Path(rec["path"]))["/daq/log"]]
        assert any(m.startswith("calibration health: suspect") for m in logged), logged
        assert daqd.stop() == 0
    finally:
        daqd.close()
    assert "calibration health: suspect" in daqd.log.read_text()
    print(f"named LVDT 2 after {took:.1f} s")


def test_the_true_model_stays_ok(tmp_path):
    daqd = Daqd(tmp_path, driver='name = "sim"\nseed = 8')
    try:
        daqd.start()
        deadline = time.monotonic() + 40
        statuses = []
        while time.monotonic() < deadline:
            h = _health(daqd)
            statuses.append(h["status"])
            if statuses.count("ok") >= 10:
                break
            time.sleep(0.5)
        assert "suspect" not in statuses and statuses[-1] == "ok", statuses
        assert h["suspect_lvdt"] is None and abs(h["estimate_mm"]) < 0.1
    finally:
        daqd.close()


def test_right_after_a_rollback_health_names_the_version_in_force(tmp_path):
    """Issue 18: ``status`` printed ``calibration v1`` beside ``ok: the four LVDTs agree
    under v2`` for about a second after a rollback. Health is judged under, and names,
    the calibration in force: right after the change it is ``unknown`` (the window
    starts again), never the previous version's verdict."""
    from calib.model import default_model
    from calib.store import CalibrationStore
    model = default_model()
    store = CalibrationStore(tmp_path / "state")
    for d03 in (97.0, 97.01):                       # both right for the simulated arm
        store.write(parameters=model.with_values({"d03": d03}).as_dict(), std={"d03": 0.02},
                    identified=["d03"], fit={"method": "ml", "status": "converged"})
    daqd = Daqd(tmp_path, driver='name = "sim"\nseed = 8')
    try:
        daqd.start()
        deadline = time.monotonic() + 40
        while (h := _health(daqd))["status"] != "ok":
            assert time.monotonic() < deadline, h
            time.sleep(0.3)
        assert h["calibration"] == "v2" and "under v2" in h["message"]
        out = daqd.ctl("calib", "rollback").stdout
        assert "active calibration: v1" in out and "v1 in force" in out
        seen = []
        for _ in range(15):                         # the first 1.5 s after the change
            st = daqd.call("status")
            cal, h = st["calibration"], st["calibration_health"]
            seen.append((cal["label"], h["status"], h["calibration"], h["message"]))
            time.sleep(0.1)
        for label, status, judged, message in seen:  # 8 s of motion before a verdict
            assert (label, status, judged) == ("v1", "unknown", "v1"), seen
            assert ("window restarting under v1" in message
                    or "not enough motion yet under v1" in message), seen
        human = daqd.ctl("status").stdout
        assert "calibration  v1" in human and "under v2" not in human
    finally:
        daqd.close()
