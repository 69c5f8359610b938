"""Playing systemd for a real ``daqd``: notify socket, watchdog, SIGHUP, SIGTERM.

Each test binds an AF_UNIX datagram socket as systemd does for a ``Type=notify``
service, starts the installed ``daqd`` console script on the sim driver with
``NOTIFY_SOCKET`` and ``WATCHDOG_USEC`` set, and talks to it the way systemd and
``daqctl`` would: datagrams in, signals and control-socket requests out. Sessions
are read back with mcap's ``SeekingReader``, which needs the summary a clean stop
writes. As root, one test also runs daqd as a service uid and daqctl as a member of
its group and as an outsider.
"""

from __future__ import annotations

import json
import os
import re
import resource
import shutil
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

from conftest import skip_unless_usable_by
from mcap.reader import make_reader

DAQD = Path(sys.executable).with_name("daqd")
WATCHDOG_USEC = 4_000_000                       # 4 s: pings due at least every 2 s


@dataclass
class Datagram:
    t: float            # time.monotonic() on arrival
    pid: int            # sender's pid from SCM_CREDENTIALS
    fields: dict[str, str]


class NotifySocket:
    """The receiving end of sd_notify, with the sender's credentials like systemd's."""

    def __init__(self, directory: Path) -> None:
        self.path = str(directory / "notify")
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(self.path)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_PASSCRED, 1)
        self.log: list[Datagram] = []

    def receive(self, timeout: float) -> Datagram | None:
        if timeout <= 0:
            return None
        self.sock.settimeout(timeout)
        try:
            data, anc, _, _ = self.sock.recvmsg(4096, socket.CMSG_SPACE(12))
        except TimeoutError:
            return None
        pid = -1
        for level, kind, payload in anc:
            if level == socket.SOL_SOCKET and kind == socket.SCM_CREDENTIALS:
                pid, _, _ = struct.unpack("iII", payload[:12])
        fields = dict(line.split("=", 1) for line in data.decode().split("\n") if line)
        d = Datagram(time.monotonic(), pid, fields)
        self.log.append(d)
        return d

    def wait_for(self, key: str, timeout: float = 30.0) -> Datagram:
        deadline = time.monotonic() + timeout
        while (left := deadline - time.monotonic()) > 0:
            d = self.receive(left)
            if d is not None and key in d.fields:
                return d
        raise AssertionError(f"no {key} within {timeout} s; got {[d.fields for d in self.log]}")

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def short_dir():
    """A directory with a short path: AF_UNIX addresses are limited to 107 bytes."""
    with tempfile.TemporaryDirectory(prefix="dq", dir="/tmp") as d:
        yield Path(d)


@pytest.fixture
def notify(short_dir):
    n = NotifySocket(short_dir)
    yield n
    n.close()


def write_config(tmp_path: Path, runtime_dir: Path, extra: str = "", operator: str = "ci") -> Path:
    cfg = tmp_path / "daqd.toml"
    cfg.write_text(f"""
[driver]
name = "sim"
seed = 7
{extra}

[paths]
state_dir = "{tmp_path / 'state'}"
runtime_dir = "{runtime_dir}"

[robot]
id = "test-shoulder"
operator = "{operator}"
""")
    return cfg


def no_core_dumps() -> None:
    resource.setrlimit(resource.RLIMIT_CORE, (0, 0))


def start_daqd(cfg: Path, notify: NotifySocket, tmp_path: Path,
               stderr_name: str = "daqd.stderr") -> subprocess.Popen:
    """daqd as systemd starts it: notify socket, watchdog, stderr a journal stream
    (``JOURNAL_STREAM`` names the file it writes to, as journald names its socket)."""
    assert DAQD.exists(), f"{DAQD}: the project is not installed in this environment"
    env = {k: v for k, v in os.environ.items() if k != "DAQD_CONFIG"}
    err = open(tmp_path / stderr_name, "wb")
    st = os.fstat(err.fileno())
    env.update(NOTIFY_SOCKET=notify.path, WATCHDOG_USEC=str(WATCHDOG_USEC),
               JOURNAL_STREAM=f"{st.st_dev}:{st.st_ino}")
    try:
        return subprocess.Popen([str(DAQD), "--config", str(cfg)], env=env, cwd=tmp_path,
                                stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                stderr=err, preexec_fn=no_core_dumps)
    finally:
        err.close()


