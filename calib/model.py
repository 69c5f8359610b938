"""The shoulder's kinematic and sensor model, with parameters named as in the paper.

A model is a flat, named parameter set (spec section 1) plus the fixed facts that
are not calibrated (A/D format, noise, rate, workspace). Names follow Nahvi,
Hollerbach and Hayward (1994) so a technician can read them next to the paper:

- ``d01..d04``: LVDT offsets, mm (eq. 3);
- ``S1..S4``: LVDT gains, mm/V (eq. 3);
- ``A1x A1y A1z .. A4x A4y A4z``: base spherical joints, mm (eq. 1);
- ``k1 k2 k3``: the end plate's triangle ``|B1|, |B2|, |B1 - B2|``, mm (section 3.1).

Under the blueprint assumptions (paper 4.1.2 a) ``A3 = -A2`` in x and y,
``A4x = -A1x`` and ``A3z = A4z = A4y = 0``: then only ``A1x A2x A2y`` are free and
the rest follows. A :class:`Parameterization` captures this as a linear map from
the fitted vector to the full one, so estimators differentiate once, in full.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Iterable, Mapping

import numpy as np

from .names import A_NAMES, GAINS, GROUPS, K_NAMES, OFFSETS, PARAMETER_NAMES

__all__ = [
    "OFFSETS", "GAINS", "A_NAMES", "K_NAMES", "PARAMETER_NAMES", "GROUPS", "TIES",
    "ModelError", "ShoulderModel", "Parameterization", "Geometry",
    "load_file", "load_string", "default_model", "parse_param_list",
]

_INDEX = {n: i for i, n in enumerate(PARAMETER_NAMES)}

#: Blueprint ties (paper 4.1.2 a): derived name -> (source name, factor).
#: ``None`` as source means the value is held at 0.
TIES: dict[str, tuple[str | None, float]] = {
    "A3x": ("A2x", -1.0),
    "A3y": ("A2y", -1.0),
    "A4x": ("A1x", -1.0),
    "A3z": (None, 0.0),
    "A4y": (None, 0.0),
    "A4z": (None, 0.0),
}


class ModelError(ValueError):
    """A model file or value that cannot be used; the message names the key."""


def parse_param_list(text: str | Iterable[str]) -> tuple[str, ...]:
    """Expand a comma-separated list of parameter names and groups, keeping order.

    Raises
    ------
    ValueError
        For an unknown name, naming it and listing what is accepted.
    """
    items = text.split(",") if isinstance(text, str) else list(text)
    out: list[str] = []
    for raw in items:
        item = raw.strip()
        if not item:
            continue
        names = GROUPS.get(item, (item,))
        for n in names:
            if n not in _INDEX:
                raise ValueError(
                    f"unknown parameter {item!r}: expected names from "
                    f"{', '.join(PARAMETER_NAMES)} or groups {', '.join(GROUPS)}")
            if n not in out:
                out.append(n)
    if not out:
        raise ValueError("empty parameter list")
    return tuple(out)


@dataclass(frozen=True)
class Geometry:
    """Arrays the kinematics needs, built once from a full parameter vector.

    ``A``: shape (4, 3), base joints; ``b1``, ``b2``: shape (3,), end-plate joints in
    the end-plate frame; ``k``: shape (3,), (k1, k2, k3). All mm. ``derived`` holds
    what the kinematics computes once per geometry (its leg map): the live path keeps
    one geometry for hours, and a fit makes a new one per parameter step.
    """

    A: np.ndarray
    b1: np.ndarray
    b2: np.ndarray
    k: np.ndarray
    derived: dict[str, np.ndarray] = field(default_factory=dict, compare=False, repr=False)


def _plate_points(k: np.ndarray, frame: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """End-plate points from the triangle (k1, k2, k3) placed by ``frame``.

    The canonical triangle has b1 on x and b2 in the x-y plane (y > 0); ``frame``
    (a fixed rotation found at load) turns it into the blueprint's end-plate frame,
    so that the identity orientation is the home pose.
    """
    k1, k2, k3 = (float(v) for v in k)
    x = (k1 * k1 + k2 * k2 - k3 * k3) / (2.0 * k1)
    y2 = k2 * k2 - x * x
    if y2 <= 0.0:
        raise ModelError(f"k1={k1:g}, k2={k2:g}, k3={k3:g} mm do not form a triangle")
    b1 = frame @ np.array([k1, 0.0, 0.0])
    b2 = frame @ np.array([x, math.sqrt(y2), 0.0])
    return b1, b2


def _frame_from_points(B1: np.ndarray, B2: np.ndarray) -> np.ndarray:
    ex = B1 / np.linalg.norm(B1)
    ez = np.cross(B1, B2)
    ez /= np.linalg.norm(ez)
    ey = np.cross(ez, ex)
    return np.column_stack([ex, ey, ez])


@dataclass(frozen=True)
class ShoulderModel:
    """A complete shoulder model: named parameters plus fixed A/D and workspace facts.

    Use :func:`load_file`, :func:`load_string` or :func:`default_model` to make one, and
    :meth:`with_values` to change parameters (ties are applied there).
    """

    values: Mapping[str, float]
    tied: bool = True
    plate_frame: np.ndarray = field(default_factory=lambda: np.eye(3))
    adc_bits: int = 12
    adc_range_V: tuple[float, float] = (-10.0, 10.0)
    noise_V_rms: float = 0.040
    rate_hz: float = 20.0
    tilt_max_deg: float = 45.0
    swivel_max_deg: float = 90.0
    leg_length_mm: tuple[float, float] = (59.5, 134.5)
    source: str = "<builtin>"

    # -- parameters -------------------------------------------------------------------
    def vector(self, names: Iterable[str] = PARAMETER_NAMES) -> np.ndarray:
        """Values of ``names`` as a float array, in that order."""
        return np.array([float(self.values[n]) for n in names])

    def full_vector(self) -> np.ndarray:
        """All parameters, shape (23,), in :data:`PARAMETER_NAMES` order."""
        return self.vector(PARAMETER_NAMES)

    def with_values(self, changes: Mapping[str, float]) -> "ShoulderModel":
        """A copy with ``changes`` applied and, if tied, the blueprint ties re-derived.

        A tied parameter named in ``changes`` is taken as given (the tie is broken for
        it); its source's change is not propagated to it.
        """
        for n, v in changes.items():
            if n not in _INDEX:
                raise ModelError(f"unknown parameter {n!r}")
            if not math.isfinite(float(v)):
                raise ModelError(f"parameter {n} = {v!r} is not a finite number")
        vals = dict(self.values)
        vals.update({n: float(v) for n, v in changes.items()})
        if self.tied:
            for derived, (src, factor) in TIES.items():
                if derived in changes:
                    continue
                if src is None:
                    continue
                if src in changes:
                    vals[derived] = factor * vals[src]
        return dataclasses.replace(self, values=vals)

    @property
    def gains(self) -> np.ndarray:
        """S1..S4, mm/V, shape (4,)."""
        return self.vector(GAINS)

    @property
    def offsets(self) -> np.ndarray:
        """d01..d04, mm, shape (4,)."""
        return self.vector(OFFSETS)

    @property
    def counts_max(self) -> int:
        return (1 << self.adc_bits) - 1

    @property
    def lsb_V(self) -> float:
        lo, hi = self.adc_range_V
        return (hi - lo) / (1 << self.adc_bits)

    @property
    def sigma_V(self) -> float:
        """One-sigma A/D noise in volts, quantisation (``lsb^2 / 12``) included."""
        return math.sqrt(self.noise_V_rms ** 2 + self.lsb_V ** 2 / 12.0)

    @property
    def noise_mm(self) -> np.ndarray:
        """One-sigma length noise per leg, mm: :attr:`sigma_V` times the gain."""
        noise: np.ndarray = self.gains * self.sigma_V
        return noise

    def geometry(self, full: np.ndarray | None = None) -> Geometry:
        """Kinematic arrays for this model, or for a full parameter vector ``full``."""
        p = self.full_vector() if full is None else np.asarray(full, dtype=float)
        A = p[8:20].reshape(4, 3).copy()
        k = p[20:23].copy()
        b1, b2 = _plate_points(k, self.plate_frame)
        return Geometry(A=A, b1=b1, b2=b2, k=k)

    def parameterization(self, names: Iterable[str]) -> "Parameterization":
        """The linear map from the values of ``names`` to the full parameter vector."""
        return Parameterization.build(self, tuple(names))

    def as_dict(self) -> dict[str, float]:
        """All parameters by name, in the paper's order (for JSON output)."""
        return {n: float(self.values[n]) for n in PARAMETER_NAMES}


