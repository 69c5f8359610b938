"""Whether a fit may become a calibration: the gates, in one place.

:func:`recalibrate` is the one decision that ``daqctl recalibrate --from`` and the
daemon's calibration worker both call: raw counts and a starting model in, a
:class:`Decision` out -- an accepted calibration with its notes, or a
:class:`Refusal` naming the gate, its numbers and the LVDT or gain at fault. A
wrong calibration that becomes active is worse than none (every length and
orientation after it is wrong), so every gate refuses rather than guesses.

The gates and their limits are in :mod:`calib.gates` (``docs/calibration.md``
explains each refusal). """

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Callable, Collection, Iterable, Mapping, Sequence

import numpy as np

from .estimate import fit as _fit
from .model import GAINS, GROUPS, OFFSETS, PARAMETER_NAMES, ShoulderModel, parse_param_list
from .quality import (Consistency, QualityReport, check_consistency, check_samples,
                      consistency_of)
from .diagnostics import Chi2Test, Diagnostics, SensorTest, Starts
from .estimators import estimator
from .gates import (FORCEABLE, GATES, MAX_CONDITION, MAX_DISAGREEMENT_SIGMA, MAX_FLAGGED,
                    GAIN_FACTOR, MAX_GAIN_CHANGE, MAX_REDUCED_CHI2, MIN_GLITCHES, MOVED_MM, MOVED_SIGMA,
                    UNMOVED_MM, Refusal, SigmaLimits)
from .result import CalibResult

__all__ = ["Decision", "recalibrate", "fitted_params", "check_gains"]

@dataclass(frozen=True)
class Decision:
    """The outcome of :func:`recalibrate`.

    Attributes
    ----------
    refusal : Refusal or None
        None when accepted.
    result : CalibResult or None
        The fit (None when a gate refused before fitting). Its ``std`` is the
        estimator's; :attr:`std` is the one to store.
    start : ShoulderModel
        The starting model with the given gains applied.
    quality : QualityReport
        The data gates' report (``usable`` says which samples were fitted).
    consistency : Consistency or None
        The sensors' agreement under the fitted model.
    std : mapping
        1-sigma of every identified parameter: the estimator's (for ML the Cramer-Rao
        bound, or its allowance for residuals correlated in time), scaled for a
        noisier board if needed (``docs/ml.md``, "How the 1-sigma is computed").
    notes : tuple of str
        What the calibration version should record (gains given, scaling, advice,
        forced gates).
    warnings : tuple of str
        What the caller should show (the notes that are warnings, left-out samples).
    forced : tuple of str
        Gates that refused and were overridden by ``force``.
    fit : dict
        The spec's ``fit`` object (section 4), sample indices as indices of the
        ``counts`` given (``"indices"`` says so).
    """

    refusal: Refusal | None
    result: CalibResult | None
    start: ShoulderModel
    quality: QualityReport
    consistency: Consistency | None = None
    std: Mapping[str, float] = field(default_factory=dict)
    notes: tuple[str, ...] = ()
    warnings: tuple[str, ...] = ()
    forced: tuple[str, ...] = ()
    fit: Mapping[str, Any] = field(default_factory=dict)

    @property
    def accepted(self) -> bool:
        return self.refusal is None

    @property
    def identified(self) -> tuple[str, ...]:
        return self.result.names if self.result is not None else ()

    @property
    def parameters(self) -> dict[str, float]:
        """Every model parameter (identified and fixed) of the new calibration."""
        model = self.result.model if self.result is not None else self.start
        return model.as_dict()

    @property
    def covariance(self) -> np.ndarray:
        """Covariance of the identified parameters, scaled as :attr:`std` was (a board
        noisier than the model scales both by one factor); shape (n, n)."""
        if self.result is None:
            return np.zeros((0, 0))
        cov = np.asarray(self.result.cov, dtype=float)
        sd = np.sqrt(np.diag(cov))
        want = np.array([self.std.get(n, float(s)) for n, s in zip(self.result.names, sd)])
        ratio = np.divide(want, sd, out=np.ones_like(want), where=sd > 0)
        out: np.ndarray = cov * np.outer(ratio, ratio)
        return out

    @property
    def sigma_over_bound(self) -> dict[str, float]:
        """Each identified parameter's 1-sigma (:attr:`std`) over the bound for
        independent noise at the model's level on the same poses: the noise scale times
        the allowance for residuals correlated in time (1.0 for neither). The live guide
        scales its predictions by it (:meth:`calib.guide.PoseGuide.relinearize`)."""
        if self.result is None:
            return {}
        serial = self.result.diagnostics.serial
        inflation = serial.inflation if serial is not None else (1.0,) * len(self.identified)
        return {n: float(self.std.get(n, s) / s * f) if s > 0 else 1.0
                for n, s, f in zip(self.result.names, map(float, self.result.std), inflation)}

    @property
    def rows_used(self) -> tuple[int, ...]:
        """Indices of the counts given that the fit used: the selected poses, else every
        usable sample, less those the robust first pass excluded."""
        if self.result is None:
            return ()
        poses = self.result.diagnostics.poses
        if poses is not None and poses.indices is not None:
            rows = np.asarray(poses.indices, dtype=int)
        else:
            rows = np.flatnonzero(self.quality.usable)
        excluded = self.result.diagnostics.excluded_indices
        if excluded:
            rows = np.setdiff1d(rows, np.asarray(excluded, dtype=int))
        return tuple(int(r) for r in rows)


