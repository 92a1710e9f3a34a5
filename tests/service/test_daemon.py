"""The daemon end to end: a real `rus daemon --sim` process, the operator client over Zenoh on loopback,
the MCAP recorder, the report; and its RPC handlers under malformed input.

On the default transport, the wire, the daemon's sessions go through the real-time process with the real
FRI client and Net F/T driver against the cell's emulators: here a sweep is paused, resumed and aborted that
way, and a daemon is SIGKILLed mid-session. The whole sessions with metrics run the control core in-process
(`--transport inprocess`, the same core without the wire), about 2.5 times faster: a whole session over the
wire (the main job, `rus demo`) takes 7.5 minutes on the 2-core machine with its loop spinning on a CPU of
its own, which the suite's second worker needs, so here it is opt-in (`pytest -m slow`)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from bus_testnet import credential, free_port, write_credentials
from recording_samples import node_counts
from rus_service.operator_client import (
    client_bus_config,
    disconnect,
    run_session,
    session_start_params,
    station_bus_config,
)
from rus_service.recording.logtools import log_info, log_recover
from sim_backend.demo import connect_when_up


def _raise_priority() -> None:
    """The daemon's lock-step session hands every robot cycle to the real-time process and back (twice per
    millisecond of robot time); on a CPU shared with the other test worker each hand-over would wait for a
    time slice. A robot PC's daemon runs with a raised priority too (deploy/rus-daemon.service)."""
    try:
        os.nice(-10)
    except PermissionError:
        pass


def start_daemon(out: Path, port: int, transport: str = "wire") -> subprocess.Popen:
    """The daemon with the test credentials (bus_testnet.TEST_USERS) and its station endpoint on port + 1.
    The lease timeout is raised from 2 s to 10 s: on the shared 2-core machine a starved client's heartbeat
    may lag seconds, and these tests are not about the lease (tests/test_lease_heartbeat.py is)."""
    config = out.parent / f"daemon_{port}.toml"
    config.write_text(
        f'[auth]\ncredentials_file = "{write_credentials(out.parent)}"\n'
        f'station_listen = "tcp/127.0.0.1:{port + 1}"\nlease_timeout_s = 10.0\n'
    )
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "rus_service.cli",
            "daemon",
            "--sim",
            "--config",
            str(config),
            "--transport",
            transport,
            "--phantom",
            "C",
            "--out",
            str(out),
            "--listen",
            f"tcp/127.0.0.1:{port}",
        ],
        stdout=open(out.parent / f"daemon_{port}.log", "w"),
        stderr=subprocess.STDOUT,
        start_new_session=True,
        preexec_fn=_raise_priority,
    )


def launch(tmp_path: Path, transport: str = "wire") -> tuple[Path, int, subprocess.Popen]:
    """A daemon writing into tmp_path/run, listening on a free port: (out dir, port, process)."""
    out = tmp_path / "run"
    out.mkdir()
    port = free_port()
    while not _port_free(port + 1):
        port = free_port()
    return out, port, start_daemon(out, port, transport)


def _port_free(port: int) -> bool:
    import socket

    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def join(port: int, daemon: subprocess.Popen):
    """The operator's client, with the station session (for tool.confirm and estop.reset) of the cell."""
    return connect_when_up(
        client_bus_config("iiwa", [f"tcp/127.0.0.1:{port}"]),
        daemon,
        timeout_s=90.0,
        credential=credential("operator"),
        station=station_bus_config("iiwa", f"tcp/127.0.0.1:{port + 1}"),
        station_credential=credential("station"),
    )


def wait_state(client, states, timeout_s=600.0) -> dict:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        status = client.call("status")
        if status["state"] in states:
            return status
        time.sleep(0.5)
    raise TimeoutError(f"never reached {states}")


def check_logs(out: Path) -> None:
    """The recorder closed its files on SIGTERM: an independent reader agrees with ours."""
    files = sorted((out / "log").glob("*.mcap"))
    assert files
    for f in files:
        info = log_info(f)
        assert info["summary_present"] and info["message_count"] > 0
        node = node_counts(f)
        assert "error" not in node, node
        assert node["counts"] == {c["topic"]: c["count"] for c in info["channels"]}


