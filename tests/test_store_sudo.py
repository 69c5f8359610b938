"""``sudo daqctl recalibrate`` for a daemon running as its own user (issue 11): the
version root writes is the daemon's to read, whatever root's umask; the daemon loads it
live, and ``calib rollback`` is picked up too; a member of the group reads the store.

daqd runs as a service uid through util-linux's setpriv, in directories made as
systemd's StateDirectory=/RuntimeDirectory= make them, with the unit's UMask=; daqctl
runs as root with umask 0077 (the strictest a root shell may have)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import stat
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from calib.simulate import simulate
from conftest import skip_unless_usable_by
from daq.control import request
from daq.rawfile import write_csv

DAQD = Path(sys.executable).with_name("daqd")
DAQCTL = Path(sys.executable).with_name("daqctl")
SETPRIV = shutil.which("setpriv")
SERVICE_ID, MEMBER_ID = 23466, 34577                  # uids/gids with no names


def _as(uid: int, groups: list[int], argv: list[str]) -> list[str]:
    grp = f"--groups={','.join(map(str, groups))}" if groups else "--clear-groups"
    return [SETPRIV, f"--reuid={uid}", f"--regid={uid}", grp, "--", *argv]


@pytest.mark.skipif(os.geteuid() != 0 or SETPRIV is None,
                    reason="needs root and setpriv to run daqd as a service user")
def test_sudo_recalibrate_is_loaded_by_the_daemon_and_rollback_too(model):
    skip_unless_usable_by(SERVICE_ID)
    base = Path(tempfile.mkdtemp(prefix="dqsudo", dir="/tmp"))
    proc = None
    try:
        base.chmod(0o755)
        state, run = base / "state", base / "run"
        for d in (state, run):
            d.mkdir(mode=0o750)
            os.chown(d, SERVICE_ID, SERVICE_ID)
        cfg = base / "daqd.toml"
        cfg.write_text(f'[driver]\nname = "sim"\n[paths]\nstate_dir = "{state}"\n'
                       f'runtime_dir = "{run}"\n')
        cfg.chmod(0o644)
        for i, truth in enumerate(({}, {"d03": 97.8})):
            s = simulate(model, 60.0, seed=61 + i, truth=truth)
            write_csv(base / f"s{i + 1}.csv", s.t_s, s.counts)
        env = {k: v for k, v in os.environ.items()
               if k not in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "DAQD_CONFIG", "JOURNAL_STREAM")}
        proc = subprocess.Popen(_as(SERVICE_ID, [], [str(DAQD), "--config", str(cfg)]),
                                env=env, cwd=base, stdin=subprocess.DEVNULL,
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                preexec_fn=lambda: os.umask(0o027))
        sock = run / "daqd.sock"
        deadline = time.monotonic() + 60
        while not sock.exists():
            assert proc.poll() is None and time.monotonic() < deadline, "daqd did not start"
            time.sleep(0.1)

        def sudo(*args: str) -> subprocess.CompletedProcess:
            return subprocess.run([str(DAQCTL), "--config", str(cfg), *args], env=dict(
                env, SUDO_USER="alice"), capture_output=True, text=True, timeout=120,
                preexec_fn=lambda: os.umask(0o077))

        for i in (1, 2):
            r = sudo("recalibrate", "--from", str(base / f"s{i}.csv"))
            assert r.returncode == 0, r.stderr
            assert f"the running daemon was told to reload: v{i} in force" in r.stdout
            assert request(sock, "status")["calibration"]["version"] == i
        cal = state / "calibrations"
        for p in (cal, cal / "v0001.json", cal / "v0002.json", cal / "active"):
            st = p.stat()
            assert (st.st_uid, st.st_gid) == (SERVICE_ID, SERVICE_ID), p
        assert stat.S_IMODE((cal / "v0002.json").stat().st_mode) == 0o600   # root's umask
        doc = json.loads((cal / "v0002.json").read_text())
        assert doc["user"] == "root (sudo by alice)" and doc["previous"] == 1

        r = sudo("calib", "rollback")
        assert r.returncode == 0 and "the running daemon was told to reload: v1 in force" \
            in r.stdout, r.stderr
        assert request(sock, "status")["calibration"] == {
            "version": 1, "label": "v1", "source": str(cal / "v0001.json"), "problem": None}

        proc.send_signal(signal.SIGTERM)
        assert proc.wait(60) == 0, proc.stderr.read().decode() if proc.stderr else ""
    finally:
        if proc is not None and proc.poll() is None:
            proc.kill()
            proc.wait()
        shutil.rmtree(base, ignore_errors=True)


@pytest.mark.skipif(os.geteuid() != 0 or SETPRIV is None,
                    reason="needs root and setpriv to read the store as a group member")
def test_a_member_of_the_group_reads_a_store_written_under_umask_0027(model):
    skip_unless_usable_by(MEMBER_ID)
    base = Path(tempfile.mkdtemp(prefix="dqgrp", dir="/tmp"))
    try:
        base.chmod(0o755)
        state = base / "state"
        state.mkdir(mode=0o750)
        os.chown(state, SERVICE_ID, SERVICE_ID)
        s = simulate(model, 40.0, seed=63)
        write_csv(base / "s.csv", s.t_s, s.counts)
        (base / "s.csv").chmod(0o644)
        make = subprocess.run(_as(SERVICE_ID, [], [str(DAQCTL), "recalibrate", "--from",
                                                   str(base / "s.csv"), "--state-dir",
                                                   str(state)]),
                              capture_output=True, text=True, timeout=120, cwd="/",
                              preexec_fn=lambda: os.umask(0o027))
        assert make.returncode == 0, make.stderr
        assert stat.S_IMODE((state / "calibrations" / "v0001.json").stat().st_mode) == 0o640
        for args in (["calib", "list"], ["calib", "show", "v1", "--json"]):
            r = subprocess.run(_as(MEMBER_ID, [SERVICE_ID], [str(DAQCTL), *args, "--state-dir",
                                                             str(state)]),
                               capture_output=True, text=True, timeout=60, cwd="/")
            assert r.returncode == 0, (args, r.stderr)
        r = subprocess.run(_as(MEMBER_ID, [], [str(DAQCTL), "calib", "list", "--state-dir",
                                               str(state)]),
                           capture_output=True, text=True, timeout=60, cwd="/")
        assert r.returncode == 1 and "ermission denied" in r.stderr
    finally:
        shutil.rmtree(base, ignore_errors=True)


@pytest.mark.skipif(os.geteuid() != 0 or SETPRIV is None,
                    reason="needs root and setpriv to decide as root in a service user's store")
def test_sudo_decisions_on_proposals_are_the_daemons_to_read(model):
    """Issue 20: root's ``calib reject``/``accept`` in daqd's store leave ``proposals`` the
    daemon's (owner, group), whatever root's umask; a member of the group lists the
    statuses and is refused a decision in one line."""
    skip_unless_usable_by(SERVICE_ID)
    skip_unless_usable_by(MEMBER_ID)
    base = Path(tempfile.mkdtemp(prefix="dqprop", dir="/tmp"))
    try:
        base.chmod(0o755)
        state = base / "state"
        state.mkdir(mode=0o750)
        os.chown(state, SERVICE_ID, SERVICE_ID)
        tests = Path(__file__).resolve().parent
        make = ("import sys; sys.path.insert(0, sys.argv[1]); from support import "
                "write_proposal; from calib.model import default_model; from calib.store "
                "import CalibrationStore; s = CalibrationStore(sys.argv[2]); "
                "s.write(parameters=default_model().as_dict(), std={}, identified=[]); "
                "write_proposal(s, 'd02'); write_proposal(s, 'd03'); write_proposal(s, 'S1')")
        r = subprocess.run(_as(SERVICE_ID, [], [sys.executable, "-c", make, str(tests),
                                                str(state)]),
                           capture_output=True, text=True, timeout=120, cwd="/",
                           preexec_fn=lambda: os.umask(0o027))
        assert r.returncode == 0, r.stderr

        def ctl(who: list[str], mask: int, *args: str) -> subprocess.CompletedProcess:
            return subprocess.run([*who, str(DAQCTL), "calib", *args, "--state-dir",
                                   str(state)], capture_output=True, text=True, timeout=60,
                                  cwd="/", env=dict(os.environ, SUDO_USER="alice"),
                                  preexec_fn=lambda: os.umask(mask))

        r = ctl([], 0o077, "reject", "2", "--reason", "checked the mount")
        assert r.returncode == 0, r.stderr
        decided = state / "calibrations" / "proposals"
        st = decided.stat()
        assert (st.st_uid, st.st_gid, stat.S_IMODE(st.st_mode)) == (
            SERVICE_ID, SERVICE_ID, 0o600)                     # root's umask, daqd's file
        member = _as(MEMBER_ID, [SERVICE_ID], [])
        r = ctl(member, 0o027, "reject", "3")                  # may not decide
        assert r.returncode == 1 and r.stderr.count("\n") == 1
        assert "Permission denied" in r.stderr and "proposals" in r.stderr
        r = ctl(_as(SERVICE_ID, [], []), 0o027, "accept", "3")  # daqd reads and writes it
        assert r.returncode == 0, r.stderr
        doc = json.loads(decided.read_text())
        assert doc["decisions"]["2"]["by"] == "root (sudo by alice)"
        assert doc["decisions"]["3"]["decision"] == "accepted"
        assert stat.S_IMODE(decided.stat().st_mode) == 0o640   # the unit's UMask now
        r = ctl(member, 0o027, "list", "--json")
        assert r.returncode == 0, r.stderr
        assert [v["status"] for v in json.loads(r.stdout)["versions"]] == [
            "inactive", "rejected", "active", "superseded"]
        r = ctl(member, 0o027, "reject", "4")
        assert r.returncode == 1 and r.stderr.count("\n") == 1
        assert "v4 is not an open proposal (superseded: proposed against v1" in r.stderr
    finally:
        shutil.rmtree(base, ignore_errors=True)