def check_gains(start: ShoulderModel, gains: Mapping[str, float] | None) -> Refusal | None:
    """Bench gains checked against the starting model before any data: the one home of
    the check, for ``recalibrate --from`` (inside :func:`recalibrate`) and ``--live``
    (the daemon, at the request, so a job never runs minutes to be refused for it).

    Raises
    ------
    ValueError
        A gain that cannot be one: unknown, not a positive number, or more than
        :data:`GAIN_FACTOR` from the model's (no force accepts it: the converter would
        saturate over the whole workspace).

    Returns
    -------
    Refusal or None
        The ``gain`` gate's refusal (beyond :data:`MAX_GAIN_CHANGE`; forceable), if any.
    """
    for name, value in (gains or {}).items():
        if name not in GAINS:
            raise ValueError(f"gains: unknown gain {name!r} (expected S1..S4)")
        if not (math.isfinite(float(value)) and value > 0):
            raise ValueError(f"gains: {name} = {value!r} must be a positive number of mm/V")
        ref = float(start.values[name])
        if not ref / GAIN_FACTOR <= float(value) <= ref * GAIN_FACTOR:
            raise ValueError(f"gains: {name} = {value!r} mm/V is not within a factor of "
                             f"{GAIN_FACTOR:g} of the model's {ref:g} mm/V (expected "
                             f"{ref / GAIN_FACTOR:.4g}..{ref * GAIN_FACTOR:.4g})")
    return _implausible_gain(start, gains or {})


def _gains_model(start: ShoulderModel, gains: Mapping[str, float] | None
                 ) -> tuple[ShoulderModel, list[str]]:
    if not gains:
        return start, []
    note = "bench gains given with --gains: " + ", ".join(
        f"{n} = {v:g} mm/V" for n, v in gains.items())
    return start.with_values(dict(gains)), [note]


def _implausible_gain(start: ShoulderModel, gains: Mapping[str, float]) -> Refusal | None:
    """The given gain furthest from the model's, if beyond :data:`MAX_GAIN_CHANGE`."""
    changes = {n: float(v) / float(start.values[n]) - 1.0 for n, v in gains.items()}
    if not changes:
        return None
    name = max(changes, key=lambda n: abs(changes[n]))
    change, given, model_gain = changes[name], float(gains[name]), float(start.values[name])
    if abs(change) <= MAX_GAIN_CHANGE:
        return None
    return Refusal(
        "gain", f"gain refused: {name} = {given:g} mm/V is {100 * abs(change):.0f} % "
        f"{'above' if change > 0 else 'below'} the model's {model_gain:g} (limit "
        f"{100 * MAX_GAIN_CHANGE:g} %): a typing error? LVDTs of one type differ by a per "
        "cent or two", lvdt=GAINS.index(name) + 1, gain=name,
        values={"gain": given, "model_gain": model_gain, "change": change,
                "limit": MAX_GAIN_CHANGE})


