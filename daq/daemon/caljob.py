"""The daemon's calibration job: ``daqctl recalibrate --live`` from start to activation.

A job belongs to the daemon, not to the terminal that asked for it: ``daqctl`` only
starts it, watches its progress and may cancel it (``recalibrate_start``,
``recalibrate_status``, ``recalibrate_cancel`` on the control socket). One job at a
time; a second is refused naming the first.

Its way, in the job's own thread:

1. The capture is recorded as an ordinary session (the open one if a recording is
   running, else a new one the job ends afterwards): it is the new version's data
   source, and the job's progress goes into it on ``/calibration/progress``.
2. The numerics run in a process of their own (:mod:`daq.daemon.calworker`, started with
   ``spawn``): the job subscribes a :class:`~daq.daemon.listeners.Listener` to the
   acquisition loop whose ``on_sample`` is one ``Mailbox.put``, and forwards what it
   collected to that process four times a second. A fit of seconds there never holds
   the loop's interpreter lock.
3. The process stops by itself (every fitted parameter's 1-sigma at most the target,
   or the duration) and sends :func:`calib.recalibrate`'s decision. On acceptance
   the job finishes the capture's open part, the process finds the fitted poses in
   the finished part(s) (rows, checked seq and counts), and the job writes the version
   with its samples' rows and log times and the parts' SHA-256 (its parent is the
   active one; refused if the active version changed during the job), activates it
   and swaps it in between two samples (the recorder attaches it to the capture and logs it on ``/daq/log``).
   A refusal writes nothing and leaves the active version alone.

A cancel (``--cancel``, Ctrl-C in ``daqctl``) or a daemon stop ends the process and
writes nothing; the capture session stays. The write itself (a version file and the
``active`` pointer, each atomic) is the only step a stop waits for: once the job has
taken the commit lock to write (the point of no return, ``docs/calibration.md``), a
cancel no longer stops it, and the job's final message says so.

The job's thread never waits on the worker (:mod:`daq.daemon.workerlink`, shared with
the auto-calibrator's): sends are bounded (``workerlink.IN_FLIGHT``), a worker that
died is seen from its process within :data:`FORWARD_S` (the pipe alone cannot tell:
``poll()`` is true at EOF), one that stopped answering is marked stalled after
``workerlink.STALL_NOTE_S`` and killed after the stall limit; a stopped worker takes no
message, so ending the job kills one that does not end within a second.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

import numpy as np

from . import calworker
from .. import scene
from ..errors import DaqError
from .jobprotocol import (Ack, Decided, Fitted, JobSpec, Locate, Located, NotLocated,
                          Progress, Ready, Refused, WorkerError)
from .listeners import Listener, Mailbox, TaggedSample
from .recorder import RecordError, RecordRequest, TopicMessage
from ..schemas import JOB_FINAL_STATES
from .workerlink import (SEQ, START_TIMEOUT_S, T_MONO, WORKER_NICE, SampleNumbers,
                         WorkerProcess)

if TYPE_CHECKING:
    from .acquisition import AcquisitionLoop
    from .calibration_in_force import ActiveCalibration, CalibrationSwitch
    from .livestream import LiveStream
    from .recorder import Recorder

__all__ = ["JobError", "JobRequest", "CalibrationJobs", "PROGRESS_TOPIC"]

log = logging.getLogger("daq.caljob")  # the journal's name, kept when the module moved

PROGRESS_TOPIC = "/calibration/progress"
#: Samples the job's mailbox holds between two forwards (5 minutes at 20 Hz: the
#: worker process's start-up is covered; a worker that falls behind drops samples for
#: the selection, never for the recording).
MAILBOX_SAMPLES = 6000
#: Seconds between two forwards of the collected samples to the worker process.
FORWARD_S = 0.25
#: ``/calibration/guide``'s ghost and arrow at most this often (ns): 1 Hz, in the capture
#: session and live alike (the worker's drawing comes with each progress record).
GUIDE_TARGET_PERIOD_NS = 1_000_000_000
#: Seconds without a progress record from the worker (at nice 10 on a busy machine it
#: may wait for a core) after which the daemon repeats its last numbers, so that
#: progress comes at least once a second whatever the worker's share of the CPU.
PROGRESS_GAP_S = 0.9
#: Seconds without a word after which a stalled worker is killed and the job fails
#: (``[calibration] worker_stall_s``): a worker at nice 10 on a busy machine may wait
#: for a core for seconds, not minutes; a stopped or hung one never answers.
STALL_TIMEOUT_S = 120.0
#: Seconds the worker process may take to read the capture back (an hour of it: ~1 s).
LOCATE_TIMEOUT_S = 120.0
#: Bounds of a request's target 1-sigma (mm) and duration (s): below a micrometre no
#: hand-guided capture gets there (the job would run to its duration), beyond 10 mm is
#: no calibration; a job is minutes of motion, not days.
TARGET_SIGMA_MM = (0.001, 10.0)
DURATION_S = (1.0, 3600.0)
#: States a job ends in.
FINAL_STATES = JOB_FINAL_STATES
class JobError(DaqError):
    """A job request the daemon refuses, or a cancel with no job; one line."""


@dataclass(frozen=True)
class JobRequest:
    """``recalibrate --live`` arguments, checked."""

    params: str = "offsets"
    replaced: int | None = None
    gains: dict[str, float] = field(default_factory=dict)
    target_sigma_mm: float = 0.05
    duration_s: float = 300.0
    dry_run: bool = False

    @classmethod
    def from_args(cls, params: Any = None, replaced: Any = None, gains: Any = None,
                  target_sigma_mm: Any = None, duration_s: Any = None,
                  dry_run: Any = False) -> "JobRequest":
        """From the control request's arguments; :class:`JobError` names a bad one."""
        from calib.model import GAINS, ModelError, parse_param_list
        if params is None:
            params = cls.params
        if not isinstance(params, str):
            raise JobError(f"params: expected a string, got {params!r}")
        try:
            parse_param_list(params)
        except (ModelError, ValueError) as exc:
            raise JobError(f"params: {exc}") from None
        if replaced is not None and (isinstance(replaced, bool) or replaced not in (1, 2, 3, 4)):
            raise JobError(f"replaced: expected an LVDT number 1..4, got {replaced!r}")
        if not isinstance(gains or {}, dict):
            raise JobError(f"gains: expected an object S1..S4 -> mm/V, got {gains!r}")
        for k, v in (gains or {}).items():
            if k not in GAINS or not _positive(v):
                raise JobError(f"gains: {k} = {v!r}: expected S1..S4 = a positive "
                               "number of mm/V")
        for key, value, (lo, hi) in (("target_sigma_mm", target_sigma_mm, TARGET_SIGMA_MM),
                                     ("duration_s", duration_s, DURATION_S)):
            if value is not None and not _positive(value):
                raise JobError(f"{key}: expected a positive number, got {value!r}")
            if value is not None and not lo <= value <= hi:
                raise JobError(f"{key} = {value:g} is outside the sane bounds "
                               f"{lo:g}..{hi:g}")
        if not isinstance(dry_run, bool):
            raise JobError(f"dry_run: expected true or false, got {dry_run!r}")
        return cls(params=params, replaced=None if replaced is None else int(replaced),
                   gains={k: float(v) for k, v in (gains or {}).items()},
                   target_sigma_mm=float(target_sigma_mm or cls.target_sigma_mm),
                   duration_s=float(duration_s or cls.duration_s), dry_run=dry_run)


