"""The daemon's TOML configuration: ``[driver]``, ``[paths]``, ``[robot]``, ``[session]``,
``[control]``, ``[foxglove]``, ``[metrics]`` and their defaults.

Both ``daqd --config FILE`` and ``daqctl --config FILE`` read it, so they agree on
the state directory (sessions, calibrations) and the control socket. Unknown tables,
unknown keys and bad values are refused with the key named (``file: key session.x:
...``); the ``[driver]`` table is checked by the driver it names.
"""

from __future__ import annotations

import math
import os
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from .errors import DaqError

__all__ = ["ConfigError", "Paths", "RobotInfo", "SessionSettings", "ControlSettings",
           "CalibrationSettings", "AUTO_MODES",
           "FoxgloveSettings", "MetricsSettings", "DaemonConfig", "load_config",
           "parse_config", "resolve_config_path",
           "DEFAULT_CONFIG", "DEFAULT_STATE_DIR", "DEFAULT_RUNTIME_DIR"]

DEFAULT_CONFIG = Path("/etc/daqd/daqd.toml")
DEFAULT_STATE_DIR = Path("/var/lib/daqd")
DEFAULT_RUNTIME_DIR = Path("/run/daqd")


class ConfigError(DaqError, ValueError):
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
class RobotInfo:
    """``[robot]``: who and what a session belongs to (written as MCAP metadata).

    ``model``: a shoulder model TOML (spec section 1) to use as the base model instead
    of the built-in blueprint; the active calibration is applied on top of it.
    ``name``: the device's name in Foxglove's data platform (the ``foxglove`` metadata
    record's ``deviceName``; empty: the host name). ``id_set``: whether the file names
    ``id`` (then it is the record's ``deviceId``; the default ``shoulder`` is no device's).
    """

    id: str = "shoulder"
    operator: str = ""
    model: Path | None = None
    name: str = ""
    id_set: bool = False


@dataclass(frozen=True)
class SessionSettings:
    """``[session]``: how sessions are written.

    ``chunk_seconds``: an open MCAP chunk is closed and written at least this often,
    so a kill -9 or power loss costs at most about this much data (plus the queue).
    ``chunk_size_kb``: a chunk is also closed when it grows past this size.
    ``fsync``: ``"chunk"`` fsyncs the file after every chunk (power-loss safe),
    ``"close"`` only when the file is finished (the page cache survives a kill -9,
    not a power cut). ``queue_samples``: samples buffered between the acquisition
    loop and the writer (a slow disk fills it; overflows are counted and logged).
    ``split_duration_s`` / ``split_size_mb``: default file splitting, 0 = off, else at
    least :data:`MIN_SPLIT_DURATION_S` / :data:`MIN_SPLIT_SIZE_MB`.
    ``min_free_mb``: a recording pauses (its part finished cleanly) when the sessions'
    file system has less free space than this, and goes on in a new part when space
    returns. ``keep_days`` / ``max_total_gb``: opt-in retention (0 = off): the oldest
    sessions are deleted beyond that age or total size, never one a calibration version
    was fitted from.
    """

    chunk_seconds: float = 0.75
    chunk_size_kb: int = 256
    fsync: str = "chunk"
    queue_samples: int = 6000
    split_duration_s: float = 0.0
    split_size_mb: float = 0.0
    min_free_mb: float = 100.0
    keep_days: float = 0.0
    max_total_gb: float = 0.0


#: Smallest split limits: a part per half second or per 100 kB at most (0 turns splitting off).
MIN_SPLIT_DURATION_S = 0.5
MIN_SPLIT_SIZE_MB = 0.1


def _off_or_at_least(lo: float, hi: float) -> Callable[[str, Any], Any]:
    """0 (off), or a number in [lo, hi]."""
    number = _number(lo, hi)

    def check(key: str, v: Any) -> Any:
        if not isinstance(v, bool) and isinstance(v, (int, float)) and v == 0:
            return 0.0
        try:
            return number(key, v)
        except ValueError:
            raise ValueError(f"expected 0 (off) or a number in [{lo:g}, {hi:g}], "
                             f"got {v!r}") from None
    return check


@dataclass(frozen=True)
class ControlSettings:
    """``[control]``: the Unix control socket.

    ``socket_mode``: permissions as an octal string, ``"0660"`` or stricter (group
    members may use ``daqctl``; others may not). ``max_request_bytes``: a longer
    request line is refused. ``max_clients``: connections served at once.
    """

    socket_mode: int = 0o660
    max_request_bytes: int = 4096
    max_clients: int = 8


#: ``[calibration] auto``'s modes (docs/calibration.md, "Autonomous calibration").
AUTO_MODES = ("off", "propose", "activate")


