"""A full disk: the recording pauses cleanly, goes on by itself when space returns, and a
file system that is full at start stops neither acquisition nor the control socket.

The disk is a real, small tmpfs (``mount -t tmpfs -o size=4m``); only where mounting
is refused (not root, no CAP_SYS_ADMIN) are those tests skipped, saying so. The ENOSPC
path is also tested by injecting the error, which runs everywhere.
"""

from __future__ import annotations

import errno
import io
import json
import os
import re
import subprocess
import threading
import time
from pathlib import Path

import pytest

from daq.config import ConfigError, load_config
from daq.daemon.listeners import TaggedSample
from daq.rawfile import read_raw
from daq.daemon.recorder import RecordError, Recorder, RecordRequest
from daq.session import SessionWriter, SplitPolicy, is_complete, load_info
from daq.session.retention import apply_retention
from support import BLUEPRINT, read, recorder
from support import CTX, DERIVED, samples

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
    wait_for(lambda: is_complete(part1))                 # completed once space returned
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
    from daq.harness import Daqd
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


# -- a 0-byte disk at five moments of a part's life ---------------------------------------

class Disk:
    """A real tmpfs filled to 0 bytes, and no slack either: tmpfs gives a file whole
    pages, so the part being written could still take up to 4 kB after the file system
    is full; :meth:`full` takes that slack away too (the session's MCAP files write
    through :class:`_Budget`), leaving exactly ``leave`` bytes for them."""

    def __init__(self, mnt: Path) -> None:
        self.mnt = mnt
        self.budget: int | None = None          # bytes the MCAP parts may still take
        self.filler: Path | None = None
        self.fills = 0

    def full(self, leave: int = 0) -> None:
        self.filler = fill(self.mnt, leave_bytes=0)
        self.budget = leave
        self.fills += 1

    def free(self) -> None:
        if self.filler is not None:
            self.filler.unlink()
            self.filler = None
        self.budget = None

    def open(self, path, mode="r", *args, **kwargs):
        if mode != "xb":
            return open(path, mode, *args, **kwargs)
        return io.BufferedWriter(_Budget(path, "x", disk=self))


class _Budget(io.FileIO):
    """A file whose writes stop where the disk's budget does, as the kernel's: a short
    write, then ENOSPC."""

    def __init__(self, path, mode, disk: Disk) -> None:
        super().__init__(path, mode)
        self.disk = disk

    def write(self, b) -> int:
        d = self.disk
        if d.budget is None:
            return super().write(b)
        if d.budget <= 0:
            raise OSError(errno.ENOSPC, "No space left on device")
        n = super().write(memoryview(b)[:d.budget])
        d.budget -= n
        return n


def plain_mcap_seqs(path: Path) -> list[int]:
    """The raw samples' seqs of ``path`` read by the plain mcap library, every CRC
    checked: the seeking reader (summary, chunk indexes) and the stream reader (every
    record in file order) must agree."""
    from mcap.reader import make_reader
    from mcap.records import Message
    from mcap.stream_reader import StreamReader
    with open(path, "rb") as f:
        r = make_reader(f, validate_crcs=True)
        assert r.get_summary() is not None, f"{path}: no summary"
        seqs = [json.loads(m.data)["seq"] for _s, _c, m in r.iter_messages(topics=["/lvdt/raw"])]
    with open(path, "rb") as f:
        streamed = sum(isinstance(rec, Message)
                       for rec in StreamReader(f, validate_crcs=True).records)
    with open(path, "rb") as f:
        assert streamed == sum(1 for _ in make_reader(f, validate_crcs=True).iter_messages())
    return seqs


MOMENTS = {
    # where the hook fills the disk, and how many bytes the part may still take
    "before the first chunk": ("flush", 1, 0),
    "mid-chunk": ("flush", 6, 700),
    "during the summary": ("finish", 1, 300),
    "opening a part": ("open", 2, 0),
    "at close": ("close", 1, 0),
}


RESUMED = re.compile(r"recording resumed in part (\d+) after .* \((\d+) sample\(s\) not recorded")


