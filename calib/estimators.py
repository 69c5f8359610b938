"""The estimators, in one table: their names, what each offers, where each lives.

Importing this module loads no numerics, so that ``daqctl`` can offer the names
(``--method``, ``--loss``) without paying for numpy and scipy. :mod:`calib.estimate`
dispatches through :data:`ESTIMATORS`; a new estimator is one more row here and a
module with the three functions of :class:`Estimator`.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from types import ModuleType
from typing import Any, Callable

__all__ = ["LOSSES", "Estimator", "ESTIMATORS", "METHODS", "PAPER_POSES", "estimator"]

#: Per-pose losses: plain maximum likelihood, and the bounded-influence losses of
#: ``scipy.optimize.least_squares`` used for the robust first pass.
LOSSES = ("linear", "soft_l1", "huber")
#: Poses the paper's procedure fits on (section 4.1.3: "no need to use more than 50").
PAPER_POSES = 50


@dataclass(frozen=True)
class Estimator:
    """One estimator.

    ``module`` provides the function named ``fit`` (``(counts, model, names, *, loss,
    **options) -> CalibResult``), ``pose_jacobian(counts, model, names) -> (N, r, n)`` and
    ``identification_terms(counts, model, names) -> (jac, residual_cov or None)``
    (None: whitened residuals, unit noise). ``default_poses`` is the number of poses
    its procedure selects (None: every sample); ``default_loss`` the loss used when
    none is asked for.
    """

    name: str
    module: str
    fit: str
    losses: tuple[str, ...]
    default_loss: str
    default_poses: int | None
    summary: str

    def load(self) -> ModuleType:
        """The estimator's module (imported on first use), or a ``ValueError`` saying
        it is not available and which estimators are."""
        try:
            return importlib.import_module(self.module)
        except ImportError as exc:
            others = ", ".join(f"method={m!r}" for m in METHODS if m != self.name)
            raise ValueError(f"method {self.name!r} is not available ({self.module}: "
                             f"{exc}); use {others}") from None

    def fit_function(self) -> Callable[..., Any]:
        """The estimator's fit function."""
        fn: Callable[..., Any] = getattr(self.load(), self.fit)
        return fn


ESTIMATORS: dict[str, Estimator] = {e.name: e for e in (
    Estimator("ml", "calib.ml", "fit_ml", LOSSES, "soft_l1", None,
              "maximum likelihood, every sensor noisy (implicit loops)"),
    Estimator("paper", "calib.paper", "fit_paper", ("linear",), "linear", PAPER_POSES,
              "the 1994 estimator: each LVDT predicted from the other three (eq. 4)"),
)}
#: The estimators' names, the first the default.
METHODS = tuple(ESTIMATORS)


def estimator(method: object) -> Estimator:
    """The table's row for ``method``, or a ``ValueError`` naming the choices."""
    if not isinstance(method, str) or method not in ESTIMATORS:
        raise ValueError(f"method must be one of {', '.join(map(repr, METHODS))}, "
                         f"got {method!r}")
    return ESTIMATORS[method]
