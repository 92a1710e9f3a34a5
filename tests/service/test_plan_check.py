"""The motion-plan check (rus_service/planning/plan_check.py, rus_service/session_plan.py): seeded placements
of phantom C known to be infeasible (too near, too far, turned too much) are refused with a reason naming a
joint, feasible ones pass, the placement advice applied makes a refused placement feasible, the session
refuses in PLAN_TACTILE before anything moves (issue 19's phantom, tests/data/phantom_issue19.toml), a
placement whose tactile plan passes but whose US path PLAN_US would refuse is refused in PLAN_TACTILE (the
path checked ahead on the corners' prior with the registration's tolerance), one budget bounds a session's
checks and their elbow searches, a placement that only another elbow posture clears is planned with it and
the session moves the elbow there first (and, `-m slow`, sweeps every line without a trip within the
predicted margin), and `placement.check` answers through the daemon's handler."""

from __future__ import annotations

import dataclasses
import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
from test_daemon import idle_daemon  # noqa: F401  (the daemon's RPC handlers without a session)

from rus_service.control.robot_model import Q_READY_RAD, RobotModel
from rus_service.control.safety import SafetyLimits
from rus_service.planning.plan_check import Obstacles, PlanBudget, PlanChecker, PlanLimits, move_to
from rus_service.planning.scan_template import load_scan_template
from rus_service.planning.surface_mapping import map_template_to_surface
from rus_service.seed_paper import SWEEP_SPEED_M_S
from rus_service.session_plan import (
    REGISTRATION_TOLERANCE_M,
    check_before_motion,
    check_placement,
    check_tactile,
    check_us,
    max_fan_tilt_rad,
    moved_corners,
    placement_advice,
    prior_path_base,
)
from sim_backend.cell.phantom import Phantom, load_phantom_spec
from sim_backend.eval.registration_eval import footprint_corners_base

ISSUE_PHANTOM = Path(__file__).resolve().parents[1] / "data" / "phantom_issue19.toml"
SPEED = SWEEP_SPEED_M_S
L_ADJ = 0.010
SPEC = load_phantom_spec("C")
# (name, shift along base x m, along y m, turn deg) from the spec's table pose
INFEASIBLE = [
    ("too near", -0.10, 0.0, 0.0),
    ("too far", 0.14, 0.0, 0.0),
    ("turned too much", 0.0, 0.0, 60.0),
    ("issue 19: 25 mm nearer, turned 20 deg", -0.025, 0.0, 20.0),
]
# far and to the side: the controller's own posture takes A7 to its limit on a sternum path (0.3 deg past the
# plan's margin), a swivelled elbow clears it, and the US path ahead too (with the registration's tolerance: the
# smallest singular value 22 mm). Far placements that need the elbow mostly take the probe's fans near a
# singularity, so the band is narrow: the sessions take these corners as the operator's (RGB-D's would move it)
ELBOW_ONLY = ("far, 65 mm along +y, turned -1 deg", 0.075, 0.065, -1.0)
# far and turned (the bench's first FAR_PLACEMENTS): the tactile plan passes with another elbow, the probe's
# path does not (its fans take the wrist near a singularity or A6 to its limit)
US_ONLY = ("far, turned -40 deg", 0.09, 0.0, -40.0)
FEASIBLE = [("nominal", 0.0, 0.0, 0.0), ("eval pose", 0.03, 0.03, 20.0), ("eval pose", 0.02, -0.03, -15.0)]


def corners_at(dx: float, dy: float, turn_deg: float) -> np.ndarray:
    yaw = SPEC.pose_yaw_rad + math.radians(turn_deg)
    T = np.eye(4)
    T[:3, :3] = [[math.cos(yaw), -math.sin(yaw), 0.0], [math.sin(yaw), math.cos(yaw), 0.0], [0.0, 0.0, 1.0]]
    T[:3, 3] = [SPEC.pose_x_m + dx, SPEC.pose_y_m + dy, SPEC.pose_z_m]
    return footprint_corners_base(Phantom(SPEC, T, seed=0))


@pytest.fixture(scope="module")
def bundle():
    from sim_backend.phantom_template import build_template_bundle

    return build_template_bundle("C")


def tactile(corners):
    template = load_scan_template()
    lines = [l for l in map_template_to_surface(template, corners) if l.kind == "parallel"]
    return check_tactile(
        RobotModel("indenter"), SafetyLimits(), lines, corners, template, Q_READY_RAD, Q_READY_RAD, SPEED
    )


