"""The serial driver through a real pseudo-terminal, against the emulator in another process.

Each test checks the delivered samples against the emulator's sent log: every sample
delivered is one the board sent intact (never a corrupted, dropped or unsent one), and
between two delivered samples nothing the board sent intact is missing, except what
sat unread in a pty when it was unplugged (what the new pty received before the
driver reopened it is kept); the driver's ``gap`` on each sample equals the seqs skipped.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from conftest import assert_close_ends_blocked_read
from drivers.base import DriverIOError, open_driver
from drivers.emulator import EmulatorProcess, read_sent_log

RATE = 200.0


def collect(drv, n: int, limit_s: float = 20.0) -> list:
    """Up to ``n`` samples, giving up after ``limit_s`` (a hang fails the test, it does not
    block the suite)."""
    out = []
    end = time.monotonic() + limit_s
    while len(out) < n and time.monotonic() < end:
        s = drv.read(0.5)
        if s is not None:
            out.append(s)
    return out


def check_against_log(samples: list, log: list[dict]) -> dict[str, int]:
    """Assert the sent-log contract; returns how many of each fate lay between deliveries."""
    frames = [e for e in log if "seq" in e]
    pos = {}
    for i, e in enumerate(log):
        if "seq" in e:
            pos.setdefault(e["seq"], i)
    assert len(pos) == len(frames), "test runs must stay below one seq wrap"
    fates: dict[str, int] = {}
    prev = None
    for s in samples:
        i = pos[s.seq]
        entry = log[i]
        assert entry["fate"] == "sent", f"seq {s.seq} delivered but {entry['fate']}"
        assert tuple(entry["counts"]) == s.counts and entry["status"] == s.status
        if prev is not None:
            assert i > prev, "delivered out of order"
            between = log[prev + 1:i]
            # what sat in a pty when it was unplugged is gone; nothing sent after a replug is
            replug = max((k for k, e in enumerate(between) if e.get("event") == "replug"),
                         default=-1)
            for k, e in enumerate(between):
                if "seq" in e:
                    fates[e["fate"]] = fates.get(e["fate"], 0) + 1
                    if k > replug:
                        assert e["fate"] != "sent", f"seq {e['seq']} was sent intact but lost"
            assert s.gap == sum(1 for e in between if "seq" in e)
        prev = i
    return fates


@pytest.fixture
def link(tmp_path: Path) -> Path:
    return tmp_path / "usb-LVDT_ADC-if00"


@pytest.mark.parametrize("framing", ["binary", "ascii"])
def test_clean_stream(framing, link, tmp_path):
    log = tmp_path / "sent.jsonl"
    with EmulatorProcess(link, ["--framing", framing, "--rate", str(RATE), "--seed", "4",
                                "--sent-log", str(log)]):
        with open_driver({"name": "serial", "port": str(link), "framing": framing,
                          "rate_hz": RATE}) as drv:
            got = collect(drv, 200)
            assert drv.stats.crc_errors == 0 and drv.stats.invalid == 0
            assert drv.stats.gaps == 0
    assert len(got) == 200
    check_against_log(got, read_sent_log(log))


@pytest.mark.parametrize("framing", ["binary", "ascii", "auto"])
def test_corruption_garbage_and_drops(framing, link, tmp_path):
    log = tmp_path / "sent.jsonl"
    board = "ascii" if framing == "auto" else framing
    with EmulatorProcess(link, ["--framing", board, "--rate", str(RATE), "--seed", "9",
                                "--garbage-rate", "0.2", "--corrupt-rate", "0.1",
                                "--truncate-rate", "0.1", "--drop-rate", "0.05",
                                "--sent-log", str(log)]):
        with open_driver({"name": "serial", "port": str(link), "framing": framing,
                          "rate_hz": RATE}) as drv:
            got = collect(drv, 300)
            stats = drv.stats.as_dict()
            if framing == "auto":
                assert drv.describe().endswith("auto->ascii")
    assert len(got) == 300
    entries = read_sent_log(log)
    fates = check_against_log(got, entries)
    broken = sum(1 for e in entries if e.get("fate") in ("corrupted", "truncated"))
    assert fates.get("corrupted", 0) > 5 and fates.get("dropped", 0) > 2
    assert fates.get("truncated", 0) > 5           # each one a false sync over the next frame
    # a corrupted frame is a checksum failure, or noise if its start byte was hit; a
    # truncated one a CRC failure (binary) or a cut line (ascii); the parser may have
    # rejected a few beyond the last sample taken, so compare with the whole log
    assert 0 < stats["crc_errors"] + stats["invalid"] <= broken
    assert stats["bytes_skipped"] > 0
    assert stats["missing"] == fates["corrupted"] + fates["truncated"] + fates["dropped"]


def test_unplug_and_replug_behind_the_same_link(link, tmp_path):
    log = tmp_path / "sent.jsonl"
    with EmulatorProcess(link, ["--framing", "binary", "--rate", str(RATE), "--seed", "1",
                                "--unplug-after", "1.0", "--replug-after", "0.6",
                                "--sent-log", str(log)]):
        with open_driver({"name": "serial", "port": str(link), "rate_hz": RATE,
                          "reconnect_min_s": 0.05, "reconnect_max_s": 0.2}) as drv:
            got = collect(drv, int(2.5 * RATE))
            events = [e.message for e in drv.pop_events()]
            assert drv.stats.reconnects == 1
    entries = read_sent_log(log)
    ttys = [e["tty"] for e in entries if e.get("event") in ("plug", "replug")]
    assert len(ttys) == 2
    check_against_log(got, entries)
    assert any("lost" in m for m in events) and any("reopened" in m for m in events)
    big = [s for s in got if s.gap]
    assert len(big) == 1 and big[0].gap >= 0.5 * RATE   # the outage, reported as one gap


def test_waits_for_a_port_that_appears_later(link, tmp_path):
    log = tmp_path / "sent.jsonl"
    with open_driver({"name": "serial", "port": str(link), "framing": "ascii",
                      "wait_for_port": True, "reconnect_min_s": 0.02,
                      "reconnect_max_s": 0.05}) as drv:
        assert drv.read(0.1) is None and "disconnected" in drv.describe()
        with EmulatorProcess(link, ["--framing", "ascii", "--rate", str(RATE),
                                    "--start-delay", "1.0", "--count", "40",
                                    "--sent-log", str(log)]):
            got = collect(drv, 40)
    assert [s.seq for s in got] == list(range(40))    # all of them: opened before streaming
    check_against_log(got, read_sent_log(log))


def test_port_is_opened_exclusively(link):
    with EmulatorProcess(link, ["--rate", "20"]):
        with open_driver({"name": "serial", "port": str(link)}):
            with pytest.raises(DriverIOError, match="lock"):
                open_driver({"name": "serial", "port": str(link)})


def open_fds() -> int:
    return len(os.listdir("/proc/self/fd"))


def test_close_from_another_thread_ends_a_blocked_read(link):
    """The daemon stops by closing the driver while its loop waits in read(None); the
    reading thread releases the port (and the driver's pipe) on its way out."""
    with EmulatorProcess(link, ["--rate", "20", "--count", "0"]):   # a silent board
        before = open_fds()
        drv = open_driver({"name": "serial", "port": str(link)})
        assert_close_ends_blocked_read(drv)
        assert drv.stats.reconnects == 0 and drv.pop_events() == []
        assert open_fds() == before
        open_driver({"name": "serial", "port": str(link)}).close()    # the lock is free


def test_close_ends_a_read_waiting_to_reconnect(tmp_path):
    """A read waiting out the reopen backoff (here 60 s) ends at close() too."""
    drv = open_driver({"name": "serial", "port": str(tmp_path / "ttyGONE"),
                       "wait_for_port": True, "reconnect_min_s": 30.0, "reconnect_max_s": 60.0})
    assert drv.read(0) is None                # the first reopen fails: next one in 60 s
    assert_close_ends_blocked_read(drv)
    assert drv.stats.reconnects == 0


def test_polling_with_timeout_zero(link, tmp_path):
    log = tmp_path / "sent.jsonl"
    with EmulatorProcess(link, ["--rate", str(RATE), "--seed", "2", "--sent-log", str(log)]):
        with open_driver({"name": "serial", "port": str(link), "rate_hz": RATE}) as drv:
            got, empty = [], 0
            end = time.monotonic() + 20.0
            while len(got) < 50 and time.monotonic() < end:
                if (s := drv.read(0)) is None:
                    empty += 1
                    time.sleep(0.001)
                else:
                    got.append(s)
    assert len(got) == 50 and empty > 0       # a poll between two frames finds none
    check_against_log(got, read_sent_log(log))


def test_a_port_readable_with_no_data_is_lost_and_reopened(link):
    """What an unplugged USB adapter does (a pty fails with EIO instead): select says
    readable and a read returns nothing. Played by putting an empty pipe behind the
    open port's descriptor."""
    with EmulatorProcess(link, ["--rate", str(RATE)]):
        with open_driver({"name": "serial", "port": str(link), "rate_hz": RATE,
                          "reconnect_min_s": 0.05}) as drv:
            assert collect(drv, 5, limit_s=5.0)
            r, w = os.pipe()
            os.close(w)                       # r: readable, at end of file
            real, drv._device.fd = drv._device.fd, r
            os.close(real)                    # releases its lock for the reopen
            after = collect(drv, 20)
            events = [e.message for e in drv.pop_events()]
            assert drv.stats.reconnects == 1
    assert len(after) == 20
    assert any("lost (readable but no data" in m for m in events)
    assert any("reopened" in m for m in events)


#: A board written from spec 5.1 alone (no code shared with drivers/), which handles its
#: pty unlike our emulator: it does not keep the slave open, and it starts streaming at
#: once, before any reader has opened the port.
INDEPENDENT_BOARD = textwrap.dedent("""\
    import binascii, json, os, struct, sys, time, tty
    link, log, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
    master, slave = os.openpty()
    tty.setraw(slave)
    name = os.ttyname(slave)
    os.close(slave)
    os.symlink(name, link)
    out = open(log, "w")
    t0 = time.monotonic()
    for k in range(n):
        time.sleep(max(0.0, t0 + k / 100 - time.monotonic()))
        counts = [(k * 7 + i * 1000) % 4096 for i in range(4)]
        body = struct.pack("<H4HB", (k + 65500) % 65536, *counts, k % 3)
        out.write(json.dumps([(k + 65500) % 65536, counts, k % 3]) + "\\n")
        out.flush()                   # logged before it is sent: a kill cannot drop it
        os.write(master, b"\\xa5\\x5a" + body
                 + struct.pack("<H", binascii.crc_hqx(body, 0xFFFF)))
    time.sleep(60)
    """)


@pytest.mark.parametrize("flush", [False, True])
def test_independent_board_nothing_missing_from_its_first_sample(tmp_path, flush):
    script, link, log = tmp_path / "board.py", tmp_path / "ttyINDEP", tmp_path / "sent.jsonl"
    script.write_text(INDEPENDENT_BOARD)
    board = subprocess.Popen([sys.executable, str(script), str(link), str(log), "150"])
    try:
        while not log.exists() or len(log.read_text().splitlines()) < 20:
            assert board.poll() is None, "the board died"
            time.sleep(0.01)                   # it is streaming, and nobody reads yet
        with open_driver({"name": "serial", "port": str(link), "rate_hz": 100.0,
                          "flush_on_open": flush}) as drv:
            got = collect(drv, 150, limit_s=3.0 if flush else 20.0)
            assert drv.stats.gaps == 0 and drv.stats.bytes_skipped == 0
    finally:
        board.kill()
        board.wait()
    sent = [json.loads(line) for line in log.read_text().splitlines()]
    received = [[s.seq, list(s.counts), s.status] for s in got]
    if flush:                                  # what it sent before the open is gone
        assert len(received) <= 130 and received == sent[-len(received):]
    else:                                      # all of it, from seq 65500 through the wrap
        assert received == sent
