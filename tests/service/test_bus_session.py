"""The Zenoh bus on loopback: config validation, publishers, rate limits, liveliness, heartbeat, e-stop."""

from __future__ import annotations

import json

import numpy as np
import pytest

from bus_testnet import ROBOT, loopback_endpoint, robot_and_client, send_until, wait_until
from rus_service import bus, bus_keys
from rus_service.bus import BusConfig, HeartbeatMonitor, RateLimiter, TopicPublisher, UsImagePublisher


@pytest.fixture()
def net():
    robot, client, ep = robot_and_client()
    yield robot, client
    client.close()
    robot.close()


def _get(zc, key):
    return json.loads(zc.get_json(key))


class FakeClock:
    def __init__(self):
        self.ns = 0

    def __call__(self) -> int:
        return self.ns


# ---------------------------------------------------------------------------------------------- config


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"mode": "broker"}, "mode"),
        ({"robot": "bad/name"}, "robot"),
        ({"listen": ("http/127.0.0.1:80",)}, "listen"),
        ({"listen": "tcp/127.0.0.1:7447"}, "listen"),
        ({"connect": ("tcp",)}, "connect"),
        ({"user": "operator"}, "user/password"),
        ({"user": "op erator", "password": "x"}, "user"),
        ({"user": "operator", "password": "a:b"}, "password"),
        ({"credentials_file": "/nonexistent/credentials.txt"}, "credentials_file"),
        ({"tls_certificate": "/nonexistent/robot.crt", "tls_private_key": "/nonexistent/robot.key"}, "tls_certificate"),
        ({"tls_mutual": True}, "tls_mutual"),
        ({"listen": ("tls/127.0.0.1:7448",)}, "listen"),
        ({"multicast_scouting": "yes"}, "multicast_scouting"),
    ],
)
def test_bus_config_rejects_bad_values_naming_the_field(kwargs, field):
    with pytest.raises(ValueError, match=f"^{field}"):
        BusConfig(**kwargs)


def test_bus_config_from_mapping_rejects_unknown_key_and_builds_known():
    with pytest.raises(ValueError, match=r"bus\.listen_on"):
        BusConfig.from_mapping({"listen_on": ["tcp/127.0.0.1:7447"]})
    cfg = BusConfig.from_mapping({"robot": "cell1", "mode": "client", "connect": ["tcp/127.0.0.1:7447"]})
    assert cfg.connect == ("tcp/127.0.0.1:7447",)
    zc = cfg.to_zenoh_config()
    assert _get(zc, "mode") == "client"
    assert _get(zc, "connect/endpoints") == ["tcp/127.0.0.1:7447"]
    assert _get(zc, "scouting/multicast/enabled") is False
    # no lazily grown shared-memory pool: its /dev/shm descriptors opened mid-session in a long-running daemon
    assert _get(zc, "transport/shared_memory/transport_optimization/enabled") is False


def test_deploy_config_is_the_base_and_fields_override_it(tmp_path):
    creds = tmp_path / "credentials.txt"
    creds.write_text("viewer:v\n")
    cfg = BusConfig(
        listen=("tcp/127.0.0.1:17447",), credentials_file=str(creds), zenoh_config_file="deploy/zenoh/robot-pc.json5"
    )
    zc = cfg.to_zenoh_config()
    assert _get(zc, "listen/endpoints") == ["tcp/127.0.0.1:17447"]
    assert _get(zc, "mode") == "peer"  # from the file
    assert _get(zc, "transport/shared_memory/transport_optimization/enabled") is False
    client = BusConfig(
        zenoh_config_file="deploy/zenoh/viewer.json5", connect=("tcp/127.0.0.1:17447",), user="viewer", password="pw"
    ).to_zenoh_config()
    assert _get(client, "mode") == "client"
    assert _get(client, "connect/endpoints") == ["tcp/127.0.0.1:17447"]
    assert _get(client, "transport/auth/usrpwd/user") == "viewer"
    assert _get(zc, "transport/auth/usrpwd/dictionary_file") == str(creds)
    assert _get(zc, "access_control/enabled") is True
    assert _get(zc, "access_control/default_permission") == "deny"


def test_open_session_rejects_non_config():
    with pytest.raises(ValueError, match="cfg"):
        bus.open_session({"mode": "peer"})


# ---------------------------------------------------------------------------------------------- publishers


