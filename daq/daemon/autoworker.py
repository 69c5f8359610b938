"""The auto-calibrator's own process: operating poses collected, fits made, outcomes sent.

With ``[calibration] auto`` on, daqd keeps one long-lived process of this (started by
:mod:`daq.daemon.autocal` with ``spawn`` at nice 10, as the live job's worker), so the
collection and the fits never hold the acquisition loop's interpreter lock. It runs
:class:`calib.auto.AutoCalibrator` on what the daemon sends
(:mod:`daq.daemon.autoprotocol`): batches of samples, timed by their sample numbers
(seconds of motion: a simulator at ``speed = 8`` runs the same logic eight times
faster), the drift watch's verdict once a second and each calibration that comes into
force. Beside the collector's poses it keeps each one's stamps (seq, status, monotonic
and wall-clock instants), so that the poses of a fit go back to the daemon complete
enough to be written as a session. This process writes nothing; it ends when its
pipe closes (a daemon that died) or on :class:`~daq.daemon.jobprotocol.Cancel`.
"""

from __future__ import annotations

import logging
import time
from multiprocessing.connection import Connection
from typing import TYPE_CHECKING

import numpy as np

from .autoprotocol import AutoFitted, AutoSpec, AutoState, InForce, Judged
from .jobprotocol import Ack, Cancel, Ready, Samples, WorkerError
from .workerlink import INDEX, STAMPS, lower_priority, serve

if TYPE_CHECKING:
    from calib.auto import AutoCalibrator

__all__ = ["run", "KeptStamps", "STATE_S"]

log = logging.getLogger("daq.autoworker")

#: Seconds of wall time between two state messages (the worker's heartbeat; the
#: daemon counts it stalled after ``workerlink.STALL_NOTE_S`` of silence).
STATE_S = 1.0


class KeptStamps:
    """The stamps of the collector's kept poses, by their time: bounded as the
    collector is (rows of poses it no longer keeps leave at each update)."""

    def __init__(self) -> None:
        self.t_ns = np.empty(0, dtype=np.int64)
        self.stamps = np.empty((0, STAMPS), dtype=np.int64)

    def update(self, stamps: np.ndarray, t_ns: np.ndarray, kept_t_ns: np.ndarray) -> None:
        """A batch's ``stamps`` (its samples at times ``t_ns``) offered; ``kept_t_ns``
        the collector's poses after it."""
        t = np.concatenate((self.t_ns, t_ns))
        s = np.concatenate((self.stamps, stamps))
        keep = np.isin(t, kept_t_ns)
        order = np.argsort(t[keep], kind="stable")
        self.t_ns, self.stamps = t[keep][order], s[keep][order]

    def of(self, t_ns: np.ndarray) -> np.ndarray:
        """The stamps of the poses at ``t_ns`` (all kept), in that order."""
        return self.stamps[np.searchsorted(self.t_ns, t_ns)]


def _in_force(auto: "AutoCalibrator", f: InForce, first: bool = False) -> None:
    """``f`` is the calibration in force; the parameters it names already decided."""
    if not first:
        auto.activate(f.model, f.label, f.active_std)
    for p in f.decided:
        auto.decided[p] = ("proposed", 0)


def run(conn: Connection, spec: AutoSpec) -> None:
    """The worker process's main: until a cancel or EOF (:func:`workerlink.serve`)."""
    serve(_work, conn, spec)


def _work(conn: Connection, spec: AutoSpec) -> None:
    """:func:`run`'s loop."""
    niceness = lower_priority()             # on a busy core the acquisition loop goes first
    from calib.auto import AutoCalibrator
    f = spec.in_force
    try:
        auto = AutoCalibrator(f.model, f.label, active_std=f.active_std,
                              window_s=spec.window_s)
        _in_force(auto, f, first=True)
    except Exception as exc:  # noqa: BLE001 - reported to the daemon, which says so
        conn.send(WorkerError(f"{type(exc).__name__}: {exc}"))
        return
    conn.send(Ready(nice=niceness))
    ns_per_sample = 1e9 / spec.rate_hz
    kept = KeptStamps()
    last_sent = 0.0
    while True:
        if conn.poll(STATE_S):              # woken by a message, else once per state
            message = conn.recv()
            match message:
                case Cancel():
                    return
                case Samples(counts=counts, status=status, index=index, stamps=stamps):
                    conn.send(Ack())         # the daemon sends at most a few unacknowledged
                    t = np.round(np.asarray(index) * ns_per_sample).astype(np.int64)
                    out = auto.add(counts, t, status)
                    if stamps is None:
                        stamps = np.zeros((len(t), STAMPS), dtype=np.int64)
                        stamps[:, INDEX] = index
                    kept.update(stamps, t, auto.collector.t_ns)
                    if out is not None:
                        conn.send(AutoFitted(outcome=out, stamps=kept.of(out.t_ns)))
                case Judged(verdict=verdict):
                    auto.on_verdict(verdict)
                case InForce():
                    _in_force(auto, message)
                case _:
                    log.warning("auto-calibration worker: ignored a %s",
                                type(message).__name__)
        now = time.monotonic()
        if now - last_sent >= STATE_S:
            conn.send(AutoState(dict(auto.status(), usable=auto.collector.usable)))
            last_sent = now
