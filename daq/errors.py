"""The one exception base of ``daq/``, and the error the command line prints.

Every error ``daq`` raises on purpose -- a refusal or a failure the user can act on,
whose message is one line naming what and where (file, key, session) -- derives from
:class:`DaqError`; the command line and the daemon print those as one line, with no
traceback. Anything else reaching them (a ``TypeError``, a ``KeyError`` ...) is a
bug: it is logged with its traceback and its cause, never folded into one line. The
other rooms have their own bases (``drivers.base.DriverError``, ``calib``'s errors);
``daq`` turns those into a ``DaqError`` where it calls them.
"""

from __future__ import annotations

__all__ = ["DaqError", "CliError"]


class DaqError(Exception):
    """An expected, user-facing error in ``daq/``: its message is the whole report."""


class CliError(DaqError):
    """A refusal or failure to report as ``daqctl: <message>``, exit code 1 by default."""

    def __init__(self, message: str, exit_code: int = 1):
        super().__init__(message)
        self.exit_code = exit_code
