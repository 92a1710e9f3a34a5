"""MCAP writer for one recording session: bus samples in, chunked zstd MCAP files out.

One `SessionWriter` turns the Zenoh samples of one robot (key expression, payload bytes, attachment
bytes, host receive time) into MCAP messages:

| bus topic                              | MCAP topic (channel)         | schema (encoding `jsonschema`) |
|----------------------------------------|------------------------------|--------------------------------|
| us_image                               | its key                      | foxglove.RawImage (mono8, frame_id "us_image") |
| tactile_cloud, template_registered     | its key                      | foxglove.PointCloud            |
| tool_pose                              | its key                      | foxglove.PoseInFrame           |
| path_planned, path_mapped              | its key                      | foxglove.SceneUpdate (one LINE_STRIP entity) |
| every other topic, `@estop`            | its key                      | rus.<topic> (payload verbatim) |
| any `T_<parent>_<child>` 4x4 field of tool_pose, tactile_cloud, template_registered, us_image | `/tf` | foxglove.FrameTransform |

(`T_base_image` of an ultrasound frame becomes base -> "us_image", the RawImage's frame_id; every
`T_*` field must be a rigid transform in m.)

Messages are JSON (`json` message encoding); byte fields (`data`) are base64 as Foxglove expects for
JSON. Times: MCAP `log_time` = host wall-clock receive time (ns since the Unix epoch), `publish_time`
= the message's own `stamp_ns` (host monotonic ns; the receive time when a message has none), the
Foxglove `timestamp` fields = the message's `t_s` (robot or simulated time, s). Geometry is SI
(m, quaternions) in the frames named by the fields (`points_m` and `waypoints_m` in `frame`,
default `base`).

Files are `<prefix>_0001.mcap`, `<prefix>_0002.mcap`, ... in `out_dir` (a number already taken, by an
earlier or a killed recorder, is skipped: nothing is ever overwritten and an old log never blocks a new
one), rotated when a file reaches
`RotationPolicy.max_bytes` or spans `RotationPolicy.max_duration_s` of receive time. Chunks are
closed when they reach `chunk_size` bytes or when `flush()` is called (the recorder calls it at least
once per second), so a killed recorder loses at most the messages since the last flush.
"""

from __future__ import annotations

import base64
import contextlib
import json
import math
import re
import reprlib
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer

from rus_service import bus_keys
from rus_service.geometry.transforms import rigid_transform_problem

TF_TOPIC = "/tf"
US_IMAGE_FRAME = "us_image"
DEFAULT_CHUNK_SIZE = 1024 * 1024  # bytes of uncompressed records per chunk
# zstd (mcap's level 3) over LZ4: on a demo session's chunks 1.7x smaller (the JSON state topics 2.6x), at
# ~120 MB/s of one core against a recording rate of ~3 MB/s. Foxglove and @mcap/core read both.
COMPRESSION = CompressionType.ZSTD
_TRANSFORM_FIELD = re.compile(r"^T_([A-Za-z0-9]+)_([A-Za-z0-9_]+)$")
_FRAME_SOURCES = ("tool_pose", "tactile_cloud", "template_registered")  # us_image: from its attachment
TF_SOURCE_TOPICS = frozenset((*_FRAME_SOURCES, "us_image"))  # the bus topics whose samples also yield `/tf` messages
_PATH_COLORS = {"path_planned": (0.2, 0.4, 1.0, 1.0), "path_mapped": (0.1, 0.8, 0.2, 1.0)}
_PATH_THICKNESS_M = 0.002


# --- JSON schemas ------------------------------------------------------------------------------
# The Foxglove well-known schemas with every field and `required` list of the published foxglove
# JSON schemas; sub-messages this writer never fills (SceneEntity's other primitives, deletions)
# are typed only as arrays of objects.


def _object(properties: dict[str, Any], required: list[str] | None = None, title: str | None = None) -> dict:
    schema: dict[str, Any] = {"type": "object", "properties": properties}
    if title:
        schema["title"] = title
    schema["required"] = list(properties) if required is None else required
    return schema


