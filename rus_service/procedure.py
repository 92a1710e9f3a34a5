"""The whole scan session of the seed paper, stage by stage, driving the scan state machine.

PREPARE (bias the F/T in free space, check the template) -> PLAN_TACTILE (corners from the RGB-D point
cloud or the operator -> the eight parallel lines on the surface) -> TACTILE_SWEEP (each line:
approach, constant-force sweep, lift; the bone classifier runs on the signal) -> STERNUM_PATHS (three
more sweeps through the gap minima) -> TACTILE_CLOUD -> REGISTER (rigid CPD of the template bone cloud
to the tactile cloud) -> PLAN_US (the template's intercostal path mapped to the patient) -> US_SCAN
(tool change to the probe, operator-confirmed; the path at 3 N with B-mode; a fan motion at every
bone <-> target transition) -> RECONSTRUCT (the target's surface from the segmented, tracked frames)
-> DONE.

The procedure sees the robot through a motion runner (`run(primitive)`, `observation()`, `set_gains`,
`bias_ft`, `core`) and the other devices through `Devices`. Between control cycles it honours pause
(hold where the tool is; the primitive continues from where it stopped on resume) and abort (safe
retract, then IDLE); a safety trip ends the session in FAULT with the supervisor's reason (the control
core has already started its retract).
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np

from rus_service.control.contact_sweep import approach_sweep_lift
from rus_service.control.impedance import hold_gains
from rus_service.control.motion import LinearMove, Sweep, Tilt
from rus_service.control.tactile_sweep import run_tactile_sweep
from rus_service.fan_policy import (
    FAN_MIN_RUN,
    FanSchedule,
    fan_c_h_px,
    fan_moves,
    fan_tilt_about_aperture,
    tilted_band,
)
from rus_service.geometry.transforms import frame_from_corners, planar, transform_points
from rus_service.perception.respiration import FRAME_PERIOD_S, PatchGeometry, RespirationEstimate
from rus_service.perception.tactile_signal import BONE, ENTRANCE, EXIT, resample_sweep
from rus_service.perception.ultrasound import classify_frame_view
from rus_service.planning.cpd import RegistrationRefused, register_rigid_cpd
from rus_service.planning.intercostal import fan_tilt_angle, probe_pose
from rus_service.planning.scan_template import ScanTemplate, load_scan_template
from rus_service.planning.surface_mapping import corners_from_point_cloud, map_template_to_surface
from rus_service.planning.tactile_cloud import Sweep as TactileSweep
from rus_service.planning.tactile_cloud import sternum_paths, tactile_cloud
from rus_service.procedure_runner import ProcedureRunner
from rus_service.scan_state import ScanState, ScanStateMachine
from rus_service.session_types import (
    US_SPEED_M_S,
    Devices,
    MotionPlanRefused,
    SessionAborted,
    SessionFault,
    SessionOptions,
    SessionResult,
)
from rus_service.target_outline import largest_clusters, target_outline_points
from rus_service.template_bundle import TARGET_BAND_M, TARGET_MIN_HEIGHT_M, TemplateBundle

ABOVE_SURFACE_M = 0.012  # start of every approach, above the corner plane
N_REGISTRATION_POINTS = 1500
RGBD_POINTS = 30000
BMODE_PERIOD_CYCLES = 100  # frames classified at 10 Hz of robot time (0.5 mm apart at 5 mm/s)
LATCH_CYCLES = 10  # cycles an e-stop or fault stop may take to latch (the loop reads it at its next)
# The target search band of the session's frames: under the probe pressing at 3 N the tissue is
# compressed by about 3 mm, so the pleural line lies at about 9 mm and the target's top at about 12 mm
# (the template's TARGET_BAND_M, from frames without indentation, would cut the top off). Where the
# pleural line lies deeper than the band's top, what lies above it is not the target (reject_band_top).
US_TARGET_BAND_M = (10e-3, TARGET_BAND_M[1])
# Where no target is found in US_TARGET_BAND_M, a target shallower than its top (above the pleural line,
# cut by the band's top and so rejected) is searched again from here (classify_frame_view's shallow_band_m):
# below the probe's near field.
US_SHALLOW_TARGET_BAND_M = (3e-3, TARGET_BAND_M[1])
ELBOW_TOLERANCE_RAD = np.radians(0.5)  # _move_elbow: every joint this near the planned posture in the null space
ELBOW_SETTLE_S = 5.0  # _move_elbow: after the posture blend, this long to settle


def rgbd_corners(points_base: np.ndarray) -> np.ndarray:
    """The chest region's corners (4, 3; base frame, m) from an RGB-D point cloud (N, 3) of the workspace."""
    if len(points_base) > RGBD_POINTS:  # RANSAC needs far fewer than a depth image holds
        points_base = points_base[np.random.default_rng(0).choice(len(points_base), RGBD_POINTS, replace=False)]
    return corners_from_point_cloud(points_base, cranial_hint_base=(0.0, 1.0, 0.0))


