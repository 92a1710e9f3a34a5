"""Control in lock-step with the simulated cell (SimCell + ControlCore + LockstepRunner): tracking,
constant-force sliding on phantom A, a controller swap, and the delay-stability check of the gains.

One cycle of actuation delay (CellConfig default), seeded phantom and F/T noise.
"""

import numpy as np
import pytest

from rus_service.control.core import ControlCore
from rus_service.control.impedance import (
    DELAY_STABILITY_LIMIT,
    ImpedanceGains,
    check_delay_stability,
    delay_stability_margin,
    hold_gains,
    scan_gains,
)
from rus_service.control.lockstep import LockstepRunner
from rus_service.control.motion import Approach, Dwell, LinearMove, Sweep
from rus_service.control.robot_model import RobotModel
from rus_service.control.runner import run_primitive
from rus_service.control.tactile_sweep import run_tactile_sweep
from rus_service.seed_paper import SWEEP_SPEED_M_S
from sim_backend.cell.cell import CellConfig, SimCell

FORCE_BAND_N = 0.3
FORCE_SMOOTHING_CYCLES = 20  # 20 ms moving average: removes the F/T white noise (0.05 N), not the contact dynamics
SWAP_TORQUE_STEP_BOUND_NM = 0.05  # largest joint torque change between consecutive cycles during a blended swap
# (measured 0.004 Nm with a 0.5 s blend; the same swap without blending: 2.2 Nm)


def make_rig(x_m: float, y_m: float, height_m: float, phantom: str = "A"):
    cell = SimCell(CellConfig(phantom=phantom, seed=0))
    T_start = cell.T_base_tool_above(x_m, y_m, height_m)
    q = cell.place_tool(T_start)
    core = ControlCore(RobotModel("indenter"), q)
    core.bias_ft(cell.ft_reading().wrench, q)
    return cell, core, LockstepRunner(cell, core), T_start


def phantom_axis_base(cell: SimCell, axis_phantom) -> np.ndarray:
    return cell.phantom.T_base_phantom[:3, :3] @ np.asarray(axis_phantom, dtype=float)


def moving_average(x: np.ndarray, n: int) -> np.ndarray:
    return np.convolve(x, np.ones(n) / n, mode="valid")


def test_the_run_loop_checks_before_every_cycle_and_after_the_outcome_and_hooks_every_cycle():
    """run_primitive: checkpoint(T) sees the previous cycle's target before every cycle (the controller's before
    the first) and once after the outcome; on_cycle after every cycle; max_s of robot time ends in timeout."""
    cell, core, runner, T_start = make_rig(0.045, -0.05, 0.03)
    T_goal = T_start.copy()
    T_goal[:3, 3] += 0.005 * phantom_axis_base(cell, [0.0, 1.0, 0.0])
    T_before = core.controller.T_base_tool_d.copy()
    checked, cycled = [], []
    outcome = run_primitive(
        runner,
        LinearMove(T_start, T_goal),
        max_s=5.0,
        checkpoint=lambda T: checked.append(np.array(T)),
        on_cycle=lambda out: cycled.append(core.controller.T_base_tool_d.copy()),
    )
    assert outcome == "arrived"
    assert len(cycled) > 100 and len(checked) == len(cycled) + 1
    np.testing.assert_array_equal(checked[0], T_before)
    for T_checked, T_cycled in zip(checked[1:], cycled):
        np.testing.assert_array_equal(T_checked, T_cycled)
    t0 = runner.t_s
    assert run_primitive(runner, LinearMove(T_goal, T_start), max_s=0.1) == "timeout"
    assert runner.t_s - t0 == pytest.approx(0.1, abs=2e-3)


def test_each_cycle_reports_its_computation_in_wall_and_thread_cpu_time():
    """last_compute_s and last_compute_cpu_s: both positive and well under the 1 ms cycle for a free-space
    cycle (the CPU time is what the soak compares across sessions on a loaded machine)."""
    _, _, runner, T_start = make_rig(0.045, -0.05, 0.03)
    cpu_s = []
    for _ in range(50):
        runner.cycle(T_start)
        cpu_s.append(runner.last_compute_cpu_s)
        assert runner.last_compute_s > 0.0
    assert all(c >= 0.0 for c in cpu_s) and float(np.median(cpu_s)) > 0.0 and float(np.median(cpu_s)) < 1e-3


def test_free_space_line_tracking_error_under_1_mm():
    cell, core, runner, T_start = make_rig(0.045, -0.05, 0.03)
    runner.hold(0.2)
    sweep = Sweep(T_start, phantom_axis_base(cell, [0.0, 1.0, 0.0]), 0.100, SWEEP_SPEED_M_S)
    errors, contact = [], False
    while sweep.outcome is None:
        T_target = sweep.update(runner.observation())
        out = runner.cycle(T_target)
        errors.append(np.linalg.norm(out.T_base_tool[:3, 3] - T_target[:3, 3]))
        contact |= bool(cell.last_contact.in_contact)
    runner.hold(0.5)
    travelled = np.linalg.norm(runner.last.T_base_tool[:3, 3] - T_start[:3, 3])
    assert not contact
    assert core.supervisor.trip is None
    assert len(errors) * 1e-3 == pytest.approx(0.100 / SWEEP_SPEED_M_S, rel=0.05)  # really at 4.86 mm/s
    assert max(errors) < 1e-3
    assert travelled == pytest.approx(0.100, abs=1e-3)