def test_json_round_trip_with_numpy_fields(net):
    robot, client = net
    got = []
    client.declare_subscriber(bus_keys.topic_key(ROBOT, "joints"), lambda s: got.append(s))
    pub = TopicPublisher(robot, ROBOT, "joints")
    q = np.linspace(-1.0, 1.0, 7)
    assert send_until(lambda: pub.publish({"t_s": 0.5, "q_rad": q}), lambda: bool(got))
    msg = bus.decode_sample("joints", got[0])
    assert msg["q_rad"] == pytest.approx(q.tolist())
    assert msg["t_s"] == 0.5 and isinstance(msg["stamp_ns"], int)
    assert str(got[0].encoding).startswith("application/json")


def test_bad_messages_raise_and_publish_nothing(net):
    robot, client = net
    got = []
    client.declare_subscriber(bus_keys.topic_key(ROBOT, "wrench"), lambda s: got.append(s))
    pub = TopicPublisher(robot, ROBOT, "wrench")
    with pytest.raises(ValueError, match=r"wrench\.t_s"):
        pub.publish({"wrench_tool": [0.0] * 6})
    with pytest.raises(ValueError, match="finite JSON"):
        pub.publish({"t_s": 1.0, "wrench_tool": [float("nan")] * 6})
    with pytest.raises(ValueError, match="topic"):
        TopicPublisher(robot, ROBOT, "us_image")
    with pytest.raises(ValueError, match="unknown topic"):
        TopicPublisher(robot, ROBOT, "nonsense")
    # a good message afterwards is the only one that arrives
    assert send_until(lambda: pub.publish({"t_s": 2.0, "wrench_tool": [1.0] * 6}), lambda: bool(got))
    assert all(bus.decode_sample("wrench", s)["t_s"] == 2.0 for s in got)


def test_us_image_raw_pixels_with_json_attachment(net):
    robot, client = net
    got = []
    client.declare_subscriber(bus_keys.topic_key(ROBOT, "us_image"), lambda s: got.append(s))
    clock = FakeClock()
    pub = UsImagePublisher(robot, ROBOT, clock_ns=clock)
    pixels = np.random.default_rng(3).integers(0, 256, size=(48, 32), dtype=np.uint8)
    T = np.eye(4)
    T[:3, 3] = [0.5, 0.0, 0.2]

    def send():
        clock.ns += 200_000_000  # 5 Hz, below the 20 Hz limit: never dropped
        assert pub.publish(pixels, t_s=1.25, seq=7, pixel_spacing_m=(1e-4, 2e-4), T_base_image=T)

    assert send_until(send, lambda: bool(got))
    msg = bus.decode_sample("us_image", got[0])
    assert np.array_equal(msg["pixels"], pixels)
    assert (msg["width"], msg["height"], msg["seq"]) == (32, 48, 7)
    assert msg["pixel_spacing_m"] == [1e-4, 2e-4]
    assert np.allclose(msg["T_base_image"], T)
    with pytest.raises(ValueError, match="pixels"):
        pub.publish(pixels.astype(np.float32), t_s=1.0, seq=8, pixel_spacing_m=(1e-4, 1e-4), T_base_image=T)
    with pytest.raises(ValueError, match="T_base_image"):
        pub.publish(pixels, t_s=1.0, seq=8, pixel_spacing_m=(1e-4, 1e-4), T_base_image=np.eye(3))


def test_decode_us_image_rejects_size_mismatch():
    with pytest.raises(ValueError, match="width x height"):
        bus.decode_us_image(b"\x00" * 10, json.dumps({"width": 4, "height": 4}).encode())


def test_rate_limiter_keeps_average_rate_without_bursts():
    clock = FakeClock()
    limiter = RateLimiter(10.0, clock)
    passed = []
    for i in range(1000):  # 1 kHz calls for 1 s
        clock.ns = i * 1_000_000
        passed.append(limiter.allow())
    assert sum(passed) == 10
    gaps = np.diff(np.flatnonzero(passed))
    assert np.all(gaps == 100)
    clock.ns = 10_000_000_000  # after a long idle time: one message, not a burst
    assert limiter.allow() and not limiter.allow()
    with pytest.raises(ValueError, match="max_rate_hz"):
        RateLimiter(0.0)


