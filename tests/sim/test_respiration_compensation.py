"""Compensation of the breathing chest in the tactile stage (ScanProcedure with the respiration estimate): a
tactile line on phantom C breathing 4 mm at 0.25 Hz, each sample's label against the phantom's truth at the
place of the chest it was corrected to (end-exhale: the phantom's rest pose, the ground truth)."""

from __future__ import annotations

import numpy as np
import pytest

from rus_service.perception.shipped import load_shipped_classifier
from rus_service.procedure import ScanProcedure
from rus_service.scan_state import ScanStateMachine
from rus_service.session_types import SessionOptions
from sim_backend.fidelity.profile import load_profile
from sim_backend.phantom_template import build_template_bundle
from sim_backend.sessions.sim_session import build_sim_session


def one_line(compensation: bool, published: list):
    fidelity = load_profile("ideal").with_breathing(4.0, 0.25)
    cell, runner, devices = build_sim_session("C", 0, fidelity=fidelity)
    options = SessionOptions(
        lines=1,
        respiration_compensation=compensation,
        on_data=lambda topic, payload: published.append((topic, payload)),
    )
    proc = ScanProcedure(
        runner, devices, build_template_bundle("C"), ScanStateMachine(), options, classifier=load_shipped_classifier()
    )
    proc.prepare()
    proc.tactile_sweeps(proc.plan_tactile())
    proc.stop_watching_breathing()
    sweep = proc.result.rib_sweeps[0]
    p = cell.phantom.to_phantom(sweep.points)
    accuracy = float(np.mean(np.asarray(sweep.labels, dtype=bool) == cell.phantom.is_bone(p[:, 0], p[:, 1])))
    return proc, accuracy


@pytest.mark.slow
def test_a_compensated_line_is_labelled_as_on_a_still_chest_and_an_uncompensated_one_is_not():
    published: list = []
    proc, compensated = one_line(True, published)
    assert proc.result.respiration["compensated_lines"] == ["P1"]
    states = [p for topic, p in published if topic == "respiration"]
    assert len(states) >= 40  # about 1 Hz over the line's 50 s of robot time
    assert states[-1]["confidence"] > 0.5 and states[-1]["rate_hz"] == pytest.approx(0.25, rel=0.1)
    assert all(np.diff([s["t_s"] for s in states]) > 0)  # robot time
    proc, uncompensated = one_line(False, [])
    assert "compensated_lines" not in proc.result.respiration and proc.result.respiration["confidence"] > 0.5
    assert compensated > 0.93  # a still chest's line (same seed): 0.968
    assert uncompensated < compensated - 0.2  # measured 0.575 vs 0.970
