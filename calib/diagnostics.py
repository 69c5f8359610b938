"""What an estimator says about its fit, as typed records (``CalibResult.diagnostics``).

The gates (:mod:`calib.decision`) read these fields, never dictionaries by key. A
field an estimator does not provide is None: ``chi2 is None`` means "this estimator
has no chi-square test", and the gate says so instead of passing. :meth:`to_dict`
gives the JSON of the calibration file's ``fit`` object (spec section 4).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Mapping

__all__ = ["Chi2Test", "SensorTest", "GeometryTest", "Flagged", "Cause", "StartOutcome",
           "Starts", "GainTwin", "Identifiability", "PoseChoice", "SerialCorrelation", "MLDetails",
           "PaperDetails", "JointDetails", "Diagnostics"]


def _plain(obj: Any) -> Any:
    """A record as JSON-ready builtins (dataclasses, tuples and mappings recursed)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: _plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, Mapping):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    return obj


@dataclass(frozen=True)
class Chi2Test:
    """``sum e_k^2`` over the unflagged poses against chi2(dof) (:func:`calib.ml.diagnose`);
    ``per_sensor`` contributions add up to ``statistic``, next to their expectation."""

    statistic: float
    dof: int
    p_value: float
    reduced: float
    alpha: float
    consistent: bool
    per_sensor: tuple[float, ...]
    expected_per_sensor: tuple[float, ...]


@dataclass(frozen=True)
class SensorTest:
    """A Rao score test for one unmodelled effect on one LVDT: its ``"gain"`` (relative
    ``estimate``) or a ``"drift"`` of its offset (mm over the session)."""

    lvdt: int
    effect: str
    z: float
    p_value: float
    log10_p_value: float
    estimate: float
    std: float
    unit: str
    significant: bool


@dataclass(frozen=True)
class GeometryTest:
    """The joint score test for freeing the unfitted base geometry."""

    params: tuple[str, ...]
    statistic: float
    dof: int
    p_value: float
    log10_p_value: float
    estimate_mm: Mapping[str, float]
    significant: bool


@dataclass(frozen=True)
class Flagged:
    """Poses beyond ``threshold_sigma``; ``by_sensor`` shares their residual energy out
    over the four LVDTs (one pose cannot say which sensor was wrong). ``samples``
    numbers the poses the estimator was given."""

    threshold_sigma: float
    count: int
    fraction: float
    samples: tuple[int, ...]
    e_sigma: tuple[float, ...]
    by_sensor: tuple[float, ...]


@dataclass(frozen=True)
class Cause:
    """The significant test that explains the residuals best (and the runner-up)."""

    effect: str
    lvdt: int | None
    estimate: float | Mapping[str, float]
    unit: str
    p_value: float
    log10_p_value: float
    runner_up: "Cause | None" = None


@dataclass(frozen=True)
class StartOutcome:
    """Where one start of a multi-start fit ended."""

    x0: Mapping[str, float]
    x: Mapping[str, float]
    cost: float
    converged: bool
    at_best: bool
    likelihood_ratio: float
    ambiguous: bool


@dataclass(frozen=True)
class Starts:
    """The starts of a fit; ``disagree`` when two reached optima the data cannot tell
    apart (a likelihood ratio below the 99.9 % point)."""

    outcomes: tuple[StartOutcome, ...]
    disagree: bool
    at_best: int
    local_minima: int

    @property
    def optima(self) -> int:
        """Distinct optima the data cannot choose between (1 when they agree)."""
        return 1 + sum(o.ambiguous for o in self.outcomes)


@dataclass(frozen=True)
class GainTwin:
    """A base joint's inverse-point twin (docs/ml.md) and whether the data tell them apart."""

    joint: str
    legs: tuple[int, ...]
    ratio: float
    twin: Mapping[str, float]
    chi2_difference: float
    indistinguishable: bool


@dataclass(frozen=True)
class Identifiability:
    """Conditioning at the solution: scaled singular values, the weakest direction."""

    sigma_min: float
    condition: float
    singular_values: tuple[float, ...]
    weakest_direction: Mapping[str, float]
    gain_twins: tuple[GainTwin, ...] | None = None


@dataclass(frozen=True)
class PoseChoice:
    """Which samples the fit used: all, or those selected (``indices``, with the
    conditioning the selection reached)."""

    description: str
    indices: tuple[int, ...] | None = None
    selection: Mapping[str, Any] | None = None