@dataclass(frozen=True)
class Parameterization:
    """``full = base + T @ x`` for the fitted names ``names`` (ties included).

    ``T`` has shape (23, n); a derivative with respect to the full vector, shape
    (..., 23), becomes one with respect to ``x`` by ``@ T``.
    """

    names: tuple[str, ...]
    T: np.ndarray
    base: np.ndarray
    x0: np.ndarray

    @classmethod
    def build(cls, model: ShoulderModel, names: tuple[str, ...]) -> "Parameterization":
        if len(set(names)) != len(names):
            raise ValueError(f"parameter names repeat: {', '.join(names)}")
        for n in names:
            if n not in _INDEX:
                raise ValueError(f"unknown parameter {n!r}")
        full0 = model.full_vector()
        T = np.zeros((len(PARAMETER_NAMES), len(names)))
        for j, n in enumerate(names):
            T[_INDEX[n], j] = 1.0
        if model.tied:
            for derived, (src, factor) in TIES.items():
                if derived in names or src is None or src not in names:
                    continue
                T[_INDEX[derived], names.index(src)] = factor
        x0 = model.vector(names)
        base = full0 - T @ x0
        return cls(names=names, T=T, base=base, x0=x0)

    def full(self, x: np.ndarray) -> np.ndarray:
        """The full parameter vector, shape (23,), for fitted values ``x``."""
        out: np.ndarray = self.base + self.T @ np.asarray(x, dtype=float)
        return out

    def apply(self, model: ShoulderModel, x: np.ndarray) -> ShoulderModel:
        """``model`` with the fitted values ``x`` (and their ties) set."""
        full = self.full(x)
        return dataclasses.replace(
            model, values={n: float(v) for n, v in zip(PARAMETER_NAMES, full)})


