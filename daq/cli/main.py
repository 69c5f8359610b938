"""``daqctl``: the command line for sessions, calibration, drivers and the daemon.

Each group of commands lives in its own module under ``daq.cli.commands`` and exposes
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
from ..errors import CliError

__all__ = ["main", "build_parser", "iter_parsers", "os_error_line"]

#: Command modules, in the order their commands appear in ``daqctl --help``, with the
#: top-level commands each registers (tests/test_cli_usage.py checks this against what
#: they register), so that ``daqctl COMMAND`` imports and builds only its own module.
COMMAND_MODULES: dict[str, tuple[str, ...]] = {
    "daq.cli.commands.operate": ("status", "record", "tail", "reload", "demo"),
    "daq.cli.commands.sessions": ("sessions",),
    "daq.cli.commands.calibration": ("recalibrate",),
    "daq.cli.commands.store": ("calib",),
    "daq.cli.commands.simulate": ("simulate",),
    "daq.cli.commands.drivers": ("drivers", "emulate-board"),
    "daq.cli.commands.completion": ("completion",),
}

CONFIG_HELP = ("daemon configuration (default: $DAQD_CONFIG or /etc/daqd/daqd.toml if it "
               "exists); also accepted after the subcommand")


class Parser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose usage errors go through :mod:`daq.cli.colour`."""

    def error(self, message: str) -> NoReturn:
        self.print_usage(sys.stderr)
        print(colour.paint(f"{self.prog}: error: {message}{self._did_you_mean(message)}",
                           "refusal", sys.stderr), file=sys.stderr)
        sys.exit(2)

    def _did_you_mean(self, message: str) -> str:
        """For a mistyped command or choice (``daqctl stauts``): the nearest names."""
        import difflib
        import re
        typed = re.search(r"invalid choice: '([^']*)'", message)
        if typed is None:
            return ""
        for action in self._actions:
            choices = [str(c) for c in (action.choices or ())]
            if typed.group(1) in choices or not choices:
                continue
            near = difflib.get_close_matches(typed.group(1), choices, n=3, cutoff=0.6)
            if near and any(f"'{c}'" in message or c in message for c in near):
                return "; did you mean " + " or ".join(f"'{c}'" for c in near) + "?"
        return ""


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


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The ``daqctl`` parser: every command, or with ``command`` (a top-level command's
    name) only the module registering it, so a command's start-up does not pay for the
    others' imports and parsers. An unknown ``command`` gets every command (its usage
    error then lists them)."""
    modules = [m for m, names in COMMAND_MODULES.items() if command in names] \
        or list(COMMAND_MODULES)
    parser = Parser(
        prog="daqctl",
        description="Control the shoulder DAQ daemon, its sessions and its calibration.")
    parser.add_argument("--config", metavar="FILE", help=CONFIG_HELP)
    from .. import __version__
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in modules:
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


def command_word(argv: Sequence[str]) -> str | None:
    """The top-level command named in ``argv``: its first word that is neither an
    option nor the value of ``--config``; None when there is none."""
    words = iter(argv)
    for w in words:
        if w == "--config":
            next(words, None)
        elif not w.startswith("-"):
            return w
    return None


def main(argv: Sequence[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser(command_word(argv)).parse_args(argv)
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

