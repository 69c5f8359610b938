"""``daqctl``: the command line for sessions, calibration, drivers and the daemon.

Each group of commands lives in its own module under ``daq.commands`` and exposes
``register(subparsers)``; handlers import heavy modules (numpy, scipy, mcap) only
when they run. ``--config FILE`` is accepted before or after the subcommand, as git
and ros2 users expect. Exit codes: 0 success, 1 a refusal or failure (one line on
stderr saying why, naming the path for a file or directory that cannot be read or
written), 2 a usage error (a group without its subcommand prints the group's help),
130 interrupted. ``daqctl`` alone prints the help and exits 0.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from typing import Any, Iterator, NoReturn, Sequence

from . import colour
from .errors import CliError

__all__ = ["main", "build_parser", "iter_parsers", "os_error_line"]

#: Command modules, in the order their commands appear in ``daqctl --help``.
COMMAND_MODULES = (
    "daq.commands.daemon",
    "daq.commands.sessions",
    "daq.commands.calibration",
    "daq.commands.store",
    "daq.commands.simulate",
    "daq.commands.drivers",
    "daq.commands.completion",
)

CONFIG_HELP = ("daemon configuration (default: $DAQD_CONFIG or /etc/daqd/daqd.toml if it "
               "exists); also accepted after the subcommand")


class Parser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose usage errors go through :mod:`daq.colour`."""

    def error(self, message: str) -> NoReturn:
        self.print_usage(sys.stderr)
        print(colour.paint(f"{self.prog}: error: {message}", "refusal", sys.stderr),
              file=sys.stderr)
        sys.exit(2)


def iter_parsers(parser: argparse.ArgumentParser) -> Iterator[argparse.ArgumentParser]:
    """``parser`` and every subcommand's parser below it, depth first in the order they
    were added (as ``--help`` lists them), each once (aliases skipped)."""
    seen: set[int] = set()

    def walk(p: argparse.ArgumentParser) -> Iterator[argparse.ArgumentParser]:
        if id(p) in seen:
            return
        seen.add(id(p))
        yield p
        for action in p._actions:
            if isinstance(action, argparse._SubParsersAction):
                for child in action.choices.values():
                    yield from walk(child)

    return walk(parser)


def _help_of(p: argparse.ArgumentParser, code: int) -> Any:
    def show(args: argparse.Namespace) -> int:
        p.print_help(sys.stdout if code == 0 else sys.stderr)
        return code
    return show


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(
        prog="daqctl",
        description="Control the shoulder DAQ daemon, its sessions and its calibration.")
    parser.add_argument("--config", metavar="FILE", help=CONFIG_HELP)
    from . import __version__
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    for p in iter_parsers(parser):
        if p is not parser:
            # SUPPRESS: a subcommand without --config keeps the one given before it
            p.add_argument("--config", metavar="FILE", default=argparse.SUPPRESS,
                           help="daemon configuration (as daqctl --config FILE)")
        groups = [a for a in p._actions if isinstance(a, argparse._SubParsersAction)]
        for g in groups:
            g.required = False
            p.set_defaults(func=_help_of(p, 0 if p is parser else 2))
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
        colour.refusal(str(exc))
        return exc.exit_code
    except OSError as exc:            # a path a command did not expect to be unreadable
        if isinstance(exc, BrokenPipeError):
            return 0
        colour.refusal(os_error_line(exc))
        return 1
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
