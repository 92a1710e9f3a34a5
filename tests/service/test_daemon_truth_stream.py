"""The daemon publishes a simulated session's truth stream (SessionTruth.stream) on its own bus topics, for
evaluation only: the true breathing of the simulated chest on `sim/breathing_truth`, which the recorder records
like every stream (tests/recording: every topic of bus_keys.TOPICS)."""

from __future__ import annotations

import json
import threading
from dataclasses import replace
from types import SimpleNamespace

import numpy as np

from bus_testnet import free_port, wait_until, write_credentials
from rus_service import bus_keys
from rus_service.config import Config
from rus_service.daemon import TRUTH_EVERY_CYCLES, Daemon
from sim_backend.fidelity.profile import load_profile
from sim_backend.sessions.factory import CellTruth, SimSessionFactory
from sim_backend.sessions.sim_session import build_sim_cell


def test_a_simulated_sessions_true_breathing_is_published_on_its_own_topic(tmp_path):
    (tmp_path / "auth").mkdir()
    cfg = Config()
    cfg = replace(
        cfg,
        bus=replace(cfg.bus, listen=(f"tcp/127.0.0.1:{free_port()}",)),
        recording=replace(cfg.recording, enabled=False),
        auth=replace(cfg.auth, credentials_file=str(write_credentials(tmp_path / "auth"))),
    )
    d = Daemon(cfg, tmp_path / "daemon", SimSessionFactory(cfg))
    got: list[dict] = []
    lock = threading.Lock()

    def on_sample(sample) -> None:
        with lock:
            got.append(json.loads(sample.payload.to_bytes()))

    sub = d.session.declare_subscriber(bus_keys.topic_key(d.robot, "breathing_truth"), on_sample)
    try:
        cell = build_sim_cell("C", 3, fidelity=load_profile("ideal").with_breathing(4.0, 0.25))
        d._truth = CellTruth(cell)  # as _run_session sets it from a simulated rig
        out = SimpleNamespace(wrench_tool=np.zeros(6), tau_nm=np.zeros(7), T_base_tool=np.eye(4))
        cycles = 5 * TRUTH_EVERY_CYCLES
        for k in range(cycles):
            d._record_cycle(SimpleNamespace(t_s=10.0 + 1e-3 * k, q=np.zeros(7), tau_measured=np.zeros(7)), out)
        d.state_publisher.flush()
        assert wait_until(lambda: len(got) == 5)
        R = cell.phantom.T_base_phantom[:3, :3]
        for msg in got:
            disp, _, phase = cell.breathing.state(msg["t_s"])
            assert np.allclose(msg["displacement_m"], R @ disp) and msg["phase"] == phase
        assert np.allclose(np.diff([m["t_s"] for m in got]), TRUTH_EVERY_CYCLES * 1e-3)  # 25 Hz of robot time
        d._truth = None  # no session: nothing more
        for k in range(cycles):
            d._record_cycle(SimpleNamespace(t_s=20.0 + 1e-3 * k, q=np.zeros(7), tau_measured=np.zeros(7)), out)
        d.state_publisher.flush()
        assert not wait_until(lambda: len(got) > 5, timeout_s=0.3)
    finally:
        sub.undeclare()
        d.close_bus()
