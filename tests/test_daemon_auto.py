"""Autonomous calibration in daqd (issue 20, the daemon's side): ``[calibration] auto``.

Real parts: a daqd on the sim driver at ``speed = 8`` (minutes of motion in seconds:
the auto-calibrator counts seconds of motion from sample numbers), its worker process,
the store on disk and daqctl as its own process. v1 is fitted with ``daqctl
recalibrate --from`` a minute of simulated hand motion at the true values; then LVDT
2's core slips 0.6 mm (``[driver.truth] d02 = 97.6``)."""

from __future__ import annotations

import json
import os
import pickle
import shutil
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from bench import bench_auto_daemon
from daq.harness import Daqd
from support import messages

RATE_HZ = 20.0                        # the sim's board rate (the model's)
MOTION_LIMIT_S = 240.0                # the issue's: seconds of motion to the proposal
SLIP = '[driver.truth]\nd02 = 97.6'


def _sim(seed: int, truth: str = "") -> str:
    return f'name = "sim"\nseed = {seed}\nspeed = 8\n{truth}'


def _auto(mode: str) -> str:
    return f'\n[calibration]\nauto = "{mode}"\n'


@pytest.fixture(scope="module")
def v1_state(tmp_path_factory) -> Path:
    """A state directory whose store holds v1: the four offsets fitted from a minute of
    simulated hand motion at the true values (the blueprint)."""
    return bench_auto_daemon.make_v1(tmp_path_factory.mktemp("v1"))


def _daqd(tmp_path: Path, v1_state: Path, driver: str, mode: str) -> Daqd:
    shutil.copytree(v1_state, tmp_path / "state")
    return Daqd(tmp_path, driver=driver, extra=_auto(mode))


def _versions(d: Daqd) -> dict[int, dict]:
    doc = json.loads(d.ctl("calib", "list", "--json").stdout)
    return {v["version"]: v for v in doc["versions"]}


def _show(d: Daqd, version: int) -> dict:
    return json.loads(d.ctl("calib", "show", str(version), "--json").stdout)


def _motion_s(status: dict) -> float:
    return status["samples"] / RATE_HZ


def _wait(d: Daqd, until, motion_s: float, what: str) -> dict:
    """Poll ``status`` until ``until(status)``, at most ``motion_s`` seconds of motion
    (and a generous wall-clock bound for a loaded machine)."""
    deadline = time.monotonic() + 20 + 2 * motion_s / 8
    while True:
        st = d.call("status")
        if until(st):
            return st
        assert _motion_s(st) <= motion_s and time.monotonic() < deadline, (
            f"{what}: not within {motion_s:g} s of motion ({_motion_s(st):.0f} s so far): "
            f"{st['auto']}, {st['calibration_health']}")
        time.sleep(0.5)


def _daq_log(session_path: str) -> list[str]:
    return [m["message"] for _, m in messages(Path(session_path))["/daq/log"]]


