"""Guided calibration from a stream of poses: a bounded informative subset, the 1-sigma
it predicts, and where to move next.

During ``daqctl recalibrate --live`` the operator moves the end plate by hand while
the daemon's calibration worker feeds every sample to a :class:`PoseGuide`:

- **Usable poses.** A sample is a pose when no channel is flagged, clipped at the
  converter's ends, and forward kinematics converges on it (under the current
  estimate). Its row of the reduced ML identification Jacobian (``calib.reduced``:
  ``de_k/dx`` in sigma units, the poses eliminated as in eq. 4's implicit loop)
  is what it is worth.
- **A bounded subset.** At most ``capacity`` poses are kept (an hour of motion takes
  the same memory as a minute). Until the subset is full every pose is kept; then a
  new pose replaces the kept one whose exchange most lowers the criterion (a
  Fedorov exchange, the streaming form of :func:`calib.poses.select_poses`):
  rank-one updates of the covariance ``C = (sum g g^T)^-1`` give, for every kept pose
  at once, the variances after swapping it for the new one. The criterion is the
  power mean ``sum_j (C_jj / t_j^2)^4`` of the variances against their targets: it
  follows the worst parameter while still valuing the others.
- **Predicted 1-sigma.** ``sqrt(C_jj)``: the Cramer-Rao bound on the kept poses at the
  current estimate (what the final fit will report for independent noise at the
  model's level). After a decision, :meth:`relinearize` can take how far the 1-sigma
  :func:`calib.recalibrate` reported was above that bound (``Decision.sigma_over_bound``:
  a noisier board, noise correlated in time; ``docs/ml.md``, "How the 1-sigma is
  computed"), which then scales every later prediction, so the job does not stop on a
  bound the decision will not reach.
- **Workspace coverage and the next move.** The reachable workspace is cut into
  cells of tilt, tilt direction and swivel (tilt and direction: where the plate's
  axis points; swivel: the turn about it, as in ``calib.simulate``). Noise-free
  probe poses spread over the reachable set give each cell's information per pose;
  the advised cell is the one whose poses would most reduce the worst sigma, told in
  words an operator at the machine can follow (toward which actuator, how far, which
  way to swivel). The advice is a :class:`Region`: its cell number, bands and words
  come from one place (:meth:`PoseGuide.region`), so a drawing of the cell
  (:meth:`PoseGuide.target_pose`, :meth:`PoseGuide.cell_coverage`; ``daq.scene``) and
  the words on the terminal cannot disagree.

Pure numpy on top of ``calib.reduced`` (Jacobians), ``calib.kinematics`` and
``calib.simulate`` (the reachable set); the worker decides when to stop
(:attr:`GuideState.done`) and :func:`calib.recalibrate` decides what to accept.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Iterable, Mapping

import numpy as np

from . import kinematics
from .model import GAINS, ShoulderModel, parse_param_list
from .reduced import reduced_terms
from .sensors import counts_to_volts, volts_from_lengths
from .simulate import random_poses

__all__ = ["DEFAULT_CAPACITY", "DEFAULT_TARGET_MM", "GuideState", "PoseGuide", "Region",
           "cell_of", "tilt_direction_swivel", "workspace_coverage"]

#: Poses kept for the fit: about a minute of moving motion; the final ML fit on them
#: takes about a second.
DEFAULT_CAPACITY = 1200
#: 1-sigma every fitted parameter must reach (mm; gains: the length error at full scale).
DEFAULT_TARGET_MM = 0.05
#: Counts this close to either end of the converter are clipped, not poses.
_CLIP_COUNTS = 2
#: Tilt band edges (degrees); the first band is "upright", direction left out.
_TILT_EDGES = (0.0, 15.0, 30.0, 90.0)
#: Tilt-direction sectors (45 degrees each, centred on 0, 45, ... of the base frame).
_SECTORS = 8
#: Swivel band edges (degrees).
_SWIVEL_EDGES = (-180.0, -30.0, 30.0, 180.0)
#: Usable poses seen in a cell before it counts as covered.
_COVERED = 5
#: Poses the advice assumes the operator adds in the advised cell (a second of motion).
_ADVICE_POSES = 20.0
#: Swaps between two recomputations of the covariance from the kept rows.
_REFRESH_SWAPS = 200


def tilt_direction_swivel(R: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Tilt (degrees from upright), its direction (azimuth in the base frame, degrees)
    and swivel (the turn about the plate's axis, degrees in -180..180) of (N, 3, 3)
    orientations: Z-Y-Z angles ``(alpha, beta, gamma)`` as ``(beta, alpha, alpha+gamma)``."""
    zyz = kinematics.to_zyz_deg(np.asarray(R, dtype=float).reshape(-1, 3, 3))
    swivel = (zyz[:, 0] + zyz[:, 2] + 180.0) % 360.0 - 180.0
    return zyz[:, 1], zyz[:, 0] % 360.0, swivel


