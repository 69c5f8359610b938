"""JSON schemas of the session channels, inline (no ``$ref``), as Foxglove reads them.

Every channel of a session is ``json`` messages with a ``jsonschema`` schema stored
in the file, so a viewer or a script needs nothing but the file. Two schemas are
Foxglove's well-known ones, with their exact names and field names, so that the 3D
panel moves the end plate (``foxglove.FrameTransform``) and the Log panel lists
events (``foxglove.Log``). Times inside messages are ``{"sec", "nsec"}`` objects;
the MCAP log time of every message is the sample's acquisition time (ns since the
Unix epoch), spec section 3.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from importlib import resources
from typing import Any

__all__ = ["PROFILE", "Channel", "CHANNELS", "ON_DEMAND_CHANNELS", "SCENE_UPDATE", "SCENE_TOPIC", "GUIDE_TOPIC", "JOB_FINAL_STATES", "TOPICS", "RAW_TOPIC", "LOG_LEVELS",
           "schema_bytes", "time_obj", "iso_time"]

#: MCAP header profile of daqd's session files (not a registered ROS profile).
PROFILE = "shoulder-daq"

#: MCAP topic of the raw samples (spec section 3).
RAW_TOPIC = "/lvdt/raw"
#: Largest valid 12-bit count in a raw sample (spec sections 2 and 3), for daq's files.
COUNTS_MAX = 4095

_TIME = {
    "type": "object",
    "title": "time",
    "properties": {"sec": {"type": "integer", "minimum": 0},
                   "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}},
    "required": ["sec", "nsec"],
}
_VEC3 = {"type": "object",
         "properties": {k: {"type": "number"} for k in "xyz"},
         "required": list("xyz")}
_QUAT = {"type": "object",
         "properties": {k: {"type": "number"} for k in "xyzw"},
         "required": list("xyzw")}


def _array(items: dict[str, Any], n: int) -> dict[str, Any]:
    return {"type": "array", "items": items, "minItems": n, "maxItems": n}


_SEQ = {"type": "integer", "minimum": 0,
        "description": "the board's sample counter (wraps: 65536 serial, 256 CAN)"}

RAW = {
    "title": "daq.LvdtRaw",
    "description": "One A/D sample of the four LVDTs as the board sent it (spec section 3).",
    "type": "object",
    "properties": {
        "seq": _SEQ,
        "counts": _array({"type": "integer", "minimum": 0, "maximum": COUNTS_MAX}, 4),
        "status": {"type": "integer", "minimum": 0, "maximum": 255,
                   "description": "bit i-1 set: channel i reports a fault"},
        "gap": {"type": "integer", "minimum": 0,
                "description": "samples missing just before this one"},
        "arrival": dict(_TIME, description="when the daemon read it (absent from simulated "
                                           "files); the log time is the board's sample "
                                           "instant, estimated from seq and the arrivals "
                                           "(drivers/clock.py)"),
    },
    "required": ["seq", "counts", "status", "gap"],
    "additionalProperties": False,
}

LENGTH = {
    "title": "daq.LvdtLength",
    "description": "Leg lengths d1..d4 in mm from the counts, eq. 3, active calibration.",
    "type": "object",
    "properties": {"seq": _SEQ, "lengths_mm": _array({"type": "number"}, 4)},
    "required": ["seq", "lengths_mm"],
    "additionalProperties": False,
}

ORIENTATION = {
    "title": "daq.ShoulderOrientation",
    "description": "End-plate orientation from the four lengths (forward kinematics).",
    "type": "object",
    "properties": {
        "seq": _SEQ,
        "quaternion": _QUAT,
        "zyz_deg": {"type": "object",
                    "properties": {k: {"type": "number"} for k in ("alpha", "beta", "gamma")},
                    "required": ["alpha", "beta", "gamma"]},
        "converged": {"type": "boolean"},
    },
    "required": ["seq", "quaternion", "zyz_deg", "converged"],
    "additionalProperties": False,
}

CONSISTENCY = {
    "title": "daq.Consistency",
    "description": "How far the redundant sensor disagrees with the other three (mm): the "
                   "weighted RMS misfit and each leg's predicted-minus-measured length.",
    "type": "object",
    "properties": {
        "seq": _SEQ,
        "consistency_mm": {"type": "number", "minimum": 0},
        "residual_mm": _array({"type": "number"}, 4),
        "calibration_version": {"type": ["integer", "null"],
                                "description": "null: the blueprint model, no calibration"},
    },
    "required": ["seq", "consistency_mm", "residual_mm", "calibration_version"],
    "additionalProperties": False,
}

FRAME_TRANSFORM = {
    "title": "foxglove.FrameTransform",
    "description": "A transform between two reference frames in 3D space",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "parent_frame_id": {"type": "string"},
        "child_frame_id": {"type": "string"},
        "translation": _VEC3,
        "rotation": _QUAT,
    },
    "required": ["timestamp", "parent_frame_id", "child_frame_id", "translation", "rotation"],
}

#: foxglove.Log levels by name.
LOG_LEVELS = {"unknown": 0, "debug": 1, "info": 2, "warning": 3, "error": 4, "fatal": 5}

LOG = {
    "title": "foxglove.Log",
    "description": "A log message",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "level": {"type": "integer", "enum": sorted(LOG_LEVELS.values()),
                  "description": "0 unknown, 1 debug, 2 info, 3 warning, 4 error, 5 fatal"},
        "message": {"type": "string"},
        "name": {"type": "string"},
        "file": {"type": "string"},
        "line": {"type": "integer", "minimum": 0},
    },
    "required": ["timestamp", "level", "message", "name", "file", "line"],
}

#: States a calibration job ends in (the last ``/calibration/progress`` record's).
JOB_FINAL_STATES = ("accepted", "refused", "cancelled", "failed")

PROGRESS = {
    "title": "daq.CalibrationProgress",
    "description": "The calibration worker's progress, at least once a second while a "
                   "'daqctl recalibrate --live' job runs, and its final record.",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "job": {"type": "string", "description": "the job's id"},
        "state": {"type": "string",
                  "enum": ["starting", "running", "deciding", *JOB_FINAL_STATES]},
        "elapsed_s": {"type": "number", "minimum": 0},
        "usable_poses": {"type": "integer", "minimum": 0,
                         "description": "samples usable as poses so far"},
        "kept_poses": {"type": "integer", "minimum": 0,
                       "description": "the bounded, informative subset kept for the fit"},
        "target_sigma": {"type": "number", "minimum": 0,
                         "description": "1-sigma every fitted parameter must reach (mm)"},
        "parameters": {
            "type": "array",
            "items": {"type": "object",
                      "properties": {"name": {"type": "string"},
                                     "sigma": {"type": ["number", "null"],
                                               "description": "predicted 1-sigma; null "
                                                              "while not identified"},
                                     "target": {"type": "number"},
                                     "unit": {"type": "string"}},
                      "required": ["name", "sigma", "unit"]}},
        "coverage": {"type": "number", "minimum": 0, "maximum": 1,
                     "description": "fraction of the tilt/swivel workspace cells visited"},
        "next_move": {"type": "string", "description": "where to move next, in words"},
        "message": {"type": "string", "description": "the decision, once made"},
    },
    "required": ["timestamp", "job", "state", "elapsed_s", "usable_poses", "kept_poses",
                 "target_sigma", "parameters", "coverage", "next_move"],
}

#: Foxglove's published ``foxglove.SceneUpdate`` JSON schema (@foxglove/schemas 2.1.0),
#: shipped in ``daq/data/`` (``daq/scene.py`` builds the messages).
SCENE_UPDATE: dict[str, Any] = json.loads(
    resources.files("daq").joinpath("data/foxglove.SceneUpdate.json").read_text("utf-8"))
SCENE_TOPIC = "/shoulder/scene"
GUIDE_TOPIC = "/calibration/guide"


@dataclass(frozen=True)
class Channel:
    """A session channel: topic, schema name (its ``title``) and JSON schema."""

    topic: str
    schema: dict[str, Any]

    @property
    def schema_name(self) -> str:
        return str(self.schema["title"])


#: Channels in the order they are registered in every session file (channel and schema
#: ids 1, 2, ...). Readers rely on it when a damaged first chunk took the channel records
#: with it (daq.mcapfile): append a new channel at the end, never reorder.
CHANNELS: tuple[Channel, ...] = (
    Channel(RAW_TOPIC, RAW),
    Channel("/lvdt/length", LENGTH),
    Channel("/shoulder/tf", FRAME_TRANSFORM),
    Channel("/shoulder/orientation", ORIENTATION),
    Channel("/shoulder/consistency", CONSISTENCY),
    Channel("/daq/log", LOG),
)
#: Channels registered in a session file only once something is written on them.
#: The scenes are on demand too: the shoulder is drawn once a part and at 1 Hz, never per
#: sample, and a damaged chunk loses its scene messages with their channel record.
ON_DEMAND_CHANNELS: tuple[Channel, ...] = (
    Channel("/calibration/progress", PROGRESS),
    Channel(SCENE_TOPIC, SCENE_UPDATE),
    Channel(GUIDE_TOPIC, SCENE_UPDATE),
)
TOPICS = {c.topic: c for c in CHANNELS + ON_DEMAND_CHANNELS}


def schema_bytes(channel: Channel) -> bytes:
    """The schema as stored in the file (compact UTF-8 JSON)."""
    return json.dumps(channel.schema, separators=(",", ":")).encode()


def iso_time(t_ns: int) -> str:
    """ns since the epoch -> ISO 8601 UTC to the millisecond (``...T12:00:00.050Z``)."""
    sec, ns = divmod(int(t_ns), 1_000_000_000)
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(sec)) + f".{ns // 1_000_000:03d}Z"


def time_obj(t_ns: int) -> dict[str, int]:
    """ns since the epoch -> Foxglove's ``{"sec", "nsec"}``."""
    sec, nsec = divmod(int(t_ns), 1_000_000_000)
    return {"sec": sec, "nsec": nsec}
