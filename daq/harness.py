"""One daqd process driven from outside: write its configuration, start it until it is
sampling, call it over the control socket or through ``daqctl``, stop it.

The demo, the tests and the benches all need exactly this, and each used to write its
own: one copy here means one place that knows how long a start may take, which
environment a child daemon must not inherit (systemd's ``NOTIFY_SOCKET``, the
operator's ``DAQD_CONFIG``) and that a daemon which ignores SIGTERM is killed rather
than left behind. It starts the programs by their module names, as a separate process
each, and imports neither.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any

from .control import request

__all__ = ["Daqd", "DaqdError", "config_text"]

#: Variables a child daqd must not inherit: they point at this process's supervisor
#: and configuration, not the child's.
_NOT_INHERITED = ("NOTIFY_SOCKET", "DAQD_CONFIG")
#: Lines of the daemon's log an error carries.
_TAIL_LINES = 20


class DaqdError(RuntimeError):
    """daqd did not start sampling, or a ``daqctl`` run failed; the message ends with the
    log's last lines."""


def config_text(driver: str = 'name = "sim"\nseed = 3', extra: str = "",
                robot_id: str = "rig-7", operator: str = "tester") -> str:
    """A minimal daqd.toml: ``driver``'s keys under ``[driver]``, the state and control
    socket beside the file, the robot's identity, then ``extra`` verbatim."""
    return (f"[driver]\n{driver}\n\n[paths]\nstate_dir = \"state\"\n"
            f"runtime_dir = \"run\"\n\n[robot]\nid = \"{robot_id}\"\n"
            f"operator = \"{operator}\"\n{extra}")


class Daqd:
    """A daqd process on a configuration in ``work``, and daqctl against it.

    ``text`` is the whole configuration (default: :func:`config_text` of ``driver`` and
    ``extra``); a ``config`` that exists already is used as it is. ``socket`` and
    ``state`` are where that configuration puts them (default: ``run/daqd.sock`` and
    ``state`` beside it). ``command`` replaces ``python -m daq.daemon`` (e.g. the
    installed ``daqd`` script, or a launcher in front of it); ``env`` is added to the
    inherited environment, a value of None removing the variable. ``stop_timeout``:
    how long :meth:`stop` (and the end of a ``with``) waits before it kills.
    """

    def __init__(self, work: Path, driver: str = 'name = "sim"\nseed = 3', extra: str = "",
                 *, text: str | None = None, config: Path | None = None,
                 socket: Path | None = None, state: Path | None = None,
                 log: Path | None = None, command: Sequence[str] | None = None,
                 env: Mapping[str, str | None] | None = None, cwd: Path | None = None,
                 stop_timeout: float = 30.0) -> None:
        self.work = Path(work)
        self.config = config or self.work / "daqd.toml"
        if text is not None or not self.config.exists():
            self.config.write_text(config_text(driver, extra) if text is None else text,
                                   encoding="utf-8")
        self.state = state or self.work / "state"
        self.sessions = self.state / "sessions"
        self.socket = socket or self.work / "run" / "daqd.sock"
        self.log = log or self.work / "daqd.log"
        self.command = list(command or [sys.executable, "-m", "daq.daemon"])
        self.env = dict(env or {})
        self.cwd = cwd
        self.stop_timeout = stop_timeout
        self.proc: subprocess.Popen[bytes] | None = None

    def _environment(self) -> dict[str, str]:
        env = {k: v for k, v in os.environ.items() if k not in _NOT_INHERITED}
        for k, v in self.env.items():
            if v is None:
                env.pop(k, None)
            else:
                env[k] = v
        return env

    def log_tail(self, lines: int = _TAIL_LINES) -> str:
        """The daemon log's last ``lines`` lines ('' before it has written any)."""
        try:
            text = self.log.read_text(encoding="utf-8", errors="replace")
        except FileNotFoundError:
            return ""
        return "\n".join(text.splitlines()[-lines:])

    def _failed(self, what: str) -> DaqdError:
        tail = self.log_tail()
        return DaqdError(f"{what}; see {self.log}" + (f"\n{tail}" if tail else ""))

    def spawn(self) -> "Daqd":
        """Start the process and return at once (to time its start-up from outside)."""
        with open(self.log, "ab") as log:
            self.proc = subprocess.Popen([*self.command, "--config", str(self.config)],
                                         stdout=log, stderr=log, stdin=subprocess.DEVNULL,
                                         env=self._environment(), cwd=self.cwd)
        return self

    def start(self, timeout: float = 30.0, samples: int = 1) -> "Daqd":
        """Start daqd; return once its socket answers with ``samples`` samples in.

        Raises
        ------
        DaqdError
            It exited, or was not sampling within ``timeout`` s (it is then killed).
        """
        self.spawn()
        assert self.proc is not None
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise self._failed(f"daqd exited with code {self.proc.returncode} at start")
            try:
                if request(self.socket, "status", timeout=2.0)["samples"] >= samples:
                    return self
            except Exception:  # noqa: BLE001 - not up yet: no socket, or not answering
                pass
            time.sleep(0.1)
        self.close()
        raise self._failed(f"daqd did not start acquiring within {timeout:g} s")

    @property
    def pid(self) -> int:
        assert self.proc is not None, "daqd was not started"
        return self.proc.pid

    def call(self, cmd: str, **kw: Any) -> Any:
        """One control request (:func:`daq.control.request`)."""
        return request(self.socket, cmd, **kw)

    def ctl(self, *args: str, check: bool = True,
            timeout: float = 120.0) -> subprocess.CompletedProcess[str]:
        """``daqctl --config CONFIG ARGS`` as its own process; with ``check``, an exit
        code other than 0 raises :class:`DaqdError` with daqctl's stderr."""
        r = subprocess.run([sys.executable, "-m", "daq.cli", "--config", str(self.config),
                            *args], capture_output=True, text=True, timeout=timeout,
                           env=self._environment(), cwd=self.cwd)
        if check and r.returncode != 0:
            raise DaqdError(f"daqctl {' '.join(args)} exited {r.returncode}: {r.stderr}")
        return r

    def wait_idle(self, timeout: float) -> None:
        """Wait until the recording ended by itself (its duration)."""
        deadline = time.monotonic() + timeout
        while self.call("status")["recording"]["recording"]:
            if time.monotonic() > deadline:
                raise DaqdError(f"the recording did not end by itself within {timeout:g} s")
            time.sleep(0.2)

    def stop(self, sig: int = signal.SIGTERM, timeout: float | None = None) -> int:
        """Send ``sig`` and return the exit code; a daemon still running ``timeout`` s
        (default ``stop_timeout``) later is killed (its code is then -9)."""
        assert self.proc is not None, "daqd was not started"
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                return self.proc.wait(self.stop_timeout if timeout is None else timeout)
            except subprocess.TimeoutExpired:
                self.close()
        return self.proc.returncode

    def close(self) -> None:
        """Kill the daemon if it still runs (the end of a test, whatever happened)."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()

    def __enter__(self) -> "Daqd":
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if self.proc is not None:
            self.stop()
