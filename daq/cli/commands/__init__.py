"""daqctl command groups, one module each, plus what they share: argument types, the
configuration and model a command uses, the one way to call the daemon, and the one way
to say that a configured path is missing. The calibration store's access is
:mod:`.calstore`, a fit's inputs :mod:`.fitinput`."""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ...errors import CliError
from ...labels import session_label

if TYPE_CHECKING:
    from calib.model import ShoulderModel

    from ...config import DaemonConfig

__all__ = ["positive_float", "config_of", "config_hint", "require_dir", "socket_path",
           "not_running", "daemon_call", "load_model", "base_model", "warn", "human_bytes",
           "human_duration", "session_label"]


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
    from ...config import ConfigError, load_config
    try:
        return load_config(getattr(args, "config", None))
    except ConfigError as exc:
        raise CliError(str(exc)) from None


def config_hint(args: argparse.Namespace) -> str:
    """Where daqctl took its paths from, and how to point it at the daemon's own."""
    from ...config import DEFAULT_CONFIG, resolve_config_path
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


def daemon_call(args: argparse.Namespace, cmd: str, *, timeout: float = 10.0,
                needed_by: str | None = None, **kw: Any) -> Any:
    """One request ``cmd`` to the daemon at the configured socket, its errors as a
    one-line CliError; ``needed_by`` (``--live``) ends the refusal when nothing listens."""
    from ...control import ControlError, DaemonNotRunning, request
    sock = socket_path(args)
    try:
        return request(sock, cmd, timeout=timeout, **kw)
    except DaemonNotRunning:
        refusal = not_running(args, sock)
        if needed_by is None:
            raise refusal from None
        raise CliError(f"{refusal}; {needed_by} needs the daemon") from None
    except ControlError as exc:
        raise CliError(str(exc)) from None


def load_model(path: str | Path | None) -> "ShoulderModel":
    """The model file at ``path``, else the blueprint; a bad one is a refusal."""
    from calib.model import ModelError, default_model, load_file
    try:
        return load_file(path) if path else default_model()
    except ModelError as exc:
        raise CliError(str(exc)) from None


def base_model(args: argparse.Namespace) -> "ShoulderModel":
    """``--model``, else the daemon's ``[robot] model``, else the blueprint."""
    if args.model:
        return load_model(args.model)
    return load_model(config_of(args).robot.model)


def warn(lines: list[str]) -> None:
    """Each line as a warning on stderr (:func:`daq.cli.colour.warning`)."""
    from .. import colour
    for line in lines:
        colour.warning(line)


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
