"""The session's motions, as the procedure will make them, for the motion-plan check (planning/plan_check.py).

`tactile_motions`: from where the robot is, each mapped tactile line (LinearMove above its start,
untwisted; approach; sweep; lift: control/tactile_sweep.py) and the sternum paths, which are known only
after the rib sweeps and so are checked at PLAN_TACTILE as the template's orthogonal lines across the
region (the paths run through the gaps between them), each from 17 mm above its start; it ends where the
last sweep's lift ends, where the procedure's US stage begins. `us_motions`: the tool change lift, the probe above the path's start (the turn of
the two equivalent ones the procedure picks), approach, the path at the US speed and, every
`FAN_CHECK_SPACING_M` along it, every fan motion the fan policy may command: tilts both ways about the
aperture axis up to `max_fan_tilt_rad` from every position of `fan_policy.fan_moves`, both looking back
and forward.

`check_tactile` / `check_us` run them on the robot model (PLAN_TACTILE and PLAN_US); when the controller's
own posture fails and another elbow clears the plan, the report carries that posture (`q_posture`), which
the procedure sets and moves the elbow to before the stage's motions (`move_elbow`; PLAN_US: after the tool
change, for the probe's controller). PLAN_US's path is known only after the registration, so PLAN_TACTILE
checks it ahead, before any tactile motion (`check_before_motion`: `check_tactile`, then `check_us_prior`):
the template's path mapped by the corners alone (the registration's prior), with REGISTRATION_TOLERANCE_M for
the registration's correction (`prior_paths_base`: the path that much longer at both ends and moved that much
across it, one way and the other, in the surface plane), every fan tilt included; PLAN_US re-checks the
registered path.
One `PlanBudget` (planning/plan_check.py) bounds all of a session's checks, the elbow searches included.
`check_placement` runs the same on corners alone (the operator's placement check, before a session) and,
when it fails, `placement_advice` tries shifted and turned corners for the placement that would pass.
All poses in the robot base frame, m; tilts rad.
"""

from __future__ import annotations

import math
import time

import numpy as np

from rus_service.control.robot_model import IKNotConverged, RobotModel
from rus_service.control.safety import SafetyLimits
from rus_service.fan_policy import FAN_MOVE_FRACTIONS
from rus_service.geometry.transforms import frame_from_corners, transform_points
from rus_service.planning.intercostal import probe_pose
from rus_service.planning.plan_check import (
    SWIVEL_STEPS_RAD,
    Obstacles,
    PlanBudget,
    PlanChecker,
    PlanLimits,
    PlannedMotion,
    PlanReport,
    contact_sweep,
    fan_tilts,
    move_to,
)
from rus_service.planning.scan_template import ScanTemplate
from rus_service.planning.surface_mapping import map_template_to_surface
from rus_service.procedure import ABOVE_SURFACE_M, US_TARGET_BAND_M, untwisted_pose
from rus_service.session_types import US_SPEED_M_S

TACTILE_DEPTH_M = 0.015  # the indenter below the corner plane in a sweep: 3 N over a gap (7-10 mm) + unevenness
PROBE_DEPTH_M = 0.008  # the probe below the path at 3 N
LIFT_M = 0.03  # tactile_sweep's lift
TOOL_CHANGE_LIFT_M = 0.06  # procedure.us_scan's lift before the tool change
US_LIFT_M = 0.04
STERNUM_EXTRA_ABOVE_M = 0.005  # procedure.sternum_sweeps starts 5 mm higher
FAN_CHECK_SPACING_M = 0.02  # the fans' offsets (+-L_adj) cover the path between
MOVE_SPEED_M_S = 0.05  # LinearMove's default
REGISTRATION_TOLERANCE_M = 0.010  # how far the registration may move the US path's ends from the corners' prior, in the
# surface plane: the corners (RGB-D or the operator) err by ~3 mm each, a few deg of the frame's turn


def max_fan_tilt_rad(l_adj_m: float) -> float:
    """The largest tilt the fan policy can command (Eq. 5, procedure._fan_motion): theta = arctan(L_adj /
    depth of the target's top), and the target is searched no shallower than US_TARGET_BAND_M's top."""
    return math.atan(abs(l_adj_m) / US_TARGET_BAND_M[0])


