"""The control socket: a Unix stream socket in ``runtime_dir``, JSON lines both ways.

Protocol. A client sends one JSON object per line, ``{"cmd": "status"}`` with the
command's arguments beside ``cmd``; the daemon answers each with one line,
``{"ok": true, "result": {...}}`` or ``{"ok": false, "error": "one line"}``. A
connection may carry many requests (``daqctl tail`` polls on one).

Robustness. The socket is created ``0660`` (or the configured stricter mode) so
only the service's user and group reach it. A request line longer than
``max_request_bytes``, not UTF-8, not JSON, not an object, or naming an unknown
command gets an error reply (an oversized one then closes the connection). A
request must arrive whole within ``request_timeout`` seconds of its first byte (a
client trickling one byte at a time is told so and dropped), and a reply that the
client does not read within that time is abandoned; a connection with no request
under way is dropped after ``idle_timeout``.

Slots. A slot is taken for a request already read whole, never for a connection: at
most ``max_clients`` requests are handled at once (a subscription holds its slot while
it streams). Beyond them one more slot answers a ``status`` (or ``ping``) request
(waiting a moment if another ``status`` holds it; its handler copies a few numbers);
anything else is told "too many clients; try again". So idle or trickling clients,
which have no whole request, can never take a slot, the reserved one included, and
``daqctl status`` always answers. A connection waiting for a request costs a thread
parked in ``recv`` and a descriptor, nothing else; at most ``max_connections`` wait at
once, and one more closes the one that has waited longest (the clients that matter
send their request at once after connecting). Why not a second socket for status:
every client would have to know which to use, and the same idle clients could fill
it; why not one thread reading every connection (a selector): the per-connection
deadlines above already bound what each waiting thread costs, with far less code.
Handlers run in the connection's own thread and only copy shared state, so nothing
here ever blocks acquisition.
"""

from __future__ import annotations

import json
import logging
import os
import socket
import stat
import threading
import time
from pathlib import Path
from typing import Any, Callable, Iterator

from .errors import DaqError

__all__ = ["ControlError", "ControlServer", "ControlClient", "request", "DaemonNotRunning",
           "Stream"]

log = logging.getLogger(__name__)

Handler = Callable[[str, dict[str, Any]], Any]

#: Commands the reserved slot answers when every other slot is taken.
RESERVED_COMMANDS = ("status", "ping")
#: Connections waiting for a request at most (beyond them the longest-waiting is closed).
MAX_CONNECTIONS = 256


class ControlError(DaqError):
    """A request the daemon refused, or a failure to talk to it; one line."""


class DaemonNotRunning(ControlError):
    """No daemon listens on the socket."""


class Stream:
    """A reply that goes on (a subscription): a handler returns one, the client gets
    ``{"ok": true, "result": header}``, then the connection belongs to :meth:`run`
    until it returns (the client went away, or ``closing`` is set)."""

    header: Any = None

    def run(self, conn: socket.socket, closing: threading.Event) -> None:
        raise NotImplementedError


