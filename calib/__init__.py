"""Self-calibration of the 3-DOF redundant shoulder (Nahvi, Hollerbach, Hayward 1994).

Arrays in, result objects out; no I/O beyond the files this package is asked to
read. The public names are re-exported here, each loaded on first use (PEP 562), so
that ``import calib.names`` or ``calib.gates`` costs no numerics; modules hold one
concept each (see ``docs/architecture.md``). The decision whether a fit may become a
calibration is :func:`recalibrate`; the estimators are reached through :func:`fit`.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

#: The package version (pyproject.toml reads it from here).
__version__ = "0.1.0"

if TYPE_CHECKING:  # "X as X": explicit re-exports for mypy; at run time __getattr__ loads them
    from .decision import (Decision as Decision, recalibrate as recalibrate)
    from .estimate import (fit as fit, identifiability as identifiability,
                           pose_jacobian as pose_jacobian)
    from .estimators import (ESTIMATORS as ESTIMATORS, LOSSES as LOSSES, METHODS as METHODS,
                             PAPER_POSES as PAPER_POSES)
    from .gates import (GATES as GATES, Refusal as Refusal, SigmaLimits as SigmaLimits)
    from .model import (GROUPS as GROUPS, PARAMETER_NAMES as PARAMETER_NAMES,
                        ModelError as ModelError, Parameterization as Parameterization,
                        ShoulderModel as ShoulderModel, default_model as default_model,
                        load_file as load_file, load_string as load_string,
                        parse_param_list as parse_param_list)
    from .observability import (IdentifiabilityReport as IdentifiabilityReport,
                                Observability as Observability,
                                WeakDirection as WeakDirection, column_scale as column_scale,
                                observability_indices as observability_indices,
                                sandwich_covariance as sandwich_covariance)
    from .paper import fit_paper as fit_paper
    from .poses import (PoseSelection as PoseSelection, select_poses as select_poses,
                        subset_observability as subset_observability)
    from .result import (STATUS_MESSAGES as STATUS_MESSAGES, CalibResult as CalibResult)
    from .sensors import check_counts as check_counts
    from .simulate import (TABLE1_TRUTH as TABLE1_TRUTH, SimulatedSession as SimulatedSession,
                           SimulatedShoulder as SimulatedShoulder, simulate as simulate)

#: Public name -> the module that defines it.
_HOMES = {
    **dict.fromkeys(("recalibrate", "Decision"), "decision"),
    **dict.fromkeys(("GATES", "Refusal", "SigmaLimits"), "gates"),
    **dict.fromkeys(("fit", "identifiability", "pose_jacobian"), "estimate"),
    **dict.fromkeys(("ESTIMATORS", "METHODS", "LOSSES", "PAPER_POSES"), "estimators"),
    "check_counts": "sensors",
    **dict.fromkeys(("ShoulderModel", "Parameterization", "ModelError", "PARAMETER_NAMES",
                     "GROUPS", "default_model", "load_file", "load_string",
                     "parse_param_list"), "model"),
    "fit_paper": "paper",
    **dict.fromkeys(("CalibResult", "STATUS_MESSAGES"), "result"),
    **dict.fromkeys(("observability_indices", "Observability", "column_scale",
                     "sandwich_covariance", "IdentifiabilityReport", "WeakDirection"),
                    "observability"),
    **dict.fromkeys(("select_poses", "PoseSelection", "subset_observability"), "poses"),
    **dict.fromkeys(("simulate", "SimulatedShoulder", "SimulatedSession", "TABLE1_TRUTH"),
                    "simulate"),
}

__all__ = sorted(_HOMES)


def __getattr__(name: str) -> Any:
    home = _HOMES.get(name)
    if home is None:
        raise AttributeError(f"module 'calib' has no attribute {name!r}")
    return getattr(importlib.import_module(f".{home}", __name__), name)


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_HOMES))