@dataclass(frozen=True)
class Region:
    """A cell of the workspace: tilt band, direction sector (None upright), swivel band,
    the words telling an operator how to get there, and the cell's number
    (:func:`cell_of`)."""

    tilt_deg: tuple[float, float]
    direction_deg: tuple[float, float] | None
    swivel_deg: tuple[float, float]
    words: str
    cell: int


@dataclass(frozen=True)
class GuideState:
    """What the guide predicts now.

    ``sigma`` per fitted parameter (None until the kept poses identify them all);
    ``targets`` in the same units (mm; mm/V for gains); ``units``; ``coverage`` the
    fraction of reachable cells with at least a few usable poses; ``next_move`` the
    cell whose poses would most reduce the worst sigma (None once done).
    """

    usable: int
    seen: int
    kept: int
    names: tuple[str, ...]
    sigma: tuple[float | None, ...]
    targets: tuple[float, ...]
    units: tuple[str, ...]
    coverage: float
    next_move: Region | None

    @property
    def done(self) -> bool:
        """Every fitted parameter's predicted 1-sigma is at most its target."""
        return all(s is not None and s <= t for s, t in zip(self.sigma, self.targets))

    @property
    def worst(self) -> str | None:
        """The parameter furthest from its target (None when none is identified yet)."""
        if any(s is None for s in self.sigma):
            return None
        ratio = [float(s) / t for s, t in zip(self.sigma, self.targets) if s is not None]
        return self.names[int(np.argmax(ratio))]


def cell_of(R: np.ndarray) -> np.ndarray:
    """Cell numbers (N,) of orientations (N, 3, 3): swivel band * 17 + (0 upright, else
    1 + tilt band * 8 + direction sector)."""
    tilt, direction, swivel = tilt_direction_swivel(R)
    band = np.clip(np.searchsorted(_TILT_EDGES, tilt, side="right") - 1, 0, 2)
    sector = np.floor(((direction + 22.5) % 360.0) / 45.0).astype(np.int64) % _SECTORS
    sw = np.clip(np.searchsorted(_SWIVEL_EDGES, swivel, side="right") - 1, 0, 2)
    inner = np.where(band == 0, 0, 1 + (band - 1) * _SECTORS + sector)
    return np.asarray(sw * (1 + 2 * _SECTORS) + inner, dtype=np.int64)


def _usable(counts: np.ndarray, counts_max: int, status: np.ndarray | None) -> np.ndarray:
    """Samples that may be poses: no channel clipped at the converter's ends, none
    flagged."""
    ok = np.all((counts >= _CLIP_COUNTS) & (counts <= counts_max - _CLIP_COUNTS), axis=1)
    if status is not None:
        ok &= np.asarray(status).reshape(len(counts)) == 0
    return np.asarray(ok)


