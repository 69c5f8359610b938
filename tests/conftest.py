"""Shared fixtures: the blueprint model, the Table 1 truth, a hermetic daqctl."""

from __future__ import annotations

import pytest

from calib.model import ShoulderModel, default_model
from calib.simulate import TABLE1_TRUTH


@pytest.fixture(scope="session")
def model() -> ShoulderModel:
    return default_model()


@pytest.fixture(scope="session")
def table1_model(model: ShoulderModel) -> ShoulderModel:
    return model.with_values(TABLE1_TRUTH)


@pytest.fixture
def no_system_config(monkeypatch, tmp_path):
    """Hermetic: no /etc/daqd/daqd.toml or $DAQD_CONFIG of the machine running the tests."""
    monkeypatch.delenv("DAQD_CONFIG", raising=False)
    monkeypatch.setattr("daq.config.DEFAULT_CONFIG", tmp_path / "no-system-config.toml")


def run_daqctl(capsys, *argv) -> tuple[int, str, str]:
    """Run ``daqctl`` in-process: (exit code, stdout, stderr)."""
    from daq.cli.main import main
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def assert_close_ends_blocked_read(drv) -> None:
    """The daemon stops a driver by closing it while its loop waits in ``read(None)``:
    the read must return None at once, not hang."""
    import threading
    result = []
    t = threading.Thread(target=lambda: result.append(drv.read(None)), daemon=True)
    t.start()
    t.join(0.3)
    assert t.is_alive()
    drv.close()
    t.join(5)
    assert not t.is_alive() and result == [None]


def skip_unless_usable_by(uid: int) -> None:
    """Skip, naming why, when this checkout and its venv cannot be read by ``uid`` (a
    clone inside a 0700 directory): tests that run daqd or daqctl as a service user or a
    group member need the code readable by them, as an install in /opt/daqd is."""
    import shutil
    import subprocess
    import sys
    from pathlib import Path

    setpriv = shutil.which("setpriv")
    if setpriv is None:
        pytest.skip("needs setpriv to run as another user")
    daqctl = Path(sys.executable).with_name("daqctl")
    probe = subprocess.run([setpriv, f"--reuid={uid}", f"--regid={uid}", "--clear-groups",
                            "--", str(daqctl), "--version"],
                           capture_output=True, text=True, timeout=60, cwd="/")
    if probe.returncode != 0:
        pytest.skip(f"the test environment is not usable by other users: {probe.stderr[-200:]}")


@pytest.fixture
def daqd(tmp_path):
    """A daqd on the sim driver in ``tmp_path`` (not started), killed at the end."""
    from daq.harness import Daqd
    d = Daqd(tmp_path)
    yield d
    d.close()
