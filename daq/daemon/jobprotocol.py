"""What a live calibration job's thread and its worker process say to each other.

:mod:`daq.daemon.caljob` (the daemon's side) and :mod:`daq.daemon.calworker` (the worker process)
talk over one ``multiprocessing`` pipe; every object that crosses it is one of the
frozen dataclasses below, so both sides name the same fields and mypy checks them,
and each side dispatches with ``match`` on the class. They pickle as they are
(numpy arrays, a :class:`~calib.model.ShoulderModel`), nothing else is needed.

The daemon sends :class:`Samples` (it keeps at most ``workerlink.IN_FLIGHT`` of them
unacknowledged; the worker answers each with :class:`Ack`), after an accepted
decision one :class:`Locate`, and :class:`Cancel` to end the worker. The worker
sends :class:`Ready` (or :class:`WorkerError`), :class:`Progress` at least twice a
second, one :class:`Decided` and, to a :class:`Locate`, :class:`Located` or
:class:`NotLocated`. A message of any other kind is logged and left, on either side.

:class:`Progress` is also the ``/calibration/progress`` record
(``daq.schemas.PROGRESS``): :meth:`Progress.to_json` is the one place that makes
its JSON, for the recording, the live view and ``daqctl status --json``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from calib.model import ShoulderModel

from ..scene import GuideView
from ..schemas import time_obj

__all__ = ["JobSpec", "ParameterProgress", "Progress", "Fitted", "Refused", "Samples",
           "Locate", "Cancel", "Ready", "Ack", "Decided", "Located", "NotLocated",
           "WorkerError", "ToWorker", "FromWorker", "MESSAGES"]


@dataclass(frozen=True)
class JobSpec:
    """What the worker process needs: the job, the model it starts from and the request."""

    job: str
    start: ShoulderModel
    params: str
    replaced: int | None = None
    gains: Mapping[str, float] = field(default_factory=dict)
    target_sigma_mm: float = 0.05
    duration_s: float = 300.0
    rate_hz: float = 20.0
    capacity: int = 1200


@dataclass(frozen=True)
class ParameterProgress:
    """One fitted parameter's predicted 1-sigma (None until the poses identify it)."""

    name: str
    sigma: float | None
    target: float
    unit: str

    def to_json(self) -> dict[str, Any]:
        return {"name": self.name, "sigma": self.sigma, "target": self.target,
                "unit": self.unit}


@dataclass(frozen=True)
class Progress:
    """A ``/calibration/progress`` record: the worker's, or the daemon's own (starting,
    a late or stalled worker's numbers repeated, the end)."""

    timestamp_ns: int
    job: str
    state: str
    elapsed_s: float
    usable_poses: int
    kept_poses: int
    target_sigma: float
    parameters: tuple[ParameterProgress, ...] = ()
    coverage: float = 0.0
    next_move: str = ""
    message: str = ""                   # in the JSON only when there is one
    #: the guide's drawing for ``/calibration/guide`` (the same state as ``next_move``:
    #: the ghost's cell is the words' cell); not in the JSON
    guide: GuideView | None = None

    def to_json(self) -> dict[str, Any]:
        """The record as ``daq.schemas.PROGRESS`` has it."""
        rec: dict[str, Any] = {
            "timestamp": time_obj(self.timestamp_ns), "job": self.job, "state": self.state,
            "elapsed_s": self.elapsed_s, "usable_poses": self.usable_poses,
            "kept_poses": self.kept_poses, "target_sigma": self.target_sigma,
            "parameters": [p.to_json() for p in self.parameters],
            "coverage": self.coverage, "next_move": self.next_move}
        if self.message:
            rec["message"] = self.message
        return rec


@dataclass(frozen=True)
class Fitted:
    """An accepted :func:`calib.recalibrate` decision on the kept poses. Its sample
    indices (``used``, and ``fit``'s ``pose_indices``/``excluded_indices``) number the
    kept poses; the daemon maps them to rows of the capture session."""

    parameters: Mapping[str, float]     # every model parameter of the new calibration
    std: Mapping[str, float]            # 1-sigma of each identified one
    identified: tuple[str, ...]
    covariance: np.ndarray              # of the identified parameters, (n, n)
    sigma_over_bound: Mapping[str, float]
    fit: Mapping[str, Any]              # the version's ``fit`` object as calib made it
    used: tuple[int, ...]               # the poses the final estimate used
    notes: tuple[str, ...]
    forced: tuple[str, ...]
    #: The verdict: the sensors' agreement under the new model over the last
    #: ``calib.quality.RECENT_S`` of samples (``calib.quality.recent_agreement``), and
    #: the workspace coverage of the poses.
    recent_agreement: Mapping[str, Any] | None
    coverage: float


@dataclass(frozen=True)
class Refused:
    """A refused decision: the gate and its one-line message."""

    gate: str
    message: str


# -- the daemon to the worker -------------------------------------------------------------
@dataclass(frozen=True)
class Samples:
    """A batch of forwarded samples: counts (n, 4), status (n,), and each one's capture
    index (samples since the first forwarded, gaps counted); ``stamps`` (n, 7) are
    each one's index, seq, status, monotonic and wall-clock instants, gap and read
    delay (``daq.daemon.workerlink``'s columns: what a session needs to hold it)."""

    counts: np.ndarray
    status: np.ndarray
    index: np.ndarray
    stamps: np.ndarray | None = None


@dataclass(frozen=True)
class Locate:
    """After an accepted decision: find the kept poses (monotonic instants and seqs, in
    kept order) in the capture's finished files."""

    files: tuple[str, ...]
    t_mono: np.ndarray
    seq: np.ndarray


@dataclass(frozen=True)
class Cancel:
    """End now, write nothing."""


# -- the worker to the daemon -------------------------------------------------------------
@dataclass(frozen=True)
class Ready:
    """The worker started; ``nice`` is the niceness it runs at."""

    nice: int


@dataclass(frozen=True)
class Ack:
    """One :class:`Samples` taken."""


@dataclass(frozen=True)
class Decided:
    """The decision, with the kept poses' capture indices, the elapsed seconds of its
    snapshot and the progress record that reports it."""

    outcome: Fitted | Refused
    kept_index: np.ndarray
    elapsed_s: float
    progress: Progress


@dataclass(frozen=True)
class Located:
    """The kept poses' rows of ``/lvdt/raw`` (in log-time order, as ``recalibrate
    --from`` numbers them), their log times, and row 0's log time."""

    rows: np.ndarray
    log_ns: np.ndarray
    start_ns: int


@dataclass(frozen=True)
class NotLocated:
    """The kept poses are not (all) in the files; ``reason`` is one line."""

    reason: str


@dataclass(frozen=True)
class WorkerError:
    """The worker failed (its start, or the fit); the job fails with ``message``."""

    message: str


ToWorker = Samples | Locate | Cancel
FromWorker = Ready | Ack | Progress | Decided | Located | NotLocated | WorkerError
#: Every kind of message the pipe carries.
MESSAGES: tuple[type, ...] = (Samples, Locate, Cancel, Ready, Ack, Progress, Decided,
                              Located, NotLocated, WorkerError)