def stderr_of(tmp_path: Path, name: str = "daqd.stderr") -> str:
    return (tmp_path / name).read_text(errors="replace")


def control(sock_path: Path, cmd: str, **args) -> dict:
    """One request over the control socket's JSON-lines protocol."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(10)
        s.connect(str(sock_path))
        s.sendall(json.dumps({"cmd": cmd, **args}).encode() + b"\n")
        buf = b""
        while not buf.endswith(b"\n"):
            chunk = s.recv(65536)
            assert chunk, "daqd closed the control connection"
            buf += chunk
    reply = json.loads(buf)
    assert reply["ok"], reply
    return reply["result"]


@pytest.fixture
def stop_at_end():
    procs: list[subprocess.Popen] = []
    yield procs.append
    for p in procs:
        if p.poll() is None:
            p.kill()
            p.wait(10)


def test_ready_after_driver_open_watchdog_from_the_loop_until_it_hangs(
        tmp_path, short_dir, notify, stop_at_end):
    run = short_dir / "run"
    cfg = write_config(tmp_path, run, extra="[driver.faults]\nhang_after_s = 5.0")
    proc = start_daqd(cfg, notify, tmp_path)
    stop_at_end(proc)

    ready = notify.wait_for("READY")
    # the driver was open (and logged so) before READY=1 was sent, from the main process
    assert "driver open: sim" in stderr_of(tmp_path)
    assert ready.pid == proc.pid
    assert "Hz" in ready.fields["STATUS"] and "dropped" in ready.fields["STATUS"]
    assert control(run / "daqd.sock", "status")["samples"] >= 1
    session = control(run / "daqd.sock", "record_start", name="hung")

    # pings from the acquisition loop until the sim driver's read blocks for good
    # (STATUS= keeps coming from the main thread; a whole period without WATCHDOG=1 is
    # what makes systemd act)
    pings: list[Datagram] = []
    silence = WATCHDOG_USEC / 1e6
    deadline = time.monotonic() + 60
    last = ready.t
    while time.monotonic() < deadline and time.monotonic() - last < silence:
        d = notify.receive(timeout=max(0.0, last + silence - time.monotonic()))
        if d is not None and "WATCHDOG" in d.fields:
            assert d.fields["WATCHDOG"] == "1" and d.pid == proc.pid
            pings.append(d)
            last = d.t
    assert time.monotonic() < deadline, "the pings never stopped"
    assert proc.poll() is None, "daqd died instead of hanging:\n" + stderr_of(tmp_path)
    assert "hang_after_s" in stderr_of(tmp_path)
    times = [ready.t] + [p.t for p in pings]
    gaps = [b - a for a, b in zip(times, times[1:])]
    assert len(pings) >= 3, f"only {len(pings)} pings in about 5 s"
    print(f"watchdog: {len(pings)} pings, largest gap {max(gaps):.3f} s")
    assert max(gaps) <= WATCHDOG_USEC / 2e6, f"watchdog gaps {gaps}"

    # STATUS= updates came meanwhile, from the main process, with the recording state
    updates = [d for d in notify.log if d.t > ready.t and "STATUS" in d.fields]
    assert any("recording" in d.fields["STATUS"] and "Hz" in d.fields["STATUS"]
               for d in updates), [d.fields for d in updates]
    assert all(d.pid == proc.pid for d in updates)

    written = control(run / "daqd.sock", "status")["recording"]["samples"]
    # faulthandler walks every thread's frames without locking: a control thread still
    # closing the connection of that last request can crash the dump (SIGSEGV instead
    # of SIGABRT, seen once in CI). In the field a request at that very moment would
    # make the dump partial; systemd restarts daqd all the same (Restart=on-failure).
    time.sleep(0.5)

    # systemd's WatchdogSignal (SIGABRT) ends it, and Restart=on-failure starts it anew:
    # the session the hang left open is recovered, at most 1 s of it lost
    assert unit_value("WatchdogSignal") == "SIGABRT"
    proc.send_signal(signal.SIGABRT)
    assert proc.wait(15) == -signal.SIGABRT
    # faulthandler put every thread's stack in the journal: the hung read is named
    dump = stderr_of(tmp_path)
    assert "Fatal Python error: Aborted" in dump, dump[-2000:]
    threads = dump.split("Fatal Python error: Aborted", 1)[1].split("\n\n")
    stuck = [t for t in threads if "_run" in t and "acquisition.py" in t]
    assert len(stuck) == 1, dump[-3000:]
    assert re.search(r'drivers/sim\.py", line \d+ in _read_internal', stuck[0]), stuck[0]
    assert re.search(r'drivers/base\.py", line \d+ in read', stuck[0]), stuck[0]
    assert re.search(r"(Current thread|Thread) 0x[0-9a-f]+", stuck[0]), stuck[0]
    again = start_daqd(cfg, notify, tmp_path, "restarted.stderr")
    stop_at_end(again)
    notify.wait_for("READY")
    again.send_signal(signal.SIGTERM)
    assert again.wait(60) == 0
    assert "recovered session" in stderr_of(tmp_path, "restarted.stderr")
    seqs, _, _ = read_session(Path(session["files"][0]))
    print(f"hung session: {written} samples written, {len(seqs)} recovered")
    assert written - 20 <= len(seqs) <= written, (len(seqs), written)
    assert all((b - a) % 65536 == 1 for a, b in zip(seqs, seqs[1:]))


def test_no_ready_and_no_restart_for_a_driver_configuration_error(tmp_path, short_dir, notify,
                                                                   stop_at_end):
    cfg = write_config(tmp_path, short_dir / "run", extra="[driver.faults]\ndead_channel = 9")
    proc = start_daqd(cfg, notify, tmp_path)
    stop_at_end(proc)
    # EX_CONFIG, which the unit's RestartPreventExitStatus= keeps systemd from restarting
    assert proc.wait(60) == 78 == int(unit_value("RestartPreventExitStatus"))
    assert not any("READY" in d.fields for d in iter(lambda: notify.receive(0.1), None))
    err = stderr_of(tmp_path).strip().splitlines()
    assert any("driver.faults.dead_channel" in line for line in err), err


def test_no_ready_when_the_driver_cannot_open(tmp_path, short_dir, notify, stop_at_end):
    port = tmp_path / "ttyUSB-not-plugged-in"
    cfg = write_config(tmp_path, short_dir / "run")
    cfg.write_text(cfg.read_text().replace('name = "sim"\nseed = 7',
                                           f'name = "serial"\nport = "{port}"'))
    proc = start_daqd(cfg, notify, tmp_path)
    stop_at_end(proc)
    code = proc.wait(60)
    assert code == 69, code                  # not 78: Restart=on-failure retries it
    assert str(code) not in unit_value("RestartPreventExitStatus").split()
    assert not any("READY" in d.fields for d in iter(lambda: notify.receive(0.1), None))
    err = stderr_of(tmp_path).strip().splitlines()
    assert any(str(port) in line for line in err), err


def test_no_ready_while_no_sample_arrives_and_sigterm_still_stops(
        tmp_path, short_dir, notify, stop_at_end):
    # a loop stuck before its first sample never reports ready: TimeoutStartSec= is what
    # catches it, and the SIGTERM systemd then sends ends it cleanly
    cfg = write_config(tmp_path, short_dir / "run", extra="[driver.faults]\nhang_after_s = 0")
    proc = start_daqd(cfg, notify, tmp_path)
    stop_at_end(proc)
    deadline = time.monotonic() + 60
    while "hang_after_s" not in stderr_of(tmp_path):
        assert proc.poll() is None and time.monotonic() < deadline, stderr_of(tmp_path)
        time.sleep(0.1)
    time.sleep(1.0)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(60) == 0, stderr_of(tmp_path)
    assert not any("READY" in d.fields for d in [*notify.log, *iter(lambda: notify.receive(0.1),
                                                                    None)])


def read_session(path: Path):
    """(raw seqs, raw log times, /daq/log entries) from a complete MCAP file."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None, f"{path}: no summary"
        seqs, times, logs = [], [], []
        for _, channel, message in reader.iter_messages(topics=["/lvdt/raw", "/daq/log"]):
            body = json.loads(message.data)
            if channel.topic == "/lvdt/raw":
                seqs.append(body["seq"])
                times.append(message.log_time)
            else:
                logs.append((message.log_time, body["message"]))
    return seqs, times, logs


