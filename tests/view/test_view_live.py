"""`rus view` against a robot on loopback, seen by an independent WebSocket client (tests/view_client.py).

The robot side is the deploy daemon config (usrpwd, access control default deny) with the RPC test cell
and seeded samples of every topic (tests/view_testrobot.py); the bridge joins it as a Zenoh client with the
viewer's or the operator's credentials, exactly as on an operator station.
"""

from __future__ import annotations

import asyncio
import base64
import json
import subprocess
import sys

import numpy as np
import pytest

from bus_testnet import wait_until
from rus_service import bus_keys
from rus_service.control.robot_model import load as load_robot_model
from rus_service.operator_client import client_bus_config
from rus_service.recording.writer import TF_TOPIC, channel_definitions, schema_data
from rus_service.view.live import ASSET_DIR, ASSET_PREFIX, LiveView
from rus_service.view.robot_frames import FRAME_PREFIX, ROBOT_TF_TOPIC
from view_client import FoxgloveClient
from view_testrobot import PASSWORDS, TestRobot, rpc_credential, write_credentials

ROBOT = "lbr1"


@pytest.fixture(scope="module")
def credentials(tmp_path_factory):
    return write_credentials(tmp_path_factory.mktemp("zenoh") / "credentials.txt")


@pytest.fixture(scope="module")
def robot(credentials):
    r = TestRobot(ROBOT, credentials).start()
    yield r
    r.stop()


def bridge(
    robot: TestRobot,
    user: str,
    rpc_user: str | None,
    password: str | None = None,
    robot_name: str = ROBOT,
    said: list | None = None,
    timeout_s: float = 10.0,
) -> LiveView:
    """A bridge joining the bus as Zenoh user `user` and signing its RPCs as `rpc_user` (None: anonymous)."""
    cfg = client_bus_config(robot_name, [robot.endpoint], user=user, password=password or PASSWORDS[user])
    credential = rpc_credential(rpc_user) if rpc_user is not None else None
    return LiveView(
        cfg, credential=credential, port=0, connect_timeout_s=timeout_s, say=(said.append if said is not None else None)
    ).start()


@pytest.fixture(scope="module")
def viewer(robot):
    view = bridge(robot, "viewer", "viewer")
    yield view
    view.stop()


@pytest.fixture(scope="module")
def operator(robot):
    view = bridge(robot, "operator", "operator")
    yield view
    view.stop()


def run(coro):
    return asyncio.run(coro)


def key(topic: str) -> str:
    return bus_keys.topic_key(ROBOT, topic)


# ---------------------------------------------------------------------------------------------- streams


def test_server_info_and_every_recorder_channel_with_its_schema(viewer):
    async def go():
        client = await FoxgloveClient.connect(viewer.url)
        await client.close()
        return client

    client = run(go())
    info = client.server_info
    assert client.ws.subprotocol in ("foxglove.websocket.v1", "foxglove.sdk.v1")
    assert "parameters" in info["capabilities"] and "services" not in info["capabilities"]
    assert info["supportedEncodings"] == ["json"] and ROBOT in info["name"]
    expected = dict(channel_definitions(ROBOT))
    assert set(client.channels) == set(expected) | {ROBOT_TF_TOPIC}  # the log's channels + the model's frames
    for topic, channel in client.channels.items():
        assert channel["encoding"] == "json" and channel["schemaEncoding"] == "jsonschema"
        if topic == ROBOT_TF_TOPIC:
            assert channel["schemaName"] == "foxglove.FrameTransforms"
            continue
        assert channel["schemaName"] == expected[topic]
        assert json.loads(channel["schema"]) == json.loads(schema_data(expected[topic]))
    assert client.services == {}


def test_subscribed_pose_wrench_and_image_decode_to_what_the_robot_sent(viewer, robot):
    async def go():
        client = await FoxgloveClient.connect(viewer.url)
        await client.subscribe([key("tool_pose"), key("wrench"), key("us_image"), TF_TOPIC])
        for topic in (key("tool_pose"), key("wrench"), key("us_image")):
            await client.wait_messages(topic, 3)
        await client.close()
        return client

    client = run(go())
    poses, wrenches, images = (client.received(key(t)) for t in ("tool_pose", "wrench", "us_image"))
    assert len(poses) >= 3 and len(wrenches) >= 3 and len(images) >= 3
    for _, pose in poses:
        t_s = pose["timestamp"]["sec"] + pose["timestamp"]["nsec"] * 1e-9
        sent = json.loads(robot.sent[("tool_pose", round(t_s, 6))][0])
        T = np.asarray(sent["T_base_tool"])
        p = pose["pose"]["position"]
        assert pose["frame_id"] == "base"
        assert np.allclose([p["x"], p["y"], p["z"]], T[:3, 3])
    for _, wrench in wrenches:
        assert json.loads(robot.sent[("wrench", round(wrench["t_s"], 6))][0]) == wrench  # rus.wrench: verbatim
    for _, image in images:
        t_s = round(image["timestamp"]["sec"] + image["timestamp"]["nsec"] * 1e-9, 6)
        pixels, attachment = robot.sent[("us_image", t_s)]
        meta = json.loads(attachment)
        assert (image["width"], image["height"], image["encoding"]) == (meta["width"], meta["height"], "mono8")
        assert base64.b64decode(image["data"]) == pixels
    children = {tf["child_frame_id"] for _, tf in client.received(TF_TOPIC)}
    assert {"tool", "us_image"} <= children