@dataclass(frozen=True)
class SerialCorrelation:
    """The residuals' correlation in capture order, and what it did to the covariance.

    ``lag1`` the lag-1 autocorrelation of the residuals, ``z = sqrt(m) lag1`` and its
    one-sided ``p_value`` (independent residuals: z is standard normal); when
    ``significant`` (p below ``alpha``) the covariance allows for the correlation over
    ``lags`` lags and ``inflation`` is each parameter's 1-sigma over the one for
    independent residuals (all 1.0 and ``lags`` 0 otherwise); ``effective_poses`` the
    number of independent poses that 1-sigma is worth (``poses / inflation**2`` at the
    largest inflation).
    """

    lag1: float
    z: float
    p_value: float
    alpha: float
    significant: bool
    lags: int
    inflation: tuple[float, ...]
    poses: int
    effective_poses: float


@dataclass(frozen=True)
class MLDetails:
    """Numbers of the ML fit kept in the record (not read by the gates)."""

    f_scale: float
    rejected: int
    screened_on_poses: int
    inner_unconverged_poses: int
    correlation: tuple[tuple[float, ...], ...] = ()


@dataclass(frozen=True)
class PaperDetails:
    """Numbers of the paper's fit kept in the record (not read by the gates)."""

    excluded_poses: int = 0
    restarts: int = 0
    error: str | None = None
    covariance: str | None = None
    std_gauss_newton: tuple[float, ...] | None = None
    cost_mm4: float | None = None
    borm_menq: float | None = None
    noise_amplification: float | None = None
    noise_mm: tuple[float, ...] | None = None


@dataclass(frozen=True)
class JointDetails:
    """The joint ML cross-check (:mod:`calib.ml_joint`): its plain chi-square."""

    formulation: str
    chi2_statistic: float
    dof: int


@dataclass(frozen=True)
class Diagnostics:
    """Everything an estimator reports beside the parameters.

    None means "not provided by this estimator" (the paper's method has no chi-square,
    per-sensor tests or starts), except ``geometry_test`` which ML leaves None when the
    geometry was fitted, and ``likely_cause`` None when nothing is significant.
    ``excluded_indices`` numbers the samples the estimator was given.
    """

    loss: str = "linear"
    chi2: Chi2Test | None = None
    sensor_tests: tuple[SensorTest, ...] | None = None
    geometry_test: GeometryTest | None = None
    flagged: Flagged | None = None
    likely_cause: Cause | None = None
    starts: Starts | None = None
    identifiability: Identifiability | None = None
    excluded_indices: tuple[int, ...] | None = None
    poses: PoseChoice | None = None
    serial: SerialCorrelation | None = None
    details: MLDetails | PaperDetails | JointDetails | None = field(default=None)

    @property
    def flagged_sensors(self) -> tuple[int, ...]:
        """LVDTs a significant per-sensor test points at."""
        return tuple(sorted({t.lvdt for t in self.sensor_tests or () if t.significant}))

    @property
    def unmodelled_effect(self) -> bool:
        """The chi-square test failed, or a per-sensor or the geometry test is significant."""
        return ((self.chi2 is not None and not self.chi2.consistent)
                or bool(self.flagged_sensors)
                or bool(self.geometry_test and self.geometry_test.significant))

    def strongest_sensor_test(self) -> SensorTest | None:
        """The significant per-sensor test with the largest ``|z|``, or None."""
        tests = [t for t in self.sensor_tests or () if t.significant]
        return max(tests, key=lambda t: abs(t.z)) if tests else None

    def to_dict(self) -> dict[str, Any]:
        """The keys of the calibration file's ``fit`` object (beside the spec's)."""
        out: dict[str, Any] = {"loss": self.loss}
        if self.chi2 is not None:
            out.update({"chi2": _plain(self.chi2), "sensor_tests": _plain(self.sensor_tests),
                        "geometry_test": _plain(self.geometry_test),
                        "flagged": _plain(self.flagged),
                        "flagged_sensors": list(self.flagged_sensors),
                        "likely_cause": _plain(self.likely_cause),
                        "unmodelled_effect": self.unmodelled_effect})
        if self.identifiability is not None:
            out["identifiability"] = _plain(self.identifiability)
        if self.starts is not None:
            out.update({"starts": _plain(self.starts.outcomes),
                        "starts_disagree": self.starts.disagree,
                        "starts_at_best": self.starts.at_best,
                        "local_minima": self.starts.local_minima})
        if self.excluded_indices is not None:
            out["excluded_indices"] = list(self.excluded_indices)
        if self.poses is not None:
            out["poses"] = self.poses.description
            if self.poses.indices is not None:
                out["pose_indices"] = list(self.poses.indices)
            if self.poses.selection is not None:
                out["pose_selection"] = _plain(self.poses.selection)
        if self.serial is not None:
            out["serial_correlation"] = _plain(self.serial)
        if self.details is not None:
            out.update({k: v for k, v in _plain(self.details).items() if v is not None})
        return out
