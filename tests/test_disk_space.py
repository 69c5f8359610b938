"""A full disk: the recording pauses cleanly, goes on by itself when space returns, and a
file system that is full at start stops neither acquisition nor the control socket.

The disk is a real, small tmpfs (``mount -t tmpfs -o size=4m``); only where mounting
is refused (not root, no CAP_SYS_ADMIN) are those tests skipped, saying so. The ENOSPC
path is also tested by injecting the error, which runs everywhere.
"""

from __future__ import annotations

import errno
import json
import os
import subprocess
import time
from pathlib import Path

import pytest

from daq.config import ConfigError, load_config
from daq.listeners import TaggedSample
from daq.rawfile import read_raw
from daq.recorder import RecordError, Recorder, RecordRequest
from daq.session import SessionWriter, SplitPolicy, is_complete, load_info
from daq.session.retention import apply_retention
from test_daemon_recorder import BLUEPRINT, read, recorder
from test_session import CTX, DERIVED, samples

MB = 1_000_000


def mount_tmpfs(mnt: Path) -> Path:
    """A 4 MB tmpfs made at ``mnt`` (the caller unmounts it), or the test skipped saying why."""
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=4m", "tmpfs", str(mnt)],
                       capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({r.stderr.strip() or r.returncode}); "
                    "the injected-ENOSPC test covers the writer's side")
    return mnt


@pytest.fixture
def tmpfs(tmp_path):
    """A 4 MB tmpfs at tmp_path/disk, unmounted afterwards."""
    mnt = mount_tmpfs(tmp_path / "disk")
    yield mnt
    subprocess.run(["umount", "-l", str(mnt)], check=False)


def fill(disk: Path, leave_bytes: int) -> Path:
    """A file that leaves about ``leave_bytes`` free on ``disk``."""
    filler = disk / "filler"
    free = os.statvfs(disk).f_bavail * os.statvfs(disk).f_frsize
    with open(filler, "ab") as f:
        try:
            f.write(b"\0" * max(0, free - leave_bytes))
            f.flush()
        except OSError as exc:
            assert exc.errno == errno.ENOSPC
    return filler


def wait_for(cond, timeout=10.0):
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.02)


def feed(r: Recorder, batch) -> None:
    for s in batch:
        r.on_sample(TaggedSample(s, BLUEPRINT))


def logs(path: Path) -> list[str]:
    return [m["message"] for m in read(path).get("/daq/log", [])]


def test_min_free_pauses_cleanly_and_the_recording_goes_on_in_a_new_part(tmpfs, caplog):
    caplog.set_level("WARNING", logger="daq.recorder")
    sessions = tmpfs / "sessions"
    r = recorder(sessions, min_free_mb=1.5)
    info = r.start(RecordRequest(name="filling"))
    batch = samples(80)
    feed(r, batch[:20])
    wait_for(lambda: r.status()["samples"] == 20)
    filler = fill(tmpfs, leave_bytes=MB)                 # 1 MB free < 1.5 MB
    feed(r, batch[20:30])
    wait_for(lambda: r.status().get("paused") is not None)
    st = r.status()
    assert st["state"].startswith(f"paused {info.id}: only ") and "min_free_mb 1.5" in st["state"]
    assert "recording paused" in st["last_error"]
    part1 = sessions / info.files[0]
    assert load_info(sessions / f"{info.id}.json").status == "paused"
    assert is_complete(part1)                             # finished cleanly, summary and all
    assert any(m.startswith("recording paused: only ") for m in logs(part1))
    feed(r, batch[30:50])                                 # no disk: counted, not recorded
    time.sleep(0.3)
    filler.unlink()
    wait_for(lambda: r.status().get("paused") is None)
    feed(r, batch[50:80])
    done = r.stop()
    r.shutdown()
    assert done.status == "complete" and len(done.files) == 2
    part2 = sessions / done.files[1]
    assert is_complete(part1) and is_complete(part2)
    resumed = [m for m in logs(part2) if m.startswith("recording resumed in part 2")]
    assert resumed and "sample(s) not recorded" in resumed[0]
    journal = caplog.text                                  # the journal has both lines
    assert f"session {info.id} paused: only " in journal and resumed[0] in journal
    seqs = [int(s) for f in done.files for s in read_raw(sessions / f).seq]
    fed = [s.seq for s in batch]
    assert seqs == [q for q in fed if q in set(seqs)]     # in order, nothing altered
    assert set(fed[:20]) <= set(seqs) and set(fed[50:]) <= set(seqs)


def test_enospc_mid_write_leaves_a_readable_file_and_an_index_not_recording(tmpfs):
    sessions = tmpfs / "sessions"
    r = recorder(sessions, min_free_mb=0)
    info = r.start(RecordRequest(name="enospc"))
    batch = samples(3000)
    feed(r, batch[:20])
    wait_for(lambda: r.status()["samples"] == 20)
    filler = fill(tmpfs, leave_bytes=0)
    i = 20
    while r.status().get("paused") is None:             # the next chunk finds no space
        assert i < len(batch), "the full disk was never noticed"
        feed(r, batch[i:i + 20])
        i += 20
        time.sleep(0.12)
    assert "disk is full" in r.status()["paused"]
    part1 = sessions / info.files[0]
    assert load_info(sessions / f"{info.id}.json").status == "paused"
    raw = read_raw(part1)                                 # cut back to its last chunk
    assert len(raw) >= 20 and raw.seq.tolist() == [s.seq for s in batch[:len(raw)]]
    filler.unlink()
    wait_for(lambda: r.status().get("paused") is None)
    assert is_complete(part1)                            # completed once space returned
    feed(r, batch[i:i + 20])
    done = r.stop()
    r.shutdown()
    assert done.status == "complete" and len(done.files) == 2
    assert all(is_complete(sessions / f) for f in done.files)


