"""A whole scan session on the simulated cell, in lock-step and in-process, with ground-truth metrics.

`SimDevices` gives the procedure the cell's RGB-D point cloud (through the HAL's point cloud from depth
and intrinsics) and B-mode frames with the probe pose at capture; `SimSessionRunner` is the lock-step
runner that also handles the simulated tool change (a new control model, F/T load and bias).
`session_metrics` compares the outcome with the cell's truth: registration error against the true
phantom pose, mapped path against the truly mapped path (MNND, Hausdorff, waypoint-paired) and the
reconstructed target against the phantom's target surface (the paper's "CT ground truth").
"""
from __future__ import annotations

import time

import numpy as np

from rus_service.control.core import ControlCore
from rus_service.control.lockstep import LockstepRunner
from rus_service.control.robot_model import RobotModel
from rus_service.hal.rgbd import CameraIntrinsics, point_cloud_from_depth, transform_points
from rus_service.planning.intercostal import apply_transform
from rus_service.planning.metrics import hausdorff, mnnd, paired_error, transform_error
from rus_service.planning.registration_eval import planar, random_pose
from rus_service.procedure import ScanProcedure, SessionOptions, SessionResult
from rus_service.scan_state import ScanStateMachine
from rus_service.template_bundle import TemplateBundle
from sim_backend.cell import CellConfig, SimCell
from sim_backend.phantom import load_phantom_spec

PIXEL_SPACING_M = 0.067e-3


class SimDevices:
    pixel_spacing_m = PIXEL_SPACING_M

    def __init__(self, cell: SimCell):
        self.cell = cell
        self.depth_frames = 0

    def depth_points_base(self) -> np.ndarray:
        cam = self.cell.depth_camera()
        depth = cam.render_depth(frame_index=self.depth_frames)
        self.depth_frames += 1
        intr = CameraIntrinsics(cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height)
        p = point_cloud_from_depth(depth, intr).reshape(-1, 3)
        p = p[np.isfinite(p).all(axis=1)]
        return transform_points(cam.T_base_camera, p)

    def bmode_frame(self):
        seq, t_s, image = self.cell.capture_bmode()
        T_base_probe = self.cell.arm.model.T_base_frame(self.cell.arm_snapshot().q, "tool")
        return seq, t_s, image, T_base_probe

    def change_tool(self, tool: str) -> None:
        self.cell.change_tool(tool)


class SimSessionRunner(LockstepRunner):
    """Lock-step runner whose control core follows the simulated tool change.

    realtime=True paces the simulation to the wall clock (one simulated second per second; the
    daemon's `[sim] lockstep = false`); otherwise it runs as fast as the machine allows.
    """

    def __init__(self, cell, core, realtime: bool = False):
        super().__init__(cell, core)
        self.realtime = realtime
        self._wall0 = time.monotonic()
        self._sim0 = cell.arm_snapshot().t_s

    def cycle(self, T_base_tool_d):
        out = super().cycle(T_base_tool_d)
        if self.realtime:
            ahead = (self.t_s - self._sim0) - (time.monotonic() - self._wall0)
            if ahead > 0.002:
                time.sleep(ahead)
        return out

    def q(self) -> np.ndarray:
        return np.array(self.cell.arm_snapshot().q)

    def tool_changed(self, tool: str) -> None:
        q = self.q()
        self.core = ControlCore(RobotModel(tool), q, limits=self.core.supervisor.limits)
        self.last = None
        self.core.set_target(self.core.model.T_base_frame(q, "tool"), self.t_s)
        self.bias_ft()


def build_sim_session(phantom="C", seed: int = 0, random_phantom_pose: bool = True, delay_cycles: int = 1,
                      realtime: bool = False):
    """The cell (phantom at a seeded random pose), the lock-step runner with a biased F/T, the devices."""
    spec = load_phantom_spec(phantom) if not hasattr(phantom, "rib_pitch_m") else phantom
    rng = np.random.default_rng(seed)
    T_base_phantom = random_pose(spec, rng) if random_phantom_pose else None
    cell = SimCell(CellConfig(phantom=spec, seed=seed, delay_cycles=delay_cycles, T_base_phantom=T_base_phantom))
    q = np.array(cell.arm_snapshot().q)
    runner = SimSessionRunner(cell, ControlCore(RobotModel("indenter"), q), realtime=realtime)
    return cell, runner, SimDevices(cell)


def session_metrics(cell: SimCell, template: TemplateBundle, result: SessionResult) -> dict:
    """Errors of the session against the cell's truth (mm, deg at the edge)."""
    out: dict = {}
    phantom = cell.phantom
    if result.T_scan_template is not None:
        T_scan_base = np.linalg.inv(result.cloud.frame.T_frame_scan)
        T_true = planar(T_scan_base @ phantom.T_base_phantom)
        out["registration"] = transform_error(result.T_scan_template, T_true).as_dict()
        path = np.linspace(template.path_start_m[:2], template.path_end_m[:2], 100)
        est = apply_transform(result.T_scan_template, path)
        true = apply_transform(T_true, path)
        out["path_mnnd_mm"] = mnnd(est, true) * 1e3
        out["path_hausdorff_mm"] = hausdorff(est, true) * 1e3
        out["path_paired_mm"] = paired_error(est, true).mean_m * 1e3
    if result.target_points_base is not None and len(result.target_points_base):
        truth = phantom.to_base(phantom.target_surface_points(0.5e-3))
        rec = result.target_points_base
        # Only the part of the true surface the scan covered counts (the path's extent along it).
        start, end = result.path_base
        d = (end - start) / np.linalg.norm(end - start)
        s_rec = (rec - start) @ d
        s_true = (truth - start) @ d
        covered = truth[(s_true >= s_rec.min()) & (s_true <= s_rec.max())]
        out["target_mnnd_mm"] = float(np.mean(_nn(rec, truth))) * 1e3
        out["target_hausdorff_mm"] = hausdorff(rec, covered) * 1e3 if len(covered) else None
        out["target_points"] = int(len(rec))
    out["fan_motions"] = len(result.fan_motions)
    out["frames"] = len(result.frames)
    return out


def _nn(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    from scipy.spatial import cKDTree

    return cKDTree(b).query(a)[0]


def run_sim_session(template: TemplateBundle, phantom="C", seed: int = 0, options: SessionOptions | None = None,
                    classifier=None, sm: ScanStateMachine | None = None):
    """One whole session in lock-step; returns (procedure, result, metrics)."""
    cell, runner, devices = build_sim_session(phantom, seed)
    sm = sm or ScanStateMachine()
    proc = ScanProcedure(runner, devices, template, sm, options, classifier=classifier)
    result = proc.run()
    return proc, result, session_metrics(cell, template, result)
