"""The control socket on a real Unix socket: protocol, limits, hostile input, permissions."""

from __future__ import annotations

import json
import os
import socket
import stat
import threading
import time

import pytest

from daq.control import ControlClient, ControlError, ControlServer, DaemonNotRunning, request


def handler(cmd, args):
    if cmd == "echo":
        return args
    if cmd == "status":
        return {"state": "fine"}
    if cmd == "boom":
        raise RuntimeError("kaput")
    if cmd == "refuse":
        raise ControlError("no, because")
    if cmd == "wait":
        threading.Event().wait(float(args.get("s", 0)))
        return "done"
    raise ControlError(f"unknown command {cmd!r}")


@pytest.fixture
def server(tmp_path):
    s = ControlServer(tmp_path / "run" / "daqd.sock", handler, max_request_bytes=1024,
                      max_clients=3, idle_timeout=5.0, request_timeout=1.0)
    s.start()
    yield s
    s.close()


def exchange(path, payload: bytes) -> list[dict]:
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as c:
        c.settimeout(10)
        c.connect(str(path))
        c.sendall(payload)
        c.shutdown(socket.SHUT_WR)
        data = b""
        while chunk := c.recv(65536):
            data += chunk
    return [json.loads(line) for line in data.splitlines()]


def test_requests_and_replies_as_json_lines(server):
    assert request(server.path, "echo", a=1, b="x") == {"a": 1, "b": "x"}
    with ControlClient(server.path) as c:          # many requests on one connection
        assert [c.call("echo", i=i)["i"] for i in range(5)] == list(range(5))
    replies = exchange(server.path, b'{"cmd":"echo","n":1}\n\n{"cmd":"echo","n":2}\n')
    assert [r["result"]["n"] for r in replies] == [1, 2]


@pytest.mark.parametrize("payload, needle", [
    (b"\xff\xfe\n", "not a JSON line"),
    (b"{not json\n", "not a JSON line"),
    (b"[" * 1000 + b"\n", "not a JSON line"),               # nested beyond the parser's limit
    (b"[1]\n", "expected a JSON object"),
    (b'"cmd"\n', "expected a JSON object"),
    (b'{"args": 1}\n', "missing \\\"cmd\\\""),
    (b'{"cmd": null}\n', "missing"),
    (b'{"cmd": "refuse"}\n', "no, because"),
    (b'{"cmd": "boom"}\n', "internal error in boom: RuntimeError: kaput"),
])
def test_malformed_requests_get_an_error_and_the_server_carries_on(server, payload, needle):
    (reply,) = exchange(server.path, payload)
    assert reply["ok"] is False and needle.replace("\\", "") in reply["error"]
    assert request(server.path, "echo", still="here") == {"still": "here"}


def test_oversized_request_is_refused_without_newline_or_with(server):
    for payload in (b"x" * 100_000, b'{"cmd":"echo","pad":"' + b"y" * 5000 + b'"}\n'):
        (reply,) = exchange(server.path, payload)
        assert reply == {"ok": False, "error": "request longer than 1024 bytes"}
    assert request(server.path, "echo") == {}


def busy(path, n: int, seconds: float) -> list[threading.Thread]:
    """``n`` clients each in a request that takes ``seconds``: each holds a slot."""
    threads = [threading.Thread(target=request, args=(path, "wait"), kwargs={"s": seconds},
                                daemon=True) for _ in range(n)]
    for t in threads:
        t.start()
    return threads


def wait_for_slots_taken(server, n: int) -> None:
    deadline = time.monotonic() + 5
    while server._slots._value > 3 - n:                # noqa: SLF001 - the test's view
        assert time.monotonic() < deadline
        time.sleep(0.01)