def test_an_injected_enospc_pauses_and_resumes(tmp_path, monkeypatch):
    calls = {"n": 0}
    real = SessionWriter.flush

    def flaky(self):
        calls["n"] += 1
        if calls["n"] == 3:
            self._file.write(b"half a chunk")               # what a failed write leaves
            raise OSError(errno.ENOSPC, "No space left on device")
        real(self)

    monkeypatch.setattr(SessionWriter, "flush", flaky)
    r = recorder(tmp_path, min_free_mb=0)
    info = r.start(RecordRequest(name="injected"))
    batch = samples(60)
    for k in range(0, 60, 10):
        feed(r, batch[k:k + 10])
        time.sleep(0.15)
    done = r.stop()
    r.shutdown()
    assert calls["n"] >= 3 and done.status == "complete" and len(done.files) == 2
    assert all(is_complete(tmp_path / f) for f in done.files)
    assert any("recording resumed in part 2" in m for m in logs(tmp_path / done.files[1]))
    assert info.id == done.id


def test_a_full_disk_at_start_stops_neither_acquisition_nor_the_socket(tmp_path):
    from test_daemon import Daqd
    mnt = mount_tmpfs(tmp_path / "state")             # where Daqd(tmp_path) keeps its state
    try:
        # a session left 'recording' by a crash, which start-up would recover (a write)
        w = SessionWriter(mnt / "sessions", "left", CTX, fsync="close")
        w.open()
        for s in samples(200):
            w.write_sample(s, DERIVED)
        w.flush()
        w._file.close()
        fill(mnt, leave_bytes=0)
        d = Daqd(tmp_path)
        try:
            d.start()
            st = d.call("status")
            n0 = st["samples"]
            with pytest.raises(Exception) as exc:
                d.call("record_start", name="no room")
            assert "MB free" in str(exc.value)
            time.sleep(0.5)
            assert d.call("status")["samples"] > n0           # acquisition goes on
            assert d.stop() == 0
        finally:
            d.close()
        assert "recover" in d.log.read_text()                  # the failed recovery is said
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


def test_split_limits_have_a_sane_lower_bound(tmp_path):
    r = recorder(tmp_path)
    with pytest.raises(RecordError, match="split size 1e-06 MB: expected 0 \\(off\\) or at least"):
        r.start(RecordRequest(split=SplitPolicy(size_mb=0.000001)))
    with pytest.raises(RecordError,
                       match="split duration 0.01 s: expected 0 \\(off\\) or at least 0.5 s"):
        r.start(RecordRequest(split=SplitPolicy(duration_s=0.01)))
    assert not list(tmp_path.iterdir())                  # a refusal leaves nothing behind
    r.shutdown()
    cfg = tmp_path / "daqd.toml"
    cfg.write_text('[driver]\nname = "sim"\n[session]\nsplit_size_mb = 0.000001\n')
    with pytest.raises(ConfigError, match="split_size_mb: expected 0 \\(off\\) or a number"):
        load_config(cfg)


def _session(d: Path, sid: str, created_ns: int, status="complete", size=1000):
    (d / f"{sid}.mcap").write_bytes(b"\0" * size)
    (d / f"{sid}.json").write_text(json.dumps({
        "id": sid, "name": sid, "files": [f"{sid}.mcap"], "status": status,
        "created_ns": created_ns}))


def test_retention_oldest_first_never_a_session_a_calibration_came_from(tmp_path):
    d, cal = tmp_path / "sessions", tmp_path / "calibrations"
    d.mkdir()
    cal.mkdir()
    day = 86400 * 10**9
    now = 100 * day
    for k in range(1, 6):                                  # 1 is the oldest
        _session(d, f"20260101T00000{k}Z", now - (10 - k) * day)
    _session(d, "20260101T000009Z", now - 30 * day, status="recording")
    (cal / "v0001.json").write_text(json.dumps(
        {"version": 1, "session_id": "20260101T000002Z"}))
    (cal / "v0002.json").write_text(json.dumps(
        {"version": 2, "data_files": [{"path": str(d / "20260101T000003Z.mcap")}]}))
    assert apply_retention(d, cal, keep_days=0, max_total_gb=0, now_ns=now) == []
    gone = apply_retention(d, cal, keep_days=6.5, max_total_gb=0, now_ns=now)
    # ages 9, 8, 7, 6, 5 days: 1..3 are older than 6.5 days; 2 and 3 are protected
    assert [g.id for g in gone] == ["20260101T000001Z"]
    assert not (d / "20260101T000001Z.mcap").exists()
    assert not (d / "20260101T000001Z.json").exists()
    gone = apply_retention(d, cal, keep_days=0, max_total_gb=4.5e-6, now_ns=now)
    assert [g.id for g in gone] == ["20260101T000004Z"]    # oldest unprotected first
    left = sorted(p.stem for p in d.glob("*.json"))
    assert left == ["20260101T000002Z", "20260101T000003Z", "20260101T000005Z",
                    "20260101T000009Z"]