def test_a_channel_no_client_subscribed_to_is_not_converted(viewer):
    async def go():
        client = await FoxgloveClient.connect(viewer.url)  # the earlier tests' clients have gone by now
        before = dict(viewer.counts)
        await client.subscribe([key("wrench")])
        await client.wait_messages(key("wrench"), 3)
        await client.close()
        return before

    before = run(go())
    after = viewer.counts
    assert after[key("wrench")] >= before.get(key("wrench"), 0) + 3
    for topic in (key("joints"), key("control"), ROBOT_TF_TOPIC, key("tool_pose"), key("us_image")):
        assert after[topic] == before.get(topic, 0), topic


def _pose(transform: dict) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat([transform["rotation"][k] for k in "xyzw"]).as_matrix()
    T[:3, 3] = [transform["translation"][k] for k in "xyz"]
    return T


def test_the_robot_model_link_frames_follow_the_joint_angles(viewer, robot):
    async def go():
        client = await FoxgloveClient.connect(viewer.url)
        await client.subscribe([ROBOT_TF_TOPIC])
        await client.wait_messages(ROBOT_TF_TOPIC, 3)
        await client.close()
        return client

    client = run(go())
    model = load_robot_model("probe")
    frames = client.received(ROBOT_TF_TOPIC)
    assert len(frames) >= 3
    for _, message in frames:
        by_child = {t["child_frame_id"]: t for t in message["transforms"]}
        stamp = message["transforms"][0]["timestamp"]
        sent = json.loads(robot.sent[("joints", round(stamp["sec"] + stamp["nsec"] * 1e-9, 6))][0])
        T, frame = np.eye(4), FRAME_PREFIX + "tool"
        while frame in by_child:  # walk the tree from the tool up to `base`
            T = _pose(by_child[frame]) @ T
            frame = by_child[frame]["parent_frame_id"]
        assert frame == "base"
        np.testing.assert_allclose(T, model.T_base_frame(sent["q_rad"], "tool"), atol=1e-9)


def test_late_joiner_gets_the_latched_state_at_once(viewer, robot):
    robot.quiet()
    try:

        async def go():
            client = await FoxgloveClient.connect(viewer.url)
            await client.subscribe([key("scan_state"), key("tactile_cloud"), key("wrench")])
            await client.wait_messages(key("scan_state"), 1, 3.0)
            await client.wait_messages(key("tactile_cloud"), 1, 3.0)
            await client.pump(0.3)
            await client.close()
            return client

        client = run(go())
    finally:
        robot.resume()
    [(_, state)] = client.received(key("scan_state"))
    assert state["state"] == "TACTILE_SWEEP"
    [(_, cloud)] = client.received(key("tactile_cloud"))
    assert [f["name"] for f in cloud["fields"]] == ["x", "y", "z", "label"]
    assert client.received(key("wrench")) == []  # not latched: nothing while the robot is quiet


def test_unknown_channel_subscription_is_refused_and_the_connection_goes_on(viewer):
    async def go():
        client = await FoxgloveClient.connect(viewer.url)
        await client.subscribe([987654])
        status = await client.wait_json("status")
        await client.subscribe([key("wrench")])
        got = await client.wait_messages(key("wrench"), 1)
        await client.close()
        return status, got

    status, got = run(go())
    assert status is not None and status["level"] == 2 and "987654" in status["message"]
    assert got


# ------------------------------------------------------------------------------------- assets, parameters


def test_the_robot_model_urdf_is_an_asset(viewer):
    async def go():
        client = await FoxgloveClient.connect(viewer.url)
        found = await client.fetch_asset(ASSET_PREFIX + "iiwa7_probe.urdf", 1)
        missing = await client.fetch_asset(ASSET_PREFIX + "../rpc.py", 2)
        await client.close()
        return found, missing

    (status, error, data), (missing_status, _, _) = run(go())
    assert status == 0 and error == ""
    assert data == (ASSET_DIR / "iiwa7_probe.urdf").read_bytes() and b"<robot" in data
    assert missing_status == 1


def test_parameters_read_the_daemon_tunables_and_a_viewer_cannot_set_them(viewer, robot):
    name = "probe_force_n"
    before = dict(robot.cell.params)

    async def go():
        client = await FoxgloveClient.connect(viewer.url)
        values = await client.get_parameters([name])
        everything = await client.get_parameters([], "p2")
        await client.ws.send(
            json.dumps({"op": "setParameters", "id": "s1", "parameters": [{"name": name, "value": before[name] + 1.0}]})
        )
        refusal = await client.wait_json("status")
        await client.close()
        return values, everything, refusal

    values, everything, refusal = run(go())
    [param] = values["parameters"]
    assert param["name"] == name and param["value"] == pytest.approx(before[name])
    assert {p["name"] for p in everything["parameters"]} == set(before)
    assert refusal is not None and "read-only" in refusal["message"]
    assert robot.cell.params == before


