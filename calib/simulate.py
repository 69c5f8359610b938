"""A simulated shoulder: an operator moves the end plate by hand, four LVDTs report.

The motion goes from waypoint to waypoint, each drawn uniformly from the reachable
workspace (tilt <= tilt_max, swivel within +-swivel_max, every leg inside its
stroke), with a minimum-jerk speed profile at a hand's pace and short pauses. A
working robot moves otherwise: :class:`TaskMotion` repeats one cycle through a few
fixed waypoints (``motion="task"``), covering only part of the workspace, which is
what autonomous calibration has to work with (``calib.auto``). The
true lengths come from inverse kinematics (eq. 2) of a *true* model; the LVDT
voltages from eq. 3 inverted, plus Gaussian A/D noise, then 12-bit quantisation.
The noise is independent from sample to sample by default (the 40 mV are eight
counts, so the rounding to counts is dithered and independent too); ``noise_corr``
makes it a stationary AR(1) in time of the same rms, as a low-pass filter in an
LVDT's signal conditioning would. Deterministic for a seed: motion and noise draw
from separate streams.

Tilt is the Z-Y-Z angle beta; swivel is alpha + gamma, the rotation about the
plate's own axis.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

from . import kinematics
from .model import ShoulderModel, parse_param_list
from .sensors import volts_from_lengths, volts_to_counts

__all__ = ["TABLE1_TRUTH", "MOTIONS", "TASK_WAYPOINTS", "parse_truth", "reachable",
           "random_poses", "orientations", "HandMotion", "TaskMotion", "SimulatedShoulder",
           "SimulatedSession", "simulate"]

#: The closed-loop column of the paper's Table 1, mm.
TABLE1_TRUTH: dict[str, float] = {
    "d01": 96.8, "d02": 98.8, "d03": 94.6, "d04": 99.6,
    "A1x": 69.0, "A2x": -28.9, "A2y": 62.2,
}


#: The home pose as a unit quaternion (x, y, z, w).
_HOME = np.array([0.0, 0.0, 0.0, 1.0])

#: The simulated motions: an operator's hand, or a robot's repeated task.
MOTIONS = ("hand", "task")
#: The task's waypoints when none are given, (tilt, tilt direction, swivel) in degrees
#: (as :func:`calib.guide.tilt_direction_swivel`): a pick-and-place cycle over half of
#: the workspace (directions 0-200 degrees, between actuators 1 and 4 by way of 2,
#: tilts up to 30 of the 45 reachable), swivelling one way and back.
TASK_WAYPOINTS: tuple[tuple[float, float, float], ...] = (
    (10.0, 0.0, 0.0), (30.0, 60.0, 40.0), (25.0, 130.0, -20.0), (30.0, 200.0, 30.0))
#: A robot's dwell at each waypoint of its task (s): the work done there.
TASK_DWELL_S = 0.5


def parse_truth(text: str) -> dict[str, float]:
    """Parse ``d03=98.3,S3=3.731`` into a dict; names are spec parameter names.

    Raises
    ------
    ValueError
        Naming the bad item.
    """
    out: dict[str, float] = {}
    for item in filter(None, (s.strip() for s in text.split(","))):
        name, sep, value = item.partition("=")
        if not sep:
            raise ValueError(f"truth item {item!r}: expected NAME=VALUE")
        (name,) = parse_param_list(name.strip())
        try:
            out[name] = float(value)
        except ValueError:
            raise ValueError(f"truth item {item!r}: {value.strip()!r} is not a number") from None
    return out


def _tilt_swivel(R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    zyz = kinematics.to_zyz_deg(R)
    swivel = (zyz[:, 0] + zyz[:, 2] + 180.0) % 360.0 - 180.0
    return zyz[:, 1], swivel


def reachable(model: ShoulderModel, R: np.ndarray, margin_mm: float = 0.5) -> np.ndarray:
    """Mask (N,) of orientations inside the workspace, the strokes and the A/D range.

    A leg must be ``margin_mm`` inside its stroke, and its LVDT (with this model's
    gain and offset) inside the converter's range by as much: a saturated channel is
    a fault, not something the operator's normal motion produces.
    """
    tilt, swivel = _tilt_swivel(R)
    d = kinematics.inverse_kinematics(model.geometry(), R)
    lo, hi = model.leg_length_mm
    v = volts_from_lengths(d, model)
    vlo, vhi = model.adc_range_V
    vm = margin_mm / model.gains
    out: np.ndarray = ((tilt <= model.tilt_max_deg) & (np.abs(swivel) <= model.swivel_max_deg)
                       & np.all((d >= lo + margin_mm) & (d <= hi - margin_mm), axis=1)
                       & np.all((v >= vlo + vm) & (v <= vhi - vm), axis=1))
    return out


#: Candidate orientations :func:`random_poses` draws per pose asked for (and 100,000
#: at least) before it gives up: the workspace is then empty in practice (a stroke,
#: gain or A/D range that leaves almost no pose reachable), not slow to sample.
MAX_DRAWS_PER_POSE = 1000


def random_poses(model: ShoulderModel, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` orientations (n, 3, 3) drawn uniformly (by area of tilt) from the reachable set.

    Raises
    ------
    ValueError
        Fewer than ``n`` reachable in :data:`MAX_DRAWS_PER_POSE` draws per pose.
    """
    out: list[np.ndarray] = []
    got = drawn = 0
    limit = max(100_000, MAX_DRAWS_PER_POSE * n)
    cmin = np.cos(np.radians(model.tilt_max_deg))
    while got < n:
        if drawn >= limit:
            raise ValueError(f"no reachable workspace: {got} of {n} poses reachable in "
                             f"{drawn} random orientations (the model's strokes, gains "
                             f"{', '.join(f'{g:g}' for g in model.gains)} mm/V and A/D "
                             "range leave almost none)")
        m = max(64, 3 * (n - got))
        drawn += m
        alpha = rng.uniform(-180.0, 180.0, m)
        beta = np.degrees(np.arccos(rng.uniform(cmin, 1.0, m)))
        swivel = rng.uniform(-model.swivel_max_deg, model.swivel_max_deg, m)
        R = kinematics.from_zyz_deg(np.column_stack([alpha, beta, swivel - alpha]))
        R = R[reachable(model, R)]
        out.append(R)
        got += len(R)
    return np.concatenate(out)[:n]