def test_sighup_reloads_without_dropping_and_sigterm_finalises(
        tmp_path, short_dir, notify, stop_at_end):
    run = short_dir / "run"
    cfg = write_config(tmp_path, run)
    proc = start_daqd(cfg, notify, tmp_path)
    stop_at_end(proc)
    notify.wait_for("READY")
    started = control(run / "daqd.sock", "record_start", name="service-test")
    time.sleep(1.5)

    write_config(tmp_path, run, operator="after-reload")      # what SIGHUP must pick up
    proc.send_signal(signal.SIGHUP)
    reloading = notify.wait_for("RELOADING", timeout=10)
    assert int(reloading.fields["MONOTONIC_USEC"]) > 0
    notify.wait_for("READY", timeout=10)                      # reload finished
    assert control(run / "daqd.sock", "status")["recording"]["recording"]
    time.sleep(1.5)

    proc.send_signal(signal.SIGTERM)
    notify.wait_for("STOPPING", timeout=10)
    assert proc.wait(60) == 0, stderr_of(tmp_path)

    files = [Path(p) for p in started["files"]]
    assert len(files) == 1 and files[0].is_file()
    seqs, times, logs = read_session(files[0])
    assert len(seqs) >= 40, f"{len(seqs)} samples in about 3 s at 20 Hz"
    assert all((b - a) % 65536 == 1 for a, b in zip(seqs, seqs[1:])), "seq not contiguous"
    reloaded = [t for t, text in logs if "configuration reloaded" in text]
    assert len(reloaded) == 1, logs
    assert times[0] < reloaded[0] < times[-1], "the reload happened inside the recording"
    assert not list(files[0].parent.glob("*.mcap.*")), "left a file to recover"

    # every log line went to the "journal" with a priority prefix, one event per line
    lines = stderr_of(tmp_path).splitlines()
    assert lines and all(re.match(r"<[0-7]>\S", line) for line in lines), lines
    assert any(re.match(r"<6>\S+: configuration reloaded$", line) for line in lines), lines