# --------------------------------------------------------------------------------------------- services


def test_a_viewer_has_no_services_and_a_service_call_is_refused(viewer, robot):
    robot.cell.state = "TACTILE_SWEEP"

    async def go():
        client = await FoxgloveClient.connect(viewer.url)
        answer = await client.call_service(1, {}, call_id=11)
        await client.close()
        return client, answer

    client, (kind, message) = run(go())
    assert client.services == {}
    assert kind in ("failure", "status"), (kind, message)
    assert robot.cell.state == "TACTILE_SWEEP"


def test_an_operator_pauses_and_resumes_the_daemon(operator, robot):
    robot.cell.state = "TACTILE_SWEEP"

    async def go():
        client = await FoxgloveClient.connect(operator.url)
        assert "services" in client.server_info["capabilities"]
        pause = await client.call_service(client.services["session.pause"]["id"], {}, call_id=1)
        state_paused = robot.cell.state
        again = await client.call_service(client.services["session.pause"]["id"], {}, call_id=2)
        resume = await client.call_service(client.services["session.resume"]["id"], {}, call_id=3)
        await client.close()
        return pause, state_paused, again, resume

    pause, state_paused, again, resume = run(go())
    assert pause == ("ok", {"state": "PAUSED"}) and state_paused == "PAUSED"
    assert again[0] == "failure" and "INVALID_STATE" in again[1]  # the daemon's own check, named
    assert resume == ("ok", {"state": "TACTILE_SWEEP"}) and robot.cell.state == "TACTILE_SWEEP"


def test_the_role_is_the_daemons_answer_not_the_users_claim(viewer, operator, robot):
    assert (viewer.role, operator.role) == ("viewer", "operator")
    anonymous = bridge(robot, "operator", None)  # the operator's Zenoh login, no RPC credential
    try:
        assert anonymous.role == "viewer"
    finally:
        anonymous.stop()


def test_a_viewer_zenoh_user_with_operator_rpc_credentials_is_refused_by_the_bus(robot):
    robot.cell.state = "TACTILE_SWEEP"
    view = bridge(robot, "viewer", "operator")
    assert view.role == "operator"  # the daemon verified the RPC credential...
    view.rpc_timeout_s = 1.0
    view._client.default_timeout_s = 1.0
    try:

        async def go():
            client = await FoxgloveClient.connect(view.url)
            answer = await client.call_service(client.services["session.pause"]["id"], {}, call_id=1)
            await client.close()
            return answer

        kind, message = run(go())
    finally:
        view.stop()
    assert kind == "failure" and "TIMEOUT" in message  # ...but the bus's access control dropped the query
    assert robot.cell.state == "TACTILE_SWEEP"


# -------------------------------------------------------------------------------------------- bad input


def test_wrong_password_is_a_connection_error_naming_the_robot_and_user(robot):
    with pytest.raises(ConnectionError, match=r"robot 'lbr1'.*user viewer"):
        bridge(robot, "viewer", "viewer", password="wrong", timeout_s=2.0)


def test_unknown_robot_is_a_connection_error(robot):
    with pytest.raises(ConnectionError, match=r"no daemon of robot 'nosuchbot'"):
        bridge(robot, "viewer", "viewer", robot_name="nosuchbot", timeout_s=2.0)


def test_rus_view_command_exits_1_with_a_wrong_password(robot):
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "rus_service.cli",
            "view",
            "--robot",
            ROBOT,
            "--connect",
            robot.endpoint,
            "--user",
            "viewer",
            "--password",
            "wrong",
            "--port",
            "0",
            "--timeout",
            "2",
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 1, out.stderr
    assert "no daemon of robot 'lbr1'" in out.stderr


def test_a_daemon_that_goes_away_is_reported_and_the_bridge_reconnects(credentials):
    first = TestRobot(ROBOT, credentials).start()
    said: list[str] = []
    view = bridge(first, "viewer", "viewer", said=said)
    second = None
    try:

        async def go():
            nonlocal second
            client = await FoxgloveClient.connect(view.url)
            await client.subscribe([key("wrench")])
            assert await client.wait_messages(key("wrench"), 1)
            first.stop()
            warning = await client.wait_json("status", 10.0)
            count = len(client.received(key("wrench")))
            second = TestRobot(ROBOT, credentials, port=first.port).start()
            await client.pump_until(lambda: len(client.received(key("wrench"))) > count + 2, 30.0)
            resumed = len(client.received(key("wrench"))) - count
            await client.close()
            return warning, resumed

        warning, resumed = run(go())
    finally:
        view.stop()
        if second is not None:
            second.stop()
    assert warning is not None and warning["level"] == 1 and "went away" in warning["message"]
    assert any("went away" in s for s in said)
    assert wait_until(lambda: any("is back" in s for s in said), 5.0)
    assert resumed > 2