def _pose(model: RobotModel, q) -> np.ndarray:
    return model.T_base_frame(q, "tool")


def tactile_motions(model: RobotModel, lines, sternum_lines, n_out: np.ndarray, speed_m_s: float) -> list:
    """The tactile part's motions (callables of the joint angles reached before them; see PlanChecker.run)."""
    n_out = np.asarray(n_out, dtype=float)
    items = []

    def line_item(line, above_m: float, label: str):
        def motions(q):
            T0 = line.T_base_tool(0.0)
            T0[:3, 3] += above_m * n_out
            try:
                T0 = untwisted_pose(model, T0, q)
            except IKNotConverged:
                pass  # unreachable: the check names it at the first pose
            way = np.array([line.p_start_base, line.p_end_base])
            return [
                move_to(f"{label} move above the start", _pose(model, q), T0),
                *contact_sweep(label, T0, way, TACTILE_DEPTH_M, LIFT_M, speed_m_s),
            ]

        return motions

    items += [line_item(l, ABOVE_SURFACE_M, f"line {l.name}") for l in lines]
    items += [line_item(l, ABOVE_SURFACE_M + STERNUM_EXTRA_ABOVE_M, f"sternum path {l.name}") for l in sternum_lines]
    return items  # the tool change lift is the US stage's first motion: check_us checks it


def _lift(name: str, T: np.ndarray, d: np.ndarray, tool: str = "indenter"):
    T_up = T.copy()
    T_up[:3, 3] += d
    return move_to(name, T, T_up, tool=tool)


def us_motions(probe: RobotModel, path_base: np.ndarray, n_out: np.ndarray, l_adj_m: float) -> list:
    """The US scan's motions with the probe, from the joint angles at the tool change."""
    n_out = np.asarray(n_out, dtype=float)
    start, end = np.asarray(path_base, dtype=float)
    direction = end - start
    length = float(np.linalg.norm(direction))
    theta = max_fan_tilt_rad(l_adj_m)
    reach = max(abs(f) for f in FAN_MOVE_FRACTIONS) * abs(l_adj_m)
    offsets = (-reach, 0.0, reach)  # fan_moves of either sign lie between

    def motions(q):
        T_above = probe_pose(start + ABOVE_SURFACE_M * n_out, n_out, direction)
        T_flip = T_above @ np.diag([-1.0, -1.0, 1.0, 1.0])
        try:
            T_above = min((T_above, T_flip), key=lambda T: abs(probe.solve_ik(T, q)[6]))
        except IKNotConverged:
            pass
        n = max(1, int(math.ceil(length / FAN_CHECK_SPACING_M)))
        points = start + np.linspace(0.0, 1.0, n + 1)[:, None] * direction
        approach, sweep, lift = contact_sweep(
            "probe path",
            T_above,
            points,
            PROBE_DEPTH_M,
            US_LIFT_M,
            US_SPEED_M_S,
            step_m=FAN_CHECK_SPACING_M,
            tool="probe",
        )
        out = [move_to("probe move above the path", _pose(probe, q), T_above, tool="probe"), approach]
        # past the first waypoint, the fan reach back is left out when the waypoint before reaches as far forward
        # (waypoints at most 2 reach apart): the fans' positions stay at most `reach` apart along the path
        later = offsets[1:] if length / n <= 2.0 * reach + 1e-9 else offsets
        for k, T_k in enumerate(sweep.poses):  # the path, and the fans wherever one may be commanded
            where = f"probe path waypoint {k + 1} of {len(sweep.poses)}"
            if k:
                out.append(
                    PlannedMotion(
                        f"{where} (sweep)", sweep.poses[k - 1 : k + 1], US_SPEED_M_S, contact=True, tool="probe"
                    )
                )
            out += fan_tilts(where, T_k, direction, offsets if k == 0 else later, theta)
        return out + [lift]

    return [motions]


