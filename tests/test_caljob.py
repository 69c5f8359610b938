"""daqctl recalibrate --live against a real daqd on the sim driver (run 10 times faster
than real time: the same samples): the issue's done-when, a slow fit that does not
stall acquisition, Ctrl-C and --cancel, a second job, a daemon stopped mid-job, and a
refusal that writes nothing."""

from __future__ import annotations

import json
import os
import re
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader

from calib.model import default_model
from calib.store import CalibrationStore, rows_from_ranges
from daq.daemon.caljob import JobError, JobRequest
from daq.schemas import TOPICS
from daq.session import find_session, load_info
from support import SIM, wait_job
from daq.harness import Daqd

FINAL = ("accepted", "refused", "cancelled", "failed")


@pytest.fixture
def daqd(tmp_path):
    d = Daqd(tmp_path, driver=SIM)
    yield d.start()
    d.close()


def capture(d: Daqd, session_id: str) -> dict[str, list]:
    """The capture session's messages by topic (decoded), after checking it is complete."""
    info = find_session(d.sessions, session_id)
    assert info.status == "complete"
    out: dict[str, list] = {"attachments": []}
    for name in info.files:
        with open(d.sessions / name, "rb") as f:
            reader = make_reader(f, validate_crcs=True)
            for _s, ch, m in reader.iter_messages():
                out.setdefault(ch.topic, []).append((m.log_time, json.loads(m.data)))
        with open(d.sessions / name, "rb") as f:
            out["attachments"] += [a.name for a in make_reader(f).iter_attachments()]
    return out


def assert_no_sample_missing(d: Daqd, msgs: dict[str, list]) -> None:
    seqs = np.array([m["seq"] for _, m in msgs["/lvdt/raw"]])
    assert np.all(np.diff(seqs) % 65536 == 1) and all(m["gap"] == 0 for _, m in msgs["/lvdt/raw"])
    drops = d.call("status")["drops"]
    assert drops == {"missing": 0, "gaps": 0, "queue_overflows": 0}


def assert_the_guide_drawn(msgs: dict[str, list]) -> None:
    """The capture holds both scenes (issue 19): ``/calibration/guide`` valid
    ``foxglove.SceneUpdate`` messages in frame ``base``, the ghost at most once a second
    and saying the very words of the progress record it came with (the same cell as the
    terminal's "next"), the map, and the deletion of it all as the job ends."""
    from daq import scene
    validator = jsonschema.Draft202012Validator(scene.SCENE_UPDATE)
    guide = msgs[scene.GUIDE_TOPIC]
    assert msgs[scene.SCENE_TOPIC]
    for _, m in guide + msgs[scene.SCENE_TOPIC]:
        assert not [e.message for e in validator.iter_errors(m)]
    assert {e["frame_id"] for _, m in guide for e in m["entities"]} == {"base"}
    words = {t: m["next_move"] for t, m in msgs["/calibration/progress"]}
    ghosts = [(t, e) for t, m in guide for e in m["entities"] if e["id"] == "ghost"]
    # redrawn as the job goes (the drawing comes with the worker's progress, which at
    # nice 10 on a busy machine may wait seconds for a core: no rate from below)
    assert len(ghosts) >= 2, len(ghosts)
    for t, e in ghosts:
        assert e["texts"][0]["text"] == f"next: {words[t]}"
    assert np.min(np.diff([t for t, _ in ghosts])) >= 1e9 - 1
    assert any(e["id"] == "cells" for _, m in guide for e in m["entities"])
    assert guide[-1][1]["entities"] == [] and guide[-1][1]["deletions"][0]["type"] == 1


