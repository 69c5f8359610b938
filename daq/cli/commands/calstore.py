"""The calibration store as the commands reach it: where it is (``--state-dir``, else the
configuration), its errors as one-line refusals, and telling a running daemon that the
active version changed. ``recalibrate`` and ``calib ...`` share these."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, TypeVar

from ...errors import CliError
from . import config_of, warn

if TYPE_CHECKING:  # heavy modules load only when a command runs
    from calib.store import CalibrationStore

__all__ = ["add_state_dir", "state_dir", "open_store", "store_call", "notify_daemon"]

_T = TypeVar("_T")


def add_state_dir(p: argparse.ArgumentParser) -> None:
    """``--state-dir DIR``: the state directory holding ``calibrations/``."""
    p.add_argument("--state-dir", metavar="DIR",
                   help="daemon state directory holding calibrations/ (default: [paths] "
                        "state_dir of --config, else /var/lib/daqd)")


def state_dir(args: argparse.Namespace) -> Path:
    """``--state-dir``, else ``[paths] state_dir`` of the configuration."""
    if getattr(args, "state_dir", None):
        return Path(args.state_dir)
    return config_of(args).paths.state_dir


def open_store(args: argparse.Namespace) -> "CalibrationStore":
    """The calibration store of :func:`state_dir`."""
    from calib.store import CalibrationStore
    return CalibrationStore(state_dir(args))


def store_call(fn: Callable[..., _T], *args: Any) -> _T:
    """``fn(*args)``, a store call, with a :class:`StoreError` as a one-line CliError."""
    from calib.store import StoreError
    try:
        return fn(*args)
    except StoreError as exc:
        raise CliError(str(exc)) from None


def notify_daemon(args: argparse.Namespace, state_dir: Path, version: int) -> str | None:
    """Ask a running daemon to load the active calibration (``version``); never fails.

    Only when the version went into the daemon's own state directory. Returns None
    when there is no daemon to tell, else one line saying what it did: the version it
    has in force, or plainly that it could not load ``version`` and why (then also a
    warning on stderr).
    """
    from ...config import ConfigError, load_config
    try:
        paths = load_config(args.config).paths
    except ConfigError:
        return None
    if paths.state_dir.resolve() != state_dir.resolve() or not paths.socket_path.exists():
        return None
    from ...control import ControlError, request              # only with a daemon to tell
    try:
        reply = request(paths.socket_path, "reload", timeout=5.0)
    except ControlError as exc:
        line = (f"the running daemon could not load v{version}: {exc}; it keeps the "
                "calibration it had (see daqctl status)")
    except (OSError, ValueError) as exc:
        line = (f"the running daemon at {paths.socket_path} could not be told to load "
                f"v{version}: {getattr(exc, 'strerror', None) or exc} (run daqctl reload)")
    else:
        got = reply.get("version") if isinstance(reply, dict) else None
        if got == version and reply.get("in_force"):
            return f"the running daemon was told to reload: v{version} in force"
        if got == version:
            return (f"the running daemon was told to reload: v{version} loaded, in force "
                    "from its acquisition loop's next pass")
        line = (f"the running daemon did not take v{version}: it reports "
                f"{'v' + str(got) if got else 'no calibration'} in force (see daqctl status)")
    warn([line])
    return line