def _sternum_lines(template: ScanTemplate, corners_base):
    return [l for l in map_template_to_surface(template, corners_base) if l.kind == "orthogonal"]


def _swivels(search_elbow: bool) -> tuple:
    return SWIVEL_STEPS_RAD if search_elbow else ()


def check_tactile(
    model: RobotModel,
    limits: SafetyLimits,
    lines,
    corners_base,
    template: ScanTemplate,
    q_start,
    q_posture,
    speed_m_s: float,
    search_elbow: bool = True,
    budget: PlanBudget | None = None,
) -> PlanReport:
    """PLAN_TACTILE: the tactile lines and sternum paths from q_start (the controller's posture q_posture).
    search_elbow=False skips the redundancy search of a failed plan (PlanChecker.check); `budget`: the
    session's (None: a budget of its own)."""
    n_out = -lines[0].R_base_tool[:, 2]
    checker = PlanChecker(
        model, PlanLimits.from_safety(limits), Obstacles.under_corners(corners_base), _swivels(search_elbow), budget
    )
    return checker.check(
        tactile_motions(model, lines, _sternum_lines(template, corners_base), n_out, speed_m_s), q_start, q_posture
    )


def check_us(
    model: RobotModel,
    limits: SafetyLimits,
    path_base,
    n_out,
    corners_base,
    q_start,
    q_posture,
    l_adj_m: float,
    search_elbow: bool = True,
    budget: PlanBudget | None = None,
    probe: RobotModel | None = None,
) -> PlanReport:
    """PLAN_US: the tool change lift with the indenter from q_start (with the posture in force, not searched: PLAN_TACTILE
    chose it for the lift as well), then the probe's path and fans (the probe's controller takes the joint angles
    at the tool change as its posture; another elbow found for them is set after the tool change). `budget`: the
    session's (None: one of its own); `probe`: the probe's RobotModel to reuse (None: a new one)."""
    t0 = time.perf_counter()
    budget = budget or PlanBudget()
    obstacles = Obstacles.under_corners(corners_base)
    plan_limits = PlanLimits.from_safety(limits)
    lift = PlanChecker(model, plan_limits, obstacles, (), budget).check(  # the posture PLAN_TACTILE set: no search
        [lambda q: [_lift("tool change lift", _pose(model, q), TOOL_CHANGE_LIFT_M * np.asarray(n_out))]],
        q_start,
        q_posture,
    )
    if not lift.feasible:
        return lift
    probe = probe or RobotModel("probe")
    q_change = lift.q_end
    report = PlanChecker(probe, plan_limits, obstacles, _swivels(search_elbow), budget).check(
        us_motions(probe, path_base, n_out, l_adj_m), q_change, q_change
    )
    report.check_s = time.perf_counter() - t0
    return report


def prior_path_base(template_bundle, corners_base) -> np.ndarray:
    """(2, 3) the template's US path mapped by the corners' frame alone (the registration's prior)."""
    pts = np.column_stack([np.array([template_bundle.path_start_m, template_bundle.path_end_m])[:, :2], np.zeros(2)])
    return transform_points(frame_from_corners(np.asarray(corners_base, dtype=float)), pts)


def prior_paths_base(template_bundle, corners_base, n_out, tolerance_m: float = REGISTRATION_TOLERANCE_M) -> list:
    """The US paths PLAN_TACTILE checks for PLAN_US: [(label, (2, 3) path)], the prior (prior_path_base)
    tolerance_m longer at both ends (a shift along it) and moved by tolerance_m across it, one way and the
    other (in the surface plane, normal n_out): the edges of the band the registered path may lie in. The
    prior itself, midway between them, is not checked again (PLAN_US checks the registered path)."""
    path = prior_path_base(template_bundle, corners_base)
    along = (path[1] - path[0]) / np.linalg.norm(path[1] - path[0])
    across = np.cross(np.asarray(n_out, dtype=float), along)
    across /= np.linalg.norm(across)
    longer = path + tolerance_m * np.array([-along, along])
    mm = tolerance_m * 1e3
    label = f"the template's, mapped by the corners, {mm:.0f} mm longer at both ends and {mm:.0f} mm across it"
    return [
        (f"{label}, one way", longer + tolerance_m * across),
        (f"{label}, the other way", longer - tolerance_m * across),
    ]