def test_done_when_replaced_lvdt3_is_found_and_swapped_in(daqd):
    r = daqd.ctl("recalibrate", "--live", "--replaced", "3", "--gains", "S3=3.731",
                 "--duration", "150", "--json")
    final = json.loads(r.stdout)                      # --json: only the final record
    assert final["state"] == "accepted", final["message"]
    v = final["version"]
    p, s = v["parameters"], v["std"]
    assert abs(p["d03"] - 100.7) <= 3 * s["d03"] and s["d03"] <= 0.05
    # the others where they were, within 4 sigma (the bound for a wrong version).
    # The 1-sigma is honest (bench/bench_sigma.py: std of z 1.03-1.06 over 60 seeds of
    # the worker's loop), but which poses the job decides on depends on timing: this
    # seed's d01 came out 1.1 to 2.3 sigma off over six runs, too close to 3 for a
    # test that must not flake.
    for n in ("d01", "d02", "d04"):
        assert abs(p[n] - 97.0) <= 4 * s[n] and s[n] <= 0.05
    assert p["S3"] == 3.731 and v["previous"] is None and v["session_id"] == final["session"]
    store = CalibrationStore(daqd.state)
    assert store.active_version() == v["version"] == 1
    st = daqd.call("status")
    assert st["calibration"]["version"] == 1 and st["calibration_job"]["state"] == "accepted"
    assert "calib job" in daqd.ctl("status").stdout
    msgs = capture(daqd, final["session"])
    assert_no_sample_missing(daqd, msgs)
    # the progress is in the recording, on its schema, at least once a second of the job
    schema = jsonschema.Draft202012Validator(TOPICS["/calibration/progress"].schema)
    progress = msgs["/calibration/progress"]
    for _, m in progress:
        schema.validate(m)
    t = np.array([lt for lt, _ in progress]) / 1e9
    assert np.max(np.diff(t)) <= 1.5 and progress[-1][1]["state"] == "accepted"
    assert "calibration-v0001.json" in msgs["attachments"]
    assert_the_guide_drawn(msgs)
    logs = [m["message"] for _, m in msgs["/daq/log"]]
    assert any("v1 written and in force" in m for m in logs)
    # the new calibration is in force from one sample on, in the same session
    versions = [m["calibration_version"] for _, m in msgs["/shoulder/consistency"]]
    k = versions.index(1)
    assert set(versions[:k]) == {None} and set(versions[k:]) == {1}
    # issue 18: a later job without --gains keeps S3 as the bench gain given in v1
    assert (v["gains"]["S3"], v["gain_versions"]) == ("bench", {"S3": 1})
    st = daqd.call("recalibrate_start", target_sigma_mm=0.1, duration_s=60.0)
    st = wait_job(daqd, FINAL, timeout=120)
    assert st["state"] == "accepted", st["message"]
    v2 = store.get(2)
    assert v2.previous == 1 and v2.parameters["S3"] == 3.731 and "S3" not in v2.identified
    assert v2.gains["S3"] == "bench" and v2.gain_label("S3") == "bench, v1"
    assert "  S3        3.7310  (bench, v1)" in daqd.ctl("calib", "show", "2").stdout


def test_a_live_version_records_the_samples_it_used_and_the_hash_of_their_files(daqd):
    from calib import recalibrate
    from calib.files import sha256_file
    from daq.rawfile import read_parts
    st = daqd.call("recalibrate_start", target_sigma_mm=0.1, duration_s=60.0)
    st = wait_job(daqd, FINAL, timeout=120)
    assert st["state"] == "accepted", st["message"]
    v = CalibrationStore(daqd.state).get(st["version"]["version"])
    assert v.session_id == st["session"]
    info = find_session(daqd.sessions, st["session"])
    assert info.status == "complete" and len(info.files) >= 2   # the part was finished
    # the data files: complete parts of the capture, still what their sha256 says
    assert [Path(f["file"]).name for f in v.data_files] == info.files[:len(v.data_files)]
    for f in v.data_files:
        assert sha256_file(f["file"]) == f["sha256"]
        assert Path(f["file"]).stat().st_size == f["bytes"]
    # the rows, read back through the product's read path, are the samples fitted:
    # the same decision on them gives the same offsets
    raw = read_parts([daqd.sessions / n for n in info.files])
    used = rows_from_ranges(v.samples_used["rows"])
    assert v.samples_used["count"] == len(used) > 100 and v.samples_used["t0_ns"] == raw.start_ns
    excluded = v.fit.get("excluded_indices") or []
    kept = sorted(set(used) | set(excluded))
    assert len(kept) == v.fit["capture"]["kept_poses"]
    log_ns = raw.log_ns[used]
    assert [log_ns.min(), log_ns.max()] == v.fit["capture"]["log_time_ns"]
    again = recalibrate(raw.counts[kept], default_model(), list(v.identified))
    assert again.accepted and tuple(again.rows_used) == tuple(kept.index(r) for r in used)
    for n in v.identified:
        assert abs(again.parameters[n] - v.parameters[n]) <= 1e-6
    # calib show says where they are and that the files are unchanged; an edit shows
    text = daqd.ctl("calib", "show", str(v.version)).stdout
    assert f"session {st['session']}" in text
    assert text.count("unchanged (sha256 checked)") == len(v.data_files)
    assert f"samples used: {len(used)}, rows {used[0]}..{used[-1]}" in text
    with open(v.data_files[0]["file"], "ab") as f:
        f.write(b"\0")
    assert "CHANGED since the fit" in daqd.ctl("calib", "show", str(v.version)).stdout


