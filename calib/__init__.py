"""Self-calibration of the 3-DOF redundant shoulder (Nahvi, Hollerbach, Hayward 1994).

Arrays in, result objects out; no I/O beyond the files this package is asked to
read. The public names are re-exported here; modules hold one concept each
(see ``docs/architecture.md``). The maximum-likelihood estimator lives in
:mod:`calib.ml` and is reached through :func:`fit` (``method="ml"``).
"""

from .decision import Decision, Refusal, SigmaLimits, recalibrate
from .estimate import LOSSES, METHODS, PAPER_POSES, check_counts, fit, identifiability, pose_jacobian
from .model import (GROUPS, PARAMETER_NAMES, ModelError, Parameterization, ShoulderModel,
                    default_model, load_file, load_string, parse_param_list)
from .observability import (IdentifiabilityReport, Observability, WeakDirection, column_scale,
                            observability_indices, sandwich_covariance)
from .paper import fit_paper
from .poses import PoseSelection, select_poses, subset_observability
from .result import STATUS_MESSAGES, CalibResult
from .simulate import TABLE1_TRUTH, SimulatedSession, SimulatedShoulder, simulate

__all__ = [
    # the decision (gates) and the entry point
    "recalibrate", "Decision", "Refusal", "SigmaLimits",
    "fit", "identifiability", "pose_jacobian", "check_counts", "METHODS", "LOSSES",
    "PAPER_POSES",
    # model
    "ShoulderModel", "Parameterization", "ModelError", "PARAMETER_NAMES", "GROUPS",
    "default_model", "load_file", "load_string", "parse_param_list",
    # estimators and their analysis
    "fit_paper", "CalibResult", "STATUS_MESSAGES",
    "observability_indices", "Observability", "column_scale", "sandwich_covariance",
    "IdentifiabilityReport", "WeakDirection",
    "select_poses", "PoseSelection", "subset_observability",
    # simulation
    "simulate", "SimulatedShoulder", "SimulatedSession", "TABLE1_TRUTH",
]