@dataclass(frozen=True)
class CalibrationSettings:
    """``[calibration]``: the live calibration job (``daqctl recalibrate --live``) and
    the autonomous calibration.

    ``worker_stall_s``: a worker process that says nothing for this long (a stopped or
    hung process) is killed (the job fails saying so; the auto-calibrator's is started
    again). ``auto``: ``"off"``; ``"propose"``: daqd collects operating poses and, when
    the drift watch names an LVDT, fits it and writes a proposed version (not active);
    ``"activate"``: as propose, and a proposal within ``auto_plausible_mm`` of the
    active version becomes active by itself. ``auto_window_h``: poses older than this
    leave the collected set first."""

    worker_stall_s: float = 120.0
    auto: str = "off"
    auto_window_h: float = 24.0
    auto_plausible_mm: float = 1.0


@dataclass(frozen=True)
class FoxgloveSettings:
    """``[foxglove]``: the live view (``daqd-foxglove``, docs/daemon.md). ``listen``:
    ``"HOST:PORT"`` for the Foxglove WebSocket server, an IP literal (loopback unless
    you mean it: the protocol has no authentication); None, the default: off."""

    listen: tuple[str, int] | None = None


@dataclass(frozen=True)
class MetricsSettings:
    """``[metrics]``: ``textfile``, a ``*.prom`` file daqd rewrites with its status
    counters for node_exporter's textfile collector; None, the default: off."""

    textfile: Path | None = None


@dataclass(frozen=True)
class DaemonConfig:
    """The parsed configuration. ``driver`` is the raw ``[driver]`` table; the driver
    validates its own keys. ``text`` is the file as read (recorded in sessions)."""

    paths: Paths = field(default_factory=Paths)
    driver: dict[str, Any] = field(default_factory=lambda: {"name": "sim"})
    extra: dict[str, Any] = field(default_factory=dict)
    source: str | None = None
    robot: RobotInfo = field(default_factory=RobotInfo)
    session: SessionSettings = field(default_factory=SessionSettings)
    control: ControlSettings = field(default_factory=ControlSettings)
    calibration: CalibrationSettings = field(default_factory=CalibrationSettings)
    foxglove: FoxgloveSettings = field(default_factory=FoxgloveSettings)
    metrics: MetricsSettings = field(default_factory=MetricsSettings)
    text: str = ""


def resolve_config_path(path: str | os.PathLike[str] | None) -> Path | None:
    """The file to read: the argument, else $DAQD_CONFIG, else the system default if present."""
    if path:
        return Path(path)
    env = os.environ.get("DAQD_CONFIG")
    if env:
        return Path(env)
    return DEFAULT_CONFIG if DEFAULT_CONFIG.exists() else None


def load_config(path: str | os.PathLike[str] | None = None) -> DaemonConfig:
    """Read the configuration (or the defaults when there is no file).

    Raises
    ------
    ConfigError
        The file cannot be read, is not TOML, or has an unknown key or a bad value.
    """
    p = resolve_config_path(path)
    if p is None:
        return DaemonConfig()
    try:
        text = p.read_text(encoding="utf-8")
        doc = tomllib.loads(text)
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read configuration: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{p}: not UTF-8 text: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}") from None
    return parse_config(doc, source=str(p), text=text)


# -- value checks -----------------------------------------------------------------------

def _number(lo: float, hi: float, *, integer: bool = False, lo_open: bool = False
            ) -> Callable[[str, Any], Any]:
    def check(key: str, v: Any) -> Any:
        kind = "an integer" if integer else "a number"
        ok_type = isinstance(v, int) if integer else isinstance(v, (int, float))
        if isinstance(v, bool) or not ok_type or not math.isfinite(v):
            raise ValueError(f"expected {kind}, got {v!r}")
        if v < lo or v > hi or (lo_open and v == lo):
            left = "(" if lo_open else "["
            raise ValueError(f"expected {kind} in {left}{lo:g}, {hi:g}], got {v!r}")
        return int(v) if integer else float(v)
    return check


def _text(max_len: int) -> Callable[[str, Any], Any]:
    def check(key: str, v: Any) -> Any:
        if not isinstance(v, str):
            raise ValueError(f"expected a string, got {v!r}")
        if len(v) > max_len or any(ord(ch) < 32 for ch in v):
            raise ValueError(f"expected at most {max_len} printable characters, got {v!r}")
        return v
    return check


def _choice(*values: str) -> Callable[[str, Any], Any]:
    def check(key: str, v: Any) -> Any:
        if v not in values:
            raise ValueError(f"expected one of {', '.join(map(repr, values))}, got {v!r}")
        return v
    return check


def _mode(key: str, v: Any) -> int:
    if not isinstance(v, str) or not re.fullmatch(r"0?[0-7]{3}", v):
        raise ValueError(f"expected an octal string such as \"0660\", got {v!r}")
    mode = int(v, 8)
    if mode & 0o117:
        raise ValueError(f"must not give others access or execute bits (0660 or stricter), "
                         f"got {v!r}")
    return mode