def test_a_recording_stopped_during_the_job_leaves_no_version_without_its_data(daqd):
    rec = daqd.call("record_start", name="operator's own")
    daqd.call("recalibrate_start", duration_s=60.0)
    deadline = time.monotonic() + 30
    while daqd.call("recalibrate_status")["session"] is None:     # the job took it
        assert time.monotonic() < deadline
        time.sleep(0.05)
    daqd.call("record_stop")          # before the worker started: the poses come after
    st = wait_job(daqd, FINAL, timeout=120)
    assert st["session"] == rec["id"] and st["state"] == "failed", st
    assert f"capture session {rec['id']} holds" in st["message"]
    assert "no version written" in st["message"]
    assert CalibrationStore(daqd.state).versions() == []
    assert daqd.call("status")["calibration"]["version"] is None


def test_a_slow_fit_does_not_stall_acquisition(daqd):
    # offsets and the geometry on every kept pose: a decision of seconds on a slow
    # machine. How long it takes depends on the machine, so the worker is also held
    # still for 2 s (SIGSTOP: a fit that does not answer) while samples flow
    st = daqd.call("recalibrate_start", params="offsets,geometry", duration_s=25.0)
    worker = wait_job(daqd, ("running",))["worker_pid"]
    assert b"spawn_main" in Path(f"/proc/{worker}/cmdline").read_bytes()   # daqd's worker
    held_from = time.time_ns()
    os.kill(worker, signal.SIGSTOP)
    try:
        time.sleep(2.0)
        assert daqd.call("recalibrate_status")["state"] == "running"
    finally:
        os.kill(worker, signal.SIGCONT)
    held_to = time.time_ns()
    st = wait_job(daqd, FINAL, timeout=120)
    assert st["worker_pid"] is None                    # joined before the job ends
    msgs = capture(daqd, st["session"])
    assert_no_sample_missing(daqd, msgs)               # no sample went missing ...
    raw = [lt for lt, _ in msgs["/lvdt/raw"]]
    held = [lt for lt in raw if held_from <= lt <= held_to]
    assert len(held) >= 0.8 * (held_to - held_from) / 5e6   # ... 200 Hz kept up, held
    states = [(lt, m["state"]) for lt, m in msgs["/calibration/progress"]]
    deciding = next(lt for lt, s in states if s == "deciding")
    decided = next(lt for lt, s in states if s in FINAL)
    during = [lt for lt in raw if deciding <= lt <= decided]
    assert len(during) >= 0.8 * (decided - deciding) / 5e6 - 1    # and while it fitted
    # the progress went on while the worker was held: the daemon repeats its last numbers
    times = np.array([lt for lt, _ in states])
    around = np.concatenate(([held_from], times[(times > held_from) & (times < held_to)],
                             [held_to])) / 1e9
    assert np.max(np.diff(around)) <= 1.5, np.diff(around)


