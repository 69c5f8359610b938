"""The calibration worker's own process: pose selection, progress and the decision.

A ``daqctl recalibrate --live`` job runs its numerics here, in a process of its own
started by the daemon (:mod:`daq.daemon.caljob`), so a fit that takes seconds never holds
the acquisition loop's interpreter lock: the loop's jitter and losses stay what they
are without a job (``docs/benchmarks.md``, "Calibration worker").

The daemon sends batches of samples over a pipe; this process feeds them to a
:class:`calib.guide.PoseGuide` (a bounded, informative subset of the poses), sends a
progress record at least once a second (with the guide's drawing for
``/calibration/guide``, :func:`daq.scene.guide_view` of the same state whose words it
carries, so the ghost and "next" name one cell), and stops by itself when every fitted
parameter's predicted 1-sigma is at most the target or at the job's duration. Then
:func:`calib.recalibrate` decides on the kept poses (in capture order); an accepted
fit whose 1-sigma is still above the target while time remains is not the end: the
guide is re-linearised at the fitted model (its predictions scaled by how far the
decided 1-sigma was above the bound) and the motion goes on. The decision goes
back to the daemon, which alone writes and activates a version: this process writes
nothing, and ends when its pipe closes (a daemon that died). After an accepted
decision it reads the capture's finished part(s) back for the daemon and finds the
poses it fitted there (:func:`locate`), so that the version can name its samples; the
read happens here for the same reason as the fit. What crosses the pipe is
:mod:`daq.daemon.jobprotocol`'s; a message this side does not take is logged and left.
"""

from __future__ import annotations

import logging
import threading
import time
from multiprocessing.connection import Connection
from typing import TYPE_CHECKING

import numpy as np

from calib.quality import RECENT_S

from .jobprotocol import (Ack, Cancel, Decided, Fitted, JobSpec, Locate, Located,
                          NotLocated, ParameterProgress, Progress, Ready, Refused, Samples,
                          WorkerError)
from .workerlink import lower_priority, serve

if TYPE_CHECKING:
    from calib.guide import GuideState, PoseGuide

    from ..scene import GuideView

__all__ = ["run", "progress_record", "locate"]

log = logging.getLogger("daq.calworker")  # the journal's name, kept when the module moved

#: Seconds of wall time between two progress records (samples or not; the loop
#: below passes at least every 0.25 s).
PROGRESS_S = 0.5
#: After an accepted fit whose 1-sigma is above the target: seconds of motion before
#: the next decision.
RETRY_S = 5.0


def progress_record(spec: JobSpec, state: "GuideState", elapsed_s: float, status: str,
                    message: str = "", guide: "GuideView | None" = None) -> Progress:
    """The ``/calibration/progress`` record for a guide state."""
    return Progress(
        timestamp_ns=time.time_ns(), job=spec.job, state=status,
        elapsed_s=round(elapsed_s, 2), usable_poses=int(state.usable),
        kept_poses=int(state.kept), target_sigma=spec.target_sigma_mm,
        parameters=tuple(ParameterProgress(n, None if s is None else float(s), float(tg), u)
                         for n, s, tg, u in zip(state.names, state.sigma, state.targets,
                                                state.units)),
        coverage=round(float(state.coverage), 3),
        next_move=state.next_move.words if state.next_move is not None else "",
        message=message, guide=guide)


def _decide(spec: JobSpec, counts: np.ndarray, recent: tuple[np.ndarray, np.ndarray],
            coverage: float) -> Fitted | Refused:
    """:func:`calib.recalibrate` on the kept poses (capture order). An accepted one also
    holds what the verdict says: the sensors' agreement under the new model over the
    ``recent`` samples (counts, status: the last seconds of motion) and the workspace
    ``coverage``."""
    from calib import recalibrate
    from calib.quality import recent_agreement
    d = recalibrate(counts, spec.start, spec.params, gains=dict(spec.gains) or None,
                    replaced=spec.replaced)
    if d.refusal is not None:
        return Refused(gate=d.refusal.gate, message=d.refusal.message)
    result = d.result
    assert result is not None
    return Fitted(parameters=d.parameters, std=dict(d.std), identified=tuple(result.names),
                  covariance=d.covariance, sigma_over_bound=d.sigma_over_bound,
                  fit=dict(d.fit), used=tuple(int(i) for i in d.rows_used),
                  notes=tuple(d.notes), forced=tuple(d.forced),
                  recent_agreement=recent_agreement(recent[0], result.model, recent[1]),
                  coverage=round(coverage, 3))


