"""Helpers of the recording tests: seeded bus samples of every topic kind (fields as bus_keys.TOPICS
describes them) and the TypeScript reader check."""

from __future__ import annotations

import json
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from rus_service import bus_keys

IMAGE_WIDTH, IMAGE_HEIGHT = 64, 48
JS_DIR = Path(__file__).resolve().parents[1] / "js"


def _transform(rng: np.random.Generator) -> list[list[float]]:
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=rng.integers(1 << 31)).as_matrix()
    T[:3, 3] = rng.uniform(-0.5, 0.5, 3)
    return T.tolist()


def _fields(topic: str, i: int, rng: np.random.Generator) -> dict:
    n = int(rng.integers(5, 40))
    if topic == "joints":
        return {
            "q_rad": rng.normal(size=7).tolist(),
            "tau_measured_nm": rng.normal(size=7).tolist(),
            "tau_commanded_nm": rng.normal(size=7).tolist(),
        }
    if topic == "tool_pose":
        return {"T_base_tool": _transform(rng), "frame": "base", "child_frame": "tool"}
    if topic == "wrench":
        return {"wrench_tool": rng.normal(size=6).tolist()}
    if topic == "safety":
        return {"tripped": False, "reason": "", "detail": "", "limits": {"force_n": 15.0}}
    if topic == "timing":
        return {"cycles": i * 100, "late_cycles": 0, "compute_us_p50": 80.0, "compute_us_p99": 150.0}
    if topic == "control":
        return {"t_batch_s": [0.001 * k for k in range(100)], "tau_commanded_nm": rng.normal(size=(100, 7)).tolist()}
    if topic == "scan_state":
        return {"state": "TACTILE_SWEEP", "previous": "PLAN_TACTILE", "reason": "plan ready"}
    if topic == "scan_progress":
        return {"stage": "TACTILE_SWEEP", "line_index": i % 8, "fraction": (i % 100) / 100, "operation_id": "op-1"}
    if topic == "tactile_cloud":
        return {
            "points_m": rng.uniform(-0.1, 0.1, (n, 3)).tolist(),
            "labels": rng.integers(0, 2, n).tolist(),
            "frame": "base",
        }
    if topic == "template_registered":
        return {"points_m": rng.uniform(-0.1, 0.1, (n, 3)).tolist(), "frame": "base", "T_base_phantom": _transform(rng)}
    if topic in ("path_planned", "path_mapped"):
        return {
            "waypoints_m": rng.uniform(-0.1, 0.1, (n, 3)).tolist(),
            "frame": "base",
            "normals": np.tile([0.0, 0.0, -1.0], (n, 1)).tolist(),
        }
    if topic == "events":
        return {"level": "info", "code": "line_done", "message": f"line {i} done"}
    if topic == "heartbeat":
        return {"app_seq": i}
    if topic == "audit":
        return {
            "method": "session.start",
            "endpoint": "network",
            "ok": i % 2 == 0,
            "code": None,
            "message": "",
            "caller": {"user": "operator", "role": "operator", "via": "network", "verified": True},
        }
    if topic == "respiration":
        return {
            "displacement_m": rng.normal(0.0, 1e-3, 3).tolist(),
            "phase": (i % 10) / 10,
            "rate_hz": 0.25,
            "amplitude_m": 0.004,
            "confidence": 0.8,
            "breaths": i,
            "frames": 30 * i,
        }
    if topic == "breathing_truth":
        return {
            "displacement_m": rng.normal(0.0, 1e-3, 3).tolist(),
            "velocity_m_s": rng.normal(0.0, 1e-3, 3).tolist(),
            "phase": (i % 10) / 10,
        }
    if topic == "estop":
        return {"source": "test"}
    raise AssertionError(topic)


def bus_samples(robot: str, per_topic: int, seed: int) -> list[tuple[str, str, bytes, bytes | None]]:
    """`per_topic` samples of every topic and the e-stop key, interleaved: (topic, key, payload, attachment)."""
    rng = np.random.default_rng(seed)
    samples = []
    for i in range(per_topic):
        for topic in [*bus_keys.TOPICS, "estop"]:
            key = bus_keys.estop_key(robot) if topic == "estop" else bus_keys.topic_key(robot, topic)
            stamps = {"t_s": 0.01 * i, "stamp_ns": time.monotonic_ns()}
            if topic == "us_image":
                pixels = rng.integers(0, 256, IMAGE_WIDTH * IMAGE_HEIGHT, dtype=np.uint8).tobytes()
                attachment = {
                    "width": IMAGE_WIDTH,
                    "height": IMAGE_HEIGHT,
                    "seq": i,
                    **stamps,
                    "pixel_spacing_m": 1e-4,
                    "T_base_image": _transform(rng),
                }
                samples.append((topic, key, pixels, json.dumps(attachment).encode()))
            else:
                samples.append((topic, key, json.dumps({**stamps, **_fields(topic, i, rng)}).encode(), None))
    return samples


def expected_tf_count(per_topic: int) -> int:
    """FrameTransforms the writer derives: T_base_tool, T_base_phantom, T_base_image per round."""
    return 3 * per_topic


def node_counts(path) -> dict:
    """What tests/js/read_mcap.mjs (the @mcap/core indexed reader) reports for a file; skips if not installed."""
    if shutil.which("node") is None or not (JS_DIR / "node_modules" / "@mcap" / "core").is_dir():
        pytest.skip("the TypeScript reader is not installed: run `npm ci --prefix tests/js`")
    result = subprocess.run(
        ["node", str(JS_DIR / "read_mcap.mjs"), str(path)], capture_output=True, text=True, timeout=60
    )
    return json.loads(result.stdout)
