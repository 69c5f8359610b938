"""Following the daemon from daqctl: ``record start --wait`` to the end of a recording
(Ctrl-C stops it), and ``tail``, which never shows an old sample as live."""

from __future__ import annotations

import json
import os
import pty
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

from drivers.emulator import EmulatorProcess
from daq.harness import Daqd
from support import messages

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def daqd(tmp_path_factory):
    d = Daqd(tmp_path_factory.mktemp("follow"))
    d.start()
    yield d
    d.close()


class PtyRun:
    """daqctl with stdout on a pseudo-terminal; what the terminal received so far."""

    def __init__(self, config: Path, *args: str):
        self.master, slave = pty.openpty()
        env = {k: v for k, v in os.environ.items() if k not in ("NO_COLOR", "DAQD_CONFIG")}
        env["TERM"] = "xterm"
        self.proc = subprocess.Popen([sys.executable, "-m", "daq.cli", "--config", str(config),
                                      *args], stdin=subprocess.DEVNULL, stdout=slave,
                                     stderr=subprocess.PIPE, env=env, cwd=ROOT)
        os.close(slave)
        self.text = ""

    def read_until(self, needle: str, timeout: float = 20.0) -> str:
        deadline = time.monotonic() + timeout
        while needle not in self.text:
            left = deadline - time.monotonic()
            assert left > 0, f"{needle!r} not seen in {self.text!r}"
            r, _, _ = select.select([self.master], [], [], left)
            if r:
                try:
                    chunk = os.read(self.master, 4096)
                except OSError:
                    chunk = b""
                if not chunk:
                    assert needle in self.text, f"{needle!r} not in {self.text!r}"
                self.text += chunk.decode(errors="replace")
        return self.text

    def finish(self, timeout: float = 30.0) -> tuple[int, str]:
        code = self.proc.wait(timeout)
        try:
            while True:
                r, _, _ = select.select([self.master], [], [], 0.2)
                if not r:
                    break
                chunk = os.read(self.master, 4096)
                if not chunk:
                    break
                self.text += chunk.decode(errors="replace")
        except OSError:
            pass
        os.close(self.master)
        assert self.proc.stderr is not None
        return code, self.proc.stderr.read().decode()


def _complete(path: Path) -> int:
    """Raw samples in a finished (summary-bearing) MCAP file."""
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None, f"{path} not finished"
    return len(messages(path)["/lvdt/raw"])


def test_record_start_wait_follows_the_recording_to_its_end(daqd):
    t0 = time.monotonic()
    r = daqd.ctl("record", "start", "--name", "waited", "--duration", "1.5", "--wait")
    assert time.monotonic() - t0 >= 1.5                 # it did wait
    lines = r.stdout.splitlines()
    assert lines[0].startswith("recording session ") and "(waited)" in lines[0]
    session_id = lines[0].split()[2]
    last = lines[-1]
    assert last.startswith(f"finished session {session_id} (waited): ")
    samples = int(last.split(", ")[-2].split()[0])
    path = Path(last.split(": ", 1)[1].split(", ")[0])
    assert samples == _complete(path) and abs(samples - 30) <= 1
    assert not daqd.call("status")["recording"]["recording"]


def test_record_start_wait_shows_progress_and_ctrl_c_finalises(daqd):
    run = PtyRun(daqd.config, "record", "start", "--name", "interrupted", "--duration", "600",
                 "--wait")
    text = run.read_until(" samples, 0 drop(s)")
    assert " of 600 s, " in text and "(Ctrl-C stops it)" in text
    time.sleep(1.0)
    run.proc.send_signal(signal.SIGINT)
    code, err = run.finish()
    assert code == 0, err
    done = run.text.splitlines()[-1]
    assert done.startswith("finished session ") and "(interrupted)" in done
    assert not daqd.call("status")["recording"]["recording"]
    path = Path(done.split(": ", 1)[1].split(", ")[0])
    assert _complete(path) == int(done.split(", ")[-2].split()[0]) > 0
    session_id = done.split()[2]
    info = json.loads(daqd.ctl("sessions", "info", session_id, "--json").stdout)
    assert info["status"] == "complete"


