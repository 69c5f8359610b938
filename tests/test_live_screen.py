"""What ``daqctl recalibrate --live`` shows: under tmux at 80x24 and 60 columns against a
real daqd (the sim driver, ten times faster than real time), the block redrawn in
place holds the whole ``next_move`` that ``daqctl status --json`` reports and no line
reaches the terminal's edge (so the terminal never cuts one mid-word); without a
terminal, progress lines at most one every 5 s; the screen's layout at any width.

tmux is a test dependency of the machine, as systemd-analyze is: ``.ci/run`` installs
Debian's package when it is missing."""

from __future__ import annotations

import io
import json
import re
import sys
import time

import pytest

from daq.daemon.caljob import JobRequest, _Job
from daq.cli.jobscreen import PLAIN_EVERY_S, PlainLog, screen_lines
from daq.harness import Daqd
from daq.daemon.jobprotocol import Progress
from support import SIM, Tmux, wait_job


@pytest.fixture
def daqd(tmp_path):
    d = Daqd(tmp_path, driver=SIM)
    yield d.start()
    d.close()


def words(text: str) -> str:
    return " ".join(text.split())


def next_move(d: Daqd) -> tuple[str, dict]:
    st = json.loads(d.ctl("status", "--json").stdout)["calibration_job"]
    return st["next_move"], st


def whole_hint_on_screen(d: Daqd, tmux: Tmux, width: int, timeout: float = 60.0
                         ) -> list[str]:
    """Wait until the screen holds the hint ``status --json`` reports (the same before
    and after the capture), every line shorter than the width; that screen."""
    deadline = time.monotonic() + timeout
    while True:
        before, st = next_move(d)
        screen = tmux.screen()
        after, _ = next_move(d)
        if before and before == after and words(before) in words(" ".join(screen)):
            assert all(len(line) < width for line in screen), (tmux.run(
                "display-message", "-p", "-t", "t", "#{pane_width}"), "\n".join(screen))
            names = [p["name"] for p in st["parameters"]]
            shown = [line.split()[0] for line in screen if "1-sigma" in line]
            assert shown == names, screen             # one line per fitted parameter
            assert any(line.startswith("coverage ") for line in screen), screen
            return screen
        assert time.monotonic() < deadline, (before, after, screen)
        time.sleep(0.3)


def test_the_whole_next_move_is_on_an_80x24_screen_and_on_60_columns(daqd):
    cmd = (f"{sys.executable} -m daq.cli --config {daqd.config} recalibrate --live "
           "--replaced 3 --dry-run --target-sigma 0.01 --duration 900; sleep 60")
    tmux = Tmux(80, 24, cmd)
    try:
        wait_job(daqd, ("running",))
        whole_hint_on_screen(daqd, tmux, 80)
        time.sleep(2.0)                               # a few redraws later
        screen = whole_hint_on_screen(daqd, tmux, 80)
        # redrawn in place: the block is once on the screen and once in its history
        assert sum(line.startswith("next: ") for line in screen) == 1
        assert tmux.history().count("next: ") == 1
        assert tmux.history().count("1-sigma") == len(next_move(daqd)[1]["parameters"])
        tmux.resize(60, 24)                           # SIGWINCH: the width read again
        time.sleep(1.0)
        whole_hint_on_screen(daqd, tmux, 60)
        tmux.run("send-keys", "-t", "t", "C-c")
        st = wait_job(daqd, ("cancelled",))
        deadline = time.monotonic() + 30
        while "cancelled: nothing written" not in words(" ".join(tmux.screen())):
            assert time.monotonic() < deadline, tmux.screen()
            time.sleep(0.2)
        assert st["state"] == "cancelled"
        assert all(len(line) < 60 for line in tmux.screen())
    finally:
        tmux.close()


STATUS = {"elapsed_s": 12.5, "usable_poses": 250, "kept_poses": 250, "target_sigma": 0.05,
          "coverage": 0.4, "state": "running", "phase": "running",
          "parameters": [{"name": "d01", "sigma": 0.08, "target": 0.05, "unit": "mm"},
                         {"name": "d03", "sigma": 0.04, "target": 0.05, "unit": "mm"},
                         {"name": "S3", "sigma": None, "target": 0.005, "unit": "mm/V"}],
          "next_move": "tilt 30-45 deg between actuators 1 and 2, swivel 30-90 deg "
                       "anticlockwise (seen from above)"}


@pytest.mark.parametrize("width", [100, 80, 60, 40])
def test_the_block_wraps_at_words_and_keeps_every_word(width):
    lines = screen_lines(STATUS, width)
    assert all(len(line) < width for line in lines)
    assert words(STATUS["next_move"]) in words(" ".join(lines))
    start = next(i for i, line in enumerate(lines) if line.startswith("next: "))
    assert words(" ".join(lines[start:]))[len("next: "):] == words(STATUS["next_move"])
    text = words(" ".join(lines))
    assert "d01 1-sigma 0.080 mm, target 0.050" in text
    assert "S3 1-sigma ? mm/V, target 0.0050" in text    # not yet identified
    assert re.search(r"d03 1-sigma 0\.040 mm, target 0\.050 \[#{5,20}\] ok", text), text
    assert re.search(r"d01 1-sigma 0\.080 mm, target 0\.050 \[#+\.+\] d03", text)


def test_without_a_terminal_a_line_when_something_changes_at_most_every_5_s():
    out = io.StringIO()
    log = PlainLog(out)
    assert log.show(STATUS, now=100.0)
    later = dict(STATUS, elapsed_s=13.0, usable_poses=260)        # nothing the operator acts on
    assert not log.show(later, now=100.0 + 2 * PLAIN_EVERY_S)
    moved = dict(later, next_move="keep it nearly upright (tilt under 15 deg)")
    assert not log.show(moved, now=100.0 + PLAIN_EVERY_S / 2)      # too soon
    assert log.show(moved, now=100.0 + PLAIN_EVERY_S)
    assert out.getvalue().count("\n") == 2 and "next: keep it nearly upright" in out.getvalue()


class _Sink:
    def __init__(self) -> None:
        self.records: list[dict] = []

    def publish(self, message) -> None:
        self.records.append(message.payload)


class _Owner:
    def __init__(self) -> None:
        self.recorder = _Sink()
        self.live = None


def test_the_published_elapsed_time_never_goes_backwards():
    """The decision's record carries the elapsed time of its snapshot, taken before the
    'deciding' records that went out while the fit ran (at --speed 10 seconds of them)."""
    owner = _Owner()
    job = _Job("live-test", JobRequest(), owner)  # type: ignore[arg-type]
    for elapsed, state in ((30.0, "running"), (35.0, "deciding"), (40.0, "deciding"),
                           (30.0, "accepted")):
        job._publish(Progress(timestamp_ns=0, job=job.id, state=state, elapsed_s=elapsed,
                              usable_poses=0, kept_poses=0, target_sigma=0.05))
    shown = [r["elapsed_s"] for r in owner.recorder.records]
    assert shown == [30.0, 35.0, 40.0, 40.0]
    assert job.status()["elapsed_s"] == 40.0