def locate(files: list[str], t_mono: np.ndarray, seq: np.ndarray, counts: np.ndarray
           ) -> Located | NotLocated:
    """Where the kept poses are in the capture's finished files, checked sample by sample.

    The files are read through the product's read path (:func:`daq.rawfile.read_parts`,
    CRCs checked; here, not in the daemon, whose acquisition loop would wait for the
    interpreter lock meanwhile). Each pose (its monotonic instant, seq and counts, in
    kept order) is found by its log time, which in a session is the monotonic instant
    plus one offset; its seq and counts must be those the fit was given. Returns the
    rows (``/lvdt/raw`` in log-time order, as ``recalibrate --from`` numbers them), every
    row's log time and the first; or why not, one line.
    """
    from ..rawfile import RawFileError, read_parts
    try:
        raw = read_parts(files)
    except (RawFileError, ValueError) as exc:
        return NotLocated(f"cannot be read back: {exc}")
    log_ns, rseq = raw.log_ns, raw.seq
    assert log_ns is not None and rseq is not None
    rows, found = np.empty(0, dtype=np.int64), 0
    for r in np.flatnonzero((rseq == seq[0]) & np.all(raw.counts == counts[0], axis=1)):
        want = t_mono + (log_ns[r] - t_mono[0])      # the offset, from the first pose
        at = np.minimum(np.searchsorted(log_ns, want), len(log_ns) - 1)
        ok = (log_ns[at] == want) & (rseq[at] == seq) & np.all(raw.counts[at] == counts, axis=1)
        if int(ok.sum()) > found:
            found, rows = int(ok.sum()), at
    if found != len(counts):
        return NotLocated(f"holds {found} of the {len(counts)} poses the fit was given "
                          "(samples dropped by the recorder, or the recording stopped "
                          "during the job)")
    return Located(rows=rows, log_ns=log_ns[rows], start_ns=int(log_ns[0]))


class _Deciding(threading.Thread):
    """:func:`_decide` on a snapshot of the kept poses, beside the main loop (which goes
    on taking samples and sending progress while the fit runs)."""

    def __init__(self, spec: JobSpec, guide: "PoseGuide", state: "GuideState", elapsed: float,
                 final: bool, recent: tuple[np.ndarray, np.ndarray]) -> None:
        super().__init__(name="decision", daemon=True)
        self.spec, self.state, self.elapsed, self.final = spec, state, elapsed, final
        self.index = guide.kept_index
        self.counts = guide.kept_counts
        self.recent = recent
        self.outcome: Fitted | Refused | None = None
        self.error: str | None = None

    def run(self) -> None:
        try:
            self.outcome = _decide(self.spec, self.counts, self.recent,
                                   float(self.state.coverage))
        except Exception as exc:  # noqa: BLE001 - reported to the daemon: the job fails
            self.error = f"{type(exc).__name__}: {exc}"


def _unexpected(message: object, where: str) -> None:
    """A message this side does not take (a daemon of another version, a bug): logged
    (the daemon's journal has the worker's stderr) and left; the worker goes on."""
    log.warning("calibration worker: ignored a %s %s", type(message).__name__, where)


def _answer_locate(conn: Connection, counts: np.ndarray) -> None:
    """After an accepted decision: the daemon asks where its poses are in the capture
    (:func:`locate`), or cancels, or is gone."""
    while True:
        try:
            message = conn.recv()
        except EOFError:
            return
        match message:
            case Samples():                 # forwarded before the daemon had the decision
                pass
            case Locate(files=files, t_mono=t_mono, seq=seq):
                conn.send(locate(list(files), t_mono, seq, counts))
                return
            case Cancel():
                return
            case _:
                _unexpected(message, "after the decision")


