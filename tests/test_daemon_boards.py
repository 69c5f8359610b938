"""Through the daemon, the serial and CAN drivers record exactly what the board sent.

The board is the emulator process on a pseudo-terminal (binary serial frames, or an
SLCAN serial-CAN adapter carrying the CAN frames), with noise bytes and corrupted
frames; its sent log says what each sample became. Every raw message in the session
must be the next intact sample the board sent, with its counts, status and gap.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from drivers.emulator import EmulatorProcess, read_sent_log
from daq.harness import Daqd
from support import messages


def check_against_sent_log(raw: list[dict], log: list[dict], modulus: int) -> list[dict]:
    """Each recorded sample is the next intact one the board sent; returns the log's
    samples from the first recorded to the last (what the session covers)."""
    sent = [e for e in log if "seq" in e]
    i = 0
    first = None
    for k, m in enumerate(raw):
        start = i
        while not (sent[i]["seq"] % modulus == m["seq"] and sent[i]["counts"] == m["counts"]):
            i += 1
        assert sent[i]["fate"] == "sent" and sent[i]["status"] == m["status"], sent[i]
        if k:
            skipped = sent[start:i]
            assert all(e["fate"] != "sent" for e in skipped), "an intact sample was lost"
            assert m["gap"] == len(skipped)
        first = i if first is None else first
        i += 1
    return sent[first:i]


#: Seed 4 for both: a seed faults the same samples in every run, whenever the daemon
#: opens the port; at 0.1 it corrupts samples 7, 30, 31, 38, ..., and no 60 in a row are
#: intact among its first 1200, so any 3 s recording of the first minute holds some.
#: (Over SLCAN its fates used to follow the run's timing: one with none of samples
#: 8..77, where the recording lies, and 2 or 3 corrupted after it.)
BOARDS = {
    "serial-binary": ('name = "serial"\nport = "{link}"',
                      ["--framing", "binary", "--garbage-rate", "0.1", "--corrupt-rate", "0.1"],
                      65536),
    "can-slcan": ('name = "can"\ninterface = "slcan"\nchannel = "{link}"\n'
                  'bus_options = {{ sleep_after_open = 0.0 }}',
                  ["--framing", "slcan", "--garbage-rate", "0.1", "--corrupt-rate", "0.1"],
                  256),
}


@pytest.mark.parametrize("board", sorted(BOARDS))
def test_session_holds_exactly_what_the_board_sent(tmp_path, board):
    driver, emu_args, modulus = BOARDS[board]
    link, log = tmp_path / "ttyBOARD", tmp_path / "sent.jsonl"
    with EmulatorProcess(link, [*emu_args, "--seed", "4", "--sent-log", str(log)]):
        d = Daqd(tmp_path, driver=driver.format(link=link))
        try:
            d.start()
            info = d.call("record_start", name=board, duration_s=3.0)
            d.wait_idle(timeout=20)
            status = d.call("status")
            assert d.stop() == 0
        finally:
            d.close()
    stamped = messages(Path(info["path"]))["/lvdt/raw"]
    raw = [m for _, m in stamped]
    # the log time is the board's instant (drivers/clock.py), the arrival is kept: the
    # first never after the second, and never going back
    log_times = [t for t, _ in stamped]
    arrivals = [m["arrival"]["sec"] * 10**9 + m["arrival"]["nsec"] for m in raw]
    assert log_times == sorted(log_times)
    assert all(0 <= a - t < 200_000_000 for t, a in zip(log_times, arrivals))
    assert arrivals != log_times
    # 3 s at 20 Hz: 60 samples made by the board, some of them corrupted on the wire
    assert abs(len(raw) + sum(m["gap"] for m in raw[1:]) - 60) <= 1
    span = check_against_sent_log(raw, read_sent_log(log), modulus)
    # corrupted among the samples the session covers, not in the whole sent log: the
    # frames before the recording and after it (until the daemon closes the port) are
    # no test of the session
    corrupted = sum(1 for e in span if e["fate"] == "corrupted")
    assert corrupted > 0
    st = status["driver_stats"]
    assert st["crc_errors"] + st["invalid"] + st["bytes_skipped"] > 0
    if board == "can-slcan":       # each 7-byte frame is invalid, and so are unreadable lines
        assert st["invalid"] >= corrupted
    logs = [m["message"] for _, m in messages(Path(info["path"]))["/daq/log"]]
    assert any("crc errors" in m or "invalid" in m or "gap" in m for m in logs), logs


def test_a_board_off_its_nominal_rate_is_named_in_the_journal_and_followed(tmp_path):
    """A board at 19.6 Hz for a nominal 20 (the emulator's --rate): the journal names the
    rate measured once the model has 10 s of it, and the log times keep up."""
    link = tmp_path / "ttyBOARD"
    with EmulatorProcess(link, ["--framing", "binary", "--rate", "19.6", "--seed", "4"]):
        d = Daqd(tmp_path, driver=f'name = "serial"\nport = "{link}"')
        try:
            d.start()
            info = d.call("record_start", name="slow-board", duration_s=16.0)
            d.wait_idle(timeout=40)
            assert d.stop() == 0
        finally:
            d.close()
    journal = [ln for ln in d.log.read_text().splitlines() if "the board samples at" in ln]
    assert len(journal) == 1, journal
    # the rate is estimated from arrival times: under load the last digit may move
    said = re.search(r"samples at (\d+\.\d) Hz, (\d+\.\d\d) % slower than its nominal "
                     r"20 Hz", journal[0])
    assert said and said[1] == "19.6" and abs(float(said[2]) - 2.0) <= 0.1, journal[0]
    stamped = messages(Path(info["path"]))["/lvdt/raw"]
    lag = [(m["arrival"]["sec"] * 10**9 + m["arrival"]["nsec"] - t) / 1e6 for t, m in stamped]
    second = len(lag) // 16
    lows = [min(lag[i:i + second]) for i in range(10 * second, len(lag) - second + 1, second)]
    assert lows and max(lows) < 5.0, lows           # the lower envelope, after 10 s
    logs = [m["message"] for _, m in messages(Path(info["path"]))["/daq/log"]]
    assert any("the board samples at 19.6 Hz" in m for m in logs)
