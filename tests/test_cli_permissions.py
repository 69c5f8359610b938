"""daqctl run by a user who may not read the daemon's files: one line naming the path, exit 1.

The directories are made unreadable for real (mode bits); as root, which mode bits do
not stop, daqctl runs as an unprivileged uid through util-linux's setpriv.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

DAQCTL = Path(sys.executable).with_name("daqctl")
OUTSIDER_ID = 45679                                  # a uid/gid with no name
SETPRIV = shutil.which("setpriv")


def _argv(args: list[str]) -> list[str]:
    argv = [str(DAQCTL), *args]
    if os.geteuid() == 0:
        return [SETPRIV, f"--reuid={OUTSIDER_ID}", f"--regid={OUTSIDER_ID}", "--clear-groups",
                "--", *argv]
    return argv


def daqctl(*args: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "DAQD_CONFIG"}
    return subprocess.run(_argv(list(args)), env=env, capture_output=True, text=True,
                          timeout=60, cwd="/")


@pytest.fixture
def base():
    if os.geteuid() == 0 and SETPRIV is None:
        pytest.skip("as root, needs setpriv to run daqctl as another user")
    probe = daqctl("--version")
    if probe.returncode != 0:
        pytest.skip(f"the test environment is not usable by other users: {probe.stderr[-200:]}")
    d = Path(tempfile.mkdtemp(prefix="dqperm", dir="/tmp"))
    d.chmod(0o755)
    yield d
    for p in d.rglob("*"):
        if p.is_dir():
            p.chmod(0o700)
    shutil.rmtree(d, ignore_errors=True)


def one_line_naming(result: subprocess.CompletedProcess, path: Path) -> str:
    assert result.returncode == 1, (result.returncode, result.stderr)
    assert result.stdout == ""
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr              # no traceback
    assert lines[0].startswith("daqctl: ") and str(path) in lines[0], lines[0]
    assert "Traceback" not in result.stderr
    return lines[0]


def test_sessions_commands_on_an_unreadable_state_dir(base):
    state = base / "state"
    sessions = state / "sessions"
    sessions.mkdir(parents=True)
    (sessions / "20260101T000000Z.json").write_text("{}")
    sessions.chmod(0o700 if os.geteuid() == 0 else 0o000)   # root owns it; others: nothing
    for args in (["sessions", "list"], ["sessions", "list", "--json"],
                 ["sessions", "info", "latest"], ["sessions", "export", "latest", "--csv"]):
        line = one_line_naming(daqctl(*args, "--state-dir", str(state)), sessions)
        assert "ermission denied" in line, (args, line)
    f = sessions / "20260101T000000Z.mcap"
    line = one_line_naming(daqctl("sessions", "recover", str(f)), f)
    assert "ermission denied" in line, line


def test_daemon_commands_on_an_unreachable_socket_or_config(base):
    run = base / "run"
    run.mkdir()
    run.chmod(0o700 if os.geteuid() == 0 else 0o000)
    cfg = base / "daqd.toml"
    cfg.write_text(f'[paths]\nstate_dir = "{base / "state"}"\nruntime_dir = "{run}"\n')
    cfg.chmod(0o644)
    for args in (["status"], ["record", "start"], ["record", "stop"], ["reload"],
                 ["tail", "--count", "1"]):
        line = one_line_naming(daqctl("--config", str(cfg), *args), run / "daqd.sock")
        assert "permission denied" in line.lower(), (args, line)
    cfg.chmod(0o600 if os.geteuid() == 0 else 0o000)
    for args in (["status"], ["sessions", "list"]):
        one_line_naming(daqctl("--config", str(cfg), *args), cfg)
