"""The gates a fit must pass to become a calibration: names, limits, the refusal.

:func:`calib.decision.recalibrate` applies them. This module loads no numerics, so
``daqctl`` can offer the gate names (``--force``) and the defaults without numpy.

The gates, in the order they run (``docs/calibration.md`` explains each refusal):

``data``
    :func:`calib.quality.check_samples`: dead, stuck, saturated or faulted channels,
    too few samples or poses, too little motion. Never overridden by ``force``.
``gain``
    A given bench gain more than :data:`MAX_GAIN_CHANGE` from the starting model's
    (a typo such as 37.31 for 3.731).
``fit``
    The estimator did not converge, or left a standard deviation that is not finite.
    Never overridden: there is no result to accept.
``condition``
    Column-scaled condition number (eq. 14) above ``max_condition``.
``starts``
    Starts that reached different optima the data cannot tell apart.
``sensor``
    The ML per-sensor score tests single out an LVDT (its gain, or its offset
    slipping during the session).
``chi2``
    The ML chi-square test fails with no LVDT singled out and residuals more than
    twice the model's noise (a mild failure is taken as a noisier board: the
    deviations are scaled, with a note).
``agreement``
    The fitted model leaves the four LVDTs disagreeing on the samples (any method).
``moved``
    With ``replaced=N``, another LVDT's offset moved (:data:`UNMOVED_MM`).
``replaced``
    A replaced LVDT (``replaced=N``, or one whose offset moved by more than
    :data:`MOVED_MM`) without a bench gain, and data that do not identify its gain.
``sigma``
    A fitted parameter's 1-sigma above its limit (:class:`SigmaLimits`): an honest
    but useless result must not replace a good one.

An estimator that does not provide a test (the paper's has no chi-square or
per-sensor tests) makes that gate say so in the notes; it is never skipped silently.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Mapping

from .names import GAINS, OFFSETS

__all__ = ["GATES", "FORCEABLE", "MAX_CONDITION", "MAX_DISAGREEMENT_SIGMA", "MAX_FLAGGED",
           "FLAG_SIGMA", "MAX_REDUCED_CHI2", "MAX_GAIN_CHANGE", "GAIN_FACTOR", "MIN_GLITCHES",
           "MOVED_MM", "MOVED_SIGMA",
           "UNMOVED_MM", "SigmaLimits", "Refusal"]

#: Every gate, in the order they run (see the module docstring).
GATES = ("data", "gain", "fit", "condition", "starts", "sensor", "chi2", "agreement",
         "moved", "replaced", "sigma")
#: The gates ``force`` may override: not bad data, not a fit with no result.
FORCEABLE = tuple(g for g in GATES if g not in ("data", "fit"))

#: "Condition numbers of up to 1000 are acceptable in the present case" (paper,
#: section 5; with all parameters it found more than 10000 and erroneous results).
#: Offsets over a few minutes of motion give about 10, offsets and geometry 20-40.
MAX_CONDITION = 1000.0
#: Refuse a calibration that leaves the four LVDTs disagreeing by more than this (RMS,
#: in units of the A/D noise; 1 is a perfect model) on the usable samples, or that
#: leaves more than :data:`MAX_FLAGGED` of them beyond 5 sigma.
MAX_DISAGREEMENT_SIGMA = 2.0
MAX_FLAGGED = 0.05
#: A sample whose four LVDTs disagree by more than this (its closure residual, in units
#: of the A/D noise) is flagged: no orientation explains it (a glitch); the ML fit's
#: robust pass leaves it out and the agreement gate counts it.
FLAG_SIGMA = 5.0
#: A linear-loss fit warns from this many samples beyond 5 sigma (a right model gives
#: one in about two million).
MIN_GLITCHES = 3
#: A failed chi-square test with no LVDT singled out refuses the fit above this
#: reduced chi-square (residuals twice the model's noise); below it the board is taken
#: to be noisier than the model says and the deviations are scaled.
MAX_REDUCED_CHI2 = MAX_DISAGREEMENT_SIGMA ** 2
#: One offset that moved by more than this (and :data:`MOVED_SIGMA`) from the start
#: while the others stayed belongs to a replaced or remounted LVDT, whose gain is then
#: not known: it is fitted too, as with ``replaced``. A new LVDT's gain differs from the
#: old one's by up to a per cent, and 0.5 % moves its offset by several sigma
#: (docs/calibration.md). Several offsets moving at once is a first calibration from
#: the blueprint or a reassembly: the model's gains are kept (the per-sensor tests
#: still watch them).
MOVED_MM = 0.25
MOVED_SIGMA = 5.0
#: With ``replaced=N`` the other offsets check that nothing else moved: one that moved
#: by more than this (and :data:`MOVED_SIGMA`) is refused.
UNMOVED_MM = 0.25
#: A bench gain further than this (relative) from the starting model's is refused:
#: LVDTs of one type differ by a per cent or two, a slipped decimal point by 900 %.
MAX_GAIN_CHANGE = 0.05
#: A given gain further than this factor (either way) from the model's is no gain of
#: this rig, refused even with ``force``: at half the model's gain the converter
#: saturates over 96 % of the workspace, at a quarter over 99.6 %, and below that no
#: pose is left (a live job would find none to guide the motion to).
GAIN_FACTOR = 10.0


@dataclass(frozen=True)
class SigmaLimits:
    """The largest 1-sigma a fitted parameter may have and still become a calibration.

    ``offsets_mm`` for d01..d04, ``geometry_mm`` for the base and plate coordinates
    (A.., k..), ``gains_relative`` for S1..S4 as a fraction of the gain. The paper's
    450-pose procedure gives about 0.03 mm on offsets and 0.1 mm on the geometry.
    """

    offsets_mm: float = 0.25
    geometry_mm: float = 0.5
    gains_relative: float = 0.005

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"max_sigma: {f.name} must be a positive number, got {v!r}")

    def limit(self, name: str, value: float) -> float:
        """The 1-sigma limit of parameter ``name`` whose value is ``value``."""
        if name in OFFSETS:
            return self.offsets_mm
        if name in GAINS:
            return self.gains_relative * abs(value)
        return self.geometry_mm

    def describe(self, name: str) -> str:
        if name in GAINS:
            return f"{100 * self.gains_relative:g} %"
        return f"{self.limit(name, 1.0):g} mm"


@dataclass(frozen=True)
class Refusal:
    """Why a fit must not become a calibration.

    Attributes
    ----------
    gate : str
        One of :data:`GATES`.
    message : str
        One line with the numbers that decided it (no file name: the caller knows
        where the counts came from).
    lvdt : int or None
        The LVDT (1..4) at fault, when one is.
    gain : str or None
        The gain (``"S3"``) at fault, when one is.
    values : mapping
        The numbers that decided it, by name.
    """

    gate: str
    message: str
    lvdt: int | None = None
    gain: str | None = None
    values: Mapping[str, float] = field(default_factory=dict)

    @property
    def forceable(self) -> bool:
        return self.gate in FORCEABLE