class ControlServer:
    """Serve ``handler(cmd, args) -> result`` on a Unix socket.

    ``handler`` raises :class:`ControlError` (or another :class:`~daq.errors.DaqError`)
    for a refusal, which is the whole reply; anything else is a bug, logged with its
    traceback and answered as an internal error, never fatal.
    """

    def __init__(self, path: Path, handler: Handler, *, mode: int = 0o660,
                 max_request_bytes: int = 4096, max_clients: int = 8,
                 idle_timeout: float = 60.0, request_timeout: float = 5.0,
                 max_connections: int = MAX_CONNECTIONS) -> None:
        self.path = Path(path)
        self.handler = handler
        self.mode = mode
        self.max_request_bytes = max_request_bytes
        self.idle_timeout = idle_timeout
        self.request_timeout = request_timeout
        self._slots = threading.BoundedSemaphore(max_clients)
        self._reserved = threading.BoundedSemaphore(1)    # status only, see the module doc
        self.max_connections = max_connections
        self._waiting: dict[socket.socket, None] = {}     # oldest first (insertion order)
        self._waiting_lock = threading.Lock()
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._closing = threading.Event()
        self.requests = 0
        self.rejected = 0
        self.dropped = 0                  # clients too slow to send a whole request
        self.evicted = 0                  # waiting connections closed for a newer one

    def start(self) -> None:
        """Bind (replacing a stale socket file), set the mode, and serve in a thread.

        Raises
        ------
        ControlError
            Another daemon answers on the socket, or it cannot be created.
        """
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.path.exists() or self.path.is_symlink():
            if _answers(self.path):
                raise ControlError(f"another daqd is already listening on {self.path}")
            if not stat.S_ISSOCK(os.lstat(self.path).st_mode):
                raise ControlError(f"{self.path} exists and is not a socket; not replacing it")
            self.path.unlink()
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
        # Bound and listening under a private name first, then renamed into place: a
        # client that sees the socket file can always connect (no window between bind
        # and listen where it would be refused and take the daemon for dead).
        staging = self.path.with_name(f".{self.path.name}.{os.getpid()}")
        old = os.umask(0o777 & ~self.mode)       # never world-accessible, not even briefly
        try:
            staging.unlink(missing_ok=True)
            sock.bind(str(staging))
            os.chmod(staging, self.mode)
            sock.listen(socket.SOMAXCONN)     # a burst of connections waits, never refused
            os.rename(staging, self.path)
        except OSError as exc:
            sock.close()
            staging.unlink(missing_ok=True)
            raise ControlError(f"cannot create the control socket {self.path}: "
                               f"{exc.strerror or exc}") from None
        finally:
            os.umask(old)
        self._sock = sock
        self._thread = threading.Thread(target=self._accept, name="control", daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop accepting and remove the socket file; safe to call twice.

        The accept thread blocks without a timeout (no wake-ups while nobody
        asks); shutting the listening socket down makes its ``accept`` return."""
        self._closing.set()
        if self._sock is not None:
            try:
                self._sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
        if self._thread is not None:
            self._thread.join(2.0)
        if self._sock is not None:
            self._sock.close()
            self._sock = None
            try:
                self.path.unlink()
            except FileNotFoundError:
                pass

    def _accept(self) -> None:
        assert self._sock is not None
        while not self._closing.is_set():
            try:
                conn, _ = self._sock.accept()
            except OSError:
                if self._closing.is_set():
                    return
                self._closing.wait(0.1)       # out of descriptors, say: do not spin
                continue
            self._wait(conn)
            try:
                threading.Thread(target=self._serve, args=(conn,), name="control-client",
                                 daemon=True).start()
            except RuntimeError:              # no thread to be had: say so, close
                self._unwait(conn)
                _send_quietly(conn, {"ok": False, "error": "too many clients; try again"})
                conn.close()

    def _wait(self, conn: socket.socket) -> None:
        """``conn`` waits for a request; the longest-waiting one beyond
        ``max_connections`` is closed (its thread's ``recv`` returns)."""
        with self._waiting_lock:
            self._waiting.pop(conn, None)
            self._waiting[conn] = None
            excess = list(self._waiting)[:max(len(self._waiting) - self.max_connections, 0)]
            for old in excess:
                del self._waiting[old]
        for old in excess:
            self.evicted += 1
            try:
                old.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass

    def _unwait(self, conn: socket.socket) -> None:
        with self._waiting_lock:
            self._waiting.pop(conn, None)

    def _claim(self, cmd: str | None) -> threading.BoundedSemaphore | None:
        """A slot for a request read whole (see the module doc); None: none free."""
        if self._slots.acquire(blocking=False):
            return self._slots
        if cmd in RESERVED_COMMANDS and self._reserved.acquire(timeout=self.request_timeout):
            return self._reserved
        return None

    def _serve(self, conn: socket.socket) -> None:
        """Serve ``conn`` until it closes, taking a slot per request read whole."""
        slot: threading.BoundedSemaphore | None = None
        try:
            buf = b""
            started: float | None = None      # when the request under way began to arrive
            while not self._closing.is_set():
                nl = buf.find(b"\n")
                if nl < 0:
                    if len(buf) > self.max_request_bytes:
                        self._refuse_oversized(conn)
                        return
                    if buf and started is None:
                        started = time.monotonic()
                    if started is None:
                        conn.settimeout(self.idle_timeout)
                    else:
                        left = started + self.request_timeout - time.monotonic()
                        if left <= 0:
                            self._drop_slow(conn)
                            return
                        conn.settimeout(left)
                    try:
                        chunk = conn.recv(65536)
                    except TimeoutError:
                        if started is not None:
                            self._drop_slow(conn)
                        return
                    if not chunk:
                        return
                    buf += chunk
                    continue
                line, buf = buf[:nl], buf[nl + 1:]
                started = None
                if len(line) > self.max_request_bytes:
                    self._refuse_oversized(conn)
                    return
                if not line.strip():
                    continue
                conn.settimeout(self.request_timeout)   # a reply nobody reads is abandoned
                self._unwait(conn)
                self.requests += 1
                parsed = _parse(line)
                if isinstance(parsed, dict):  # not a request: the reply says why
                    self._reply(conn, parsed)
                    self._wait(conn)
                    continue
                cmd, args = parsed
                slot = self._claim(cmd)
                if slot is None:
                    self.rejected += 1
                    reply = {"ok": False, "error": "too many clients; try again (only "
                                                   f"{' and '.join(RESERVED_COMMANDS)} are "
                                                   "answered now)"}
                else:
                    reply = self._dispatch(cmd, args)
                stream = reply.get("result")
                if isinstance(stream, Stream):   # a subscription: the connection is its,
                    self._reply(conn, {"ok": True, "result": stream.header})   # slot held
                    stream.run(conn, self._closing)
                    return
                if slot is not None:           # free before the reply: a client asking
                    slot.release()             # again at once finds the slot free
                    slot = None
                self._reply(conn, reply)
                self._wait(conn)
        except OSError:                    # TimeoutError included: a reply nobody read
            pass
        finally:
            self._unwait(conn)
            conn.close()
            if slot is not None:
                slot.release()

    def _drop_slow(self, conn: socket.socket) -> None:
        """A request that did not arrive whole in time: say so (briefly), then close."""
        self.dropped += 1
        _send_quietly(conn, {"ok": False, "error": f"request not complete within "
                                                   f"{self.request_timeout:g} s; closing"})

    def _refuse_oversized(self, conn: socket.socket) -> None:
        """Reply, then close without losing the reply: a close with unread input
        resets the connection, so discard what the client still sends (bounded)."""
        self._reply(conn, {"ok": False,
                           "error": f"request longer than {self.max_request_bytes} bytes"})
        conn.shutdown(socket.SHUT_WR)
        conn.settimeout(1.0)
        budget = 1 << 20
        while budget > 0:
            chunk = conn.recv(65536)
            if not chunk:
                break
            budget -= len(chunk)

    def _reply(self, conn: socket.socket, msg: dict[str, Any]) -> None:
        conn.sendall(json.dumps(msg, separators=(",", ":"), default=str).encode() + b"\n")

    def _dispatch(self, cmd: str, req: dict[str, Any]) -> dict[str, Any]:
        try:
            return {"ok": True, "result": self.handler(cmd, req)}
        except DaqError as exc:
            return {"ok": False, "error": str(exc)}
        except Exception as exc:  # noqa: BLE001 - a request must never stop the daemon
            log.exception("control request %r failed", cmd)
            return {"ok": False, "error": f"internal error in {cmd}: {type(exc).__name__}: {exc}"}


def _parse(line: bytes) -> tuple[str, dict[str, Any]] | dict[str, Any]:
    """A request line's command and arguments, or the error reply saying what is wrong."""
    try:
        req = json.loads(line.decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        return {"ok": False, "error": f"not a JSON line: {exc}"}
    if not isinstance(req, dict):
        return {"ok": False, "error": f"expected a JSON object, got {type(req).__name__}"}
    cmd = req.pop("cmd", None)
    if not isinstance(cmd, str):
        return {"ok": False, "error": "missing \"cmd\" (a string)"}
    return cmd, req


def _send_quietly(conn: socket.socket, msg: dict[str, Any]) -> None:
    try:
        conn.settimeout(1.0)
        conn.sendall(json.dumps(msg).encode() + b"\n")
    except OSError:
        pass


def _answers(path: Path) -> bool:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(1.0)
    try:
        s.connect(str(path))
        return True
    except OSError:
        return False
    finally:
        s.close()


class ControlClient:
    """A connection to the daemon; :meth:`call` sends one request and waits for its reply.

    Raises
    ------
    DaemonNotRunning
        Nothing listens on ``path``.
    ControlError
        Permission denied, a timeout, or a refusal (the daemon's one-line reason).
    """

    def __init__(self, path: Path, timeout: float = 10.0) -> None:
        self.path = Path(path)
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
        self._sock.settimeout(timeout)
        try:
            self._sock.connect(str(self.path))
        except (FileNotFoundError, ConnectionRefusedError):
            self._sock.close()
            raise DaemonNotRunning(f"daqd is not running (no control socket at {self.path})"
                                   ) from None
        except PermissionError:
            self._sock.close()
            raise ControlError(f"permission denied on {self.path} (are you in the service's "
                               "group?)") from None
        except OSError as exc:
            self._sock.close()
            raise ControlError(f"cannot reach daqd at {self.path}: {exc.strerror or exc}"
                               ) from None
        self._buf = b""

    def call(self, cmd: str, **args: Any) -> Any:
        """Send ``cmd`` with ``args``; the ``result`` of the reply."""
        sent: OSError | None = None
        try:
            try:
                self._sock.sendall(json.dumps({"cmd": cmd, **args}).encode() + b"\n")
            except (BrokenPipeError, ConnectionResetError) as exc:
                sent = exc                  # it may have said why before closing: read it
            while b"\n" not in self._buf:
                chunk = self._sock.recv(1 << 20)
                if not chunk:
                    if sent is not None:
                        raise sent
                    raise ControlError("daqd closed the connection")
                self._buf += chunk
        except TimeoutError:
            raise ControlError(f"daqd did not answer {cmd!r} in time") from None
        except OSError as exc:
            raise ControlError(f"talking to daqd: {exc.strerror or exc}") from None
        line, self._buf = self._buf.split(b"\n", 1)
        reply = json.loads(line)
        if not reply.get("ok"):
            raise ControlError(reply.get("error", "request refused"))
        return reply.get("result")

    def subscribe(self, cmd: str, **args: Any) -> tuple[Any, Iterator[bytes]]:
        """Send a streaming request: its header (the ``result``) and the lines that
        follow, without their newline, until the daemon closes the connection."""
        header = self.call(cmd, **args)
        self._sock.settimeout(None)

        def lines() -> Iterator[bytes]:
            while True:
                while b"\n" in self._buf:
                    line, self._buf = self._buf.split(b"\n", 1)
                    yield line
                try:
                    chunk = self._sock.recv(1 << 16)
                except OSError:
                    return
                if not chunk:
                    return
                self._buf += chunk

        return header, lines()

    def close(self) -> None:
        self._sock.close()

    def __enter__(self) -> "ControlClient":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def request(path: Path, cmd: str, timeout: float = 10.0, **args: Any) -> Any:
    """One request on a fresh connection (``request(paths.socket_path, "reload")``)."""
    with ControlClient(path, timeout=timeout) as c:
        return c.call(cmd, **args)
