"""Live values: each sample's leg lengths, orientation and consistency residual.

For every sample, with the calibration in force when it arrived: counts -> lengths
by eq. 3 (``calib.sensors``), lengths -> orientation by forward kinematics on all
four legs (``calib.kinematics``, weighted by the inverse sensor sigmas), and the
redundant sensor's disagreement (``consistency_mm``, ``residual_mm``: the paper's
closed-loop residual, eq. 4, seen live).

Where the work happens, and why. The acquisition loop only tags each sample with
the calibration in force (:class:`~daq.daemon.calibration_in_force.CalibrationSwitch`). The
recorder derives the samples of each ``chunk_seconds`` window in one vectorised call
(:func:`derive`, warm-started from the previous window's last pose): forward kinematics
costs about the same for ten poses as for one, so this is several times cheaper than
one call per sample and keeps the daemon near its CPU budget. ``daqctl
status``/``tail`` derive the newest sample on demand, in the control thread
(:class:`~daq.daemon.live.LiveState`), and the live stream in its subscribers' threads.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calib.kinematics import forward_kinematics, to_quaternion_and_zyz_deg
from calib.sensors import lengths_from_counts

from .calibration_in_force import ActiveCalibration

__all__ = ["Derived", "derive"]


@dataclass(frozen=True, slots=True)
class Derived:
    """One sample's live values, as plain floats ready for JSON.

    ``lengths_mm`` (4) eq. 3; ``quaternion`` (x, y, z, w) and ``zyz_deg`` (alpha,
    beta, gamma) of the end plate in the base frame; ``consistency_mm`` the weighted
    RMS misfit of the four legs; ``residual_mm`` (4) predicted minus measured
    lengths; ``converged`` whether forward kinematics converged;
    ``calibration_version`` None for the blueprint.
    """

    lengths_mm: list[float]
    quaternion: list[float]
    zyz_deg: list[float]
    consistency_mm: float
    residual_mm: list[float]
    converged: bool
    calibration_version: int | None


#: A warm-started pose whose legs disagree by more than this (mm), or that did not
#: converge, is solved again from its sub-chain start (a fast move, a bad sample).
_RESTART_MM = 5.0


def derive(cal: ActiveCalibration, counts: np.ndarray, start: np.ndarray | None = None
           ) -> tuple[list[Derived], np.ndarray]:
    """Live values of a batch of samples under one calibration.

    Vectorised: forward kinematics costs about the same for ten poses as for one
    (numpy call overhead dominates), so the recorder derives what arrived in the last
    ``chunk_seconds`` at once. With ``start`` (the last orientation of the previous
    batch) every pose starts there, a third cheaper than from the sub-chain
    solutions; poses that do not converge from it or end far off are solved again
    from their sub-chains.

    Parameters
    ----------
    cal : ActiveCalibration
    counts : array, shape (N, 4)
        Raw counts.
    start : array, shape (3, 3), optional
        Starting orientation for every pose.

    Returns
    -------
    list of Derived, and the last pose's rotation matrix, shape (3, 3)
    """
    model = cal.model
    lengths = lengths_from_counts(np.asarray(counts, dtype=float).reshape(-1, 4), model)
    n = len(lengths)
    if start is None:
        res = forward_kinematics(cal.geometry, lengths, weights=cal.weights)
        R, cons, resid, conv = res.R, res.consistency_mm, res.residual_mm, res.converged
    else:
        res = forward_kinematics(cal.geometry, lengths, weights=cal.weights,
                                 R_init=np.broadcast_to(start, (n, 3, 3)))
        R, cons, resid, conv = res.R, res.consistency_mm, res.residual_mm, res.converged
        redo = np.flatnonzero(~conv | (cons > _RESTART_MM))
        if redo.size:
            cold = forward_kinematics(cal.geometry, lengths[redo], weights=cal.weights)
            better = cold.converged | (cold.consistency_mm < cons[redo])
            take = redo[better]
            R, cons, resid, conv = R.copy(), cons.copy(), resid.copy(), conv.copy()
            R[take], cons[take] = cold.R[better], cold.consistency_mm[better]
            resid[take], conv[take] = cold.residual_mm[better], cold.converged[better]
    quat, zyz = to_quaternion_and_zyz_deg(R)
    q, z = quat.tolist(), zyz.tolist()
    c, r, ok, lens = cons.tolist(), resid.tolist(), conv.tolist(), lengths.tolist()
    return ([Derived(lens[i], q[i], z[i], c[i], r[i], ok[i], cal.version) for i in range(n)],
            R[-1])