def run(conn: Connection, spec: JobSpec) -> None:
    """The worker process's main: until the decision is sent, a cancel, or EOF
    (:func:`daq.daemon.workerlink.serve`: a daemon that died is a quiet end)."""
    serve(_work, conn, spec)


def _work(conn: Connection, spec: JobSpec) -> None:
    """:func:`run`'s loop."""
    niceness = lower_priority()             # on a busy core the acquisition loop goes first
    from calib.decision import fitted_params
    from calib.guide import PoseGuide
    try:
        names = fitted_params(spec.params, spec.replaced, dict(spec.gains))
        start = spec.start.with_values(spec.gains) if spec.gains else spec.start
        guide = PoseGuide(start, names, target_mm=spec.target_sigma_mm,
                          capacity=spec.capacity)
    except Exception as exc:  # noqa: BLE001 - reported to the daemon, which refuses the job
        conn.send(WorkerError(f"{type(exc).__name__}: {exc}"))
        return
    conn.send(Ready(nice=niceness))
    from ..scene import guide_view
    model = start                            # the estimate the guide works under
    t0 = time.monotonic()
    last_sent = 0.0
    stream_s = 0.0
    next_decision_s = 0.0
    deciding: _Deciding | None = None
    keep_recent = max(1, int(round(RECENT_S * spec.rate_hz)))     # the verdict's window
    recent = (np.empty((0, 4), dtype=np.int64), np.empty(0, dtype=np.int64))
    while True:
        if conn.poll(0.25):
            try:
                message = conn.recv()
            except EOFError:                 # the daemon is gone: write nothing, end
                return
            match message:
                case Cancel():
                    return
                case Samples(counts=counts, status=status, index=index):
                    conn.send(Ack())         # the daemon sends at most a few unacknowledged
                    guide.add(counts, status, index)
                    recent = (np.concatenate((recent[0], counts))[-keep_recent:],
                              np.concatenate((recent[1], status))[-keep_recent:])
                    if len(index):
                        stream_s = (int(index[-1]) + 1) / spec.rate_hz
                case _:
                    _unexpected(message, "while taking samples")
        elapsed = max(stream_s, time.monotonic() - t0)
        now = time.monotonic()
        state = guide.state()
        if deciding is None:
            final = elapsed >= spec.duration_s
            if (state.done and elapsed >= next_decision_s) or final:
                deciding = _Deciding(spec, guide, state, elapsed, final, recent)
                deciding.start()
                last_sent = 0.0
        elif not deciding.is_alive():
            if deciding.error is not None:
                conn.send(WorkerError(deciding.error))
                return
            outcome = deciding.outcome
            assert outcome is not None
            reached = isinstance(outcome, Fitted) and all(
                outcome.std[n] <= t for n, t in zip(names, deciding.state.targets))
            if reached or deciding.final or isinstance(outcome, Refused):
                phase, said = (("refused", outcome.message) if isinstance(outcome, Refused)
                               else ("accepted", "accepted"))
                conn.send(Decided(outcome=outcome, kept_index=deciding.index,
                                  elapsed_s=deciding.elapsed, progress=progress_record(
                                      spec, deciding.state, deciding.elapsed, phase, said)))
                if isinstance(outcome, Fitted):
                    _answer_locate(conn, deciding.counts)
                return
            # accepted, but the fit's 1-sigma is above the target: more motion
            model = start.with_values({n: outcome.parameters[n] for n in names})
            guide.relinearize(model, outcome.sigma_over_bound)
            next_decision_s = elapsed + RETRY_S
            deciding = None
        if now - last_sent >= PROGRESS_S:
            conn.send(progress_record(spec, state, elapsed,
                                      "running" if deciding is None else "deciding",
                                      guide=guide_view(guide, state, model)))
            last_sent = now
