"""The shoulder and the guided calibration's next move as ``foxglove.SceneUpdate`` messages.

Pure functions from a :class:`calib.model.ShoulderModel` and live values to the JSON-ready
dicts of Foxglove's ``foxglove.SceneUpdate`` (encode with :func:`to_bytes`, or hand the
dict to ``SessionWriter.write_message``); the channel schema is Foxglove's own, as
``@foxglove/schemas`` publishes it (:data:`SCENE_UPDATE`, shipped in
``daq/data/foxglove.SceneUpdate.json``; ``tests/test_scene.py`` checks the file is the
published schema and every message here validates against it). Nothing here touches a
socket, a file or a thread: the bridge's and the recorder's batch threads call it, the
acquisition loop never does.

Frames and units. Every entity is in ``base`` or ``end_plate``, the two frames of the
``/shoulder/tf`` transform daqd publishes (:mod:`daq.payloads`: parent ``base``, child
``end_plate``, rotation only), and ``frame_locked``, so an end-plate entity turns with
the transform. Positions are in metres (Foxglove's unit; the model's mm times 1e-3).

``/shoulder/scene`` (:data:`SCENE_TOPIC`)

- :func:`shoulder_update`: the static entities, ``base`` (the base plate: its four
  attachment points A1..A4 and the centre O) in frame ``base`` and ``end_plate`` (the
  plate, B1 and B2, its axis) in frame ``end_plate``, with lifetime zero (Foxglove: kept
  until replaced or deleted). Send it once per viewer connection, at the start of each
  session part, and again when a new calibration comes into force (same ids: it
  replaces the old drawing).
- :func:`legs_update`: the four legs, one entity ``legs`` in frame ``base``: lines from
  A_i to the joint the forward kinematics puts at ``R @ b_j`` (eq. 2's leg vectors; one
  ``LINE_LIST``), each coloured by its LVDT's share of the consistency residual,
  ``residual_mm / noise_mm`` (the leg's weighted residual in units of its A/D noise;
  their squares add up to the squared closure residual ``e^2``, ``docs/ml.md``): green within
  ``calib.gates.MAX_DISAGREEMENT_SIGMA`` (2), amber beyond it, red beyond
  ``calib.gates.FLAG_SIGMA`` (5), the limits the agreement gate and the fit's flagged
  samples use. A text per leg: its number and measured length. **One SceneUpdate per
  sample drawn, decimated**: the wiring picks one sample of each period with
  :func:`due` from the batch it already has, at :data:`LIVE_LEGS_HZ` (5 Hz) in the live
  view and :data:`RECORDED_LEGS_HZ` (1 Hz) in sessions, and gives each a lifetime of
  three periods (:func:`legs_lifetime_s`), so legs of a stopped stream disappear instead
  of lying. A message is about 2.0 kB of JSON; beside today's five messages a sample at
  20 Hz (zstd chunks), a 30-minute session grows 1.06x with the legs at 1 Hz (1.15x at
  5 Hz; ``bench/bench_scene.py``, docs/benchmarks.md).

``/calibration/guide`` (:data:`GUIDE_TOPIC`), while a ``recalibrate --live`` job runs

- :func:`guide_view` turns the guide's state into a :class:`GuideView` (plain data,
  picklable: the worker process that owns the :class:`calib.guide.PoseGuide` can send
  it over its pipe): the advised cell is ``state.next_move``, the same
  :class:`calib.guide.Region` whose words go to ``/calibration/progress``'s ``next_move``,
  and the ghost's orientation is :meth:`PoseGuide.target_pose` of it, a reachable pose in
  that very cell.
- :func:`guide_target_update`: ``ghost`` (the end plate at the advised pose, translucent,
  with the advice's words) and ``arrow`` (from the tip of the plate's current axis to the
  ghost's), both in frame ``base``, lifetime zero; about 2.2 kB, sent with the legs (5 Hz
  live, 1 Hz recorded). Once the guide is done (no advice) it deletes both.
- :func:`guide_map_update`: ``cells`` (the guide's tilt x direction cells as patches on a
  hemisphere above the base, its radius 1.5 times the plate's, coloured from red,
  unvisited, to green, covered; the advised one outlined) and ``kept`` (the kept poses
  as points at the tip of their plate axis), frame ``base``, lifetime zero. The large one
  (18 kB, up to 240 kB with 1,200 kept poses): send it when the guide's state changes,
  at most every :data:`GUIDE_MAP_PERIOD_S` seconds. A capture session of a 300 s job
  with the legs at 1 Hz and both guide updates so is 1.42x today's.
- :func:`guide_clear`: the deletion of everything on the topic, when the job ends.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from calib import kinematics
from calib.gates import FLAG_SIGMA, MAX_DISAGREEMENT_SIGMA
from calib.guide import GuideState, PoseGuide
from calib.model import Geometry, ShoulderModel
from calib.sensors import lengths_from_counts

from .schemas import GUIDE_TOPIC, SCENE_TOPIC, SCENE_UPDATE, TOPICS, time_obj

__all__ = ["SCENE_TOPIC", "GUIDE_TOPIC", "BASE_FRAME", "PLATE_FRAME", "SCENE_UPDATE",
           "SCENE_CHANNEL", "GUIDE_CHANNEL", "LIVE_LEGS_HZ", "RECORDED_LEGS_HZ",
           "GUIDE_MAP_PERIOD_S", "LEG_LIMITS_SIGMA", "LEG_COLOURS", "legs_lifetime_s", "due",
           "leg_share_sigma", "leg_levels", "shoulder_update", "legs_update", "Patch",
           "GuideView", "guide_view", "guide_target_update", "guide_map_update",
           "guide_clear", "to_bytes"]

#: The frames of ``/shoulder/tf`` (parent, child).
BASE_FRAME = "base"
PLATE_FRAME = "end_plate"

SCENE_CHANNEL = TOPICS[SCENE_TOPIC]
GUIDE_CHANNEL = TOPICS[GUIDE_TOPIC]

#: Legs drawn per second in the live view, and in recorded sessions.
LIVE_LEGS_HZ = 5.0
RECORDED_LEGS_HZ = 1.0
#: The guide's map (cells and kept poses) at most this often.
GUIDE_MAP_PERIOD_S = 5.0
#: A leg's share of the residual (sigma): within the first green, beyond it amber,
#: beyond the second red.
LEG_LIMITS_SIGMA = (MAX_DISAGREEMENT_SIGMA, FLAG_SIGMA)
#: RGBA per level of :func:`leg_levels`.
LEG_COLOURS = ((0.20, 0.75, 0.30, 1.0), (1.00, 0.65, 0.00, 1.0), (0.90, 0.15, 0.10, 1.0))

_MM = 1e-3                      # mm -> m
_PLATE = (0.55, 0.60, 0.70, 0.9)
_JOINT = (0.95, 0.80, 0.20)
_GHOST = (0.25, 0.55, 1.00, 0.35)
_ARROW = (0.25, 0.55, 1.00, 1.0)
_KEPT = (0.10, 0.20, 0.90, 1.0)
_UNCOVERED = np.array([0.85, 0.25, 0.20])
_COVERED = np.array([0.20, 0.75, 0.30])
_IDENTITY = (0.0, 0.0, 0.0, 1.0)


def legs_lifetime_s(hz: float) -> float:
    """The legs' lifetime at ``hz`` updates a second: three periods."""
    return 3.0 / hz


