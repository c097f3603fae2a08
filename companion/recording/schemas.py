"""The JSON Schemas of the log's channels and the Foxglove messages the recorder derives.

Application topics get a ``jsonschema`` built from their first message (numbers → ``number``, bools
→ ``boolean``, strings → ``string``, lists → ``array``, dicts → ``object``), in the subset
Foxglove's parser accepts. ``/log``, ``/pose`` and ``/tf`` use Foxglove's own ``Log``,
``PoseInFrame`` and ``FrameTransform`` schemas so that its panels understand them. The functions
here are pure: the recorder registers and writes what they return.
"""

from __future__ import annotations

import dataclasses
import enum
import logging
import math
from typing import Any

from companion.recording.jsonenc import K_ARRAY, K_BOOL, K_NUMBER, K_OBJECT, K_STRING, NONFINITE_KEY, kind

__all__ = ["LOG_SCHEMA", "POSE_IN_FRAME_SCHEMA", "FRAME_TRANSFORM_SCHEMA", "FOXGLOVE_TOPICS",
           "topic_schema", "prop_schema", "fox_level", "stamp", "log_message", "pose_message",
           "static_tf"]

_TIME = {"type": "object", "title": "time",
         "properties": {"sec": {"type": "integer", "minimum": 0},
                        "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}}
_VEC3 = {"title": "foxglove.Vector3", "type": "object",
         "properties": {k: {"type": "number"} for k in "xyz"}, "required": ["x", "y", "z"]}
_QUAT = {"title": "foxglove.Quaternion", "type": "object",
         "properties": {k: {"type": "number"} for k in "xyzw"}, "required": ["x", "y", "z", "w"]}

#: ``foxglove.Log`` (foxglove-sdk ``schemas/jsonschema/Log.json``, without the optional lineage)
LOG_SCHEMA: dict[str, Any] = {
    "title": "foxglove.Log", "description": "A log message", "type": "object",
    "properties": {
        "timestamp": {**_TIME, "description": "Timestamp of log message"},
        "level": {"title": "foxglove.LogLevel", "description": "Log level", "oneOf": [
            {"title": t, "const": i} for i, t in
            enumerate(("UNKNOWN", "DEBUG", "INFO", "WARNING", "ERROR", "FATAL"))]},
        "message": {"type": "string", "description": "Log message"},
        "name": {"type": "string", "description": "Process or node name"},
        "file": {"type": "string", "description": "Filename"},
        "line": {"type": "integer", "minimum": 0, "description": "Line number in the file"},
    },
    "required": ["timestamp", "level", "message", "name", "file", "line"],
}

#: ``foxglove.PoseInFrame`` (foxglove-sdk ``schemas/jsonschema/PoseInFrame.json``)
POSE_IN_FRAME_SCHEMA: dict[str, Any] = {
    "title": "foxglove.PoseInFrame",
    "description": "A timestamped pose for an object or reference frame in 3D space",
    "type": "object",
    "properties": {
        "timestamp": {**_TIME, "description": "Timestamp of pose"},
        "frame_id": {"type": "string", "description": "Frame of reference for pose position and orientation"},
        "pose": {"title": "foxglove.Pose", "description": "Pose in 3D space", "type": "object",
                 "properties": {"position": _VEC3, "orientation": _QUAT},
                 "required": ["position", "orientation"]},
    },
    "required": ["timestamp", "frame_id", "pose"],
}

#: ``foxglove.FrameTransform`` (foxglove-sdk ``schemas/jsonschema/FrameTransform.json``)
FRAME_TRANSFORM_SCHEMA: dict[str, Any] = {
    "title": "foxglove.FrameTransform",
    "description": "A transform between two reference frames in 3D space",
    "type": "object",
    "properties": {
        "timestamp": {**_TIME, "description": "Timestamp of transform"},
        "parent_frame_id": {"type": "string", "description": "Name of the parent frame"},
        "child_frame_id": {"type": "string", "description": "Name of the child frame"},
        "translation": _VEC3,
        "rotation": _QUAT,
    },
    "required": ["timestamp", "parent_frame_id", "child_frame_id", "translation", "rotation"],
}

FOXGLOVE_TOPICS = {"/log": LOG_SCHEMA, "/pose": POSE_IN_FRAME_SCHEMA, "/tf": FRAME_TRANSFORM_SCHEMA}

_NONFINITE_PROP = {"type": "string",
                   "description": "where this message held ±inf (written as null); null alone means NaN"}

# NED -> ENU ("world", z up): x_enu = y_ned, y_enu = x_ned, z_enu = -z_ned: a half turn about (1,1,0)/√2
_NED_IN_WORLD_Q = {"x": math.sqrt(0.5), "y": math.sqrt(0.5), "z": 0.0, "w": 0.0}


def fox_level(levelno: int) -> int:
    """``foxglove.LogLevel`` of a Python logging level."""
    if levelno <= 0:
        return 0
    if levelno <= logging.DEBUG:
        return 1
    if levelno <= logging.INFO:
        return 2
    if levelno <= logging.WARNING:
        return 3
    if levelno <= logging.ERROR:
        return 4
    return 5


def prop_schema(v: Any) -> dict[str, Any]:
    """JSON Schema of one field, in the subset Foxglove's jsonschema parser accepts."""
    if isinstance(v, enum.Enum):
        v = v.value
    elif hasattr(v, "tolist") and not isinstance(v, (bool, int, float, str)):
        v = v.tolist()
    k = kind(v)
    if k is None:                   # unknown yet: the telemetry here is numeric unless shown otherwise
        return {"type": K_NUMBER}
    if k == K_ARRAY:
        first = next((x for x in v if x is not None), None)
        item = prop_schema(first) if first is not None else {"type": K_NUMBER}
        if item.get("type") == K_ARRAY:   # Foxglove has no nested arrays: flatten the declaration
            item = {"type": K_NUMBER}
        return {"type": K_ARRAY, "items": item}
    if k == K_OBJECT:
        return {"type": K_OBJECT, "properties": {str(a): prop_schema(b) for a, b in v.items()}}
    return {"type": k}


def _sample_union_props() -> dict[str, Any]:
    """Schema properties of every sample dataclass the core consumes (``/core/sample``)."""
    from companion import types as t
    props: dict[str, Any] = {"kind": {"type": K_STRING}}
    for cls in (t.AttitudeSample, t.ImuSample, t.LocalPositionSample, t.DistanceSample):
        for f in dataclasses.fields(cls):
            tp = str(f.type)
            if tp.startswith("tuple"):
                props.setdefault(f.name, {"type": K_ARRAY, "items": {"type": K_NUMBER}})
            elif tp == "bool":
                props.setdefault(f.name, {"type": K_BOOL})
            else:
                props.setdefault(f.name, {"type": K_NUMBER})
    return props


def topic_schema(topic: str, fields: dict[str, Any]) -> tuple[str, dict[str, Any], dict[str, str | None]]:
    """``(schema name, JSON Schema, field kinds)`` of a topic whose first message is ``fields``.

    The kinds (field → JSON type, None: not known yet) are what later messages are checked
    against; Foxglove's well-known topics have none (their messages are built here, never checked).
    ``/core/sample`` declares the union of every sample kind's fields: one schema for all of them.
    """
    schema = FOXGLOVE_TOPICS.get(topic)
    if schema is not None:
        return schema["title"], schema, {}
    props = {str(k): prop_schema(v) for k, v in fields.items()}
    if topic == "/core/sample":
        for k, v in _sample_union_props().items():
            props.setdefault(k, v)
    props.setdefault(NONFINITE_KEY, _NONFINITE_PROP)
    name = "slope_lander" + topic.replace("/", ".")
    schema = {"title": name, "type": "object", "properties": props}
    kinds = {k: v.get("type") for k, v in props.items()}
    for k, v in fields.items():
        if v is None:           # declared "number" for Foxglove, but the first value decides
            kinds[str(k)] = None
    return name, schema, kinds


# ----------------------------------------------------------------------------- derived messages
def stamp(t_ns: int) -> dict[str, int]:
    """Foxglove ``time`` of a log time (negative: 0)."""
    t_ns = max(0, int(t_ns))
    return {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000}


def log_message(t_ns: int, fields: dict[str, Any]) -> dict[str, Any]:
    """``foxglove.Log`` of a ``/log`` call's fields (a bad level is UNKNOWN, a bad line 0)."""
    lvl = fields.get("level", 2)
    return {"timestamp": stamp(t_ns),
            "level": lvl if isinstance(lvl, int) and 0 <= lvl <= 5 else 0,
            "message": str(fields.get("message", "")),
            "name": str(fields.get("name", "")),
            "file": str(fields.get("file", "")),
            "line": max(0, int(fields.get("line", 0) or 0))}


def pose_message(t_ns: int, e: dict[str, Any]) -> dict[str, Any] | None:
    """``foxglove.PoseInFrame`` in frame ``ned`` of one ``/estimate``; None if it has no finite pose."""
    try:
        roll, pitch, yaw = float(e["roll_rad"]), float(e["pitch_rad"]), float(e["yaw_rad"])
        pos = {"x": float(e["north_m"]), "y": float(e["east_m"]), "z": float(e["down_m"])}
    except (KeyError, TypeError, ValueError):
        return None
    if not all(math.isfinite(v) for v in (roll, pitch, yaw, *pos.values())):
        return None
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    q = {"x": sr * cp * cy - cr * sp * sy, "y": cr * sp * cy + sr * cp * sy,
         "z": cr * cp * sy - sr * sp * cy, "w": cr * cp * cy + sr * sp * sy}  # ZYX Euler -> (x,y,z,w)
    return {"timestamp": stamp(t_ns), "frame_id": "ned", "pose": {"position": pos, "orientation": q}}


def static_tf(ts: dict[str, int]) -> dict[str, Any]:
    """The static ``foxglove.FrameTransform`` ``world`` (z up, ENU) ← ``ned`` at time ``ts``, so
    Foxglove's 3D panel shows the NED pose upright."""
    return {"timestamp": ts, "parent_frame_id": "world", "child_frame_id": "ned",
            "translation": {"x": 0.0, "y": 0.0, "z": 0.0}, "rotation": _NED_IN_WORLD_Q}
