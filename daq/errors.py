"""Errors the command line turns into one line on stderr and an exit code."""

from __future__ import annotations

__all__ = ["CliError"]


class CliError(Exception):
    """A refusal or failure to report as ``daqctl: <message>``, exit code 1 by default."""

    def __init__(self, message: str, exit_code: int = 1):
        super().__init__(message)
        self.exit_code = exit_code
