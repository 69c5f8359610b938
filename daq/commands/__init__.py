"""daqctl command groups, one module each, plus what they share: argument types and the
one way to say that a configured path is missing."""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import TYPE_CHECKING

from ..errors import CliError
from ..labels import session_label

if TYPE_CHECKING:
    from ..config import DaemonConfig

__all__ = ["positive_float", "config_of", "config_hint", "require_dir", "socket_path",
           "not_running", "human_bytes", "human_duration", "session_label"]


def positive_float(text: str) -> float:
    """An argparse type: a finite number above zero (seconds, megabytes, limits)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return value


def config_of(args: argparse.Namespace) -> "DaemonConfig":
    """The configuration ``--config``/``$DAQD_CONFIG`` names; a bad one is a refusal."""
    from ..config import ConfigError, load_config
    try:
        return load_config(getattr(args, "config", None))
    except ConfigError as exc:
        raise CliError(str(exc)) from None


def config_hint(args: argparse.Namespace) -> str:
    """Where daqctl took its paths from, and how to point it at the daemon's own."""
    from ..config import DEFAULT_CONFIG, resolve_config_path
    source = resolve_config_path(getattr(args, "config", None))
    where = (f"paths from {source}" if source is not None
             else f"default paths: there is no {DEFAULT_CONFIG}")
    return (f"{where}; if daqd runs with another configuration, pass --config FILE "
            "or set $DAQD_CONFIG")


def require_dir(path: Path, what: str, args: argparse.Namespace) -> Path:
    """``path`` if it is a directory; else a refusal naming it as missing (not empty).

    ``what`` says which directory it is ("state directory", "sessions directory").
    When ``--state-dir`` gave it, the hint is about that option instead of the
    configuration.
    """
    if path.is_dir():
        return path
    state = "is not a directory" if path.exists() else "does not exist"
    hint = ("given by --state-dir" if getattr(args, "state_dir", None)
            else config_hint(args))
    raise CliError(f"{what} {path} {state} ({hint})")


def socket_path(args: argparse.Namespace) -> Path:
    """The daemon's control socket, from the configuration."""
    return config_of(args).paths.socket_path


def not_running(args: argparse.Namespace, sock: Path) -> CliError:
    """The refusal for a socket nobody listens on, naming a missing directory as such."""
    if not sock.parent.is_dir():
        what = f"its runtime directory {sock.parent} does not exist"
    elif not sock.exists():
        what = f"no control socket at {sock}"
    else:
        what = f"nothing listens on {sock}"
    return CliError(f"daqd is not running: {what} ({config_hint(args)})")


def human_bytes(n: float | None) -> str:
    """A size as people read it (decimal units, as ``mcap info`` and ``df -H``)."""
    if n is None:
        return "?"
    for unit in ("B", "kB", "MB", "GB"):
        if abs(n) < 1000:
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000
    return f"{n:.1f} TB"


def human_duration(seconds: float) -> str:
    """``42.3 s``, ``5m 00.1s``, ``2h 03m 04s``."""
    if seconds < 60:
        return f"{seconds:.1f} s"
    m, s = divmod(seconds, 60)
    if m < 60:
        return f"{int(m)}m {s:04.1f}s"
    h, m = divmod(int(m), 60)
    return f"{h}h {m:02d}m {int(s):02d}s"
