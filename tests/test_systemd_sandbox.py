"""daqd under the unit's seccomp sandbox, built the way systemd 252 builds it.

No systemd runs here, so tests/sandbox.py rebuilds the kernel-enforced part of
``daqd.service`` with libseccomp (the library systemd itself uses) and this file runs
the real daqd inside it:

- ``SystemCallFilter=`` (both lines, resolved by ``systemd-analyze syscall-filter``)
  with ``SystemCallErrorNumber=EPERM``;
- ``MemoryDenyWriteExecute=yes``: systemd's seccomp rules (no mmap W+X, no mprotect or
  pkey_mprotect to X, no shmat with SHM_EXEC), which is what numpy, scipy,
  zstandard and mcap must live with;
- ``RestrictAddressFamilies=``: socket() of any other family fails EAFNOSUPPORT;
- ``NoNewPrivileges=yes`` and ``UMask=``;
- where mount namespaces are usable (root), ``ProtectSystem=strict``: a private mount namespace where everything but
  ``/dev``, ``/proc`` and ``/sys`` is read-only, except the state and runtime
  directories (``PrivateTmp=`` and ``ProtectHome=`` are left out: the tests' files
  live in /tmp, and the interpreter may live under /root).

The launcher is tests/sandbox.py run as a script: ``python tests/sandbox.py
POLICY.json PROGRAM ARGS...`` installs the filters and execs PROGRAM.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import errno
import functools
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from daq.harness import Daqd
from sandbox import ANALYZE, policy_from_unit

ROOT = Path(__file__).resolve().parents[1]
#: The launcher, run as a script in front of the sandboxed program.
LAUNCHER = Path(__file__).with_name("sandbox.py")

pytestmark = pytest.mark.skipif(
    ANALYZE is None or ctypes.util.find_library("seccomp") is None,
    reason="needs systemd-analyze and libseccomp (Debian's systemd package brings both)")


@pytest.fixture(scope="module")
def policy_file(tmp_path_factory) -> Path:
    p = tmp_path_factory.mktemp("sandbox") / "policy.json"
    p.write_text(json.dumps(policy_from_unit()))
    trial = subprocess.run([sys.executable, str(LAUNCHER), str(p), sys.executable, "-c", "pass"],
                           capture_output=True, text=True, timeout=60)
    if trial.returncode != 0 and ("seccomp_load" in trial.stderr
                                  or "PR_SET_NO_NEW_PRIVS" in trial.stderr):
        pytest.skip(f"this kernel or container refuses seccomp filters: "
                    f"{trial.stderr.strip().splitlines()[-1]}")
    assert trial.returncode == 0, trial.stderr
    return p


def sandboxed(policy_file: Path, *argv: str) -> list[str]:
    return [sys.executable, str(LAUNCHER), str(policy_file), *argv]


@functools.cache
def can_protect_system() -> bool:
    """Whether a child may build a private read-only mount namespace (root with
    CAP_SYS_ADMIN and mount_setattr; not in an unprivileged container). Probed on
    first use, never at import: collecting the tests must not start a process."""
    if os.geteuid() != 0:
        return False
    with tempfile.TemporaryDirectory() as d:
        code = (f"import runpy; runpy.run_path({str(LAUNCHER)!r})"
                f"['protect_system_strict']([{d!r}])")
        return subprocess.run([sys.executable, "-c", code], capture_output=True,
                              timeout=60).returncode == 0


def with_writable(policy_file: Path, tmp_path: Path, writable: list[Path]) -> Path:
    """The policy plus ``ProtectSystem=strict`` with ``writable`` (where mount namespaces
    are usable; else unchanged)."""
    if not can_protect_system():
        return policy_file
    policy = json.loads(policy_file.read_text())
    policy["writable"] = [str(w) for w in writable]
    p = tmp_path / "policy.json"
    p.write_text(json.dumps(policy))
    return p


PROBE = r"""
import errno, mmap, os, socket, sys
def code(f):
    try:
        f(); return 0
    except OSError as e:
        return e.errno