def _hook(monkeypatch, disk: Disk, where: str, nth: int, leave: int) -> None:
    """Fill the disk at the ``nth`` call of the writer's ``where`` step."""
    calls = {"n": 0}

    def due() -> bool:
        calls["n"] += 1
        return calls["n"] == nth

    if where == "flush":
        real_flush = SessionWriter.flush

        def flush(self):
            if self.part_open and due():
                disk.full(leave)
            real_flush(self)
        monkeypatch.setattr(SessionWriter, "flush", flush)
    elif where == "finish":                   # a split's summary: its chunk written first
        real_finish = SessionWriter._finish_part

        def finish(self):
            if self._writer is not None and not self.closed and due():
                self._writer.flush()
                self._file.flush()
                disk.full(leave)
            real_finish(self)
        monkeypatch.setattr(SessionWriter, "_finish_part", finish)
    elif where == "open":
        real_open = SessionWriter._open_part

        def open_part(self, t_ns):
            if due():
                disk.full(leave)
            real_open(self, t_ns)
        monkeypatch.setattr(SessionWriter, "_open_part", open_part)
    else:
        real_close = SessionWriter.close

        def close(self, status="complete"):
            if due():
                disk.full(leave)
            return real_close(self, status)
        monkeypatch.setattr(SessionWriter, "close", close)


@pytest.mark.parametrize("moment", list(MOMENTS))
def test_a_zero_byte_disk_at_any_moment_of_a_part(moment, tmpfs, monkeypatch):
    """The disk goes to 0 bytes at one moment of a part's life and comes back: the
    recording goes on by itself, 'record stop' answers within 5 s, every part reads
    with the plain mcap library (CRCs checked), the index says complete only once
    every part is, its sample count is what the files hold, and the samples said to
    be 'not recorded' are the seq gap."""
    import daq.session.writer as writer_module
    where, nth, leave = MOMENTS[moment]
    disk = Disk(tmpfs)
    monkeypatch.setattr(writer_module, "open", disk.open, raising=False)
    _hook(monkeypatch, disk, where, nth, leave)
    sessions = tmpfs / "sessions"
    r = recorder(sessions, min_free_mb=0)
    split = SplitPolicy(duration_s=5.0) if where in ("finish", "open") else None
    info = r.start(RecordRequest(name=moment.replace(" ", "-"), split=split))
    batch = samples(6000, seq0=0)
    fed = {"n": 0}
    stop_feeding = threading.Event()

    def feeder():
        for k in range(0, len(batch), 5):
            if stop_feeding.is_set():
                return
            feed(r, batch[k:k + 5])
            fed["n"] = k + 5
            time.sleep(0.025)
    t = threading.Thread(target=feeder)
    t.start()
    try:
        if where != "close":
            wait_for(lambda: r.status().get("paused") is not None, 20)
            assert disk.fills == 1 and "disk is full" in r.status()["paused"]
            time.sleep(0.5)
            disk.free()
            wait_for(lambda: r.status().get("paused") is None, 10)
        time.sleep(0.6)
    finally:
        stop_feeding.set()
        t.join()
    t0 = time.monotonic()
    done = r.stop(timeout=5.0)
    assert time.monotonic() - t0 < 5.0
    index = sessions / f"{info.id}.json"
    if where == "close":
        assert disk.fills == 1
        assert done.status == "incomplete" and load_info(index).status == "incomplete"
        disk.free()                         # the writer completes the part by itself
        wait_for(lambda: load_info(index).status == "complete", 10)
    r.shutdown()
    final = load_info(index)
    assert final.status == "complete"
    parts = [sessions / f for f in final.files]
    assert all(p.is_file() for p in parts)
    assert len(list(sessions.glob("*.mcap"))) == len(parts)   # no part left unindexed
    per_part = [plain_mcap_seqs(p) for p in parts]
    assert per_part[-1]                     # the recording went on
    seqs = [q for part in per_part for q in part]
    assert seqs == sorted(set(seqs)) and final.samples == len(seqs)
    not_recorded = 0
    for k, p in enumerate(parts[1:], 2):
        for m in logs(p):
            hit = RESUMED.match(m)
            if hit and int(hit.group(1)) == k:
                before = [q for part in per_part[:k - 1] for q in part]
                gap = per_part[k - 1][0] - (before[-1] if before else -1) - 1
                assert int(hit.group(2)) == gap, (m, gap)
                not_recorded += gap
    if where != "close":
        assert not_recorded > 0 and len(seqs) + not_recorded == fed["n"]
        assert r.overflows == 0


