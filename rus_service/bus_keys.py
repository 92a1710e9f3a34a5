"""Zenoh key expressions of rus-service, version 1. The one place they are spelled.

Layout: `rus/@v1/<robot>/<group>/<name>`; RPC under `rus/@v1/<robot>/@rpc/<method>`.
Payloads are JSON (UTF-8) unless a topic says otherwise; every message carries `t_s` (robot or
simulated time, s) and `stamp_ns` (host monotonic ns). See docs/interfaces.md for the fields.
"""

from __future__ import annotations

import re

PREFIX = "rus/@v1"
SCHEMA_VERSION = 1
_ROBOT_NAME = re.compile(r"^[A-Za-z0-9_-]{1,64}$")

# Streams, published by the daemon. Value: (key suffix, JSON fields, default rate note)
TOPICS: dict[str, str] = {
    "joints": "state/joints",  # q_rad[7], tau_measured_nm[7], tau_commanded_nm[7] — [publish] state_rate_hz (100 Hz)
    "tool_pose": "state/tool_pose",  # T_base_tool (4x4 row-major), frame names — [publish] state_rate_hz (100 Hz)
    "wrench": "state/wrench",  # wrench_tool [Fx Fy Fz N, Tx Ty Tz Nm] (tool frame) — [publish] state_rate_hz (100 Hz)
    "safety": "state/safety",  # tripped, reason, detail, limits summary — [publish] state_rate_hz (100 Hz)
    "timing": "state/timing",  # cycle counters, late cycles, compute_us p50/p99 — 10 Hz
    "control": "state/control",  # batched 1 kHz control data (arrays per field) — 10 Hz batches
    "scan_state": "scan/state",  # state, previous, reason — on change
    "scan_progress": "scan/progress",  # stage, line index, fraction 0..1, operation id — >= 5 Hz
    "tactile_cloud": "scan/tactile_cloud",  # points_m (N x 3, base frame), labels
    "template_registered": "scan/template_registered",  # points_m in base frame after registration
    "path_planned": "scan/path_planned",  # waypoints_m (N x 3), frame
    "path_mapped": "scan/path_mapped",  # waypoints_m (N x 3, base frame), probe normals
    "us_image": "us/image",  # payload: raw uint8 pixels; attachment JSON (width, height, seq, t_s, pixel_spacing_m, T_base_image)
    "events": "events",  # level, code, message
    "heartbeat": "heartbeat",  # app_seq, t_s: the application loop's own heartbeat (a stuck loop stops it)
    "audit": "audit",  # method, caller {user, role, via, verified}, ok, code: every controlling or refused RPC
    "respiration": "state/respiration",  # displacement_m (base, from end-exhale), phase 0..1, rate_hz, amplitude_m, confidence — 1 Hz
    # simulation only, for evaluation (the product never reads it): the simulated chest's true breathing
    "breathing_truth": "sim/breathing_truth",  # displacement_m (base), velocity_m_s, phase 0..1 — 25 Hz
}

RPC_METHODS = (
    "status",
    "session.start",
    "session.pause",
    "session.resume",
    "session.abort",
    "corners.set",
    "template.load",
    "params.get",
    "params.set",
    "estop.reset",
    "tool.confirm",
    "placement.check",
    "session.heartbeat",
    "session.release",
    "session.report",
)
# Methods that move the robot or clear a stop: only the operator role may call them (deploy/zenoh ACL; the daemon
# checks each request's credentials too, and takes estop.reset / tool.confirm from its station only: rus_service.auth).
MOTION_RPC_METHODS = (
    "session.start",
    "session.pause",
    "session.resume",
    "session.abort",
    "corners.set",
    "template.load",
    "params.set",
    "estop.reset",
    "tool.confirm",
    "session.heartbeat",
    "session.release",
)
ESTOP_SUFFIX = "@estop"  # a put on this key stops the robot at once (any authenticated user)
LIVELINESS_SUFFIX = "@alive"


def check_robot_name(robot: str) -> str:
    if not isinstance(robot, str) or not _ROBOT_NAME.match(robot):
        raise ValueError(f"robot name must match {_ROBOT_NAME.pattern}, got {robot!r}")
    return robot


def topic_key(robot: str, topic: str) -> str:
    try:
        suffix = TOPICS[topic]
    except KeyError:
        raise ValueError(f"unknown topic {topic!r}; known: {sorted(TOPICS)}") from None
    return f"{PREFIX}/{check_robot_name(robot)}/{suffix}"


def rpc_key(robot: str, method: str) -> str:
    if method not in RPC_METHODS:
        raise ValueError(f"unknown RPC method {method!r}; known: {list(RPC_METHODS)}")
    return f"{PREFIX}/{check_robot_name(robot)}/@rpc/{method}"


def rpc_wildcard(robot: str) -> str:
    return f"{PREFIX}/{check_robot_name(robot)}/@rpc/*"


def estop_key(robot: str) -> str:
    return f"{PREFIX}/{check_robot_name(robot)}/{ESTOP_SUFFIX}"


def liveliness_key(robot: str) -> str:
    return f"{PREFIX}/{check_robot_name(robot)}/{LIVELINESS_SUFFIX}"


def all_streams(robot: str) -> str:
    """Key expression matching every stream of one robot (what the recorder subscribes to)."""
    return f"{PREFIX}/{check_robot_name(robot)}/**"