def orientations(tilt_direction_swivel: np.ndarray) -> np.ndarray:
    """Orientations (N, 3, 3) from rows of (tilt, tilt direction, swivel), degrees: the
    Z-Y-Z angles (direction, tilt, swivel - direction)."""
    a = np.asarray(tilt_direction_swivel, dtype=float).reshape(-1, 3)
    return kinematics.from_zyz_deg(np.column_stack([a[:, 1], a[:, 0], a[:, 2] - a[:, 1]]))


def _slerp_move(q0: np.ndarray, q1: np.ndarray, speed_deg_s: float, dt: float
                ) -> tuple[np.ndarray, np.ndarray]:
    """The move from ``q0`` to ``q1`` (quaternions) as matrices, and the quaternion it
    ends at: slerp on the shorter arc, minimum-jerk in time, at ``speed_deg_s`` on
    average (at least 0.5 s)."""
    cos_half = float(np.dot(q0, q1))
    if cos_half < 0.0:                     # q and -q are one rotation: the shorter arc
        q1, cos_half = -q1, -cos_half
    half = np.arccos(min(cos_half, 1.0))   # half the rotation angle between them
    duration = max(np.degrees(2.0 * half) / speed_deg_s, 0.5)
    n = max(int(round(duration / dt)), 1)
    s = np.arange(1, n + 1) / n
    s = 10 * s ** 3 - 15 * s ** 4 + 6 * s ** 5          # minimum jerk
    if half < 1e-9:
        q = np.broadcast_to(q1, (n, 4))
    else:
        q = (np.sin((1.0 - s) * half)[:, None] * q0
             + np.sin(s * half)[:, None] * q1) / np.sin(half)
    return kinematics.from_quaternion(q), q1


class _Motion:
    """An endless trajectory cut into segments; :meth:`take` serves it in any blocks."""

    _buffer: np.ndarray

    def _segment(self) -> np.ndarray:
        raise NotImplementedError

    def take(self, n: int) -> np.ndarray:
        """The next ``n`` orientations, shape (n, 3, 3)."""
        parts = [self._buffer]
        have = len(self._buffer)
        while have < n:
            seg = self._segment()
            parts.append(seg)
            have += len(seg)
        allp = np.concatenate(parts)
        self._buffer = allp[n:]
        return allp[:n]


