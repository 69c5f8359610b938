"""The calibration entry point: raw counts in, :class:`CalibResult` out.

``daq/`` calls :func:`fit` and :func:`identifiability` only; they check their
arguments (``ValueError`` naming the argument, in the manner of scipy), choose the
poses, and dispatch to an estimator:

- ``"paper"``: :func:`calib.paper.fit_paper`, eq. 4 and Gauss-Newton (1994);
- ``"ml"``: :func:`calib.ml.fit_ml`, the maximum-likelihood implicit-loop method;

one row each of :data:`calib.estimators.ESTIMATORS`, imported only when asked for.

Poses: ``poses=M`` selects M poses (:func:`calib.poses.select_poses`, with the
method's own identification Jacobian at the starting parameters) and fits on those;
``"all"`` fits on every sample; ``None`` is the method's default: the paper's
procedure for ``paper`` (the 50 poses of largest sigma_min, sections 4.1.3 and 4.2,
or every sample when there are no more than 50), every sample for ``ml``.
``result.diagnostics.poses`` says which was used.
"""

from __future__ import annotations

import dataclasses
import inspect
from typing import TYPE_CHECKING, Any, Callable, Iterable

import numpy as np

from .diagnostics import PoseChoice
from .estimators import LOSSES, METHODS, Estimator, estimator
from .model import ShoulderModel, parse_param_list
from .observability import IdentifiabilityReport
from .observability import identifiability as _report
from .result import CalibResult
from .sensors import check_counts

if TYPE_CHECKING:
    from .poses import PoseSelection

__all__ = ["pose_jacobian", "fit", "identifiability"]


def _poses(poses: Any, n_samples: int, n_params: int) -> None:
    if poses is None or poses == "all":
        return
    if isinstance(poses, bool) or not isinstance(poses, (int, np.integer)):
        raise ValueError(f"poses must be None, 'all' or a number of poses, got {poses!r}")
    if poses < n_params:
        raise ValueError(f"poses={poses} is fewer than the {n_params} parameters to fit")
    if poses > n_samples:
        raise ValueError(f"poses={poses} is more than the {n_samples} samples given")


def _model(model: Any) -> ShoulderModel:
    if not isinstance(model, ShoulderModel):
        raise ValueError(f"model must be a ShoulderModel, got {type(model).__name__}")
    return model


def _loss(est: Estimator, loss: Any) -> str:
    if loss not in LOSSES:
        raise ValueError(f"loss must be one of {', '.join(map(repr, LOSSES))}, got {loss!r}")
    if loss not in est.losses:
        offered = [m for m in METHODS if loss in estimator(m).losses]
        raise ValueError(f"loss={loss!r} needs method={offered[0]!r}; the {est.name} method "
                         f"offers {', '.join(map(repr, est.losses))}")
    return str(loss)


def pose_jacobian(counts: Any, model: ShoulderModel, params: str | Iterable[str], *,
                  method: str = "ml") -> np.ndarray:
    """Per-pose identification Jacobian blocks of ``method`` at the model's values.

    Returns
    -------
    ndarray, shape (N, r, n)
        r = 4 for ``paper`` (eq. 4), 1 for ``ml`` (its reduced residual).
    """
    est = estimator(method)
    names = parse_param_list(params)
    c = check_counts(counts, _model(model))
    jac: np.ndarray = est.load().pose_jacobian(c, model, names)
    return jac


def _select(c: np.ndarray, model: ShoulderModel, names: tuple[str, ...], method: str,
            m: int) -> PoseSelection:
    from .poses import select_poses            # only when poses are selected
    return select_poses(pose_jacobian(c, model, names, method=method), m)


def _options(func: Callable[..., Any], method: str, options: dict[str, Any]) -> None:
    accepted = [p for p in inspect.signature(func).parameters.values()
                if p.kind is inspect.Parameter.KEYWORD_ONLY and p.name != "loss"]
    names = {p.name for p in accepted}
    for key in options:
        if key not in names:
            raise ValueError(f"unknown option {key!r} for method {method!r} (accepted: "
                             f"{', '.join(sorted(names)) or 'none'})")