def test_tail_lines_show_age_and_calibration(daqd):
    r = daqd.ctl("tail", "--count", "3", "--interval", "0.1")
    header, *rows = r.stdout.splitlines()
    assert "age s" in header and "calib." in header and len(rows) == 3
    for row in rows:
        age, cal = row.split("|")[-1].split()
        assert 0 <= float(age) < 1.0 and cal == "blueprint"
        assert "STALE" not in row
    seqs = [int(row.split()[0]) for row in rows]
    assert seqs == sorted(set(seqs))


def test_tail_full_screen_on_a_terminal(daqd):
    run = PtyRun(daqd.config, "tail", "--count", "3", "--interval", "0.1")
    code, err = run.finish()
    assert code == 0, err
    assert run.text.startswith("\x1b[?1049h") and run.text.rstrip().endswith("\x1b[?1049l")
    assert "calibration blueprint" in run.text and "LVDT 4" in run.text
    assert "orientation" in run.text and "\x1b[H" in run.text


def test_tail_on_a_silent_board_marks_the_sample_stale_and_says_so(tmp_path):
    """The board sends 10 samples then nothing, its port still open."""
    link = tmp_path / "ttyBOARD"
    with EmulatorProcess(link, ["--framing", "binary", "--count", "10"]):
        d = Daqd(tmp_path, driver=f'name = "serial"\nport = "{link}"')
        try:
            d.start()
            time.sleep(1.5)                           # the 10 samples are 1 s old by now
            proc = subprocess.Popen([sys.executable, "-m", "daq.cli", "--config", str(d.config),
                                     "tail", "--interval", "0.2"], stdout=subprocess.PIPE,
                                    text=True, cwd=ROOT)
            time.sleep(2.5)
            proc.send_signal(signal.SIGINT)
            out, _ = proc.communicate(timeout=20)
        finally:
            d.close()
    assert proc.returncode == 0
    header, first, *rest = out.splitlines()
    assert first.split()[0] == "9"                    # the last sample the board sent
    assert "STALE: " in first
    assert rest and rest[0].startswith("no samples for ")
    assert all(line.startswith("no samples for ") for line in rest)


def test_sample_line_and_screen_mark_an_old_sample():
    from daq.cli.commands.tail import sample_line, screen_lines
    v = {"seq": 7, "counts": [1, 2, 3, 4], "lengths_mm": [1.0] * 4, "zyz_deg": [0.0] * 3,
         "consistency_mm": 0.01, "converged": True, "age_s": 301.2, "samples": 8,
         "rate_hz": 0.0, "calibration_version": 3, "residual_mm": [0.0] * 4, "gap": 0}
    line = sample_line(v, sys.stdout)
    assert line.endswith("v3  STALE: 301.2 s old")
    screen = "\n".join(screen_lines(v, 301.2, sys.stdout))
    assert "age 301.20 s  STALE" in screen and "no samples for 301 s" in screen
    fresh = "\n".join(screen_lines({**v, "age_s": 0.02}, 0.02, sys.stdout))
    assert "STALE" not in fresh and "no samples" not in fresh


def test_stale_samples_and_silence_are_faults_in_colour_on_a_terminal(monkeypatch):
    import io

    from daq.cli.commands.tail import sample_line, silent_line

    class Tty(io.StringIO):
        def isatty(self) -> bool:
            return True

    monkeypatch.delenv("NO_COLOR", raising=False)
    monkeypatch.setenv("TERM", "xterm")
    v = {"seq": 7, "counts": [1, 2, 3, 4], "lengths_mm": [1.0] * 4, "zyz_deg": [0.0] * 3,
         "consistency_mm": 0.01, "converged": True, "age_s": 3.0, "calibration_version": None}
    assert sample_line(v, Tty()).endswith("blueprint\x1b[31m  STALE: 3.0 s old\x1b[0m")
    assert silent_line(12.0, Tty()) == "\x1b[31mno samples for 12 s\x1b[0m"
    monkeypatch.setenv("NO_COLOR", "1")
    assert silent_line(12.0, Tty()) == "no samples for 12 s"