def test_a_slip_is_proposed_not_activated_reproducible_and_accepted(tmp_path, v1_state):
    d = _daqd(tmp_path, v1_state, _sim(5, SLIP), "propose")
    try:
        d.start()
        rec = json.loads(d.ctl("record", "start", "--json").stdout)
        st = _wait(d, lambda s: s["auto"]["proposal"], MOTION_LIMIT_S, "a proposal")
        took = _motion_s(st)
        auto = st["auto"]
        n = auto["proposal"]["version"]
        versions = _versions(d)
        assert versions[n]["status"] == "proposed" and not versions[n]["active"], versions
        assert versions[1]["active"] and versions[1]["status"] == "active"
        assert set(versions) == {1, n} and n == 2
        doc = _show(d, n)
        d02, sigma = doc["parameters"]["d02"], doc["std"]["d02"]
        assert sigma <= 0.1 and abs(d02 - 97.6) <= 3 * sigma, (d02, sigma)
        assert doc["identified"] == ["d02"] and doc["previous"] == 1
        # the provenance: source auto, the watch's verdict, the evidence, the line
        prov = doc["auto"]
        assert prov["source"] == "auto" and prov["mode"] == "propose"
        assert prov["verdict"]["suspect_lvdt"] == 2 and prov["verdict"]["calibration"] == "v1"
        ev = prov["evidence"]
        assert ev["param"] == "d02" and ev["lvdt"] == 2 and ev["z"] > 3
        assert ev["value"] == d02 and ev["std"] == sigma
        line = auto["proposal"]["message"]
        assert line == prov["message"] and line.startswith(
            f"v2 proposed: d02 +{d02 - _show(d, 1)['parameters']['d02']:.2f} +- "
            f"{sigma:.2f} mm since v1 (LVDT 2 slipped?); accept with daqctl calib accept 2")
        assert auto["last"]["message"] == line and auto["mode"] == "propose"
        assert auto["open_proposals"] == 1 and auto["fits"]["proposed"] == 1
        assert st["calibration"]["label"] == "v1"        # not active
        # the watch points at the correction, not at a person's recalibration
        health = st["calibration_health"]
        assert health["status"] == "suspect" and health["message"].endswith(
            "; daqd's auto-calibration fits it once the LVDT is named (its line in daqctl "
            "status)"), health
        human = d.ctl("status").stdout
        assert f"auto         {line}" in human, human
        # the session: ordinary, small, named auto-..., hashed in the version
        sid = doc["session_id"]
        sessions = {s["id"]: s for s in json.loads(d.ctl("sessions", "list", "--json").stdout)}
        s = sessions[sid]
        assert s["name"].startswith("auto-") and s["name"].endswith("-d02")
        assert s["status"] == "complete" and s["samples"] == ev["poses"] <= 1200
        assert doc["samples_used"]["count"] == len(ev["rows"])
        assert [f["sha256"] for f in doc["data_files"]] and all(
            len(f["sha256"]) == 64 for f in doc["data_files"])
        # `recalibrate --from` that session reproduces the proposal (v1 still active)
        again = json.loads(d.ctl("recalibrate", "--from", sid, *ev["recalibrate_args"],
                                 "--dry-run", "--json").stdout)
        assert again["parameters"]["d02"] == pytest.approx(d02, abs=1e-6)
        assert again["samples_used"]["count"] == doc["samples_used"]["count"]
        # the journal and /daq/log say a proposal waits, in that one line
        d.ctl("record", "stop")
        assert any(m.startswith(f"auto-calibration: {line}") for m in _daq_log(rec["path"]))
        assert f"auto-calibration: {line}" in d.log.read_text()

        # a restart does not propose the same correction again
        assert d.stop() == 0
        d.start()
        st = _wait(d, lambda s: s["calibration_health"]["suspect_lvdt"] == 2
                   and _motion_s(s) >= 60, 120, "the slip named again after a restart")
        assert st["auto"]["proposal"]["version"] == 2 and set(_versions(d)) == {1, 2}
        assert "proposed" not in st["auto"]["fits"]

        # accepted: active, and the daemon has it in force
        out = d.ctl("calib", "accept", "2").stdout
        assert "v2" in out
        versions = _versions(d)
        assert versions[2]["active"] and versions[2]["status"] == "active"
        st = _wait(d, lambda s: s["calibration"]["label"] == "v2", 120, "v2 in force")
        assert st["auto"]["proposal"] is None
        assert d.stop() == 0
    finally:
        d.close()
    print(f"proposal after {took:.0f} s of motion")