SERVICE_ID, MEMBER_ID, OUTSIDER_ID = 23456, 34567, 45678     # uids/gids with no names
SETPRIV = shutil.which("setpriv")


def as_user(uid: int, groups: list[int], argv: list[str]) -> list[str]:
    """``argv`` run as ``uid`` (primary group the same number) with exactly ``groups``,
    through util-linux's setpriv, as User=/Group=/SupplementaryGroups= or a login would."""
    grp = f"--groups={','.join(map(str, groups))}" if groups else "--clear-groups"
    return [SETPRIV, f"--reuid={uid}", f"--regid={uid}", grp, "--", *argv]


def unit_value(key: str) -> str:
    unit = Path(__file__).resolve().parents[1] / "systemd" / "daqd.service"
    (value,) = re.findall(rf"^{key}=(.*)$", unit.read_text(), re.M)
    return value


@pytest.mark.skipif(os.geteuid() != 0 or SETPRIV is None,
                    reason="needs root and setpriv to run daqd as a service user and daqctl "
                    "as other users, as systemd and a login would")
def test_daqctl_works_for_members_of_the_service_group_only(stop_at_end):
    skip_unless_usable_by(OUTSIDER_ID)
    base = Path(tempfile.mkdtemp(prefix="dq", dir="/tmp"))
    try:
        base.chmod(0o755)
        state, run = base / "state", base / "run"
        # what StateDirectory=/RuntimeDirectory= create: owned by the service, their modes
        for d, mode in ((state, unit_value("StateDirectoryMode")),
                        (run, unit_value("RuntimeDirectoryMode"))):
            d.mkdir()
            os.chown(d, SERVICE_ID, SERVICE_ID)
            d.chmod(int(mode, 8))
        cfg = base / "daqd.toml"
        cfg.write_text(f'[driver]\nname = "sim"\n[paths]\nstate_dir = "{state}"\n'
                       f'runtime_dir = "{run}"\n')
        cfg.chmod(0o644)
        env = {k: v for k, v in os.environ.items()
               if k not in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "DAQD_CONFIG", "JOURNAL_STREAM")}
        umask = int(unit_value("UMask"), 8)
        proc = subprocess.Popen(
            as_user(SERVICE_ID, [], [str(DAQD), "--config", str(cfg)]), env=env, cwd=base,
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
            preexec_fn=lambda: os.umask(umask))
        stop_at_end(proc)
        deadline = time.monotonic() + 60
        while not (run / "daqd.sock").exists() and proc.poll() is None:
            assert time.monotonic() < deadline, "no control socket"
            time.sleep(0.1)

        daqctl = DAQD.with_name("daqctl")

        def run_as(uid: int, groups: list[int], *args: str) -> subprocess.CompletedProcess:
            return subprocess.run(as_user(uid, groups, [str(daqctl), "--config", str(cfg), *args]),
                                  env=env, capture_output=True, text=True, timeout=60)

        member = [SERVICE_ID]                           # usermod -a -G daqd alice
        st = run_as(MEMBER_ID, member, "status", "--json")
        assert st.returncode == 0, st.stderr
        assert json.loads(st.stdout)["pid"] == proc.pid
        rec = run_as(MEMBER_ID, member, "record", "start", "--name", "by-a-member",
                     "--duration", "1", "--json")
        assert rec.returncode == 0, rec.stderr
        session = Path(json.loads(rec.stdout)["files"][0])
        deadline = time.monotonic() + 30                 # --duration 1 ends it by itself
        while json.loads(run_as(MEMBER_ID, member, "status", "--json").stdout)[
                "recording"]["recording"]:
            assert time.monotonic() < deadline, "the 1 s recording did not end"
            time.sleep(0.2)
        listed = run_as(MEMBER_ID, member, "sessions", "list", "--json")
        assert listed.returncode == 0, listed.stderr
        assert [s["name"] for s in json.loads(listed.stdout)] == ["by-a-member"]
        assert session.stat().st_uid == SERVICE_ID and session.stat().st_mode & 0o777 == 0o640

        # someone outside the group reaches neither the daemon nor the sessions
        out = run_as(OUTSIDER_ID, [], "status")
        assert out.returncode == 1 and out.stdout == ""
        assert out.stderr.startswith("daqctl: permission denied") and \
            len(out.stderr.strip().splitlines()) == 1, out.stderr
        out = run_as(OUTSIDER_ID, [], "sessions", "list", "--json")
        assert out.returncode == 1 and out.stdout == ""
        assert out.stderr.startswith(f"daqctl: cannot read the sessions directory {state}") \
            and "Permission denied" in out.stderr \
            and len(out.stderr.strip().splitlines()) == 1, out.stderr

        proc.send_signal(signal.SIGTERM)
        assert proc.wait(60) == 0, proc.stderr.read().decode()
    finally:
        shutil.rmtree(base, ignore_errors=True)