def test_ctrl_c_cancels_a_second_job_is_refused_and_nothing_is_written(daqd):
    # daqctl on a terminal (a pty): the progress block redrawn in place
    # (tests/test_live_screen.py looks at it under tmux)
    master, slave = os.openpty()
    proc = subprocess.Popen([sys.executable, "-m", "daq.cli", "--config", str(daqd.config),
                             "recalibrate", "--live", "--duration", "300"],
                            stdin=slave, stdout=slave, stderr=slave, start_new_session=True)
    os.close(slave)
    out = b""
    try:
        st = wait_job(daqd, ("running",))
        r = daqd.ctl("recalibrate", "--live", check=False)
        assert r.returncode == 1
        assert f"calibration job {st['job']} is already running" in r.stderr
        deadline = time.monotonic() + 30
        while out.count(b"\x1b[J") < 3 or b"1-sigma" not in out:
            assert time.monotonic() < deadline, out
            if select.select([master], [], [], 0.5)[0]:
                out += os.read(master, 65536)
        os.killpg(proc.pid, signal.SIGINT)           # Ctrl-C on that terminal
        assert proc.wait(30) == 130
        while select.select([master], [], [], 0.5)[0]:
            try:
                out += os.read(master, 65536)
            except OSError:
                break
    finally:
        proc.kill()
        os.close(master)
    text = out.decode()
    assert "cancelled: nothing written" in text
    first = text.index("\x1b[J")
    progress = text[first:text.index("calibration job", first)]
    # each redraw goes back up over the block it replaces
    blocks = progress.split("\x1b[J")[1:-1]
    assert len(blocks) >= 2
    for block in blocks:
        back = re.search(r"\r(?:\x1b\[(\d+)A)?\Z", block)
        assert back is not None, block
        assert int(back.group(1) or 0) == block[:back.start()].count("\n"), block
    st = daqd.call("recalibrate_status")
    assert st["state"] == "cancelled"
    assert CalibrationStore(daqd.state).versions() == []
    assert daqd.call("status")["calibration"]["version"] is None
    msgs = capture(daqd, st["session"])                # the capture session stays
    assert msgs["/calibration/progress"][-1][1]["state"] == "cancelled"


def test_cancel_command_stops_the_job_and_says_when_none_runs(daqd):
    daqd.call("recalibrate_start", duration_s=300.0)
    wait_job(daqd, ("running",))
    r = daqd.ctl("recalibrate", "--cancel")
    assert "cancelled" in r.stdout and "capture session" in r.stdout
    assert CalibrationStore(daqd.state).versions() == []
    r = daqd.ctl("recalibrate", "--cancel", check=False)
    assert r.returncode == 1 and "no calibration job is running" in r.stderr


def test_a_daemon_stopped_mid_job_writes_nothing_and_finishes_the_capture(daqd):
    st = daqd.call("recalibrate_start", duration_s=300.0)
    wait_job(daqd, ("running",))
    assert daqd.stop(signal.SIGTERM) == 0
    assert CalibrationStore(daqd.state).versions() == []
    session = find_session(daqd.sessions, st["session"] or "latest")
    assert load_info(daqd.sessions / f"{session.id}.json").status == "complete"
    with open(daqd.sessions / session.files[0], "rb") as f:
        last = [json.loads(m.data) for _s, _c, m in make_reader(f).iter_messages(
            topics=["/calibration/progress"])][-1]
    assert last["state"] == "cancelled" and "daemon stopped" in last["message"]


def test_a_refusal_writes_nothing_and_leaves_the_active_version(daqd):
    store = CalibrationStore(daqd.state)
    good = default_model().as_dict()
    v1 = store.write(parameters=good, std={n: 0.03 for n in ("d01", "d02", "d03", "d04")},
                     identified=["d01", "d02", "d03", "d04"])
    daqd.call("reload")
    # one second of motion cannot identify four offsets to 0.25 mm
    r = daqd.ctl("recalibrate", "--live", "--duration", "1", "--json", check=False)
    final = json.loads(r.stdout)
    assert r.returncode == 1 and final["state"] == "refused", final
    assert "no version written" in final["message"]
    assert store.versions() == [v1.version] and store.active_version() == v1.version
    assert daqd.call("status")["calibration"]["version"] == v1.version
    assert find_session(daqd.sessions, final["session"]).status == "complete"


@pytest.mark.parametrize("args, needle", [
    ({"replaced": 5}, "replaced: expected an LVDT number 1..4"),
    ({"gains": {"S9": 3.7}}, "gains: S9"),
    ({"target_sigma_mm": -1}, "target_sigma_mm: expected a positive number"),
    ({"params": "d09"}, "params: "),
    ({"dry_run": "yes"}, "dry_run: expected true or false"),
    ({"target_sigma_mm": 1e-9}, "target_sigma_mm = 1e-09 is outside the sane bounds 0.001..10"),
    ({"duration_s": 1e12}, "duration_s = 1e\\+12 is outside the sane bounds 1..3600"),
])
def test_bad_job_requests_are_refused_naming_the_argument(args, needle):
    with pytest.raises(JobError, match=needle):
        JobRequest.from_args(**args)