_TIME = _object(
    {"sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}},
    title="time",
)
_DURATION = _object(
    {"sec": {"type": "integer"}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}}, title="duration"
)
_VECTOR3 = _object({axis: {"type": "number"} for axis in "xyz"}, title="foxglove.Vector3")
_POINT3 = _object({axis: {"type": "number"} for axis in "xyz"}, title="foxglove.Point3")
_QUATERNION = _object({axis: {"type": "number"} for axis in "xyzw"}, title="foxglove.Quaternion")
_POSE = _object({"position": _VECTOR3, "orientation": _QUATERNION}, title="foxglove.Pose")
_COLOR = _object({channel: {"type": "number"} for channel in "rgba"}, title="foxglove.Color")
_PACKED_ELEMENT_FIELD = _object(
    {
        "name": {"type": "string"},
        "offset": {"type": "integer", "minimum": 0},
        "type": {"type": "integer", "minimum": 0, "maximum": 8},
    },
    title="foxglove.PackedElementField",
)
_BASE64 = {"type": "string", "contentEncoding": "base64"}
_LINE_PRIMITIVE = _object(
    {
        "type": {"type": "integer", "minimum": 0, "maximum": 2},
        "pose": _POSE,
        "thickness": {"type": "number"},
        "scale_invariant": {"type": "boolean"},
        "points": {"type": "array", "items": _POINT3},
        "color": _COLOR,
        "colors": {"type": "array", "items": _COLOR},
        "indices": {"type": "array", "items": {"type": "integer", "minimum": 0}},
    },
    title="foxglove.LinePrimitive",
)
_UNUSED_PRIMITIVES = ("arrows", "cubes", "spheres", "cylinders", "triangles", "texts", "models")
_SCENE_ENTITY = _object(
    {
        "timestamp": _TIME,
        "frame_id": {"type": "string"},
        "id": {"type": "string"},
        "lifetime": _DURATION,
        "frame_locked": {"type": "boolean"},
        "metadata": {
            "type": "array",
            "items": _object({"key": {"type": "string"}, "value": {"type": "string"}}, title="foxglove.KeyValuePair"),
        },
        "lines": {"type": "array", "items": _LINE_PRIMITIVE},
        **{name: {"type": "array", "items": {"type": "object"}} for name in _UNUSED_PRIMITIVES},
    },
    title="foxglove.SceneEntity",
)

FOXGLOVE_SCHEMAS: dict[str, dict] = {
    "foxglove.RawImage": _object(
        {
            "timestamp": _TIME,
            "frame_id": {"type": "string"},
            "width": {"type": "integer", "minimum": 0},
            "height": {"type": "integer", "minimum": 0},
            "encoding": {"type": "string"},
            "step": {"type": "integer", "minimum": 0},
            "data": _BASE64,
        }
    ),
    "foxglove.PointCloud": _object(
        {
            "timestamp": _TIME,
            "frame_id": {"type": "string"},
            "pose": _POSE,
            "point_stride": {"type": "integer", "minimum": 0},
            "fields": {"type": "array", "items": _PACKED_ELEMENT_FIELD},
            "data": _BASE64,
        }
    ),
    "foxglove.PoseInFrame": _object({"timestamp": _TIME, "frame_id": {"type": "string"}, "pose": _POSE}),
    "foxglove.FrameTransform": _object(
        {
            "timestamp": _TIME,
            "parent_frame_id": {"type": "string"},
            "child_frame_id": {"type": "string"},
            "translation": _VECTOR3,
            "rotation": _QUATERNION,
        }
    ),
    "foxglove.SceneUpdate": _object(
        {
            "deletions": {"type": "array", "items": {"type": "object"}},
            "entities": {"type": "array", "items": _SCENE_ENTITY},
        }
    ),
}
for _name, _schema in FOXGLOVE_SCHEMAS.items():
    _schema["title"] = _name

