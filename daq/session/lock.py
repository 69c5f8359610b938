"""The state lock: one daemon per sessions directory."""

from __future__ import annotations

import fcntl
import os
from pathlib import Path

from .index import SessionError

__all__ = ["StateLock"]


class StateLock:
    """An exclusive ``flock`` on the sessions directory, held by the daemon while it runs.

    It keeps a second daemon on the same ``state_dir`` from recovering (and so
    replacing) the file the first is writing, and lets ``daqctl sessions recover``
    refuse to touch a session that is being recorded.
    """

    def __init__(self, sessions_dir: Path) -> None:
        self.sessions_dir = Path(sessions_dir)
        self._fd: int | None = None

    def acquire(self) -> None:
        """Take the lock.

        Raises
        ------
        SessionError
            Another process (a running daqd) holds it.
        """
        self.sessions_dir.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.sessions_dir, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise SessionError(f"another daqd is using {self.sessions_dir}") from None
        self._fd = fd

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    @staticmethod
    def held(sessions_dir: Path) -> bool:
        """True when a running daemon holds the lock on ``sessions_dir``."""
        try:
            fd = os.open(sessions_dir, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
        except OSError:
            return False
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
            return False
        except BlockingIOError:
            return True
        finally:
            os.close(fd)
