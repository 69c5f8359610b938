"""``[metrics] textfile``: daqd's status counters in the Prometheus text format, for
node_exporter's textfile collector.

An HTTP ``/metrics`` endpoint would need an IP socket, which daqd's unit denies
(``IPAddressDeny=any``); node_exporter reads ``*.prom`` files from a directory instead.
A thread rewrites the file every :data:`PERIOD_S` from the same dict ``daqctl status``
shows, atomically (:func:`calib.files.atomic_write`: a reader never sees half a file),
and a last time at stop with ``daqd_up 0`` beside the final counters. The format is prometheus-client's (the
``[metrics]`` extra, imported only when configured): its escaping, ``# HELP``/``# TYPE``
lines and counter ``_total`` naming are what Prometheus parses.
"""

from __future__ import annotations

import logging
import threading
from pathlib import Path
from typing import Any, Callable, Iterator

__all__ = ["MetricsWriter", "PERIOD_S", "render"]

log = logging.getLogger("daq.metrics")  # the journal's name, kept when the module moved

#: Seconds between rewrites (node_exporter is usually scraped every 15-60 s).
PERIOD_S = 15.0

#: status key path -> (metric name, help); counters, which only grow while daqd runs.
_COUNTERS = {
    ("samples",): ("daqd_samples", "samples acquired since daqd started"),
    ("drops", "missing"): ("daqd_missing_samples", "samples the board sent that never "
                                                   "arrived (gaps in seq)"),
    ("drops", "gaps"): ("daqd_gaps", "gaps in the board's seq"),
    ("drops", "queue_overflows"): ("daqd_queue_overflows", "samples dropped because the "
                                                           "session writer fell behind"),
    ("crc_errors",): ("daqd_crc_errors", "frames failing their CRC or checksum"),
    ("faults",): ("daqd_faults", "samples with a channel fault bit set"),
    ("loop_errors",): ("daqd_loop_errors", "errors in the acquisition loop"),
}
#: Driver counters beside those, each as daqd_driver_<name>_total.
_DRIVER_COUNTERS = ("frames", "invalid", "bytes_skipped", "reconnects", "bus_errors")


def _get(status: dict[str, Any], path: tuple[str, ...]) -> Any:
    v: Any = status
    for key in path:
        if not isinstance(v, dict):
            return None
        v = v.get(key)
    return v


class _StatusCollector:
    """A prometheus-client collector over one status dict (no live objects kept)."""

    def __init__(self, status: dict[str, Any] | None, up: bool) -> None:
        self.status = status
        self.up = up

    def collect(self) -> Iterator[Any]:
        from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily

        st = self.status
        yield GaugeMetricFamily("daqd_up", "1 while daqd runs, 0 once it stopped",
                                value=int(self.up))
        if st is None:
            return
        for path, (name, text) in _COUNTERS.items():
            v = _get(st, path)
            if isinstance(v, (int, float)):
                yield CounterMetricFamily(name, text, value=v)
        drv = st.get("driver_stats") or {}
        for key in _DRIVER_COUNTERS:
            if isinstance(drv.get(key), (int, float)):
                yield CounterMetricFamily(f"daqd_driver_{key}", f"driver counter {key}",
                                          value=drv[key])
        gauges = {
            "daqd_rate_hz": (st.get("rate_hz"), "achieved sample rate"),
            "daqd_uptime_seconds": (st.get("uptime_s"), "seconds since daqd started"),
            "daqd_recording": (int(bool(_get(st, ("recording", "recording")))),
                               "1 while a session is being recorded"),
            "daqd_disk_free_bytes": (_get(st, ("disk", "free_bytes")),
                                     "free space where sessions are written"),
            "daqd_calibration_version": (_get(st, ("calibration", "version")),
                                         "the calibration version in force (absent: the "
                                         "blueprint model or none)"),
        }
        for name, (v, text) in gauges.items():
            if isinstance(v, (int, float)) and not isinstance(v, bool):
                yield GaugeMetricFamily(name, text, value=v)
        auto = st.get("auto")
        if isinstance(auto, dict) and auto.get("mode", "off") != "off":
            yield from _auto_metrics(auto)
        problems = st.get("problems")
        if isinstance(problems, list):
            yield GaugeMetricFamily("daqd_problems", "problems 'daqctl status' names now",
                                    value=len(problems))


def _auto_metrics(auto: dict[str, Any]) -> Iterator[Any]:
    """``[calibration] auto``: open proposals, poses kept, fits by outcome."""
    from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily
    yield GaugeMetricFamily("daqd_auto_proposals_open", "proposed calibration versions "
                            "waiting for 'daqctl calib accept' or 'reject'",
                            value=int(auto.get("open_proposals") or 0))
    yield GaugeMetricFamily("daqd_auto_poses", "operating poses the auto-calibrator keeps",
                            value=int(auto.get("poses") or 0))
    fits = CounterMetricFamily("daqd_auto_fits", "auto-calibration fits since daqd "
                               "started, by outcome", labels=["outcome"])
    for outcome, n in sorted((auto.get("fits") or {}).items()):
        fits.add_metric([str(outcome)], n)
    yield fits


def render(status: dict[str, Any] | None, up: bool = True) -> bytes:
    """The text exposition of ``status`` (None: no counters, only ``daqd_up``)."""
    from prometheus_client import CollectorRegistry, generate_latest
    registry = CollectorRegistry(auto_describe=False)
    registry.register(_StatusCollector(status, up))
    return bytes(generate_latest(registry))


class MetricsWriter:
    """Rewrite ``path`` from ``status()`` every ``period_s`` in its own thread."""

    def __init__(self, path: Path, status: Callable[[], dict[str, Any]],
                 period_s: float = PERIOD_S) -> None:
        self.path = Path(path)
        self.status = status
        self.period_s = period_s
        self.errors = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="metrics", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        """Stop the thread and leave the final counters with ``daqd_up 0`` in the file."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(5.0)
        self._write(self._status(), up=False)

    def _status(self) -> dict[str, Any] | None:
        try:
            return self.status()
        except Exception as exc:  # noqa: BLE001 - metrics must never stop daqd
            log.warning("metrics: cannot take the status: %s", exc)
            return None

    def _run(self) -> None:
        while True:
            st = self._status()
            if st is not None:
                self._write(st)
            if self._stop.wait(self.period_s):
                return

    def _write(self, status: dict[str, Any] | None, up: bool = True) -> None:
        from calib.files import atomic_write
        try:
            atomic_write(self.path, render(status, up))
        except OSError as exc:
            self.errors += 1
            if self.errors == 1 or self.errors % 100 == 0:
                log.warning("metrics: cannot write %s: %s (%d times)", self.path,
                            exc.strerror or exc, self.errors)