_STAMPS = {
    "t_s": {"type": "number", "description": "robot or simulated time, s"},
    "stamp_ns": {"type": "integer", "description": "host monotonic time, ns"},
}
_NUMBERS = {"type": "array", "items": {"type": "number"}}
_RUS_FIELDS: dict[str, dict[str, Any]] = {
    "joints": {"q_rad": _NUMBERS, "tau_measured_nm": _NUMBERS, "tau_commanded_nm": _NUMBERS},
    "wrench": {"wrench_tool": {**_NUMBERS, "description": "Fx Fy Fz [N], Tx Ty Tz [Nm], tool frame"}},
    "safety": {"tripped": {"type": "boolean"}, "reason": {"type": "string"}, "detail": {}, "limits": {}},
    "timing": {"cycles": {"type": "integer"}, "late_cycles": {"type": "integer"}},
    "control": {},
    "scan_state": {"state": {"type": "string"}, "previous": {"type": "string"}, "reason": {"type": "string"}},
    "scan_progress": {
        "stage": {"type": "string"},
        "line_index": {"type": "integer"},
        "fraction": {"type": "number", "minimum": 0, "maximum": 1},
    },
    "events": {"level": {"type": "string"}, "code": {"type": "string"}, "message": {"type": "string"}},
    "heartbeat": {"app_seq": {"type": "integer"}},
    "audit": {
        "method": {"type": "string"},
        "endpoint": {"type": "string"},
        "caller": {},
        "ok": {"type": "boolean"},
        "code": {},
        "message": {"type": "string"},
    },
    "estop": {},
    "respiration": {
        "displacement_m": {**_NUMBERS, "description": "the chest from end-exhale, base frame, m"},
        "phase": {"type": ["number", "null"], "minimum": 0, "maximum": 1},
        "rate_hz": {"type": ["number", "null"]},
        "amplitude_m": {"type": ["number", "null"]},
        "confidence": {"type": "number", "minimum": 0, "maximum": 1},
    },
    "breathing_truth": {
        "displacement_m": {**_NUMBERS, "description": "simulation only: the chest from rest (end-exhale), base, m"},
        "velocity_m_s": _NUMBERS,
        "phase": {"type": "number", "minimum": 0, "maximum": 1},
    },
}


def rus_schema(topic: str) -> dict:
    """The JSON schema of a verbatim-recorded rus topic (fields as in bus_keys.TOPICS; extra fields allowed).

    Every stream message requires `t_s`; an e-stop put may come from any client and requires nothing.
    """
    return {
        "title": f"rus.{topic}",
        "type": "object",
        "properties": {**_STAMPS, **_RUS_FIELDS.get(topic, {})},
        "required": [] if topic == "estop" else ["t_s"],
    }


# --- channels: the one definition of what the recorder writes and the live view (`rus view`) serves ----

# bus topic -> schema of its own channel (the topic's key); every other topic: `rus.<topic>`, verbatim
TOPIC_SCHEMAS: dict[str, str] = {
    "us_image": "foxglove.RawImage",
    "tactile_cloud": "foxglove.PointCloud",
    "template_registered": "foxglove.PointCloud",
    "tool_pose": "foxglove.PoseInFrame",
    "path_planned": "foxglove.SceneUpdate",
    "path_mapped": "foxglove.SceneUpdate",
}


def schema_name(topic: str) -> str:
    """The schema name of a bus topic's own channel ("estop" for the e-stop key)."""
    return TOPIC_SCHEMAS.get(topic, f"rus.{topic}")


def schema_data(name: str) -> bytes:
    """The JSON schema (encoding `jsonschema`) of a schema name, as the channel carries it."""
    return _dumps(FOXGLOVE_SCHEMAS.get(name) or rus_schema(name.removeprefix("rus.")))


def channel_definitions(robot: str) -> list[tuple[str, str]]:
    """(channel topic, schema name) of every channel a session of `robot` can have: each stream's key, the
    e-stop key and `/tf`. Messages are JSON (`json` message encoding)."""
    keys = [(bus_keys.topic_key(robot, topic), schema_name(topic)) for topic in bus_keys.TOPICS]
    return keys + [(bus_keys.estop_key(robot), schema_name("estop")), (TF_TOPIC, "foxglove.FrameTransform")]