def check_us_prior(
    model: RobotModel,
    limits: SafetyLimits,
    template_bundle,
    n_out,
    corners_base,
    q_start,
    q_posture,
    l_adj_m: float,
    search_elbow: bool = True,
    budget: PlanBudget | None = None,
    tolerance_m: float = REGISTRATION_TOLERANCE_M,
) -> PlanReport:
    """PLAN_US ahead, at PLAN_TACTILE: check_us on each of prior_paths_base, the first refusal the answer (its
    reason names which path), else their extremes together. A feasibility proof: the elbow posture a path
    needs is PLAN_US's to choose again on the registered path (`q_posture` here is the first path's)."""
    t0 = time.perf_counter()
    budget = budget or PlanBudget()
    probe = RobotModel("probe")
    total = None
    for label, path in prior_paths_base(template_bundle, corners_base, n_out, tolerance_m):
        report = check_us(
            model, limits, path, n_out, corners_base, q_start, q_posture, l_adj_m, search_elbow, budget, probe
        )
        if not report.feasible:
            report.reason = f"US path ahead ({label}): {report.reason}"
            total = report
            break
        if total is None:
            total = report
        else:
            total.absorb(report)
            total.posture_search_s += report.posture_search_s
            total.posture_search_cpu_s += report.posture_search_cpu_s
    assert total is not None
    total.check_s = time.perf_counter() - t0
    return total


def check_before_motion(
    model: RobotModel,
    limits: SafetyLimits,
    lines,
    corners_base,
    template: ScanTemplate,
    template_bundle,
    q_start,
    q_posture,
    speed_m_s: float,
    l_adj_m: float,
    search_elbow: bool = True,
    budget: PlanBudget | None = None,
) -> tuple:
    """PLAN_TACTILE's whole check: (check_tactile's report, check_us_prior's from where it ends with the posture
    it sets, or None when the tactile plan is refused)."""
    budget = budget or PlanBudget()
    tactile = check_tactile(
        model, limits, lines, corners_base, template, q_start, q_posture, speed_m_s, search_elbow, budget
    )
    if not tactile.feasible:
        return tactile, None
    posture = q_posture if tactile.q_posture is None else tactile.q_posture  # the elbow PLAN_TACTILE sets
    n_out = -lines[0].R_base_tool[:, 2]
    return tactile, check_us_prior(
        model, limits, template_bundle, n_out, corners_base, tactile.q_end, posture, l_adj_m, search_elbow, budget
    )


# --- the operator's placement check --------------------------------------------------------------------------

ADVICE_SHIFTS_M = (0.02, 0.04, 0.06, 0.08, 0.10)
ADVICE_TURNS_DEG = (10.0, 20.0, 30.0, 40.0)
MAX_ADVICE = 3
ADVICE_BUDGET_S = 20.0  # the search's wall-clock budget (an RPC answer): the smallest moves come first


def check_placement(
    model: RobotModel,
    limits: SafetyLimits,
    corners_base,
    template: ScanTemplate,
    template_bundle,
    q_start,
    speed_m_s: float,
    l_adj_m: float,
    lines: int = 8,
    search_elbow: bool = True,
) -> dict:
    """Can every motion of a session on these corners (4, 3; base frame, m) be made from q_start? PLAN_TACTILE's
    check as the session makes it (check_before_motion: the tactile plan, then the US paths of the template
    mapped by the corners alone, with the registration's tolerance, from where the tactile plan ends).
    {"feasible", "reason", "tactile", "us"} (PlanReport.as_dict)."""
    t0 = time.perf_counter()
    corners = np.asarray(corners_base, dtype=float)
    mapped = [l for l in map_template_to_surface(template, corners) if l.kind == "parallel"][:lines]
    q_start = np.asarray(q_start, dtype=float)
    tactile, us = check_before_motion(
        model, limits, mapped, corners, template, template_bundle, q_start, q_start, speed_m_s, l_adj_m, search_elbow
    )
    out = {"feasible": tactile.feasible, "reason": tactile.reason, "tactile": tactile.as_dict(), "us": None}
    if us is not None:
        out.update(feasible=us.feasible, reason=us.reason, us=us.as_dict())
    out["check_s"] = time.perf_counter() - t0
    return out