def due(t_ns: Sequence[int] | np.ndarray, hz: float, last_ns: int | None) -> list[int]:
    """Indices of the samples of a batch (log times ``t_ns``, increasing) to draw at
    ``hz``: the first of each period of the clock (``t // period``) after the one of
    ``last_ns``, the last sample drawn (None: none yet). Periods of the clock, not a
    period after the last pick: the board's jitter cannot turn 5 Hz into 4."""
    period = int(round(1e9 / hz))
    slot = np.asarray(t_ns, dtype=np.int64) // period
    prev = np.concatenate([[-1 if last_ns is None else int(last_ns) // period], slot[:-1]])
    return np.flatnonzero(slot > np.maximum.accumulate(prev)).tolist()


def to_bytes(message: dict[str, Any]) -> bytes:
    """A message as compact UTF-8 JSON (what the session stores and the bridge sends)."""
    return json.dumps(message, separators=(",", ":"), allow_nan=False).encode()


# -- primitives ------------------------------------------------------------------------------

def _m(v: float) -> float:
    return round(float(v) * _MM, 6)              # a micrometre: far below what is drawn


def _point(p: Sequence[float] | np.ndarray) -> dict[str, float]:
    return {"x": _m(p[0]), "y": _m(p[1]), "z": _m(p[2])}


def _quat(q: Sequence[float] | np.ndarray) -> dict[str, float]:
    return {"x": float(q[0]), "y": float(q[1]), "z": float(q[2]), "w": float(q[3])}


def _pose(position: Sequence[float] | np.ndarray = (0.0, 0.0, 0.0),
          q: Sequence[float] | np.ndarray = _IDENTITY) -> dict[str, Any]:
    return {"position": _point(position), "orientation": _quat(q)}


def _colour(rgba: Sequence[float]) -> dict[str, float]:
    return {"r": float(rgba[0]), "g": float(rgba[1]), "b": float(rgba[2]), "a": float(rgba[3])}


def _duration(seconds: float) -> dict[str, int]:
    sec, nsec = divmod(int(round(seconds * 1e9)), 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


def _entity(id: str, frame: str, t_ns: int, primitives: dict[str, list[Any]], *,
            lifetime_s: float = 0.0, metadata: dict[str, str] | None = None
            ) -> dict[str, Any]:
    """A ``foxglove.SceneEntity`` with ``primitives`` by kind (``lines``: [...]; every
    field the schema requires, unused lists empty)."""
    e: dict[str, Any] = {
        "timestamp": time_obj(t_ns), "frame_id": frame, "id": id,
        "lifetime": _duration(lifetime_s), "frame_locked": True,
        "metadata": [{"key": k, "value": v} for k, v in (metadata or {}).items()]}
    kinds = ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models")
    assert set(primitives) <= set(kinds), primitives.keys()
    e.update({kind: primitives.get(kind, []) for kind in kinds})
    return e


def _update(entities: list[dict[str, Any]], deletions: list[dict[str, Any]] | None = None
            ) -> dict[str, Any]:
    return {"deletions": deletions or [], "entities": entities}


def _line(points: np.ndarray, rgba: Sequence[float], *, kind: int = 0, px: float = 3.0,
          q: Sequence[float] | np.ndarray = _IDENTITY) -> dict[str, Any]:
    """A line through ``points`` (mm; kind 0 strip, 1 loop, 2 segments), ``px`` pixels
    thick."""
    return {"type": kind, "pose": _pose(q=q), "thickness": px, "scale_invariant": True,
            "points": [_point(p) for p in points], "color": _colour(rgba), "colors": [],
            "indices": []}


def _sphere(centre: np.ndarray, diameter_mm: float, rgba: Sequence[float]) -> dict[str, Any]:
    d = _m(diameter_mm)
    return {"pose": _pose(centre), "size": {"x": d, "y": d, "z": d}, "color": _colour(rgba)}


def _text(at: np.ndarray, text: str, rgba: Sequence[float] = (1.0, 1.0, 1.0, 1.0),
          px: float = 14.0) -> dict[str, Any]:
    return {"pose": _pose(at), "billboard": True, "font_size": px, "scale_invariant": True,
            "color": _colour(rgba), "text": text}


def _radius_mm(geom: Geometry) -> float:
    """The hemisphere of the guide's drawing: 1.5 times the plate joints' distance from O."""
    return 1.5 * max(float(np.linalg.norm(geom.b1)), float(np.linalg.norm(geom.b2)))


def _plate(geom: Geometry, R: np.ndarray, rgba: Sequence[float], label: bool
           ) -> dict[str, list[Any]]:
    """The end plate turned by ``R`` (3, 3): a disc through B1 and B2 normal to the
    plate's axis (its frame's z), the joints, the post from O along the axis."""
    q = kinematics.to_quaternion(R[None])[0]
    b = np.stack([geom.b1, geom.b2])
    mid = b.mean(axis=0)
    axis_top = np.array([0.0, 0.0, max(float(mid[2]), 1.0) * 1.15])
    diameter = 1.2 * float(np.linalg.norm(geom.b1 - geom.b2))
    disc = {"pose": _pose(R @ np.array([0.0, 0.0, mid[2]]), q),
            "size": {"x": _m(diameter), "y": _m(diameter), "z": _m(3.0)},
            "bottom_scale": 1.0, "top_scale": 1.0, "color": _colour(rgba)}
    out: dict[str, list[Any]] = {
        "cylinders": [disc],
        "spheres": [_sphere(R @ p, 8.0, (*_JOINT, rgba[3])) for p in b],
        "lines": [_line(np.stack([np.zeros(3), axis_top]), rgba, q=q, px=4.0)]}
    if label:
        out["texts"] = [_text(R @ p + np.array([0.0, 0.0, 8.0]), f"B{j + 1}")
                        for j, p in enumerate(b)]
    return out


# -- /shoulder/scene ---------------------------------------------------------------------

def shoulder_update(model: ShoulderModel, t_ns: int, version: int | None = None
                    ) -> dict[str, Any]:
    """The static shoulder (``base`` and ``end_plate`` entities, lifetime zero) of the
    calibration in force, ``version`` (None: the blueprint)."""
    geom = model.geometry()
    A = geom.A
    around = A[np.argsort(np.arctan2(A[:, 1], A[:, 0]))]
    meta = {"calibration_version": "blueprint" if version is None else str(version)}
    base = _entity("base", BASE_FRAME, t_ns, {
        "lines": [_line(around, (0.6, 0.6, 0.6, 1.0), kind=1, px=2.0)],
        "spheres": [_sphere(a, 10.0, (*_JOINT, 1.0)) for a in A]
        + [_sphere(np.zeros(3), 6.0, (1.0, 1.0, 1.0, 1.0))],
        "texts": [_text(a + np.array([0.0, 0.0, -10.0]), f"A{i + 1}") for i, a in enumerate(A)]
        + [_text(np.array([0.0, 0.0, -10.0]), "O")]}, metadata=meta)
    plate = _entity("end_plate", PLATE_FRAME, t_ns, _plate(geom, np.eye(3), _PLATE, label=True),
                    metadata=meta)
    return _update([base, plate])


def leg_share_sigma(residual_mm: Sequence[float] | np.ndarray, model: ShoulderModel
                    ) -> np.ndarray:
    """Each LVDT's share of the consistency residual (4,): its predicted-minus-measured
    length over its one-sigma length noise (``model.noise_mm``)."""
    share: np.ndarray = np.asarray(residual_mm, dtype=float) / model.noise_mm
    return share


def leg_levels(share_sigma: Sequence[float] | np.ndarray) -> np.ndarray:
    """0 within ``LEG_LIMITS_SIGMA[0]``, 1 beyond it, 2 beyond ``LEG_LIMITS_SIGMA[1]``."""
    levels: np.ndarray = np.searchsorted(LEG_LIMITS_SIGMA,
                                         np.abs(np.asarray(share_sigma, dtype=float)),
                                         side="left")
    return levels


def legs_update(model: ShoulderModel, quaternion: Sequence[float], lengths_mm: Sequence[float],
                residual_mm: Sequence[float], t_ns: int, *, lifetime_s: float = 0.0
                ) -> dict[str, Any]:
    """The four legs of one sample (``legs`` entity, frame ``base``): the live values of
    :class:`daq.daemon.derive.Derived` (orientation ``quaternion`` x, y, z, w; measured
    ``lengths_mm``; ``residual_mm``), at its log time ``t_ns``."""
    geom = model.geometry()
    R = kinematics.from_quaternion(np.asarray(quaternion, dtype=float)[None])
    B = kinematics.leg_vectors(geom, R)[0][0][kinematics.LEG_JOINT]          # (4, 3)
    levels = leg_levels(leg_share_sigma(residual_mm, model))
    colours = [LEG_COLOURS[int(v)] for v in levels]
    ends = np.stack([geom.A, B], axis=1).reshape(8, 3)               # A1 B1 A2 B1 A3 B2 ...
    legs = _line(ends, colours[0], kind=2, px=4.0)
    legs["colors"] = [_colour(c) for c in colours for _ in range(2)]
    texts = [_text(0.5 * (geom.A[i] + B[i]), f"{i + 1}: {float(lengths_mm[i]):.1f} mm",
                   colours[i], px=12.0) for i in range(4)]
    return _update([_entity("legs", BASE_FRAME, t_ns, {"lines": [legs], "texts": texts},
                            lifetime_s=lifetime_s)])


# -- /calibration/guide ---------------------------------------------------------------------

@dataclass(frozen=True)
class Patch:
    """A tilt x direction cell of the guide's workspace (direction None: the upright
    cap) and how covered it is (0-1: the mean over its reachable swivel bands)."""

    tilt_deg: tuple[float, float]
    direction_deg: tuple[float, float] | None
    coverage: float
    advised: bool


@dataclass(frozen=True)
class GuideView:
    """What the guide's drawing shows: the advised cell (None once done) with its
    ``words`` and the ghost's orientation ``target`` (3, 3), the patches, and the kept
    poses' plate axes ``kept_axes`` (K, 3), unit vectors in the base frame."""

    cell: int | None
    words: str
    target: np.ndarray | None
    patches: tuple[Patch, ...]
    kept_axes: np.ndarray


def guide_view(guide: PoseGuide, state: GuideState, model: ShoulderModel) -> GuideView:
    """The drawing of ``state`` (``guide.state()``); ``model`` the estimate the guide
    works under, for the kept poses' orientations (forward kinematics of their counts)."""
    region = state.next_move
    cells, covered = guide.cell_coverage()
    by_patch: dict[tuple[Any, ...], list[float]] = {}
    for c, f in zip(cells.tolist(), covered.tolist()):
        r = guide.region(c)
        by_patch.setdefault((r.tilt_deg, r.direction_deg), []).append(f)
    advised = None if region is None else (region.tilt_deg, region.direction_deg)
    patches = tuple(Patch(k[0], k[1], float(np.mean(v)), k == advised)
                    for k, v in by_patch.items())
    counts = guide.kept_counts
    if len(counts):
        fk = kinematics.forward_kinematics(model.geometry(), lengths_from_counts(counts, model),
                                           weights=1.0 / model.noise_mm)
        axes = np.ascontiguousarray(fk.R[:, :, 2])
    else:
        axes = np.zeros((0, 3))
    return GuideView(cell=None if region is None else region.cell,
                     words="" if region is None else region.words,
                     target=None if region is None else guide.target_pose(region),
                     patches=patches, kept_axes=axes)


def _arrow(start: np.ndarray, end: np.ndarray, rgba: Sequence[float]) -> dict[str, Any]:
    """An arrow from ``start`` to ``end`` (mm); Foxglove's points along its pose's +x."""
    v = end - start
    length = float(np.linalg.norm(v))
    u = v / length
    w = 1.0 + float(u[0])
    q = (np.array([0.0, 0.0, 1.0, 0.0]) if w < 1e-9             # pointing along -x
         else np.array([0.0, -float(u[2]), float(u[1]), w]))        # (x cross u, 1 + x.u)
    q = q / np.linalg.norm(q)
    head = min(0.3 * length, 15.0)
    return {"pose": _pose(start, q), "shaft_length": _m(length - head),
            "shaft_diameter": _m(3.0), "head_length": _m(head), "head_diameter": _m(8.0),
            "color": _colour(rgba)}


def guide_target_update(model: ShoulderModel, view: GuideView,
                        quaternion: Sequence[float] | None, t_ns: int) -> dict[str, Any]:
    """``ghost`` and ``arrow`` for the plate's current orientation ``quaternion`` (None:
    no sample yet, no arrow); once the guide is done, their deletion."""
    if view.target is None:
        return _update([], [{"timestamp": time_obj(t_ns), "type": 0, "id": i}
                            for i in ("ghost", "arrow")])
    geom = model.geometry()
    r = _radius_mm(geom)
    tip = view.target[:, 2] * r
    ghost = _entity("ghost", BASE_FRAME, t_ns,
                    {**_plate(geom, view.target, _GHOST, label=False),
                     "texts": [_text(tip * 1.08, f"next: {view.words}", _ARROW, px=13.0)]},
                    metadata={"cell": str(view.cell)})
    entities = [ghost]
    if quaternion is not None:
        now = kinematics.from_quaternion(np.asarray(quaternion, dtype=float)[None])[0][:, 2] * r
        if np.linalg.norm(tip - now) > 1.0:
            entities.append(_entity("arrow", BASE_FRAME, t_ns,
                                    {"arrows": [_arrow(now, tip, _ARROW)]}))
    return _update(entities)


def _on_sphere(tilt_deg: np.ndarray, direction_deg: np.ndarray, r: float) -> np.ndarray:
    t, a = np.radians(tilt_deg), np.radians(direction_deg)
    xyz: np.ndarray = r * np.stack([np.sin(t) * np.cos(a), np.sin(t) * np.sin(a), np.cos(t)],
                                   axis=-1)
    return xyz


def _patch(p: Patch, r: float) -> tuple[dict[str, Any], np.ndarray]:
    """A patch as a triangle list on the hemisphere of radius ``r`` (a grid over tilt x
    direction, 0.5 deg in from the edges between patches) and its outline (mm)."""
    if p.direction_deg is None:                        # the upright cap: a full turn
        t0, t1, a0, width, na = 0.0, p.tilt_deg[1] - 0.5, 0.0, 360.0, 12
    else:
        t0, t1 = p.tilt_deg[0] + 0.5, p.tilt_deg[1] - 0.5
        a0 = p.direction_deg[0] + 0.5
        width, na = (p.direction_deg[1] - p.direction_deg[0]) % 360.0 - 1.0, 3
    nt = 2
    T, A = np.meshgrid(np.linspace(t0, t1, nt + 1), a0 + np.linspace(0.0, width, na + 1),
                       indexing="ij")
    pts = _on_sphere(T, A, r).reshape(-1, 3)
    idx: list[int] = []
    for i in range(nt):
        for j in range(na):
            k = i * (na + 1) + j
            idx += [k, k + na + 1, k + 1, k + 1, k + na + 1, k + na + 2]
    f = min(max(p.coverage, 0.0), 1.0)
    rgb = (1.0 - f) * _UNCOVERED + f * _COVERED
    tri = {"pose": _pose(), "points": [_point(q) for q in pts],
           "color": _colour((*rgb.tolist(), 0.45)), "colors": [], "indices": idx}
    grid = _on_sphere(T, A, r * 1.003)
    edge = (grid[-1] if p.direction_deg is None else
            np.concatenate([grid[0], grid[1:, -1], grid[-1, -2::-1], grid[-2:0:-1, 0]]))
    return tri, edge


def guide_map_update(model: ShoulderModel, view: GuideView, t_ns: int) -> dict[str, Any]:
    """``cells`` (the coverage patches, the advised one outlined) and ``kept`` (the kept
    poses at the tips of their plate axes)."""
    r = _radius_mm(model.geometry())
    tris, outline = [], []
    for p in view.patches:
        tri, edge = _patch(p, r)
        tris.append(tri)
        if p.advised:
            outline.append(_line(edge, _ARROW, kind=1, px=3.0))
    cells = _entity("cells", BASE_FRAME, t_ns, {"triangles": tris, "lines": outline})
    # to 0.1 mm: the largest message (1,200 poses), and a point 4 mm across
    tips = np.round(view.kept_axes * r * 1.01, 1)
    kept = _entity("kept", BASE_FRAME, t_ns, {"spheres": [_sphere(t, 4.0, _KEPT) for t in tips]},
                   metadata={"poses": str(len(tips))})
    return _update([cells, kept])


def guide_clear(t_ns: int) -> dict[str, Any]:
    """Delete everything on ``/calibration/guide`` (the job ended)."""
    return _update([], [{"timestamp": time_obj(t_ns), "type": 1, "id": ""}])