# --- conversions -------------------------------------------------------------------------------


def foxglove_time(t_s: float) -> dict:
    """A time in s (>= 0) as a Foxglove {sec, nsec} timestamp."""
    t_ns = round(t_s * 1e9)
    return {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000}


def _field(message: dict, name: str, where: str) -> Any:
    if name not in message:
        raise ValueError(f"{where}: missing field {name!r}")
    return message[name]


def _time_field(message: dict, where: str) -> float:
    t_s = _field(message, "t_s", where)
    if isinstance(t_s, _NumberText):
        t_s = float(t_s)
    if isinstance(t_s, bool) or not isinstance(t_s, (int, float)) or not math.isfinite(t_s) or t_s < 0:
        raise ValueError(f"{where}: field 't_s' must be a finite time >= 0 s, got {reprlib.repr(t_s)}")
    return float(t_s)


def _points_field(message: dict, name: str, where: str) -> np.ndarray:
    try:
        points = np.asarray(_field(message, name, where), dtype=float)
    except (TypeError, ValueError) as error:
        raise ValueError(f"{where}: field {name!r} must be an N x 3 array of numbers ({error})") from None
    if points.size == 0:
        points = points.reshape(0, 3)
    if points.ndim != 2 or points.shape[1] != 3 or not np.all(np.isfinite(points)):
        raise ValueError(f"{where}: field {name!r} must be a finite N x 3 array, got shape {points.shape}")
    return points