@pytest.mark.parametrize("name, dx, dy, turn", INFEASIBLE)
def test_infeasible_placements_are_refused_naming_the_line_the_joint_and_the_margin(name, dx, dy, turn):
    report = tactile(corners_at(dx, dy, turn))
    assert not report.feasible, name
    assert re.search(
        r"(line P\d|sternum path O\d) [a-z ]+, waypoint \d+ of \d+: joint A\d at -?[\d.]+ deg, "
        r"[\d.]+ deg from its limit -?\d+ deg \(needs 5\.0 deg",
        report.reason,
    ), report.reason
    # the redundancy decided before refusing: A4 (no posture changes it), or the searched swivels named
    assert re.search(
        r"; no elbow posture (clears it|found that clears it \(swivels [-+\d, ]+ deg tried before the "
        r"session's check budget of \d+ poses was spent\))$",
        report.reason,
    ), report.reason
    assert report.q_posture is None
    assert report.min_joint_margin_rad < SafetyLimits().joint_margin_rad + math.radians(2.0)


@pytest.mark.parametrize("name, dx, dy, turn", FEASIBLE)
def test_feasible_placements_pass_both_checks_with_their_margins(name, dx, dy, turn, bundle):
    corners = corners_at(dx, dy, turn)
    result = check_placement(
        RobotModel("indenter"), SafetyLimits(), corners, load_scan_template(), bundle, Q_READY_RAD, SPEED, L_ADJ
    )
    assert result["feasible"], result["reason"]
    for part in ("tactile", "us"):
        r = result[part]
        assert r["min_joint_margin_deg"] >= 5.0 and r["max_joint_speed_fraction"] <= 0.5
        assert r["min_sigma_m"] >= 0.02 and r["min_clearance_mm"] >= 20.0
        assert r["poses"] > 100
    assert result["tactile"]["motions"] == 8 * 4 + 3 * 4  # move, approach, sweep, lift (the tool change: US's)


@pytest.mark.parametrize("name, dx, dy, turn", INFEASIBLE[:1] + INFEASIBLE[2:])
def test_the_advice_applied_to_the_phantom_makes_a_refused_placement_feasible(name, dx, dy, turn, bundle):
    corners = corners_at(dx, dy, turn)
    args = (RobotModel("indenter"), SafetyLimits())
    advice = placement_advice(*args, corners, load_scan_template(), bundle, Q_READY_RAD, SPEED, L_ADJ)
    assert advice, name
    best = advice[0]
    assert best["advice"].startswith("move the phantom: ")
    # the phantom really moved that way (its own pose), not just the corners
    moved = corners_at(dx + best["shift_x_mm"] * 1e-3, dy + best["shift_y_mm"] * 1e-3, turn + best["turn_deg"])
    np.testing.assert_allclose(
        moved,
        moved_corners(corners, (best["shift_x_mm"] * 1e-3, best["shift_y_mm"] * 1e-3), math.radians(best["turn_deg"])),
        atol=1e-9,
    )
    result = check_placement(*args, moved, load_scan_template(), bundle, Q_READY_RAD, SPEED, L_ADJ)
    assert result["feasible"], result["reason"]
    if dx < 0:
        assert best["shift_x_mm"] > 0  # too near: away from the robot


def test_the_us_check_covers_every_fan_tilt_and_refuses_a_path_out_of_reach(bundle):
    corners = corners_at(0.0, 0.0, 0.0)
    template = load_scan_template()
    model = RobotModel("indenter")
    lines = [l for l in map_template_to_surface(template, corners) if l.kind == "parallel"]
    n_out = -lines[0].R_base_tool[:, 2]
    path = prior_path_base(bundle, corners)
    ok = check_us(model, SafetyLimits(), path, n_out, corners, Q_READY_RAD, Q_READY_RAD, L_ADJ)
    assert ok.feasible, ok.reason
    assert math.degrees(max_fan_tilt_rad(L_ADJ)) == pytest.approx(45.0)
    far = path + np.array([0.25, 0.0, 0.0])  # beyond the arm's reach above the table
    refused = check_us(model, SafetyLimits(), far, n_out, corners, Q_READY_RAD, Q_READY_RAD, L_ADJ)
    assert not refused.feasible
    assert refused.reason.startswith("probe ")