def fit(counts: Any, model: ShoulderModel, params: str | Iterable[str], *,
        method: str = "ml", poses: None | str | int = None, loss: str = "linear",
        **options: Any) -> CalibResult:
    """Identify ``params`` from raw counts.

    Parameters
    ----------
    counts : array_like, shape (N, 4)
        Raw A/D counts of LVDT 1..4, integers within the converter's range.
    model : ShoulderModel
        Starting values; parameters not fitted keep their values.
    params : str or iterable of str
        Names or groups (``"offsets,geometry"``), see :func:`calib.model.parse_param_list`.
    method : {"ml", "paper"}
    poses : None, "all" or int
        Which samples to fit on (see the module docstring).
    loss : {"linear", "soft_l1", "huber"}
        Robust loss; only ``ml`` offers more than ``linear``.
    **options
        Passed to the estimator (:func:`calib.paper.fit_paper`, :func:`calib.ml.fit_ml`).

    Returns
    -------
    CalibResult
        ``samples`` is N; ``diagnostics.poses`` describes the poses used (their
        indices when selected, and the conditioning the selection reached);
        ``diagnostics.excluded_indices`` numbers the N samples given.

    Raises
    ------
    ValueError
        For an unknown method, loss or option, bad counts, parameter names or poses.
    """
    est = estimator(method)
    loss = _loss(est, loss)
    names = parse_param_list(params)
    c = check_counts(counts, _model(model))
    _poses(poses, len(c), len(names))
    fit_fn = est.fit_function()
    _options(fit_fn, method, options)

    target = est.default_poses if poses is None else poses
    selection = None
    if isinstance(target, (int, np.integer)) and target < len(c):
        selection = _select(c, model, names, method, int(target))
        idx = selection.indices
    else:
        idx = np.arange(len(c))
    result: CalibResult = fit_fn(c[idx], model, names, loss=loss, **options)

    diag = result.diagnostics
    excluded = diag.excluded_indices
    if excluded is not None:
        excluded = tuple(int(i) for i in idx[np.asarray(excluded, dtype=int)])
    default = " (method default)" if poses is None else ""
    if selection is None:
        choice = PoseChoice(f"all {len(c)} samples{default}")
    else:
        choice = PoseChoice(
            f"{len(idx)} of {len(c)} samples selected for the largest sigma_min{default}",
            indices=tuple(int(i) for i in idx),
            selection={k: v for k, v in selection.to_dict().items() if k != "indices"})
    result.diagnostics = dataclasses.replace(diag, excluded_indices=excluded, poses=choice)
    result.samples = len(c)
    return result


def identifiability(counts: Any, model: ShoulderModel, params: str | Iterable[str], *,
                    method: str = "ml", poses: str | int = "all",
                    threshold: float = 0.95) -> IdentifiabilityReport:
    """Identifiability of ``params`` from these samples (paper section 4.1.2, redone).

    The identification Jacobian of ``method`` at the model's values, with the
    standard deviations it predicts for the model's sensor noise: a sandwich over
    each pose's correlated residuals for ``paper``, whitened residuals for ``ml``.
    ``poses=M`` first selects M poses as :func:`fit` would.

    Raises
    ------
    ValueError
        For an unknown method, bad counts, parameter names or poses.
    """
    est = estimator(method)
    names = parse_param_list(params)
    c = check_counts(counts, _model(model))
    if poses is None:
        raise ValueError("poses must be 'all' or a number of poses, got None")
    _poses(poses, len(c), len(names))
    if isinstance(poses, (int, np.integer)) and poses < len(c):
        c = c[_select(c, model, names, method, int(poses)).indices]
    jac, cov = est.load().identification_terms(c, model, names)
    used = np.abs(jac).sum(axis=(1, 2)) > 0        # poses the estimator could not use
    if cov is None:
        return _report(jac[used], names, noise_std=1.0, threshold=threshold)
    return _report(jac[used], names, residual_cov=cov[used], threshold=threshold)
