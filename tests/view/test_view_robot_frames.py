"""The robot model's link frames (`/tf_robot`) from joint angles, without a bus: the chain of transforms the
bridge writes reaches the robot model's own forward kinematics (pinocchio), and bad input is refused."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from rus_service import bus
from rus_service.control.iiwa7_urdf import urdf_path
from rus_service.control.robot_model import load as load_robot_model
from rus_service.view.robot_frames import FRAME_PREFIX, LinkFrames


def _chain(message: dict, frame: str) -> np.ndarray:
    """Pose of the model frame `frame` in `base`, walking the message's transforms up to `base`."""
    by_child = {t["child_frame_id"]: t for t in message["transforms"]}
    T, frame = np.eye(4), FRAME_PREFIX + frame
    while frame in by_child:
        t = by_child[frame]
        step = np.eye(4)
        step[:3, :3] = Rotation.from_quat([t["rotation"][k] for k in "xyzw"]).as_matrix()
        step[:3, 3] = [t["translation"][k] for k in "xyz"]
        T, frame = step @ T, t["parent_frame_id"]
    assert frame == "base"
    return T


@pytest.mark.parametrize("tool", ["probe", "indenter"])
def test_the_link_frames_reach_the_models_flange_and_tool_at_any_joint_angles(tool):
    frames, model = LinkFrames(urdf_path(tool)), load_robot_model(tool)
    rng = np.random.default_rng(3)
    for _ in range(20):
        q = rng.uniform(-2.9, 2.9, 7)
        data = frames.message(q.tolist(), 12.345)
        message = json.loads(data)
        assert bus.encode_json(message) == data  # plain compact JSON, as the other channels
        assert {t["timestamp"]["sec"] for t in message["transforms"]} == {12}
        for frame in ("flange", "tool"):
            np.testing.assert_allclose(_chain(message, frame), model.T_base_frame(q, frame), atol=1e-12)


@pytest.mark.parametrize("q", [[0.0] * 6, [0.0] * 6 + [float("nan")], None, "1234567"])
def test_joint_angles_that_do_not_fit_the_model_are_refused_naming_the_field(q):
    with pytest.raises(ValueError, match="q_rad"):
        LinkFrames(urdf_path("probe")).message(q, 1.0)


def test_a_joint_type_the_frames_cannot_follow_is_refused_naming_the_joint(tmp_path):
    urdf = tmp_path / "slider.urdf"
    urdf.write_text(
        '<robot name="r"><link name="a"/><link name="b"/>'
        '<joint name="slide" type="prismatic"><parent link="a"/><child link="b"/><axis xyz="0 0 1"/></joint></robot>'
    )
    with pytest.raises(ValueError, match="'slide'.*prismatic"):
        LinkFrames(urdf)