def whole_session_with_metrics(tmp_path, transport: str) -> None:
    out, port, daemon = launch(tmp_path, transport)
    try:
        client = join(port, daemon)
        # A whole session from the client: DONE, with the report's metrics inside the planning targets.
        events = []
        report = run_session(
            client,
            session_start_params("rgbd", seed=3, random_pose=True),
            confirm_tool=True,
            on_event=lambda kind, msg: events.append(kind),
            max_wait_s=1400.0,
        )
        m = report["metrics"]
        assert m["registration_translation_mm"] <= 1.0 and m["registration_rotation_deg"] <= 0.3
        assert m["path_hausdorff_mm"] <= 1.5
        assert "state" in events and "progress" in events
        status = client.call("status")
        assert status["state"] == "DONE" and Path(status["report_dir"], "report.html").exists()
        disconnect(client)
    finally:
        daemon.send_signal(signal.SIGTERM)
        assert daemon.wait(timeout=120) == 0
    log = (out.parent / f"daemon_{port}.log").read_text()
    assert "Traceback" not in log
    check_logs(out)


@pytest.mark.long
@pytest.mark.timeout(900)
def test_whole_session_through_the_daemon(tmp_path):
    whole_session_with_metrics(tmp_path, "inprocess")


@pytest.mark.slow  # a whole session over the wire: ~9 min
@pytest.mark.timeout(2400)
def test_whole_session_through_the_daemon_and_the_wire(tmp_path):
    whole_session_with_metrics(tmp_path, "wire")


@pytest.mark.long
@pytest.mark.timeout(900)
def test_pause_resume_and_abort_in_a_sweep_through_the_wire(tmp_path):
    out, port, daemon = launch(tmp_path)
    client = None
    try:
        client = join(port, daemon)
        poses, forces = [], []
        client.subscribe("tool_pose", lambda msg: poses.append((msg["t_s"], np.asarray(msg["T_base_tool"])[:3, 3])))
        client.subscribe("wrench", lambda msg: forces.append(msg["wrench_tool"][2]))
        client.call("session.start", session_start_params("rgbd", seed=6, random_pose=True))
        client.start_heartbeat()  # the operator keeps the session's lease
        wait_state(client, ("TACTILE_SWEEP",), timeout_s=300.0)
        deadline = time.monotonic() + 300
        while not (len(forces) > 300 and min(forces[-300:]) > 2.0):  # 3 s of robot time pressing: sweeping
            assert time.monotonic() < deadline
            time.sleep(0.2)

        def speed_m_s(after):  # tool speed over the poses since `after` (robot time)
            t0, p0 = after
            t1, p1 = poses[-1]
            return np.linalg.norm(p1 - p0) / (t1 - t0)

        def robot_s_later(seconds):  # the last pose once `seconds` of robot time have passed
            t_end = poses[-1][0] + seconds
            while poses[-1][0] < t_end:
                assert time.monotonic() < deadline
                time.sleep(0.1)
            return poses[-1]

        assert client.call("session.pause")["state"] == "PAUSED"
        paused = robot_s_later(2.0)  # the tool catches up with the frozen target (it lags ~1 mm)
        robot_s_later(2.0)  # the loop runs on: it holds
        assert speed_m_s(paused) < 0.5e-3 and forces[-1] > 2.0  # still (the sweep is 4.86 mm/s), pressing
        assert client.call("session.resume")["state"] == "TACTILE_SWEEP"
        resumed = poses[-1]
        robot_s_later(3.0)
        assert speed_m_s(resumed) > 2.5e-3  # the line goes on from there
        client.call("session.abort")
        status = wait_state(client, ("IDLE",), timeout_s=120.0)
        assert status["safety"]["tripped"] is False
        time.sleep(1.0)
        assert forces[-1] < 0.5, "after the abort the tool must not press"
    finally:
        if client is not None:
            disconnect(client)  # an open session's threads would keep the test process alive
        daemon.send_signal(signal.SIGTERM)
        assert daemon.wait(timeout=120) == 0
    assert "Traceback" not in (out.parent / f"daemon_{port}.log").read_text()


@pytest.mark.long
@pytest.mark.timeout(1200)
def test_estop_while_the_probe_scans_faults_retracts_and_resets(tmp_path):
    out, port, daemon = launch(tmp_path, transport="inprocess")
    try:
        client = join(port, daemon)
        # A session e-stopped while the probe scans: FAULT with the reason, the probe lifted off.
        wrenches = []
        client.subscribe("wrench", lambda msg: wrenches.append(msg["wrench_tool"][2]))
        # Two lines (the soak's short session) reach the probe in a third of the default's time.
        client.call("session.start", session_start_params("rgbd", seed=1, lines=2))
        client.start_heartbeat()  # the operator keeps the session's lease
        deadline = time.monotonic() + 600
        while client.call("status")["awaiting_tool"] != "probe":
            assert time.monotonic() < deadline
            time.sleep(0.5)
        client.call("tool.confirm", {"tool": "probe"})
        while not (wrenches and wrenches[-1] > 2.0):  # the probe presses at ~3 N
            assert time.monotonic() < deadline
            time.sleep(0.2)
        client.estop("test e-stop during US_SCAN")
        status = wait_state(client, ("FAULT",), timeout_s=60.0)
        assert status["fault_reason"].startswith("estop") and status["safety"]["reason"] == "estop"
        n = len(wrenches)
        time.sleep(1.0)
        assert wrenches[-1] < 0.5 and len(wrenches) >= n, "after the trip the probe must not press"
        with pytest.raises(Exception):
            client.call("session.start", session_start_params("rgbd"))
        client.call("estop.reset")
        assert client.call("status")["state"] == "IDLE"
        disconnect(client)
    finally:
        daemon.send_signal(signal.SIGTERM)
        assert daemon.wait(timeout=120) == 0
    check_logs(out)