def test_a_placement_plan_us_would_refuse_is_refused_in_plan_tactile_before_any_motion(bundle):
    _, dx, dy, turn = US_ONLY
    corners = corners_at(dx, dy, turn)
    model, limits = RobotModel("indenter"), SafetyLimits()
    tactile_only, ahead = check_before_motion(
        model, limits, _lines(corners), corners, load_scan_template(), bundle, Q_READY_RAD, Q_READY_RAD, SPEED, L_ADJ
    )
    assert tactile_only.feasible, tactile_only.reason  # the tactile plan alone passes (another elbow)
    # what PLAN_US refuses once the tactile part has run: the path as the registration maps it (here the prior
    # itself: on the true corners it is the truth)
    n_out = -_lines(corners)[0].R_base_tool[:, 2]
    later = check_us(
        model,
        limits,
        prior_path_base(bundle, corners),
        n_out,
        corners,
        tactile_only.q_end,
        tactile_only.q_posture,
        L_ADJ,
    )
    assert not later.feasible and later.reason.startswith("probe path waypoint "), later.reason
    # PLAN_TACTILE's check refuses it ahead, naming the path, the waypoint, the check and its margin
    assert ahead is not None and not ahead.feasible
    assert re.search(
        r"^US path ahead \(the template's, mapped by the corners, 10 mm longer at both ends and 10 mm "
        r"across it, (one|the other) way\): probe "
        r"path waypoint \d+ of \d+ fan [-+]\d+ mm tilt [-+]45 deg, waypoint \d+ of \d+: "
        r"(joint A\d at -?[\d.]+ deg, [\d.]+ deg from its limit|near a singularity: smallest scaled "
        r"Jacobian singular value [\d.]+ mm < 20\.0 mm \(A4 -?\d+ deg, A6 -?\d+ deg\))",
        ahead.reason,
    ), ahead.reason
    # and the operator's placement check says the same
    placement = check_placement(model, limits, corners, load_scan_template(), bundle, Q_READY_RAD, SPEED, L_ADJ)
    assert not placement["feasible"] and placement["reason"] == ahead.reason
    assert placement["tactile"]["feasible"] and placement["us"]["feasible"] is False


def test_the_us_path_ahead_covers_the_registrations_tolerance(bundle):
    from rus_service.session_plan import prior_paths_base

    corners = corners_at(0.0, 0.0, 0.0)
    n_out = -_lines(corners)[0].R_base_tool[:, 2]
    prior = prior_path_base(bundle, corners)
    along = (prior[1] - prior[0]) / np.linalg.norm(prior[1] - prior[0])
    paths = [p for _, p in prior_paths_base(bundle, corners, n_out)]
    assert len(paths) == 2 and REGISTRATION_TOLERANCE_M == pytest.approx(0.010)
    longer = prior + 0.010 * np.array([-along, along])  # 10 mm longer at both ends
    np.testing.assert_allclose(0.5 * (paths[0] + paths[1]), longer, atol=1e-12)
    d = paths[0] - longer
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 0.010, atol=1e-12)  # 10 mm across it, both ways,
    assert abs(d[0] @ along) < 1e-12 and abs(d[0] @ n_out) < 1e-12 and np.allclose(d[0], d[1])  # in the plane


def test_one_budget_bounds_a_sessions_checks_and_their_elbow_searches(bundle):
    corners = corners_at(0.14, 0.0, 0.0)  # too far: A7 on a sternum path, no elbow clears it
    model, limits = RobotModel("indenter"), SafetyLimits()
    unbounded = PlanBudget()
    full = check_tactile(
        model, limits, _lines(corners), corners, load_scan_template(), Q_READY_RAD, Q_READY_RAD, SPEED, budget=unbounded
    )
    assert full.reason.endswith("; no elbow posture clears it") and unbounded.used > 600
    budget = PlanBudget(600)
    report = check_tactile(
        model, limits, _lines(corners), corners, load_scan_template(), Q_READY_RAD, Q_READY_RAD, SPEED, budget=budget
    )
    assert not report.feasible and report.budget_out
    assert re.search(
        r"; no elbow posture found that clears it \(swivels [-+\d, ]+ deg tried before the session's "
        r"check budget of 600 poses was spent\)$",
        report.reason,
    ), report.reason
    assert report.reason.split(";")[0] == full.reason.split(";")[0]  # the same refusal, the same joint and margin
    assert budget.used == 600  # the search stopped there, not past it
    # the same budget goes on into PLAN_US: its plan is checked in full, no search is started
    far = prior_path_base(bundle, corners) + np.array([0.25, 0.0, 0.0])  # beyond the arm's reach: not pose-bound
    us = check_us(
        model,
        limits,
        far,
        -_lines(corners)[0].R_base_tool[:, 2],
        corners,
        Q_READY_RAD,
        Q_READY_RAD,
        L_ADJ,
        budget=budget,
    )
    assert not us.feasible and us.reason.endswith(
        "; no elbow posture searched (the session's check budget of 600 poses was spent)"
    ), us.reason
    assert us.posture_search_cpu_s < 0.05


