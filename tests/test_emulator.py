"""``daqctl emulate-board``: samples from files, the SLCAN command set, the CLI's errors."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import serial

from daq.rawfile import write_csv, write_mcap
from drivers.base import open_driver
from drivers.emulator import EmulatorProcess, read_sent_log
from drivers.framing import Lvdt53Layout

RNG = np.random.default_rng(0)
COUNTS = RNG.integers(0, 4096, (40, 4))


def emulate(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "daq.cli", "emulate-board", *args],
                          capture_output=True, text=True, timeout=60)


def read_all_from(link: Path, emulator_args: list[str], n: int) -> list:
    """Open the port first (wait_for_port), then let the emulator start streaming."""
    with open_driver({"name": "serial", "port": str(link), "wait_for_port": True,
                      "reconnect_min_s": 0.02, "reconnect_max_s": 0.05,
                      "framing": "auto"}) as drv:
        with EmulatorProcess(link, emulator_args + ["--start-delay", "1.0"]):
            got = []
            end = time.monotonic() + 20
            while len(got) < n and time.monotonic() < end:
                if (s := drv.read(0.5)) is not None:
                    got.append(s)
    return got


def test_from_csv(tmp_path):
    csv, link = tmp_path / "bench.csv", tmp_path / "tty"
    write_csv(csv, np.arange(40) * 0.05, COUNTS)
    got = read_all_from(link, ["--from", str(csv), "--rate", "200", "--framing", "ascii"], 40)
    assert np.array_equal(np.array([s.counts for s in got]), COUNTS)
    assert [s.seq for s in got] == list(range(40))


def test_from_mcap_keeps_seq_and_status(tmp_path):
    mcap, link = tmp_path / "session.mcap", tmp_path / "tty"
    seq = (65520 + np.arange(40)) % 65536
    status = np.where(np.arange(40) % 10 == 0, 4, 0)
    write_mcap(mcap, np.arange(40) * 0.05, COUNTS, start_ns=1_700_000_000 * 10**9, seq=seq,
               status=status)
    got = read_all_from(link, ["--from", str(mcap), "--rate", "200"], 40)
    assert [s.seq for s in got] == seq.tolist()
    assert [s.status for s in got] == status.tolist()
    assert np.array_equal(np.array([s.counts for s in got]), COUNTS)


def test_bad_file_is_one_line_naming_file_and_line(tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("t_s,c1,c2,c3,c4\n0.0,1,2,3,4\n0.1,1,2,3,5000\n")
    r = emulate("--link", str(tmp_path / "tty"), "--from", str(bad))
    assert r.returncode == 1
    (line,) = r.stderr.strip().splitlines()
    assert str(bad) in line and "line 3" in line
    assert not (tmp_path / "tty").exists()


def test_link_never_replaces_a_file_or_needs_a_directory(tmp_path):
    victim = tmp_path / "ttyUSB0"
    victim.write_text("not a link")
    r = emulate("--link", str(victim))
    assert r.returncode == 1 and "not a symlink" in r.stderr
    assert victim.read_text() == "not a link"
    r = emulate("--link", str(tmp_path / "missing" / "tty"))
    assert r.returncode == 1 and r.stderr.startswith("daqctl: --link ")
    assert len(r.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize("args,match", [(["--rate", "0"], "--rate"),
                                        (["--drop-rate", "2"], "--drop-rate"),
                                        (["--truth", "d09=1"], "--truth")])
def test_bad_options_are_usage_errors(tmp_path, args, match):
    r = emulate("--link", str(tmp_path / "tty"), *args)
    assert r.returncode == 2 and match in r.stderr


def test_slcan_command_set_and_channel_state(tmp_path):
    link, log = tmp_path / "slcan", tmp_path / "sent.jsonl"
    with EmulatorProcess(link, ["--framing", "slcan", "--rate", "100", "--sent-log", str(log)]):
        with serial.Serial(str(link), timeout=2) as port:
            def ask(cmd: bytes) -> bytes:
                port.write(cmd + b"\r")
                return port.read_until(b"\r") if cmd[:1] != b"Q" else port.read(1)

            assert ask(b"V") == b"V1013\r"
            assert ask(b"N") == b"NEMU1\r"
            assert ask(b"S6") == b"\r"
            assert ask(b"Q") == b"\a"               # unknown command
            time.sleep(0.2)
            assert port.in_waiting == 0              # channel closed: nothing on the bus
            assert ask(b"O") == b"\r"
            line = port.read_until(b"\r")
            assert line.startswith(b"t1818") and len(line) == 22
            frame = Lvdt53Layout().decode(bytes.fromhex(line[5:21].decode()))
            port.write(b"C\r")
            time.sleep(0.1)
            port.reset_input_buffer()
            time.sleep(0.2)
            assert port.in_waiting == 0
    entries = [e for e in read_sent_log(log) if "seq" in e]
    fates = {e["fate"] for e in entries}
    assert fates == {"sent", "unsent"}
    sent = [e for e in entries if e["fate"] == "sent"]
    assert any(e["seq"] % 256 == frame.seq and tuple(e["counts"]) == frame.counts for e in sent)


def test_sigterm_removes_the_link(tmp_path):
    link = tmp_path / "tty"
    emu = EmulatorProcess(link, ["--rate", "20"])
    with emu:
        assert link.is_symlink() and Path(link.resolve()).exists()
    assert emu.proc.returncode == 0 and not link.exists() and not link.is_symlink()
    assert "stopped after" in emu.stderr      # a clean exit on SIGTERM (EmulatorProcess.stop)


@pytest.mark.parametrize("framing", ["binary", "ascii"])
def test_baud_paced_line_delivers_frames_in_pieces(tmp_path, framing):
    """At 2400 baud a frame takes 60-170 ms to cross the line, so the driver reads
    it in pieces: reassembled, every one intact and none missing."""
    link, log = tmp_path / "tty", tmp_path / "sent.jsonl"
    with EmulatorProcess(link, ["--framing", framing, "--rate", "5", "--baud", "2400",
                                "--sent-log", str(log)]):
        with open_driver({"name": "serial", "port": str(link), "framing": framing,
                          "rate_hz": 5.0}) as drv:
            got = [drv.read(5.0) for _ in range(6)]
            assert drv.stats.bytes_skipped == 0 and drv.stats.crc_errors == 0
    assert None not in got
    sent = {e["seq"]: e for e in read_sent_log(log) if "seq" in e}
    seqs = [s.seq for s in got]
    assert seqs == list(range(seqs[0], seqs[0] + 6))
    assert all(tuple(sent[s.seq]["counts"]) == s.counts for s in got)


def test_bad_baud_is_a_usage_error(tmp_path):
    r = emulate("--link", str(tmp_path / "tty"), "--baud", "0")
    assert r.returncode == 2 and "--baud" in r.stderr