def fitted_params(params: str | Iterable[str], replaced: int | None,
                  gains: Mapping[str, float] | None) -> tuple[str, ...]:
    """The parameters :func:`recalibrate` fits: ``params``; with ``replaced=N`` also the
    four offsets and, with no bench gain for N in ``gains``, its gain (model order)."""
    names = parse_param_list(params)
    if replaced is None:
        return names
    if replaced not in (1, 2, 3, 4):
        raise ValueError(f"replaced: expected an LVDT number 1..4, got {replaced!r}")
    extra = list(OFFSETS)
    gain = GAINS[replaced - 1]
    if gain not in (gains or {}):
        extra.append(gain)
    return tuple(sorted(set(names) | set(extra), key=PARAMETER_NAMES.index))


def _numbers(result: CalibResult) -> str:
    return (f"residual RMS {result.residual_rms_mm:.4g} mm, sigma_min "
            f"{result.sigma_min:.3g}, condition {result.condition:.4g}, "
            f"{result.iterations} iterations")


def _chi2_failed(chi2: Chi2Test | None) -> bool:
    return chi2 is not None and not chi2.consistent


def _geometry_advice(result: CalibResult) -> str:
    """Advice to fit the geometry too, when it was not (a base off the blueprint looks
    like a small gain error to the per-sensor tests)."""
    if set(GROUPS["geometry"]) <= set(result.names):
        return ""
    return "a base geometry off the blueprint (try --params offsets,geometry)"


def _suspect(result: CalibResult) -> tuple[str, SensorTest | None]:
    """The per-sensor test that explains most, as advice, and the test."""
    t = result.diagnostics.strongest_sensor_test()
    if t is None:
        return "", None
    n = t.lvdt
    if t.effect == "gain":
        gain = result.model.values[f"S{n}"] * (1.0 + t.estimate)
        geometry = _geometry_advice(result)
        return (f"most likely LVDT {n}'s gain: the data say {100 * t.estimate:+.2f} % "
                f"(about {gain:.3f} mm/V, z = {t.z:.1f}): give its bench gain with "
                f"--gains S{n}=VALUE or fit it with --params offsets,S{n}"
                + (f"; or, if that gain is known, {geometry}" if geometry else ""), t)
    return (f"most likely LVDT {n} slipping: its offset drifts by {t.estimate:+.2f} mm "
            f"over the session (z = {t.z:.1f}); check its mounting", t)


def _chi2_text(chi2: Chi2Test) -> str:
    return (f"chi-square test failed: {chi2.statistic:.1f} for {chi2.dof} degrees of "
            f"freedom (reduced {chi2.reduced:.3f}, p = {chi2.p_value:.2g} < {chi2.alpha:g}): "
            "the residuals exceed the model's A/D noise")


def _noise_scale(result: CalibResult) -> tuple[float, str | None]:
    """A mild chi-square failure with no sensor singled out: more noise than modelled.

    The factor ``sqrt(reduced chi-square)`` scales the standard deviations (the noise
    the residuals show instead of the model's); ``(1.0, None)`` when the test passed.
    """
    chi2 = result.diagnostics.chi2
    if chi2 is None or chi2.consistent:
        return 1.0, None
    factor = math.sqrt(chi2.reduced)
    mv = result.model.noise_V_rms * 1e3
    return factor, (
        f"the residuals are {100 * (factor - 1):.0f} % larger than the model's A/D noise "
        f"explains (reduced chi-square {chi2.reduced:.3f}, p = {chi2.p_value:.2g}) and "
        f"no sensor stands out, so the board is taken to be noisier than {mv:g} mV: the "
        f"standard deviations are scaled by {factor:.3f} (set [adc] noise_V_rms in the "
        "model file to the board's noise)")


def _serial_note(result: CalibResult) -> str | None:
    """What the residuals' correlation in time did to the 1-sigma (None: nothing)."""
    serial = result.diagnostics.serial
    if serial is None or not serial.significant:
        return None
    lo, hi = min(serial.inflation), max(serial.inflation)
    spread = f"{lo:.2f}" if hi - lo < 0.005 else f"{lo:.2f} to {hi:.2f}"
    return (f"the residuals are correlated in time (lag-1 autocorrelation {serial.lag1:.2f}, "
            f"z = {serial.z:.1f}): consecutive samples are not independent, so the standard "
            f"deviations allow for it ({serial.lags} lags, Newey-West): {spread} times those "
            f"of independent samples, as if {serial.effective_poses:.0f} of the "
            f"{serial.poses} poses were independent (a low-pass filter in the signal "
            "conditioning, or drift); more motion narrows them")


