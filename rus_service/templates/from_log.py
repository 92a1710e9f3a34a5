"""`rus template build --from LOG.mcap`: a template from a tracked B-mode sweep recorded on the cell.

The MCAP log (rus_service.recording.writer) holds the frames on `.../us/image` (foxglove.RawImage, mono8,
`timestamp` = the frame's robot time) and the tracked tool pose on `.../state/tool_pose`
(foxglove.PoseInFrame in `base`, `timestamp` = robot time). With the probe mounted the tool frame is the
probe frame (docs/contracts.md), so each frame's probe pose is the tool pose interpolated at the frame's
time (linear in position, slerp in rotation). The frames go through the project's automatic bone-surface
method (`perception.us_template.compound_bone_points`), and the cloud is moved into the template frame of
the four corners (base-frame corners, as the operator or the RGB-D camera gives them) and reduced to one
point per `cell_m` cell of the top view (`uniform_template`).

The path is given, as it was planned on the cell (a 3D Slicer curve in the base frame), with the target's
depth below the surface; it is moved into the template frame with the bone.
"""

from __future__ import annotations

import base64
import json
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from rus_service.geometry.transforms import transform_points
from rus_service.perception.us_template import compound_bone_points, uniform_template
from rus_service.template_bundle import TEMPLATE_SPACING_M, TemplateBundle
from rus_service.templates.assemble import bundle_in_template_frame, source_frame
from rus_service.templates.format import template_to_doc

IMAGE_SUFFIX = "/us/image"
POSE_SUFFIX = "/state/tool_pose"
MAX_POSE_GAP_S = 0.05  # a frame farther than this from a tracked pose is left out


def _t_s(stamp: dict) -> float:
    return float(stamp["sec"]) + 1e-9 * float(stamp["nsec"])


def _image(message: dict, topic: str) -> tuple[float, np.ndarray]:
    if message["encoding"] != "mono8":
        raise ValueError(f"{topic}: encoding {message['encoding']!r}, expected mono8")
    pixels = np.frombuffer(base64.b64decode(message["data"]), dtype=np.uint8)
    return _t_s(message["timestamp"]), pixels.reshape(message["height"], message["width"])


def _pose(message: dict, topic: str) -> tuple[float, np.ndarray]:
    if message["frame_id"] != "base":
        raise ValueError(f"{topic}: frame_id {message['frame_id']!r}, expected 'base'")
    p, q = message["pose"]["position"], message["pose"]["orientation"]
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat([q["x"], q["y"], q["z"], q["w"]]).as_matrix()
    T[:3, 3] = [p["x"], p["y"], p["z"]]
    return _t_s(message["timestamp"]), T