def test_no_slip_no_proposal(tmp_path, v1_state):
    d = _daqd(tmp_path, v1_state, _sim(6), "propose")
    try:
        d.start()
        deadline = time.monotonic() + 20 + 2 * MOTION_LIMIT_S / 8
        health = []
        while (st := d.call("status"))["samples"] < MOTION_LIMIT_S * RATE_HZ:
            assert time.monotonic() < deadline, st
            health.append(st["calibration_health"]["status"])
            assert st["auto"]["proposal"] is None, st["auto"]
            time.sleep(1.0)
        # (not in the loop: under load the worker process may take seconds to start)
        assert st["auto"]["worker_pid"] and st["auto"]["problem"] is None, st["auto"]
        assert "ok" in health and "suspect" not in health, health
        assert st["auto"]["poses"] > 100 and st["auto"]["fits"] == {}
        assert set(_versions(d)) == {1}
        assert "auto         propose: " in d.ctl("status").stdout
        # its worker killed: acquisition goes on, status and the journal say so
        os.kill(st["auto"]["worker_pid"], signal.SIGKILL)
        st = _wait(d, lambda s: s["auto"]["problem"], MOTION_LIMIT_S + 80, "the death seen")
        assert st["auto"]["problem"] == ("the worker process died (exit code -9); started "
                                         "again in 30 s") and st["auto"]["worker_pid"] is None
        before = st["samples"]
        time.sleep(1.0)
        assert d.call("status")["samples"] > before
        assert f"auto-calibration: {st['auto']['problem']}" in d.log.read_text()
        assert "auto         propose: the worker process died" in d.ctl("status").stdout
    finally:
        d.close()


def test_activate_corrects_the_slip_the_watch_confirms_and_rollback_restores_v1(
        tmp_path, v1_state):
    d = _daqd(tmp_path, v1_state, _sim(7, SLIP), "activate")
    try:
        d.start()
        st = _wait(d, lambda s: (s["auto"]["last"] or {}).get("status") == "confirmed",
                   MOTION_LIMIT_S + 60, "the activation confirmed")
        assert st["calibration"]["label"] == "v2" and st["calibration_health"]["status"] == "ok"
        assert st["calibration_health"]["calibration"] == "v2"
        versions = _versions(d)
        assert versions[2]["active"] and versions[2]["status"] == "active"
        doc = _show(d, 2)
        assert doc["auto"]["mode"] == "activate"
        assert abs(doc["parameters"]["d02"] - 97.6) <= 3 * doc["std"]["d02"]
        log = d.log.read_text()
        assert "auto-calibration: v2 activated without a person: d02 +0." in log
        assert "undo with daqctl calib rollback" in log
        assert "auto-calibration: v2 confirmed: the drift watch says ok under v2" in log
        assert st["auto"]["last"]["message"].startswith("v2 confirmed")
        out = d.ctl("calib", "rollback").stdout
        assert "active calibration: v1" in out
        st = _wait(d, lambda s: s["calibration"]["label"] == "v1", 120, "v1 in force again")
        assert _versions(d)[1]["active"]
        # a person undid it: the same correction does not come back by itself (it did,
        # a few seconds later, before the rolled-back proposal counted as decided)
        then = _motion_s(st)
        st = _wait(d, lambda s: _motion_s(s) >= then + 90, then + 100, "90 s of motion")
        assert st["calibration"]["label"] == "v1" and sorted(_versions(d)) == [1, 2]
        assert st["calibration_health"]["status"] == "suspect"       # the watch still says
        assert st["auto"]["last"]["message"].startswith(
            "v2 (d02) was rolled back to v1: not proposed again under v1"), st["auto"]
    finally:
        d.close()