# -- loading ------------------------------------------------------------------------

_SCHEMA: dict[str, dict[str, str]] = {
    "geometry": {"A1": "vec3", "A2": "vec3", "A3": "vec3", "A4": "vec3",
                 "B1": "vec3", "B2": "vec3", "symmetric": "bool"},
    "sensors": {"gain_mm_per_V": "vec4", "offset_mm": "vec4"},
    "adc": {"bits": "int", "range_V": "vec2", "noise_V_rms": "float"},
    "acquisition": {"rate_hz": "float"},
    "workspace": {"tilt_max_deg": "float", "swivel_max_deg": "float", "leg_length_mm": "vec2"},
}
_REQUIRED = {("geometry", k) for k in ("A1", "A2", "A3", "A4", "B1", "B2")} | {
    ("sensors", "gain_mm_per_V"), ("sensors", "offset_mm")}


def _check(where: str, key: str, kind: str, value: object) -> Any:
    """``value`` of ``key`` checked against ``kind`` (bool, int, float, vecN): typed
    by the check, hence ``Any`` to the caller."""
    def fail(expect: str) -> ModelError:
        return ModelError(f"{where}: key {key}: expected {expect}, got {value!r}")

    def num(v: object) -> float:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise fail("a finite number")
        return float(v)

    if kind == "bool":
        if not isinstance(value, bool):
            raise fail("true or false")
        return value
    if kind == "int":
        if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= 24:
            raise fail("an integer from 1 to 24")
        return value
    if kind == "float":
        v = num(value)
        if v <= 0:
            raise fail("a positive number")
        return v
    size = int(kind[3:])
    if not isinstance(value, list) or len(value) != size:
        raise fail(f"a list of {size} numbers")
    return [num(v) for v in value]


