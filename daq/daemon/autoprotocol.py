"""What the auto-calibrator's daemon side and its worker process say to each other.

:mod:`daq.daemon.autocal` (the daemon's side) and :mod:`daq.daemon.autoworker` (the
worker process) talk over one ``multiprocessing`` pipe, as the live job does
(:mod:`daq.daemon.jobprotocol`, whose :class:`~daq.daemon.jobprotocol.Samples`,
:class:`~daq.daemon.jobprotocol.Ack`, :class:`~daq.daemon.jobprotocol.Ready`,
:class:`~daq.daemon.jobprotocol.Cancel` and
:class:`~daq.daemon.jobprotocol.WorkerError` are used here as they are). The rest:

- the daemon starts the worker with an :class:`AutoSpec` and sends, beside the
  samples, the drift watch's verdict once a second (:class:`Judged`) and each
  calibration that comes into force (:class:`InForce`);
- the worker sends its state at least twice a second (:class:`AutoState`, also its
  heartbeat) and each fit's outcome (:class:`AutoFitted`), with the stamps of the
  poses fitted, so the daemon can write them as a session.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Mapping

import numpy as np

from calib.model import ShoulderModel

from .jobprotocol import Ack, Cancel, Ready, Samples, WorkerError

if TYPE_CHECKING:
    from calib.auto import Outcome

__all__ = ["AutoSpec", "InForce", "Judged", "AutoState", "AutoFitted", "ToAutoWorker",
           "FromAutoWorker", "MESSAGES"]


@dataclass(frozen=True)
class InForce:
    """A calibration in force: its model, label (``v6``), the 1-sigma of its version
    (empty for the blueprint) and the parameters already decided under it (an open
    proposal of the store on it: no second one, after a restart too)."""

    model: ShoulderModel
    label: str
    active_std: Mapping[str, float] = field(default_factory=dict)
    decided: tuple[str, ...] = ()


@dataclass(frozen=True)
class AutoSpec:
    """What the worker process needs to start: the calibration in force, the board's
    rate (seconds of motion from sample numbers) and the collector's window."""

    in_force: InForce
    rate_hz: float
    window_s: float


@dataclass(frozen=True)
class Judged:
    """The drift watch's verdict (``status --json``'s ``calibration_health``)."""

    verdict: Mapping[str, Any]


@dataclass(frozen=True)
class AutoState:
    """The worker's state (:meth:`calib.auto.AutoCalibrator.status`): poses kept, what
    is pending, the last outcome."""

    state: Mapping[str, Any]


@dataclass(frozen=True)
class AutoFitted:
    """A fit's outcome, and the stamps (``workerlink``'s columns, (K, 7)) of the poses
    it was fitted on (``outcome.counts``, in the same order)."""

    outcome: "Outcome"
    stamps: np.ndarray


ToAutoWorker = Samples | Judged | InForce | Cancel
FromAutoWorker = Ready | Ack | AutoState | AutoFitted | WorkerError
#: Every kind of message the pipe carries.
MESSAGES: tuple[type, ...] = (Samples, Judged, InForce, Cancel, Ready, Ack, AutoState,
                              AutoFitted, WorkerError)
