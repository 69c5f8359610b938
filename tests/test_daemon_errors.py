"""daqd's errors: an expected failure is one line with its exit code and leaves nothing
behind; a bug keeps its traceback (issue 14: one exception base in daq/)."""

from __future__ import annotations

import logging
import subprocess
import sys
import time
import traceback
from pathlib import Path

import pytest

from calib.model import default_model
from daq.daemon.acquisition import AcquisitionLoop
from daq.config import ConfigError
from daq.control import ControlError
from daq.daemon.daqd import EXIT_CONFIG, EXIT_SOFTWARE, StartupError
from daq.errors import CliError, DaqError
from daq.daemon.calibration_in_force import ActiveCalibration, CalibrationSwitch
from daq.rawfile import RawFileError
from daq.daemon.recorder import RecordError
from daq.session import SessionError
from drivers.sim import SimDriver


def write_config(work: Path, driver: str = 'name = "sim"', extra: str = "") -> Path:
    cfg = work / "daqd.toml"
    cfg.write_text(f"[driver]\n{driver}\n\n[paths]\nstate_dir = \"state\"\n"
                   f"runtime_dir = \"run\"\n\n{extra}", encoding="utf-8")
    return cfg


def test_every_daq_error_has_the_one_base():
    for cls in (CliError, ConfigError, ControlError, StartupError, RawFileError, RecordError,
                SessionError):
        assert issubclass(cls, DaqError), cls
    assert issubclass(ConfigError, ValueError) and issubclass(RawFileError, ValueError)


@pytest.mark.parametrize("driver, extra, needle", [
    ('name = "no-such-driver"', "", "no-such-driver"),
    ('name = "sim"\nbaud = 9600', "", "driver.baud"),
    ('name = "sim"', '[robot]\nmodel = "missing-model.toml"\n', "robot.model"),
    ('name = "sim"', '[robot]\nmodel = "bad-model.toml"\n', "robot.model"),
    ('name = "sim"', "[session]\nchunk_seconds = 0\n", "session.chunk_seconds"),
])
def test_a_bad_configuration_exits_78_in_one_line_and_creates_nothing(tmp_path, driver, extra,
                                                                       needle):
    (tmp_path / "bad-model.toml").write_text("[geometry]\nnot_a_key = 1\n")
    cfg = write_config(tmp_path, driver, extra)
    r = subprocess.run([sys.executable, "-m", "daq.daemon", "--config", str(cfg)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == EXIT_CONFIG, r.stderr
    assert needle in r.stderr and str(cfg) in r.stderr
    assert "Traceback" not in r.stderr
    assert len([ln for ln in r.stderr.splitlines() if " ERROR " in ln]) == 1, r.stderr
    assert not (tmp_path / "state").exists() and not (tmp_path / "run").exists()


def run_daqd(cfg: Path, inject: str = "") -> subprocess.CompletedProcess:
    """daqd in a process of its own, after ``inject`` (Python run first: the fault)."""
    code = f"import sys, daq.daemon.daqd\n{inject}\nsys.exit(daq.daemon.daqd.main(['--config', {str(cfg)!r}]))"
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=60)


def test_a_bug_at_start_keeps_its_traceback_and_exits_70(tmp_path):
    bug = ("def broken(*args):\n    return {}['no such key']\n"
           "daq.daemon.daqd.load_active_calibration = broken")
    r = run_daqd(write_config(tmp_path), bug)
    assert r.returncode == EXIT_SOFTWARE == 70, r.stderr
    assert "internal error" in r.stderr and "Traceback" in r.stderr and "KeyError" in r.stderr
    assert "in broken" in r.stderr                 # where it happened, not just what
    assert "cannot start" not in r.stderr


class BuggyDriver(SimDriver):
    """The sim driver with a programming error in its third read (a plugin's bug)."""

    reads = 0

    def read(self, timeout=None):
        self.reads += 1
        if self.reads == 3:
            return None + 1                        # TypeError, as a bug would raise
        return super().read(timeout)


def test_a_bug_in_the_acquisition_loop_is_logged_with_its_traceback_and_the_loop_goes_on(
        caplog):
    drv = BuggyDriver.from_config({"seed": 1})
    loop = AcquisitionLoop(drv, CalibrationSwitch(
        ActiveCalibration(default_model(), None, "{}", "blueprint")), read_timeout=0.05)
    with caplog.at_level(logging.DEBUG, logger="daq.acquisition"):
        loop.start()
        time.sleep(0.6)
        loop.stop()
        drv.close()
    bug = [r for r in caplog.records if r.exc_info and r.levelno >= logging.ERROR]
    assert len(bug) == 1 and bug[0].exc_info[0] is TypeError
    assert "in read" in "".join(traceback.format_exception(*bug[0].exc_info))
    assert loop.errors == 1 and drv.reads > 3       # and it went on reading