def test_no_proposal_while_a_live_recalibrate_job_runs(tmp_path, v1_state):
    """A live job (a dry run held for 150 s of motion by an unreachable target) decides
    the next calibration: while it runs the slip it would name is not proposed; after
    it, it is."""
    d = _daqd(tmp_path, v1_state, _sim(8, SLIP), "propose")
    try:
        d.start()
        job = d.call("recalibrate_start", dry_run=True, duration_s=150.0,
                     target_sigma_mm=0.001)
        seen = []
        while (st := d.call("status"))["calibration_job"]["state"] in ("starting", "running"):
            seen.append((st["calibration_health"]["suspect_lvdt"], st["auto"]["proposal"]))
            assert st["auto"]["proposal"] is None and set(_versions(d)) == {1}, st["auto"]
            assert _motion_s(st) < 300, st["calibration_job"]
            time.sleep(1.0)
        assert st["calibration_job"]["job"] == job["job"]
        assert sum(1 for lvdt, _ in seen if lvdt == 2) >= 3, seen     # the watch named it
        start = _motion_s(st)
        st = _wait(d, lambda s: s["auto"]["proposal"], start + MOTION_LIMIT_S,
                   "a proposal after the job")
        assert st["auto"]["proposal"]["version"] == 2
        # rejected by a person: status says so within a pass, and v1 stays
        d.ctl("calib", "reject", "2", "--reason", "checked the mount: it did not move")
        st = _wait(d, lambda s: s["auto"]["proposal"] is None, 1e9, "the rejection seen")
        assert st["auto"]["last"]["message"] == "v2 is rejected now: no proposal open"
        assert st["auto"]["open_proposals"] == 0 and st["calibration"]["label"] == "v1"
        assert _versions(d)[2]["status"] == "rejected"
    finally:
        d.close()


@pytest.mark.parametrize("line, says", [
    ('auto = "sometimes"', "key calibration.auto: expected one of 'off', 'propose', "
                           "'activate', got 'sometimes'"),
    ("auto_window_h = 0", "key calibration.auto_window_h: expected a number in [0.05, "
                          "8760], got 0"),
    ("auto_plausible_mm = 0", "key calibration.auto_plausible_mm: expected a number in "
                              "(0, 10], got 0"),
])
def test_a_bad_auto_key_is_one_line_and_exit_78(tmp_path, line, says):
    d = Daqd(tmp_path, extra=f"\n[calibration]\n{line}\n")
    d.spawn()
    assert d.proc is not None and d.proc.wait(60) == 78
    err = [ln for ln in d.log.read_text().splitlines() if ln.strip()]
    assert len(err) == 1 and err[0].endswith(f"{d.config}: {says}"), err
    assert not (tmp_path / "state").exists()


def test_the_auto_messages_round_trip_through_pickle(model):
    from calib.auto import Suspect, propose
    from calib.simulate import SimulatedShoulder
    from daq.daemon import autoprotocol as ap
    from daq.daemon.jobprotocol import Ack, Cancel, Ready, Samples, WorkerError
    from daq.daemon.autoworker import KeptStamps
    s = SimulatedShoulder(model.with_values({"d02": 97.6}), seed=2).take(400)
    t = np.arange(400) * 50_000_000
    out = propose(s.counts, t, model, "v1", Suspect(2, calibration="v1"))
    stamps = np.arange(400 * 7).reshape(400, 7)
    f = ap.InForce(model, "v1", {"d02": 0.03}, ("d02",))
    examples = [Samples(s.counts, np.zeros(400, dtype=np.int64), np.arange(400), stamps),
                ap.Judged({"status": "ok"}),
                f, Cancel(), Ready(10), Ack(), ap.AutoState({"poses": 3}),
                ap.AutoFitted(out, stamps), WorkerError("x"), ap.AutoSpec(f, 20.0, 3600.0)]
    assert {type(m) for m in examples} == set(ap.MESSAGES) | {ap.AutoSpec}
    for m in examples:
        back = pickle.loads(pickle.dumps(m))
        assert type(back) is type(m)
    back = pickle.loads(pickle.dumps(ap.AutoFitted(out, stamps)))
    assert back.outcome.message(2) == out.message(2) and np.array_equal(back.stamps, stamps)
    # the stamps follow the collector's poses: those it no longer keeps leave
    kept = KeptStamps()
    kept.update(stamps[:200], t[:200], t[50:200:2])
    kept.update(stamps[200:], t[200:], np.concatenate((t[100:200:2], t[300:])))
    assert np.array_equal(kept.t_ns, np.concatenate((t[100:200:2], t[300:])))
    assert np.array_equal(kept.of(t[[300, 100]]), stamps[[300, 100]])