def _positive(v: Any) -> bool:
    return (not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v)
            and v > 0)


class _SwapWatch(Listener):
    """Set once the loop hands its listeners a sample under ``cal``. Subscribed after the
    recorder, so by then the capture session holds that sample: the job may end it."""

    name = "calibration-swap-watch"

    def __init__(self) -> None:
        self.cal: "ActiveCalibration | None" = None
        self.seen = threading.Event()

    def on_sample(self, item: TaggedSample) -> None:
        if self.cal is not None and item.cal is self.cal and not self.seen.is_set():
            self.seen.set()


class _Job(Listener):
    """One job: the listener, its thread and its worker process."""

    name = "calibration-worker"

    def __init__(self, job_id: str, req: JobRequest, owner: "CalibrationJobs") -> None:
        self.id = job_id
        self.req = req
        self.owner = owner
        self.box: Mailbox[TaggedSample] = Mailbox(MAILBOX_SAMPLES)
        self.state = "starting"
        self.message = ""
        self.progress: Progress | None = None
        self._progress_mono = time.monotonic()
        self.record: dict[str, Any] | None = None       # the version written (accepted)
        self.session: str | None = None
        self.started_from: dict[str, Any] | None = None
        #: The worker process's pid while it runs (status shows it: for ps, top, perf).
        self.worker_pid: int | None = None
        self.stalled = False                 # silent for STALL_NOTE_S
        self.started_ns = time.time_ns()
        self.ended_ns: int | None = None
        self.cancelled = threading.Event()
        self.stop_reason = "stopped by Ctrl-C or recalibrate --cancel; nothing written"
        self.done = threading.Event()
        self._numbers = SampleNumbers()
        # per forwarded sample, in order: its stamps (capture index, seq, monotonic
        # instant, ...: to find the samples the fit used in the capture session afterwards)
        self._sent: list[np.ndarray] = []
        self._model: Any = None              # the job's start model: the guide's drawing
        self._drawn: tuple[int, int] | None = None   # the guide's target and map drawn at
        self._thread = threading.Thread(target=self._run, name=f"calibration-job", daemon=True)

    # -- the loop's side ------------------------------------------------------------------
    def on_sample(self, item: TaggedSample) -> None:
        self.box.put(item)

    # -- the job's thread -----------------------------------------------------------------
    def _run(self) -> None:
        owner = self.owner
        owns_session = False
        link = None
        state, message = "failed", ""
        try:
            owns_session = self._open_capture()
            start = owner.switch.current
            self.started_from = self._started_from(start)
            owner.loop.add_listener(self)    # collecting while the worker process starts
            self._model = start.model
            spec = JobSpec(
                job=self.id, start=start.model, params=self.req.params,
                replaced=self.req.replaced, gains=dict(self.req.gains),
                target_sigma_mm=self.req.target_sigma_mm, duration_s=self.req.duration_s,
                rate_hz=owner.rate_hz)
            link = WorkerProcess(calworker.run, (spec,),
                                             f"daqd calibration worker {self.id}")
            link.start()
            conn = link.conn
            self.worker_pid = link.pid
            deadline = time.monotonic() + START_TIMEOUT_S
            next_note = 0.0
            while not conn.poll(FORWARD_S):
                if time.monotonic() >= next_note:    # a record a second while it starts
                    self._publish(self._record("starting", "starting the worker process"))
                    next_note = time.monotonic() + 1.0
                if self.cancelled.is_set():
                    raise _Ended("cancelled", self.stop_reason)
                if time.monotonic() > deadline or not link.alive():
                    raise _Ended("failed", f"the worker process did not start within "
                                           f"{START_TIMEOUT_S:g} s")
            first = conn.recv()
            link.heard()
            match first:
                case Ready(nice=nice):
                    if nice < WORKER_NICE:
                        log.warning("calibration job %s: the worker process runs at nice "
                                    "%d, not %d (setpriority refused): its fit competes "
                                    "with acquisition for the CPU", self.id, nice,
                                    WORKER_NICE)
                case WorkerError(message=why):
                    raise _Ended("failed", f"worker: {why}")
                case _:
                    raise _Ended("failed", f"worker: answered {type(first).__name__} to "
                                           "the start")
            self.state = "running"
            self._publish(self._record("running", "the worker process started"))
            owner.loop.event("info", f"calibration job {self.id} started: move the joint "
                                     f"through the workspace ({self._describe()})")
            decision = self._follow(link)
            owner.loop.remove_listener(self)
            self._conclude(decision, start, conn)
        except _Ended as end:
            state, message = end.state, end.message
        except EOFError:
            message = "the worker process ended unexpectedly"
        except Exception as exc:  # noqa: BLE001 - a job's bug must not take the daemon down
            log.error("calibration job %s failed", self.id, exc_info=True)
            message = f"{type(exc).__name__}: {exc}"
        finally:
            owner.loop.remove_listener(self)
            if link is not None:
                link.end()
            self.worker_pid = None
            self._finish(owns_session, state, message)

    def _started_from(self, start: "ActiveCalibration") -> dict[str, Any]:
        """The calibration the job starts from: version, values and (if a version) 1-sigma."""
        from calib.store import CalibrationStore, StoreError
        std: dict[str, float] = {}
        if start.version is not None:
            try:
                std = dict(CalibrationStore(self.owner.state_dir).get(start.version).std)
            except StoreError:
                pass
        return {"version": start.version, "label": start.label,
                "parameters": start.model.as_dict(), "std": std}

    def _describe(self) -> str:
        r = self.req
        parts = [f"params {r.params}", f"target {r.target_sigma_mm:g} mm",
                 f"at most {r.duration_s:g} s"]
        if r.replaced:
            parts.insert(0, f"LVDT {r.replaced} replaced")
        if r.gains:
            parts.append("gains " + ", ".join(f"{k}={v:g}" for k, v in r.gains.items()))
        return ", ".join(parts)

    def _open_capture(self) -> bool:
        """The session that records the capture; True if the job opened it."""
        rec = self.owner.recorder
        st = rec.status()
        if st.get("recording"):
            self.session = st["id"]
            return False
        try:
            info = rec.start(RecordRequest(name=f"recalibrate {self.id}"))
        except RecordError as exc:
            raise _Ended("failed", f"cannot record the capture: {exc}") from None
        self.session = info.id
        return True

    def _follow(self, link: WorkerProcess) -> Decided:
        """Forward samples, publish progress, until the decision (or a cancel).

        Every pass (each :data:`FORWARD_S`) looks at the worker's process, samples or
        not: one that died fails the job within a second (after taking a decision it
        sent just before it ended); one silent for the stall limit is killed."""
        limit = self.owner.stall_timeout_s
        while True:
            if self.cancelled.wait(FORWARD_S):
                raise _Ended("cancelled", self.stop_reason)
            decision = self._receive(link)
            if decision is not None:
                return decision
            if not link.alive():
                link.proc.join(1.0)
                decision = self._receive(link)
                if decision is not None:
                    return decision
                raise _Ended("failed", f"the worker process died (exit code "
                                       f"{link.proc.exitcode})")
            silent = link.silent_s
            self.stalled = link.stalled
            if silent >= limit:
                raise _Ended("failed", f"the worker process stalled: no word from it for "
                                       f"{silent:.0f} s (limit {limit:g} s); killed, nothing "
                                       "written")
            self._repeat_progress_if_late(silent)
            link.forward(self.box, self._numbers, self._sent.append)

    def _receive(self, link: WorkerProcess) -> Decided | None:
        """Take what the worker sent: progress is published; the decision returned."""
        conn = link.conn
        while conn.poll():
            try:
                message = conn.recv()
            except (EOFError, OSError):      # it ended; _follow sees how from its process
                return None
            link.heard()
            match message:
                case Ack():
                    link.acked()
                case Progress():
                    self._publish(message)
                    self._draw_guide(message)
                case Decided():
                    return message
                case WorkerError(message=why):
                    raise _Ended("failed", f"worker: {why}")
                case _:
                    log.warning("calibration job %s: ignored a %s from the worker process",
                                self.id, type(message).__name__)
        return None

    def _record(self, state: str, message: str) -> Progress:
        """A progress record of the daemon's own (starting, or an end the worker did not
        report), carrying the worker's last numbers."""
        return replace(self._last(), state=state, message=message,
                       timestamp_ns=time.time_ns())

    def _last(self) -> Progress:
        """The last progress record published; before the first, one of no numbers."""
        return self.progress or Progress(
            timestamp_ns=0, job=self.id, state=self.state, elapsed_s=0.0, usable_poses=0,
            kept_poses=0, target_sigma=self.req.target_sigma_mm)

    def _repeat_progress_if_late(self, silent: float = 0.0) -> None:
        """The worker's last record again, with the time and elapsed seconds of now,
        when it has sent none for :data:`PROGRESS_GAP_S`; marked stalled (in its
        message) when the worker has been ``silent`` for :data:`STALL_NOTE_S`."""
        late = time.monotonic() - self._progress_mono
        last = self.progress
        if last is not None and late >= PROGRESS_GAP_S:
            message = last.message
            if self.stalled:
                message = (f"stalled: the worker process has not answered for "
                           f"{silent:.0f} s (killed after {self.owner.stall_timeout_s:g} s)")
            elif message.startswith("stalled:"):
                message = ""
            self._publish(replace(last, elapsed_s=round(last.elapsed_s + late, 2),
                                  timestamp_ns=time.time_ns(), message=message))

    def _draw_guide(self, record: Progress) -> None:
        """``/calibration/guide`` from the worker's drawing: the ghost and the arrow at
        most once a second (from the newest sample's plate axis), the map at most every
        :data:`daq.scene.GUIDE_MAP_PERIOD_S`; in this thread, never the loop's."""
        view, t = record.guide, record.timestamp_ns
        if view is None or self._model is None:
            return
        target_ns, map_ns = self._drawn or (None, None)
        if target_ns is None or t - target_ns >= GUIDE_TARGET_PERIOD_NS:
            q = None
            latest = self._numbers.latest
            if latest is not None:
                from .derive import derive
                values, _ = derive(latest.cal, np.array([latest.sample.counts]))
                q = values[0].quaternion
            self._guide_message(scene.guide_target_update(self._model, view, q, t), t)
            target_ns = t
        if map_ns is None or t - map_ns >= int(scene.GUIDE_MAP_PERIOD_S * 1e9):
            self._guide_message(scene.guide_map_update(self._model, view, t), t)
            map_ns = t
        self._drawn = (target_ns, map_ns)

    def _guide_message(self, payload: dict[str, Any], t_ns: int) -> None:
        message = TopicMessage(scene.GUIDE_TOPIC, payload, t_ns)
        self.owner.recorder.publish(message)
        if self.owner.live is not None:
            self.owner.live.publish(message)

    def _publish(self, record: Progress) -> None:
        if self.progress is not None:        # the decision's record carries the elapsed
            record = replace(record, elapsed_s=max(   # time of its snapshot: never backwards
                record.elapsed_s, self.progress.elapsed_s))
        self.progress = record
        self._progress_mono = time.monotonic()
        message = TopicMessage(PROGRESS_TOPIC, record.to_json(), record.timestamp_ns)
        self.owner.recorder.publish(message)
        if self.owner.live is not None:
            self.owner.live.publish(message)

    def _conclude(self, decision: Decided, start: "ActiveCalibration", conn: Any) -> None:
        owner = self.owner
        fitted = decision.outcome
        if isinstance(fitted, Refused):
            self._publish(decision.progress)
            raise _Ended("refused", f"{fitted.message}; no version written, "
                                    f"{start.label} stays in force")
        if self.req.dry_run:
            self._publish(decision.progress)
            self.record = self._draft(decision, fitted, start, conn, write=False)
            raise _Ended("accepted", f"accepted (--dry-run): v{self.record['version']} "
                                     "would be written; nothing written")
        with owner.commit_lock:
            if self.cancelled.is_set():
                raise _Ended("cancelled", self.stop_reason)
            self.record = self._draft(decision, fitted, start, conn, write=True)
        version = self.record["version"]
        watch = _SwapWatch()
        owner.loop.add_listener(watch)       # after the recorder: it has the sample first
        try:
            watch.cal = owner.reload()       # swapped in between two samples by the loop
            # the capture ends only once it holds a sample under the new version
            watch.seen.wait(5.0)
        finally:
            owner.loop.remove_listener(watch)
        self._publish(replace(decision.progress, message=f"v{version} written and active"))
        owner.loop.event("info", f"calibration job {self.id}: v{version} written and in "
                                 f"force (parent {start.label})")
        late = (" (the cancel came after the point of no return: the version was being "
                "written)" if self.cancelled.is_set() else "")
        raise _Ended("accepted", f"v{version} written and active{late}")

    def _draft(self, decision: Decided, fitted: Fitted, start: "ActiveCalibration",
               conn: Any, *, write: bool) -> dict[str, Any]:
        """The version's record (written and activated when ``write``)."""
        from calib.store import CalibrationStore, StoreError
        store = CalibrationStore(self.owner.state_dir)
        active = store.active_version()
        if active != start.version:
            raise _Ended("refused", f"the active calibration changed during the job "
                                    f"({start.label} -> v{active}); no version written")
        source = self._capture_rows(decision, conn)
        kept = source.rows
        used_at = np.asarray(fitted.used, dtype=np.int64)
        used, used_ns = kept[used_at], source.log_ns[used_at]
        fit = dict(fitted.fit, recent_agreement=fitted.recent_agreement,
                   coverage=fitted.coverage)
        for key in ("pose_indices", "excluded_indices"):
            if fit.get(key) is not None:
                fit[key] = kept[np.asarray(fit[key], dtype=np.int64)].tolist()
        fit["indices"] = ("rows of the capture session's /lvdt/raw (0-based, in log-time "
                          "order, as 'recalibrate --from SESSION' numbers them)")
        fit["capture"] = {"job": self.id, "session": self.session,
                          "first_seq": self._numbers.first_seq, "kept_poses": len(kept),
                          "seconds": round(float(decision.elapsed_s), 2),
                          "log_time_ns": [int(used_ns.min()), int(used_ns.max())]}
        if start.version is not None:
            fit["started_from_version"] = start.version
        notes = [f"live recalibration job {self.id} ({self._describe()}): "
                 f"{len(kept)} poses kept of {decision.progress.usable_poses} usable, "
                 f"{len(used)} used by the fit; the capture's part(s) holding them were "
                 "finished before this version was written and are hashed in data_files"]
        notes += list(fitted.notes)
        kwargs: dict[str, Any] = dict(
            parameters=dict(fitted.parameters), std=dict(fitted.std),
            identified=list(fitted.identified), fit=fit, model_source=self.owner.model_source,
            data_source=",".join(str(f) for f in source.files), data_files=source.files,
            samples_used=used.tolist(), t0_ns=source.start_ns, notes=notes,
            covariance=np.asarray(fitted.covariance), bench_gains=list(self.req.gains),
            session_id=self.session, replaced_lvdt=self.req.replaced,
            forced_gates=list(fitted.forced))
        try:
            kwargs["gains_from"] = None if start.version is None else store.get(start.version)
            rec = store.write(**kwargs) if write else store.draft(**kwargs)
        except StoreError as exc:
            raise _Ended("failed", f"cannot write the version: {exc}") from None
        return rec.to_dict()

    def _capture_rows(self, decision: Decided, conn: Any) -> "_CaptureRows":
        """Where the kept poses are in the capture session, checked sample by sample.

        The open part is finished first (the session goes on in a new part), so the
        samples are in complete files whose SHA-256 the version records and no later
        write changes. The worker process reads them back and finds each kept pose
        (:func:`daq.daemon.calworker.locate`) from its monotonic instant and seq, which the
        job kept for every sample it forwarded.
        """
        from ..session import SessionError, find_session
        rec = self.owner.recorder
        sessions = rec.sessions_dir
        sid = self.session or ""
        try:
            names = rec.finish_part(sid, f"calibration job {self.id}: it holds the "
                                         "samples of the fit, hashed in the version")
            if not names:                    # the session ended (or paused): all finished
                info = find_session(sessions, sid)
                names = [n for n in info.files if info.status != "recording"
                         or n != info.files[-1]]
        except (RecordError, SessionError) as exc:
            raise _Ended("failed", f"capture session {sid}: {exc}; no version "
                                   "written") from None
        files = [(sessions / n).resolve() for n in names]
        sent = np.concatenate(self._sent)
        where = np.searchsorted(sent[:, 0], np.asarray(decision.kept_index, np.int64))
        conn.send(Locate(files=tuple(str(f) for f in files), t_mono=sent[where, T_MONO],
                         seq=sent[where, SEQ]))
        deadline = time.monotonic() + LOCATE_TIMEOUT_S
        while not conn.poll(FORWARD_S):
            if self.cancelled.is_set():
                raise _Ended("cancelled", self.stop_reason)
            if time.monotonic() > deadline:
                raise _Ended("failed", f"capture session {sid}: not read back within "
                                       f"{LOCATE_TIMEOUT_S:g} s; no version written")
        match conn.recv():
            case Located(rows=rows, log_ns=log_ns, start_ns=start_ns):
                return _CaptureRows(files=files, rows=np.asarray(rows, dtype=np.int64),
                                    log_ns=np.asarray(log_ns, dtype=np.int64),
                                    start_ns=int(start_ns))
            case NotLocated(reason=reason):
                raise _Ended("failed", f"capture session {sid} {reason}: the version "
                                       "could not name its data; no version written")
            case WorkerError(message=why):
                raise _Ended("failed", f"worker: {why}")
            case other:
                raise _Ended("failed", f"worker: answered {type(other).__name__} to the "
                                       "read-back")

    def _finish(self, owns_session: bool, state: str, message: str) -> None:
        """Publish the final record, log it, end the capture if the job opened it; the
        job's state becomes final last (a client that sees it finds everything done)."""
        self.message = message
        if self._drawn is not None:           # the guide's drawing goes with the job
            now = time.time_ns()
            self._guide_message(scene.guide_clear(now), now)
            self._drawn = None
        if self.progress is None or self.progress.state != state:
            self._publish(self._record(state, message))
        level = {"accepted": "info", "cancelled": "warning"}.get(state, "error")
        self.owner.loop.event(level, f"calibration job {self.id} {state}: {message}")
        if owns_session:
            try:
                self.owner.recorder.stop()
            except RecordError as exc:
                log.warning("calibration job %s: ending its capture session: %s", self.id, exc)
        self.ended_ns = time.time_ns()
        self.state = state
        self.done.set()

    def status(self) -> dict[str, Any]:
        p = self._last()
        out: dict[str, Any] = {
            "job": self.id, "state": self.state, "phase": p.state, "message": self.message,
            "session": self.session, "started_ns": self.started_ns,
            "elapsed_s": p.elapsed_s, "usable_poses": p.usable_poses,
            "kept_poses": p.kept_poses, "target_sigma": self.req.target_sigma_mm,
            "parameters": [q.to_json() for q in p.parameters], "coverage": p.coverage,
            "next_move": p.next_move, "dropped": self.box.overflows,
            "worker_pid": self.worker_pid, "stalled": self.stalled,
            "request": {"params": self.req.params, "replaced": self.req.replaced,
                        "gains": self.req.gains, "duration_s": self.req.duration_s,
                        "dry_run": self.req.dry_run}}
        if self.started_from is not None:
            out["started_from"] = self.started_from
        if self.record is not None:
            out["version"] = self.record
        return out


