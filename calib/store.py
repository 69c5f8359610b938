"""Versioned calibrations on disk: immutable ``vNNNN.json`` files and an ``active`` pointer.

A calibration is evidence: which parameters were identified, from what data, how
well, by whom. So versions are never rewritten. Each write takes the next free
number and appears complete or not at all (:func:`calib.files.atomic_write`: a
temporary file, fsync'ed, then hard-linked to its final name, which fails if that
name exists: two writers can never take the same number). The ``active`` file names
the version the daemon applies; it is replaced atomically, so a reader sees the old
or the new pointer, never half of one. Rolling back is pointing ``active`` at an
older version. A failed calibration writes nothing, so it never replaces the
active one.

Integrity. Each version carries the SHA-256 of its own content (key ``sha256``, over
the canonical JSON of every other key), so an edit by hand or a truncation is
detected when the file is read, and a copy from another store too (see Identity); a
version or pointer that is a symbolic link, not a regular file, or a pointer that
names anything but a version file of this store is refused. Parsing is bounded
(:func:`parse_json`): a file of 200,000 nested brackets is refused like any damage. A refusal names the file and never echoes what it
holds (it may be a foreign file such as ``/etc/passwd``).

The hash is integrity, not authenticity: anyone who can write the store can write a
version with a recomputed hash, so only daqd's user and root can (the unit's
``StateDirectory``, mode 0750); the hash catches damage and edits by hand, not a forger.

Identity. Each store has one, created once (at its first write) in ``store-id``: a
random id, written atomically and never replaced, and every version it writes records
it in its hashed content (key ``store_id``). A version of another store (a copy from
another robot's, with a number that happens to fit) is refused naming both stores;
``daqctl calib import FILE`` (:meth:`CalibrationStore.import_version`) is the way to
bring one in on purpose: a new version of this store, with ``imported`` naming its
origin (store, version, hash). Versions written before store identities (no
``store_id``) keep their bytes and stay valid: ``store-id`` lists them with their
hashes when it is created, and a version without ``store_id`` that it does not list
(a copy made later) is refused the same way.

Versions from before content hashes (no ``sha256`` key) are refused like edited ones,
until :meth:`CalibrationStore.migrate_legacy` (``daqctl calib migrate``) has checked
each one (it parses, it is a valid record of every model parameter, and the caller's
check, e.g. the model's ranges, passes) and recorded the SHA-256 of its bytes in
``legacy.sha256`` beside it (``sha256sum`` format): the versions themselves stay
untouched, and an edit after the migration is refused as any other edit.

Proposals (issue 20). The daemon writes a correction it found in operating data as
an ordinary version with an ``auto`` key (its provenance), not active. Versions stay
immutable, so what is decided about them afterwards lives beside them in
``proposals``: the accept and reject decisions by version (when, by whom, why), one
JSON object with the store's id and its own SHA-256, replaced atomically under an
``flock`` on the directory, holding only versions still there. A version's standing
(:meth:`CalibrationStore.statuses`: active, proposed, rejected, superseded, inactive)
follows from the pointer, the versions' parents and parameter sets, and those
decisions; :meth:`CalibrationStore.accept` and :meth:`CalibrationStore.reject` take
open proposals only, and activating one is accepting it. A damaged or foreign
``proposals`` is refused naming it, like any other file here.

Permissions. Files are created with the process umask (0640 under the unit's
``UMask=0027``: readable by the group ``daqd``). Written by root into the daemon's
store (``sudo daqctl recalibrate``), a file gets the store directory's owner and
group, so the daemon can read it whatever root's umask.

Layout (``DIR`` = the daemon's state directory)::

    DIR/calibrations/v0001.json     one version (spec section 4 JSON, plus provenance)
    DIR/calibrations/v0002.json
    DIR/calibrations/active         "v0002.json"
    DIR/calibrations/legacy.sha256  "<sha256>  v0001.json" per migrated legacy version
    DIR/calibrations/store-id       {"store_id": ..., "earlier_versions": {...}, ...}
    DIR/calibrations/list.cache     what calib list shows of each verified version
    DIR/calibrations/proposals      {"store_id", "decisions": {"7": {...}}, "sha256"}
"""

from __future__ import annotations

import dataclasses
import fcntl
import getpass
import hashlib
import json
import math
import os
import re
import secrets
import socket
import stat
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import datetime, timezone
from importlib import resources
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Mapping, Sequence

from .files import atomic_write, sha256_file
from .model import GAINS, OFFSETS, PARAMETER_NAMES, ShoulderModel

__all__ = ["StoreError", "CalibrationRecord", "CalibrationStore", "Migration", "ACTIVE_NAME",
           "LEGACY_SUMS_NAME", "STORE_ID_NAME", "PROPOSALS_NAME", "STATUSES", "AutoProvenance",
           "content_sha256", "parse_json", "parse_version", "read_json", "row_ranges",
           "rows_from_ranges"]

ACTIVE_NAME = "active"
_VERSION_RE = re.compile(r"^v(\d{4,})\.json$")
#: Larger than any version (a covariance of 23 parameters and row ranges): a file
#: beyond this is not ours and is not read into memory.
MAX_VERSION_BYTES = 16 << 20
MAX_POINTER_BYTES = 64
#: A version nests 4 levels deep and writes numbers of at most ~25 characters: JSON
#: beyond these bounds is not a version, and is refused before it can cost a recursion
#: (200,000 nested brackets) or a quadratic integer parse (100,000 digits).
MAX_JSON_DEPTH = 32
MAX_NUMBER_CHARS = 64
#: The hashes of migrated legacy versions (see :meth:`CalibrationStore.migrate_legacy`).
LEGACY_SUMS_NAME = "legacy.sha256"
MAX_LEGACY_SUMS_BYTES = 1 << 20
_SUM_LINE_RE = re.compile(r"^([0-9a-f]{64})  (v\d{4,}\.json)$")
#: The store's identity (see the module docstring): one JSON object, never replaced.
STORE_ID_NAME = "store-id"
MAX_STORE_ID_BYTES = 4 << 20
_STORE_ID_RE = re.compile(r"^[0-9a-f]{32}$")
_IMPORT_HINT = "daqctl calib import FILE brings a version of another store in on purpose"
#: What ``calib list`` keeps of each verified version (see :meth:`CalibrationStore.summaries`).
LIST_CACHE_NAME = "list.cache"
_LIST_CACHE_MAGIC = b"shoulder-daq calibration list cache 3 "
MAX_LIST_CACHE_BYTES = 256 << 20
#: A proposal's ``auto`` provenance as :meth:`CalibrationStore.write` takes it: the
#: object, or a function of the version number that makes it.
AutoProvenance = Mapping[str, Any] | Callable[[int], Mapping[str, Any]]
#: The accept and reject decisions on proposals (see :meth:`CalibrationStore.decisions`):
#: one JSON object with its own sha256, replaced atomically.
PROPOSALS_NAME = "proposals"
MAX_PROPOSALS_BYTES = 4 << 20
MAX_REASON_CHARS = 1000
_DECISION_KEY_RE = re.compile(r"^[1-9][0-9]*$")
#: A version's standing (:meth:`CalibrationStore.statuses`).
STATUSES = ("active", "proposed", "rejected", "superseded", "inactive", "refused")
#: The built-in model's name as ``ShoulderModel.source`` gives it.
_BUILTIN_MODEL = "reference-shoulder.toml"


class StoreError(Exception):
    """A calibration store that cannot be read or written; the message names the file."""


def _version_name(version: int) -> str:
    return f"v{version:04d}.json"


def parse_version(text: str) -> int:
    """A version as a user writes it: ``2`` or ``v2`` (or ``v0002``).

    Raises
    ------
    ValueError
        Naming the text.
    """
    digits = text[1:] if text[:1] in ("v", "V") else text
    if not digits.isdigit() or int(digits) < 1:
        raise ValueError(f"expected a version such as 2 or v2, got {text!r}")
    return int(digits)


