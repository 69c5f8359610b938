"""``daqd``'s answer to ``status``: one snapshot of the daemon, as records, rendered to
the JSON that ``daqctl status``, the metrics file and scripts read.

The records hold each reading once (the counters above all: the driver's, the writer
queue's, the loop's, read together, then shown as ``driver_stats``, ``drops``,
``counters`` and what moved); :meth:`DaemonStatus.as_json` only arranges them, in the
order and under the keys the JSON has always had (docs/daemon.md).
"""

from __future__ import annotations

import dataclasses
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..diagnosis import Movement, problems

__all__ = ["Counters", "CalibrationInForce", "DiskUsage", "DaemonStatus"]


@dataclass(frozen=True)
class Counters:
    """Every counter that can move: the driver's, the writer queue's, the loop's, and
    the session writer threads that died (read once per snapshot)."""

    driver: dict[str, int]
    queue_overflows: int
    loop_errors: int
    writer_deaths: int

    def as_dict(self) -> dict[str, int]:
        """Flat, as :class:`~daq.diagnosis.CounterWatch` and ``status.counters`` take them."""
        return {**self.driver, "queue_overflows": self.queue_overflows,
                "loop_errors": self.loop_errors, "writer_deaths": self.writer_deaths}


@dataclass(frozen=True)
class CalibrationInForce:
    """The calibration ``status`` names, and why the active one is not in force (None:
    it is)."""

    version: int | None
    label: str
    source: str
    problem: str | None


@dataclass(frozen=True)
class DiskUsage:
    """The state directory's file system (None each when it cannot be read)."""

    free_bytes: int | None
    total_bytes: int | None

    @classmethod
    def of(cls, path: Path) -> DiskUsage:
        try:
            du = shutil.disk_usage(path)
        except OSError:
            return cls(None, None)
        return cls(du.free, du.total)


@dataclass(frozen=True)
class DaemonStatus:
    """One snapshot of the running daemon; :meth:`as_json` is the ``status`` answer."""

    pid: int
    version: str
    uptime_s: float
    driver: str
    counters: Counters
    rate_hz: float
    samples: int
    last_error: str | None                    # the acquisition loop's
    moved: Movement
    calibration: CalibrationInForce
    calibration_health: dict[str, Any] | None
    recording: dict[str, Any]                 # :meth:`daq.daemon.recorder.Recorder.status`
    disk: DiskUsage
    live_stream: dict[str, Any]
    calibration_job: dict[str, Any] | None
    state_dir: Path
    socket: Path
    auto: dict[str, Any] | None = None        # :meth:`daq.daemon.autocal.AutoCalibration.status`

    def as_json(self) -> dict[str, Any]:
        c = self.counters
        st = c.driver
        return {
            "pid": self.pid, "version": self.version, "uptime_s": round(self.uptime_s, 1),
            "driver": self.driver, "driver_stats": st,
            "rate_hz": round(self.rate_hz, 3), "samples": self.samples,
            "drops": {"missing": st.get("missing", 0), "gaps": st.get("gaps", 0),
                      "queue_overflows": c.queue_overflows},
            "crc_errors": st.get("crc_errors", 0), "faults": st.get("faults", 0),
            "loop_errors": c.loop_errors, "last_error": self.last_error,
            "counters": c.as_dict(),
            "moving": {"span_s": self.moved.span_s, "grew": self.moved.grew},
            "problems": [p.message for p in problems(self.moved)],
            "calibration": dataclasses.asdict(self.calibration),
            "calibration_health": self.calibration_health,
            "recording": self.recording, "disk": dataclasses.asdict(self.disk),
            "live_stream": self.live_stream,
            "calibration_job": self.calibration_job,
            "auto": self.auto,
            "state_dir": str(self.state_dir),
            "socket": str(self.socket),
        }
