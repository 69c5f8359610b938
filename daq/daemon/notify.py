"""The sd_notify protocol in pure Python: readiness, status and watchdog for systemd.

systemd starts a ``Type=notify`` service with ``$NOTIFY_SOCKET`` naming an AF_UNIX
datagram socket (a leading ``@`` means the abstract namespace) and, when the unit has
``WatchdogSec=``, ``$WATCHDOG_USEC`` (and ``$WATCHDOG_PID``). The service sends
newline-separated ``KEY=value`` assignments there: ``READY=1`` once it serves,
``STATUS=...`` for ``systemctl status``, ``WATCHDOG=1`` at least once per period
(systemd kills and restarts the service when a period passes without one),
``STOPPING=1``, ``RELOADING=1``. See sd_notify(3).

Everything here is a no-op without ``$NOTIFY_SOCKET`` (a terminal, a test), and
nothing raises into the caller: the acquisition loop calls :meth:`Notifier.watchdog`
on every pass and must never die of a notification. A send failure is logged once
as a warning, later ones at debug level. Sends never block (``MSG_DONTWAIT``): a
full receive queue loses one notification, not a sample.

Examples
--------
>>> n = Notifier()                 # reads the environment; a no-op outside systemd
>>> n.ready(status="acquiring")    # once the driver is open and a sample arrived
False
>>> n.watchdog()                   # from the acquisition loop, each pass: rate-limited
False
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
from typing import Mapping

__all__ = ["Notifier", "watchdog_period", "notify_address"]

log = logging.getLogger("daq.notify")  # the journal's name, kept when the module moved


def notify_address(environ: Mapping[str, str] | None = None) -> str | None:
    """The socket address from ``$NOTIFY_SOCKET``, or None when unset or unusable.

    Returns a filesystem path, or an abstract-namespace address starting with NUL
    (``@name`` in the variable). Other schemes (``vsock:``) are not supported and
    give None with a warning.
    """
    env = os.environ if environ is None else environ
    value = env.get("NOTIFY_SOCKET", "")
    if not value:
        return None
    if value.startswith("@"):
        return "\0" + value[1:]
    if value.startswith("/"):
        return value
    log.warning("NOTIFY_SOCKET=%r: only AF_UNIX paths and @abstract names are supported; "
                "not notifying systemd", value)
    return None


def watchdog_period(environ: Mapping[str, str] | None = None,
                    pid: int | None = None) -> float | None:
    """The watchdog period in seconds from ``$WATCHDOG_USEC``, or None if disabled.

    None when the variable is unset, not a positive integer, or when
    ``$WATCHDOG_PID`` names another process (the watchdog belongs to the main
    process only; a child inheriting the environment must not ping for it).

    Parameters
    ----------
    environ : mapping, optional
        Defaults to ``os.environ``.
    pid : int, optional
        The process asking; defaults to ``os.getpid()``.
    """
    env = os.environ if environ is None else environ
    raw = env.get("WATCHDOG_USEC", "")
    if not raw:
        return None
    try:
        usec = int(raw)
    except ValueError:
        log.warning("WATCHDOG_USEC=%r is not an integer; watchdog disabled", raw)
        return None
    if usec <= 0:
        return None
    owner = env.get("WATCHDOG_PID", "")
    if owner:
        try:
            if int(owner) != (os.getpid() if pid is None else pid):
                return None
        except ValueError:
            log.warning("WATCHDOG_PID=%r is not a process id; watchdog disabled", owner)
            return None
    return usec / 1e6


class Notifier:
    """A connection to systemd's notify socket; every method is safe without one.

    Thread-safe: the acquisition thread pings while the main thread sends status.

    Parameters
    ----------
    environ : mapping, optional
        Where to read ``NOTIFY_SOCKET``, ``WATCHDOG_USEC`` and ``WATCHDOG_PID``
        (default ``os.environ``, read once here).
    unset_environment : bool
        Remove those variables from ``os.environ`` after reading them, so child
        processes do not talk to systemd on this service's behalf.
    ping_fraction : float
        :meth:`watchdog` sends at most once per ``ping_fraction * period``. The
        default, a quarter, keeps the gap between pings under half the period even
        when the loop calling it runs late by up to a quarter period (systemd's
        convention is a ping at least every half period).

    Attributes
    ----------
    address : str or None
        The socket address, None when not under systemd (then every call is a no-op).
    watchdog_period : float or None
        The watchdog period in seconds, None when systemd does not watch us.
    """

    def __init__(self, environ: Mapping[str, str] | None = None, *,
                 unset_environment: bool = False, ping_fraction: float = 0.25) -> None:
        if not 0.0 < ping_fraction <= 0.5:
            raise ValueError(f"ping_fraction must be in (0, 0.5], got {ping_fraction!r}")
        env = os.environ if environ is None else environ
        self.address: str | None = notify_address(env)
        self.watchdog_period: float | None = watchdog_period(env)
        if unset_environment:
            for key in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID"):
                os.environ.pop(key, None)
        self._ping_interval_ns = (int(self.watchdog_period * ping_fraction * 1e9)
                                  if self.watchdog_period else 0)
        self._last_ping_ns: int | None = None
        self._sock: socket.socket | None = None
        self._lock = threading.Lock()
        self._failed = False          # a send failed once: later failures at debug level

    # -- state ----------------------------------------------------------------------------
    @property
    def enabled(self) -> bool:
        """True when there is a notify socket to talk to."""
        return self.address is not None

    @property
    def watchdog_enabled(self) -> bool:
        """True when systemd expects ``WATCHDOG=1`` from this process."""
        return self.address is not None and self.watchdog_period is not None

    # -- the protocol ---------------------------------------------------------------------
    def notify(self, **fields: str | int) -> bool:
        """Send ``KEY=value`` assignments in one datagram; True if it was sent.

        Keys are upper-cased (``notify(ready=1, status="x")`` sends
        ``READY=1\\nSTATUS=x``). Newlines in values are replaced by spaces, since
        each line is one assignment.
        """
        if self.address is None or not fields:
            return False
        lines = []
        for key, value in fields.items():
            text = str(value).replace("\r", " ").replace("\n", " ")
            lines.append(f"{key.upper()}={text}")
        return self._send("\n".join(lines).encode("utf-8", "replace"))

    def ready(self, status: str | None = None) -> bool:
        """``READY=1``: start-up (or a reload) finished; optionally with a status."""
        fields: dict[str, str | int] = {"READY": 1}
        if status is not None:
            fields["STATUS"] = status
        return self.notify(**fields)

    def status(self, text: str) -> bool:
        """``STATUS=text``: one line shown by ``systemctl status``."""
        return self.notify(STATUS=text)

    def watchdog(self, force: bool = False) -> bool:
        """``WATCHDOG=1``, at most once per ping interval; True if a ping was sent.

        Call it from the loop whose liveness it proves, as often as you like (each
        sample): it sends only when the interval has passed, costing a clock read
        otherwise. ``force`` sends regardless of the interval.
        """
        if not self.watchdog_enabled:
            return False
        now = time.monotonic_ns()
        last = self._last_ping_ns                 # unlocked fast path: the common case
        if not force and last is not None and now - last < self._ping_interval_ns:
            return False
        with self._lock:
            last = self._last_ping_ns
            if not force and last is not None and now - last < self._ping_interval_ns:
                return False
            self._last_ping_ns = now
        sent = self._send(b"WATCHDOG=1")
        if not sent:
            with self._lock:              # retry on the next call, not an interval later
                if self._last_ping_ns == now:
                    self._last_ping_ns = last
        return sent

    def stopping(self, status: str | None = None) -> bool:
        """``STOPPING=1``: shutdown has begun (finalising a recording, say)."""
        fields: dict[str, str | int] = {"STOPPING": 1}
        if status is not None:
            fields["STATUS"] = status
        return self.notify(**fields)

    def reloading(self, status: str | None = None) -> bool:
        """``RELOADING=1`` with ``MONOTONIC_USEC``: a reload has begun; send
        :meth:`ready` when it is done.

        ``MONOTONIC_USEC`` (CLOCK_MONOTONIC) is what ``Type=notify-reload`` wants
        (systemd >= 253); older systemd ignores it, so the same call serves both.
        """
        fields: dict[str, str | int] = {
            "RELOADING": 1, "MONOTONIC_USEC": time.clock_gettime_ns(time.CLOCK_MONOTONIC) // 1000}
        if status is not None:
            fields["STATUS"] = status
        return self.notify(**fields)

    def extend_timeout(self, seconds: float) -> bool:
        """``EXTEND_TIMEOUT_USEC``: ask for ``seconds`` more before the current
        start, stop or reload times out (a long finalisation, say)."""
        return self.notify(EXTEND_TIMEOUT_USEC=max(0, int(seconds * 1e6)))

    def close(self) -> None:
        """Close the socket; safe to call twice. Later calls reopen it."""
        with self._lock:
            sock, self._sock = self._sock, None
        if sock is not None:
            sock.close()

    def __enter__(self) -> "Notifier":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        addr = None if self.address is None else self.address.replace("\0", "@", 1)
        return f"Notifier(address={addr!r}, watchdog_period={self.watchdog_period!r})"

    # -- internals ------------------------------------------------------------------------
    def _send(self, payload: bytes) -> bool:
        address = self.address
        if address is None:
            return False
        try:
            with self._lock:
                if self._sock is None:
                    self._sock = socket.socket(socket.AF_UNIX,
                                               socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                sock = self._sock
            sock.sendto(payload, socket.MSG_DONTWAIT | socket.MSG_NOSIGNAL, address)
            return True
        except OSError as exc:        # systemd gone, a full queue: never stop the caller
            level = logging.DEBUG if self._failed else logging.WARNING
            self._failed = True
            log.log(level, "cannot notify systemd at %s: %s", address.replace("\0", "@", 1), exc)
            return False
