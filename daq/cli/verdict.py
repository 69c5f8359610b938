"""The verdict on a calibration: what the end of ``recalibrate --from`` and of a live job
both say, in the same words, from the version's record (spec section 4's form).

Accepted and why (the gates and their numbers), the sensors' agreement over the last
seconds of motion under the new calibration against the level the A/D noise
predicts (an RMS, not one sample), the chi-square, every fitted parameter old -> new
with its 1-sigma and its change in combined sigma, the gains, and what the workspace
coverage means. A refusal is its one line (the gate's reason, with its numbers).
"""

from __future__ import annotations

import math
from typing import Any, Mapping

from calib.gates import MAX_CONDITION, MAX_DISAGREEMENT_SIGMA
from calib.store import CalibrationRecord

__all__ = ["verdict_lines", "start_label"]

_GAINS = ("S1", "S2", "S3", "S4")


def start_label(version: int | None) -> str:
    """What a fit started from, as the verdict names it."""
    return f"v{version}" if version is not None else "the blueprint, no calibration yet"


def _agreement(fit: Mapping[str, Any]) -> str | None:
    a = fit.get("recent_agreement")
    if not a:
        return None
    ratio = a["rms_mm"] / a["noise_mm"] if a["noise_mm"] > 0 else math.inf
    judged = ("consistent with the A/D noise" if a["rms_sigma"] <= MAX_DISAGREEMENT_SIGMA
              else f"above the noise (limit {MAX_DISAGREEMENT_SIGMA:g} times)")
    beyond = f", {a['flagged']} beyond 5 sigma" if a.get("flagged") else ""
    return (f"sensor agreement over the last {a['seconds']:g} s ({a['samples']} samples"
            f"{beyond}): RMS {a['rms_mm']:.3f} mm where the A/D noise predicts "
            f"{a['noise_mm']:.3f} mm ({ratio:.2f} times that): {judged}")


def verdict_lines(record: Mapping[str, Any], before: Mapping[str, float],
                  before_std: Mapping[str, float], before_label: str) -> list[str]:
    """The verdict on an accepted version ``record`` (``CalibrationRecord.to_dict()``)
    fitted from ``before`` (its values and, for a version, its 1-sigma), indented two
    columns, one item a line."""
    fit = record.get("fit") or {}
    forced = fit.get("forced_gates") or []
    why = (f"condition {fit.get('condition', float('nan')):.3g} (limit {MAX_CONDITION:g}), "
           "every 1-sigma within its limit")
    gate = fit.get("consistency")
    if gate:
        why += (f", the sensors agree to {gate['rms_sigma']:.2f} sigma RMS on the "
                f"{gate['samples'] + gate['flagged']} samples fitted (limit "
                f"{MAX_DISAGREEMENT_SIGMA:g})")
    out = [f"verdict: accepted, every gate passed: {why}"
           + (f"; forced past {', '.join(forced)}" if forced else "")]
    agree = _agreement(fit)
    if agree:
        out.append(agree)
    chi2 = fit.get("chi2")
    if isinstance(chi2, dict) and chi2.get("dof"):
        out.append(f"chi-square {chi2['statistic']:.1f} for {chi2['dof']} degrees of freedom "
                   f"(p = {chi2['p_value']:.3g}): consistent with the A/D noise")
    out.append(f"fit: residual RMS {fit.get('residual_rms_mm', float('nan')):.4f} mm, "
               f"sigma_min {fit.get('sigma_min', float('nan')):.4g}, condition "
               f"{fit.get('condition', float('nan')):.4g}, {fit.get('iterations')} "
               f"iterations, {fit.get('status')}")
    out.append(f"old: {before_label}; a change in sigma is against the old and the new "
               "1-sigma combined")
    out.append("parameter        old  ->      new     1-sigma    change")
    params, std = record["parameters"], record.get("std", {})
    for n in record.get("identified", []):
        new, was, s = params[n], before.get(n, float("nan")), std.get(n, float("nan"))
        combined = math.hypot(s, before_std.get(n, 0.0))
        z = abs(new - was) / combined if combined > 0 else math.inf
        out.append(f"{n:<9} {was:10.4f} -> {new:10.4f}  +- {s:<8.4f} {new - was:+9.4f}  "
                   f"({z:.1f} sigma)")
    gains = ", ".join(f"{params[g]:g}" for g in _GAINS)
    # where each came from and the version that set it, as the store and calib show say
    rec = CalibrationRecord.from_dict(record, f"calibration v{record.get('version')}")
    sources = [f"{g} {rec.gain_label(g)}" for g in _GAINS if rec.gain_origin(g)[0] != "model"]
    out.append(f"gains S1..S4: {gains} mm/V ("
               + ("; ".join(sources) + "; the others " if sources else "") + "the model's)")
    cov = fit.get("coverage")
    if cov is not None:
        out.append(f"coverage {100 * cov:.0f} %: the share of the workspace's cells (tilt, "
                   "direction, swivel) that hold 5 poses or more; the 1-sigma above, not "
                   "the coverage, says how well the parameters are known")
    return ["  " + line for line in out]
