"""daq.daemon.notify against a real AF_UNIX datagram socket, as systemd binds it."""

from __future__ import annotations

import logging
import os
import socket
import tempfile
import time
import uuid
from pathlib import Path

import pytest

from daq.daemon.notify import Notifier, notify_address, watchdog_period


@pytest.fixture
def listener():
    """A bound notify socket (filesystem path, short enough for sun_path) and its path."""
    with tempfile.TemporaryDirectory(prefix="ntf", dir="/tmp") as d:
        path = str(Path(d) / "notify")
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        sock.bind(path)
        sock.settimeout(2.0)
        yield sock, path
        sock.close()


def received(sock: socket.socket) -> list[str]:
    """Every datagram waiting on ``sock``, without blocking."""
    out = []
    timeout = sock.gettimeout()
    sock.setblocking(False)
    try:
        while True:
            out.append(sock.recv(4096).decode())
    except BlockingIOError:
        return out
    finally:
        sock.settimeout(timeout)


def test_no_socket_is_a_no_op():
    n = Notifier(environ={})
    assert not n.enabled and not n.watchdog_enabled
    assert n.ready("x") is False and n.watchdog() is False and n.status("s") is False
    assert n.stopping() is False and n.reloading() is False
    n.close()
    n.close()


def test_ready_status_and_stopping_arrive_as_assignments(listener):
    sock, path = listener
    n = Notifier(environ={"NOTIFY_SOCKET": path})
    assert n.ready(status="acquiring at 20.0 Hz\nsecond line")
    assert sock.recv(4096).decode() == "READY=1\nSTATUS=acquiring at 20.0 Hz second line"
    assert n.status("rate 19.9 Hz, drops 0")
    assert sock.recv(4096).decode() == "STATUS=rate 19.9 Hz, drops 0"
    assert n.stopping(status="finalising session")
    assert sock.recv(4096).decode() == "STOPPING=1\nSTATUS=finalising session"
    assert n.extend_timeout(12.5)
    assert sock.recv(4096).decode() == "EXTEND_TIMEOUT_USEC=12500000"
    n.close()


def time_us() -> int:
    return time.clock_gettime_ns(time.CLOCK_MONOTONIC) // 1000


def test_reloading_carries_monotonic_usec(listener):
    sock, path = listener
    n = Notifier(environ={"NOTIFY_SOCKET": path})
    before = time_us()
    assert n.reloading()
    lines = dict(line.split("=", 1) for line in sock.recv(4096).decode().split("\n"))
    assert lines["RELOADING"] == "1"
    assert before <= int(lines["MONOTONIC_USEC"]) <= time_us()


def test_abstract_namespace_address():
    name = f"daq-test-{uuid.uuid4().hex}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind("\0" + name)
    sock.settimeout(2.0)
    try:
        n = Notifier(environ={"NOTIFY_SOCKET": "@" + name})
        assert n.address == "\0" + name
        assert n.ready()
        assert sock.recv(4096) == b"READY=1"
    finally:
        sock.close()


def test_watchdog_is_rate_limited_but_force_sends(listener):
    sock, path = listener
    # a one-hour period: the first ping goes out, the next ones are inside the interval
    n = Notifier(environ={"NOTIFY_SOCKET": path, "WATCHDOG_USEC": str(3600 * 10**6)})
    assert n.watchdog_period == 3600.0
    assert n.watchdog() is True
    assert [n.watchdog() for _ in range(100)] == [False] * 100
    assert n.watchdog(force=True) is True
    assert received(sock) == ["WATCHDOG=1", "WATCHDOG=1"]


def test_watchdog_without_period_sends_nothing(listener):
    sock, path = listener
    n = Notifier(environ={"NOTIFY_SOCKET": path})
    assert n.watchdog() is False and n.watchdog(force=True) is False
    assert received(sock) == []


def test_watchdog_period_and_pid_check():
    pid = os.getpid()
    assert watchdog_period({}) is None
    assert watchdog_period({"WATCHDOG_USEC": "2000000"}) == 2.0
    assert watchdog_period({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": str(pid)}) == 2.0
    assert watchdog_period({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": str(pid + 1)}) is None
    assert watchdog_period({"WATCHDOG_USEC": "0"}) is None
    assert watchdog_period({"WATCHDOG_USEC": "soon"}) is None
    assert watchdog_period({"WATCHDOG_USEC": "1000", "WATCHDOG_PID": "me"}) is None


def test_addresses():
    assert notify_address({}) is None
    assert notify_address({"NOTIFY_SOCKET": "/run/systemd/notify"}) == "/run/systemd/notify"
    assert notify_address({"NOTIFY_SOCKET": "@x"}) == "\0x"
    assert notify_address({"NOTIFY_SOCKET": "vsock:2:1234"}) is None


def test_unset_environment(monkeypatch, listener):
    _, path = listener
    monkeypatch.setenv("NOTIFY_SOCKET", path)
    monkeypatch.setenv("WATCHDOG_USEC", "1000000")
    n = Notifier(unset_environment=True)
    assert n.enabled and n.watchdog_period == 1.0
    assert "NOTIFY_SOCKET" not in os.environ and "WATCHDOG_USEC" not in os.environ


def test_send_failures_never_raise_and_log_once(caplog, tmp_path):
    n = Notifier(environ={"NOTIFY_SOCKET": str(tmp_path / "nobody-listens"),
                          "WATCHDOG_USEC": "1000000"})
    with caplog.at_level(logging.DEBUG, logger="daq.notify"):
        assert n.ready() is False
        assert n.status("x") is False
        assert n.watchdog() is False
        # a failed ping is retried at the next call rather than an interval later
        assert n.watchdog() is False
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and "nobody-listens" in warnings[0].getMessage()
    assert sum(r.levelno == logging.DEBUG for r in caplog.records) == 3


def test_failed_ping_is_retried_next_call(tmp_path):
    path = str(tmp_path / "late")
    n = Notifier(environ={"NOTIFY_SOCKET": path, "WATCHDOG_USEC": str(3600 * 10**6)})
    assert n.watchdog() is False            # nobody bound yet
    with tempfile.TemporaryDirectory(prefix="ntf", dir="/tmp") as d:
        n.address = str(Path(d) / "s")
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        sock.bind(n.address)
        try:
            assert n.watchdog() is True     # not held back by the failed attempt
            assert received(sock) == ["WATCHDOG=1"]
        finally:
            sock.close()


def test_bad_ping_fraction():
    with pytest.raises(ValueError, match="ping_fraction"):
        Notifier(environ={}, ping_fraction=0.9)
