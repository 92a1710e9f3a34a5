"""The daemon's tunables (`params.set`): each bounded and cross-checked against the force trip and the cell's
configured ceiling, the replies as docs/interfaces.md shows them; `session.start` waits for the previous
session's worker. An in-process daemon on the robot PC's factory (its devices not started)."""

import threading
import time
from dataclasses import replace

import numpy as np
import pytest

from bus_testnet import free_port, wait_until
from rus_service import bus_keys
from rus_service import daemon as daemon_module
from rus_service.config import Config
from rus_service.daemon import Daemon
from rus_service.hardware_session import HardwareSessionFactory
from rus_service.rpc import TUNABLE_PARAMS, InvalidParams, InvalidState

CORNERS = {"corners_source": "operator", "corners_m": [[0.0] * 3] * 4}


@pytest.fixture
def daemon(tmp_path):
    cfg = Config()
    cfg = replace(
        cfg,
        bus=replace(cfg.bus, listen=(f"tcp/127.0.0.1:{free_port()}",)),
        recording=replace(cfg.recording, enabled=False),
    )
    d = Daemon(cfg, tmp_path, HardwareSessionFactory(cfg), insecure=True)  # loopback; auth is test_rpc_security's
    yield d
    d.shutdown()


def test_params_replies_and_cross_checks(daemon):
    got = daemon._handlers()["params.get"]({})["params"]
    assert set(got) == set(TUNABLE_PARAMS)
    assert got["contact_force_limit_n"] == {"value": 10.0, "unit": "N", "min": 5.0, "max": 35.0}
    with pytest.raises(InvalidParams, match="contact_force_limit_n.*control.max_force_n"):
        daemon._params_set({"name": "contact_force_limit_n", "value": 20.0})  # above the cell's ceiling
    with pytest.raises(InvalidParams, match="tactile_force_n 9.0 N \\+ 2.0 N margin"):
        daemon._params_set({"name": "tactile_force_n", "value": 9.0})
    assert daemon._params_set({"name": "contact_force_limit_n", "value": 6.0}) == {
        "name": "contact_force_limit_n",
        "value": 6.0,
        "previous": 10.0,
    }
    with pytest.raises(InvalidParams, match="probe_force_n 5.0 N"):
        daemon._params_set({"name": "probe_force_n", "value": 5.0})
    with pytest.raises(InvalidParams, match="contact_force_limit_n"):
        daemon._params_set({"name": "contact_force_limit_n", "value": 4.9 + 0.0})  # 3 N set-points + 2 N
    assert daemon.params["probe_force_n"] == 3.0 and daemon.params["contact_force_limit_n"] == 6.0


def test_session_start_waits_for_the_previous_worker_or_refuses(daemon, monkeypatch):
    def not_commanding(corners_source):
        raise ValueError("the robot is not commanding")

    monkeypatch.setattr(daemon.factory, "check_start", not_commanding)  # the check after the wait
    daemon.worker = threading.Thread(target=time.sleep, args=(0.3,))
    daemon.worker.start()
    with pytest.raises(InvalidState, match="not commanding"):
        daemon._session_start(CORNERS)
    assert not daemon.worker.is_alive()
    monkeypatch.setattr(daemon_module, "PREVIOUS_WORKER_WAIT_S", 0.05)
    daemon.worker = threading.Thread(target=time.sleep, args=(1.0,))
    daemon.worker.start()
    with pytest.raises(InvalidState, match="still writing its report"):
        daemon._session_start(CORNERS)
    daemon.worker.join()


def test_a_device_the_factory_cannot_open_faults_the_session_under_its_own_name(tmp_path, monkeypatch):
    """A SessionFault from the factory's open (a frame grabber gone) is the session's fault reason and its
    outcome's, not an 'internal error'. The robot PC's daemon with a template of its folder, past the robot
    check."""
    import json

    from rus_service.session_types import SessionFault
    from template_files import small_template_doc

    def grabber_gone(seed, random_pose, put_state):
        raise SessionFault("frame grabber /dev/video0: No such device")

    (tmp_path / "templates").mkdir()
    (tmp_path / "templates" / "small.json").write_text(json.dumps(small_template_doc()))
    cfg = Config()
    cfg = replace(
        cfg,
        bus=replace(cfg.bus, listen=(f"tcp/127.0.0.1:{free_port()}",)),
        recording=replace(cfg.recording, enabled=False),
        template=replace(cfg.template, dir=str(tmp_path / "templates"), default="small"),
    )
    d = Daemon(cfg, tmp_path, HardwareSessionFactory(cfg), insecure=True)
    try:
        monkeypatch.setattr(d.factory, "check_start", lambda corners_source: None)
        monkeypatch.setattr(d.factory, "open", grabber_gone)
        operation_id = d._session_start(CORNERS)["operation_id"]
        d.worker.join(30.0)
        assert d.sm.state.value == "FAULT"
        assert d.sm.fault_reason == "frame grabber /dev/video0: No such device"
        outcome = d.outcomes.get(operation_id)
        assert outcome is not None and outcome.state == "FAULT" and "frame grabber /dev/video0" in outcome.reason
    finally:
        d.shutdown()