r = {
  "inet": code(lambda: socket.socket(socket.AF_INET, socket.SOCK_STREAM).close()),
  "unix": code(lambda: socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM).close()),
  "can": code(lambda: socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()),
  "wx": code(lambda: mmap.mmap(-1, 4096, prot=mmap.PROT_READ | mmap.PROT_WRITE | mmap.PROT_EXEC)),
  "setpriority": code(lambda: os.setpriority(os.PRIO_PROCESS, 0, 5)),
  "sched_setscheduler": code(lambda: os.sched_setscheduler(0, os.SCHED_BATCH, os.sched_param(0))),
  "chroot": code(lambda: os.chroot("/")),
  "write_state": code(lambda: open(os.path.join(sys.argv[1], "f"), "w").close()),
  "write_elsewhere": code(lambda: open(os.path.join(sys.argv[2], "f"), "w").close()),
}
print(__import__('json').dumps(r))
"""


def probe(argv: list[str], state: Path, elsewhere: Path) -> dict[str, int]:
    out = subprocess.run([*argv, sys.executable, "-c", PROBE, str(state), str(elsewhere)],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


def test_the_sandbox_is_enforced(policy_file, tmp_path):
    # the harness is not a no-op: what the unit forbids fails inside and works outside
    state, elsewhere = tmp_path / "state", tmp_path / "elsewhere"
    state.mkdir()
    elsewhere.mkdir()
    outside = probe([], state, elsewhere)
    inside = probe(sandboxed(with_writable(policy_file, tmp_path, [state])), state, elsewhere)
    if can_protect_system():                                        # ProtectSystem=strict
        assert outside["write_elsewhere"] == 0 and inside["write_elsewhere"] == errno.EROFS
        assert inside["write_state"] == 0
    assert outside["inet"] == 0 and inside["inet"] == errno.EAFNOSUPPORT
    assert outside["wx"] == 0 and inside["wx"] == errno.EPERM           # MemoryDenyWriteExecute
    # ~@resources, but setpriority allowed again (the calibration worker's nice 10)
    assert inside["setpriority"] == 0
    assert outside["sched_setscheduler"] == 0 and inside["sched_setscheduler"] == errno.EPERM
    assert inside["chroot"] == errno.EPERM                               # ~@privileged
    # what daqd needs is left alone (AF_CAN fails the same way without the can module)
    assert inside["unix"] == 0 and inside["can"] == outside["can"]


def test_numpy_scipy_zstd_mcap_work_under_the_sandbox(policy_file):
    code = ("import numpy as np, scipy.optimize as so, zstandard, mcap.writer, io;"
            "r = so.least_squares(lambda x: np.array([x[0] - 3.0, x[1] + 1.0]), [0.0, 0.0]);"
            "np.linalg.svd(np.random.default_rng(0).normal(size=(200, 23)));"
            "assert zstandard.ZstdDecompressor().decompress("
            "zstandard.ZstdCompressor().compress(b'x' * 1000)) == b'x' * 1000;"
            "print(round(r.x[0], 6), round(r.x[1], 6))")
    out = subprocess.run(sandboxed(policy_file, sys.executable, "-c", code),
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["3.0", "-1.0"]


#: The boards daqd reads inside the sandbox: the simulator, and the emulator (outside the
#: sandbox, as the board is) on a pty speaking binary serial frames or SLCAN.
BOARDS = {
    "sim": ('name = "sim"', None),
    "serial-binary": ('name = "serial"\nport = "{link}"', ["--framing", "binary"]),
    "can-slcan": ('name = "can"\ninterface = "slcan"\nchannel = "{link}"\n'
                  'bus_options = {{ sleep_after_open = 0.0 }}', ["--framing", "slcan"]),
}


@contextlib.contextmanager
def _sandboxed_daqd(policy_file, tmp_path, driver, drop_env=()):
    """daqd inside the unit's sandbox with ``[driver]`` ``driver``, its directories made
    as RuntimeDirectory=/StateDirectory= would before exec; yields (process, socket)
    once it is sampling, its output in tmp_path/stderr; killed if still running."""
    short = Path(tempfile.mkdtemp(prefix="dq", dir="/tmp"))     # a socket path is short
    run, state = short / "run", tmp_path / "state"
    run.mkdir()
    state.mkdir()
    launcher = sandboxed(with_writable(policy_file, tmp_path, [state, run]),
                         str(Path(sys.executable).with_name("daqd")))
    daqd = Daqd(tmp_path, text=f'[driver]\n{driver}\n[paths]\n'
                f'state_dir = "{state}"\nruntime_dir = "{run}"\n',
                state=state, socket=run / "daqd.sock", log=tmp_path / "stderr",
                command=launcher, env={k: None for k in drop_env})
    try:
        daqd.start(timeout=60.0)
        yield daqd.proc, daqd.socket
    finally:
        daqd.close()
        shutil.rmtree(short, ignore_errors=True)


@pytest.mark.parametrize("board", sorted(BOARDS))
def test_daqd_records_and_stops_cleanly_inside_the_sandbox(policy_file, tmp_path, board):
    from mcap.reader import make_reader

    from daq.control import request
    from drivers.emulator import EmulatorProcess

    driver, emulator_args = BOARDS[board]
    link = tmp_path / "ttyBOARD"
    with contextlib.ExitStack() as stack:
        if emulator_args is not None:
            stack.enter_context(EmulatorProcess(link, emulator_args))
        proc, sock = stack.enter_context(
            _sandboxed_daqd(policy_file, tmp_path, driver.format(link=link)))
        started = request(sock, "record_start", name="sandboxed")   # the control socket
        time.sleep(2.0)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(60) == 0, (tmp_path / "stderr").read_text()
    log = (tmp_path / "stderr").read_text()
    for complaint in ("Operation not permitted", "Read-only file system", "Traceback"):
        assert complaint not in log, log
    path = Path(started["files"][0])
    assert path.stat().st_mode & 0o027 == 0, "UMask=0027 not honoured"
    with open(path, "rb") as f:
        reader = make_reader(f)
        assert reader.get_summary() is not None
        raw = sum(1 for _ in reader.iter_messages(topics=["/lvdt/raw"]))
    assert raw >= 20, f"{raw} raw samples in about 2 s at 20 Hz"


def test_the_calibration_worker_runs_at_nice_10_with_one_blas_thread_inside_the_sandbox(
        policy_file, tmp_path):
    # the unit's filter lets the worker lower its priority; its environment keeps
    # OpenBLAS to the calling thread (the worker's main thread, while it selects poses)
    from daq.control import request

    with _sandboxed_daqd(policy_file, tmp_path, 'name = "sim"\nspeed = 4.0',
                         drop_env=("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS",
                                   "MKL_NUM_THREADS")) as (proc, sock):
        deadline = time.monotonic() + 60
        request(sock, "recalibrate_start", duration_s=300.0)
        while (job := request(sock, "recalibrate_status"))["state"] != "running":
            assert time.monotonic() < deadline + 60, job
            time.sleep(0.1)
        worker = job["worker_pid"]
        assert b"spawn_main" in Path(f"/proc/{worker}/cmdline").read_bytes()
        stat = Path(f"/proc/{worker}/stat").read_text().rsplit(")", 1)[1].split()
        threads = re.search(r"^Threads:\s+(\d+)", Path(f"/proc/{worker}/status").read_text(),
                            re.M)
        environ = Path(f"/proc/{worker}/environ").read_bytes().split(b"\0")
        daqd_stat = Path(f"/proc/{proc.pid}/stat").read_text().rsplit(")", 1)[1].split()
        request(sock, "recalibrate_cancel")
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(60) == 0, (tmp_path / "stderr").read_text()
    assert int(stat[16]) == 10 and int(daqd_stat[16]) == 0      # nice: worker 10, daqd 0
    assert b"OPENBLAS_NUM_THREADS=1" in environ
    assert threads is not None and int(threads.group(1)) == 1, "a BLAS thread pool"
    assert "Traceback" not in (tmp_path / "stderr").read_text()