def test_sliding_on_phantom_a_holds_3_n_and_sinks_deeper_over_gaps():
    cell, core, runner, T_start = make_rig(0.045, -0.09, 0.01)
    record = run_tactile_sweep(runner, T_start, phantom_axis_base(cell, [0.0, 1.0, 0.0]), 0.05)
    assert record.outcome == "done"
    a = record.arrays()
    force = a["wrench_tool"][:, 2]
    smooth = moving_average(force, FORCE_SMOOTHING_CYCLES)
    assert np.all(np.abs(smooth - 3.0) < FORCE_BAND_N), (smooth.min(), smooth.max())
    assert np.mean(np.abs(force - 3.0) < FORCE_BAND_N) > 0.99  # raw samples, noise included
    p = cell.phantom.to_phantom(a["p_base_tool"])
    over_bone = cell.phantom.is_bone(p[:, 0], p[:, 1])
    depth = cell.phantom.surface_z(p[:, 0], p[:, 1]) - p[:, 2]
    assert over_bone.any() and (~over_bone).any()
    assert depth[~over_bone].mean() > 1.5 * depth[over_bone].mean()
    assert core.supervisor.trip is None


def _max_torque_step(tau: np.ndarray) -> float:
    return float(np.abs(np.diff(tau, axis=0)).max())


def test_blended_swap_scan_to_hold_mid_sweep_has_no_torque_step():
    cell, core, runner, T_start = make_rig(0.045, -0.06, 0.008)
    assert runner.run(Approach(T_start, force_threshold_n=1.5), max_s=10.0) == "contact"
    T_contact = runner.observation().T_base_tool
    core.set_gains(scan_gains(), blend_s=0.3)
    assert runner.run(Dwell(T_contact, 0.8, runner.t_s), max_s=2.0) == "done"
    sweep = Sweep(T_contact, phantom_axis_base(cell, [0.0, 1.0, 0.0]), 0.02, SWEEP_SPEED_M_S)
    tau = []
    for cycle in range(2500):
        if cycle == 1000:
            core.set_gains(hold_gains(), blend_s=0.5)
        out = runner.cycle(sweep.update(runner.observation()))
        tau.append(out.tau_nm.copy())
    tau = np.asarray(tau)
    before, swap = _max_torque_step(tau[:1000]), _max_torque_step(tau[999:1600])
    assert core.controller.gains.wrench_ff[2] == 0.0 and not core.controller.blending
    assert swap < SWAP_TORQUE_STEP_BOUND_NM, (before, swap)
    assert core.supervisor.trip is None


def test_instant_swap_steps_the_torque_the_blend_avoids():
    """Control experiment for the bound above: the same swap without blending jumps by more."""
    cell, core, runner, T_start = make_rig(0.045, -0.06, 0.008)
    assert runner.run(Approach(T_start, force_threshold_n=1.5), max_s=10.0) == "contact"
    T_contact = runner.observation().T_base_tool
    core.set_gains(scan_gains(), blend_s=0.3)
    assert runner.run(Dwell(T_contact, 0.8, runner.t_s), max_s=2.0) == "done"
    tau = [runner.cycle(T_contact).tau_nm.copy() for _ in range(50)]
    core.set_gains(hold_gains(), blend_s=0.0)
    tau += [runner.cycle(T_contact).tau_nm.copy() for _ in range(50)]
    assert _max_torque_step(np.asarray(tau)) > 10 * SWAP_TORQUE_STEP_BOUND_NM


def scan_poses_q(cell: SimCell) -> list[np.ndarray]:
    """Joint angles with the tool normal on the phantom surface over the scan area (3 x 3 grid)."""
    return [cell.place_tool(cell.T_base_tool_above(x, y, 0.0)) for x in (-0.06, 0.0, 0.06) for y in (-0.08, 0.0, 0.08)]


def test_default_gains_pass_the_one_cycle_delay_check_over_scan_poses(indenter_model):
    cell = SimCell(CellConfig(phantom="A", seed=0))
    model = indenter_model
    for q in scan_poses_q(cell):
        for gains in (scan_gains(), hold_gains()):
            check_delay_stability(model, q, gains, 1e-3)
            assert delay_stability_margin(model, q, gains, 1e-3).max() < DELAY_STABILITY_LIMIT


def test_delay_check_rejects_damping_ten_times_the_default(indenter_model):
    cell = SimCell(CellConfig(phantom="A", seed=0))
    model = indenter_model
    q = scan_poses_q(cell)[4]
    g = scan_gains()
    heavy = ImpedanceGains(stiffness=g.stiffness, damping=10 * g.damping, wrench_ff=g.wrench_ff)
    with pytest.raises(ValueError, match="joint A"):
        check_delay_stability(model, q, heavy, 1e-3)