def test_a_closed_terminal_does_not_cancel_and_a_dry_run_writes_nothing(daqd):
    master, slave = os.openpty()
    proc = subprocess.Popen([sys.executable, "-m", "daq.cli", "--config", str(daqd.config),
                             "recalibrate", "--live", "--dry-run"],
                            stdin=slave, stdout=slave, stderr=slave, start_new_session=True)
    os.close(slave)
    try:
        wait_job(daqd, ("running",))
        os.close(master)                             # the terminal goes away
        proc.wait(30)                                # daqctl with it (SIGHUP or EIO)
        assert daqd.call("recalibrate_status")["state"] == "running"
        st = wait_job(daqd, FINAL, timeout=120)      # the job goes on to its end
    finally:
        proc.kill()
    assert st["state"] == "accepted" and "nothing written" in st["message"]
    assert st["version"]["version"] == 1                 # what it would have written
    assert CalibrationStore(daqd.state).versions() == []
    assert daqd.call("status")["calibration"]["version"] is None


def _unit_stop_timeout() -> float:
    """``TimeoutStopSec=`` of systemd/daqd.service, in seconds."""
    unit = (Path(__file__).resolve().parents[1] / "systemd" / "daqd.service").read_text()
    value = next(ln.split("=", 1)[1].strip() for ln in unit.splitlines()
                 if ln.startswith("TimeoutStopSec="))
    assert value.endswith("s")
    return float(value[:-1])


def _progress_times(d: Daqd, session: str) -> list[tuple[int, dict]]:
    return capture(d, session)["/calibration/progress"]


def _cont(pid: int) -> None:
    """SIGCONT, if the process is still there (the daemon kills a stalled worker)."""
    try:
        os.kill(pid, signal.SIGCONT)
    except ProcessLookupError:
        pass


def test_a_worker_stopped_for_60_s_is_marked_stalled_cancel_and_sigterm_still_work(daqd):
    # SIGSTOP: the worker reads nothing, its pipe would fill (the job's sends are bounded
    # by acknowledgements instead) and it sends no progress
    daqd.call("recalibrate_start", duration_s=600.0)
    worker = wait_job(daqd, ("running",))["worker_pid"]
    held_from = time.time_ns()
    os.kill(worker, signal.SIGSTOP)
    try:
        seen_stalled = False
        end = time.monotonic() + 60.0
        while time.monotonic() < end:
            st = daqd.call("recalibrate_status")      # the daemon answers throughout
            assert st["state"] == "running", st
            seen_stalled |= st["stalled"]
            time.sleep(1.0)
        assert seen_stalled
        t0 = time.monotonic()
        r = daqd.ctl("recalibrate", "--cancel")
        took = time.monotonic() - t0
    finally:
        _cont(worker)
    assert "cancelled" in r.stdout, r.stdout
    st = daqd.call("recalibrate_status")
    assert st["state"] == "cancelled" and st["worker_pid"] is None
    assert took < 2.0 + 1.0, took          # 2 s for the job, daqctl's own start-up beside it
    assert not Path(f"/proc/{worker}").exists()     # killed and joined, not left stopped
    progress = _progress_times(daqd, st["session"])
    times = np.array([lt for lt, m in progress if lt >= held_from]) / 1e9
    assert len(times) >= 55 and np.max(np.diff(times)) <= 1.5    # at least once a second
    stalled = [m for lt, m in progress if m.get("message", "").startswith("stalled:")]
    assert stalled and all(m["state"] == "running" for m in stalled)
    assert "has not answered for" in stalled[-1]["message"]
    assert CalibrationStore(daqd.state).versions() == []

    # and a daemon stopped while its job's worker is stopped ends within the unit's
    # stop timeout (it used to join the stopped worker for ever)
    daqd.call("recalibrate_start", duration_s=600.0)
    worker = wait_job(daqd, ("running",))["worker_pid"]
    os.kill(worker, signal.SIGSTOP)
    try:
        time.sleep(5.0)
        assert daqd.call("recalibrate_status")["stalled"]
        t0 = time.monotonic()
        assert daqd.stop(signal.SIGTERM, timeout=_unit_stop_timeout()) == 0
        took = time.monotonic() - t0
    finally:
        _cont(worker)
    assert took < 10.0, took
    assert not Path(f"/proc/{worker}").exists()
    assert CalibrationStore(daqd.state).versions() == []