def test_clearance_to_the_phantom_body_and_the_table_is_checked():
    corners = corners_at(0.0, 0.0, 0.0)
    model = RobotModel("indenter")
    obstacles = Obstacles.under_corners(corners)
    T = model.T_base_frame(Q_READY_RAD)
    T_in = T.copy()
    T_in[:3, 3] = corners.mean(axis=0) + [0.0, 0.0, -0.01]  # 10 mm into the body on a free-space move
    T_side = T.copy()
    T_side[:3, 3] = [corners[:, 0].mean(), corners[:, 1].max() + 0.08, obstacles.table_z_m + 0.02]  # beside it
    for T_goal, where in ((T_in, "the phantom body"), (T_side, "the table")):
        checker = PlanChecker(model, PlanLimits(), obstacles)
        report = checker.run([move_to("down", T, T_goal)], Q_READY_RAD, Q_READY_RAD)
        assert not report.feasible
        assert re.search(f"down, waypoint \\d+ of \\d+: .* -?\\d+ mm from {where} \\(needs 20 mm\\)", report.reason), (
            report.reason
        )


def test_the_session_refuses_issue_19s_placement_in_plan_tactile_and_nothing_moves(bundle):
    from rus_service.procedure import ScanProcedure
    from rus_service.scan_state import ScanState, ScanStateMachine
    from sim_backend.sessions.sim_session import build_sim_session

    cell, runner, devices = build_sim_session(ISSUE_PHANTOM, 0, random_phantom_pose=False)
    q0 = np.array(cell.arm_snapshot().q)
    sm = ScanStateMachine()
    proc = ScanProcedure(runner, devices, bundle, sm)
    proc.run()
    assert sm.state == ScanState.FAULT
    last = sm.history[-1]
    assert last.previous == ScanState.PLAN_TACTILE
    assert last.reason.startswith("motion plan refused: line P") and "joint A4" in last.reason
    assert proc.result.plan_checks["tactile"]["feasible"] is False
    assert proc.result.rib_sweeps == []
    np.testing.assert_allclose(np.array(cell.arm_snapshot().q), q0, atol=2e-3)  # held still (F/T bias only)
    assert runner.core.supervisor.trip is None


def test_a_feasible_session_passes_plan_tactile_with_its_check_recorded(bundle):
    from rus_service.procedure import ScanProcedure
    from rus_service.scan_state import ScanState, ScanStateMachine
    from sim_backend.sessions.sim_session import build_sim_session

    cell, runner, devices = build_sim_session("C", 0, random_phantom_pose=False)
    sm = ScanStateMachine()
    proc = ScanProcedure(runner, devices, bundle, sm)
    sm.advance(ScanState.PREPARE, "test")
    proc.prepare()
    sm.advance(ScanState.PLAN_TACTILE, "test")
    lines = proc.plan_tactile()
    assert len(lines) == 8
    check = proc.result.plan_checks["tactile"]
    assert check["feasible"] and check["min_joint_margin_deg"] > 5.0
    ahead = proc.result.plan_checks["us_ahead"]  # PLAN_US's path, ahead on the corners' prior
    # two paths and their fans: 198 poses over C's 85 mm path (the template's path spans the target, 10 mm past)
    assert ahead["feasible"] and ahead["min_joint_margin_deg"] > 5.0 and ahead["poses"] > 150
    json.dumps(proc.result.plan_checks)  # the report's JSON takes them as they are


def _call(d, method: str, params: dict) -> dict:
    from rus_service.rpc import dispatch

    return dispatch(method, json.dumps({"v": 1, "id": 1, "params": params}).encode(), d._handlers(), frozenset())


