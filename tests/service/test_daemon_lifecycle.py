"""The daemon survives itself: restarts on the same folder, a recorder that dies (SIGKILL, a full disk), and
many sessions on one daemon, each outcome delivered to its own client.

The daemon runs in this process (the real `Daemon` with the simulator's in-process cell, its real Zenoh session,
RPC server and recorder process) so that a test can reach its recorder's pid; clients join over loopback
Zenoh. The restart test runs real `rus daemon --sim` processes."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import pytest

from bus_testnet import free_port, wait_until
from rus_service.config import Config
from rus_service.daemon import Daemon
from rus_service.operator_client import (
    SessionWatcher,
    client_bus_config,
    connect,
    disconnect,
    fetch_outcome,
    session_start_params,
)
from rus_service.recording.logtools import log_info, log_recover
from rus_service.rpc_client import RpcError
from sim_backend.sessions.factory import SimSessionFactory


class ServedDaemon:
    """A Daemon serving in a thread of this process, with its recorder; `client()` joins it over loopback."""

    def __init__(self, out: Path, recording: bool = True):
        self.port = free_port()
        cfg = Config()
        cfg = replace(
            cfg,
            bus=replace(cfg.bus, listen=(f"tcp/127.0.0.1:{self.port}",)),
            recording=replace(cfg.recording, enabled=recording, flush_period_s=0.2),
            sim=replace(cfg.sim, transport="inprocess"),
            # the longest pause (300 s): a recorder restarted slowly on the loaded host never ends the hold
            control=replace(cfg.control, pause_timeout_s=300.0),
            # the longest lease (60 s): a heartbeat delayed on the loaded host never lapses it
            auth=replace(cfg.auth, lease_timeout_s=60.0),
        )
        self.daemon = Daemon(cfg, out, SimSessionFactory(cfg), insecure=True)  # loopback only
        self.daemon.start_recorder()
        self.thread = threading.Thread(target=self.daemon.serve_forever, name="test-daemon", daemon=True)
        self.thread.start()
        self.clients = []

    def client(self):
        c = connect(client_bus_config("iiwa", [f"tcp/127.0.0.1:{self.port}"]), timeout_s=30.0)
        self.clients.append(c)
        return c

    def close(self) -> None:
        for c in self.clients:
            disconnect(c)
        self.daemon.stop()
        self.thread.join(timeout=120)
        assert not self.thread.is_alive()


def wait_status(client, predicate, timeout_s: float = 240.0, period_s: float = 0.05) -> dict:
    deadline = time.monotonic() + timeout_s
    while True:
        status = client.call("status")
        if predicate(status):
            return status
        assert time.monotonic() < deadline, f"status never matched; last: {status}"
        time.sleep(period_s)


def recorder_down_pauses_the_session_until_it_is_back(
    served: ServedDaemon, kill, restore=lambda: None, failure_text: str = ""
) -> None:
    """Start a session; once it sweeps, `kill` the recorder: RECORDER_FAILED, status shows the recorder down,
    the session pauses (and cannot be resumed while unrecorded); `restore`, the recorder is restarted, the
    session resumes and is aborted; its outcome is kept."""
    client = served.client()
    events = []
    client.subscribe("events", events.append)
    start = client.call("session.start", session_start_params("rgbd", seed=2, lines=2))
    op = start["operation_id"]
    # the controlling operator stays: without its heartbeat the lease lapses after its timeout and the daemon
    # retracts the held session (heartbeat loss, Daemon._check_lease), which a full disk outlasts
    client.start_heartbeat(period_s=start["lease"]["timeout_s"] / 4.0)
    wait_status(client, lambda s: s["state"] == "TACTILE_SWEEP")
    first_pid = served.daemon.recorder.current.pid
    kill(first_pid)
    down = wait_status(client, lambda s: not s["devices"]["recorder"]["healthy"], timeout_s=120.0)
    assert down["healthy"] is False and failure_text in down["devices"]["recorder"]["detail"]
    paused = wait_status(client, lambda s: s["state"] == "PAUSED", timeout_s=10.0)
    assert paused["paused_from"] == "TACTILE_SWEEP"
    assert wait_until(lambda: any(e["code"] == "RECORDER_FAILED" and failure_text in e["message"] for e in events))
    assert any(e["code"] == "SESSION_PAUSED" for e in events)
    if not client.call("status")["devices"]["recorder"]["healthy"]:
        with pytest.raises(RpcError, match="could not be recorded"):
            client.call("session.resume")
    restore()
    back = wait_status(client, lambda s: s["devices"]["recorder"]["healthy"], timeout_s=60.0)
    assert back["devices"]["recorder"]["restarts"] >= 1 and back["state"] == "PAUSED"
    assert served.daemon.recorder.current.pid != first_pid
    assert wait_until(lambda: any(e["code"] == "RECORDER_RESTARTED" for e in events), timeout_s=10.0)
    assert client.call("session.resume")["state"] == "TACTILE_SWEEP"
    client.call("session.abort")
    ended = wait_status(client, lambda s: s["operation_ended"], timeout_s=120.0)
    assert ended["state"] == "IDLE", (ended, [e for e in events if e["level"] != "info"][-5:])
    client.stop_heartbeat()
    outcome = fetch_outcome(client, op)
    assert outcome.state == "IDLE" and outcome.report["meta"]["operation_id"] == op
    assert outcome.report["meta"]["final_state"] == "ABORTED"
    assert not any(e["code"] in ("HEARTBEAT_LOST", "HEARTBEAT_RETRACT") for e in events)


@pytest.mark.timeout(400)
def test_a_recorder_killed_mid_session_is_an_event_pauses_the_session_and_is_restarted(tmp_path):
    served = ServedDaemon(tmp_path / "out")
    try:
        recorder_down_pauses_the_session_until_it_is_back(
            served, kill=lambda pid: os.kill(pid, signal.SIGKILL), failure_text="signal 9"
        )
    finally:
        served.close()
    files = sorted((tmp_path / "out" / "log").glob("*.mcap"))
    assert len(files) >= 2  # the killed recorder's file and the new one's
    assert log_info(files[-1])["summary_present"]  # the restarted recorder closed its file on shutdown
    assert log_recover(files[0], tmp_path / "recovered.mcap")["messages_kept"] > 0


def _mount_tmpfs(path: Path, size: str) -> bool:
    path.mkdir(parents=True, exist_ok=True)
    return (
        subprocess.run(
            ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], capture_output=True
        ).returncode
        == 0
    )


@pytest.mark.long
@pytest.mark.timeout(400)
def test_a_full_disk_stops_the_recorder_pauses_the_session_and_the_recorder_comes_back(tmp_path):
    log = tmp_path / "out" / "log"
    if os.geteuid() != 0 or not _mount_tmpfs(log, "1m"):
        pytest.skip("needs root to mount a small tmpfs for the log")
    served = None
    try:
        served = ServedDaemon(tmp_path / "out")

        def wait_for_full_disk(pid):  # the session's streams fill the 1 MB log: the recorder dies of ENOSPC
            assert wait_until(lambda: not served.daemon.recorder.health.healthy, timeout_s=180.0)

        def free_space():
            time.sleep(2.0)  # a restart or two fail on the full disk meanwhile
            subprocess.run(["mount", "-o", "remount,size=64m", str(log)], check=True)

        recorder_down_pauses_the_session_until_it_is_back(
            served, kill=wait_for_full_disk, restore=free_space, failure_text="No space left on device"
        )
        served.close()
        served = None
        files = sorted(log.glob("*.mcap"))
        assert len(files) >= 2 and all(f.stat().st_size > 0 for f in files)  # a failed start leaves no empty file
        assert log_info(files[-1])["summary_present"]  # the restarted recorder's file, closed on shutdown
        assert log_recover(files[0], tmp_path / "recovered.mcap")["messages_kept"] > 0  # the one the disk cut
    finally:
        if served is not None:
            served.close()
        subprocess.run(["umount", "-l", str(log)], check=False)


# --- restarts ------------------------------------------------------------------------------------------


def _start_daemon_process(out: Path, port: int) -> subprocess.Popen:
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "rus_service.cli",
            "daemon",
            "--sim",
            "--transport",
            "inprocess",
            "--insecure",
            "--out",
            str(out),
            "--listen",
            f"tcp/127.0.0.1:{port}",
        ],
        stdout=open(out.parent / f"daemon_{port}.log", "w"),
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )


@pytest.mark.timeout(300)
def test_a_second_daemon_on_the_same_folder_serves_and_records(tmp_path):
    from sim_backend.demo import connect_when_up

    out = tmp_path / "out"
    (out / "log").mkdir(parents=True)
    legacy = out / "log" / "session_0001.mcap"  # what blocked every restart before
    legacy.write_bytes(b"an earlier daemon's log")
    runs, first_files = [], {}
    for _ in range(2):
        port = free_port()
        daemon = _start_daemon_process(out, port)
        try:
            client = connect_when_up(client_bus_config("iiwa", [f"tcp/127.0.0.1:{port}"]), daemon, timeout_s=90.0)
            status = wait_status(client, lambda s: s["devices"]["recorder"]["healthy"], timeout_s=60.0)
            assert status["healthy"] and status["run"] not in runs
            runs.append(status["run"])
            time.sleep(1.0)  # a few heartbeats for the recorder
            disconnect(client)
        finally:
            daemon.send_signal(signal.SIGTERM)
            assert daemon.wait(timeout=120) == 0
        if not first_files:
            first_files = {f: f.read_bytes() for f in (out / "log").glob(f"session_{runs[0]}_*.mcap")}
    assert legacy.read_bytes() == b"an earlier daemon's log"
    assert first_files and all(f.read_bytes() == data for f, data in first_files.items())  # never overwritten
    for run in runs:
        files = sorted((out / "log").glob(f"session_{run}_*.mcap"))
        assert files, run
        info = log_info(files[-1])
        assert info["summary_present"] and info["message_count"] > 0
    assert sorted(p.stem for p in (out / "runs").glob("*.json")) == sorted(runs)


# --- many sessions on one daemon ---------------------------------------------------------------------------


@pytest.mark.timeout(900)  # ~25 s of CPU; 4 min of wall time on the 2-core machine under a load of 12
def test_three_short_sessions_each_client_gets_its_own_report_and_a_late_client_the_second(tmp_path):
    """Three sessions on one daemon, each from its own client and aborted once it runs (short sessions): each
    client gets the outcome and report of its own operation; a client that joins after the third fetches
    the second's."""
    served = ServedDaemon(tmp_path / "out", recording=False)
    ops, report_dirs = [], set()
    try:
        for seed in range(3):
            client = served.client()
            with SessionWatcher(client, confirm_tool=True, poll_period_s=0.1) as watcher:
                op = watcher.start(session_start_params("rgbd", seed=seed, lines=2))
                wait_status(
                    client, lambda s, op=op: s["operation_id"] == op and s["state"] not in ("IDLE", "DONE", "FAULT")
                )
                client.call("session.abort", {"reason": f"short session {seed}"})
                outcome = watcher.follow(op, max_wait_s=240.0)
            assert outcome.operation_id == op and outcome.state == "IDLE"
            assert outcome.report["meta"]["operation_id"] == op
            assert outcome.report["meta"]["final_state"] == "ABORTED"
            report_dirs.add(outcome.report_dir)
            ops.append(op)
        late = served.client()
        second = fetch_outcome(late, ops[1])
        assert second.operation_id == ops[1] and second.report["meta"]["operation_id"] == ops[1]
        with pytest.raises(RpcError, match="no outcome"):
            fetch_outcome(late, "0123456789ab")
    finally:
        served.close()
    assert len(set(ops)) == 3 and len(report_dirs) == 3
    assert all(Path(d, "report.json").exists() for d in report_dirs)


