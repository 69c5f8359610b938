"""Pose selection (paper sections 4.1.3, 4.2): m of N poses that identify best.

The criterion is the paper's: maximise ``sigma_min`` (eq. 12) of the column-scaled
identification Jacobian of the chosen poses, with the condition number (eq. 14)
breaking ties. Both come from the information matrix ``M = sum_k J_k^T J_k`` of
the subset (n x n): column scaling is ``D = diag(M)^-1/2``, recomputed for every
subset from its diagonal, and ``sigma^2`` are the eigenvalues of ``D M D``.

The search is a greedy start followed by an exchange algorithm in the
DETMAX/Fedorov family:

1. greedy: while the subset does not yet determine every parameter, add the pose
   that most increases ``log det(D M D + delta I)``; then the one that most
   increases ``sigma_min``, until m poses are chosen;
2. exchange: add the best outside pose, then drop the member whose removal leaves
   the best subset; keep the swap if it improves the criterion; repeat until no
   swap does.

Every step evaluates candidates in batches (rank-r updates ``M + J_k^T J_k``,
batched eigenvalues of small n x n matrices). With many candidates a first-order
screen (the gain of the weakest eigen-directions, ``|J_k D v_j|^2``) keeps the
exact evaluation to the most promising ``screen`` poses, so 20,000 candidates take
seconds. The per-pose blocks may have any number of rows r: 4 for the paper's
eq. 4, 1 for the maximum-likelihood method's reduced residual.
"""

from __future__ import annotations

from dataclasses import dataclass

from typing import Any

import numpy as np

__all__ = ["PoseSelection", "select_poses", "subset_observability"]

_LOGDET_DELTA = 1e-6


@dataclass(frozen=True)
class PoseSelection:
    """Chosen poses and the conditioning they reach.

    ``indices`` (m,) sorted indices into the candidates; ``sigma_min`` and
    ``condition`` of the chosen subset's column-scaled Jacobian; ``greedy_sigma_min``
    after the greedy start; ``iterations`` exchange rounds and ``exchanges``
    accepted swaps; ``candidates`` N.
    """

    indices: np.ndarray
    sigma_min: float
    condition: float
    greedy_sigma_min: float
    iterations: int
    exchanges: int
    candidates: int

    def to_dict(self) -> dict[str, Any]:
        return {"indices": self.indices.tolist(), "sigma_min": self.sigma_min,
                "condition": self.condition, "greedy_sigma_min": self.greedy_sigma_min,
                "iterations": self.iterations, "exchanges": self.exchanges,
                "candidates": self.candidates}


