"""recalibrate against a real running daqd: record, fit from ``latest``, the daemon reloads.

The daemon runs as its own process on the simulated board (200 Hz, so that a few
seconds give enough samples); ``daqctl --config`` finds its state directory and its
control socket from the same configuration file.
"""

from __future__ import annotations

import time

import pytest

from daq.cli.main import main
from daq.control import ControlError, request
from daq.harness import Daqd

pytestmark = pytest.mark.slow

CONFIG = """\
[driver]
name = "sim"
seed = 5
rate_hz = 200
[driver.truth]
d02 = 95.9

[paths]
state_dir = "state"
runtime_dir = "run"
"""


def _wait(pred, timeout: float, what: str):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            value = pred()
            if value:
                return value
        except ControlError:
            pass
        time.sleep(0.2)
    raise AssertionError(f"timed out waiting for {what}")


@pytest.fixture
def daemon(tmp_path):
    with Daqd(tmp_path, text=CONFIG).start() as d:
        yield d.config, d.socket


def test_recalibrate_from_the_latest_session_and_the_daemon_applies_it(daemon, capsys):
    cfg, sock = daemon
    assert request(sock, "status")["calibration"]["version"] is None
    request(sock, "record_start", name="recal", duration_s=8.0)
    _wait(lambda: not request(sock, "status")["recording"]["recording"], 60.0,
          "the recording to end")
    # d02 moved: with its gain given (the simulated LVDT keeps the model's), eight seconds
    # of motion determine the offsets; without, its gain would be fitted too
    code = main(["--config", str(cfg), "recalibrate", "--from", "latest", "--gains", "S2=3.75"])
    out, err = capsys.readouterr()
    assert code == 0, err
    assert "the running daemon was told to reload" in out
    d02 = next(float(ln.split()[3]) for ln in out.splitlines() if ln.strip().startswith("d02"))
    assert abs(d02 - 95.9) < 0.3
    # the daemon swaps calibrations between two samples: in force from the next one
    status = _wait(lambda: (st := request(sock, "status"))["calibration"]["version"] == 1
                   and st, 30.0, "the daemon to apply v1")
    assert status["calibration"]["source"].endswith("v0001.json")