def test_the_state_goes_out_at_publish_state_rate_hz_of_robot_time(tmp_path):
    """[publish] state_rate_hz = 50: 200 control cycles (0.2 s of robot time) put 10 joints messages on the bus,
    every 20th cycle's, which a client receives over Zenoh."""
    from types import SimpleNamespace

    from rus_service.bus import decode_json
    from rus_service.control.core import CycleOutput
    from rus_service.operator_client import client_bus_config, connect, disconnect

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = Config()
    cfg = replace(
        cfg,
        bus=replace(cfg.bus, listen=(endpoint,)),
        recording=replace(cfg.recording, enabled=False),
        publish=replace(cfg.publish, state_rate_hz=50.0),
    )
    d = Daemon(cfg, tmp_path, HardwareSessionFactory(cfg), insecure=True)
    client = connect(client_bus_config(cfg.bus.robot, [endpoint]), timeout_s=30.0)
    got: list[float] = []
    sub = client.session.declare_subscriber(
        bus_keys.topic_key(cfg.bus.robot, "joints"),
        lambda sample: got.append(decode_json(sample.payload.to_bytes())["t_s"]),
    )
    try:
        time.sleep(0.5)  # the subscription reaches the daemon's session
        out = CycleOutput(np.zeros(7), np.eye(4), np.zeros(6), np.zeros(6), None)
        for k in range(1, 201):
            d._record_cycle(SimpleNamespace(t_s=k * 1e-3, q=np.zeros(7), tau_measured=np.zeros(7)), out)
        d.state_publisher.flush()
        assert wait_until(lambda: len(got) >= 10, timeout_s=10.0)
        time.sleep(0.2)
        assert got == pytest.approx([0.02 * i for i in range(1, 11)])
    finally:
        sub.undeclare()
        disconnect(client)
        d.shutdown()


def test_the_force_trip_and_the_config_limits_reach_the_session(tmp_path):
    """A simulated daemon (in-process cell): `contact_force_limit_n` set over params.set and `[control]`'s
    retract distance are the supervisor's in the session that starts next."""
    from sim_backend.sessions.factory import SimSessionFactory

    cfg = Config()
    cfg = replace(
        cfg,
        bus=replace(cfg.bus, listen=(f"tcp/127.0.0.1:{free_port()}",)),
        recording=replace(cfg.recording, enabled=False),
        control=replace(cfg.control, retract_distance_m=0.02),
        sim=replace(cfg.sim, transport="inprocess"),
    )
    d = Daemon(cfg, tmp_path, SimSessionFactory(cfg), insecure=True)
    try:
        d._params_set({"name": "contact_force_limit_n", "value": 6.0})
        d._params_set({"name": "probe_force_n", "value": 4.0})
        d._session_start({"corners_source": "rgbd"})
        deadline = time.monotonic() + 120.0
        while d.procedure is None or d.sm.state.value in ("IDLE", "PREPARE"):
            assert time.monotonic() < deadline and d.worker.is_alive(), (d.sm.state, d.sm.fault_reason, d.progress)
            time.sleep(0.05)
        limits = d.procedure.runner.core.supervisor.limits
        assert (limits.max_force_n, limits.retract_distance_m) == (6.0, 0.02)
        assert d.procedure.options.probe_force_n == 4.0
        with pytest.raises(InvalidState, match="while a session runs"):  # never changed mid-session
            d._params_set({"name": "contact_force_limit_n", "value": 8.0})
        d._session_abort({})
        d.worker.join(60.0)
        assert d.sm.state.value == "IDLE", d.sm.fault_reason
    finally:
        d.shutdown()