def rib_extent(detection) -> np.ndarray:
    """Samples over bone for the tactile cloud, whose rib boundaries are the first and last of them.

    The paper's bone decision (p_bone > 0.9) leaves out the entrance and exit zones on both sides of
    every edge, which would narrow each rib band by their width; the edge lies in the middle of a
    transition zone, so a sample counts when p_bone + (p_entrance + p_exit) / 2 exceeds 1/2.
    A detector without class probabilities gives its bone decision unchanged.
    """
    p = detection.proba
    if p is None:
        return detection.is_bone
    return p[:, BONE] + 0.5 * (p[:, ENTRANCE] + p[:, EXIT]) > 0.5


def untwisted_pose(model, T_base_tool: np.ndarray, q_hint: np.ndarray) -> np.ndarray:
    """The same tool pose turned about the tool axis so that joint A7 sits mid-range (axisymmetric tool)."""
    q = model.solve_ik(T_base_tool, q_hint)
    q[6] = 0.0
    return model.T_base_frame(q, "tool")


class ScanProcedure:
    def __init__(
        self,
        runner,
        devices: Devices,
        template: TemplateBundle,
        sm: ScanStateMachine,
        options: SessionOptions | None = None,
        scan_template: ScanTemplate | None = None,
        classifier=None,
    ):
        self.abort_event = threading.Event()
        self.resume_event = threading.Event()
        self.runner = ProcedureRunner(runner, sm, self.abort_event, self.resume_event)
        self.devices = devices
        self.template = template
        self.sm = sm
        self.options = options or SessionOptions()
        self.scan_template = scan_template or load_scan_template()
        if classifier is None:
            from rus_service.perception.bone_baseline import HysteresisBaseline

            classifier = HysteresisBaseline()
        self.classifier = classifier
        self.result = SessionResult()
        self._n_out = np.array([0.0, 0.0, 1.0])
        self._planned_postures: dict = {}  # stage -> the elbow posture its plan check chose (rad), until set
        self._plan_budget = None  # the session's PlanBudget (PLAN_TACTILE makes it, PLAN_US spends the rest)
        self._stage_t0 = 0.0
        self._stage_robot_t0 = 0.0
        self.respiration: RespirationEstimate | None = None  # from the first tactile line on (watch_breathing)
        self._breathing_watch = None

    # --- orchestration ------------------------------------------------------------------------------

    def _stage(self, state: ScanState, reason: str) -> None:
        if self.abort_event.is_set():  # an abort during a stage without motion (planning, registration)
            raise SessionAborted("operator abort")
        now, robot_now = time.perf_counter(), self.runner.t_s
        if self._stage_t0:
            self.result.stage_s[self.sm.state.value] = now - self._stage_t0
            self.result.stage_robot_s[self.sm.state.value] = robot_now - self._stage_robot_t0
        self._stage_t0, self._stage_robot_t0 = now, robot_now
        self.sm.advance(state, reason)
        self.options.on_progress(state.value, 0.0, reason)

    def run(self) -> SessionResult:
        """The whole session; returns the result (also on abort/fault, with what was reached). Any error the
        stages do not handle themselves (a device, the real-time loop, perception, a bug) ends in the safe
        stop and FAULT (`fault_stop`)."""
        try:
            return self._run_stages()
        except Exception as exc:  # noqa: BLE001 - every fault in a session ends in a safe stop
            self.fault_stop(exc)
            return self.result

    def _run_stages(self) -> SessionResult:
        try:
            self._stage(ScanState.PREPARE, "session started")
            self.prepare()
            self._stage(ScanState.PLAN_TACTILE, "template loaded, F/T biased")
            lines = self.plan_tactile()
            self._stage(ScanState.TACTILE_SWEEP, f"{len(lines)} lines mapped onto the surface")
            self.tactile_sweeps(lines)
            self._stage(ScanState.STERNUM_PATHS, f"{len(self.result.rib_sweeps)} lines swept")
            self.sternum_sweeps()
            self._stage(ScanState.TACTILE_CLOUD, f"{len(self.result.sternum_sweeps)} sternum paths swept")
            self.build_cloud()
            self._stage(ScanState.REGISTER, f"tactile cloud of {len(self.result.cloud.points_scan)} points")
            self.register()
            self._stage(ScanState.PLAN_US, "registered")
            self.plan_us()
            self._stage(ScanState.US_SCAN, "intercostal path mapped")
            self.us_scan()
            self.stop_watching_breathing()
            self._stage(ScanState.RECONSTRUCT, f"{len(self.result.frames)} frames")
            self.reconstruct()
            self._stage(ScanState.DONE, "session complete")
        except SessionAborted as exc:
            if self.sm.state != ScanState.ABORTING:
                self.sm.abort(str(exc))
            self.retract()
            self.sm.aborted_done("retracted after abort")
        except MotionPlanRefused as exc:  # before the stage's motions: hold where the robot is
            self.sm.fault(str(exc))
        except SessionFault as exc:
            stop = self.runner.core.supervisor.trip is None  # not a trip: the procedure's own fault
            if stop:
                self.runner.core.request_fault(str(exc))
            self.complete_safe_stop(stop_requested=stop)
            self.sm.fault(str(exc))
        except RegistrationRefused as exc:
            self.result.registration = {"refused": exc.reason}
            self.retract_safely()
            self.sm.fault(f"registration refused: {exc.reason}")
        finally:
            self.stop_watching_breathing()
        return self.result

    def fault_stop(self, exc: BaseException) -> None:
        """An error the stages did not handle: the safe stop (the control core latches application_fault,
        retracts along the tool axis, then holds), the session in FAULT naming the exception, which the
        result keeps (`error`) for the report. If the robot cannot be reached any more (the real-time loop
        ended), that is named too; the loop's own watchdogs and the robot's then hold it."""
        error = f"{type(exc).__name__}: {exc}"
        self.result.error = error
        reason = f"application_fault: {error}"
        try:
            self.runner.core.request_fault(error)
            self.complete_safe_stop(stop_requested=True)
        except Exception as stop_exc:  # noqa: BLE001 - the fault is reported whatever the stop met
            reason += f"; safe stop not confirmed: {type(stop_exc).__name__}: {stop_exc}"
        self.sm.fault(reason)

    def request_abort(self, reason: str = "operator abort") -> None:
        self.sm.abort(reason)
        self.abort_event.set()

    def retract(self) -> None:
        """Abort: lift along the tool axis with stiff gains, then hold (never leaves the tool pressing)."""
        run = self.runner.runner
        run.core.set_gains(hold_gains(), blend_s=0.0)
        T = run.observation().T_base_tool
        T_up = T.copy()
        T_up[:3, 3] -= 0.04 * T[:3, 2]
        run.run(LinearMove(T, T_up, v_max_m_s=0.02), max_s=10.0)

    def complete_safe_stop(self, stop_requested: bool = False) -> None:
        """After a trip the control core retracts along the tool axis and then holds; keep the cycles
        coming until the retract is done (a real-time process does this on its own). stop_requested: a
        fault stop was asked for (like an e-stop, it latches at the loop's next cycle)."""
        run = self.runner.runner
        sup = run.core.supervisor
        if stop_requested or sup.estop_requested:
            for _ in range(LATCH_CYCLES):
                if sup.trip is not None:
                    break
                run.cycle(run.core.controller.T_base_tool_d)
        if sup.trip is None:
            return
        lim = sup.limits
        T = run.core.controller.T_base_tool_d
        for _ in range(int((lim.retract_distance_m / lim.retract_speed_m_s + 0.5) / 1e-3)):
            run.cycle(T)

    def retract_safely(self) -> None:
        if self.runner.core.supervisor.trip is None:
            self.retract()

    # --- stages -------------------------------------------------------------------------------------

    def prepare(self) -> None:
        if len(self.template.bone_2d_m) < 100:
            raise SessionFault("template has too few bone points")
        self.runner.bias_ft()

    def plan_tactile(self) -> list:
        if self.options.corners_base is not None:
            corners = np.asarray(self.options.corners_base, dtype=float)
        else:
            corners = rgbd_corners(self.devices.depth_points_base())
        self.result.corners_base = corners
        template = self.scan_template.without(*self.options.drop_lines)
        lines = [l for l in map_template_to_surface(template, corners) if l.kind == "parallel"][: self.options.lines]
        self._n_out = -lines[0].R_base_tool[:, 2]
        self.options.on_data(
            "path_planned",
            {
                "lines_base_m": [[l.p_start_base.tolist(), l.p_end_base.tolist()] for l in lines],
                "corners_base_m": corners.tolist(),
            },
        )
        from rus_service.planning.plan_check import PlanBudget
        from rus_service.session_plan import check_before_motion

        core = self.runner.core
        self._plan_budget = PlanBudget()  # both stages' checks, their elbow searches included
        tactile, us_ahead = check_before_motion(
            core.model,
            core.supervisor.limits,
            lines,
            corners,
            template,
            self.template,
            self._q(),
            self._posture(),
            self.options.speed_m_s,
            self.options.fan_l_adj_m,
            budget=self._plan_budget,
        )
        self._plan_checked("tactile", tactile)
        self._plan_checked("us_ahead", us_ahead, moves_elbow=False)  # PLAN_US, ahead: on the corners' prior
        self._move_elbow("tactile")
        return lines

    def _posture(self) -> np.ndarray:
        """The controller's null-space posture (a view of a real-time process's controller has none: its
        core takes the joint angles it starts from, taken here as the current ones)."""
        return getattr(self.runner.core.controller, "q_posture", self._q())

    def _plan_checked(self, stage: str, report, moves_elbow: bool = True) -> None:
        """Record a motion-plan check; refuse the session (nothing has moved) when the plan is infeasible.
        moves_elbow: the stage moves the elbow to the posture the check chose (`_move_elbow`)."""
        self.result.plan_checks[stage] = report.as_dict()
        if not report.feasible:
            raise MotionPlanRefused(f"motion plan refused: {report.reason}")
        if moves_elbow:
            self._planned_postures[stage] = report.q_posture

    def _move_elbow(self, stage: str) -> None:
        """The elbow posture the stage's plan check chose (None: the controller's own): set it as the controller's
        null-space posture, blended at the plan's ELBOW_MOVE_SPEED_RAD_S, and hold the tool where it is (in free
        space, every cycle through the supervisor, pause and abort honoured) until the arm has settled: its
        null-space error N (q_posture - q) within ELBOW_TOLERANCE_RAD on every joint (the controller's own
        equilibrium, whatever the tool's tracking error), or SessionFault after the blend and ELBOW_SETTLE_S."""
        q_posture = self._planned_postures.pop(stage, None)
        if q_posture is None:
            return
        from rus_service.planning.plan_check import ELBOW_MOVE_SPEED_RAD_S

        run = self.runner
        model = run.core.model
        blend_s = float(np.max(np.abs(q_posture - run.core.controller.q_posture))) / ELBOW_MOVE_SPEED_RAD_S
        T = run.core.controller.T_base_tool_d.copy()
        run.core.set_posture(q_posture, blend_s)
        t_end = run.active_s + blend_s
        while True:
            run.cycle(T)
            if run.active_s < t_end:
                continue
            q = self._q()
            jac = model.kinematics(q)[1]
            err = q_posture - q
            err = np.abs(err - np.linalg.pinv(jac) @ (jac @ err))
            if err.max() < ELBOW_TOLERANCE_RAD:
                return
            if run.active_s > t_end + ELBOW_SETTLE_S:
                j = int(np.argmax(err))
                raise SessionFault(
                    f"the elbow did not settle at the planned posture within {blend_s + ELBOW_SETTLE_S:.1f} s: "
                    f"joint A{j + 1} {np.degrees(err[j]):.1f} deg off in the null space"
                )

    def _sweep_line(
        self, name: str, T_above: np.ndarray, direction: np.ndarray, length: float, path_base: np.ndarray | None = None
    ) -> TactileSweep:
        rec = run_tactile_sweep(
            self.runner,
            T_above,
            direction,
            length,
            force_n=self.options.force_n,
            speed_m_s=self.options.speed_m_s,
            lift_m=self.options.lift_m,
            path_base=path_base,
        )
        if rec.outcome != "done":
            self.runner.checkpoint(self.runner.core.controller.T_base_tool_d)
            raise SessionFault(f"sweep {name} ended with {rec.outcome}")
        a = rec.arrays()
        p_tip = a["p_base_tool"]
        if self.options.respiration_compensation and self.respiration is not None and self.respiration.compensates():
            # each sample where it was on the chest at end-exhale: the depth the classifier reads is then the
            # indentation relative to the moving surface, and the cloud is at one respiratory phase
            p_tip = p_tip - self.respiration.displacement(a["t_s"])
            self.result.respiration.setdefault("compensated_lines", []).append(name)
        sweep = resample_sweep(p_tip, a["axis_base_tool"], a["t_s"], a["wrench_tool"])
        detection = self.classifier.classify_depth(sweep.depth_m)
        self.result.signals.append((name, sweep.s_m, sweep.depth_m, detection.is_bone))
        return TactileSweep(sweep.p_tip, rib_extent(detection), name)

    def watch_breathing(self) -> None:
        """Start the respiration estimate on the devices' view of the chest (a patch about corner 0 of the scan
        region, a frame every FRAME_PERIOD_S of robot time, before the cycle due, the estimate published on
        `state/respiration` every 30 frames), from the first tactile line to the end of the ultrasound scan;
        nothing when the devices do not show it (no chest_points_base: the result says so)."""
        chest = getattr(self.devices, "chest_points_base", None)
        if chest is None:
            self.result.respiration["unavailable"] = "the devices give no view of the chest (chest_points_base)"
            return
        if self._breathing_watch is not None or self.result.corners_base is None:
            return
        patch = PatchGeometry.from_corners(self.result.corners_base, half_size_m=self.options.respiration_patch_m)
        estimate = self.respiration = RespirationEstimate(patch)
        next_t = self.runner.t_s

        def watch(t_s: float) -> None:
            nonlocal next_t
            if t_s < next_t:
                return
            next_t += FRAME_PERIOD_S  # at the camera's rate; after a gap (a pause holds without frames) from now
            if next_t <= t_s:
                next_t = t_s + FRAME_PERIOD_S
            estimate.push(t_s, chest(patch.square_base()))
            if estimate.frames % 30 == 0:
                self.options.on_data("respiration", estimate.state(t_s))

        self._breathing_watch = watch
        self.runner.watchers.append(watch)

    def stop_watching_breathing(self) -> None:
        """End the respiration estimate's frames; the result keeps its last state."""
        watch, self._breathing_watch = self._breathing_watch, None
        if watch is None:
            return
        self.runner.watchers.remove(watch)
        if self.respiration is not None:
            state = self.respiration.state(self.runner.t_s)
            self.result.respiration.update(state)
            self.options.on_data("respiration", state)

    def tactile_sweeps(self, lines) -> None:
        self.watch_breathing()
        model = self.runner.core.model
        for k, line in enumerate(lines):
            T0 = line.T_base_tool(0.0)
            T0[:3, 3] += ABOVE_SURFACE_M * self._n_out
            T0 = untwisted_pose(model, T0, self._q())
            direction = line.p_end_base - line.p_start_base
            self.result.rib_sweeps.append(self._sweep_line(line.name, T0, direction, float(np.linalg.norm(direction))))
            self.options.on_progress(ScanState.TACTILE_SWEEP.value, (k + 1) / len(lines), f"line {line.name} done")

    def sternum_sweeps(self) -> None:
        rib_cloud = tactile_cloud(self.result.rib_sweeps)
        paths = sternum_paths(self.result.rib_sweeps, rib_cloud)
        model = self.runner.core.model
        for k, path in enumerate(paths):
            w = np.asarray(path.waypoints, dtype=float)
            T0 = np.eye(4)
            T0[:3, :3] = self.result_line_rotation(w[-1] - w[0])
            T0[:3, 3] = w[0] + (ABOVE_SURFACE_M + 0.005) * self._n_out
            T0 = untwisted_pose(model, T0, self._q())
            self.result.sternum_sweeps.append(
                self._sweep_line(f"S{k + 1}", T0, w[-1] - w[0], float(np.linalg.norm(w[-1] - w[0])), path_base=w)
            )
            self.options.on_progress(ScanState.STERNUM_PATHS.value, (k + 1) / len(paths), f"sternum path S{k + 1} done")

    def result_line_rotation(self, direction: np.ndarray) -> np.ndarray:
        z = -self._n_out
        x = direction - (direction @ z) * z
        x /= np.linalg.norm(x)
        return np.column_stack([x, np.cross(z, x), z])

    def build_cloud(self) -> None:
        self.result.cloud = tactile_cloud(self.result.rib_sweeps, self.result.sternum_sweeps)
        cloud = self.result.cloud
        pts = cloud.frame.to_frame(np.column_stack([cloud.points_scan, np.zeros(len(cloud.points_scan))]))
        self.options.on_data("tactile_cloud", {"points_m": pts, "labels": cloud.band_index.tolist()})

    def register(self) -> None:
        cloud = self.result.cloud
        X = cloud.points_scan
        rng = np.random.default_rng(0)
        if len(X) > N_REGISTRATION_POINTS:
            X = X[rng.choice(len(X), N_REGISTRATION_POINTS, replace=False)]
        T_scan_base = np.linalg.inv(cloud.frame.T_frame_scan)
        T_prior = planar(T_scan_base @ frame_from_corners(self.result.corners_base))
        t0 = time.perf_counter()
        reg = register_rigid_cpd(
            X,
            self.template.bone_2d_m,
            T_prior,
            rib_pitch_m=self.template.rib_pitch_m,
            shift_axis_data=T_prior[:2, :2] @ [0.0, 1.0],
        )
        self.result.T_scan_template = reg.T_data_template
        self.result.registration = {
            "register_s": time.perf_counter() - t0,
            "likelihood_gap": reg.likelihood_gap,
            "explained_fraction": reg.explained_fraction,
        }
        Y = transform_points(reg.T_data_template, self.template.bone_2d_m)
        self.options.on_data(
            "template_registered", {"points_m": cloud.frame.to_frame(np.column_stack([Y, np.zeros(len(Y))]))}
        )

    def template_to_base(self, points_template: np.ndarray) -> np.ndarray:
        """Template-frame points (K, 2 or 3; top view used) to base: through the registration into the scan
        frame, lifted onto the scan plane."""
        p2 = transform_points(self.result.T_scan_template, np.asarray(points_template, dtype=float)[:, :2])
        return self.result.cloud.frame.to_frame(np.column_stack([p2, np.zeros(len(p2))]))

    def plan_us(self) -> None:
        self.result.path_template = np.vstack([self.template.path_start_m, self.template.path_end_m])
        self.result.path_base = self.template_to_base(self.result.path_template)
        self.options.on_data("path_mapped", {"waypoints_m": self.result.path_base, "normal_base": self._n_out})
        from rus_service.session_plan import check_us

        core = self.runner.core
        self._plan_checked(
            "us",
            check_us(
                core.model,
                core.supervisor.limits,
                self.result.path_base,
                self._n_out,
                self.result.corners_base,
                self._q(),
                self._posture(),
                self.options.fan_l_adj_m,
                budget=self._plan_budget,
            ),
        )

    def us_scan(self) -> None:
        if not self.options.confirm_tool_change("probe"):
            raise SessionAborted("the operator did not confirm the tool change")
        run = self.runner
        run.core.set_gains(hold_gains(), blend_s=0.2)
        T = run.observation().T_base_tool
        T_up = T.copy()
        T_up[:3, 3] += 0.06 * self._n_out
        run.run(LinearMove(T, T_up), max_s=10.0)
        self.devices.change_tool("probe")
        self.runner.runner.tool_changed("probe")  # the control model, F/T load and bias of the new tool
        self._move_elbow("us")  # the probe's posture, if PLAN_US chose another elbow
        start, end = self.result.path_base
        direction = end - start
        length = float(np.linalg.norm(direction))
        T_above = probe_pose(start + ABOVE_SURFACE_M * self._n_out, self._n_out, direction)
        T_flip = T_above @ np.diag([-1.0, -1.0, 1.0, 1.0])  # the probe turned by 180 deg: same image plane
        q = self._q()
        model = run.core.model
        T_above = min((T_above, T_flip), key=lambda T: abs(model.solve_ik(T, q)[6]))
        run.core.set_gains(hold_gains(), blend_s=0.2)
        if run.run(LinearMove(run.observation().T_base_tool, T_above), max_s=20.0) != "arrived":
            raise SessionFault("could not reach the start of the ultrasound path")
        schedule = FanSchedule(FAN_MIN_RUN)
        swept: Sweep | None = None
        last_target = None  # the newest frame's segmentation that found the target
        cycles = 0

        def sweep(T_contact: np.ndarray) -> tuple[Sweep, float]:
            nonlocal swept
            swept = Sweep(T_contact, direction, length, self.options.us_speed_m_s)
            return swept, math.inf  # no time budget: the fan motions run within the sweep

        def frames_and_fans(out) -> None:
            """Every BMODE_PERIOD_CYCLES sweep cycles: a B-mode frame, and the fan motions it decides."""
            nonlocal cycles, last_target
            cycles += 1
            if cycles % BMODE_PERIOD_CYCLES:
                return
            fv = self._capture()
            if fv.target.found:
                last_target = fv.target
            for leaving_bone, T_at in schedule.update(fv.view, run.core.controller.T_base_tool_d):
                if T_at is None:
                    self._fan_motion(leaving_bone, direction, last_target)
                else:
                    self._late_fan_motion(T_at, leaving_bone, direction, last_target)
            self.options.on_progress(ScanState.US_SCAN.value, swept.progress, "scanning")

        outcome = approach_sweep_lift(
            run,
            T_above,
            self.options.probe_force_n,
            sweep,
            settle_s=0.8,
            lift_m=0.04,
            lift_dwell_s=0.0,
            on_cycle=frames_and_fans,
        )
        if outcome.startswith("approach:"):
            raise SessionFault("no contact at the start of the ultrasound path")
        if outcome != "done":  # a lift that did not arrive leaves the probe on the skin: safe stop
            raise SessionFault(f"the ultrasound sweep ended with {outcome}")

    def _capture(self):
        """Grab, classify and record the newest frame (search band along its beam, see tilted_band);
        returns its FrameView."""
        seq, t_s, image, T_base_probe = self.devices.bmode_frame()
        if self.options.respiration_compensation and self.respiration is not None and self.respiration.compensates():
            T_base_probe = T_base_probe.copy()  # the frame where it would be at end-exhale (the tactile cloud's phase)
            T_base_probe[:3, 3] -= self.respiration.displacement(t_s)[0]
        cos_tilt = -T_base_probe[:3, 2] @ self._n_out
        fv = classify_frame_view(
            image,
            self.devices.pixel_spacing_m,
            target_band_m=tilted_band(US_TARGET_BAND_M, cos_tilt),
            min_target_height_m=TARGET_MIN_HEIGHT_M,
            reject_band_top=True,
            shallow_band_m=tilted_band(US_SHALLOW_TARGET_BAND_M, cos_tilt),
        )
        self.result.frames.append((t_s, T_base_probe, fv.view.value, fv.target, fv.unseen_columns))
        self.options.on_data("us_image", {"image": image, "seq": seq, "t_s": t_s, "T_base_image": T_base_probe})
        return fv

    def _late_fan_motion(self, T_at: np.ndarray, leaving_bone: bool, direction: np.ndarray, target) -> None:
        """A fan motion at an edge passed earlier (commanded pose T_at on the path): slide back to it along
        the path, fan there, slide forward to where the sweep is; the sweep then continues."""
        run = self.runner
        T_here = run.core.controller.T_base_tool_d
        back_m = float((T_here[:3, 3] - T_at[:3, 3]) @ direction / np.linalg.norm(direction))
        if back_m > 0:
            run.run(Sweep(T_here, -direction, back_m, US_SPEED_M_S * 2), max_s=30.0)
        self._fan_motion(leaving_bone, direction, target)
        if back_m > 0:
            run.run(Sweep(run.core.controller.T_base_tool_d, direction, back_m, US_SPEED_M_S * 2), max_s=30.0)

    def _fan_motion(self, leaving_bone: bool, direction: np.ndarray, target) -> None:
        """Seed paper Sec. III-D-2: move by L_adj into the gap, tilt by theta (Eq. 5) towards the hidden
        target, image, tilt back and return; the sweep then continues from where it was.

        The tilt is made from five positions around the transition, the last L_adj into the gap
        (the paper's): a rib crosses the 40 mm aperture obliquely, so its shadow leaves (or reaches)
        the target over 10-20 mm of path, and one tilt reaches under the rib only where its edge
        lies about 8 mm behind the probe (see fan_moves). theta is Eq. 5 for the top of the target
        in the newest frame that showed it (the paper's "nearest intercostal space"; see
        fan_tilt_depth_px); every fan of the FanSchedule follows one."""
        l_adj = self.options.fan_l_adj_m if leaving_bone else -self.options.fan_l_adj_m  # leaving: look back
        s = self.devices.pixel_spacing_m
        c_h_px = fan_c_h_px(  # every fan follows a target frame; else the plan's depth
            None if target is None else target.mask, self.template.target_depth_m / s, US_TARGET_BAND_M[0] / s
        )
        theta = fan_tilt_angle(l_adj, c_h_px, self.devices.pixel_spacing_m)
        T_transition = self.runner.core.controller.T_base_tool_d  # the sweep's commanded pose
        for move_m in fan_moves(l_adj):
            self._tilt_and_image(T_transition, direction, move_m, l_adj, theta)
        edge = ("bone", "window") if leaving_bone else ("window", "bone")
        self.result.fan_motions.append(
            {"t_s": self.runner.t_s, "l_adj_m": l_adj, "theta_rad": float(theta), "from": edge[0], "to": edge[1]}
        )

    def _tilt_and_image(
        self, T_transition: np.ndarray, direction: np.ndarray, move_m: float, l_adj: float, theta: float
    ) -> None:
        """From the commanded pose at the transition, move by move_m along the scan direction (m, signed),
        tilt by |theta| so that the beam looks back against sgn(l_adj) along the path, image during the
        tilt and at full tilt, tilt back and return to the transition pose. Every target is set from the
        commanded transition pose, not from where the compliant, sliding probe lags behind it, so that
        the tilts do not drift and the sweep resumes where it was."""
        run = self.runner
        if move_m:
            run.run(Sweep(T_transition, direction * np.sign(move_m), abs(move_m), US_SPEED_M_S * 2), max_s=10.0)
        T_moved = run.core.controller.T_base_tool_d
        tilt = Tilt(
            T_moved, fan_tilt_about_aperture(l_adj, T_moved[:3, 1] @ direction, theta), axis_tool=(1.0, 0.0, 0.0)
        )
        cycles = 0

        def image_while_tilting(out) -> None:
            nonlocal cycles
            cycles += 1
            if cycles % BMODE_PERIOD_CYCLES == 0:
                self._capture()

        run.run(tilt, max_s=math.inf, on_cycle=image_while_tilting)
        T = run.core.controller.T_base_tool_d.copy()  # the tilt's last target
        for _ in range(5):  # image at the full tilt
            for _ in range(BMODE_PERIOD_CYCLES):
                run.cycle(T)
            self._capture()
        run.run(Tilt(T, -tilt.angle, axis_tool=(1.0, 0.0, 0.0)), max_s=10.0)
        if move_m:
            run.run(
                Sweep(run.core.controller.T_base_tool_d, -direction * np.sign(move_m), abs(move_m), US_SPEED_M_S * 2),
                max_s=10.0,
            )

    def reconstruct(self) -> None:
        """The target's surface: the outlines of the segmented, tracked frames in the base frame."""
        points = target_outline_points(self.result.frames, self.devices.pixel_spacing_m, US_TARGET_BAND_M)
        self.result.target_points_base = largest_clusters(points) if len(points) else np.zeros((0, 3))

    def _q(self) -> np.ndarray:
        return self.runner.runner.q()
