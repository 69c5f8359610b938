"""Observability of the identification Jacobian (paper section 3.3, eqs. 7-14).

How well a set of poses determines a set of parameters is read off the singular
values of the column-scaled identification Jacobian ``g H`` (eqs. 7-8):

- ``sigma_min`` (eq. 12): the shortest semi-axis of the image of a unit parameter
  error; the paper's preferred index (larger is better);
- the Borm-Menq index (eq. 13): ``(sigma_1 ... sigma_L)^(1/L) / sqrt(M)``, the volume
  of that ellipsoid per measurement;
- the condition number (eq. 14): ``sigma_1 / sigma_L`` (smaller is better);
- the noise amplification index ``sigma_min^2 / sigma_max`` (Nahvi and Hollerbach,
  1996), which rewards both a long short axis and a round ellipsoid.

:func:`identifiability` turns the same decomposition into a report a user can read
next to paper section 4.1.2: the weakest directions in parameter space, parameters
the data cannot tell apart, and the standard deviation each parameter would get for
the given sensor noise (a sandwich covariance when residuals of a pose are
correlated, as in the paper's eq. 4).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

__all__ = ["column_scale", "scaled_conditioning", "Observability", "observability_indices", "sandwich_covariance",
           "WeakDirection", "IdentifiabilityReport", "identifiability"]

#: Singular values below this fraction of the largest count as zero (rank deficiency).
RANK_RTOL = 1e-12


def column_scale(jac: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 7-8: scale every column of ``jac`` (rows, n) to unit norm.

    Returns ``(jac @ H, h)`` with ``H = diag(h)``, ``h_i = 1 / |g_i|`` (1 for a zero
    column). A parameter step in scaled units ``dx_hat`` is ``dx = h * dx_hat``.
    """
    g = np.asarray(jac, dtype=float)
    norms = np.linalg.norm(g, axis=0)
    h = np.where(norms > 0.0, 1.0 / np.where(norms > 0.0, norms, 1.0), 1.0)
    return g * h, h


def scaled_conditioning(jac: np.ndarray) -> tuple[float, float, np.ndarray, np.ndarray]:
    """Singular values of ``jac`` (rows, n) after :func:`column_scale` (eqs. 7-8).

    Returns ``sigma_min`` (eq. 12), the condition number (eq. 14), the singular values
    and the right singular vectors (rows of ``Vt``), in the scaled coordinates.
    """
    _, s, vt = np.linalg.svd(column_scale(jac)[0], full_matrices=False)
    smin = float(s[-1])
    cond = float(s[0] / smin) if smin > 0 else math.inf
    return smin, cond, s, vt


def _as_rows(jac: np.ndarray) -> np.ndarray:
    g = np.asarray(jac, dtype=float)
    if g.ndim == 3:
        g = g.reshape(-1, g.shape[-1])
    if g.ndim != 2 or g.shape[1] == 0:
        raise ValueError(f"jac must have shape (rows, n) or (N, r, n), got {np.shape(jac)}")
    if not np.all(np.isfinite(g)):
        raise ValueError("jac contains non-finite values")
    return g


@dataclass(frozen=True)
class Observability:
    """Observability indices of one identification Jacobian (eqs. 12-14).

    ``singular_values`` (L,) are those of the column-scaled Jacobian (unless built
    with ``scale=False``), largest first; ``rows`` is its number of rows.
    """

    singular_values: np.ndarray
    rows: int
    measurements: int
    scaled: bool

    @property
    def sigma_min(self) -> float:
        """Eq. 12."""
        return float(self.singular_values[-1])

    @property
    def sigma_max(self) -> float:
        return float(self.singular_values[0])

    @property
    def borm_menq(self) -> float:
        """Eq. 13: geometric mean of the singular values over ``sqrt(M)``."""
        s = self.singular_values
        if s[-1] <= 0.0:
            return 0.0
        return float(np.exp(np.mean(np.log(s))) / np.sqrt(self.measurements))

    @property
    def condition(self) -> float:
        """Eq. 14 (``inf`` for a rank-deficient Jacobian)."""
        return float(self.sigma_max / self.sigma_min) if self.sigma_min > 0 else float("inf")

    @property
    def noise_amplification(self) -> float:
        """``sigma_min^2 / sigma_max`` (Nahvi and Hollerbach's O5)."""
        return float(self.sigma_min ** 2 / self.sigma_max) if self.sigma_max > 0 else 0.0

    def to_dict(self) -> dict[str, Any]:
        return {"sigma_min": self.sigma_min, "borm_menq": self.borm_menq,
                "condition": self.condition, "noise_amplification": self.noise_amplification,
                "singular_values": self.singular_values.tolist(), "rows": self.rows,
                "measurements": self.measurements, "column_scaled": self.scaled}