def test_a_worker_silent_past_the_stall_limit_is_killed_and_the_job_fails(tmp_path):
    d = Daqd(tmp_path, driver=SIM, extra="\n[calibration]\nworker_stall_s = 5\n")
    try:
        d.start()
        d.call("recalibrate_start", duration_s=600.0)
        worker = wait_job(d, ("running",))["worker_pid"]
        os.kill(worker, signal.SIGSTOP)
        t0 = time.monotonic()
        try:
            st = wait_job(d, FINAL, timeout=30)
        finally:
            _cont(worker)
        took = time.monotonic() - t0
        assert st["state"] == "failed", st
        assert "the worker process stalled: no word from it for" in st["message"]
        assert "limit 5 s" in st["message"] and "nothing written" in st["message"]
        assert 4.5 <= took < 15.0, took
        assert st["worker_pid"] is None and not Path(f"/proc/{worker}").exists()
        assert d.call("status")["samples"] > 0
        assert CalibrationStore(d.state).versions() == []
    finally:
        d.close()


def test_a_worker_killed_while_no_samples_arrive_is_noticed_within_a_second(tmp_path):
    from drivers.emulator import EmulatorProcess
    link = tmp_path / "ttyBOARD"
    with EmulatorProcess(link, ["--framing", "binary", "--rate", "20", "--seed", "4"]) as emu:
        d = Daqd(tmp_path, driver=f'name = "serial"\nport = "{link}"')
        try:
            d.start()
            d.call("recalibrate_start", duration_s=600.0)
            worker = wait_job(d, ("running",))["worker_pid"]
            assert emu.proc is not None
            os.kill(emu.proc.pid, signal.SIGSTOP)    # the board stops sending
            try:
                time.sleep(1.0)
                before = d.call("status")["samples"]
                os.kill(worker, signal.SIGKILL)
                t0 = time.monotonic()
                st = wait_job(d, FINAL, timeout=30)
                took = time.monotonic() - t0
                assert d.call("status")["samples"] == before       # none arrived meanwhile
            finally:
                os.kill(emu.proc.pid, signal.SIGCONT)
            assert st["state"] == "failed", st
            assert "the worker process died (exit code -9)" in st["message"]
            assert took < 1.5, took
            assert st["worker_pid"] is None
        finally:
            d.close()


def test_the_worker_ends_quietly_when_daqd_dies(daqd):
    daqd.call("recalibrate_start", duration_s=600.0)
    worker = wait_job(daqd, ("running",))["worker_pid"]
    time.sleep(1.0)
    assert daqd.proc is not None
    daqd.proc.send_signal(signal.SIGKILL)
    daqd.proc.wait(10)
    deadline = time.monotonic() + 20
    while Path(f"/proc/{worker}").exists():
        status = Path(f"/proc/{worker}/status")
        try:
            if "\nState:\tZ" in status.read_text():     # ended, not reaped (no init here)
                break
        except OSError:
            break
        assert time.monotonic() < deadline, "the worker outlived daqd by 20 s"
        time.sleep(0.1)
    text = daqd.log.read_text()                 # the worker's stderr is daqd's
    assert "Traceback" not in text and "ConnectionResetError" not in text, text[-3000:]


@pytest.mark.parametrize("gain, needle", [
    ("S3=0.01", "gains: S3 = 0.01 mm/V is not within a factor of 10 of the model's 3.75 mm/V "
                "(expected 0.375..37.5)"),
    ("S3=1e308", "gains: S3 = 1e+308 mm/V is not within a factor of 10"),
    ("S3=4.5", "gain refused: S3 = 4.5 mm/V is 20 % above the model's 3.75 (limit 5 %)"),
])
def test_an_implausible_gain_is_refused_at_the_request_and_no_job_starts(daqd, gain, needle):
    # 0.01 mm/V used to leave the worker drawing poses for ever (none reachable)
    t0 = time.monotonic()
    r = daqd.ctl("recalibrate", "--live", "--gains", gain, check=False)
    assert r.returncode == 1 and needle in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert time.monotonic() - t0 < 30
    assert daqd.call("recalibrate_status") is None        # no job was started
