"""Versioned calibrations on disk: immutable ``vNNNN.json`` files and an ``active`` pointer.

A calibration is evidence: which parameters were identified, from what data, how
well. So versions are never rewritten. Each write takes the next free number and
appears complete or not at all (:func:`calib.files.atomic_write`: a temporary
file, fsync'ed, then hard-linked to its final name, which fails if that name
exists: two writers can never take the same number). The ``active`` file names
the version the daemon applies; it is replaced atomically (``os.replace``), so a
reader sees the old or the new pointer, never half of one. Rolling back is pointing ``active`` at an
older version. A failed calibration writes nothing, so it never replaces the
active one.

Layout (``DIR`` = the daemon's state directory)::

    DIR/calibrations/v0001.json     one version (spec section 4 JSON)
    DIR/calibrations/v0002.json
    DIR/calibrations/active         "v0002.json"
"""

from __future__ import annotations

import json
import math
import os
import re
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterable, Mapping

from .files import atomic_write
from .model import PARAMETER_NAMES, ShoulderModel

__all__ = ["StoreError", "CalibrationRecord", "CalibrationStore", "ACTIVE_NAME"]

ACTIVE_NAME = "active"
_VERSION_RE = re.compile(r"^v(\d{4,})\.json$")


class StoreError(Exception):
    """A calibration store that cannot be read or written; the message names the file."""


def _version_name(version: int) -> str:
    return f"v{version:04d}.json"


@dataclass(frozen=True)
class CalibrationRecord:
    """One calibration version (spec section 4).

    Attributes
    ----------
    version : int
        1, 2, ... in order of writing.
    created : str
        UTC time of writing, ISO 8601 (``2026-12-14T06:30:00Z``).
    parameters : dict of str to float
        Every model parameter (identified and fixed, gains ``S1..S4`` included), mm or mm/V.
    std : dict of str to float
        One-sigma standard deviations of the identified parameters.
    identified : tuple of str
        The parameters the fit identified, in its order.
    fit : dict or None
        How it was obtained (``CalibResult.fit_dict()``: method, samples, poses_used,
        residual_rms_mm, sigma_min, condition, iterations, status, ...).
    model_source : str
        The model file the fit started from.
    data_source : str or None
        The raw-sample file it was fitted on.
    notes : tuple of str
        Things a reader should know (bench gains given with ``--gains``).
    previous : int or None
        The version that was active when this one was written.
    """

    version: int
    created: str
    parameters: dict[str, float]
    std: dict[str, float]
    identified: tuple[str, ...]
    fit: dict[str, Any] | None = None
    model_source: str = ""
    data_source: str | None = None
    notes: tuple[str, ...] = ()
    previous: int | None = None

    def to_dict(self) -> dict[str, Any]:
        """The spec section 4 JSON object."""
        return {"version": self.version, "created": self.created,
                "parameters": dict(self.parameters), "std": dict(self.std),
                "identified": list(self.identified), "fit": self.fit,
                "model_source": self.model_source, "data_source": self.data_source,
                "notes": list(self.notes), "previous": self.previous}

    @classmethod
    def from_dict(cls, doc: Any, source: str = "<record>") -> "CalibrationRecord":
        """Check and build a record from its JSON object.

        Raises
        ------
        StoreError
            Naming ``source`` and the key that is missing or wrong.
        """
        if not isinstance(doc, dict):
            raise StoreError(f"{source}: expected a JSON object")

        def need(key: str) -> Any:
            if key not in doc:
                raise StoreError(f"{source}: missing key {key}")
            return doc[key]

        version = need("version")
        if not isinstance(version, int) or isinstance(version, bool) or version < 1:
            raise StoreError(f"{source}: key version: expected a positive integer, "
                             f"got {version!r}")
        params = _named_numbers(need("parameters"), f"{source}: key parameters")
        std = _named_numbers(doc.get("std", {}), f"{source}: key std")
        identified = need("identified")
        if not isinstance(identified, list) or not all(isinstance(n, str) for n in identified):
            raise StoreError(f"{source}: key identified: expected a list of names")
        for n in identified:
            if n not in params:
                raise StoreError(f"{source}: key identified: {n!r} is not in parameters")
        for n in std:
            if n not in identified:
                raise StoreError(f"{source}: key std: {n!r} is not an identified parameter")
        fit = doc.get("fit")
        if fit is not None and not isinstance(fit, dict):
            raise StoreError(f"{source}: key fit: expected an object or null")
        previous = doc.get("previous")
        if previous is not None and (not isinstance(previous, int) or isinstance(previous, bool)):
            raise StoreError(f"{source}: key previous: expected an integer or null")
        notes = doc.get("notes", [])
        if not isinstance(notes, list) or not all(isinstance(n, str) for n in notes):
            raise StoreError(f"{source}: key notes: expected a list of strings")
        for key in ("created", "model_source", "data_source"):
            if doc.get(key) is not None and not isinstance(doc[key], str):
                raise StoreError(f"{source}: key {key}: expected a string, got {doc[key]!r}")
        return cls(version=version, created=doc.get("created") or "", parameters=params,
                   std=std, identified=tuple(identified), fit=fit,
                   model_source=doc.get("model_source") or "",
                   data_source=doc.get("data_source"), notes=tuple(notes), previous=previous)

    def to_model(self, base: ShoulderModel) -> ShoulderModel:
        """``base`` with this version's parameters applied (each taken as given).

        Raises
        ------
        ModelError
            When a value does not fit the model (naming the parameter).
        """
        return base.with_values(self.parameters)