def _scaled(M: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``D M D`` and ``D = diag(M)^-1/2`` (1 for empty columns), batched: eq. 7 on M."""
    dg = np.diagonal(M, axis1=-2, axis2=-1)
    D = np.where(dg > 0.0, 1.0 / np.sqrt(np.where(dg > 0.0, dg, 1.0)), 1.0)
    return M * D[..., :, None] * D[..., None, :], D


def _current(M: np.ndarray) -> tuple[float, float]:
    """(sigma_min, condition) of the scaled information matrix ``M``."""
    smin, cond = _criterion(_scaled_eigh(M)[0])
    return float(smin), float(cond)


def _scaled_eigh(M: np.ndarray, vectors: bool = False) -> tuple[np.ndarray, ...]:
    """Eigenvalues (and vectors, and D) of the scaled information matrix, batched."""
    Ms, D = _scaled(M)
    if vectors:
        lam, V = np.linalg.eigh(Ms)
        return lam, V, D
    return np.linalg.eigvalsh(Ms), D


def _criterion(lam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``sigma_min`` and condition number from scaled eigenvalues (..., n)."""
    lo = np.clip(lam[..., 0], 0.0, None)
    with np.errstate(divide="ignore"):
        cond = np.where(lo > 0.0, np.sqrt(lam[..., -1] / np.where(lo > 0, lo, 1.0)), np.inf)
    return np.sqrt(lo), cond


def _best(smin: np.ndarray, cond: np.ndarray, rtol: float) -> int:
    """Index of the largest sigma_min; among near-ties, the smallest condition."""
    top = smin.max()
    tied = np.flatnonzero(smin >= top * (1.0 - rtol))
    return int(tied[np.argmin(cond[tied])])


def _better(a: tuple[float, float], b: tuple[float, float], rtol: float) -> bool:
    if a[0] > b[0] * (1.0 + rtol):
        return True
    return a[0] >= b[0] * (1.0 - rtol) and a[1] < b[1] * (1.0 - rtol)


def subset_observability(jac_blocks: np.ndarray, subsets: np.ndarray
                         ) -> tuple[np.ndarray, np.ndarray]:
    """``sigma_min`` and condition number of many subsets at once.

    Parameters
    ----------
    jac_blocks : ndarray, shape (N, r, n)
    subsets : ndarray of int, shape (S, m)

    Returns
    -------
    sigma_min, condition : ndarray, shape (S,)
    """
    J = np.asarray(jac_blocks, dtype=float)
    G = np.einsum("kri,krj->kij", J, J)
    M = G[np.asarray(subsets)].sum(axis=1)
    return _criterion(_scaled_eigh(M)[0])


def select_poses(jac_blocks: np.ndarray, m: int, *, screen: int = 1024, tries: int = 16,
                 max_iter: int | None = None, rtol: float = 1e-9) -> PoseSelection:
    """Choose ``m`` of N poses maximising ``sigma_min``, condition number second.

    Parameters
    ----------
    jac_blocks : ndarray, shape (N, r, n)
        Per-pose identification Jacobian blocks at the starting parameters (e.g.
        :func:`calib.paper.pose_jacobian`); all-zero blocks are never chosen.
    m : int
        Number of poses to choose, ``1 <= m <= N``.
    screen : int
        Candidates evaluated exactly per step after the first-order screen.
    tries : int
        Best additions tried per exchange round.
    max_iter : int, optional
        Exchange rounds at most (default ``10 * m``).
    rtol : float
        Relative tolerance below which two sigma_min count as tied.

    Returns
    -------
    PoseSelection

    Raises
    ------
    ValueError
        For a wrongly shaped or non-finite ``jac_blocks`` or an impossible ``m``.
    """
    J = np.asarray(jac_blocks, dtype=float)
    if J.ndim != 3 or J.shape[0] == 0 or J.shape[2] == 0:
        raise ValueError(f"jac_blocks must have shape (N, r, n), got {J.shape}")
    if not np.all(np.isfinite(J)):
        raise ValueError("jac_blocks contains non-finite values")
    N, _, n = J.shape
    if isinstance(m, bool) or not isinstance(m, (int, np.integer)) or not 1 <= m <= N:
        raise ValueError(f"m must be an integer from 1 to the number of poses ({N}), got {m!r}")
    for key, val in (("screen", screen), ("tries", tries)):
        if isinstance(val, bool) or not isinstance(val, int) or val < 1:
            raise ValueError(f"{key} must be a positive integer, got {val!r}")
    max_iter = 10 * m if max_iter is None else int(max_iter)
    G = np.einsum("kri,krj->kij", J, J)                       # (N, n, n)
    nonzero = np.einsum("kii->k", G) > 0.0
    chosen = np.zeros(N, dtype=bool)
    M = np.zeros((n, n))

    def shortlist(D: np.ndarray, V: np.ndarray, w: np.ndarray) -> np.ndarray:
        """Outside poses ranked by a first-order gain along the directions V."""
        cand = np.flatnonzero(~chosen & nonzero)
        if cand.size <= screen:
            return cand
        gain = np.einsum("kri,iq->krq", J[cand] * D, V) ** 2
        score = np.einsum("krq,q->k", gain, w)
        return cand[np.argpartition(-score, screen - 1)[:screen]]

    def exact(cand: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return _criterion(_scaled_eigh(M + G[cand])[0])

    # -- greedy start ------------------------------------------------------------------
    for _ in range(m):
        lam, V, D = _scaled_eigh(M, vectors=True)
        if lam[0] <= _LOGDET_DELTA * max(lam[-1], 1.0):
            # Not yet identifying everything: D-optimal step (Fedorov's variance function).
            cand = shortlist(D, V, 1.0 / (np.clip(lam, 0.0, None) + _LOGDET_DELTA))
            if cand.size == 0:
                break
            Ms_c = _scaled(M + G[cand])[0] + _LOGDET_DELTA * np.eye(n)
            k = cand[int(np.argmax(np.linalg.slogdet(Ms_c)[1]))]
        else:
            # Then A-optimal: sum of 1/sigma^2, a smooth stand-in for sigma_min that
            # does not chase one weak direction at a time.
            cand = shortlist(D, V, 1.0 / lam ** 2)
            if cand.size == 0:
                break
            k = cand[int(np.argmin(np.sum(1.0 / _scaled_eigh(M + G[cand])[0], axis=1)))]
        chosen[k] = True
        M = M + G[k]
    if chosen.sum() < m:              # fewer informative poses than asked: pad with the rest
        rest = np.flatnonzero(~chosen)[: m - int(chosen.sum())]
        chosen[rest] = True
        M = G[chosen].sum(axis=0)
    current = _current(M)
    greedy = current[0]

    # -- exchange (DETMAX / Fedorov) ---------------------------------------------------
    exchanges = 0
    it = 0
    for it in range(1, max_iter + 1):
        lam, V, D = _scaled_eigh(M, vectors=True)
        q = min(n, 3)
        cand = shortlist(D, V[:, :q], 1.0 / (np.clip(lam[:q], 0.0, None) + _LOGDET_DELTA * lam[-1]))
        if cand.size == 0:
            break
        smin, cond = exact(cand)
        order = np.lexsort((cond, -smin))[:tries]
        members = np.flatnonzero(chosen)
        best_swap: tuple[int, int] | None = None
        best_val = current
        for k in cand[order]:
            Mk = M + G[k]
            s_rm, c_rm = _criterion(_scaled_eigh(Mk - G[members])[0])
            j = _best(s_rm, c_rm, rtol)
            swap_val = (float(s_rm[j]), float(c_rm[j]))
            if _better(swap_val, best_val, rtol):
                best_swap, best_val = (int(k), int(members[j])), swap_val
        if best_swap is None:
            break
        add, drop = best_swap
        chosen[add], chosen[drop] = True, False
        M = G[chosen].sum(axis=0)          # recomputed, so rank-one drift never builds up
        current = _current(M)
        exchanges += 1
    return PoseSelection(indices=np.flatnonzero(chosen), sigma_min=current[0],
                         condition=current[1], greedy_sigma_min=greedy, iterations=it,
                         exchanges=exchanges, candidates=N)
