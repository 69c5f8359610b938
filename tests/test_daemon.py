"""daqd end to end on the sim driver: a real daemon process, daqctl, the control socket,
MCAP read back by the mcap library and by @mcap/core under node."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import socket
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader

from calib.model import default_model
from calib.store import CalibrationStore
from daq.control import request
from daq.daemon.daqd import EXIT_CONFIG, EXIT_DRIVER
from daq.harness import Daqd
from daq.rawfile import read_csv, read_mcap
from daq.session import is_complete, load_info
from support import messages, node_summary

ROOT = Path(__file__).resolve().parents[1]
PERIOD_NS = 50_000_000


def test_ten_second_session_is_complete_valid_and_readable_by_foxglove_reader(daqd, tmp_path):
    daqd.start()
    out = daqd.ctl("record", "start", "--name", "ten seconds", "--duration", "10", "--json")
    started = json.loads(out.stdout)
    assert started["name"] == "ten seconds" and started["status"] == "recording"
    # record start returns once recording has begun: the file exists already
    assert Path(started["path"]).is_file()
    tail = [json.loads(line) for line in
            daqd.ctl("tail", "--count", "3", "--interval", "0.1", "--json").stdout.splitlines()]
    assert len(tail) == 3 and tail[0]["seq"] < tail[1]["seq"] < tail[2]["seq"]
    assert {"counts", "lengths_mm", "zyz_deg", "consistency_mm"} <= set(tail[0])
    st = json.loads(daqd.ctl("status", "--json").stdout)
    assert st["driver"].startswith("sim") and st["recording"]["recording"]
    assert st["calibration"]["version"] is None and st["disk"]["free_bytes"] > 0
    assert abs(st["rate_hz"] - 20) < 2 and st["crc_errors"] == 0
    text = daqd.ctl("status").stdout
    assert "blueprint" in text and "recording    " + started["id"] in text
    daqd.wait_idle(timeout=30)

    listing = json.loads(daqd.ctl("sessions", "list", "--json").stdout)
    assert len(listing) == 1
    s = listing[0]
    for key in ("id", "name", "path", "files", "start_time", "duration_s", "samples"):
        assert key in s
    path = Path(s["path"])
    assert path.parent == daqd.sessions and s["status"] == "complete"

    msgs = messages(path)
    raw = msgs["/lvdt/raw"]
    assert abs(len(raw) - 200) <= 1
    assert s["samples"] == len(raw)
    seq = np.array([m["seq"] for _, m in raw])
    assert np.all(np.diff(seq) % 65536 == 1), "seq must be contiguous"
    t = np.array([lt for lt, _ in raw], dtype=np.int64)
    assert np.all(t > 0)
    dt = np.diff(t)
    # log times are the acquisition times of a 20 Hz board: 50 ms apart. (A busy
    # machine may stall the loop once, the sim board then delivers the samples it owes
    # at once: a long interval followed by short ones, never out of order.)
    assert abs(np.median(dt) - PERIOD_NS) < 2_000_000
    assert np.all((dt > 0) & (dt < 10 * PERIOD_NS))
    assert abs((t[-1] - t[0]) / (len(t) - 1) - PERIOD_NS) < 2_000_000

    # one derived message per raw sample, on every derived channel, at the same log time
    for topic in ("/lvdt/length", "/shoulder/tf", "/shoulder/orientation",
                  "/shoulder/consistency"):
        assert [lt for lt, _ in msgs[topic]] == list(t), topic
    tf = msgs["/shoulder/tf"][0][1]
    assert tf["parent_frame_id"] == "base" and tf["child_frame_id"] == "end_plate"
    q = np.array([tf["rotation"][k] for k in "xyzw"])
    assert abs(np.linalg.norm(q) - 1) < 1e-9
    # the sim shoulder is the blueprint: the redundant sensor agrees to noise level
    cons = np.array([m["consistency_mm"] for _, m in msgs["/shoulder/consistency"]])
    assert np.median(cons) < 0.5
    logs = [m["message"] for _, m in msgs["/daq/log"]]
    assert any("started" in m for m in logs)

    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        schemas = {summary.channels[c].topic: summary.schemas[summary.channels[c].schema_id]
                   for c in summary.channels}
        assert {c.compression for c in summary.chunk_indexes} == {"zstd"}
        meta = {m.name: m.metadata for m in reader.iter_metadata()}["session"]
        attachments = {a.name: a for a in reader.iter_attachments()}
    for key in ("robot_id", "operator", "host", "software_version", "config", "driver"):
        assert meta[key], key
    assert meta["robot_id"] == "rig-7" and "[driver]" in meta["config"]
    assert json.loads(attachments["calibration-blueprint.json"].data)["parameters"]["d01"] == 97.0
    assert schemas["/shoulder/tf"].name == "foxglove.FrameTransform"
    assert schemas["/daq/log"].name == "foxglove.Log"

    # every message validates against its channel's inline JSON schema
    for topic, items in msgs.items():
        sch = schemas[topic]
        assert sch.encoding == "jsonschema" and b"$ref" not in sch.data
        validator = jsonschema.Draft202012Validator(json.loads(sch.data))
        for _, m in items:
            validator.validate(m)

    # the independent reader Foxglove uses agrees
    js = node_summary(path)
    assert js["compression"] == ["zstd"] and js["zeroLogTimes"] == 0
    assert js["channels"]["/shoulder/tf"]["schemaName"] == "foxglove.FrameTransform"
    assert all(c["messageEncoding"] == "json" and c["schemaEncoding"] == "jsonschema"
               for c in js["channels"].values())
    assert js["counts"] == {k: len(v) for k, v in msgs.items()}
    assert [[int(r[0]), r[1], *r[2:]] for r in js["raw"]] == \
        [[lt, m["seq"], *m["counts"]] for lt, m in raw]
    assert set(js["metadata"]) == {"session", "foxglove"}
    assert js["attachments"] == ["calibration-blueprint.json"]
    # Foxglove's data platform files it by device: the host (no [robot] name), the id
    assert js["metadata"]["foxglove"] == {"deviceName": socket.gethostname(),
                                          "deviceId": "rig-7"}
    assert js["channels"]["/shoulder/scene"]["schemaName"] == "foxglove.SceneUpdate"

    info_text = daqd.ctl("sessions", "info", "latest").stdout
    assert re.search(rf"^  /lvdt/raw +{len(raw)} msgs +(19\.9|20\.0)\d Hz  daq\.LvdtRaw$", info_text, re.M)
    assert "calibration-blueprint.json" in info_text

    # the CSV export reads back to the same samples as the MCAP session
    csv = tmp_path / "out.csv"
    daqd.ctl("sessions", "export", s["id"], "--csv", "--out", str(csv))
    a, b = read_csv(csv), read_mcap(path)
    assert np.array_equal(a.counts, b.counts)
    assert np.allclose(a.t_s, b.t_s, atol=1e-6)
    assert daqd.stop() == 0


def test_kill9_loses_at_most_a_second_and_start_recovers(daqd, tmp_path):
    daqd.start()
    info = daqd.call("record_start", name="crash")
    time.sleep(5.8)
    rec = daqd.call("status")["recording"]
    assert rec["recording"]
    progress = json.loads(daqd.ctl("sessions", "list", "--json").stdout)[0]
    assert progress["status"] == "recording" and progress["samples"] >= 80   # index kept fresh
    daqd.proc.send_signal(signal.SIGKILL)
    t_kill = time.time_ns()
    daqd.proc.wait(10)
    path = Path(info["path"])
    assert not is_complete(path)
    copy = tmp_path / "copy.mcap"
    shutil.copy(path, copy)

    # daqctl sessions recover --out leaves the damaged file alone
    out = tmp_path / "fixed.mcap"
    r = daqd.ctl("sessions", "recover", str(copy), "--out", str(out), "--json", check=False)
    # 3 when the kill cut a record short (data lost in the file), 0 when it did not
    assert r.returncode == (3 if json.loads(r.stdout)["data_lost"] else 0), r.stderr
    assert is_complete(out) and not is_complete(copy)
    raw = messages(out)["/lvdt/raw"]
    t_first = raw[0][0]
    acquired = (t_kill - t_first) / PERIOD_NS          # samples made before the kill
    assert acquired - len(raw) <= 20, f"lost {acquired - len(raw):.1f} samples (> 1 s)"
    seq = np.array([m["seq"] for _, m in raw])
    assert np.all(np.diff(seq) == 1)
    js = node_summary(out)                           # Foxglove's reader opens it too
    assert js["counts"]["/lvdt/raw"] == len(raw) and js["compression"] == ["zstd"]

    # a new daemon recovers the leftover at start, in place, keeping the original
    daqd.start()
    s = load_info(daqd.sessions / f"{info['id']}.json")
    assert s.status == "recovered" and s.samples == len(raw)
    [said] = [ln for ln in daqd.log.read_text().splitlines() if "recovered session" in ln]
    assert ("data lost: " in said) == json.loads(r.stdout)["data_lost"], said   # the journal
    assert is_complete(path)
    assert path.with_name(path.name + ".damaged").is_file()
    assert [m["seq"] for _, m in messages(path)["/lvdt/raw"]] == list(seq)
    assert daqd.stop() == 0


def test_sigterm_finalises_reload_swaps_calibration_and_socket_survives_abuse(daqd):
    daqd.start()
    mode = stat.S_IMODE(os.stat(daqd.socket).st_mode)
    assert mode & 0o007 == 0, f"socket mode {mode:o} gives others access"
    info = daqd.call("record_start", name="reload")
    time.sleep(1.0)

    # hostile and malformed requests get errors, and never stop the daemon
    def raw_exchange(payload: bytes) -> bytes:
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as c:
            c.settimeout(10)
            c.connect(str(daqd.socket))
            c.sendall(payload)
            c.shutdown(socket.SHUT_WR)
            data = b""
            while chunk := c.recv(65536):
                data += chunk
            return data

    for payload in (b"\x00\xff garbage\n", b"[1,2,3]\n", b'{"cmd": 5}\n', b'{"cmd":"nope"}\n',
                    b'{"cmd":"record_start","duration_s":"abc"}\n',
                    b'{"cmd":"record_start","name":"../../etc/x"}\n',
                    b'{"cmd":"status","evil":1}\n', b"{" * 100000 + b"\n"):
        reply = json.loads(raw_exchange(payload).splitlines()[0])
        assert reply["ok"] is False and reply["error"], payload[:40]

    results, errors = [], []

    def client():
        for _ in range(5):           # each request counted, a refused one too
            try:
                results.append(request(daqd.socket, "live")["samples"])
            except Exception as exc:  # noqa: BLE001
                errors.append(exc)

    threads = [threading.Thread(target=client) for _ in range(6)]
    for th in threads:
        th.start()
    for th in threads:
        th.join(30)
    assert len(results) + len(errors) == 30 and len(results) >= 25
    assert all("too many clients" in str(e) for e in errors)

    # a new calibration version, then 'reload': swapped between two samples, logged
    store = CalibrationStore(daqd.state)
    params = default_model().as_dict()
    params["d03"] = 100.7
    store.write(parameters=params, std={"d03": 0.05}, identified=("d03",))
    r = daqd.ctl("reload")
    assert r.stdout.strip() == "calibration v1 in force"
    status = daqd.call("status")                   # at once: the answer waited for the loop
    assert status["calibration"]["version"] == 1
    deadline = time.monotonic() + 10
    while daqd.call("status")["samples"] < status["samples"] + 2:   # some recorded under v1
        assert time.monotonic() < deadline, "no samples after the reload"
        time.sleep(0.05)
    assert daqd.proc.poll() is None

    assert daqd.stop(signal.SIGTERM) == 0
    path = Path(info["path"])
    assert is_complete(path)
    s = load_info(daqd.sessions / f"{info['id']}.json")
    assert s.status == "complete"
    msgs = messages(path)
    versions = [m["calibration_version"] for _, m in msgs["/shoulder/consistency"]]
    k = versions.index(1)
    assert set(versions[:k]) == {None} and set(versions[k:]) == {1}
    assert len(msgs["/lvdt/raw"]) == len(versions)
    assert sum("calibration v1" in m["message"] for _, m in msgs["/daq/log"]) == 1
    with open(path, "rb") as f:
        names = [a.name for a in make_reader(f).iter_attachments()]
    assert names == ["calibration-blueprint.json", "calibration-v0001.json"]
    assert not daqd.socket.exists()


@pytest.mark.parametrize("extra, driver, needle", [
    ("[session]\nchunk_seconds = -1\n", 'name = "sim"', "session.chunk_seconds"),
    ("[sesion]\n", 'name = "sim"', "sesion"),
    ("", 'name = "sim"\nbaud = 9600', "driver.baud"),
    ("[control]\nsocket_mode = \"0666\"\n", 'name = "sim"', "control.socket_mode"),
])
def test_daqd_refuses_bad_configuration_naming_the_key(tmp_path, extra, driver, needle):
    d = Daqd(tmp_path, driver=driver, extra=extra)
    r = subprocess.run([sys.executable, "-m", "daq.daemon", "--config", str(d.config)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == EXIT_CONFIG == 78, r.stderr        # RestartPreventExitStatus=78
    assert needle in r.stderr and str(d.config) in r.stderr
    assert len([ln for ln in r.stderr.splitlines() if " ERROR " in ln]) == 1, r.stderr
    assert "Traceback" not in r.stderr
    assert not d.socket.exists()


@pytest.mark.parametrize("driver, needle", [
    ('name = "no-such-driver"', "no-such-driver"),
    ('name = "sim"\n[driver.faults]\ndead_channel = 9', "driver.faults.dead_channel"),
])
def test_daqd_exits_78_for_a_driver_configuration_error(tmp_path, driver, needle):
    d = Daqd(tmp_path, driver=driver)
    r = subprocess.run([sys.executable, "-m", "daq.daemon", "--config", str(d.config)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == EXIT_CONFIG, r.stderr
    assert str(d.config) in r.stderr and needle in r.stderr


def test_daqd_exits_78_for_an_unreadable_configuration(tmp_path):
    cfg = tmp_path / "daqd.toml"
    cfg.mkdir()                                       # unreadable as a file, even for root
    r = subprocess.run([sys.executable, "-m", "daq.daemon", "--config", str(cfg)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == EXIT_CONFIG, r.stderr
    assert str(cfg) in r.stderr and "cannot read configuration" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_daqd_exits_69_when_the_driver_cannot_open_its_device(tmp_path):
    port = tmp_path / "ttyUSB-not-plugged-in"
    d = Daqd(tmp_path, driver=f'name = "serial"\nport = "{port}"')
    r = subprocess.run([sys.executable, "-m", "daq.daemon", "--config", str(d.config)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == EXIT_DRIVER == 69, r.stderr        # not 78: systemd retries it
    assert str(port) in r.stderr
    assert not d.socket.exists()


def test_a_second_daemon_on_the_same_state_refuses_and_leaves_the_recording_alone(daqd, tmp_path):
    daqd.start()
    info = daqd.call("record_start", name="live")
    other = tmp_path / "other.toml"
    other.write_text(daqd.config.read_text().replace('runtime_dir = "run"', 'runtime_dir = "run2"'))
    r = subprocess.run([sys.executable, "-m", "daq.daemon", "--config", str(other)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "another daqd is using" in r.stderr
    r = daqd.ctl("sessions", "recover", info["path"], check=False)
    assert r.returncode == 1 and "daqd is recording" in r.stderr
    assert not Path(info["path"] + ".damaged").exists()
    assert daqd.call("status")["recording"]["recording"]
    assert daqd.stop() == 0 and is_complete(Path(info["path"]))


def test_sighup_reloads_configuration_and_calibration_without_dropping_the_recording(daqd):
    daqd.start()
    info = daqd.call("record_start", name="hup")
    time.sleep(1.0)
    daqd.config.write_text(daqd.config.read_text().replace('id = "rig-7"', 'id = "rig-8"'))
    params = default_model().as_dict()
    params["d01"] = 96.5
    CalibrationStore(daqd.state).write(parameters=params, std={"d01": 0.05}, identified=("d01",))
    daqd.proc.send_signal(signal.SIGHUP)
    deadline = time.monotonic() + 10
    while daqd.call("status")["calibration"]["version"] != 1:
        assert time.monotonic() < deadline, daqd.log.read_text()
        time.sleep(0.1)
    time.sleep(0.6)
    first = daqd.call("record_stop")
    assert first["id"] == info["id"] and first["status"] == "complete"
    raw = messages(Path(first["path"]))["/lvdt/raw"]
    seq = [m["seq"] for _, m in raw]
    assert seq == list(range(seq[0], seq[0] + len(seq)))     # nothing dropped across SIGHUP
    second = daqd.call("record_start", name="after")
    time.sleep(0.6)
    daqd.call("record_stop")
    with open(second["path"], "rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}["session"]
    assert meta["robot_id"] == "rig-8" and meta["calibration_version"] == "1"
    assert daqd.stop() == 0


def test_daqctl_without_a_daemon_says_so_in_one_line(tmp_path):
    d = Daqd(tmp_path)
    for args in (("status",), ("record", "stop"), ("tail", "--count", "1"), ("reload",)):
        r = d.ctl(*args, check=False)
        assert r.returncode == 1, args
        assert r.stderr.strip() == (
            f"daqctl: daqd is not running: its runtime directory {d.socket.parent} does not "
            f"exist (paths from {d.config}; if daqd runs with another configuration, pass "
            "--config FILE or set $DAQD_CONFIG)")
    r = d.ctl("sessions", "list", check=False)        # never started: no state directory
    assert r.returncode == 1 and r.stderr.strip().startswith(
        f"daqctl: state directory {d.state} does not exist (paths from {d.config};")
    d.sessions.mkdir(parents=True)
    r = d.ctl("sessions", "list")                     # these work without the daemon
    assert r.returncode == 0 and "no sessions" in r.stdout