def test_a_writer_thread_that_dies_anyway_is_noticed_restarted_and_stop_answers(
        tmp_path, monkeypatch, caplog):
    """Should a cycle's failure handling itself fail, the thread ends saying why;
    ``status`` (and the daemon's status tick) restart it, and ``record stop`` answers
    at once instead of waiting 30 s on a dead thread."""
    caplog.set_level("ERROR", logger="daq.recorder")
    r = recorder(tmp_path)
    info = r.start(RecordRequest(name="dies"))
    feed(r, samples(10))
    wait_for(lambda: r.status()["samples"] == 10)
    real_handle, real_fail = Recorder._handle, Recorder._fail
    broken = {"n": 1}

    def handle(self, items):
        if broken["n"]:
            broken["n"] -= 1
            raise RuntimeError("a bug in the writer")
        real_handle(self, items)

    def fail(self, exc):
        raise ValueError("I/O operation on closed file")   # what the issue saw
    monkeypatch.setattr(Recorder, "_handle", handle)
    monkeypatch.setattr(Recorder, "_fail", fail)
    old = r._thread
    feed(r, samples(5, seq0=10))
    wait_for(lambda: not old.is_alive())
    assert "the session writer thread died: ValueError" in caplog.text
    monkeypatch.setattr(Recorder, "_fail", real_fail)
    st = r.status()                              # notices and restarts it
    assert r._thread is not old and r._thread.is_alive()
    assert "the session writer thread died (ValueError: I/O operation on closed file); " \
           "restarted" == st["last_error"] and r.supervise() == 1
    feed(r, samples(5, seq0=20))
    t0 = time.monotonic()
    done = r.stop(timeout=30)
    assert time.monotonic() - t0 < 5
    r.shutdown()
    assert done.id == info.id and done.status == "complete"
    assert is_complete(tmp_path / done.files[0])
    from daq.diagnosis import Movement, problems
    said = problems(Movement(10.0, {"frames": 200, "writer_deaths": 1}, 10.0))
    assert [p.kind for p in said] == ["writer_died"]


def test_a_stop_waiting_on_a_thread_that_died_with_it_answers(tmp_path, monkeypatch):
    r = recorder(tmp_path)
    r.start(RecordRequest(name="stop dies"))
    feed(r, samples(10))
    wait_for(lambda: r.status()["samples"] == 10)
    real = Recorder._handle_other
    once = {"n": 1}

    def handle_other(self, item):
        if once["n"] and type(item).__name__ == "_Stop":
            once["n"] = 0
            raise SystemExit("killed while stopping")     # not an Exception: escapes
        real(self, item)
    monkeypatch.setattr(Recorder, "_handle_other", handle_other)
    t0 = time.monotonic()
    done = r.stop(timeout=30)
    assert time.monotonic() - t0 < 5 and r.supervise() == 1
    r.shutdown()
    assert done.status == "complete" and done.samples == 10


def test_abandoning_a_part_whose_file_object_a_failed_close_closed(tmp_path):
    w = SessionWriter(tmp_path, "closed", CTX, fsync="close")
    w.open()
    for s in samples(30):
        w.write_sample(s, DERIVED)
    w.flush()
    for s in samples(10, seq0=30):
        w.write_sample(s, DERIVED)
    w._file.close()                              # what close() failing with ENOSPC leaves
    path, cut = w.abandon_part()                 # no ValueError on the closed file
    assert cut == 10 and w.info.samples == 30 and not w.part_open
    assert read_raw(path).seq.tolist() == [s.seq for s in samples(30)]


