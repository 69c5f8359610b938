"""LVDT read-out: A/D counts -> volts -> leg lengths (paper eq. 3), vectorised.

``V = range_lo + counts * (range_hi - range_lo) / 2**bits`` (the board's transfer
function, spec reference model) and ``d_i = S_i * V_i + d0_i`` (eq. 3).
"""

from __future__ import annotations

import numpy as np

from .model import ShoulderModel

__all__ = ["check_counts", "counts_to_volts", "volts_to_counts", "lengths_from_counts",
           "lengths_from_volts", "volts_from_lengths", "counts_from_lengths"]


def check_counts(counts: object, model: ShoulderModel) -> np.ndarray:
    """Raw counts as an (N, 4) int64 array, or a ``ValueError`` naming what is wrong.

    Every estimator checks its counts here: shape (N, 4) with N > 0, integers within
    the converter's range ``0..model.counts_max``.
    """
    c = np.asarray(counts)
    if c.ndim != 2 or c.shape[1] != 4:
        raise ValueError(f"counts: expected shape (N, 4), got {c.shape}")
    if c.shape[0] == 0:
        raise ValueError("counts: no samples")
    if not np.issubdtype(c.dtype, np.number) or np.issubdtype(c.dtype, np.complexfloating):
        raise ValueError(f"counts: expected integer A/D counts, got dtype {c.dtype}")
    if not np.all(np.isfinite(c)) or np.any(c != np.rint(c)):
        k, i = np.argwhere(~np.isfinite(c) | (c != np.rint(c)))[0]
        raise ValueError(f"counts: sample {k}, LVDT {i + 1}: {c[k, i]} is not an integer count")
    bad = (c < 0) | (c > model.counts_max)
    if bad.any():
        k, i = np.argwhere(bad)[0]
        raise ValueError(f"counts: sample {k}, LVDT {i + 1}: {c[k, i]} outside "
                         f"0..{model.counts_max}")
    return c.astype(np.int64)


def counts_to_volts(counts: np.ndarray, model: ShoulderModel) -> np.ndarray:
    """Raw counts, shape (..., 4), to volts (float)."""
    lo, _ = model.adc_range_V
    volts: np.ndarray = lo + np.asarray(counts, dtype=float) * model.lsb_V
    return volts


def volts_to_counts(volts: np.ndarray, model: ShoulderModel) -> np.ndarray:
    """Volts to the nearest A/D count, clipped to the converter's range (int64)."""
    lo, _ = model.adc_range_V
    c = np.rint((np.asarray(volts, dtype=float) - lo) / model.lsb_V)
    counts: np.ndarray = np.clip(c, 0, model.counts_max).astype(np.int64)
    return counts


def lengths_from_volts(volts: np.ndarray, model: ShoulderModel,
                       gains: np.ndarray | None = None,
                       offsets: np.ndarray | None = None) -> np.ndarray:
    """Eq. 3: ``d = S * V + d0``, mm; ``gains``/``offsets`` override the model's."""
    S = model.gains if gains is None else np.asarray(gains, dtype=float)
    d0 = model.offsets if offsets is None else np.asarray(offsets, dtype=float)
    out: np.ndarray = np.asarray(volts, dtype=float) * S + d0
    return out


def lengths_from_counts(counts: np.ndarray, model: ShoulderModel) -> np.ndarray:
    """Raw counts, shape (..., 4), to leg lengths in mm with the model's gains and offsets."""
    return lengths_from_volts(counts_to_volts(counts, model), model)


def volts_from_lengths(lengths: np.ndarray, model: ShoulderModel) -> np.ndarray:
    """The inverse of eq. 3: the voltage an LVDT reports for a leg length (mm)."""
    out: np.ndarray = (np.asarray(lengths, dtype=float) - model.offsets) / model.gains
    return out


def counts_from_lengths(lengths: np.ndarray, model: ShoulderModel) -> np.ndarray:
    """Noise-free counts for leg lengths (mm): eq. 3 inverted, then quantised."""
    return volts_to_counts(volts_from_lengths(lengths, model), model)