def load_string(text: str, source: str = "<string>") -> ShoulderModel:
    """Parse a model TOML (the format of ``reference-shoulder.toml``).

    Raises
    ------
    ModelError
        Naming the file and the key (and the TOML line for a syntax error).
    """
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ModelError(f"{source}: not valid TOML: {exc}") from None
    for table, body in doc.items():
        if table not in _SCHEMA:
            raise ModelError(f"{source}: unknown table [{table}] (expected one of "
                             f"{', '.join(_SCHEMA)})")
        if not isinstance(body, dict):
            raise ModelError(f"{source}: key {table}: expected a table")
        for key in body:
            if key not in _SCHEMA[table]:
                raise ModelError(f"{source}: unknown key {table}.{key} (expected one of "
                                 f"{', '.join(_SCHEMA[table])})")
    for table, key in sorted(_REQUIRED):
        if key not in doc.get(table, {}):
            raise ModelError(f"{source}: missing key {table}.{key}")
    val = {(t, k): _check(source, f"{t}.{k}", kind, doc[t][k])
           for t, keys in _SCHEMA.items() for k, kind in keys.items()
           if k in doc.get(t, {})}

    A = np.array([val[("geometry", f"A{i}")] for i in range(1, 5)], dtype=float)
    B1 = np.array(val[("geometry", "B1")], dtype=float)
    B2 = np.array(val[("geometry", "B2")], dtype=float)
    k = np.array([np.linalg.norm(B1), np.linalg.norm(B2), np.linalg.norm(B1 - B2)])
    if np.linalg.norm(np.cross(B1, B2)) < 1e-6 * k[0] * k[1]:
        raise ModelError(f"{source}: key geometry.B2: B1, B2 and O are colinear")
    if abs(A[0, 1]) > 1e-9 or abs(A[0, 2]) > 1e-9 or abs(A[1, 2]) > 1e-9:
        raise ModelError(f"{source}: key geometry.A1/A2: the frame (paper eq. 1) needs "
                         "A1y = A1z = A2z = 0")
    gains = val[("sensors", "gain_mm_per_V")]
    if any(g <= 0 for g in gains):
        raise ModelError(f"{source}: key sensors.gain_mm_per_V: gains must be positive")
    lo, hi = val.get(("adc", "range_V"), [-10.0, 10.0])
    if not lo < hi:
        raise ModelError(f"{source}: key adc.range_V: expected [low, high] with low < high")
    legs = val.get(("workspace", "leg_length_mm"), [59.5, 134.5])
    if not 0 < legs[0] < legs[1]:
        raise ModelError(f"{source}: key workspace.leg_length_mm: expected 0 < min < max")

    values: dict[str, float] = {}
    values.update(zip(OFFSETS, val[("sensors", "offset_mm")]))
    values.update(zip(GAINS, gains))
    values.update(zip(A_NAMES, A.ravel().tolist()))
    values.update(zip(K_NAMES, k.tolist()))
    blueprint = all(
        abs(values[d] - (f * values[s] if s else 0.0)) < 1e-9 for d, (s, f) in TIES.items())
    tied = val.get(("geometry", "symmetric"), blueprint)
    if tied and not blueprint:
        raise ModelError(f"{source}: key geometry.symmetric: true, but A3 != -A2 or "
                         "A4 != (-A1x, 0, 0)")
    return ShoulderModel(
        values=values,
        tied=bool(tied),
        plate_frame=_frame_from_points(B1, B2),
        adc_bits=val.get(("adc", "bits"), 12),
        adc_range_V=(float(lo), float(hi)),
        noise_V_rms=val.get(("adc", "noise_V_rms"), 0.040),
        rate_hz=val.get(("acquisition", "rate_hz"), 20.0),
        tilt_max_deg=val.get(("workspace", "tilt_max_deg"), 45.0),
        swivel_max_deg=val.get(("workspace", "swivel_max_deg"), 90.0),
        leg_length_mm=(float(legs[0]), float(legs[1])),
        source=source,
    )


def load_file(path: str | Path) -> ShoulderModel:
    """Read a model TOML file; errors name the file and the key."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ModelError(f"{p}: cannot read model file: {exc.strerror or exc}") from None
    return load_string(text, source=str(p))


def default_model() -> ShoulderModel:
    """The blueprint model shipped with the package (``reference-shoulder.toml``)."""
    text = resources.files("calib").joinpath("data/reference-shoulder.toml").read_text("utf-8")
    return load_string(text, source="reference-shoulder.toml")