def test_client_limit_then_service_resumes(server):
    holders = busy(server.path, 3, 1.5)
    wait_for_slots_taken(server, 3)
    with pytest.raises(ControlError, match="too many clients"):
        request(server.path, "echo")
    for h in holders:
        h.join(10)
    for _ in range(50):
        try:
            assert request(server.path, "echo", ok=1) == {"ok": 1}
            break
        except ControlError:
            threading.Event().wait(0.05)             # slots are released as threads end
    else:
        pytest.fail("slots were not released")
    assert server.rejected >= 1


def trickle(path, stop: threading.Event, period: float = 0.3) -> tuple[socket.socket, list]:
    """A client sending one byte of a request every ``period`` s, never a whole line;
    what it received, and when the daemon closed it, go into the returned list."""
    c = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    c.connect(str(path))
    got: list = []

    def run() -> None:
        t0 = time.monotonic()
        for byte in b'{"cmd": "status"' * 100:
            if stop.is_set():
                return
            try:
                c.sendall(bytes([byte]))
            except OSError:
                break
            stop.wait(period)
        c.settimeout(5)
        try:
            got.append(c.recv(65536))
        except OSError:
            pass
        got.append(time.monotonic() - t0)
    threading.Thread(target=run, daemon=True).start()
    return c, got


def test_a_client_trickling_bytes_is_dropped_after_the_request_timeout(server):
    stop = threading.Event()
    c, got = trickle(server.path, stop)
    deadline = time.monotonic() + 5
    while len(got) < 2 and time.monotonic() < deadline:
        time.sleep(0.05)
    stop.set()
    c.close()
    assert len(got) == 2, "the slow client was never dropped"
    reply, after_s = got
    assert b"not complete within 1 s" in reply
    assert 1.0 <= after_s < 2.5 and server.dropped == 1


def test_status_is_answered_while_busy_slow_and_idle_clients_are_connected(server):
    stop = threading.Event()
    slow, _ = trickle(server.path, stop, period=0.2)  # no whole request: no slot, ever
    idle = [ControlClient(server.path) for _ in range(12)]
    for c in idle:
        c.call("echo")                                 # idle now: no slot either
    holders = busy(server.path, 3, 3.0)                # every regular slot in a request
    wait_for_slots_taken(server, 3)
    try:
        with pytest.raises(ControlError, match="too many clients.*only status"):
            request(server.path, "echo")
        for _ in range(5):                             # each time, at once
            t0 = time.monotonic()
            assert request(server.path, "status", timeout=2) == {"state": "fine"}
            assert time.monotonic() - t0 < 0.5
    finally:
        stop.set()
        slow.close()
        for c in idle:
            c.close()
        for h in holders:
            h.join(10)