def _lvdt_of(name: str) -> int | None:
    """The LVDT an offset or gain belongs to (None for the geometry)."""
    return int(name[-1]) if name in OFFSETS or name in GAINS else None


def _weakest(result: CalibResult) -> str | None:
    """The parameter with the largest share of the weakest direction, if known."""
    ident = result.diagnostics.identifiability
    if ident is None or not ident.weakest_direction:
        return None
    weakest = ident.weakest_direction
    return max(weakest, key=lambda n: abs(weakest[n]))


def _widest_rival(result: CalibResult, starts: Starts) -> tuple[str, float]:
    """The parameter that differs most (in sigma) between the result and a rival
    optimum, and its value there."""
    best: tuple[float, str, float] = (-1.0, result.names[0], math.nan)
    for o in starts.outcomes:
        if not o.ambiguous:
            continue
        for n, s in zip(result.names, result.std):
            z = abs(o.x[n] - float(result.model.values[n])) / max(float(s), 1e-12)
            if z > best[0]:
                best = (z, n, o.x[n])
    return best[1], best[2]


@dataclass(frozen=True)
class _Fitted:
    """What the post-fit gates judge: the fit, the sensors' agreement under it, the
    1-sigma to store (``std``, scaled for a noisier board), the limits, the LVDTs taken
    as replaced, the offsets that moved although their LVDT was not, and what every
    refusal quotes (``numbers``; the strongest per-sensor test and its advice)."""

    result: CalibResult
    consistency: Consistency
    std: np.ndarray
    max_condition: float
    max_sigma: SigmaLimits
    replaced: Sequence[int]
    unmoved: Sequence[tuple[str, float, float]]
    numbers: str
    hint: str
    test: SensorTest | None

    @property
    def lvdt(self) -> int | None:
        """The LVDT the per-sensor tests single out, if any."""
        return self.test.lvdt if self.test is not None else None

    @property
    def gain(self) -> str | None:
        """Its gain, when the test says the gain (not the offset) is at fault."""
        test = self.test
        return f"S{test.lvdt}" if test is not None and test.effect == "gain" else None


def _condition_gate(f: _Fitted) -> list[Refusal]:
    result, max_condition = f.result, f.max_condition
    if result.condition <= max_condition:
        return []
    weak = _weakest(result)
    return [Refusal(
        "condition", f"fit refused: ill-conditioned: condition number "
        f"{result.condition:.4g} above the limit {max_condition:g} (sigma_min "
        f"{result.sigma_min:.3g}); these data cannot separate the parameters"
        + (f", {weak} least of all" if weak else "")
        + " (see daqctl calib identifiability)", lvdt=_lvdt_of(weak) if weak else None,
        gain=weak if weak in GAINS else None,
        values={"condition": result.condition, "limit": max_condition})]


def _starts_gate(f: _Fitted) -> list[Refusal]:
    result = f.result
    starts = result.diagnostics.starts
    if starts is None or not starts.disagree:
        return []
    name, other = _widest_rival(result, starts)
    here = float(result.model.values[name])
    return [Refusal(
        "starts", f"fit refused: the starts reached {starts.optima} different optima "
        f"that the data cannot tell apart (likelihood ratio below the 99.9 % point): "
        f"{name} = {here:.3f} at one, {other:.3f} at another; more motion through the "
        f"workspace, or fewer parameters; {f.numbers}",
        lvdt=_lvdt_of(name), gain=name if name in GAINS else None,
        values={"optima": starts.optima, name: here, f"{name}_other": other})]


def _sensor_gate(f: _Fitted) -> list[Refusal]:
    test = f.test
    if test is None:
        return []
    chi2 = f.result.diagnostics.chi2
    failed = _chi2_text(chi2) + "; " if chi2 is not None and _chi2_failed(chi2) else ""
    return [Refusal(
        "sensor", f"fit refused: {failed}the per-sensor test singles out LVDT {f.lvdt}: "
        f"{f.hint}; {f.numbers}", lvdt=f.lvdt, gain=f.gain,
        values={"z": test.z, "estimate": test.estimate, "p_value": test.p_value})]