@dataclass(frozen=True)
class _CaptureRows:
    """The capture's finished files, the kept poses' rows in them and their log times
    (in kept order), and the log time of row 0."""

    files: list[Path]
    rows: np.ndarray
    log_ns: np.ndarray
    start_ns: int


class _Ended(Exception):
    """A job ends in ``state`` (one of :data:`FINAL_STATES`) saying ``message``."""

    def __init__(self, state: str, message: str) -> None:
        super().__init__(message)
        self.state = state
        self.message = message


class CalibrationJobs:
    """The daemon's calibration jobs, one at a time.

    Parameters
    ----------
    loop : AcquisitionLoop
        Jobs subscribe to it and log on ``/daq/log`` through it.
    recorder : Recorder
        Records the capture and the progress.
    switch : CalibrationSwitch
        The calibration in force (a job starts from it).
    state_dir : Path
        The calibration store's directory.
    reload : callable
        Loads the active calibration and swaps it in (``Daemon.reload_calibration``).
    model_source : str
        The base model's source, recorded in a version.
    rate_hz : float
        The board's nominal rate (seconds of motion from sample numbers).
    live : LiveStream, optional
        Also gets the progress (the live view's ``/calibration/progress``).
    stall_timeout_s : float
        A worker silent this long is killed and its job fails (:data:`STALL_TIMEOUT_S`).
    """

    def __init__(self, *, loop: "AcquisitionLoop", recorder: "Recorder",
                 switch: "CalibrationSwitch", state_dir: Path,
                 reload: "Callable[[], ActiveCalibration]", model_source: str,
                 rate_hz: float, live: "LiveStream | None" = None,
                 stall_timeout_s: float = STALL_TIMEOUT_S) -> None:
        self.loop = loop
        self.recorder = recorder
        self.live = live
        self.switch = switch
        self.state_dir = state_dir
        self.reload = reload
        self.model_source = model_source
        self.rate_hz = rate_hz
        self.stall_timeout_s = stall_timeout_s
        self.commit_lock = threading.Lock()    # a stop waits for a version being written
        self._lock = threading.Lock()
        self._job: _Job | None = None
        self._count = 0

    @property
    def handlers(self) -> dict[str, Callable[..., Any]]:
        """The control commands of calibration jobs, by name."""
        return {"recalibrate_start": self.control_start,
                "recalibrate_status": self.status,
                "recalibrate_cancel": self.cancel}

    def control_start(self, params: Any = None, replaced: Any = None, gains: Any = None,
                      target_sigma_mm: Any = None, duration_s: Any = None,
                      dry_run: Any = False) -> dict[str, Any]:
        """``recalibrate_start``: the arguments checked (the gains against the model in
        force, :func:`calib.decision.check_gains`), then :meth:`start`."""
        from calib.decision import check_gains
        req = JobRequest.from_args(params, replaced, gains, target_sigma_mm, duration_s,
                                   dry_run)
        try:
            refusal = check_gains(self.switch.current.model, req.gains)
        except ValueError as exc:
            raise JobError(str(exc)) from None
        if refusal is not None:                # a live job has no --force
            raise JobError(refusal.message)
        return self.start(req)

    def start(self, req: JobRequest) -> dict[str, Any]:
        """Start a job; refused (naming it) while one runs."""
        with self._lock:
            job = self._job
            if job is not None and not job.done.is_set():
                age = (time.time_ns() - job.started_ns) / 1e9
                raise JobError(f"calibration job {job.id} is already running ({job.state}, "
                               f"started {age:.0f} s ago); wait for it or stop it with "
                               "'daqctl recalibrate --cancel'")
            self._count += 1
            job_id = time.strftime("live-%Y%m%d-%H%M%S", time.localtime()) + f"-{self._count}"
            job = _Job(job_id, req, self)
            self._job = job
            job._thread.start()
        return job.status()

    def running(self) -> bool:
        """Whether a job runs now (it, not another writer, decides the next calibration)."""
        job = self._job
        return job is not None and not job.done.is_set()

    def status(self) -> dict[str, Any] | None:
        """The running (or last) job's state and progress; None before the first."""
        job = self._job
        return None if job is None else job.status()

    def cancel(self, wait: float = 10.0) -> dict[str, Any]:
        """Stop the running job; it writes nothing.

        Raises
        ------
        JobError
            No job is running.
        """
        job = self._job
        if job is None or job.done.is_set():
            raise JobError("no calibration job is running")
        job.cancelled.set()
        job.done.wait(wait)
        return job.status()

    def shutdown(self, wait: float = 10.0) -> None:
        """A daemon stop: cancel a running job (nothing half-done is written)."""
        job = self._job
        if job is not None and not job.done.is_set():
            log.warning("stopping: calibration job %s cancelled, nothing written", job.id)
            job.stop_reason = "the daemon stopped; nothing written"
            job.cancelled.set()
            job.done.wait(wait)