def workspace_coverage(model: ShoulderModel, counts: np.ndarray,
                       status: np.ndarray | None = None, *, probes: int = 2000,
                       seed: int = 0) -> float:
    """The share of the reachable workspace's cells holding :data:`_COVERED` usable poses
    or more: what :attr:`GuideState.coverage` says during a live job, for samples
    recorded (``recalibrate --from``), under ``model``."""
    c = np.asarray(counts, dtype=np.int64).reshape(-1, 4)
    reachable = np.unique(cell_of(random_poses(model, probes, np.random.default_rng(seed))))
    c = c[_usable(c, model.counts_max, status)]
    counts_per = np.zeros(3 * (1 + 2 * _SECTORS), dtype=np.int64)
    if len(c):
        param = model.parameterization(("d01",))
        t = reduced_terms(model, param, param.x0, counts_to_volts(c, model), with_jac=False)
        np.add.at(counts_per, cell_of(t.R[t.inner_converged]), 1)
    return float(np.count_nonzero(counts_per[reachable] >= _COVERED) / max(len(reachable), 1))


class PoseGuide:
    """Streaming pose selection with predicted 1-sigma, coverage and advice.

    Parameters
    ----------
    model : ShoulderModel
        The current estimate (the active calibration with given gains); the Jacobian
        is taken there, and again at each :meth:`relinearize`.
    params : str or iterable of str
        The fitted parameters (names or groups).
    target_mm : float
        The 1-sigma to reach; a gain's target is ``target_mm`` divided by the largest
        voltage of the converter (the same length error at full scale).
    capacity : int
        Poses kept at most.
    probes : int
        Noise-free reachable poses used to map the workspace and rate its cells.
    seed : int
        For the probe poses (the advice is deterministic).
    """

    def __init__(self, model: ShoulderModel, params: str | Iterable[str], *,
                 target_mm: float = DEFAULT_TARGET_MM, capacity: int = DEFAULT_CAPACITY,
                 probes: int = 2000, seed: int = 0) -> None:
        names = parse_param_list(params if isinstance(params, str) else ",".join(params))
        if not (math.isfinite(target_mm) and target_mm > 0):
            raise ValueError(f"target_mm must be a positive number, got {target_mm!r}")
        if capacity < len(names):
            raise ValueError(f"capacity {capacity} is below the {len(names)} parameters")
        self.names = names
        self.capacity = int(capacity)
        self.target_mm = float(target_mm)
        vmax = max(abs(v) for v in model.adc_range_V)
        self.targets = np.array([target_mm / vmax if n in GAINS else target_mm
                                 for n in names])
        self.units = tuple("mm/V" if n in GAINS else "mm" for n in names)
        n = len(names)
        self._counts = np.zeros((self.capacity, 4), dtype=np.int64)
        self._index = np.zeros(self.capacity, dtype=np.int64)
        self._rows = np.zeros((self.capacity, n))
        self._kept = 0
        self._C: np.ndarray | None = None      # (sum g g^T)^-1 of the kept rows
        self._scale = np.ones(n)               # decided 1-sigma over the bound (>= 1)
        self._swaps = 0
        self.usable = 0
        self.seen = 0
        self._n_cells = 3 * (1 + 2 * _SECTORS)
        self._cell_counts = np.zeros(self._n_cells, dtype=np.int64)
        self._probe_R = random_poses(model, probes, np.random.default_rng(seed))
        self._probe_cells = cell_of(self._probe_R)
        self.reachable_cells = np.unique(self._probe_cells)
        self._azimuths = np.degrees(np.arctan2(model.geometry().A[:, 1],
                                               model.geometry().A[:, 0])) % 360.0
        self.relinearize(model)

    # -- feeding -------------------------------------------------------------------------
    def add(self, counts: np.ndarray, status: np.ndarray | None = None,
            index: np.ndarray | None = None) -> int:
        """Offer samples (N, 4) in acquisition order; returns how many were usable.

        ``status`` (N,) status bits (non-zero: a flagged channel); ``index`` (N,) the
        samples' numbers in the capture (default: counting from the samples seen).
        """
        c = np.asarray(counts, dtype=np.int64).reshape(-1, 4)
        n = len(c)
        idx = (np.arange(self.seen, self.seen + n, dtype=np.int64) if index is None
               else np.asarray(index, dtype=np.int64).reshape(n))
        self.seen += n
        ok = _usable(c, self._model.counts_max, status)
        if not ok.any():
            return 0
        c, idx = c[ok], idx[ok]
        t = reduced_terms(self._model, self._param, self._x, counts_to_volts(c, self._model))
        assert t.jac is not None
        good = t.inner_converged & np.all(np.isfinite(t.jac), axis=1)
        c, idx, rows, R = c[good], idx[good], t.jac[good], t.R[good]
        np.add.at(self._cell_counts, cell_of(R), 1)
        self.usable += len(c)
        for k in range(len(c)):
            self._offer(c[k], int(idx[k]), rows[k])
        return len(c)

    def _offer(self, counts: np.ndarray, index: int, g: np.ndarray) -> None:
        if self._kept < self.capacity or self._C is None:
            # below capacity every pose is kept; full but still not identifying every
            # parameter (a motion that never reaches part of the workspace), no pose
            # can be valued: the new one replaces the oldest
            k = (self._kept if self._kept < self.capacity
                 else int(np.argmin(self._index[:self._kept])))
            self._counts[k], self._index[k], self._rows[k] = counts, index, g
            self._kept = max(self._kept, k + 1)
            # recomputed, not updated rank-one: from the first identifiable (nearly
            # singular, entries ~1e10) inverse on, Sherman-Morrison updates cancel
            # catastrophically and a variance could come out 0 (a premature "done")
            self._C = self._inverse()
            return
        C = self._C
        Cg = C @ g
        d = float(g @ Cg)
        G = self._rows
        h0 = np.einsum("ki,ki->k", G @ C, G)
        if d <= h0.min():                # worth less than every kept pose: no swap helps
            return
        C_add = C - np.outer(Cg, Cg) / (1.0 + d)
        U = G @ C_add                                # (K, n)
        h = np.einsum("ki,ki->k", U, G)              # leverages within M + g g^T
        keep = np.diagonal(C_add)[None, :] + U * U / (1.0 - h)[:, None]
        f = np.sum((keep / self.targets ** 2) ** 4, axis=1)
        i = int(np.argmin(f))
        if not f[i] < self._criterion(C) * (1.0 - 1e-9):
            return
        self._counts[i], self._index[i], self._rows[i] = counts, index, g
        self._swaps += 1
        if self._swaps % _REFRESH_SWAPS == 0:
            self._C = self._inverse()
        else:
            self._C = C_add + np.outer(U[i], U[i]) / (1.0 - h[i])

    def discard_before(self, index: int) -> int:
        """Remove the kept poses numbered below ``index``, whatever their worth (ageing:
        the oldest leave first); returns how many left. The coverage counts keep them."""
        keep = self._index[:self._kept] >= index
        k = int(np.count_nonzero(keep))
        gone = self._kept - k
        if gone:
            for a in (self._counts, self._index, self._rows):
                a[:k] = a[:self._kept][keep]
            self._kept = k
            self._C = self._inverse()
        return gone

    def _criterion(self, C: np.ndarray) -> float:
        return float(np.sum((np.diagonal(C) / self.targets ** 2) ** 4))

    def _inverse(self) -> np.ndarray | None:
        """``(G^T G)^-1`` of the kept rows, or None while they do not identify every
        parameter (column-scaled, eq. 7, smallest eigenvalue below 1e-10)."""
        G = self._rows[:self._kept]
        if self._kept < len(self.names):
            return None
        M = G.T @ G
        dg = np.sqrt(np.diagonal(M))
        if not np.all(dg > 0):
            return None
        Ms = M / np.outer(dg, dg)
        if np.linalg.eigvalsh(Ms)[0] < 1e-10:
            return None
        return np.asarray(np.linalg.inv(Ms) / np.outer(dg, dg))

    def relinearize(self, model: ShoulderModel,
                    sigma_scale: Mapping[str, float] | None = None) -> None:
        """Take the Jacobian at a new estimate (after a fit): the kept poses' rows, the
        probes' rows and the covariance are recomputed there.

        ``sigma_scale``: per fitted parameter, the decided 1-sigma over the bound
        (``Decision.sigma_over_bound``, at least 1: the bound is the least possible),
        which scales the predictions from now on; without it the scale is kept.
        """
        if sigma_scale is not None:
            self._scale = np.array([max(float(sigma_scale[n]), 1.0) for n in self.names])
        self._model = model
        self._param = model.parameterization(self.names)
        self._x = self._param.x0
        if self._kept:
            c = self._counts[:self._kept]
            t = reduced_terms(model, self._param, self._x, counts_to_volts(c, model))
            assert t.jac is not None
            self._rows[:self._kept] = np.where(np.isfinite(t.jac), t.jac, 0.0)
        self._C = self._inverse()
        # the probes: noise-free voltages of the reachable poses under this model
        d = kinematics.inverse_kinematics(model.geometry(), self._probe_R)
        volts = volts_from_lengths(d, model)
        t = reduced_terms(model, self._param, self._x, volts, R_init=self._probe_R)
        assert t.jac is not None
        ok = t.inner_converged & np.all(np.isfinite(t.jac), axis=1)
        J, cells = t.jac[ok], self._probe_cells[ok]
        n = len(self.names)
        info = np.zeros((self._n_cells, n, n))
        np.add.at(info, cells, np.einsum("ki,kj->kij", J, J))
        per = np.bincount(cells, minlength=self._n_cells).astype(float)
        self._cell_info = info / np.where(per > 0, per, 1.0)[:, None, None]  # per pose

    # -- what it predicts --------------------------------------------------------------------
    @property
    def kept_counts(self) -> np.ndarray:
        """The kept poses' counts (K, 4), in acquisition order."""
        return np.asarray(self._counts[:self._kept][self._order()])

    @property
    def kept_index(self) -> np.ndarray:
        """The kept poses' sample numbers in the capture (K,), increasing."""
        return np.asarray(self._index[:self._kept][self._order()])

    def _order(self) -> np.ndarray:
        return np.argsort(self._index[:self._kept], kind="stable")

    def _bound(self) -> np.ndarray | None:
        """The Cramer-Rao 1-sigma (n,) of the kept poses, or None while not identified."""
        if self._C is None:
            return None
        return np.asarray(np.sqrt(np.clip(np.diagonal(self._C), 0.0, None)))

    def sigma(self) -> np.ndarray | None:
        """Predicted 1-sigma (n,) on the kept poses (the bound, scaled as the last
        decision given to :meth:`relinearize` showed), or None while not identified."""
        bound = self._bound()
        return None if bound is None else bound * self._scale

    def state(self) -> GuideState:
        """Predicted 1-sigma, coverage and the advised next move."""
        s = self.sigma()
        covered = np.count_nonzero(self._cell_counts[self.reachable_cells] >= _COVERED)
        state = GuideState(
            usable=self.usable, seen=self.seen, kept=self._kept, names=self.names,
            sigma=tuple(float(v) for v in s) if s is not None else (None,) * len(self.names),
            targets=tuple(float(t) for t in self.targets), units=self.units,
            coverage=float(covered / max(len(self.reachable_cells), 1)), next_move=None)
        if state.done:
            return state
        return dataclasses.replace(state, next_move=self._advice())

    def _advice(self) -> Region:
        """The reachable cell whose poses would most reduce the worst normalised sigma."""
        G = self._rows[:self._kept]
        n = len(self.names)
        M = G.T @ G
        cells = self.reachable_cells
        trial = M[None, :, :] + _ADVICE_POSES * self._cell_info[cells]
        scale = np.sqrt(np.clip(np.diagonal(trial, axis1=1, axis2=2), 1e-300, None))
        ridge = 1e-9 * np.eye(n)
        Ms = trial / (scale[:, :, None] * scale[:, None, :]) + ridge
        var = np.diagonal(np.linalg.inv(Ms), axis1=1, axis2=2) / scale ** 2
        worst = np.max(var * self._scale ** 2 / self.targets ** 2, axis=1)
        # among near-ties, the cell with the fewest poses so far
        best = worst.min()
        tied = cells[worst <= best * (1.0 + 1e-3)]
        cell = int(tied[np.argmin(self._cell_counts[tied])])
        return self.region(cell)

    def cell_coverage(self) -> tuple[np.ndarray, np.ndarray]:
        """The reachable cells' numbers (M,) and how covered each is (M,): the usable
        poses seen there over the number that makes it covered, at most 1 (the cells
        :attr:`GuideState.coverage` counts are those at 1)."""
        counts = self._cell_counts[self.reachable_cells]
        return self.reachable_cells.copy(), np.minimum(counts / _COVERED, 1.0)

    def target_pose(self, region: Region) -> np.ndarray:
        """A reachable orientation (3, 3) in ``region``'s cell: of the probe poses there,
        the one nearest the cell's centre (the middle of its tilt, direction and swivel
        bands within the workspace), where a drawing of the advice puts the plate."""
        sw = region.swivel_deg
        swivel = 0.5 * (max(sw[0], -self._model.swivel_max_deg)
                        + min(sw[1], self._model.swivel_max_deg))
        if region.direction_deg is None:
            tilt, direction = 0.0, 0.0
        else:
            tilt = 0.5 * (region.tilt_deg[0] + region.tilt_deg[1])
            a, b = region.direction_deg
            direction = a + 0.5 * ((b - a) % 360.0)
        centre = kinematics.from_zyz_deg(np.array([[direction, tilt, swivel - direction]]))[0]
        R = self._probe_R[self._probe_cells == region.cell]
        return np.asarray(R[int(np.argmax(np.einsum("kij,ij->k", R, centre)))])

    # -- cells -------------------------------------------------------------------------------
    def region(self, cell: int) -> Region:
        """The cell numbered ``cell``: its bands and the words that lead there."""
        sw, inner = divmod(cell, 1 + 2 * _SECTORS)
        swivel = (_SWIVEL_EDGES[sw], _SWIVEL_EDGES[sw + 1])
        swivel_shown = (max(swivel[0], -self._model.swivel_max_deg),
                        min(swivel[1], self._model.swivel_max_deg))
        if sw == 1:
            turn = f"swivel little (within {swivel[1]:g} deg either way)"
        else:
            lo, hi = sorted(abs(v) for v in swivel_shown)
            way = "anticlockwise" if sw == 2 else "clockwise"
            turn = f"swivel {lo:g}-{hi:g} deg {way} (seen from above)"
        if inner == 0:
            tilt = (_TILT_EDGES[0], _TILT_EDGES[1])
            return Region(tilt, None, swivel, f"keep it nearly upright (tilt under "
                                              f"{tilt[1]:g} deg), {turn}", cell)
        band, sector = divmod(inner - 1, _SECTORS)
        tilt = (_TILT_EDGES[band + 1], min(_TILT_EDGES[band + 2], self._model.tilt_max_deg))
        centre = 45.0 * sector
        direction = ((centre - 22.5) % 360.0, (centre + 22.5) % 360.0)
        return Region(tilt, direction, swivel,
                      f"tilt {tilt[0]:g}-{tilt[1]:g} deg {self._toward(centre)}, {turn}",
                      cell)


    def _toward(self, azimuth: float) -> str:
        """A direction in the base frame by the actuators an operator sees."""
        diff = (self._azimuths - azimuth + 180.0) % 360.0 - 180.0
        order = np.argsort(np.abs(diff))
        first = int(order[0])
        if abs(diff[first]) <= 22.5:
            return f"toward actuator {first + 1}"
        # the nearest actuators on either side of the direction
        left = [i for i in order if diff[i] > 0]
        right = [i for i in order if diff[i] < 0]
        if left and right:
            a, b = sorted((int(left[0]) + 1, int(right[0]) + 1))
            return f"between actuators {a} and {b}"
        return f"toward actuator {first + 1}"