def test_start_up_mends_a_part_the_index_calls_complete_and_drops_stale_reserves(tmp_path):
    from daq.session import recover_leftovers
    w = SessionWriter(tmp_path, "cut summary", CTX, fsync="close",
                      split=SplitPolicy(duration_s=1.0))
    w.open()
    for s in samples(60):                        # 3 parts of 20 samples
        w.write_sample(s, DERIVED)
    info = w.close()
    assert info.status == "complete" and len(info.files) == 3
    second = tmp_path / info.files[1]
    with open(second, "r+b") as f:               # its summary cut by a full disk
        f.truncate(f.seek(0, os.SEEK_END) - 200)
    empty = SessionWriter(tmp_path, "empty part", CTX, fsync="close")
    empty.open()
    other = empty.close()
    (tmp_path / other.files[0]).write_bytes(b"")  # a 0-byte part
    (tmp_path / ".20261221T000000Z.reserve").write_bytes(b"\0" * 65536)   # a crash's
    fine = SessionWriter(tmp_path, "fine", CTX, fsync="close")
    fine.open()
    fine.write_sample(samples(1)[0], DERIVED)
    untouched = fine.close()
    mtime = (tmp_path / untouched.files[0]).stat().st_mtime_ns
    done = {i.id: results for i, results in recover_leftovers(tmp_path)}
    assert set(done) == {info.id, other.id}
    assert not list(tmp_path.glob(".*.reserve"))
    mended = load_info(tmp_path / f"{info.id}.json")
    assert mended.status == "recovered" and mended.samples == 60
    assert all(plain_mcap_seqs(tmp_path / f) for f in mended.files)
    assert load_info(tmp_path / f"{other.id}.json").files == []
    assert (tmp_path / untouched.files[0]).stat().st_mtime_ns == mtime   # only tail read
    assert recover_leftovers(tmp_path) == []     # nothing left to mend


def test_retention_never_holds_the_lock_status_takes(tmp_path, monkeypatch):
    """Retention after a session (10,000 versions once took 5-8 s) runs in the writer
    thread outside the lock: ``status`` answers while it runs."""
    import daq.daemon.recorder as recorder_module
    running, release = threading.Event(), threading.Event()

    def slow_retention(*args, **kwargs):
        if r.last_session is not None:               # after the session, not at start
            running.set()
            release.wait(10)
        return []
    monkeypatch.setattr(recorder_module, "apply_retention", slow_retention)
    r = recorder(tmp_path, keep_days=30)
    r.start(RecordRequest(name="retained"))
    feed(r, samples(10))
    done = r.stop()
    try:
        assert running.wait(10)
        t0 = time.monotonic()
        st = r.status()
        assert time.monotonic() - t0 < 2.0 and st["state"] == "idle"
        assert st["last_session"] == done.id
    finally:
        release.set()
    r.shutdown()


def test_daqd_on_a_disk_that_goes_to_zero_bytes_goes_on_and_stops_within_5_s(tmp_path):
    """The whole daemon on a real 4 MB tmpfs that fills to 0 bytes mid-recording and
    frees 3 s later: ``status`` says paused, the recording goes on by itself, ``daqctl
    record stop`` answers within 5 s, every part reads with the plain mcap library and
    the index says complete."""
    from daq.harness import Daqd
    mnt = mount_tmpfs(tmp_path / "state")
    try:
        d = Daqd(tmp_path, extra="\n[session]\nmin_free_mb = 0\n")
        try:
            d.start()
            info = d.call("record_start", name="zero bytes")
            time.sleep(1.5)
            filler = fill(mnt, leave_bytes=0)
            wait_for(lambda: d.call("status")["recording"].get("paused") is not None, 30)
            time.sleep(3)
            filler.unlink()
            wait_for(lambda: d.call("status")["recording"].get("paused") is None, 30)
            wait_for(lambda: d.call("status")["recording"]["parts"] >= 2, 10)
            time.sleep(1.5)
            t0 = time.monotonic()
            r = d.ctl("record", "stop", "--json")
            assert time.monotonic() - t0 < 5.0
            done = json.loads(r.stdout)
            assert d.stop() == 0
        finally:
            d.close()
        sessions = mnt / "sessions"
        index = load_info(sessions / f"{info['id']}.json")
        assert index.status == "complete" and index.files == [
            Path(p).name for p in done["files"]] and len(index.files) >= 2
        seqs = [q for f in index.files for q in plain_mcap_seqs(sessions / f)]
        assert seqs == sorted(set(seqs)) and index.samples == len(seqs)
        assert plain_mcap_seqs(sessions / index.files[-1])     # the recording went on
        log = d.log.read_text()
        assert "Traceback" not in log and "recording resumed in part" in log
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)