def quaternion_from_rotation(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w) of a 3x3 rotation matrix (Shepperd's method, w >= 0 branch first)."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R.tolist()
    trace = r00 + r11 + r22
    if trace > 0:
        s = 2.0 * math.sqrt(trace + 1.0)
        q = ((r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s, 0.25 * s)
    elif r00 > r11 and r00 > r22:
        s = 2.0 * math.sqrt(1.0 + r00 - r11 - r22)
        q = (0.25 * s, (r01 + r10) / s, (r02 + r20) / s, (r21 - r12) / s)
    elif r11 > r22:
        s = 2.0 * math.sqrt(1.0 + r11 - r00 - r22)
        q = ((r01 + r10) / s, 0.25 * s, (r12 + r21) / s, (r02 - r20) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + r22 - r00 - r11)
        q = ((r02 + r20) / s, (r12 + r21) / s, 0.25 * s, (r10 - r01) / s)
    q = np.asarray(q)
    return q / np.linalg.norm(q)


def transform_from_matrix(value: Any, field: str) -> tuple[np.ndarray, np.ndarray]:
    """(translation (3,) in m, quaternion (4,) x y z w) of a 4x4 homogeneous transform (nested or 16 row-major)."""
    try:
        matrix = np.asarray(value, dtype=float).reshape(4, 4)
    except (TypeError, ValueError):
        raise ValueError(f"field {field!r} must be a 4x4 matrix (nested or 16 numbers row-major)") from None
    rotation = matrix[:3, :3]
    if rigid_transform_problem(matrix) is not None:
        raise ValueError(f"field {field!r} is not a rigid homogeneous transform")
    return matrix[:3, 3].copy(), quaternion_from_rotation(rotation)


def _vector3(v: np.ndarray) -> dict:
    return {"x": float(v[0]), "y": float(v[1]), "z": float(v[2])}


def _quaternion(q: np.ndarray) -> dict:
    return {"x": float(q[0]), "y": float(q[1]), "z": float(q[2]), "w": float(q[3])}


_IDENTITY_POSE = {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}


def frame_transform(timestamp: dict, parent: str, child: str, translation: np.ndarray, quaternion: np.ndarray) -> dict:
    """foxglove.FrameTransform: `child` in `parent`, translation (3,) in m, quaternion (4,) x y z w."""
    return {
        "timestamp": timestamp,
        "parent_frame_id": parent,
        "child_frame_id": child,
        "translation": _vector3(translation),
        "rotation": _quaternion(quaternion),
    }


def frame_transforms(message: dict, where: str, rename: dict[str, str] | None = None) -> list[dict]:
    """foxglove.FrameTransform messages for every `T_<parent>_<child>` field of a message (frames renamed by `rename`)."""
    rename = rename or {}
    transforms = []
    for name, value in message.items():
        match = _TRANSFORM_FIELD.match(name)
        if match is None:
            continue
        translation, quaternion = transform_from_matrix(value, f"{where}.{name}")
        parent, child = (rename.get(frame, frame) for frame in match.groups())
        transforms.append(
            frame_transform(foxglove_time(_time_field(message, where)), parent, child, translation, quaternion)
        )
    return transforms


def raw_image_json(pixels: bytes, attachment: dict) -> bytes:
    """foxglove.RawImage (mono8, frame_id "us_image") from the us_image payload and its attachment, as JSON.

    The bytes `_dumps` makes of the message with `data` (base64) last, written without JSON-escaping the
    base64 text (its alphabet needs none): a frame is a few hundred kB of it, at the image rate.
    """
    where = "us_image attachment"
    width, height = _field(attachment, "width", where), _field(attachment, "height", where)
    for name, value in (("width", width), ("height", height)):
        if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
            raise ValueError(f"{where}: field {name!r} must be a positive integer, got {value!r}")
    if len(pixels) != width * height:
        raise ValueError(f"us_image payload: {len(pixels)} bytes, expected width*height = {width * height} (mono8)")
    header = {
        "timestamp": foxglove_time(_time_field(attachment, where)),
        "frame_id": US_IMAGE_FRAME,
        "width": width,
        "height": height,
        "encoding": "mono8",
        "step": width,
    }
    return b"".join((_dumps(header)[:-1], b',"data":"', base64.b64encode(pixels), b'"}'))


_FLOAT32 = 7  # foxglove.NumericType.FLOAT32
# the classes of a tactile cloud's `labels` (docs/interfaces.md) as the PointCloud's numeric `label` field
LABEL_CODES = {"gap": 0.0, "rib": 1.0, "sternum": 2.0}


def _labels(values: Any, topic: str) -> np.ndarray:
    """Numeric labels: class names (LABEL_CODES) or numbers as they are."""
    values = list(values) if isinstance(values, (list, tuple)) else values
    if isinstance(values, list) and any(isinstance(v, str) for v in values):
        unknown = sorted({v for v in values if v not in LABEL_CODES}, key=str)
        if unknown:
            raise ValueError(f"{topic}: field 'labels' has unknown classes {unknown[:5]}; known: {list(LABEL_CODES)}")
        values = [LABEL_CODES[v] for v in values]
    try:
        return np.asarray(values, dtype=float).reshape(-1)
    except (TypeError, ValueError) as error:
        raise ValueError(f"{topic}: field 'labels' must be class names or numbers ({error})") from None


def point_cloud(message: dict, topic: str) -> dict:
    """foxglove.PointCloud (float32 x y z, plus `label` when the message has `labels`: class names as
    LABEL_CODES, or numbers) from `points_m`."""
    points = _points_field(message, "points_m", topic)
    columns = [points]
    names = ["x", "y", "z"]
    if "labels" in message:
        labels = _labels(message["labels"], topic)
        if labels.shape[0] != points.shape[0]:
            raise ValueError(f"{topic}: field 'labels' has {labels.shape[0]} entries for {points.shape[0]} points")
        columns.append(labels[:, None])
        names.append("label")
    packed = np.ascontiguousarray(np.hstack(columns), dtype="<f4")
    return {
        "timestamp": foxglove_time(_time_field(message, topic)),
        "frame_id": str(message.get("frame", "base")),
        "pose": _IDENTITY_POSE,
        "point_stride": 4 * len(names),
        "fields": [{"name": name, "offset": 4 * i, "type": _FLOAT32} for i, name in enumerate(names)],
        "data": base64.b64encode(packed.tobytes()).decode("ascii"),
    }


def pose_in_frame(transform: dict) -> dict:
    """foxglove.PoseInFrame of the tool in the base frame, from tool_pose's base -> tool FrameTransform."""
    return {
        "timestamp": transform["timestamp"],
        "frame_id": transform["parent_frame_id"],
        "pose": {"position": transform["translation"], "orientation": transform["rotation"]},
    }


def path_scene(message: dict, topic: str) -> dict:
    """foxglove.SceneUpdate with one LINE_STRIP entity (id = topic) through `waypoints_m`."""
    points = _points_field(message, "waypoints_m", topic)
    r, g, b, a = _PATH_COLORS[topic]
    line = {
        "type": 0,
        "pose": _IDENTITY_POSE,
        "thickness": _PATH_THICKNESS_M,
        "scale_invariant": False,
        "points": [_vector3(p) for p in points],
        "color": {"r": r, "g": g, "b": b, "a": a},
        "colors": [],
        "indices": [],
    }
    entity = {
        "timestamp": foxglove_time(_time_field(message, topic)),
        "frame_id": str(message.get("frame", "base")),
        "id": topic,
        "lifetime": {"sec": 0, "nsec": 0},
        "frame_locked": False,
        "metadata": [],
        "lines": [line],
        **{name: [] for name in _UNUSED_PRIMITIVES},
    }
    return {"deletions": [], "entities": [entity]}


class _NumberText(str):
    """A JSON number with a fraction or an exponent, kept as its text: what a recorded-verbatim message is
    decoded to, as its numbers are checked for being JSON, not used (a 1 kHz control batch holds thousands,
    and turning them into floats was most of the check's time); `_time_field` reads `t_s` from it."""


_CHECKING_DECODER = json.JSONDecoder(parse_float=_NumberText)


def _json_object(data: bytes, where: str, numbers_as_text: bool = False) -> dict:
    """The JSON object in `data`; numbers_as_text: its non-integer numbers as `_NumberText`."""
    try:
        value = _CHECKING_DECODER.decode(data.decode()) if numbers_as_text else json.loads(data)
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ValueError(f"{where}: not JSON ({error})") from None
    if not isinstance(value, dict):
        raise ValueError(f"{where}: JSON must be an object, got {type(value).__name__}")
    return value


def _stamp_ns(message: dict, where: str) -> int | None:
    stamp = message.get("stamp_ns")
    if stamp is None:
        return None
    if isinstance(stamp, bool) or not isinstance(stamp, int) or stamp < 0:
        raise ValueError(f"{where}: field 'stamp_ns' must be an integer >= 0 ns, got {stamp!r}")
    return stamp


def _dumps(message: dict) -> bytes:
    return json.dumps(message, separators=(",", ":"), allow_nan=False).encode()


def mcap_messages(
    topic: str, key: str, payload: bytes, attachment: bytes | None
) -> tuple[int | None, list[tuple[str, str, bytes]]]:
    """The MCAP messages one bus sample becomes: (stamp_ns or None, [(mcap topic, schema name, JSON bytes)]).

    Raises ValueError naming the field when the sample does not fit its topic's description.
    """
    if topic == "us_image":
        if attachment is None:
            raise ValueError("us_image: missing JSON attachment (width, height, t_s, ...)")
        meta = _json_object(attachment, "us_image attachment")
        out = [(key, schema_name(topic), raw_image_json(payload, meta))]
        return _stamp_ns(meta, "us_image attachment"), out + [
            (TF_TOPIC, "foxglove.FrameTransform", _dumps(tf))
            for tf in frame_transforms(meta, "us_image attachment", rename={"image": US_IMAGE_FRAME})
        ]
    message = _json_object(payload, topic, numbers_as_text=topic not in TOPIC_SCHEMAS)  # verbatim: checked only
    if topic != "estop":
        _time_field(message, topic)
    transforms = frame_transforms(message, topic) if topic in _FRAME_SOURCES else []
    if topic in ("tactile_cloud", "template_registered"):
        out = [(key, schema_name(topic), _dumps(point_cloud(message, topic)))]
    elif topic == "tool_pose":
        _field(message, "T_base_tool", topic)
        tool = next(tf for tf in transforms if (tf["parent_frame_id"], tf["child_frame_id"]) == ("base", "tool"))
        out = [(key, schema_name(topic), _dumps(pose_in_frame(tool)))]
    elif topic in _PATH_COLORS:
        out = [(key, schema_name(topic), _dumps(path_scene(message, topic)))]
    else:
        out = [(key, schema_name(topic), payload)]
    out += [(TF_TOPIC, "foxglove.FrameTransform", _dumps(tf)) for tf in transforms]
    return _stamp_ns(message, topic), out


def bus_topic_of_key(robot: str, key: str) -> str:
    """The bus topic name of a key expression of `robot` ("estop" for its e-stop key)."""
    if key == bus_keys.estop_key(robot):
        return "estop"
    for topic in bus_keys.TOPICS:
        if key == bus_keys.topic_key(robot, topic):
            return topic
    raise ValueError(f"key {key!r} is not a stream of robot {robot!r}")


# --- the writer --------------------------------------------------------------------------------


@dataclass(frozen=True)
class RotationPolicy:
    """When to start the next file: at `max_bytes` written or `max_duration_s` of receive time (None = never)."""

    max_bytes: int | None = 512 * 1024 * 1024
    max_duration_s: float | None = 3600.0

    def __post_init__(self) -> None:
        if self.max_bytes is not None and (
            isinstance(self.max_bytes, bool) or not isinstance(self.max_bytes, int) or self.max_bytes <= 0
        ):
            raise ValueError(f"max_bytes must be a positive integer or None, got {self.max_bytes!r}")
        if self.max_duration_s is not None and not (self.max_duration_s > 0 and math.isfinite(self.max_duration_s)):
            raise ValueError(f"max_duration_s must be a positive number of s or None, got {self.max_duration_s!r}")


class SessionWriter:
    """Writes the bus samples of one robot into rotated, chunked, zstd-compressed MCAP files."""

    def __init__(
        self,
        out_dir: str | Path,
        robot: str,
        *,
        prefix: str = "session",
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        rotation: RotationPolicy = RotationPolicy(),
        metadata: dict[str, str] | None = None,
    ) -> None:
        self.robot = bus_keys.check_robot_name(robot)
        if not re.fullmatch(r"[A-Za-z0-9_-]{1,64}", prefix):
            raise ValueError(f"prefix must match [A-Za-z0-9_-]{{1,64}}, got {prefix!r}")
        if isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size <= 0:
            raise ValueError(f"chunk_size must be a positive number of bytes, got {chunk_size!r}")
        if not isinstance(rotation, RotationPolicy):
            raise ValueError("rotation must be a RotationPolicy")
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self._prefix = prefix
        self._chunk_size = chunk_size
        self._rotation = rotation
        self._metadata = {"robot": self.robot, **(metadata or {})}
        self.files: list[Path] = []
        self.counts: Counter[str] = Counter()  # MCAP messages per MCAP topic, all files
        self._writer: Writer | None = None
        self._stream = None
        self._channels: dict[tuple[str, str], int] = {}
        self._sequences: Counter[int] = Counter()
        self._file_start_ns: int | None = None
        self._index = 0  # number of the open file (`<prefix>_<index>.mcap`)
        self._open_next_file()

    def _open_next_file(self) -> None:
        self._index += 1
        while True:  # an existing file (an earlier recorder's, a crashed one's) is kept: the next free number
            path = self.out_dir / f"{self._prefix}_{self._index:04d}.mcap"
            try:
                self._stream = open(path, "xb")
                break
            except FileExistsError:
                self._index += 1
        try:
            self._writer = Writer(self._stream, chunk_size=self._chunk_size, compression=COMPRESSION)
            self._writer.start(library="rus-service recorder")
            self._writer.add_metadata("session", {**self._metadata, "file_index": str(self._index)})
            self._writer.flush()  # header and metadata reach the OS at once: even an empty killed file is MCAP
        except OSError:  # no room for the header (a full disk): leave no file that is not MCAP
            with contextlib.suppress(OSError):
                self._stream.close()
            path.unlink(missing_ok=True)
            raise
        self._channels = {}
        self._sequences = Counter()
        self._file_start_ns = None
        self.files.append(path)

    def _finish_file(self) -> None:
        self._writer.finish()
        self._stream.close()
        self._writer = None

    def _channel(self, topic: str, name: str) -> int:
        channel_id = self._channels.get((topic, name))
        if channel_id is None:
            schema_id = self._writer.register_schema(name, SchemaEncoding.JSONSchema, schema_data(name))
            channel_id = self._writer.register_channel(topic, MessageEncoding.JSON, schema_id)
            self._channels[(topic, name)] = channel_id
        return channel_id

    def write_sample(self, key: str, payload: bytes, attachment: bytes | None, log_time_ns: int) -> int:
        """Record one bus sample received at `log_time_ns` (host wall clock, ns); returns MCAP messages written.

        Raises ValueError (and writes nothing) for a key that is not a stream of this robot or a
        payload that does not fit its topic.
        """
        if self._writer is None:
            raise ValueError("writer is closed")
        if isinstance(log_time_ns, bool) or not isinstance(log_time_ns, int) or log_time_ns < 0:
            raise ValueError(f"log_time_ns must be an integer >= 0, got {log_time_ns!r}")
        topic = bus_topic_of_key(self.robot, key)
        stamp_ns, messages = mcap_messages(
            topic, key, bytes(payload), None if attachment is None else bytes(attachment)
        )
        self._maybe_rotate(log_time_ns)
        if self._file_start_ns is None:
            self._file_start_ns = log_time_ns
        for mcap_topic, name, data in messages:
            channel_id = self._channel(mcap_topic, name)
            self._writer.add_message(
                channel_id,
                log_time=log_time_ns,
                data=data,
                publish_time=log_time_ns if stamp_ns is None else stamp_ns,
                sequence=self._sequences[channel_id],
            )
            self._sequences[channel_id] += 1
            self.counts[mcap_topic] += 1
        return len(messages)

    def _maybe_rotate(self, log_time_ns: int) -> None:
        if self._file_start_ns is None:
            return
        too_big = self._rotation.max_bytes is not None and self._stream.tell() >= self._rotation.max_bytes
        too_long = (
            self._rotation.max_duration_s is not None
            and log_time_ns - self._file_start_ns >= self._rotation.max_duration_s * 1e9
        )
        if too_big or too_long:
            self._finish_file()
            self._open_next_file()

    def flush(self) -> None:
        """Close the open chunk (if it holds messages) and push everything written to the OS."""
        if self._writer is not None:
            self._writer.flush()

    def close(self) -> dict:
        """Finish the current file (summary, statistics, chunk and message indexes); returns files and counts."""
        if self._writer is not None:
            self._finish_file()
        return {"files": [str(path) for path in self.files], "counts": dict(self.counts)}

    def __enter__(self) -> SessionWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


__all__ = [
    "FOXGLOVE_SCHEMAS",
    "TF_SOURCE_TOPICS",
    "TF_TOPIC",
    "TOPIC_SCHEMAS",
    "US_IMAGE_FRAME",
    "RotationPolicy",
    "SessionWriter",
    "bus_topic_of_key",
    "channel_definitions",
    "frame_transform",
    "schema_data",
    "schema_name",
    "foxglove_time",
    "frame_transforms",
    "mcap_messages",
    "path_scene",
    "point_cloud",
    "pose_in_frame",
    "quaternion_from_rotation",
    "raw_image_json",
    "rus_schema",
    "transform_from_matrix",
]
