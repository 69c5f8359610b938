"""The model's parameter names and groups (spec section 4), without numerics.

:mod:`calib.model` builds on them; modules that only name parameters (the gates,
``daqctl``'s options) import them from here without loading numpy.
"""

from __future__ import annotations

__all__ = ["OFFSETS", "GAINS", "A_NAMES", "K_NAMES", "PARAMETER_NAMES", "GROUPS"]

OFFSETS = ("d01", "d02", "d03", "d04")
GAINS = ("S1", "S2", "S3", "S4")
A_NAMES = tuple(f"A{i}{c}" for i in range(1, 5) for c in "xyz")
K_NAMES = ("k1", "k2", "k3")
PARAMETER_NAMES: tuple[str, ...] = OFFSETS + GAINS + A_NAMES + K_NAMES
#: Named groups accepted wherever a parameter list is (``--params offsets,geometry``).
GROUPS: dict[str, tuple[str, ...]] = {
    "offsets": OFFSETS,
    "geometry": ("A1x", "A2x", "A2y"),
    "gains": GAINS,
    "k": K_NAMES,
}

