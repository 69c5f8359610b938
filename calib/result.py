"""The result of a calibration, in the manner of ``scipy.optimize.OptimizeResult``.

Every estimator (``paper``, ``ml``) returns a :class:`CalibResult`. Solvers set a
numeric ``status``; the message comes from :data:`STATUS_MESSAGES`, and
``success = status > 0``. A fit that fails is a result with ``success=False`` and
its numbers, never an exception: exceptions are for bad arguments only.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .diagnostics import Diagnostics
from .model import ShoulderModel

__all__ = ["STATUS_MESSAGES", "CalibResult"]

STATUS_MESSAGES: dict[int, str] = {
    1: "converged: the parameter step fell below the tolerance",
    2: "converged: the cost reduction fell below the tolerance",
    0: "stopped: the maximum number of iterations was reached",
    -1: "diverged: the cost grew or the parameters left the physical range",
    -2: "ill-conditioned: the identification Jacobian is (nearly) rank deficient",
    -3: "too few usable poses for the number of parameters",
}


@dataclass
class CalibResult:
    """Parameters identified from raw samples, with their uncertainty and diagnostics.

    Attributes
    ----------
    method : str
        ``"paper"`` or ``"ml"``.
    names : tuple of str
        The identified parameters, in order.
    x, std : ndarray, shape (n,)
        Values and one-sigma standard deviations (mm, or mm/V for gains).
    cov : ndarray, shape (n, n)
        Parameter covariance.
    model : ShoulderModel
        The starting model with ``x`` (and the blueprint ties) applied.
    status, message, success
        As in scipy.optimize; see :data:`STATUS_MESSAGES`.
    iterations, nfev : int
    residual_rms_mm : float
        RMS of the residuals expressed in mm.
    sigma_min, condition : float
        Smallest singular value (eq. 12) and condition number (eq. 14) of the
        column-scaled identification Jacobian at the solution.
    samples, poses_used : int
        Samples given and poses the fit used.
    jac : ndarray or None
        Identification Jacobian at the solution, shape (rows, n), unscaled.
    residuals : ndarray or None
        The redundant-sensor residual ``e_k`` (sigma units) of every pose the estimator
        was given, at the solution (``ml``; None for an estimator without one).
    diagnostics : Diagnostics
        The estimator's tests and extras (chi-square, per-sensor tests, flagged
        samples, starts...); a test it does not provide is None.
    """

    method: str
    names: tuple[str, ...]
    x: np.ndarray
    std: np.ndarray
    cov: np.ndarray
    model: ShoulderModel
    status: int
    iterations: int
    nfev: int
    residual_rms_mm: float
    sigma_min: float
    condition: float
    samples: int
    poses_used: int
    jac: np.ndarray | None = None
    residuals: np.ndarray | None = None
    message: str = ""
    diagnostics: Diagnostics = field(default_factory=Diagnostics)

    def __post_init__(self) -> None:
        if not self.message:
            self.message = STATUS_MESSAGES.get(self.status, f"status {self.status}")

    @property
    def success(self) -> bool:
        return self.status > 0

    @property
    def parameters(self) -> dict[str, float]:
        """Every model parameter by name (identified and fixed)."""
        return self.model.as_dict()

    @property
    def std_by_name(self) -> dict[str, float]:
        return {n: float(s) for n, s in zip(self.names, self.std)}

    @property
    def correlation(self) -> np.ndarray:
        s = np.sqrt(np.diag(self.cov))
        with np.errstate(divide="ignore", invalid="ignore"):
            out: np.ndarray = self.cov / np.outer(s, s)
            return out

    def fit_dict(self) -> dict[str, Any]:
        """The spec's ``fit`` object (section 4), plus JSON-safe diagnostics."""
        out: dict[str, Any] = {
            "method": self.method,
            "samples": int(self.samples),
            "poses_used": int(self.poses_used),
            "residual_rms_mm": float(self.residual_rms_mm),
            "sigma_min": float(self.sigma_min),
            "condition": float(self.condition),
            "iterations": int(self.iterations),
            "nfev": int(self.nfev),
            "status": "converged" if self.success else _short(self.status),
            "message": self.message,
        }
        out.update(_jsonable(self.diagnostics.to_dict()))
        return out

    def __repr__(self) -> str:
        lines = [f"     message: {self.message}", f"     success: {self.success}",
                 f"      status: {self.status}", f"      method: {self.method}"]
        for n, v, s in zip(self.names, self.x, self.std):
            lines.append(f"{n:>12}: {v:.4f} +- {s:.4f}")
        lines += [f"residual_rms: {self.residual_rms_mm:.4f} mm",
                  f"   sigma_min: {self.sigma_min:.4g}", f"   condition: {self.condition:.4g}",
                  f"  iterations: {self.iterations}", f"  poses_used: {self.poses_used}"]
        return "\n".join(lines)


def _short(status: int) -> str:
    return {0: "max_iterations", -1: "diverged", -2: "ill_conditioned",
            -3: "too_few_poses"}.get(status, f"status_{status}")


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, (np.bool_, bool)):
        return bool(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.floating, float)):
        return float(obj) if np.isfinite(obj) else None
    return obj