def moved_corners(corners_base, shift_base_m, turn_rad: float) -> np.ndarray:
    """The corners (4, 3) turned by turn_rad about the vertical through their centroid, then shifted by
    shift_base_m (2 or 3,) in the base frame: where they would be after moving the phantom (or table)."""
    c = np.asarray(corners_base, dtype=float)
    centre = c.mean(axis=0)
    cs, sn = math.cos(turn_rad), math.sin(turn_rad)
    R = np.array([[cs, -sn, 0.0], [sn, cs, 0.0], [0.0, 0.0, 1.0]])
    shift = np.zeros(3)
    shift[: len(shift_base_m)] = shift_base_m
    return (c - centre) @ R.T + centre + shift


def _move_text(dx: float, dy: float, turn_deg: float) -> str:
    """The operator's words for a move of the phantom (or table) by (dx, dy) m in base and turn_deg about its centre."""
    parts = []
    if dx:
        parts.append(
            f"{abs(dx) * 1e3:.0f} mm {'away from' if dx > 0 else 'towards'} the robot (base {'+' if dx > 0 else '-'}x)"
        )
    if dy:
        parts.append(f"{abs(dy) * 1e3:.0f} mm along base {'+' if dy > 0 else '-'}y")
    if turn_deg:
        parts.append(
            f"turned {abs(turn_deg):.0f} deg {'counter-clockwise' if turn_deg > 0 else 'clockwise'} seen from above"
        )
    return "move the phantom: " + ", ".join(parts)


def _candidates():
    """(dx m, dy m, turn deg) in the order of the operator's effort: one move first, the smallest first."""
    out = [(s * d, 0.0, 0.0) for d in ADVICE_SHIFTS_M for s in (1, -1)]
    out += [(0.0, s * d, 0.0) for d in ADVICE_SHIFTS_M for s in (1, -1)]
    out += [(0.0, 0.0, s * a) for a in ADVICE_TURNS_DEG for s in (1, -1)]
    out += [
        (s * d, 0.0, t * a) for a in ADVICE_TURNS_DEG[:2] for d in ADVICE_SHIFTS_M[:3] for s in (1, -1) for t in (1, -1)
    ]
    return sorted(out, key=lambda c: abs(c[0]) / 0.02 + abs(c[1]) / 0.02 + abs(c[2]) / 10.0)


def placement_advice(
    model: RobotModel,
    limits: SafetyLimits,
    corners_base,
    template: ScanTemplate,
    template_bundle,
    q_start,
    speed_m_s: float,
    l_adj_m: float,
    lines: int = 8,
    budget_s: float = ADVICE_BUDGET_S,
) -> list[dict]:
    """Up to MAX_ADVICE moves of the phantom (shifts in the base frame, turns about its centre) after which
    check_placement passes: {"shift_x_mm", "shift_y_mm", "turn_deg", "advice", "min_joint_margin_deg"}, the
    smallest first. The search tries the candidates in that order for at most budget_s (wall clock)."""
    out = []
    t_end = time.perf_counter() + budget_s
    for dx, dy, turn in _candidates():
        if time.perf_counter() > t_end:
            break
        moved = moved_corners(corners_base, (dx, dy), math.radians(turn))
        res = check_placement(
            model, limits, moved, template, template_bundle, q_start, speed_m_s, l_adj_m, lines, search_elbow=False
        )
        if res["feasible"]:
            margins = [r["min_joint_margin_deg"] for r in (res["tactile"], res["us"]) if r]
            out.append(
                {
                    "shift_x_mm": dx * 1e3,
                    "shift_y_mm": dy * 1e3,
                    "turn_deg": turn,
                    "advice": _move_text(dx, dy, turn),
                    "min_joint_margin_deg": min(margins),
                }
            )
            if len(out) >= MAX_ADVICE:
                break
    return out
