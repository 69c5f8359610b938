"""``daqctl``: the command line for sessions, calibration, drivers and the daemon.

Each group of commands lives in its own module under ``daq.commands`` and exposes
``register(subparsers)``; handlers import heavy modules (numpy, scipy, mcap) only
when they run. Exit codes: 0 success, 1 a refusal or failure (one line on stderr
saying why, naming the path for a file or directory that cannot be read or
written), 2 a usage error, 130 interrupted.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from typing import Sequence

from .errors import CliError

__all__ = ["main", "build_parser", "os_error_line"]

#: Command modules, in the order their commands appear in ``daqctl --help``.
COMMAND_MODULES = (
    "daq.commands.daemon",
    "daq.commands.sessions",
    "daq.commands.calibration",
    "daq.commands.store",
    "daq.commands.simulate",
    "daq.commands.drivers",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="daqctl",
        description="Control the shoulder DAQ daemon, its sessions and its calibration.")
    parser.add_argument("--config", metavar="FILE",
                        help="daemon configuration (default: $DAQD_CONFIG or "
                             "/etc/daqd/daqd.toml if it exists)")
    from . import __version__
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def os_error_line(exc: OSError) -> str:
    """One line for an ``OSError``: the path(s) it names and the system's reason."""
    where = " -> ".join(str(f) for f in (exc.filename, exc.filename2) if f is not None)
    reason = exc.strerror or str(exc)
    return f"{where}: {reason}" if where else reason


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except CliError as exc:
        print(f"daqctl: {exc}", file=sys.stderr)
        return exc.exit_code
    except OSError as exc:            # a path a command did not expect to be unreadable
        if isinstance(exc, BrokenPipeError):
            return 0
        print(f"daqctl: {os_error_line(exc)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
