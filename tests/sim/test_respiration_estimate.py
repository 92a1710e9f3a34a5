"""The respiration estimate (rus_service/perception/respiration.py) against the simulated chest's truth: the
RGB-D camera's patch of chest rendered with the chest where it is at each frame's time."""

from __future__ import annotations

import numpy as np
import pytest

from rus_service.perception.respiration import PatchGeometry, RespirationEstimate, phase_error
from rus_service.procedure import rgbd_corners
from sim_backend.eval.respiration_eval import respiration_errors
from sim_backend.fidelity.profile import load_profile
from sim_backend.sessions.factory import CellTruth
from sim_backend.sessions.sim_session import SimDevices, build_sim_cell


def watched(
    profile: str,
    seed: int,
    seconds: float,
    rate_hz: float = 30.0,
    breathing_mm: float | None = 4.0,
    rgbd_corners_off: bool = True,
):
    """(cell, estimate): `seconds` of patch frames at `rate_hz` of the cell's chest (at the patch about corner 0
    of the corners the RGB-D camera gives; rgbd_corners_off False: the true corners 5 mm off, a faster start),
    each with the chest where it is at the frame's time."""
    fidelity = load_profile(profile)
    if breathing_mm is not None:
        fidelity = fidelity.with_breathing(breathing_mm, 0.25)
    cell = build_sim_cell("C", seed, fidelity=fidelity)
    devices = SimDevices(cell)
    if rgbd_corners_off:
        corners = rgbd_corners(devices.depth_points_base())
    else:
        corners = cell.depth_camera().true_corners_base() + [0.005, -0.005, 0.0]
    patch = PatchGeometry.from_corners(corners)
    estimate = RespirationEstimate(patch)
    for t in np.arange(0.0, seconds, 1.0 / rate_hz):
        cell._breathe(float(t))  # the chest where it is at t, as a step of the cell at t moves it
        estimate.push(float(t), devices.chest_points_base(patch.square_base()))
    return cell, estimate


def check_against_truth(cell, estimate, settle_s: float) -> dict:
    errors = respiration_errors(cell, estimate, settle_s=settle_s)
    assert errors["phase_error_cycles"]["median"] < 0.10  # issue 16: phase error under 10 % of a cycle
    assert errors["phase_error_online_cycles"]["median"] < 0.10  # as published (the frames up to then)
    assert errors["amplitude_error_mm"] < 0.5  # and amplitude error under 0.5 mm
    assert errors["displacement_error_mm"]["rms"] < 1.0  # 0.2-0.75 mm: an edge along the pixel rows steps by pixels
    assert errors["rate_hz"] == pytest.approx(errors["rate_true_hz"], rel=0.1)
    assert estimate.compensates()
    return errors


def test_the_estimate_matches_the_simulated_truth():
    cell, estimate = watched("ideal", seed=2, seconds=22.0, rate_hz=15.0, rgbd_corners_off=False)
    check_against_truth(cell, estimate, settle_s=8.0)
    state = estimate.state(estimate._t[-1])
    assert state["confidence"] > 0.5 and state["breaths"] >= 3
    assert set(state) >= {"t_s", "displacement_m", "phase", "rate_hz", "amplitude_m", "confidence"}


@pytest.mark.slow
@pytest.mark.parametrize("profile", ["ideal", "bench"])
@pytest.mark.parametrize("seed", [0, 1, 3])
def test_the_estimate_at_30_hz_matches_the_simulated_truth_at_both_fidelities(profile, seed):
    """The bench profile's RGB-D corners are off by millimetres (hand-eye calibration, depth bias and noise)."""
    cell, estimate = watched(profile, seed, seconds=40.0)
    errors = check_against_truth(cell, estimate, settle_s=10.0)
    assert errors["phase_error_cycles"]["mean"] < 0.10  # online, the mean is 0.07-0.12 (irregular breaths)


def test_a_still_chest_is_not_compensated():
    cell, estimate = watched("ideal", seed=0, seconds=8.0, rate_hz=10.0, breathing_mm=None, rgbd_corners_off=False)
    assert len(estimate._t) == estimate.frames  # every frame showed the surface and both edges
    assert not estimate.compensates()
    state = estimate.state(estimate._t[-1])
    assert state["confidence"] == 0.0 and state["phase"] is None
    assert np.all(estimate.displacement(np.array(estimate._t)) == 0.0)
    assert respiration_errors(cell, estimate) == {}


def test_the_patch_is_refused_naming_the_field():
    with pytest.raises(ValueError, match="corners_base"):
        PatchGeometry.from_corners(np.zeros((3, 3)))
    corners = np.array([[-0.1, -0.1, 0.0], [0.1, -0.1, 0.0], [0.1, 0.1, 0.0], [-0.1, 0.1, 0.0]])
    with pytest.raises(ValueError, match="half_size_m"):
        PatchGeometry.from_corners(corners, half_size_m=0.5)
    with pytest.raises(ValueError, match="corner"):
        PatchGeometry.from_corners(corners, corner=4)
    patch = PatchGeometry.from_corners(corners)
    assert np.allclose(patch.inward, [1.0, 1.0])  # corner 0 is -x -y: the chest lies towards +x +y
    square = [[-0.115, -0.115, 0.0], [-0.065, -0.115, 0.0], [-0.065, -0.065, 0.0], [-0.115, -0.065, 0.0]]
    assert np.allclose(patch.square_base(), square)  # 50 mm, its centre 10 mm in from the corner along both edges


def test_phase_error_is_circular():
    assert phase_error(np.array([0.95, 0.05, 0.5]), np.array([0.05, 0.95, 0.4])) == pytest.approx([-0.1, 0.1, 0.1])


def test_the_cell_truth_streams_the_true_breathing_for_evaluation_only():
    cell = build_sim_cell("C", 1, fidelity=load_profile("ideal").with_breathing(4.0, 0.25))
    truth = CellTruth(cell)
    R = cell.phantom.T_base_phantom[:3, :3]
    for t in (0.0, 3.3, 17.25):
        [(topic, msg)] = truth.stream(t)
        d, v, phase = cell.breathing.state(t)
        assert topic == "breathing_truth" and msg["t_s"] == t
        assert np.allclose(msg["displacement_m"], R @ d) and np.allclose(msg["velocity_m_s"], R @ v)
        assert msg["phase"] == phase
    assert CellTruth(build_sim_cell("C", 1)).stream(1.0) == []  # a still chest streams nothing