@pytest.mark.parametrize("n", [12, 100])
def test_idle_and_trickling_connections_never_take_a_slot(server, n):
    # the issue: 12 idle connections locked 142 of 144 status calls out; idle ones
    # (connected, nothing sent) and trickling ones (a request never finished)
    stop = threading.Event()
    idle = []
    for _ in range(n):
        c = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        c.connect(str(server.path))
        idle.append(c)
    slow = [trickle(server.path, stop, period=0.2)[0] for _ in range(n // 4)]
    try:
        for _ in range(20):
            assert request(server.path, "status", timeout=2) == {"state": "fine"}
            assert request(server.path, "echo", i=1, timeout=2) == {"i": 1}
    finally:
        stop.set()
        for c in idle + slow:
            c.close()


def test_beyond_max_connections_the_longest_waiting_is_closed(tmp_path):
    s = ControlServer(tmp_path / "c.sock", handler, max_connections=5)
    s.start()
    try:
        first = [socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) for _ in range(5)]
        for c in first:
            c.connect(str(s.path))
            time.sleep(0.02)
        newer = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        newer.connect(str(s.path))
        first[0].settimeout(5)
        assert first[0].recv(100) == b""               # the oldest: closed
        assert request(s.path, "status", timeout=2) == {"state": "fine"}
        for c in first[1:] + [newer]:
            c.close()
        first[0].close()
        assert s.evicted >= 1
    finally:
        s.close()


def test_a_reply_nobody_reads_is_abandoned_and_frees_the_slot(server):
    hogs = []
    for _ in range(3):
        c = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        c.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        c.connect(str(server.path))
        c.settimeout(10)
        try:                                           # until the server gives up on it
            c.sendall((b'{"cmd": "echo", "x": "' + b"y" * 900 + b'"}\n') * 2000)
        except OSError:
            pass
        hogs.append(c)                                 # it never reads its replies
    try:
        assert request(server.path, "echo", ok=2) == {"ok": 2}   # a regular slot again
    finally:
        for c in hogs:
            c.close()


def test_concurrent_clients_each_get_their_own_replies(server):
    errors, got = [], []

    def worker(k):
        try:
            with ControlClient(server.path) as c:
                for i in range(20):
                    assert c.call("echo", k=k, i=i) == {"k": k, "i": i}
            got.append(k)
        except Exception as exc:  # noqa: BLE001
            errors.append(exc)

    threads = [threading.Thread(target=worker, args=(k,)) for k in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    assert not errors and sorted(got) == [0, 1, 2]


def test_socket_mode_and_single_instance(server, tmp_path):
    mode = stat.S_IMODE(os.stat(server.path).st_mode)
    assert mode == 0o660
    other = ControlServer(server.path, handler)
    with pytest.raises(ControlError, match="already listening"):
        other.start()


def test_stale_socket_is_replaced_and_removed_on_close(tmp_path):
    path = tmp_path / "daqd.sock"
    stale = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    stale.bind(str(path))
    stale.close()                                    # a socket file nobody listens on
    s = ControlServer(path, handler, mode=0o600)
    s.start()
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o600
    assert request(path, "echo", x=1) == {"x": 1}
    s.close()
    assert not path.exists()
    # the accept thread blocks without a timeout; close() ended it, not the join's limit
    assert not s._thread.is_alive()
    s.close()                                        # twice is fine
    with pytest.raises(DaemonNotRunning, match="daqd is not running"):
        request(path, "echo")


def test_refuses_to_replace_a_file_that_is_not_a_socket(tmp_path):
    path = tmp_path / "daqd.sock"
    path.write_text("precious")
    with pytest.raises(ControlError, match="not a socket"):
        ControlServer(path, handler).start()
    assert path.read_text() == "precious"


def test_random_request_lines_always_get_one_reply(tmp_path):
    from hypothesis import HealthCheck, given, settings, strategies as st

    s = ControlServer(tmp_path / "fuzz.sock", handler, max_request_bytes=1024)
    s.start()
    try:
        @settings(max_examples=60, deadline=None,
                  suppress_health_check=[HealthCheck.function_scoped_fixture])
        @given(st.binary(max_size=600).map(lambda b: b.replace(b"\n", b" ")))
        def one_line_one_reply(line):
            replies = exchange(s.path, line + b"\n")
            if line.strip():
                assert len(replies) == 1 and isinstance(replies[0]["ok"], bool)
            else:
                assert replies == []                     # blank lines are skipped

        one_line_one_reply()
        assert request(s.path, "echo", alive=True) == {"alive": True}
    finally:
        s.close()


def test_a_socket_file_that_exists_always_answers(tmp_path):
    """The socket appears only once it listens (bound under a private name, then renamed):
    a client that sees the file is never refused, however the start-up is scheduled. Under
    load the old bind-then-listen order let the sandbox test see a refused connection."""
    refused = 0
    for i in range(100):
        path = tmp_path / f"d{i}.sock"
        s = ControlServer(path, handler)
        t = threading.Thread(target=s.start)
        t.start()
        while not path.exists():
            pass                                 # as fast as a client can look
        try:
            request(path, "echo", x=i)
        except DaemonNotRunning:
            refused += 1
        t.join()
        s.close()
        assert sorted(p.name for p in tmp_path.iterdir()) == [], "staging name left behind"
    assert refused == 0