def _chi2_gate(f: _Fitted) -> list[Refusal]:
    """Only when no LVDT is singled out (then the sensor gate has said it)."""
    result = f.result
    chi2 = result.diagnostics.chi2
    if (f.test is not None or chi2 is None or not _chi2_failed(chi2)
            or chi2.reduced <= MAX_REDUCED_CHI2):
        return []
    geometry = _geometry_advice(result)
    return [Refusal(
        "chi2", f"fit refused: {_chi2_text(chi2)}; no sensor stands out: "
        f"{geometry + ' or ' if geometry else ''}a board noisier than "
        f"{result.model.noise_V_rms * 1e3:g} mV (set [adc] noise_V_rms in the model "
        f"file); {f.numbers}",
        values={"statistic": chi2.statistic, "dof": chi2.dof, "reduced": chi2.reduced,
                "limit": MAX_REDUCED_CHI2})]


def _agreement_gate(f: _Fitted) -> list[Refusal]:
    result, c, hint = f.result, f.consistency, f.hint
    frac = c.flagged / max(c.samples + c.flagged, 1)
    if c.rms_sigma <= MAX_DISAGREEMENT_SIGMA and not frac > MAX_FLAGGED:
        return []
    fewer = (f"; it was fitted on {result.poses_used} of {result.samples} samples: "
             "try --poses all" if result.poses_used < result.samples else "")
    return [Refusal(
        "agreement", f"fit refused: the fitted model leaves the LVDTs disagreeing by "
        f"{c.rms_sigma:.2f} sigma RMS ({c.rms_mm:.3f} mm) with {c.flagged} of "
        f"{c.samples + c.flagged} samples beyond 5 sigma (limits "
        f"{MAX_DISAGREEMENT_SIGMA:g} sigma, {100 * MAX_FLAGGED:g} %): a wrong gain, a "
        f"slipping sensor or too few poses{'; ' + hint if hint else ''}{fewer}; "
        f"{f.numbers}", lvdt=f.lvdt, gain=f.gain,
        values={"rms_sigma": c.rms_sigma, "flagged": c.flagged,
                "limit_sigma": MAX_DISAGREEMENT_SIGMA, "limit_flagged": MAX_FLAGGED})]


def _moved_gate(f: _Fitted) -> list[Refusal]:
    return [Refusal(
        "moved", f"fit refused: {name} moved by {change:+.3f} mm ({abs(z):.1f} sigma) "
        f"although only LVDT {', '.join(map(str, f.replaced))} was replaced (limit "
        f"{UNMOVED_MM:g} mm): LVDT {name[-1]} slipped or was disturbed; check its "
        f"mounting; {f.numbers}", lvdt=int(name[-1]),
        values={"change_mm": change, "z": z, "limit_mm": UNMOVED_MM})
        for name, change, z in f.unmoved]


def _replaced_gate(f: _Fitted) -> list[Refusal]:
    result, std, max_sigma = f.result, f.std, f.max_sigma
    values = result.model.values
    out: list[Refusal] = []
    for lvdt_n in f.replaced:
        g = GAINS[lvdt_n - 1]
        if g not in result.names:
            continue
        g_std = float(std[result.names.index(g)])
        lim = max_sigma.limit(g, float(values[g]))
        if not g_std <= lim:
            out.append(Refusal(
                "replaced", f"fit refused: LVDT {lvdt_n} was replaced and these data do not "
                f"identify its gain: {g} = {values[g]:.4f} +- {g_std:.4f} mm/V "
                f"({100 * g_std / values[g]:.2f} %, limit {max_sigma.describe(g)}): measure "
                f"it on the bench and give --gains {g}=VALUE (or move more); {f.numbers}",
                lvdt=lvdt_n, gain=g, values={"std": g_std, "limit": lim}))
    return out


def _sigma_gate(f: _Fitted) -> list[Refusal]:
    result, max_sigma = f.result, f.max_sigma
    values = result.model.values
    over = [(n, float(s), max_sigma.limit(n, float(values[n])))
            for n, s in zip(result.names, f.std)]
    over = [o for o in over if not o[1] <= o[2]]
    if not over:
        return []
    worst = max(over, key=lambda o: o[1] / o[2])
    text = ", ".join(f"{n} +- {s:.3g} {'mm/V' if n in GAINS else 'mm'} (limit "
                     f"{max_sigma.describe(n)})" for n, s, _ in over)
    n = worst[0]
    return [Refusal(
        "sigma", f"fit refused: too uncertain to replace a calibration: {text}; more "
        f"motion through the workspace (or fewer parameters) would narrow it; {f.numbers}",
        lvdt=_lvdt_of(n), gain=n if n in GAINS else None,
        values={"std": worst[1], "limit": worst[2]})]