@pytest.mark.long
@pytest.mark.timeout(600)
def test_sigkill_mid_session_leaves_a_recoverable_log(tmp_path):
    out, port, daemon = launch(tmp_path)
    try:
        client = join(port, daemon)
        client.call("session.start", session_start_params("rgbd", seed=5, random_pose=True))
        client.start_heartbeat()  # the operator keeps the session's lease
        wait_state(client, ("TACTILE_SWEEP",), timeout_s=120.0)
        time.sleep(8.0)
        disconnect(client)
    finally:
        os.killpg(daemon.pid, signal.SIGKILL)  # the daemon and its recorder, as a crash would
        daemon.wait(timeout=30)
    files = sorted((out / "log").glob("*.mcap"))
    assert files
    recovered = log_recover(files[-1], tmp_path / "recovered.mcap")
    assert recovered["messages_kept"] > 100
    info = log_info(tmp_path / "recovered.mcap")
    assert info["summary_present"] and info["index_present"]
    assert "rus/@v1/iiwa/state/joints" in {c["topic"] for c in info["channels"]}


# --- RPC handlers of the real daemon under malformed input (no session is started) ----------------------


@pytest.fixture(scope="module")
def idle_daemon(tmp_path_factory):
    from dataclasses import replace

    from rus_service.config import Config
    from rus_service.daemon import Daemon
    from sim_backend.sessions.factory import SimSessionFactory

    cfg = Config()
    cfg = replace(
        cfg,
        bus=replace(cfg.bus, listen=(f"tcp/127.0.0.1:{free_port()}",)),
        recording=replace(cfg.recording, enabled=False),
        auth=replace(cfg.auth, credentials_file=str(write_credentials(tmp_path_factory.mktemp("auth")))),
    )
    d = Daemon(cfg, tmp_path_factory.mktemp("daemon"), SimSessionFactory(cfg))
    yield d
    d.close_bus()


json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=8),
    lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=8), c, max_size=4),
    max_leaves=12,
)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    method=st.sampled_from(
        [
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
            "session.explode",
        ]
    ),
    payload=st.one_of(
        st.binary(max_size=40),
        json_values.map(lambda v: json.dumps(v).encode()),
        st.fixed_dictionaries(
            {
                "v": st.just(1),
                "id": st.integers(0, 9),
                "params": st.dictionaries(
                    st.sampled_from(["corners_source", "corners_m", "lines", "name", "value", "tool", "seed", "bogus"]),
                    json_values,
                    max_size=3,
                ),
            }
        ).map(lambda d: json.dumps(d).encode()),
    ),
)
def test_malformed_or_invalid_rpc_gets_an_error_and_changes_nothing(idle_daemon, method, payload):
    from rus_service.rpc import dispatch

    d = idle_daemon
    if method == "session.start":  # a well-formed start would really start a session: not this test's job
        try:
            assume(json.loads(payload).get("params", {}).get("corners_source") not in ("rgbd", "operator"))
        except (ValueError, AttributeError, UnicodeDecodeError):
            pass
    before = (
        d.sm.state,
        dict(d.params),
        None if d.corners is None else d.corners.tolist(),
        d.template_name,
        d.session_count,
    )
    reply = dispatch(method, payload, d._handlers(), frozenset())
    if reply.get("ok") and method in ("corners.set", "params.set", "template.load"):
        return  # a valid request that changes what it names is fine; the rest must not change
    if method == "session.start":
        assert not reply.get("ok"), "a random payload must not start a session"
    after = (
        d.sm.state,
        dict(d.params),
        None if d.corners is None else d.corners.tolist(),
        d.template_name,
        d.session_count,
    )
    if not reply.get("ok"):
        assert reply["error"]["code"] in (
            "PARSE_ERROR",
            "BAD_VERSION",
            "UNKNOWN_METHOD",
            "INVALID_PARAMS",
            "INVALID_STATE",
            "FORBIDDEN",
            "INTERNAL",
        )
        assert reply["error"]["message"]
        assert after == before