def test_placement_check_rpc_answers_with_the_check_and_the_advice(idle_daemon):  # noqa: F811 (the fixture)
    ok = _call(
        idle_daemon, "placement.check", {"corners_source": "operator", "corners_m": corners_at(0, 0, 0).tolist()}
    )
    assert ok["ok"], ok
    assert ok["result"]["feasible"] and ok["result"]["advice"] == [] and ok["result"]["us"]["feasible"]
    near = _call(idle_daemon, "placement.check", {"corners_m": corners_at(-0.10, 0, 0).tolist(), "lines": 4})
    assert near["ok"], near
    r = near["result"]
    assert not r["feasible"] and "joint A4" in r["reason"]
    assert r["advice"] and all(a["shift_x_mm"] > 0 or a["turn_deg"] for a in r["advice"])
    from rus_service.cli_client import format_placement  # what `rus placement check` and `rus scan start` print

    text = format_placement(r)
    assert text[0] == f"placement: NOT feasible: {r['reason']}"
    assert text[2:] == [
        f"  - {a['advice']} (smallest joint margin then {a['min_joint_margin_deg']:.1f} deg)" for a in r["advice"]
    ]
    assert format_placement(ok["result"])[0].startswith("placement: every motion feasible (smallest joint margin ")
    bad = _call(idle_daemon, "placement.check", {"corners_source": "rgbd", "corners_m": corners_at(0, 0, 0).tolist()})
    assert bad["error"]["code"] == "INVALID_PARAMS" and bad["error"]["message"].startswith("corners_m:")


def test_placement_check_rpc_takes_the_simulated_cameras_corners(idle_daemon):  # noqa: F811 (the fixture)
    r = _call(
        idle_daemon,
        "placement.check",
        {"corners_source": "rgbd", "seed": 3, "phantom_pose_random": True, "advice": False},
    )
    assert r["ok"], r
    assert np.asarray(r["result"]["corners_m"]).shape == (4, 3)
    assert isinstance(r["result"]["feasible"], bool) and r["result"]["advice"] == []


def test_a_placement_only_another_elbow_clears_is_planned_with_that_posture():
    _, dx, dy, turn = ELBOW_ONLY
    corners = corners_at(dx, dy, turn)
    default = check_tactile(
        RobotModel("indenter"),
        SafetyLimits(),
        _lines(corners),
        corners,
        load_scan_template(),
        Q_READY_RAD,
        Q_READY_RAD,
        SPEED,
        search_elbow=False,
    )
    assert not default.feasible and "joint A7" in default.reason
    report = tactile(corners)
    assert report.feasible, report.reason
    assert report.default_reason == default.reason  # the controller's own posture: refused, and why
    assert report.elbow_swivel_deg in (-20.0, 20.0, -40.0, 40.0, -60.0, 60.0)
    model = RobotModel("indenter")
    # the posture is the same tool pose as the start, another elbow, within the supervisor's bounds
    np.testing.assert_allclose(model.T_base_frame(report.q_posture), model.T_base_frame(Q_READY_RAD), atol=1e-3)
    assert np.max(np.abs(report.q_posture - Q_READY_RAD)) > math.radians(10.0)
    assert report.min_joint_margin_rad >= math.radians(5.0)
    assert report.motions == 8 * 4 + 3 * 4 + 1  # every line and sternum path, and the elbow move
    d = report.as_dict()
    assert d["elbow_swivel_deg"] == report.elbow_swivel_deg and len(d["q_posture_deg"]) == 7
    assert d["default_posture_refused"].startswith("sternum path O")
    json.dumps(d)


def _lines(corners):
    return [l for l in map_template_to_surface(load_scan_template(), corners) if l.kind == "parallel"]


def _elbow_only_spec():
    _, dx, dy, turn = ELBOW_ONLY
    return dataclasses.replace(
        SPEC,
        pose_x_m=SPEC.pose_x_m + dx,
        pose_y_m=SPEC.pose_y_m + dy,
        pose_yaw_rad=SPEC.pose_yaw_rad + math.radians(turn),
    )


def _elbow_only_session(bundle, rig=None):
    """PREPARE and PLAN_TACTILE at ELBOW_ONLY's placement (its true corners as the operator's), in-process (rig
    None) or on a wire session's rig: (cell, runner, procedure, state machine, lines, the executed joint angles,
    the tool pose before the plan)."""
    from rus_service.procedure import ScanProcedure
    from rus_service.scan_state import ScanState, ScanStateMachine
    from rus_service.session_types import SessionOptions
    from sim_backend.sessions.sim_session import build_sim_session

    if rig is None:
        cell, runner, devices = build_sim_session(_elbow_only_spec(), 0, random_phantom_pose=False)
    else:
        cell, runner, devices = rig.cell, rig.runner, rig.devices
    sm = ScanStateMachine()
    proc = ScanProcedure(runner, devices, bundle, sm, SessionOptions(corners_base=corners_at(*ELBOW_ONLY[1:])))
    executed = []
    runner.recorders.append(lambda snap, out: executed.append(np.array(snap.q)))
    sm.advance(ScanState.PREPARE, "test")
    proc.prepare()
    sm.advance(ScanState.PLAN_TACTILE, "test")
    T_before = runner.observation().T_base_tool.copy()
    lines = proc.plan_tactile()
    return cell, runner, proc, sm, lines, executed, T_before