#: The gates judged on a fit, each by the function named after it (``calib.gates``
#: documents them); :func:`_fit_gates` runs them in :data:`~calib.gates.GATES` order.
_POST_FIT_GATES: Mapping[str, Callable[[_Fitted], list[Refusal]]] = {
    "condition": _condition_gate, "starts": _starts_gate, "sensor": _sensor_gate,
    "chi2": _chi2_gate, "agreement": _agreement_gate, "moved": _moved_gate,
    "replaced": _replaced_gate, "sigma": _sigma_gate}


def _fit_gates(result: CalibResult, consistency: Consistency, std: np.ndarray, *,
               max_condition: float, max_sigma: SigmaLimits, replaced: Sequence[int],
               unmoved: Sequence[tuple[str, float, float]]) -> list[Refusal]:
    """Every post-fit gate that refuses, in :data:`GATES` order."""
    hint, test = _suspect(result)
    fitted = _Fitted(result, consistency, std, max_condition, max_sigma, replaced, unmoved,
                     _numbers(result), hint, test)
    return [refusal for gate in GATES if gate in _POST_FIT_GATES
            for refusal in _POST_FIT_GATES[gate](fitted)]


def _as_rows(diag: Diagnostics, usable: np.ndarray) -> Diagnostics:
    """``diag`` with its sample indices as indices of the counts given.

    The estimator numbers the samples it was given (those the data gates kept), and
    the ML method's flagged samples its own poses (the selected ones, if any); a
    reader wants rows of the file, the worker indices of its arrays.
    """
    rows = np.flatnonzero(usable)
    poses = diag.poses
    fitted_rows = rows
    if poses is not None and poses.indices is not None:
        fitted_rows = rows[np.asarray(poses.indices, dtype=int)]
        poses = dataclasses.replace(poses, indices=tuple(int(i) for i in fitted_rows))
    excluded = diag.excluded_indices
    if excluded is not None:
        excluded = tuple(int(i) for i in rows[np.asarray(excluded, dtype=int)])
    flagged = diag.flagged
    if flagged is not None:
        flagged = dataclasses.replace(flagged, samples=tuple(
            int(i) for i in fitted_rows[np.asarray(flagged.samples, dtype=int)]))
    return dataclasses.replace(diag, poses=poses, excluded_indices=excluded, flagged=flagged)


def _fit_once(usable: np.ndarray, model: ShoulderModel, names: tuple[str, ...],
              quality: QualityReport, method: str, poses: None | str | int, loss: str,
              max_condition: float) -> CalibResult | Refusal:
    """One fit, or the ``fit`` gate's refusal (not converged, no finite deviation)."""
    result = _fit(usable, model, names, method=method, poses=poses, loss=loss)
    result.diagnostics = _as_rows(result.diagnostics, quality.usable)
    if not result.success:
        why = (f"ill-conditioned: condition number {result.condition:.4g} above the limit "
               f"{max_condition:g}; these data cannot separate the parameters (see daqctl "
               "calib identifiability)" if not result.condition <= max_condition else
               result.message)
        return Refusal("fit", f"fit failed ({result.fit_dict()['status']}): {why}; "
                       f"{_numbers(result)}", values={"condition": result.condition})
    bad = [n for n, s in zip(result.names, result.std) if not math.isfinite(float(s))]
    if bad:
        return Refusal("fit", f"fit refused: no finite standard deviation for "
                       f"{', '.join(bad)}; {_numbers(result)}")
    return result


def _consistency(result: CalibResult, usable: np.ndarray) -> Consistency:
    """The sensors' agreement under the fitted model on every usable sample: from the
    fit's own residuals when it has them for exactly those samples, else recomputed."""
    poses = result.diagnostics.poses
    e = result.residuals
    if e is not None and len(e) == len(usable) and (poses is None or poses.indices is None):
        return consistency_of(e, result.model)
    return check_consistency(usable, result.model)