def content_sha256(doc: Mapping[str, Any]) -> str:
    """SHA-256 of a version's canonical JSON (sorted keys, no spaces), without ``sha256``."""
    body = {k: v for k, v in doc.items() if k != "sha256"}
    text = json.dumps(body, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def _hash_holds(doc: Mapping[str, Any]) -> bool:
    """Whether a JSON object's own ``sha256`` is :func:`content_sha256` of the rest (not
    when that cannot be computed: a NaN)."""
    try:
        return bool(content_sha256(doc) == doc["sha256"])
    except ValueError:
        return False


def row_ranges(rows: Iterable[int]) -> list[list[int]]:
    """Sorted rows as inclusive ``[first, last]`` runs: 6000 contiguous rows are one pair."""
    out: list[list[int]] = []
    for r in sorted(set(int(r) for r in rows)):
        if out and r == out[-1][1] + 1:
            out[-1][1] = r
        else:
            out.append([r, r])
    return out


def rows_from_ranges(ranges: Iterable[Sequence[int]]) -> list[int]:
    """The rows of :func:`row_ranges` runs, ascending."""
    return [r for a, b in ranges for r in range(int(a), int(b) + 1)]


@dataclass(frozen=True)
class CalibrationRecord:
    """One calibration version (spec section 4, with its provenance).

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
        How it was obtained and how well (``CalibResult.fit_dict()``: method, loss,
        samples, poses_used, residual_rms_mm, sigma_min, condition, chi2, consistency, ...).
    model_source, model_sha256 : str
        The model file the fit started from, and its SHA-256 ("" if unknown).
    data_source : str or None
        The raw-sample file(s) it was fitted on, as given.
    notes : tuple of str
        Things a reader should know (bench gains given with ``--gains``).
    previous : int or None
        The parent: the version that was active when this one was written.
    host, user, software_version : str
        Where, by whom (``root (sudo by alice)``) and with which shoulder-daq.
    covariance : list of list of float, or None
        Covariance of the identified parameters, in ``identified`` order (mm^2 ...).
    gains : dict of str to str
        Where each gain ``S1..S4``'s value came from: ``model``, ``bench`` (``--gains``),
        ``fit``; carried from the parent with the value when this fit neither fitted nor
        was given it (:meth:`gain_origin`).
    gain_versions : dict of str to int, or None
        The version whose ``--gains`` or fit set each ``bench`` or ``fit`` gain (``{"S3":
        1}`` in a v2 that kept v1's bench gain). None in versions written before the key:
        there a ``bench`` or ``fit`` gain was always set by the version itself.
    samples_used : dict or None
        ``{"count": N, "rows": [[first, last], ...]}``: the file rows (0-based, inclusive
        runs) the fit used; with ``"t0_ns"`` for an MCAP source (log time of row 0).
    data_files : tuple of dict
        ``{"file": path, "sha256": hex, "bytes": n}`` per data file read.
    session_id : str or None
        The recorded session, when ``--from`` named one.
    replaced_lvdt : int or None
        The LVDT replaced before this calibration (``--replaced N``).
    forced_gates : tuple of str
        Gates that refused and were overridden with ``--force``.
    store_id : str
        The store that wrote it ("" for a version from before store identities).
    imported : dict or None
        For a version brought in with ``calib import``: its origin, ``{"store_id",
        "version", "sha256", "created", "host", "user", "file"}`` of the original (and
        ``"auto"``, the original's, when another store's daemon proposed it).
    auto : dict or None
        Only in a version the daemon proposed from operating data (issue 20):
        ``{"source": "auto", "mode": "propose" | "activate", "verdict": the drift
        watch's, "evidence": calib.auto.Outcome.evidence(), "message": the one line}``.
        Such a version is written not active; its standing (proposed, rejected,
        superseded, ...) is :meth:`CalibrationStore.status`.
    sha256 : str
        The content hash (:func:`content_sha256`), checked on every read.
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
    host: str = ""
    user: str = ""
    software_version: str = ""
    model_sha256: str = ""
    covariance: list[list[float]] | None = None
    gains: dict[str, str] = field(default_factory=dict)
    samples_used: dict[str, Any] | None = None
    data_files: tuple[dict[str, Any], ...] = ()
    session_id: str | None = None
    replaced_lvdt: int | None = None
    forced_gates: tuple[str, ...] = ()
    store_id: str = ""
    imported: dict[str, Any] | None = None
    sha256: str = ""
    gain_versions: dict[str, int] | None = None
    auto: dict[str, Any] | None = None

    def body(self) -> dict[str, Any]:
        """The JSON object without its ``sha256``: what the hash covers (``gain_versions``
        only when the version has the key, so an older version's hash is unchanged)."""
        extra = {} if self.gain_versions is None else {"gain_versions": dict(self.gain_versions)}
        return {"version": self.version, "created": self.created,
                "parameters": dict(self.parameters), "std": dict(self.std),
                "identified": list(self.identified), "fit": self.fit,
                "model_source": self.model_source, "model_sha256": self.model_sha256,
                "data_source": self.data_source, "data_files": list(self.data_files),
                "session_id": self.session_id, "samples_used": self.samples_used,
                "notes": list(self.notes), "previous": self.previous,
                "host": self.host, "user": self.user,
                "software_version": self.software_version,
                "covariance": self.covariance, "gains": dict(self.gains),
                "replaced_lvdt": self.replaced_lvdt,
                "forced_gates": list(self.forced_gates), **extra,
                # only when there: a version from before them keeps its hash
                **({"store_id": self.store_id} if self.store_id else {}),
                **({"imported": dict(self.imported)} if self.imported else {}),
                **({"auto": dict(self.auto)} if self.auto is not None else {})}

    def gain_origin(self, gain: str) -> tuple[str, int | None]:
        """Where ``gain``'s value came from: (``model``, None), or (``bench`` | ``fit``,
        the version that set it). A version without ``gain_versions`` set its own."""
        source = self.gains.get(gain, "model")
        if source == "model":
            return source, None
        return source, (self.gain_versions or {}).get(gain, self.version)

    def gain_label(self, gain: str) -> str:
        """``bench, v1``, ``fit, v3`` or ``model``: :meth:`gain_origin` as printed."""
        source, version = self.gain_origin(gain)
        return source if version is None else f"{source}, v{version}"

    def to_dict(self) -> dict[str, Any]:
        """The spec section 4 JSON object, with provenance and ``sha256``."""
        doc = self.body()
        doc["sha256"] = self.sha256 or content_sha256(doc)
        return doc

    @property
    def method(self) -> str | None:
        return (self.fit or {}).get("method")

    @classmethod
    def from_dict(cls, doc: Any, source: str = "<record>") -> "CalibrationRecord":
        """Check and build a record from its JSON object (the hash is not checked here).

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

        def optional_int(key: str, low: int = 1, high: int | None = None) -> int | None:
            v = doc.get(key)
            if v is None:
                return None
            if (not isinstance(v, int) or isinstance(v, bool) or v < low
                    or (high is not None and v > high)):
                raise StoreError(f"{source}: key {key}: expected an integer"
                                 + (f" {low}..{high}" if high else "") + " or null")
            return v

        def strings(key: str) -> tuple[str, ...]:
            v = doc.get(key, [])
            if not isinstance(v, list) or not all(isinstance(n, str) for n in v):
                raise StoreError(f"{source}: key {key}: expected a list of strings")
            return tuple(v)

        version = need("version")
        if not isinstance(version, int) or isinstance(version, bool) or version < 1:
            raise StoreError(f"{source}: key version: expected a positive integer, "
                             f"got {version!r}")
        params = _named_numbers(need("parameters"), f"{source}: key parameters")
        std = _named_numbers(doc.get("std", {}), f"{source}: key std")
        need("identified")
        identified = strings("identified")
        for n in identified:
            if n not in params:
                raise StoreError(f"{source}: key identified: {n!r} is not in parameters")
        for n in std:
            if n not in identified:
                raise StoreError(f"{source}: key std: {n!r} is not an identified parameter")
        for key in ("fit", "samples_used", "imported"):
            if doc.get(key) is not None and not isinstance(doc[key], dict):
                raise StoreError(f"{source}: key {key}: expected an object or null")
        auto = doc.get("auto")
        if auto is not None and not _auto_shape(auto):
            raise StoreError(f"{source}: key auto: expected an object with source 'auto' "
                             "(mode, message strings; verdict, evidence objects)")
        for key in ("created", "model_source", "data_source", "host", "user",
                    "software_version", "model_sha256", "session_id", "sha256", "store_id"):
            if doc.get(key) is not None and not isinstance(doc[key], str):
                raise StoreError(f"{source}: key {key}: expected a string")
        cov = doc.get("covariance")
        if cov is not None:
            k = len(identified)
            if (not isinstance(cov, list) or len(cov) != k
                    or not all(isinstance(r, list) and len(r) == k for r in cov)
                    or not all(isinstance(x, (int, float)) and not isinstance(x, bool)
                               and math.isfinite(x) for r in cov for x in r)):
                raise StoreError(f"{source}: key covariance: expected a {k} x {k} matrix "
                                 "of finite numbers (identified order)")
        gains = doc.get("gains", {})
        if not isinstance(gains, dict) or not all(
                g in GAINS and s in ("model", "bench", "fit") for g, s in gains.items()):
            raise StoreError(f"{source}: key gains: expected S1..S4: model|bench|fit")
        set_in = doc.get("gain_versions")
        if set_in is not None and (not isinstance(set_in, dict) or not all(
                gains.get(g) in ("bench", "fit") and isinstance(v, int)
                and not isinstance(v, bool) and 1 <= v <= version
                for g, v in set_in.items())):
            raise StoreError(f"{source}: key gain_versions: expected S1..S4: version "
                             f"(1..{version}) for bench and fit gains only")
        files = doc.get("data_files", [])
        if not isinstance(files, list) or not all(isinstance(f, dict) for f in files):
            raise StoreError(f"{source}: key data_files: expected a list of objects")
        return cls(version=version, created=doc.get("created") or "", parameters=params,
                   std=std, identified=tuple(identified), fit=doc.get("fit"),
                   model_source=doc.get("model_source") or "",
                   data_source=doc.get("data_source"), notes=strings("notes"),
                   previous=optional_int("previous"), host=doc.get("host") or "",
                   user=doc.get("user") or "",
                   software_version=doc.get("software_version") or "",
                   model_sha256=doc.get("model_sha256") or "",
                   covariance=None if cov is None else [[float(x) for x in r] for r in cov],
                   gains=dict(gains), samples_used=doc.get("samples_used"),
                   data_files=tuple(files), session_id=doc.get("session_id"),
                   replaced_lvdt=optional_int("replaced_lvdt", 1, 4),
                   forced_gates=strings("forced_gates"), store_id=doc.get("store_id") or "",
                   imported=doc.get("imported"), sha256=doc.get("sha256") or "",
                   gain_versions=None if set_in is None else dict(set_in),
                   auto=None if auto is None else dict(auto))

    def to_model(self, base: ShoulderModel) -> ShoulderModel:
        """``base`` with this version's parameters applied (each taken as given).

        Raises
        ------
        ModelError
            When a value does not fit the model (naming the parameter).
        """
        return base.with_values(self.parameters)


def _auto_shape(auto: Any) -> bool:
    """Whether ``auto`` is a daemon's proposal provenance, checked loosely: what the
    commands print from it has the type they print."""
    return (isinstance(auto, dict) and auto.get("source") == "auto"
            and all(auto.get(k) is None or isinstance(auto[k], str) for k in ("mode", "message"))
            and all(auto.get(k) is None or isinstance(auto[k], dict)
                    for k in ("verdict", "evidence")))


def _decision_shape(e: Any) -> bool:
    return (isinstance(e, dict) and e.get("decision") in ("accepted", "rejected")
            and all(isinstance(e.get(k), str) for k in ("at", "by"))
            and isinstance(e.get("reason", ""), str) and len(e.get("reason", "")) <= MAX_REASON_CHARS)


def _gain_origins(version: int, parameters: Mapping[str, float], identified: list[str],
                  bench: set[str], parent: CalibrationRecord | None
                  ) -> tuple[dict[str, str], dict[str, int]]:
    """Each gain's source and the version that set it: fitted or given now (this
    ``version``), else the parent's origin while the value is the parent's, else the model."""
    gains: dict[str, str] = {}
    set_in: dict[str, int] = {}
    for g in GAINS:
        source, at = ("fit", version) if g in identified else (
            ("bench", version) if g in bench else ("model", None))
        if (source == "model" and parent is not None and g in parameters
                and parent.parameters.get(g) == float(parameters[g])):
            source, at = parent.gain_origin(g)
        gains[g] = source
        if at is not None:
            set_in[g] = at
    return gains, set_in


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


def _checked_legacy(doc: dict[str, Any], p: Path, version: int) -> CalibrationRecord:
    """A legacy version's record, checked as spec section 4 asks: a valid record, its
    number that of its name, every model parameter in ``parameters``."""
    try:
        rec = CalibrationRecord.from_dict(doc, source=str(p))
    except StoreError as exc:            # its message may quote the file: name the key only
        key = re.search(r"(missing key \w+|key \w+)", str(exc))
        raise StoreError(f"{p}: not a valid calibration record"
                         + (f" ({key.group(1)})" if key else "")) from None
    if rec.version != version:
        raise StoreError(f"{p}: key version: file says {rec.version}, its name says {version}")
    missing = [n for n in PARAMETER_NAMES if n not in rec.parameters]
    if missing:
        raise StoreError(f"{p}: key parameters: lacks {', '.join(missing)} (every model "
                         "parameter must be there)")
    return rec


def _bounded_number(kind: type[int] | type[float]) -> Callable[[str], int | float]:
    def parse(text: str) -> int | float:
        if len(text) > MAX_NUMBER_CHARS:
            raise ValueError(f"a number of {len(text)} characters (at most "
                             f"{MAX_NUMBER_CHARS} in a version)")
        return kind(text)
    return parse


_parse_int, _parse_float = _bounded_number(int), _bounded_number(float)


def _depth(doc: Any) -> int:
    """The nesting depth of parsed JSON, without recursion."""
    deepest, stack = 0, [(doc, 1)]
    while stack:
        node, d = stack.pop()
        if isinstance(node, (dict, list)):
            deepest = max(deepest, d)
            stack.extend((v, d + 1) for v in (node.values() if isinstance(node, dict)
                                               else node))
    return deepest


def parse_json(data: bytes, source: str | os.PathLike[str]) -> Any:
    """The JSON of a version file, parsed within bounds (the size is the reader's:
    :data:`MAX_VERSION_BYTES`; the nesting depth and the length of a number here).

    Raises
    ------
    StoreError
        One line naming ``source`` and what is wrong, never quoting the content:
        not UTF-8, not JSON, nested too deep, a number too long.
    """
    try:
        doc = json.loads(data.decode("utf-8"), parse_int=_parse_int,
                         parse_float=_parse_float)
    except UnicodeDecodeError:
        raise StoreError(f"{source}: not UTF-8 text (damaged?): refused") from None
    except json.JSONDecodeError as exc:
        raise StoreError(f"{source}: not valid JSON (truncated or damaged; {exc.msg} at "
                         f"line {exc.lineno} column {exc.colno}): refused") from None
    except RecursionError:
        raise StoreError(f"{source}: JSON nested deeper than a version can be "
                         f"({MAX_JSON_DEPTH} levels): refused") from None
    except ValueError as exc:                # a number beyond the bound
        raise StoreError(f"{source}: {exc}: not a calibration version: refused") from None
    if _depth(doc) > MAX_JSON_DEPTH:
        raise StoreError(f"{source}: JSON nested deeper than a version can be "
                         f"({MAX_JSON_DEPTH} levels): refused")
    return doc


def read_json(path: str | os.PathLike[str]) -> Any:
    """A version file's JSON, read and parsed within every bound (a regular file, not a
    link, a FIFO or a device; at most :data:`MAX_VERSION_BYTES`; :func:`parse_json`):
    for readers of version files outside the store, such as retention.

    Raises
    ------
    StoreError
        One line naming the file (FileNotFoundError when it is gone).
    """
    p = Path(path)
    return parse_json(_read_regular(p, MAX_VERSION_BYTES, "calibration version"), p)


def _read_regular(path: Path, limit: int, what: str) -> bytes:
    """The bytes of ``path`` if it is a regular file of at most ``limit`` bytes, opened
    without following a symbolic link; the error names the file, never its content."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | getattr(os, "O_CLOEXEC", 0)
                     | getattr(os, "O_NONBLOCK", 0))
    except FileNotFoundError:
        raise
    except OSError as exc:
        if os.path.islink(path):
            raise StoreError(f"{path}: is a symbolic link; a {what} must be a file of the "
                             "store itself: refused") from None
        raise StoreError(f"{path}: cannot read: {exc.strerror or exc}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise StoreError(f"{path}: not a regular file: refused")
        if st.st_size > limit:
            raise StoreError(f"{path}: {st.st_size} bytes, more than a {what} can be "
                             f"({limit}): refused")
        chunks = []
        while block := os.read(fd, limit + 1):
            chunks.append(block)
        return b"".join(chunks)
    finally:
        os.close(fd)


def _user() -> str:
    try:
        name = getpass.getuser()
    except (KeyError, OSError):
        name = str(os.geteuid())
    sudo = os.environ.get("SUDO_USER")
    return f"{name} (sudo by {sudo})" if sudo and sudo != name else name


def _software_version() -> str:
    from . import __version__
    return "shoulder-daq " + __version__


def _model_sha256(source: str) -> str:
    """The SHA-256 of the model file a fit started from ("" if it cannot be read)."""
    try:
        if source == _BUILTIN_MODEL and not Path(source).exists():
            data = resources.files("calib").joinpath(f"data/{_BUILTIN_MODEL}").read_bytes()
            return hashlib.sha256(data).hexdigest()
        return sha256_file(source) if source else ""
    except OSError:
        return ""


def _data_files(paths: Iterable[str | os.PathLike[str]]) -> list[dict[str, Any]]:
    out: list[dict[str, Any]] = []
    for p in paths:
        path = Path(p).resolve()
        try:
            out.append({"file": str(path), "sha256": sha256_file(path),
                        "bytes": path.stat().st_size})
        except OSError as exc:
            raise StoreError(f"{path}: cannot read the data file to record its SHA-256: "
                             f"{exc.strerror or exc}") from None
    return out


def _summary(rec: CalibrationRecord) -> list[Any]:
    """What :meth:`CalibrationStore.summaries` keeps of a verified version: a list (no
    key repeated 10,000 times in ``list.cache``), read back by :func:`_from_summary`."""
    fit = rec.fit or {}
    return [rec.version, rec.created, [rec.parameters.get(n) for n in OFFSETS],
            [rec.std.get(n) for n in OFFSETS], list(rec.identified), fit.get("method"),
            fit.get("loss"), fit.get("residual_rms_mm"), rec.data_source,
            [os.path.basename(str(f.get("file"))) for f in rec.data_files],
            rec.session_id, rec.previous,
            # what status needs: a proposal or not (and its mode)
            None if rec.auto is None else str(rec.auto.get("mode") or "")]


def _from_summary(s: list[Any]) -> CalibrationRecord:
    (version, created, values, stds, identified, method, loss, residual, source, files,
     session, previous, mode) = s
    fit = {"method": method, "loss": loss, "residual_rms_mm": residual}
    auto = None if mode is None else {"source": "auto", **({"mode": mode} if mode else {})}
    return CalibrationRecord(
        version=version, created=created,
        parameters={n: x for n, x in zip(OFFSETS, values) if x is not None},
        std={n: x for n, x in zip(OFFSETS, stds) if x is not None},
        identified=tuple(identified), fit=fit, data_source=source,
        data_files=tuple({"file": f} for f in files), session_id=session,
        previous=previous, auto=auto)


@dataclass(frozen=True)
class Migration:
    """What :meth:`CalibrationStore.migrate_legacy` did with one legacy version file:
    ``sha256`` of its bytes recorded, or ``error`` saying why it was refused."""

    version: int
    path: Path
    sha256: str = ""
    error: str = ""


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
    _identity: dict[str, Any] | None = field(default=None, init=False, repr=False,
                                             compare=False)

    def __post_init__(self) -> None:
        self.state_dir = Path(self.state_dir)
        self.dir = self.state_dir / "calibrations"

    def path(self, version: int) -> Path:
        """The file of ``version``."""
        return self.dir / _version_name(version)

    def summaries(self) -> dict[int, "CalibrationRecord | StoreError"]:
        """Every version for a listing, in order: a record, or why it is refused.

        A record here is a summary: ``parameters`` and ``std`` hold the offsets
        ``d01..d04`` only, ``fit`` its method, loss and residual, ``data_files`` the
        files' names, ``auto`` its source and mode, no hash or store id: what ``calib
        list`` shows and :meth:`statuses` judges; :meth:`get`
        gives a whole version. Each was verified as
        :meth:`get` does, now or earlier: ``list.cache`` keeps the summaries of the
        versions verified before, each under its file's inode, size, mtime and ctime
        (an edit changes the ctime, which no one sets by hand), and is itself checked
        against its own SHA-256; a version whose file changed, or that is new, is
        verified again. The cache is rewritten when the caller can write the store
        (daqd's user, root), else only read: 10,000 versions list in under a second
        instead of twenty (see docs/benchmarks.md). A refused version is never cached.
        """
        cached = self._read_list_cache()
        fresh: dict[str, list[Any]] = {}
        out: dict[int, CalibrationRecord | StoreError] = {}
        where = str(self.dir)
        for v in self.versions():
            name = _version_name(v)
            try:
                st = os.lstat(os.path.join(where, name))
            except FileNotFoundError:
                continue
            except OSError as exc:
                out[v] = StoreError(f"{self.path(v)}: cannot read: {exc.strerror or exc}")
                continue
            key = [st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns]
            hit = cached.get(name)
            if isinstance(hit, list) and len(hit) == 2 and hit[0] == key:
                try:
                    out[v] = _from_summary(hit[1])
                    fresh[name] = hit
                    continue
                except (TypeError, ValueError):   # not a summary: verify it again
                    pass
            try:
                rec = self.get(v)
            except StoreError as exc:
                out[v] = exc
                continue
            summary = _summary(rec)
            out[v] = _from_summary(summary)   # not the whole record: 10,000 of them
            fresh[name] = [key, summary]
        if len(fresh) != len(cached) or any(fresh[n] is not cached.get(n) for n in fresh):
            if os.access(self.dir, os.W_OK):
                self._write_list_cache(fresh)
        return out

    def _read_list_cache(self) -> dict[str, list[Any]]:
        """``list.cache`` as {file name: [stat key, summary]}; {} when it is absent,
        damaged (its SHA-256 fails) or of another store."""
        p = self.dir / LIST_CACHE_NAME
        try:
            data = _read_regular(p, MAX_LIST_CACHE_BYTES, "list cache")
        except (FileNotFoundError, StoreError):
            return {}
        head, _, body = data.partition(b"\n")
        if (not head.startswith(_LIST_CACHE_MAGIC) or head[len(_LIST_CACHE_MAGIC):].decode(
                "ascii", "replace") != hashlib.sha256(body).hexdigest()):
            return {}
        try:
            doc = json.loads(body)
        except (ValueError, RecursionError):
            return {}
        ident = self.identity()
        if (not isinstance(doc, dict) or not isinstance(doc.get("entries"), dict)
                or doc.get("store_id") != (ident["store_id"] if ident else None)):
            return {}
        entries: dict[str, list[Any]] = doc["entries"]
        return entries

    def _write_list_cache(self, entries: dict[str, list[Any]]) -> None:
        ident = self.identity()
        body = json.dumps({"store_id": ident["store_id"] if ident else None,
                           "entries": entries}, separators=(",", ":")).encode()
        try:
            atomic_write(self.dir / LIST_CACHE_NAME, _LIST_CACHE_MAGIC
                         + hashlib.sha256(body).hexdigest().encode() + b"\n" + body,
                         owner_from_dir=True)
        except OSError:
            pass                              # a cache: the next listing tries again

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
        """Read one version and check it against its content hash.

        Raises
        ------
        StoreError
            If it does not exist, is a symbolic link or not a regular file, is not
            valid JSON (truncated), has no or a wrong content hash (edited), or is not
            a valid record; the message names the file and never quotes its content.
        """
        p = self.path(version)
        try:
            data = _read_regular(p, MAX_VERSION_BYTES, "calibration version")
        except FileNotFoundError:
            have = self.versions()
            listed = f"versions: {', '.join(map(str, have))}" if have else "no versions yet"
            raise StoreError(f"{p}: no calibration version {version} ({listed})") from None
        doc = parse_json(data, p)
        if isinstance(doc, dict) and not isinstance(doc.get("sha256"), str):
            return self._get_legacy(p, version, data, doc)
        if not isinstance(doc, dict):
            raise StoreError(f"{p}: has no content hash (sha256): not a version this store "
                             "wrote, or edited: refused")
        if not _hash_holds(doc):
            raise StoreError(f"{p}: content does not match its sha256 (edited by hand or "
                             "damaged since it was written): refused")
        rec = CalibrationRecord.from_dict(doc, source=str(p))
        if rec.version != version:
            raise StoreError(f"{p}: key version: file says {rec.version}, its name says "
                             f"{version}")
        self._check_origin(p, rec)
        return rec

    def _check_origin(self, p: Path, rec: CalibrationRecord) -> None:
        """Refuse a version of another store: its ``store_id`` is not this store's, or
        it has none and is not one of the versions this store had before its id."""
        ident = self.identity()
        ours = ident["store_id"] if ident else None
        if rec.store_id:
            if rec.store_id != ours:
                raise StoreError(
                    f"{p}: a version of another calibration store (store {rec.store_id}, "
                    f"v{rec.version}; this store is {ours or 'one without versions of its own'}"
                    f"): refused ({_IMPORT_HINT})")
        elif ident is not None and ident["earlier_versions"].get(p.name) != rec.sha256:
            raise StoreError(
                f"{p}: a version without a store id that this store did not hold when it "
                f"got its id ({ours}, {self.dir / STORE_ID_NAME}): a copy from another "
                f"store: refused ({_IMPORT_HINT})")

    def identity(self, create: bool = False) -> dict[str, Any] | None:
        """This store's ``store-id``: ``{"store_id": 32 hex, "created", "host",
        "earlier_versions": {file name: sha256}}``; None when it has none yet, unless
        ``create``: then it is made now (atomically, never replaced: two writers
        making it at once end with the same one), listing the versions already there.

        Raises
        ------
        StoreError
            It cannot be read or written, or is not a store id (naming the file).
        """
        if self._identity is not None:
            return self._identity
        p = self.dir / STORE_ID_NAME
        try:
            data = _read_regular(p, MAX_STORE_ID_BYTES, "store id")
        except FileNotFoundError:
            if not create:
                return None
            self._make_id(p)
            data = _read_regular(p, MAX_STORE_ID_BYTES, "store id")
        doc = parse_json(data, p)
        earlier = doc.get("earlier_versions") if isinstance(doc, dict) else None
        if (not isinstance(doc, dict) or not isinstance(doc.get("store_id"), str)
                or not _STORE_ID_RE.match(doc["store_id"]) or not isinstance(earlier, dict)
                or not all(isinstance(v, str) for v in earlier.values())):
            raise StoreError(f"{p}: not a store id (expected store_id: 32 hex digits and "
                             "earlier_versions; damaged?): refused")
        self._identity = doc
        return doc

    def _make_id(self, p: Path) -> None:
        """Write ``store-id`` for a store that has none, listing the versions there now
        with their content hashes (those without one are covered by legacy.sha256)."""
        earlier: dict[str, str] = {}
        for v in self.versions():
            try:
                doc = parse_json(_read_regular(self.path(v), MAX_VERSION_BYTES,
                                               "calibration version"), self.path(v))
            except (StoreError, FileNotFoundError):
                continue                      # refused anyway when read
            if isinstance(doc, dict) and isinstance(doc.get("sha256"), str):
                earlier[self.path(v).name] = doc["sha256"]
        doc = {"store_id": secrets.token_hex(16),
               "created": datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
               "host": socket.gethostname(), "earlier_versions": earlier}
        try:
            atomic_write(p, json.dumps(doc, indent=1) + "\n", exclusive=True,
                         owner_from_dir=True)
        except FileExistsError:
            pass                              # another writer made it first: theirs
        except OSError as exc:
            raise StoreError(f"{p}: cannot write: {exc.strerror or exc}") from None

    def _get_legacy(self, p: Path, version: int, data: bytes, doc: dict[str, Any]
                    ) -> CalibrationRecord:
        """A version without its own hash: accepted only when its bytes match the hash
        :meth:`migrate_legacy` recorded for it."""
        recorded = self._legacy_sums().get(p.name)
        if recorded is None:
            raise StoreError(f"{p}: has no content hash (sha256): written before content "
                             "hashes, or not by this store: refused (daqctl calib migrate "
                             "checks such versions and records their hashes)")
        if hashlib.sha256(data).hexdigest() != recorded:
            raise StoreError(f"{p}: content does not match the sha256 recorded for it in "
                             f"{LEGACY_SUMS_NAME} (edited or damaged since it was migrated): "
                             "refused")
        rec = _checked_legacy(doc, p, version)
        return dataclasses.replace(rec, sha256=content_sha256(rec.body()))

    def _legacy_sums(self) -> dict[str, str]:
        """``legacy.sha256``: version file name -> SHA-256 of its bytes (empty if absent).

        Raises
        ------
        StoreError
            A line that is not ``<64 hex>  vNNNN.json`` (naming the line), or a file that
            is a link or too large.
        """
        p = self.dir / LEGACY_SUMS_NAME
        try:
            data = _read_regular(p, MAX_LEGACY_SUMS_BYTES, "hash list")
        except FileNotFoundError:
            return {}
        sums: dict[str, str] = {}
        for n, line in enumerate(data.decode("ascii", "replace").splitlines(), 1):
            m = _SUM_LINE_RE.match(line)
            if not m:
                raise StoreError(f"{p}: line {n}: expected '<sha256>  vNNNN.json' "
                                 "(damaged?): refused")
            sums[m.group(2)] = m.group(1)
        return sums

    def migrate_legacy(self, check: Callable[[CalibrationRecord], None] | None = None,
                       dry_run: bool = False) -> list[Migration]:
        """Check every version written before content hashes and record its hash.

        A legacy version (no ``sha256`` key) is accepted when it is valid JSON, a valid
        record whose ``version`` matches its name and whose ``parameters`` hold every
        model parameter (spec section 4), and ``check(record)`` raises no ValueError
        (e.g. :meth:`CalibrationRecord.to_model` with the daemon's model); then the
        SHA-256 of its bytes goes into ``legacy.sha256`` (replaced atomically; with
        ``dry_run`` nothing is written). A version already recorded is skipped; one
        whose bytes no longer match its recorded hash is refused, never re-recorded.

        Returns
        -------
        list of Migration
            One per legacy version looked at, in version order.

        Raises
        ------
        StoreError
            The store or ``legacy.sha256`` cannot be read, or the latter not written.
        """
        sums = self._legacy_sums()
        done: list[Migration] = []
        for v in self.versions():
            p = self.path(v)
            try:
                data = _read_regular(p, MAX_VERSION_BYTES, "calibration version")
                doc = parse_json(data, p)
            except FileNotFoundError:
                continue
            except StoreError as exc:            # a link, not a regular file, too large,
                done.append(Migration(v, p, error=str(exc).removeprefix(f"{p}: ")))
                continue                         # not JSON or beyond a version's bounds
            if not isinstance(doc, dict) or isinstance(doc.get("sha256"), str):
                continue                         # hashed by this store, or not a record
            digest = hashlib.sha256(data).hexdigest()
            if p.name in sums:
                if sums[p.name] != digest:
                    done.append(Migration(v, p, error=f"content does not match the sha256 "
                                          f"recorded in {LEGACY_SUMS_NAME} (edited since it "
                                          "was migrated): not recorded again"))
                continue
            try:
                rec = _checked_legacy(doc, p, v)
                if check is not None:
                    check(rec)
            except (StoreError, ValueError) as exc:
                done.append(Migration(v, p, error=str(exc).removeprefix(f"{p}: ")))
                continue
            sums[p.name] = digest
            done.append(Migration(v, p, sha256=digest))
        if not dry_run and any(m.sha256 for m in done):
            text = "".join(f"{h}  {name}\n" for name, h in sorted(sums.items()))
            try:
                atomic_write(self.dir / LEGACY_SUMS_NAME, text, owner_from_dir=True)
            except OSError as exc:
                raise StoreError(f"{self.dir / LEGACY_SUMS_NAME}: cannot write: "
                                 f"{exc.strerror or exc}") from None
        return done

    def active_version(self) -> int | None:
        """The version ``active`` points at, or None when there is no pointer.

        Raises
        ------
        StoreError
            If the pointer is a symbolic link, unreadable, or does not name a version
            file of this store (its content is never quoted).
        """
        p = self.dir / ACTIVE_NAME
        try:
            data = _read_regular(p, MAX_POINTER_BYTES, "pointer")
        except FileNotFoundError:
            return None
        try:
            text = data.decode("ascii").strip()
        except UnicodeDecodeError:
            text = ""
        m = _VERSION_RE.match(text)
        if not m:
            raise StoreError(f"{p}: does not name a version file of this store (such as "
                             "v0001.json): refused (repair it with daqctl calib activate "
                             "VERSION)")
        return int(m.group(1))

    def active(self) -> CalibrationRecord | None:
        """The active version, or None when nothing was ever activated.

        Raises
        ------
        StoreError
            If the pointer or the version it names cannot be read or is refused.
        """
        v = self.active_version()
        if v is None:
            return None
        try:
            return self.get(v)
        except StoreError as exc:
            raise StoreError(f"active calibration: {exc} (roll back with daqctl calib "
                             "activate VERSION)") from None

    def draft(self, **kwargs: Any) -> CalibrationRecord:
        """The record :meth:`write` would make now (same arguments), without writing it.

        Its version is the next free number, not reserved: a write in between takes it.

        Raises
        ------
        StoreError
            If the store cannot be read or the record is invalid.
        """
        kwargs.pop("activate", None)
        ident = self.identity()
        return self._record(self._next_version(), self.active_version(),
                            store_id=str(ident["store_id"]) if ident else "", **kwargs)

    def write(self, *, parameters: Mapping[str, float], std: Mapping[str, float],
              identified: Iterable[str], fit: Mapping[str, Any] | None = None,
              model_source: str = "", data_source: str | None = None,
              notes: Iterable[str] = (), covariance: Any = None,
              bench_gains: Iterable[str] = (), samples_used: Iterable[int] | None = None,
              t0_ns: int | None = None, data_files: Iterable[str | os.PathLike[str]] = (),
              session_id: str | None = None, replaced_lvdt: int | None = None,
              forced_gates: Iterable[str] = (), gains_from: CalibrationRecord | None = None,
              activate: bool = True, auto: "AutoProvenance | None" = None
              ) -> CalibrationRecord:
        """Write the next version (and by default make it active).

        The host, user, software version and the model file's SHA-256 are recorded
        here; ``data_files`` are hashed here.

        Parameters
        ----------
        covariance : array, shape (k, k), optional
            Of the ``identified`` parameters, in that order.
        bench_gains : names
            Gains given from the bench (``--gains``); the others came from the model
            or, if identified, from the fit.
        gains_from : CalibrationRecord, optional
            The version the fit started from: a gain neither identified nor given keeps
            its source there (``bench, v1`` stays so) while it keeps its value.
        samples_used : ints, optional
            The data file's rows (0-based) the fit used; ``t0_ns`` the log time of row 0
            (MCAP).
        auto : dict, or a function of the version number giving one, optional
            A proposal from operating data (the record's ``auto`` key); a function when
            it names its own number (``Outcome.message(version)``), which is known only
            as it is written. Needs ``activate=False``: :meth:`accept` activates it.

        Returns
        -------
        CalibrationRecord
            The record as written, with its version number.

        Raises
        ------
        StoreError
            If the directory cannot be written, a data file cannot be hashed, or the
            record is invalid.
        ValueError
            ``auto`` with ``activate=True``: a proposal is accepted, not written active.
        """
        if auto is not None and activate:
            raise ValueError("an auto version is written as a proposal (activate=False); "
                             "accept() makes it active")
        self._make_dir()
        store_id = self._own_id()
        previous = self.active_version()
        args = dict(parameters=parameters, std=std, identified=list(identified), fit=fit,
                    model_source=model_source, data_source=data_source, notes=list(notes),
                    covariance=covariance, bench_gains=list(bench_gains),
                    samples_used=None if samples_used is None else list(samples_used),
                    t0_ns=t0_ns, data_files=list(data_files), session_id=session_id,
                    replaced_lvdt=replaced_lvdt, forced_gates=list(forced_gates),
                    store_id=store_id, gains_from=gains_from, auto=auto)
        rec = self._publish_next(lambda version: self._record(version, previous, **args))
        if activate:
            self.activate(rec.version)
        return rec

    def _own_id(self) -> str:
        ident = self.identity(create=True)
        assert ident is not None
        return str(ident["store_id"])

    def _publish_next(self, make: Callable[[int], CalibrationRecord]) -> CalibrationRecord:
        """Write ``make(version)`` under the next free number (the next one again when
        another writer took it meanwhile)."""
        version = self._next_version()
        while True:
            rec = make(version)
            try:
                text = json.dumps(rec.to_dict(), indent=2, allow_nan=False) + "\n"
            except ValueError as exc:
                raise StoreError(f"{self.path(version)}: cannot write: {exc}") from None
            if self._publish(self.path(version), text.encode("utf-8")):
                return rec
            version = max(version, self._next_version() - 1) + 1

    def import_version(self, path: str | os.PathLike[str]) -> CalibrationRecord:
        """Bring a version of another store in on purpose (``daqctl calib import``): the
        file must be intact (its own ``sha256`` holds) and a valid record; it becomes
        the next version of this store, its parent the active one, with ``imported``
        naming its origin (store, version, hash, when, where, by whom, file). It is
        not made active.

        Raises
        ------
        StoreError
            The file cannot be read, is not an intact version, or is one of this store.
        """
        src = Path(path)
        try:
            doc = read_json(src)
        except FileNotFoundError:
            raise StoreError(f"{src}: no such file") from None
        if not isinstance(doc, dict) or not isinstance(doc.get("sha256"), str):
            raise StoreError(f"{src}: has no content hash (sha256): not a calibration "
                             "version: refused")
        if not _hash_holds(doc):
            raise StoreError(f"{src}: content does not match its sha256 (edited or damaged "
                             "since it was written): refused")
        theirs = CalibrationRecord.from_dict(doc, source=str(src))
        self._make_dir()
        ours = self._own_id()
        if theirs.store_id == ours:
            raise StoreError(f"{src}: v{theirs.version} is a version of this store already "
                             f"(store {ours}): nothing to import")
        origin = {"store_id": theirs.store_id or None, "version": theirs.version,
                  "sha256": theirs.sha256, "created": theirs.created, "host": theirs.host,
                  "user": theirs.user, "file": str(src.resolve()),
                  # another robot's proposal is no proposal here: its provenance only
                  **({"auto": theirs.auto} if theirs.auto is not None else {})}
        previous = self.active_version()
        now = datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")

        def make(version: int) -> CalibrationRecord:
            rec = dataclasses.replace(
                theirs, version=version, previous=previous, created=now,
                host=socket.gethostname(), user=_user(), software_version=_software_version(),
                store_id=ours, imported=origin, sha256="", auto=None,
                # its bench and fit gains came in with it: set by this version here
                gain_versions=None)
            return dataclasses.replace(rec, sha256=content_sha256(rec.body()))
        return self._publish_next(make)

    def _make_dir(self) -> None:
        """Create ``calibrations/``; as root in a state directory owned by another user,
        give it to that user (as :func:`atomic_write` does with the files)."""
        if self.dir.is_dir():
            return
        try:
            self.dir.mkdir(parents=True, exist_ok=True)
            if os.geteuid() == 0:
                st = os.stat(self.state_dir)
                if st.st_uid != 0:
                    os.chown(self.dir, st.st_uid, st.st_gid)
        except OSError as exc:
            raise StoreError(f"{self.dir}: cannot create: {exc.strerror or exc}") from None

    def _next_version(self) -> int:
        return (self.versions() or [0])[-1] + 1

    @staticmethod
    def _record(version: int, previous: int | None, *, parameters: Mapping[str, float],
                std: Mapping[str, float], identified: Iterable[str],
                fit: Mapping[str, Any] | None = None, model_source: str = "",
                data_source: str | None = None, notes: Iterable[str] = (),
                covariance: Any = None, bench_gains: Iterable[str] = (),
                samples_used: Iterable[int] | None = None, t0_ns: int | None = None,
                data_files: Iterable[str | os.PathLike[str]] = (),
                session_id: str | None = None, replaced_lvdt: int | None = None,
                forced_gates: Iterable[str] = (), store_id: str = "",
                gains_from: CalibrationRecord | None = None,
                auto: "AutoProvenance | None" = None) -> CalibrationRecord:
        identified = list(identified)
        gains, set_in = _gain_origins(version, parameters, identified, set(bench_gains),
                                      gains_from)
        used: dict[str, Any] | None = None
        if samples_used is not None:
            rows = list(samples_used)
            used = {"count": len(rows), "rows": row_ranges(rows)}
            if t0_ns is not None:
                used["t0_ns"] = int(t0_ns)
        cov = None if covariance is None else [[float(x) for x in row] for row in covariance]
        doc = {
            "version": version,
            "created": datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
            "parameters": {n: float(v) for n, v in parameters.items()},
            "std": {n: float(v) for n, v in std.items()},
            "identified": identified, "fit": None if fit is None else dict(fit),
            "model_source": model_source, "model_sha256": _model_sha256(model_source),
            "data_source": data_source, "data_files": _data_files(data_files),
            "session_id": session_id, "samples_used": used, "notes": list(notes),
            "previous": previous, "host": socket.gethostname(), "user": _user(),
            "software_version": _software_version(), "covariance": cov, "gains": gains,
            "gain_versions": set_in,
            "replaced_lvdt": replaced_lvdt, "forced_gates": list(forced_gates)}
        if store_id:
            doc["store_id"] = store_id
        if auto is not None:
            doc["auto"] = dict(auto(version) if callable(auto) else auto)
        rec = CalibrationRecord.from_dict(doc, source="new calibration")
        try:
            return dataclasses.replace(rec, sha256=content_sha256(rec.body()))
        except ValueError as exc:                 # a NaN or infinity in ``fit``
            raise StoreError(f"v{version}: cannot write: {exc}") from None

    def _publish(self, target: Path, data: bytes) -> bool:
        """Make ``target`` appear with ``data``, complete; False if the name is taken."""
        try:
            atomic_write(target, data, exclusive=True, owner_from_dir=True)
        except FileExistsError:
            return False
        except OSError as exc:                    # disk full, read-only, no hard links
            raise StoreError(f"{target}: cannot write: {exc.strerror or exc}") from None
        return True

    def activate(self, version: int, by: str | None = None) -> CalibrationRecord:
        """Point ``active`` at ``version`` (which must pass :meth:`get`): a rollback.

        Activating an open proposal is accepting it: the acceptance is recorded as by
        :meth:`accept` (``by``: who, default this process's user).

        Raises
        ------
        StoreError
            If the version does not exist or is refused, the pointer cannot be written,
            or (a proposal) the decisions cannot be read or written.
        """
        rec = self.get(version)
        try:
            self.active_version()
        except StoreError:                    # a damaged pointer: this repairs it, and no
            self._point(version)              # proposal is open under no active version
            return rec
        if rec.auto is None:
            self._point(version)
            return rec
        with self._decisions_locked():
            if self._standing(version)[0] == "proposed":
                self._accept_open(version, by)
            else:
                self._point(version)
        return rec

    def _point(self, version: int) -> None:
        try:
            atomic_write(self.dir / ACTIVE_NAME, _version_name(version) + "\n",
                         owner_from_dir=True)
        except OSError as exc:
            raise StoreError(f"{self.dir / ACTIVE_NAME}: cannot write: "
                             f"{exc.strerror or exc}") from None

    def rollback(self) -> tuple[CalibrationRecord, CalibrationRecord]:
        """Make the active version's parent active again (a new pointer; nothing deleted).

        Returns
        -------
        (the version that was active, the parent now active)

        Raises
        ------
        StoreError
            No active version, the active one has no parent (the first calibration),
            or the parent is refused.
        """
        current = self.active()
        if current is None:
            raise StoreError(f"{self.dir}: no active calibration to roll back from")
        if current.previous is None:
            raise StoreError(f"{self.path(current.version)}: v{current.version} has no parent "
                             "(it was the first calibration): nothing to roll back to "
                             "(daqctl calib activate VERSION picks any version)")
        return current, self.activate(current.previous)

    # -- proposals (issue 20) --------------------------------------------------------

    def statuses(self, summaries: Mapping[int, "CalibrationRecord | StoreError"] | None = None
                 ) -> dict[int, str]:
        """Every version's standing, in order (``summaries``: those of :meth:`summaries`,
        when the caller has them already):

        - ``active``: the pointer names it;
        - ``proposed``: an open proposal: an auto version (``auto``), not active, neither
          accepted nor rejected, whose parent is the active version, and the newest auto
          version on its parameter set with that parent (at most one open proposal per
          parameter set: a newer one supersedes it, whatever becomes of the newer one);
        - ``rejected``: an auto version rejected with :meth:`reject`;
        - ``superseded``: an auto version no longer open for another reason: a newer
          proposal on the same set, or the active version is no longer its parent;
        - ``inactive``: any other version (an accepted proposal rolled back included);
        - ``refused``: a version the store refuses (:meth:`get` says why).

        Raises
        ------
        StoreError
            The store, its pointer or (when it holds auto versions) its decisions
            (``calibrations/proposals``) cannot be read.
        """
        return {v: st for v, (st, _) in self._standings(summaries).items()}

    def status(self, version: int) -> str:
        """One version's standing (see :meth:`statuses`).

        Raises
        ------
        StoreError
            It does not exist or is refused (as :meth:`get`), or the store cannot be read.
        """
        rec = self.get(version)
        if rec.auto is None:                  # no decision to read: never a proposal
            return "active" if self.active_version() == version else "inactive"
        return self._standing(version)[0]

    def proposals(self) -> list[CalibrationRecord]:
        """The open proposals (standing ``proposed``), oldest first, each read whole.

        Raises
        ------
        StoreError
            As :meth:`statuses`, or an open proposal cannot be read.
        """
        return [self.get(v) for v, st in self.statuses().items() if st == "proposed"]

    def decisions(self) -> dict[int, dict[str, str]]:
        """The accept and reject decisions recorded in ``calibrations/proposals``, by
        version: ``{"decision": "accepted" | "rejected", "at": UTC ISO 8601, "by":
        user, "reason": text (a rejection's)}``; empty when none was made.

        Raises
        ------
        StoreError
            The file is damaged (its own sha256 fails), of another store, a link, too
            large, or not a decisions file (naming it).
        """
        p = self.dir / PROPOSALS_NAME
        try:
            data = _read_regular(p, MAX_PROPOSALS_BYTES, "proposals file")
        except FileNotFoundError:
            return {}
        doc = parse_json(data, p)
        what_to_do = ("it records accept and reject decisions only: move it aside, and "
                      "reject again what should stay rejected")
        if not isinstance(doc, dict) or not isinstance(doc.get("sha256"), str):
            raise StoreError(f"{p}: has no content hash (sha256): refused ({what_to_do})")
        if not _hash_holds(doc):
            raise StoreError(f"{p}: content does not match its sha256 (edited by hand or "
                             f"damaged): refused ({what_to_do})")
        ident = self.identity()
        theirs = doc.get("store_id")
        if theirs != (ident["store_id"] if ident else None):
            named = theirs if isinstance(theirs, str) and _STORE_ID_RE.match(theirs) else "?"
            raise StoreError(f"{p}: the decisions of another calibration store (store "
                             f"{named}): refused ({what_to_do})")
        entries = doc.get("decisions")
        if not isinstance(entries, dict) or not all(
                _DECISION_KEY_RE.match(k) and _decision_shape(e) for k, e in entries.items()):
            raise StoreError(f"{p}: not a decisions file (expected decisions: version: "
                             f"{{decision, at, by, reason}}): refused ({what_to_do})")
        return {int(k): dict(e) for k, e in entries.items()}

    def accept(self, version: int, by: str | None = None) -> CalibrationRecord:
        """Accept an open proposal: record it (``by``: who, default this process's
        user), then make it active. The pointer is written after the decision; if it
        cannot be, the decision is taken back.

        Raises
        ------
        StoreError
            One line naming the version, its standing and what to do, unless it is an
            open proposal (``daqctl calib activate N`` activates any version); or the
            store cannot be read or written.
        """
        rec = self.get(version)
        with self._decisions_locked():
            status, why = self._standing(version)
            if status != "proposed":
                if status == "active":
                    raise StoreError(f"{self.path(version)}: v{version} is the active "
                                     "calibration already: nothing to accept")
                raise StoreError(f"{self.path(version)}: v{version} is not an open "
                                 f"proposal ({why}): daqctl calib activate "
                                 f"{version} if you mean it")
            self._accept_open(version, by)
        return rec

    def reject(self, version: int, reason: str = "", by: str | None = None
               ) -> CalibrationRecord:
        """Reject an open proposal: record it with ``reason`` (at most
        :data:`MAX_REASON_CHARS` characters); the active version stays.

        Raises
        ------
        StoreError
            One line naming the version, its standing and what to do, unless it is an
            open proposal (the active version cannot be rejected: roll back); or the
            store cannot be read or written.
        """
        reason = " ".join(reason.split())
        if len(reason) > MAX_REASON_CHARS:
            raise StoreError(f"reason: {len(reason)} characters, more than a decision "
                             f"keeps ({MAX_REASON_CHARS})")
        rec = self.get(version)
        with self._decisions_locked():
            status, why = self._standing(version)
            if status == "active":
                raise StoreError(f"{self.path(version)}: v{version} is the active "
                                 "calibration: it cannot be rejected (daqctl calib rollback, "
                                 "or calib activate another version, first)")
            if status != "proposed":
                raise StoreError(f"{self.path(version)}: v{version} is not an open "
                                 f"proposal ({why}): nothing to reject")
            self._decide(version, "rejected", by, reason)
        return rec

    def _accept_open(self, version: int, by: str | None) -> None:
        """Record the acceptance of an open proposal, then point ``active`` at it (the
        caller holds the decisions' lock)."""
        self._decide(version, "accepted", by, "")
        try:
            self._point(version)
        except StoreError:
            self._undecide(version)
            raise

    def _standing(self, version: int) -> tuple[str, str]:
        try:
            return self._standings()[version]
        except KeyError:                       # gone since get(): as get() says it
            self.get(version)
            raise StoreError(f"{self.path(version)}: no calibration version {version}") \
                from None

    def _standings(self, summaries: Mapping[int, "CalibrationRecord | StoreError"] | None
                   = None) -> dict[int, tuple[str, str]]:
        """Each version's standing (:meth:`statuses`) and, in a phrase that starts with
        it, why (``superseded by v8, a newer proposal for d02``)."""
        records = self.summaries() if summaries is None else summaries
        active = self.active_version()
        autos = {v: r for v, r in records.items()
                 if isinstance(r, CalibrationRecord) and r.auto is not None}
        decided = self.decisions() if autos else {}
        newest: dict[tuple[int | None, frozenset[str]], int] = {}
        for v, a in autos.items():
            key = (a.previous, frozenset(a.identified))
            newest[key] = max(newest.get(key, v), v)
        now = "no version is active now" if active is None else f"v{active} is active now"
        out: dict[int, tuple[str, str]] = {}
        for v, r in records.items():
            d = decided.get(v, {})
            if isinstance(r, StoreError):
                out[v] = ("refused", f"refused: {r}")
            elif v == active:
                out[v] = ("active", "active")
            elif r.auto is None:
                out[v] = ("inactive", "inactive: an ordinary version, not a proposal")
            elif d.get("decision") == "rejected":
                out[v] = ("rejected", f"rejected by {d['by']} at {d['at']}"
                          + (f": {d['reason']}" if d.get("reason") else ""))
            elif d.get("decision") == "accepted":
                out[v] = ("inactive", f"inactive: accepted by {d['by']} at {d['at']}, "
                          "no longer active (rolled back)")
            elif r.previous != active:
                out[v] = ("superseded", "superseded: proposed against "
                          + (f"v{r.previous}" if r.previous else "no calibration")
                          + f", and {now}")
            elif newest[(r.previous, frozenset(r.identified))] != v:
                newer = newest[(r.previous, frozenset(r.identified))]
                out[v] = ("superseded", f"superseded by v{newer}, a newer proposal for "
                          f"{','.join(r.identified) or 'no parameter'}")
            else:
                out[v] = ("proposed", "proposed")
        return out

    @contextmanager
    def _decisions_locked(self) -> Iterator[None]:
        """One decision at a time (the daemon's auto accept and a person's reject): an
        exclusive ``flock`` on ``calibrations/`` itself, so there is no lock file."""
        try:
            fd = os.open(self.dir, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0)
                         | getattr(os, "O_CLOEXEC", 0))
        except OSError as exc:
            raise StoreError(f"{self.dir}: cannot open: {exc.strerror or exc}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            yield
        finally:
            os.close(fd)

    def _decide(self, version: int, decision: str, by: str | None, reason: str) -> None:
        entries = self.decisions()
        entry = {"decision": decision,
                 "at": datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
                 "by": by or _user()}
        if decision == "rejected":
            entry["reason"] = reason
        entries[version] = entry
        self._write_decisions(entries)

    def _undecide(self, version: int) -> None:
        entries = self.decisions()
        entries.pop(version, None)
        self._write_decisions(entries)

    def _write_decisions(self, entries: dict[int, dict[str, str]]) -> None:
        """``calibrations/proposals``, replaced atomically: the decisions of the versions
        still there (bounded by the versions), the store's id and its own sha256."""
        have = set(self.versions())
        ident = self.identity()
        doc: dict[str, Any] = {
            "store_id": ident["store_id"] if ident else None,
            "decisions": {str(v): e for v, e in sorted(entries.items()) if v in have}}
        doc["sha256"] = content_sha256(doc)
        p = self.dir / PROPOSALS_NAME
        try:
            atomic_write(p, json.dumps(doc, indent=1) + "\n", owner_from_dir=True)
        except OSError as exc:
            raise StoreError(f"{p}: cannot write: {exc.strerror or exc}") from None