def test_the_session_moves_the_elbow_to_the_planned_posture_before_its_motions(bundle):
    cell, runner, proc, _, _, executed, T_before = _elbow_only_session(bundle)
    check = proc.result.plan_checks["tactile"]
    assert (
        check["feasible"] and check["elbow_swivel_deg"] is not None and "joint A7" in check["default_posture_refused"]
    )
    q_posture = np.radians(check["q_posture_deg"])
    np.testing.assert_allclose(runner.core.controller.q_posture, q_posture, atol=1e-12)  # the controller's now
    np.testing.assert_allclose(np.array(cell.arm_snapshot().q), q_posture, atol=math.radians(1.0))  # the arm there
    assert runner.core.supervisor.trip is None
    assert np.linalg.norm(runner.last.T_base_tool[:3, 3] - T_before[:3, 3]) < 2e-3  # the tool held in free space
    assert not cell.last_contact.in_contact and proc.result.rib_sweeps == []
    swing = np.max(np.abs(np.array(executed) - executed[0]), axis=0)
    assert np.max(swing) > math.radians(10.0)  # the elbow really moved


@pytest.mark.slow
def test_over_the_wire_the_real_time_process_moves_the_elbow_like_the_in_process_core(bundle):
    from sim_backend.sessions.wire_session import build_wire_session

    wire = build_wire_session(_elbow_only_spec(), seed=0, random_phantom_pose=False)
    try:
        _, runner, proc, _, _, executed, T_before = _elbow_only_session(bundle, wire)
        q_posture = np.radians(proc.result.plan_checks["tactile"]["q_posture_deg"])
        st = runner.state
        np.testing.assert_allclose(st.q_posture, q_posture, atol=1e-12)  # the loop's controller has it
        assert st.trip is None and st.commands_refused == 0 and st.applied_posture_seq == 1
        np.testing.assert_allclose(st.q, q_posture, atol=math.radians(1.0))
        assert np.linalg.norm(st.T_base_tool[:3, 3] - T_before[:3, 3]) < 2e-3
    finally:
        wire.close()
    _, _, in_process, _, _, executed_in_process, _ = _elbow_only_session(bundle)
    # the same plan from (almost) the same start: the wire's F/T bias cycles leave the arm a few microradians off
    np.testing.assert_allclose(
        in_process.result.plan_checks["tactile"]["q_posture_deg"],
        proc.result.plan_checks["tactile"]["q_posture_deg"],
        atol=0.01,
    )
    # the same elbow move (the wire adds its one cycle of actuation delay: close, not equal)
    n = min(len(executed), len(executed_in_process))
    assert abs(len(executed) - len(executed_in_process)) < 200
    assert np.max(np.abs(np.array(executed[:n]) - np.array(executed_in_process[:n]))) < math.radians(1.0)


@pytest.mark.slow
@pytest.mark.timeout(1200)  # eight lines and three sternum paths in lock-step: minutes
def test_the_elbow_planned_session_sweeps_every_line_without_a_trip_within_the_predicted_margin(bundle):
    from rus_service.scan_state import ScanState

    cell, runner, proc, sm, lines, executed, _ = _elbow_only_session(bundle)
    predicted = math.radians(proc.result.plan_checks["tactile"]["min_joint_margin_deg"])
    sm.advance(ScanState.TACTILE_SWEEP, "test")
    proc.tactile_sweeps(lines)
    sm.advance(ScanState.STERNUM_PATHS, "test")
    proc.sternum_sweeps()
    assert runner.core.supervisor.trip is None
    assert len(proc.result.rib_sweeps) == 8 and len(proc.result.sternum_sweeps) == 3
    model = runner.core.model
    q = np.array(executed)
    margin = float(np.min(np.minimum(q - model.q_lower, model.q_upper - q)))
    # the plan margin (2 deg) covers the compliant tracking and the sternum paths' proxies
    assert margin >= predicted - PlanLimits().plan_margin_rad, (math.degrees(margin), math.degrees(predicted))
    assert margin > SafetyLimits().joint_margin_rad
