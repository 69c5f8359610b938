"""What the operator sees: human ``daqctl status`` names what is wrong and every counter
that moves, and the journal has a line for each thing that happens (issue 12)."""

from __future__ import annotations

import signal
import socket
import threading
import time

import pytest
from mcap.reader import make_reader

from daq.diagnosis import NO_VALID_FRAMES, CounterWatch, problems
from drivers.emulator import (BoardEmulator, EmulatorFaults, EmulatorProcess,
                              frames_from_simulation)
from daq.harness import Daqd


def test_an_ascii_board_read_as_binary_says_bytes_arrive_but_no_frame_is_valid(tmp_path):
    link = tmp_path / "ttyBOARD"
    with EmulatorProcess(link, ["--framing", "ascii", "--seed", "2"]):
        d = Daqd(tmp_path, driver=f'name = "serial"\nport = "{link}"\nframing = "binary"')
        try:
            d.start(samples=0)
            time.sleep(6.0)                   # one status tick of the daemon (5 s)
            out = d.ctl("status").stdout
            st = d.call("status")
            assert d.stop() == 0
        finally:
            d.close()
    assert st["samples"] == 0 and st["counters"]["bytes_skipped"] > 0
    assert NO_VALID_FRAMES in st["problems"]
    assert f"PROBLEM      {NO_VALID_FRAMES}" in out
    grew = st["moving"]["grew"]["bytes_skipped"]
    assert grew > 0 and f"bytes skipped (+" in out, out
    log = d.log.read_text()
    assert log.count(NO_VALID_FRAMES) == 1, log   # once when it shows, not every tick
    assert "stopping on SIGTERM" in log and "daqd stopped on SIGTERM" in log


def test_every_counter_that_moves_is_named_with_its_increase():
    w = CounterWatch(window_s=10.0)
    w.observe(0.0, {"frames": 0, "crc_errors": 0, "reconnects": 0})
    w.observe(5.0, {"frames": 100, "crc_errors": 1, "reconnects": 0})
    moved = w.movement(12.0, {"frames": 240, "crc_errors": 4, "reconnects": 1})
    assert moved.span_s == 12.0 and moved.grew == {"frames": 240, "crc_errors": 4,
                                                   "reconnects": 1}
    moved = w.movement(16.0, {"frames": 320, "crc_errors": 4, "reconnects": 1})
    assert moved.span_s == 11.0 and moved.grew == {"frames": 220, "crc_errors": 3,
                                                   "reconnects": 1}
    assert [p.kind for p in problems(moved)] == ["bad_frames"]
    quiet = w.movement(40.0, {"frames": 320, "crc_errors": 4, "reconnects": 1})
    assert quiet.grew == {} and [p.kind for p in problems(quiet)] == ["no_frames"]


def test_eight_slow_clients_never_lock_status_out_and_are_dropped(daqd):
    daqd.start()
    slow = []
    for _ in range(8):                        # the 8 clients, one byte every 40 s
        c = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        c.connect(str(daqd.socket))
        c.sendall(b"{")
        slow.append(c)
    try:
        t0 = time.monotonic()
        out = daqd.ctl("status").stdout
        assert "rate" in out and time.monotonic() - t0 < 5.0
        for c in slow:                        # each dropped about 5 s after its first byte
            c.settimeout(10.0)
            assert b"not complete within 5 s" in c.recv(4096)
        assert time.monotonic() - t0 < 9.0
        assert daqd.call("status")["samples"] > 0
    finally:
        for c in slow:
            c.close()
    assert daqd.stop() == 0


def test_sighup_changing_the_driver_keeps_describing_the_running_one(daqd):
    daqd.start()
    before = daqd.config.read_text()
    daqd.config.write_text(before.replace("seed = 3", "seed = 4")
                           .replace('id = "rig-7"', 'id = "rig-8"'))
    daqd.proc.send_signal(signal.SIGHUP)
    deadline = time.monotonic() + 10
    while "needs a restart" not in daqd.log.read_text():
        assert time.monotonic() < deadline, daqd.log.read_text()
        time.sleep(0.1)
    info = daqd.call("record_start", name="after-hup")
    time.sleep(0.5)
    daqd.call("record_stop")
    with open(info["path"], "rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}["session"]
    assert meta["config"] == before           # what runs: seed 3, rig-7, not the file's edit
    assert meta["robot_id"] == "rig-7" and meta["driver"] == daqd.call("status")["driver"]
    line = next(ln for ln in daqd.log.read_text().splitlines() if "needs a restart" in ln)
    assert "[driver]" in line and "running configuration stays" in line
    assert daqd.stop() == 0


def test_the_journal_says_when_the_board_was_lost_and_found_and_for_how_long(tmp_path):
    link = tmp_path / "ttyBOARD"
    # in this process, so that the unplug is timed from when daqd is up, whatever the load
    board = BoardEmulator(frames_from_simulation(seed=5), "binary", link, 20.0,
                          faults=EmulatorFaults(unplug_after_s=2.0, replug_after_s=3.0))
    board.open()
    streaming = threading.Thread(target=board.run, daemon=True)
    d = Daqd(tmp_path, driver=f'name = "serial"\nport = "{link}"')
    try:
        d.start(samples=0)
        streaming.start()
        deadline = time.monotonic() + 60
        while "samples flowing again" not in d.log.read_text():
            assert time.monotonic() < deadline, d.log.read_text()
            time.sleep(0.2)
        assert d.stop() == 0
    finally:
        d.close()
        board.stop()
        streaming.join(10)
    log = d.log.read_text().splitlines()
    lost = [ln for ln in log if "lost" in ln and str(link) in ln]
    found = [ln for ln in log if "reopened after" in ln]
    back = [ln for ln in log if "samples flowing again after" in ln]
    assert len(lost) == 1 and len(found) == 1 and len(back) == 1, "\n".join(log)
    away = float(back[0].split("after ")[1].split(" s")[0])
    assert 2.5 <= away <= 10.0                     # the 3 s it was unplugged, and the reopen


def test_the_journal_has_a_line_for_recording_start_split_and_stop(daqd):
    daqd.start()
    info = daqd.call("record_start", name="parts", split_duration_s=1.0)
    time.sleep(2.6)
    daqd.call("record_stop")
    assert daqd.stop() == 0
    log = daqd.log.read_text()
    sid = info["id"]
    assert f"recording session {sid} (parts)" in log
    splits = [ln for ln in log.splitlines() if f"session {sid} split (1 s): part" in ln]
    assert len(splits) >= 2 and "part 2 is" in splits[0], log
    assert f"session {sid} complete:" in log


@pytest.mark.parametrize("n", [12, 100])
def test_idle_connections_never_lock_daqctl_status_out(daqd, n):
    # the issue: 12 idle connections, 142 of 144 'daqctl status' failed ("too many
    # clients"); idle ones hold no slot now, trickling ones neither
    daqd.start()
    idle = []
    try:
        for i in range(n):
            c = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            c.connect(str(daqd.socket))
            if i % 4 == 0:
                c.sendall(b'{"cmd": "sta')         # a request begun, never finished
            idle.append(c)
        answered = 0
        for _ in range(20):
            t0 = time.monotonic()
            r = daqd.ctl("status", check=False)
            answered += r.returncode == 0 and "rate" in r.stdout
            assert time.monotonic() - t0 < 10.0
        assert answered == 20
    finally:
        for c in idle:
            c.close()
    assert daqd.stop() == 0