class HandMotion(_Motion):
    """An endless, deterministic hand-guided trajectory sampled at ``rate_hz``.

    ``speed_deg_s`` is the mean angular speed of a move; moves follow a
    minimum-jerk profile and end in a pause of up to ``pause_s`` seconds.
    """

    def __init__(self, model: ShoulderModel, rng: np.random.Generator, rate_hz: float,
                 speed_deg_s: float = 30.0, pause_s: float = 0.8):
        self._model = model
        self._rng = rng
        self._dt = 1.0 / rate_hz
        self._speed = speed_deg_s
        self._pause = pause_s
        self._current = _HOME                 # unit quaternion (x, y, z, w)
        self._buffer = np.empty((0, 3, 3))

    def _segment(self) -> np.ndarray:
        for _ in range(50):
            goal = kinematics.to_quaternion(random_poses(self._model, 1, self._rng))[0]
            poses, end = self._path(goal)
            if reachable(self._model, poses).all():
                self._current = end
                return poses
        poses, self._current = self._path(_HOME)   # home is always a safe way out
        return poses

    def _path(self, goal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The move to ``goal`` (a quaternion) and the pause after it, as matrices, and
        the quaternion it ends at."""
        move, q1 = _slerp_move(self._current, goal, self._speed, self._dt)
        hold = int(self._rng.uniform(0.0, self._pause) / self._dt)
        return np.concatenate([move, np.repeat(move[-1:], hold, axis=0)]), q1


class TaskMotion(_Motion):
    """A robot at work: one cycle through ``waypoints`` and back to the first, repeated.

    Each waypoint is (tilt, tilt direction, swivel) in degrees; the moves between them
    are those of :class:`HandMotion` (slerp, minimum jerk, ``speed_deg_s``) with a
    dwell of ``dwell_s`` at each. The first cycle starts from home (the lead-in); every
    later one is the same samples again. Deterministic: no random draw at all.

    Raises
    ------
    ValueError
        Fewer than two waypoints, or one (or a move between two) outside the
        reachable workspace, naming it (``waypoints[2]``).
    """

    def __init__(self, model: ShoulderModel, rate_hz: float,
                 waypoints: Sequence[Sequence[float]] = TASK_WAYPOINTS,
                 speed_deg_s: float = 30.0, dwell_s: float = TASK_DWELL_S):
        w = np.asarray(waypoints, dtype=float)
        if w.ndim != 2 or w.shape[1] != 3 or len(w) < 2 or not np.all(np.isfinite(w)):
            raise ValueError(f"waypoints: expected at least two [tilt, direction, swivel] "
                             f"in degrees, got {waypoints!r}")
        self.waypoints = w
        R = orientations(w)
        outside = np.flatnonzero(~reachable(model, R))
        if len(outside):
            i = int(outside[0])
            raise ValueError(f"waypoints[{i}] {_described(w[i])}: outside the reachable "
                             f"workspace (tilt at most {model.tilt_max_deg:g} deg, swivel "
                             f"within +-{model.swivel_max_deg:g} deg, every leg and LVDT "
                             "inside its range)")
        dt = 1.0 / rate_hz
        hold = int(dwell_s / dt)
        q = kinematics.to_quaternion(R)
        moves = []
        current = _HOME
        for i in range(len(w) + 1):
            poses, current = _slerp_move(current, q[i % len(w)], speed_deg_s, dt)
            if not reachable(model, poses).all():
                start = f"waypoints[{i - 1}]" if i else "home"
                raise ValueError(f"{start} to waypoints[{i % len(w)}]: the move between "
                                 "them leaves the reachable workspace; add a waypoint "
                                 "between them")
            moves.append(np.concatenate([poses, np.repeat(poses[-1:], hold, axis=0)]))
        #: The move from home to the first waypoint (once), and one cycle of the task:
        #: the samples from the first waypoint back to it (again and again).
        self.lead_in = moves[0]
        self.cycle = np.concatenate(moves[1:])
        self._buffer = np.empty((0, 3, 3))
        self._started = False

    def _segment(self) -> np.ndarray:
        if not self._started:
            self._started = True
            return self.lead_in
        return self.cycle


def _described(w: np.ndarray) -> str:
    return f"(tilt {w[0]:g}, direction {w[1]:g}, swivel {w[2]:g})"


@dataclass(frozen=True)
class SimulatedSession:
    """Simulated samples: ``t_s`` (N,), ``counts`` (N, 4) int, and the truth behind them.

    ``R_true`` (N, 3, 3) are the true orientations and ``lengths_mm`` (N, 4) the true
    leg lengths; ``truth`` is the true model.
    """

    t_s: np.ndarray
    counts: np.ndarray
    R_true: np.ndarray
    lengths_mm: np.ndarray
    truth: ShoulderModel


def _ar1(white: np.ndarray, rho: float, last: np.ndarray | None) -> np.ndarray:
    """``x_k = rho x_{k-1} + sqrt(1 - rho^2) w_k`` along axis 0, continuing from
    ``last`` (the previous block's final row; None: start stationary, ``x_0 = w_0``).

    Vectorised as a prefix scan: after the steps ``s = 1, 2, 4, ...`` each row holds
    the sum over every earlier input weighted by ``rho`` to the distance.
    """
    x: np.ndarray = white * math.sqrt(1.0 - rho * rho)
    if last is None:
        x[0] = white[0]
    else:
        x[0] += rho * last
    s = 1
    while s < len(x):
        x[s:] = x[s:] + rho ** s * x[:-s]
        s *= 2
    return x


class SimulatedShoulder:
    """A stream of simulated samples from a true model, deterministic for ``seed``.

    ``noise_V_rms`` defaults to the model's A/D noise (40 mV for the blueprint);
    ``noise_corr`` (0: independent samples) is the correlation of one channel's noise
    between consecutive samples (AR(1); the rms stays ``noise_V_rms``). ``motion``:
    ``"hand"`` (:class:`HandMotion`, drawn from the seed) or ``"task"``
    (:class:`TaskMotion` through ``waypoints``, default :data:`TASK_WAYPOINTS`); the
    noise draws are the same for either.
    """

    def __init__(self, truth: ShoulderModel, seed: int = 0, rate_hz: float | None = None,
                 noise_V_rms: float | None = None, speed_deg_s: float = 30.0,
                 noise_corr: float = 0.0, motion: str = "hand",
                 waypoints: Sequence[Sequence[float]] | None = None):
        if not (math.isfinite(noise_corr) and 0.0 <= noise_corr < 1.0):
            raise ValueError(f"noise_corr must be in [0, 1), got {noise_corr!r}")
        if motion not in MOTIONS:
            raise ValueError(f"motion: {motion!r} is not one of {', '.join(MOTIONS)}")
        if waypoints is not None and motion != "task":
            raise ValueError("waypoints: only with motion 'task'")
        motion_seed, noise_seed = np.random.SeedSequence(seed).spawn(2)
        self.truth = truth
        self.rate_hz = float(rate_hz or truth.rate_hz)
        self.noise_V_rms = truth.noise_V_rms if noise_V_rms is None else float(noise_V_rms)
        self.noise_corr = float(noise_corr)
        self._last_noise: np.ndarray | None = None
        self.motion = motion
        self._motion: _Motion
        if motion == "task":
            self._motion = TaskMotion(truth, self.rate_hz, TASK_WAYPOINTS if waypoints is None
                                      else waypoints, speed_deg_s=speed_deg_s)
        else:
            self._motion = HandMotion(truth, np.random.default_rng(motion_seed), self.rate_hz,
                                      speed_deg_s=speed_deg_s)
        self._noise = np.random.default_rng(noise_seed)
        self._geom = truth.geometry()
        self._n = 0

    def take(self, n: int) -> SimulatedSession:
        """The next ``n`` samples."""
        R = self._motion.take(n)
        d = kinematics.inverse_kinematics(self._geom, R)
        noise = self._noise.normal(0.0, self.noise_V_rms, d.shape)
        if self.noise_corr and n:
            noise = _ar1(noise, self.noise_corr, self._last_noise)
            self._last_noise = noise[-1].copy()
        V = volts_from_lengths(d, self.truth) + noise
        counts = volts_to_counts(V, self.truth)
        t = (self._n + np.arange(n)) / self.rate_hz
        self._n += n
        return SimulatedSession(t_s=t, counts=counts, R_true=R, lengths_mm=d, truth=self.truth)


def simulate(model: ShoulderModel, seconds: float, *, truth: Mapping[str, float] | None = None,
             seed: int = 0, rate_hz: float | None = None,
             noise_V_rms: float | None = None, noise_corr: float = 0.0,
             motion: str = "hand", waypoints: Sequence[Sequence[float]] | None = None
             ) -> SimulatedSession:
    """A session of ``seconds`` of hand (or task) motion at ``rate_hz`` (default the
    model's).

    ``truth`` overrides true parameters of ``model`` by name (ties re-derived);
    ``noise_corr``, ``motion`` and ``waypoints`` see :class:`SimulatedShoulder`.
    """
    true_model = model.with_values(dict(truth or {}))
    sim = SimulatedShoulder(true_model, seed=seed, rate_hz=rate_hz, noise_V_rms=noise_V_rms,
                            noise_corr=noise_corr, motion=motion, waypoints=waypoints)
    return sim.take(int(round(seconds * sim.rate_hz)))