def read_tracked_sweep(log: str | Path) -> tuple[list[tuple[float, np.ndarray]], np.ndarray, np.ndarray]:
    """(frames [(robot time s, image (H, W) uint8)], pose times (P,) s, T_base_tool (P, 4, 4)) of a log;
    ValueError naming the file, the topic and what is wrong."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    images, times, poses = [], [], []
    robots = set()
    with open(log, "rb") as f:
        try:
            for schema, channel, message in make_reader(f).iter_messages():
                topic = channel.topic
                name = schema.name if schema is not None else ""
                try:
                    if topic.endswith(IMAGE_SUFFIX) and name == "foxglove.RawImage":
                        images.append(_image(json.loads(message.data), topic))
                        robots.add(topic[: -len(IMAGE_SUFFIX)])
                    elif topic.endswith(POSE_SUFFIX) and name == "foxglove.PoseInFrame":
                        t, T = _pose(json.loads(message.data), topic)
                        times.append(t)
                        poses.append(T)
                        robots.add(topic[: -len(POSE_SUFFIX)])
                except (KeyError, TypeError, ValueError) as exc:
                    raise ValueError(f"{log}: {topic}: a message that does not fit {name} ({exc!r})") from None
        except McapError as exc:
            raise ValueError(
                f"{log}: not a readable MCAP log ({exc}); `rus log recover` rewrites a truncated one"
            ) from None
    if len(robots) > 1:
        raise ValueError(f"{log}: holds the streams of several robots ({sorted(robots)}); one sweep per log")
    if not images:
        raise ValueError(f"{log}: no B-mode frames (foxglove.RawImage on *{IMAGE_SUFFIX})")
    if len(poses) < 2:
        raise ValueError(f"{log}: {len(poses)} tracked tool poses (foxglove.PoseInFrame on *{POSE_SUFFIX}), need 2")
    order = np.argsort(times, kind="stable")
    return images, np.asarray(times)[order], np.asarray(poses)[order]


def poses_at(t_s: np.ndarray, pose_t_s: np.ndarray, T_base_tool: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(T_base_tool (F, 4, 4) interpolated at the times t_s, bool (F,) where a tracked pose is within
    MAX_POSE_GAP_S on both sides (else the pose is not used))."""
    t = np.asarray(t_s, dtype=float)
    i = np.clip(np.searchsorted(pose_t_s, t), 1, len(pose_t_s) - 1)
    t0, t1 = pose_t_s[i - 1], pose_t_s[i]
    ok = (t >= pose_t_s[0]) & (t <= pose_t_s[-1]) & (t - t0 <= MAX_POSE_GAP_S) & (t1 - t <= MAX_POSE_GAP_S)
    w = np.where(t1 > t0, (t - t0) / np.where(t1 > t0, t1 - t0, 1.0), 0.0)
    T = np.tile(np.eye(4), (len(t), 1, 1))
    T[:, :3, 3] = (1 - w)[:, None] * T_base_tool[i - 1, :3, 3] + w[:, None] * T_base_tool[i, :3, 3]
    tc = np.clip(t, pose_t_s[0], pose_t_s[-1])
    unique_t, first = np.unique(pose_t_s, return_index=True)
    if len(unique_t) < 2:
        raise ValueError("tool poses: the tracked poses share one time stamp; nothing to interpolate")
    T[:, :3, :3] = Slerp(unique_t, Rotation.from_matrix(T_base_tool[first, :3, :3]))(tc).as_matrix()
    return T, ok


def build_template_from_log(
    log,
    corners_base_m,
    path_base_m,
    *,
    name: str,
    rib_pitch_m: float,
    target_depth_m: float,
    pixel_spacing_m: float,
    cell_m: float = TEMPLATE_SPACING_M,
) -> tuple[TemplateBundle, dict]:
    """The template of a recorded sweep (module docstring) and a summary (frames used, points); the corners
    (4, 3) and the path (N, 3) in the log's base frame, m. ValueError naming the field."""
    if not pixel_spacing_m > 0:
        raise ValueError(f"pixel_spacing_m: must be > 0, got {pixel_spacing_m!r}")
    if not cell_m > 0:
        raise ValueError(f"cell_m: must be > 0, got {cell_m!r}")
    corners = np.asarray(corners_base_m, dtype=float)
    if corners.shape != (4, 3) or not np.all(np.isfinite(corners)):
        raise ValueError(f"corners: expected (4, 3) finite base-frame points, got shape {corners.shape}")
    images, pose_t, T_base_tool = read_tracked_sweep(log)
    T_probe, ok = poses_at(np.array([t for t, _ in images]), pose_t, T_base_tool)
    frames = [f for f, good in zip(images, ok) if good]
    T_probe = T_probe[ok]
    if not frames:
        raise ValueError(f"{log}: no B-mode frame has a tracked pose within {MAX_POSE_GAP_S * 1e3:.0f} ms")
    cloud_base = compound_bone_points(((image, T) for (_, image), T in zip(frames, T_probe)), pixel_spacing_m)
    if len(cloud_base) == 0:
        raise ValueError(f"{log}: no bone surface in any frame")
    T_base_template, T_template_base = source_frame(corners)
    bundle = bundle_in_template_frame(
        name,
        uniform_template(transform_points(T_template_base, cloud_base), cell_m),
        path_base_m,
        corners,
        T_base_template,
        rib_pitch_m,
        target_depth_m,
        source="us-sweep",
        source_detail=f"{Path(log).name}: {len(frames)} tracked frames, source frame the robot base, m",
    )
    template_to_doc(bundle)  # the checks of the format (TemplateError naming the field), before any write
    summary = {
        "frames": len(images),
        "frames_tracked": len(frames),
        "cloud_points": int(len(cloud_base)),
        "template_points": int(len(bundle.bone_points_m)),
        "pixel_spacing_mm": 1e3 * pixel_spacing_m,
        "cell_mm": 1e3 * cell_m,
    }
    return bundle, summary