def observability_indices(jac: np.ndarray, *, scale: bool = True,
                  measurements: int | None = None) -> Observability:
    """Singular values and indices of ``jac``, column-scaled first (eq. 7) by default.

    Parameters
    ----------
    jac : ndarray, shape (rows, n) or (N, r, n)
        Identification Jacobian (eq. 6); per-pose blocks are stacked.
    scale : bool
        Apply the column scaling of eq. 7 first (the paper always does).
    measurements : int, optional
        ``M`` of eq. 13; default the number of rows.

    Raises
    ------
    ValueError
        For a Jacobian of the wrong shape or with non-finite entries.
    """
    g = _as_rows(jac)
    if scale:
        g = column_scale(g)[0]
    s = np.linalg.svd(g, compute_uv=False)
    if s.size < g.shape[1]:
        s = np.concatenate([s, np.zeros(g.shape[1] - s.size)])
    m = g.shape[0] if measurements is None else int(measurements)
    return Observability(singular_values=s, rows=g.shape[0], measurements=max(m, 1),
                         scaled=scale)


def sandwich_covariance(jac: np.ndarray, residual_cov: np.ndarray) -> np.ndarray:
    """Covariance of a least-squares estimate with correlated residuals.

    ``(J^T J)^-1 J^T Sigma J (J^T J)^-1`` with ``Sigma`` block diagonal, one (r, r)
    block per pose: the estimate minimises the plain sum of squares, but the
    residuals of a pose share its noisy measurements.

    Parameters
    ----------
    jac : ndarray, shape (N, r, n)
        Per-pose Jacobian blocks.
    residual_cov : ndarray, shape (N, r, r)
        Covariance of each pose's residuals.

    Returns
    -------
    ndarray, shape (n, n)
        Infinite on the diagonal for directions the Jacobian does not determine.
    """
    J = np.asarray(jac, dtype=float)
    S = np.asarray(residual_cov, dtype=float)
    if J.ndim != 3 or S.shape != (J.shape[0], J.shape[1], J.shape[1]):
        raise ValueError(f"jac (N, r, n) and residual_cov (N, r, r) do not match: "
                         f"{J.shape} and {S.shape}")
    n = J.shape[2]
    g, h = column_scale(J.reshape(-1, n))
    U, s, Vt = np.linalg.svd(g, full_matrices=False)
    rank = int(np.sum(s > RANK_RTOL * s[0])) if s.size and s[0] > 0 else 0
    pinv = (Vt[:rank].T / s[:rank]) @ U[:, :rank].T      # (n, rows), scaled units
    P = pinv.reshape(n, J.shape[0], J.shape[1])
    cov = np.einsum("ikr,krs,jks->ij", P, S, P, optimize=True) * np.outer(h, h)
    if rank < n:
        # Directions outside the row space of J: what the data do not determine.
        null = np.eye(n) - Vt[:rank].T @ Vt[:rank]
        undetermined = np.abs(null).max(axis=0) > 1e-8
        cov[np.diag_indices(n)] = np.where(undetermined, np.inf, np.diag(cov))
    out: np.ndarray = cov
    return out