def _named_numbers(obj: Any, where: str) -> dict[str, float]:
    if not isinstance(obj, dict):
        raise StoreError(f"{where}: expected an object of name: number")
    out: dict[str, float] = {}
    for name, value in obj.items():
        if name not in PARAMETER_NAMES:
            raise StoreError(f"{where}: unknown parameter {name!r}")
        if (isinstance(value, bool) or not isinstance(value, (int, float))
                or not math.isfinite(value)):
            raise StoreError(f"{where}: {name} = {value!r} is not a finite number")
        out[name] = float(value)
    return out


@dataclass
class CalibrationStore:
    """The calibration versions under ``state_dir/calibrations``.

    Examples
    --------
    >>> store = CalibrationStore("/var/lib/daqd")           # doctest: +SKIP
    >>> rec = store.write(parameters=..., std=..., identified=..., fit=...)  # doctest: +SKIP
    >>> store.active().version == rec.version               # doctest: +SKIP
    True
    """

    state_dir: Path
    dir: Path = field(init=False)

    def __post_init__(self) -> None:
        self.state_dir = Path(self.state_dir)
        self.dir = self.state_dir / "calibrations"

    def path(self, version: int) -> Path:
        """The file of ``version``."""
        return self.dir / _version_name(version)

    def versions(self) -> list[int]:
        """Every version on disk, ascending (none when the directory does not exist)."""
        try:
            names = os.listdir(self.dir)
        except FileNotFoundError:
            return []
        except OSError as exc:
            raise StoreError(f"{self.dir}: cannot list: {exc.strerror or exc}") from None
        return sorted(int(m.group(1)) for m in map(_VERSION_RE.match, names) if m)

    def get(self, version: int) -> CalibrationRecord:
        """Read one version.

        Raises
        ------
        StoreError
            If it does not exist or is not a valid record (naming the file).
        """
        p = self.path(version)
        try:
            text = p.read_text(encoding="utf-8")
        except FileNotFoundError:
            have = self.versions()
            listed = f"versions: {', '.join(map(str, have))}" if have else "no versions yet"
            raise StoreError(f"{p}: no calibration version {version} ({listed})") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise StoreError(f"{p}: cannot read: {getattr(exc, 'strerror', None) or exc}") \
                from None
        try:
            doc = json.loads(text)
        except ValueError as exc:
            raise StoreError(f"{p}: not valid JSON: {exc}") from None
        rec = CalibrationRecord.from_dict(doc, source=str(p))
        if rec.version != version:
            raise StoreError(f"{p}: key version: file says {rec.version}, its name says "
                             f"{version}")
        return rec

    def active_version(self) -> int | None:
        """The version ``active`` points at, or None when there is no pointer.

        Raises
        ------
        StoreError
            If the pointer is unreadable or does not name a version file.
        """
        p = self.dir / ACTIVE_NAME
        try:
            text = p.read_text(encoding="utf-8").strip()
        except FileNotFoundError:
            return None
        except (OSError, UnicodeDecodeError) as exc:
            raise StoreError(f"{p}: cannot read: {getattr(exc, 'strerror', None) or exc}") \
                from None
        m = _VERSION_RE.match(text)
        if not m:
            raise StoreError(f"{p}: expected a version file name such as v0001.json, "
                             f"got {text[:40]!r} (repair it with daqctl calib activate "
                             "VERSION)")
        return int(m.group(1))

    def active(self) -> CalibrationRecord | None:
        """The active version, or None when nothing was ever activated.

        Raises
        ------
        StoreError
            If the pointer or the version it names cannot be read.
        """
        v = self.active_version()
        if v is None:
            return None
        try:
            return self.get(v)
        except StoreError as exc:
            raise StoreError(f"active calibration: {exc} (roll back with daqctl calib "
                             "activate VERSION)") from None

    def draft(self, *, parameters: Mapping[str, float], std: Mapping[str, float],
              identified: Iterable[str], fit: Mapping[str, Any] | None = None,
              model_source: str = "", data_source: str | None = None,
              notes: Iterable[str] = ()) -> CalibrationRecord:
        """The record :meth:`write` would make now, without writing it (a dry run).

        Its version is the next free number, not reserved: a write in between takes it.

        Raises
        ------
        StoreError
            If the store cannot be read or the record is invalid.
        """
        return self._record(self._next_version(), self.active_version(), parameters, std,
                            identified, fit, model_source, data_source, notes)

    def write(self, *, parameters: Mapping[str, float], std: Mapping[str, float],
              identified: Iterable[str], fit: Mapping[str, Any] | None = None,
              model_source: str = "", data_source: str | None = None,
              notes: Iterable[str] = (), activate: bool = True) -> CalibrationRecord:
        """Write the next version (and by default make it active).

        Returns
        -------
        CalibrationRecord
            The record as written, with its version number.

        Raises
        ------
        StoreError
            If the directory cannot be written or the record is invalid.
        """
        try:
            self.dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise StoreError(f"{self.dir}: cannot create: {exc.strerror or exc}") from None
        previous = self.active_version()
        identified, notes = list(identified), list(notes)
        version = self._next_version()
        while True:
            rec = self._record(version, previous, parameters, std, identified, fit,
                               model_source, data_source, notes)
            try:
                text = json.dumps(rec.to_dict(), indent=2, allow_nan=False) + "\n"
            except ValueError as exc:
                raise StoreError(f"{self.path(version)}: cannot write: {exc}") from None
            if self._publish(self.path(version), text.encode("utf-8")):
                break
            version = max(version, self._next_version() - 1) + 1
        if activate:
            self.activate(version)
        return rec

    def _next_version(self) -> int:
        return (self.versions() or [0])[-1] + 1

    @staticmethod
    def _record(version: int, previous: int | None, parameters: Mapping[str, float],
                std: Mapping[str, float], identified: Iterable[str],
                fit: Mapping[str, Any] | None, model_source: str, data_source: str | None,
                notes: Iterable[str]) -> CalibrationRecord:
        return CalibrationRecord.from_dict({
            "version": version,
            "created": datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
            "parameters": {n: float(v) for n, v in parameters.items()},
            "std": {n: float(v) for n, v in std.items()},
            "identified": list(identified), "fit": None if fit is None else dict(fit),
            "model_source": model_source, "data_source": data_source,
            "notes": list(notes), "previous": previous}, source="new calibration")

    def _publish(self, target: Path, data: bytes) -> bool:
        """Make ``target`` appear with ``data``, complete; False if the name is taken."""
        try:
            atomic_write(target, data, exclusive=True, owner_from_dir=True)
        except FileExistsError:
            return False
        except OSError as exc:                    # disk full, read-only, no hard links
            raise StoreError(f"{target}: cannot write: {exc.strerror or exc}") from None
        return True

    def activate(self, version: int) -> CalibrationRecord:
        """Point ``active`` at ``version`` (which must be a valid record): a rollback.

        Raises
        ------
        StoreError
            If the version does not exist or is invalid, or the pointer cannot be written.
        """
        rec = self.get(version)
        try:
            atomic_write(self.dir / ACTIVE_NAME, _version_name(version) + "\n",
                         owner_from_dir=True)
        except OSError as exc:
            raise StoreError(f"{self.dir / ACTIVE_NAME}: cannot write: "
                             f"{exc.strerror or exc}") from None
        return rec
