"""daqctl command: ``completion bash|zsh|fish``, a shell completion script.

The script is generated from daqctl's own parser by shtab, so every command and option
added later completes without a list to keep in step. Options whose metavar names a
file or directory complete paths.
"""

from __future__ import annotations

import argparse

__all__ = ["register", "SHELLS"]

SHELLS = ("bash", "zsh", "fish")
_FILE_METAVARS = {"FILE", "OUT", "PATH", "CSV", "MCAP"}
_DIR_METAVARS = {"DIR", "WORKDIR"}


def register(sub: "argparse._SubParsersAction[argparse.ArgumentParser]") -> None:
    """Add ``completion`` to ``daqctl``."""
    p = sub.add_parser(
        "completion", help="print a shell completion script",
        description="Print a completion script for bash, zsh or fish on stdout, generated "
                    "from daqctl's parser. Install it, e.g. for bash: "
                    "daqctl completion bash > ~/.local/share/bash-completion/completions/daqctl")
    p.add_argument("shell", choices=SHELLS, help="the shell to complete in")
    p.set_defaults(func=cmd_completion)


def cmd_completion(args: argparse.Namespace) -> int:
    import shtab

    from ..cli import build_parser, iter_parsers

    parser = build_parser()
    for p in iter_parsers(parser):
        for action in p._actions:
            metavar = action.metavar if isinstance(action.metavar, str) else None
            if metavar in _FILE_METAVARS:
                action.complete = shtab.FILE       # type: ignore[attr-defined]
            elif metavar in _DIR_METAVARS:
                action.complete = shtab.DIRECTORY  # type: ignore[attr-defined]
    print(shtab.complete(parser, shell=args.shell), end="")
    return 0