def _gain_of(offset: str) -> str:
    """``"d03"`` -> ``"S3"``."""
    return GAINS[OFFSETS.index(offset)]


def _moves(result: CalibResult, start: ShoulderModel) -> list[tuple[str, float, float]]:
    """``(offset, change from the start in mm, change in sigma)`` of each fitted offset."""
    return [(n, float(result.model.values[n] - start.values[n]),
             float((result.model.values[n] - start.values[n]) / s))
            for n, s in zip(result.names, result.std) if n in OFFSETS]


def recalibrate(counts: Any, start: ShoulderModel, params: str | Iterable[str], *,
                status: Any = None, method: str = "ml", loss: str | None = None,
                poses: None | str | int = None, gains: Mapping[str, float] | None = None,
                replaced: int | None = None, max_sigma: SigmaLimits = SigmaLimits(),
                max_condition: float = MAX_CONDITION,
                force: Collection[str] = ()) -> Decision:
    """Fit a calibration from raw counts and decide whether it may become active.

    The same call serves a recorded file (``daqctl recalibrate --from``) and live
    motion (the daemon's calibration worker): pass every sample as acquired, bad ones
    included; the data gates leave out clipped and faulted samples themselves.

    Parameters
    ----------
    counts : array_like, shape (N, 4)
        Raw A/D counts of LVDT 1..4, in acquisition order (pose counting needs it).
    start : ShoulderModel
        The starting point: the active calibration applied to the model. Parameters
        not fitted keep its values (after ``gains``).
    params : str or iterable of str
        Parameters to fit: names and groups (``"offsets"``, ``"offsets,geometry"``).
    status : array_like, shape (N,), optional
        Status bits per sample (spec 5.1: bit i-1 = channel i fault).
    method : {"ml", "paper"}
        The estimator (:func:`calib.estimate.fit`).
    loss : {"linear", "soft_l1", "huber"} or None
        None: the method's default. For ``ml`` a robust first pass finds the samples
        beyond 5 sigma, excludes and reports them, and the final estimate is plain
        maximum likelihood on the rest; ``"linear"`` keeps every sample.
    poses : None, "all" or int
        Which samples to fit on (see :mod:`calib.estimate`).
    gains : mapping, optional
        Bench-measured gains (``{"S3": 3.731}``, mm/V), applied to ``start`` and held
        fixed; each must be within :data:`MAX_GAIN_CHANGE` of the model's.
    replaced : int, optional
        LVDT 1..4 was replaced: all four offsets are fitted (the other three check
        that nothing else moved) and, without a gain for it in ``gains``, its gain
        too; if the data do not identify that gain the refusal asks for it.
    max_sigma : SigmaLimits
        The largest 1-sigma accepted per kind of parameter.
    max_condition : float
        The largest condition number (eq. 14) accepted.
    force : collection of str
        Gates (of :data:`FORCEABLE`) whose refusal is overridden; each one that did
        refuse is listed in ``Decision.forced`` and in the notes.

    Returns
    -------
    Decision
        ``accepted`` with the result, the 1-sigma to store, notes and warnings, and the
        spec's ``fit`` object; or a ``refusal`` naming the gate.

    Raises
    ------
    ValueError
        For bad arguments (unknown method, loss, parameter, gate; bad counts).
    """
    unknown = [g for g in force if g not in FORCEABLE]
    if unknown:
        raise ValueError(f"force: {', '.join(map(repr, unknown))} cannot be forced "
                         f"(gates that can: {', '.join(FORCEABLE)})")
    if not isinstance(start, ShoulderModel):
        raise ValueError(f"start must be a ShoulderModel, got {type(start).__name__}")
    names = fitted_params(params, replaced, gains)
    implausible = check_gains(start, gains)
    model, notes = _gains_model(start, gains)
    c = np.asarray(counts)
    quality = check_samples(c, n_params=len(names), counts_max=model.counts_max,
                            status=status)
    base = Decision(refusal=None, result=None, start=model, quality=quality)
    if not quality.ok:
        p = quality.problems[0]
        return dataclasses.replace(base, refusal=Refusal(
            "data", f"refused: {quality.summary()}", lvdt=p.lvdt,
            values=dict(p.values)))
    forced: list[str] = []
    if implausible is not None:
        if implausible.gate not in force:
            return dataclasses.replace(base, refusal=implausible)
        forced.append(implausible.gate)
    usable = c[quality.usable]
    if isinstance(poses, (int, np.integer)) and not isinstance(poses, bool):
        if poses > len(usable):
            raise ValueError(f"poses={poses}: only {len(usable)} usable samples")
        if poses < quality.poses_required:
            raise ValueError(f"poses={poses}: too few poses for {len(names)} parameters "
                             f"(need at least {quality.poses_required})")
    if loss is None:
        loss = estimator(method).default_loss
    attempt = _fit_once(usable, model, names, quality, method, poses, loss, max_condition)
    replaced_lvdts = [replaced] if replaced is not None else []
    unmoved: list[tuple[str, float, float]] = []
    taken: list[str] = []           # the note that an LVDT was taken as replaced
    if isinstance(attempt, CalibResult):
        moves = _moves(attempt, model)
        if replaced is None:
            remounted = [(n, ch) for n, ch, z in moves
                       if abs(ch) > MOVED_MM and abs(z) > MOVED_SIGMA
                       and _gain_of(n) not in names and _gain_of(n) not in (gains or {})]
            if len(remounted) == 1:
                replaced_lvdts = [int(n[-1]) for n, _ in remounted]
                names = tuple(sorted(set(names) | {_gain_of(n) for n, _ in remounted},
                                     key=PARAMETER_NAMES.index))
                which = ", ".join(str(i) for i in replaced_lvdts)
                taken.append(
                    "; ".join(f"{n} moved by {ch:+.2f} mm" for n, ch in remounted)
                    + f": LVDT {which} taken as replaced, so "
                    + ("its gain was" if len(remounted) == 1 else "their gains were")
                    + " fitted too (--gains holds a bench gain instead)")
                attempt = _fit_once(usable, model, names, quality, method, poses, loss,
                                    max_condition)
        else:
            unmoved = [(n, ch, z) for n, ch, z in moves if n != OFFSETS[replaced - 1]
                       and abs(ch) > UNMOVED_MM and abs(z) > MOVED_SIGMA]
    if isinstance(attempt, Refusal):
        return dataclasses.replace(base, refusal=attempt, start=model)
    result = attempt
    base = dataclasses.replace(base, result=result)

    consistency = _consistency(result, usable)
    factor, noisy = _noise_scale(result)
    std = result.std * factor
    noted = [n for n in (noisy, _serial_note(result)) if n]
    for refusal in _fit_gates(result, consistency, std, max_condition=max_condition,
                              max_sigma=max_sigma, replaced=replaced_lvdts,
                              unmoved=unmoved):
        if refusal.gate not in force:
            return dataclasses.replace(base, consistency=consistency, refusal=refusal)
        forced.append(refusal.gate)
    if result.diagnostics.chi2 is None:
        noted.append(f"the {result.method} estimator provides no chi-square or per-sensor "
                     "tests: gates chi2 and sensor could not be applied (the sensor "
                     "agreement was)")
    flagged_glitches = consistency.flagged >= MIN_GLITCHES and loss == "linear"
    if flagged_glitches:
        noted.append(f"{consistency.flagged} samples disagree by more than 5 sigma "
                     "(glitches?); the default robust first pass would exclude them")
    excluded = result.diagnostics.excluded_indices or ()
    if loss != "linear" and excluded:
        noted.append(f"{len(excluded)} samples beyond 5 sigma were excluded by the robust "
                     "first pass (fit['excluded_indices'] lists them); the estimate is "
                     "plain maximum likelihood on the rest")
    if forced:
        noted.append("forced past the gate(s) " + ", ".join(forced) + " (force)")
    fit = result.fit_dict()
    fit["indices"] = "rows of the data file, 0-based"
    fit["consistency"] = consistency.to_dict()
    fit["data"] = {"samples_in_file": int(len(c)), "samples_usable": quality.samples,
                   "distinct_poses": quality.poses}
    if forced:
        fit["forced_gates"] = list(forced)
    return Decision(refusal=None, result=result, start=model, quality=quality,
                    consistency=consistency,
                    std={n: float(s) for n, s in zip(result.names, std)},
                    notes=tuple(notes + taken + noted),
                    warnings=tuple(quality.warnings) + tuple(taken + noted),
                    forced=tuple(forced), fit=fit)