def _listen(key: str, v: Any) -> tuple[str, int]:
    import ipaddress
    if not isinstance(v, str) or ":" not in v:
        raise ValueError(f"expected \"HOST:PORT\" such as \"127.0.0.1:8765\", got {v!r}")
    host, _, port = v.rpartition(":")
    host = host.removeprefix("[").removesuffix("]")
    try:
        ipaddress.ip_address(host)
    except ValueError:
        raise ValueError(f"expected an IP address before the port (\"127.0.0.1:8765\"), "
                         f"got {v!r}") from None
    if not port.isdigit() or not 1 <= int(port) <= 65535:
        raise ValueError(f"expected a port in [1, 65535] after the host, got {v!r}")
    return host, int(port)


def _prom_file(key: str, v: Any) -> str:
    if not isinstance(v, str) or not v.endswith(".prom") or len(v) > 4096:
        raise ValueError(f"expected a path ending in .prom (node_exporter's textfile "
                         f"collector reads only those), got {v!r}")
    return v


_SCHEMAS: dict[str, dict[str, Callable[[str, Any], Any]]] = {
    "robot": {"id": _text(64), "operator": _text(128), "model": _text(4096), "name": _text(64)},
    "session": {
        "chunk_seconds": _number(0.05, 10.0),
        "chunk_size_kb": _number(4, 65536, integer=True),
        "fsync": _choice("chunk", "close"),
        "queue_samples": _number(10, 10_000_000, integer=True),
        "split_duration_s": _off_or_at_least(MIN_SPLIT_DURATION_S, 1e7),
        "split_size_mb": _off_or_at_least(MIN_SPLIT_SIZE_MB, 1e6),
        "min_free_mb": _number(0.0, 1e7),
        "keep_days": _number(0.0, 1e5),
        "max_total_gb": _number(0.0, 1e6),
    },
    "calibration": {"worker_stall_s": _number(5.0, 3600.0), "auto": _choice(*AUTO_MODES),
                    # at least a few minutes of motion; at most a year
                    "auto_window_h": _number(0.05, 8760.0),
                    # a move the size of the sensors' span is no slip
                    "auto_plausible_mm": _number(0.0, 10.0, lo_open=True)},
    "foxglove": {"listen": _listen},
    "metrics": {"textfile": _prom_file},
    "control": {
        "socket_mode": _mode,
        "max_request_bytes": _number(256, 1 << 20, integer=True),
        "max_clients": _number(1, 256, integer=True),
    },
}


def _table(doc: dict[str, Any], name: str, source: str) -> dict[str, Any]:
    raw = doc.get(name, {})
    if not isinstance(raw, dict):
        raise ConfigError(f"{source}: key {name}: expected a table")
    allowed = _SCHEMAS[name]
    out: dict[str, Any] = {}
    for key, value in raw.items():
        if key not in allowed:
            raise ConfigError(f"{source}: unknown key {name}.{key} "
                              f"(expected one of: {', '.join(allowed)})")
        try:
            out[key] = allowed[key](key, value)
        except ValueError as exc:
            raise ConfigError(f"{source}: key {name}.{key}: {exc}") from None
    return out


def _resolve(base: Path, value: str) -> Path:
    return Path(value) if os.path.isabs(value) else base / value


def parse_config(doc: dict[str, Any], source: str = "<config>", text: str = ""
                 ) -> DaemonConfig:
    """Check a parsed TOML document and build the configuration (relative paths are
    taken from the file's directory).

    Raises
    ------
    ConfigError
        Naming the unknown table or key, or the bad value and what was expected.
    """
    known = ("driver", "paths", *_SCHEMAS)
    for key in doc:
        if key not in known:
            raise ConfigError(f"{source}: unknown key {key} "
                              f"(expected tables: {', '.join(known)})")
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
        kw[key] = _resolve(base, value)
    driver = doc.get("driver", {"name": "sim"})
    if not isinstance(driver, dict):
        raise ConfigError(f"{source}: key driver: expected a table")
    robot = _table(doc, "robot", source)
    if "model" in robot:
        robot["model"] = _resolve(base, robot["model"])
    session = _table(doc, "session", source)
    control = _table(doc, "control", source)
    calibration = _table(doc, "calibration", source)
    foxglove = _table(doc, "foxglove", source)
    metrics = _table(doc, "metrics", source)
    if "textfile" in metrics:
        metrics["textfile"] = _resolve(base, metrics["textfile"])
    return DaemonConfig(paths=Paths(**kw), driver=dict(driver), source=source,
                        robot=RobotInfo(**robot, id_set="id" in robot), session=SessionSettings(**session),
                        control=ControlSettings(**control),
                        calibration=CalibrationSettings(**calibration),
                        foxglove=FoxgloveSettings(**foxglove),
                        metrics=MetricsSettings(**metrics), text=text)