def test_us_image_is_limited_to_20_hz_by_default_and_a_jittered_10_hz_stream_passes_whole(net):
    robot, _ = net
    clock = FakeClock()
    pub = UsImagePublisher(robot, ROBOT, clock_ns=clock)
    frame = np.zeros((4, 4), np.uint8)
    sent = 0
    for i in range(300):  # 40 Hz frames for 7.5 s
        clock.ns = int(i * 1e9 / 40)
        sent += pub.publish(frame, t_s=i / 40, seq=i, pixel_spacing_m=(1e-4, 1e-4), T_base_image=np.eye(4))
    assert sent == 150
    jitter = np.random.default_rng(5).uniform(-0.02, 0.02, 100)  # the procedure's 10 Hz, +-20 ms of wall time
    clock.ns += 10_000_000_000
    start, sent = clock.ns, 0
    for i in range(100):
        clock.ns = start + int((i * 0.1 + jitter[i]) * 1e9)
        sent += pub.publish(frame, t_s=i / 10, seq=i, pixel_spacing_m=(1e-4, 1e-4), T_base_image=np.eye(4))
    assert sent == 100


# ---------------------------------------------------------------------------------------------- liveliness


def test_liveliness_token_seen_and_lost_when_the_session_closes():
    ep = loopback_endpoint()
    watcher = bus.open_session(BusConfig(robot=ROBOT, listen=(ep,)))
    events = []
    bus.watch_alive(watcher, ROBOT, events.append)
    daemon = bus.open_session(BusConfig(robot=ROBOT, mode="client", connect=(ep,)))
    try:
        token = bus.declare_alive(daemon, ROBOT)  # keep it: a dropped token is undeclared
        assert wait_until(lambda: events == [True])
        daemon.close()
        assert wait_until(lambda: events == [True, False])
        del token
    finally:
        watcher.close()


def test_liveliness_history_reports_an_existing_token(net):
    robot, client = net
    token = bus.declare_alive(robot, ROBOT)
    replies = []
    assert send_until(
        lambda: replies.extend(client.liveliness().get(bus_keys.liveliness_key(ROBOT), timeout=0.5)),
        lambda: bool(replies),
    )
    assert str(replies[0].ok.key_expr) == bus_keys.liveliness_key(ROBOT)
    token.undeclare()


# ---------------------------------------------------------------------------------------------- heartbeat


def test_heartbeat_counts_and_monitor_sees_a_stuck_loop(net):
    robot, client = net
    clock = FakeClock()
    monitor = HeartbeatMonitor(timeout_s=1.0, clock_ns=clock)
    received = []

    def on_sample(sample):
        msg = bus.decode_sample("heartbeat", sample)
        received.append(msg)
        monitor.on_message(msg)

    client.declare_subscriber(bus_keys.topic_key(ROBOT, "heartbeat"), on_sample)
    hb = bus.Heartbeat(robot, ROBOT)
    assert not monitor.alive()
    assert send_until(lambda: hb.beat(t_s=hb.app_seq * 0.1), lambda: len(received) >= 3)
    seqs = [m["app_seq"] for m in received]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    assert monitor.alive()
    clock.ns += 2_000_000_000  # the loop stopped beating for 2 s: the session may live on
    assert not monitor.alive()
    monitor.on_message({"app_seq": received[-1]["app_seq"]})  # a repeated count is not progress
    assert not monitor.alive()
    monitor.on_message({"app_seq": received[-1]["app_seq"] + 1})
    assert monitor.alive()
    with pytest.raises(ValueError, match="app_seq"):
        monitor.on_message({"app_seq": "1"})


# ---------------------------------------------------------------------------------------------- e-stop


def test_estop_callback_called_for_json_and_for_garbage(net):
    robot, client = net
    stops = []
    bus.subscribe_estop(robot, ROBOT, stops.append)
    assert send_until(lambda: bus.send_estop(client, ROBOT, "operator pressed stop"), lambda: bool(stops))
    assert stops[0]["reason"] == "operator pressed stop" and stops[0]["source"] == "operator"
    n = len(stops)
    client.put(bus_keys.estop_key(ROBOT), b"\xff not json")
    assert wait_until(lambda: len(stops) > n)
    assert stops[-1]["reason"] == "unreadable e-stop payload" and stops[-1]["raw_len"] == 10


def test_estop_callback_failure_does_not_kill_the_subscriber(net):
    robot, client = net
    calls = []

    def failing(msg):
        calls.append(msg)
        raise RuntimeError("handler bug")

    bus.subscribe_estop(robot, ROBOT, failing)
    assert send_until(lambda: bus.send_estop(client, ROBOT, "a"), lambda: len(calls) >= 1)
    k = len(calls)
    assert send_until(lambda: bus.send_estop(client, ROBOT, "b"), lambda: len(calls) > k)
