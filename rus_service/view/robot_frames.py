"""The robot model's link frames from the joint angles, so Foxglove's 3D panel draws the iiwa moving.

Foxglove's URDF layer places each link at its frame in the transform tree. The daemon publishes joint angles
(`joints.q_rad`), not link frames, so the live bridge computes them from the project's URDF and serves them
on their own channel, `ROBOT_TF_TOPIC` (`foxglove.FrameTransforms`, one message per joints message): for
every URDF joint, parent link -> child link, with the frames prefixed `FRAME_PREFIX` (the layout's URDF layer
uses the same prefix), plus `base` -> `robot/base` (identity) to hang the model on the frame the other
streams use. The prefix keeps the model's `tool` apart from the `tool` of the tool-pose stream (`base` ->
`tool` on `/tf`): the two coincide when the model and the measured pose agree.

Each transform is the joint's URDF origin followed by its motion (revolute and continuous joints: a turn by
q about the joint axis; fixed: none), so its translation is the origin's and its rotation the origin's
quaternion times the axis-angle quaternion of q. The message is
written straight to JSON from per-joint fragments made once (the bridge sends one per joints message, at
the state rate): the same bytes `bus.encode_json` makes of the same transforms.

This channel is the live view's own: the MCAP log records the joint angles it is computed from.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from rus_service.control.iiwa7_urdf import rpy_matrix
from rus_service.recording.writer import FOXGLOVE_SCHEMAS, foxglove_time, quaternion_from_rotation

ROBOT_TF_TOPIC = "/tf_robot"
FRAME_PREFIX = "robot/"
SCHEMA_NAME = "foxglove.FrameTransforms"
SCHEMA = {
    "title": SCHEMA_NAME,
    "type": "object",
    "required": ["transforms"],
    "properties": {"transforms": {"type": "array", "items": FOXGLOVE_SCHEMAS["foxglove.FrameTransform"]}},
}
MOVING_TYPES = ("revolute", "continuous")


def _floats(text: str | None, default: tuple[float, float, float], where: str) -> tuple[float, float, float]:
    if text is None:
        return default
    try:
        values = tuple(float(v) for v in text.split())
    except ValueError:
        values = ()
    if len(values) != 3 or not all(math.isfinite(v) for v in values):
        raise ValueError(f"{where}: must be three finite numbers, got {text!r}")
    return values  # type: ignore[return-value]


def urdf_joints(path: Path) -> list[dict]:
    """Every joint of a URDF, in file order: name, type, parent and child link, origin `xyz` (m) and `rpy`
    (rad), `axis` (unit, joint frame). ValueError naming the joint for a type other than fixed, revolute or
    continuous (the iiwa has no other), a zero axis or a bad number."""
    joints = []
    for j in ET.parse(path).getroot().iter("joint"):
        name, kind = j.get("name"), j.get("type")
        if kind not in ("fixed", *MOVING_TYPES):
            raise ValueError(f"{path.name}: joint {name!r} has type {kind!r}; fixed, {', '.join(MOVING_TYPES)} only")
        origin, axis = j.find("origin"), j.find("axis")
        a = np.asarray(_floats(None if axis is None else axis.get("xyz"), (1.0, 0.0, 0.0), f"joint {name!r} axis"))
        if kind in MOVING_TYPES and not np.linalg.norm(a) > 0:
            raise ValueError(f"{path.name}: joint {name!r} has a zero axis")
        joints.append(
            {
                "name": name,
                "type": kind,
                "parent": j.find("parent").get("link"),
                "child": j.find("child").get("link"),
                "xyz": _floats(None if origin is None else origin.get("xyz"), (0.0, 0.0, 0.0), f"joint {name!r} xyz"),
                "rpy": _floats(None if origin is None else origin.get("rpy"), (0.0, 0.0, 0.0), f"joint {name!r} rpy"),
                "axis": tuple((a / np.linalg.norm(a)).tolist()) if np.linalg.norm(a) > 0 else (1.0, 0.0, 0.0),
            }
        )
    return joints


def _vector(x: float, y: float, z: float) -> str:
    return f'{{"x":{x!r},"y":{y!r},"z":{z!r}}}'


def _quaternion(x: float, y: float, z: float, w: float) -> str:
    return f'{{"x":{x!r},"y":{y!r},"z":{z!r},"w":{w!r}}}'


def _frames(parent: str, child: str) -> str:
    return f',"parent_frame_id":"{parent}","child_frame_id":"{child}","translation":'


class LinkFrames:
    """Link-frame transforms of the URDF at `urdf` for its joint angles q (rad, moving joints in file order)."""

    def __init__(self, urdf: Path) -> None:
        self.joints = urdf_joints(urdf)
        self.root = self.joints[0]["parent"]
        self.nq = sum(j["type"] in MOVING_TYPES for j in self.joints)
        # per transform, in message order: a fixed joint's JSON after its timestamp (base -> robot/<root> first,
        # the identity), or a moving joint's (JSON up to its rotation, origin quaternion x y z w, unit axis)
        identity = _frames("base", FRAME_PREFIX + self.root) + _vector(0.0, 0.0, 0.0)
        self._parts: list = [identity + ',"rotation":' + _quaternion(0.0, 0.0, 0.0, 1.0) + "}"]
        for j in self.joints:
            q0 = tuple(quaternion_from_rotation(rpy_matrix(j["rpy"])).tolist())
            frames = _frames(FRAME_PREFIX + j["parent"], FRAME_PREFIX + j["child"])
            if j["type"] in MOVING_TYPES:
                self._parts.append((frames + _vector(*j["xyz"]), q0, j["axis"]))
            else:
                self._parts.append(frames + _vector(*j["xyz"]) + ',"rotation":' + _quaternion(*q0) + "}")

    def message(self, q, t_s: float) -> bytes:
        """The foxglove.FrameTransforms message (JSON bytes) at joint angles `q` (rad, a sequence of `nq`) and
        robot time `t_s` (s); ValueError naming `q_rad` for angles that do not fit."""
        try:
            q = [] if isinstance(q, (str, bytes)) else [float(v) for v in q]
        except (TypeError, ValueError):
            q = []
        if len(q) != self.nq or not all(math.isfinite(v) for v in q):
            raise ValueError(f"joints: field 'q_rad' must be {self.nq} finite angles, got {q!r}")
        stamp = foxglove_time(t_s)
        head = f'{{"timestamp":{{"sec":{stamp["sec"]},"nsec":{stamp["nsec"]}}}'
        out, i = [], 0
        for part in self._parts:
            if isinstance(part, str):
                out.append(head + part)
                continue
            frames, (x0, y0, z0, w0), (ax, ay, az) = part  # the origin's quaternion times the turn's
            s, c = math.sin(0.5 * q[i]), math.cos(0.5 * q[i])
            i += 1
            bx, by, bz = ax * s, ay * s, az * s
            x, y, z, w = (
                w0 * bx + x0 * c + y0 * bz - z0 * by,
                w0 * by - x0 * bz + y0 * c + z0 * bx,
                w0 * bz + x0 * by - y0 * bx + z0 * c,
                w0 * c - x0 * bx - y0 * by - z0 * bz,
            )
            out.append(f'{head}{frames},"rotation":{_quaternion(x, y, z, w)}}}')
        return ('{"transforms":[' + ",".join(out) + "]}").encode()


__all__ = ["FRAME_PREFIX", "MOVING_TYPES", "ROBOT_TF_TOPIC", "SCHEMA", "SCHEMA_NAME", "LinkFrames", "urdf_joints"]
