"""The daemon's TOML configuration: ``[driver]``, ``[paths]`` and their defaults.

Both ``daqd --config FILE`` and ``daqctl --config FILE`` read it, so they agree on
the state directory (sessions, calibrations) and the control socket. Unknown keys
and bad values are refused with the key named.
"""

from __future__ import annotations

import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = ["ConfigError", "Paths", "DaemonConfig", "load_config", "resolve_config_path",
           "DEFAULT_CONFIG", "DEFAULT_STATE_DIR", "DEFAULT_RUNTIME_DIR"]

DEFAULT_CONFIG = Path("/etc/daqd/daqd.toml")
DEFAULT_STATE_DIR = Path("/var/lib/daqd")
DEFAULT_RUNTIME_DIR = Path("/run/daqd")


class ConfigError(ValueError):
    """A configuration file that cannot be used; the message names file and key."""


@dataclass(frozen=True)
class Paths:
    state_dir: Path = DEFAULT_STATE_DIR
    runtime_dir: Path = DEFAULT_RUNTIME_DIR

    @property
    def sessions_dir(self) -> Path:
        return self.state_dir / "sessions"

    @property
    def calibrations_dir(self) -> Path:
        return self.state_dir / "calibrations"

    @property
    def socket_path(self) -> Path:
        return self.runtime_dir / "daqd.sock"


@dataclass(frozen=True)
class DaemonConfig:
    """The parsed configuration. ``driver`` is the raw ``[driver]`` table; the driver
    validates its own keys."""

    paths: Paths = field(default_factory=Paths)
    driver: dict[str, Any] = field(default_factory=lambda: {"name": "sim"})
    extra: dict[str, Any] = field(default_factory=dict)
    source: str | None = None


def resolve_config_path(path: str | os.PathLike | None) -> Path | None:
    """The file to read: the argument, else $DAQD_CONFIG, else the system default if present."""
    if path:
        return Path(path)
    env = os.environ.get("DAQD_CONFIG")
    if env:
        return Path(env)
    return DEFAULT_CONFIG if DEFAULT_CONFIG.exists() else None


def load_config(path: str | os.PathLike | None = None) -> DaemonConfig:
    """Read the configuration (or the defaults when there is no file)."""
    p = resolve_config_path(path)
    if p is None:
        return DaemonConfig()
    try:
        doc = tomllib.loads(p.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read configuration: {exc.strerror or exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}") from None
    return parse_config(doc, source=str(p))


def parse_config(doc: dict[str, Any], source: str = "<config>") -> DaemonConfig:
    known = {"driver", "paths"}
    extra = {k: v for k, v in doc.items() if k not in known}
    paths_doc = doc.get("paths", {})
    if not isinstance(paths_doc, dict):
        raise ConfigError(f"{source}: key paths: expected a table")
    base = Path(source).parent if source and not source.startswith("<") else Path.cwd()
    kw: dict[str, Path] = {}
    for key, value in paths_doc.items():
        if key not in ("state_dir", "runtime_dir"):
            raise ConfigError(f"{source}: unknown key paths.{key} "
                              "(expected state_dir, runtime_dir)")
        if not isinstance(value, str) or not value:
            raise ConfigError(f"{source}: key paths.{key}: expected a path string, got {value!r}")
        kw[key] = (base / value) if not os.path.isabs(value) else Path(value)
    driver = doc.get("driver", {"name": "sim"})
    if not isinstance(driver, dict):
        raise ConfigError(f"{source}: key driver: expected a table")
    return DaemonConfig(paths=Paths(**kw), driver=dict(driver), extra=extra, source=source)
