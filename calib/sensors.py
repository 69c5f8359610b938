"""LVDT read-out: A/D counts -> volts -> leg lengths (paper eq. 3), vectorised.

``V = range_lo + counts * (range_hi - range_lo) / 2**bits`` (the board's transfer
function, spec reference model) and ``d_i = S_i * V_i + d0_i`` (eq. 3).
"""

from __future__ import annotations

import numpy as np

from .model import ShoulderModel

__all__ = ["counts_to_volts", "volts_to_counts", "lengths_from_counts",
           "lengths_from_volts", "volts_from_lengths", "counts_from_lengths"]


def counts_to_volts(counts: np.ndarray, model: ShoulderModel) -> np.ndarray:
    """Raw counts, shape (..., 4), to volts (float)."""
    lo, _ = model.adc_range_V
    return lo + np.asarray(counts, dtype=float) * model.lsb_V


def volts_to_counts(volts: np.ndarray, model: ShoulderModel) -> np.ndarray:
    """Volts to the nearest A/D count, clipped to the converter's range (int64)."""
    lo, _ = model.adc_range_V
    c = np.rint((np.asarray(volts, dtype=float) - lo) / model.lsb_V)
    return np.clip(c, 0, model.counts_max).astype(np.int64)


def lengths_from_volts(volts: np.ndarray, model: ShoulderModel,
                       gains: np.ndarray | None = None,
                       offsets: np.ndarray | None = None) -> np.ndarray:
    """Eq. 3: ``d = S * V + d0``, mm; ``gains``/``offsets`` override the model's."""
    S = model.gains if gains is None else np.asarray(gains, dtype=float)
    d0 = model.offsets if offsets is None else np.asarray(offsets, dtype=float)
    return np.asarray(volts, dtype=float) * S + d0


def lengths_from_counts(counts: np.ndarray, model: ShoulderModel) -> np.ndarray:
    """Raw counts, shape (..., 4), to leg lengths in mm with the model's gains and offsets."""
    return lengths_from_volts(counts_to_volts(counts, model), model)


def volts_from_lengths(lengths: np.ndarray, model: ShoulderModel) -> np.ndarray:
    """The inverse of eq. 3: the voltage an LVDT reports for a leg length (mm)."""
    return (np.asarray(lengths, dtype=float) - model.offsets) / model.gains


def counts_from_lengths(lengths: np.ndarray, model: ShoulderModel) -> np.ndarray:
    """Noise-free counts for leg lengths (mm): eq. 3 inverted, then quantised."""
    return volts_to_counts(volts_from_lengths(lengths, model), model)