@dataclass(frozen=True)
class WeakDirection:
    """A right singular vector of the scaled Jacobian: ``sigma`` and name -> loading."""

    sigma: float
    loadings: dict[str, float]

    def to_dict(self) -> dict[str, Any]:
        return {"sigma": self.sigma, "loadings": dict(self.loadings)}


@dataclass(frozen=True)
class IdentifiabilityReport:
    """How well the data determine a parameter set (paper section 4.1.2, redone).

    Attributes
    ----------
    names : tuple of str
    indices : Observability
        Eqs. 12-14 and the noise amplification index of the scaled Jacobian.
    weakest : list of WeakDirection
        The least observable directions, weakest first, with the parameters that
        make them up (loadings of the unit right singular vector, scaled units).
    std : dict
        Predicted one-sigma standard deviation of each parameter for the given noise.
    correlation : ndarray, shape (n, n)
    dependent_pairs : list of (str, str, float)
        Pairs with ``|correlation| >= threshold``, strongest first.
    dependent_groups : list of tuple of str
        Connected groups of such pairs: parameters the data cannot tell apart.
    threshold : float
    """

    names: tuple[str, ...]
    indices: Observability
    weakest: list[WeakDirection]
    std: dict[str, float]
    correlation: np.ndarray
    dependent_pairs: list[tuple[str, str, float]]
    dependent_groups: list[tuple[str, ...]]
    threshold: float
    poses: int = 0
    notes: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict (``inf`` becomes ``None``)."""
        def num(v: float) -> float | None:
            return float(v) if np.isfinite(v) else None
        return {
            "parameters": list(self.names),
            "poses": self.poses,
            **{k: (num(v) if isinstance(v, float) else v)
               for k, v in self.indices.to_dict().items()},
            "std": {n: num(v) for n, v in self.std.items()},
            "weakest_directions": [d.to_dict() for d in self.weakest],
            "correlation": [[num(v) for v in row] for row in self.correlation],
            "dependent_pairs": [{"a": a, "b": b, "correlation": num(c)}
                                for a, b, c in self.dependent_pairs],
            "dependent_groups": [list(g) for g in self.dependent_groups],
            "correlation_threshold": self.threshold,
            "notes": list(self.notes),
        }

    def render(self) -> str:
        """A readable text report."""
        ix = self.indices
        out = [f"identifiability of {', '.join(self.names)}"
               + (f" from {self.poses} poses" if self.poses else ""),
               f"  sigma_min (eq. 12)      {ix.sigma_min:.4g}",
               f"  Borm-Menq (eq. 13)      {ix.borm_menq:.4g}",
               f"  condition (eq. 14)      {ix.condition:.4g}",
               f"  noise amplification     {ix.noise_amplification:.4g}",
               "  predicted 1-sigma:"]
        out += [f"    {n:>5}  {_fmt(s)}" for n, s in self.std.items()]
        out.append("  weakest directions (scaled singular vectors):")
        for d in self.weakest:
            parts = ", ".join(f"{v:+.2f} {n}" for n, v in d.loadings.items())
            out.append(f"    sigma {d.sigma:.3g}: {parts}")
        if self.dependent_pairs:
            out.append(f"  nearly dependent (|correlation| >= {self.threshold:g}):")
            out += [f"    {a} ~ {b}: {c:+.4f}" for a, b, c in self.dependent_pairs]
            out += [f"    group: {', '.join(g)}" for g in self.dependent_groups if len(g) > 2]
        else:
            out.append(f"  no pair with |correlation| >= {self.threshold:g}")
        out += [f"  note: {n}" for n in self.notes]
        return "\n".join(out)

    def __str__(self) -> str:
        return self.render()


def _fmt(v: float) -> str:
    return f"{v:.4g}" if np.isfinite(v) else "not determined"


def _groups(names: Sequence[str], pairs: list[tuple[int, int]]) -> list[tuple[str, ...]]:
    parent = list(range(len(names)))

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for a, b in pairs:
        parent[root(a)] = root(b)
    members: dict[int, list[int]] = {}
    for i in sorted({i for p in pairs for i in p}):
        members.setdefault(root(i), []).append(i)
    return [tuple(names[i] for i in g) for g in members.values() if len(g) > 1]


def identifiability(jac: np.ndarray, names: Sequence[str], *,
                    residual_cov: np.ndarray | None = None, noise_std: float = 1.0,
                    threshold: float = 0.95, weakest: int = 3,
                    min_loading: float = 0.1) -> IdentifiabilityReport:
    """Identifiability report for the parameters ``names`` from their Jacobian.

    Parameters
    ----------
    jac : ndarray, shape (N, r, n) or (rows, n)
        Identification Jacobian at the parameters of interest.
    names : sequence of str, length n
    residual_cov : ndarray, shape (N, r, r), optional
        Covariance of each pose's residuals (needs ``jac`` as blocks); predicted
        standard deviations then use the sandwich covariance.
    noise_std : float
        Otherwise, the residuals' common standard deviation (1 for whitened ones).
    threshold : float
        ``|correlation|`` from which two parameters count as nearly dependent.
    weakest : int
        How many of the least observable directions to report.
    min_loading : float
        Loadings smaller than this are left out of the weak directions.

    Raises
    ------
    ValueError
        For mismatched shapes or a threshold outside (0, 1].
    """
    names = tuple(names)
    g = _as_rows(jac)
    n = g.shape[1]
    if len(names) != n:
        raise ValueError(f"names has {len(names)} entries but jac has {n} columns")
    if not 0.0 < threshold <= 1.0:
        raise ValueError(f"threshold must be in (0, 1], got {threshold}")
    if residual_cov is not None:
        J = np.asarray(jac, dtype=float)
        if J.ndim != 3:
            raise ValueError("residual_cov needs jac as per-pose blocks (N, r, n)")
        cov = sandwich_covariance(J, residual_cov)
        poses = J.shape[0]
    else:
        if not noise_std > 0:
            raise ValueError(f"noise_std must be positive, got {noise_std}")
        J = g[:, None, :]
        cov = sandwich_covariance(J, np.full((g.shape[0], 1, 1), noise_std ** 2))
        poses = int(np.asarray(jac).shape[0])
    ix = observability_indices(g)
    gh = column_scale(g)[0]
    # Right singular vectors, all n of them even with fewer rows than parameters.
    Vt = np.linalg.svd(gh if gh.shape[0] >= n else gh.T @ gh, full_matrices=False)[2]
    s = ix.singular_values
    dirs = []
    for k in range(n - 1, max(n - 1 - weakest, -1), -1):
        v = Vt[k] * np.sign(Vt[k][np.argmax(np.abs(Vt[k]))])
        order = np.argsort(-np.abs(v))
        dirs.append(WeakDirection(sigma=float(s[k]), loadings={
            names[i]: float(v[i]) for i in order if abs(v[i]) >= min_loading}))
    var = np.diag(cov)
    std = np.sqrt(var)
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(std, std)
    notes = []
    if not np.all(np.isfinite(var)):
        notes.append("the Jacobian is rank deficient: some parameters are not determined")
        corr = np.where(np.isfinite(corr), corr, np.nan)
    pairs_ij = [(i, j) for i in range(n) for j in range(i + 1, n)
                if np.isfinite(corr[i, j]) and abs(corr[i, j]) >= threshold]
    pairs_ij.sort(key=lambda p: -abs(corr[p]))
    return IdentifiabilityReport(
        names=names, indices=ix, weakest=dirs,
        std={nm: float(v) for nm, v in zip(names, std)}, correlation=corr,
        dependent_pairs=[(names[i], names[j], float(corr[i, j])) for i, j in pairs_ij],
        dependent_groups=_groups(names, pairs_ij), threshold=threshold, poses=poses,
        notes=notes)