def _resources() -> dict:
    import gc

    gc.collect()
    from sim_backend.bench.soak import open_descriptors, shm_segments_mapped

    return {
        "threads": sorted(t.name for t in threading.enumerate()),
        "fds": open_descriptors(),
        "shm": sorted(shm_segments_mapped()),
    }


@pytest.mark.slow  # a short session to DONE after two shorter ones: 22 min in-process under a load of 7-12
@pytest.mark.timeout(2400)
def test_aborted_faulted_then_completed_sessions_the_last_delivers_and_nothing_of_the_first_two_is_left(tmp_path):
    from rus_service.operator_client import run_session
    from sim_backend.bench.soak import descriptors_changed

    served = ServedDaemon(tmp_path / "out")
    try:
        client = served.client()
        wait_status(client, lambda s: s["devices"]["recorder"]["healthy"], timeout_s=60.0)
        ops = []
        # 1: aborted once it runs
        op = client.call("session.start", session_start_params("rgbd", seed=1, lines=2))["operation_id"]
        wait_status(client, lambda s: s["operation_id"] == op and s["state"] not in ("IDLE", "DONE", "FAULT"))
        client.call("session.abort")
        wait_status(client, lambda s: s["operation_ended"])
        ops.append(op)
        before = _resources()  # after a first report: what is opened once (matplotlib's fonts) is open
        # 2: an injected trip (the e-stop) while it sweeps: FAULT, reset
        op = client.call("session.start", session_start_params("rgbd", seed=2, lines=2))["operation_id"]
        wait_status(client, lambda s: s["state"] == "TACTILE_SWEEP")
        client.estop("injected trip")
        faulted = wait_status(client, lambda s: s["operation_ended"])
        assert faulted["state"] == "FAULT" and faulted["safety"]["reason"] == "estop"
        client.call("estop.reset")
        ops.append(op)
        # 3: a whole (short) session to DONE: its client gets its own report
        report = run_session(
            client,
            session_start_params("rgbd", seed=1, lines=2, random_pose=True),
            confirm_tool=True,
            max_wait_s=2000.0,
        )
        ops.append(client.call("status")["operation_id"])
        assert report["meta"]["operation_id"] == ops[2] and report["meta"]["final_state"] == "DONE"
        outcomes = [fetch_outcome(client, o) for o in ops]
        assert [o.state for o in outcomes] == ["IDLE", "FAULT", "DONE"]
        assert [o.report["meta"]["operation_id"] for o in outcomes] == ops
        after = _resources()
        assert after["threads"] == before["threads"] and after["shm"] == before["shm"]
        changed = descriptors_changed(before["fds"], after["fds"])
        assert not changed["fds_opened"] and not changed["fds_closed"], changed
    finally:
        served.close()
