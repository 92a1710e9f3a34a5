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
from rus_service.hal.rgbd import CameraIntrinsics, points_base_from_depth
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
        return points_base_from_depth(depth, intr, cam.T_base_camera)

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
        """The control core of the new tool (ValueError while a trip is latched: a new core must not clear it)."""
        if self.core.supervisor.tripped:
            raise ValueError(f"the change to the {tool} is refused while a trip is latched")
        q = self.q()
        self.core = ControlCore(RobotModel(tool), q, limits=self.core.supervisor.limits)
        self.last = None
        self.core.set_target(self.core.model.T_base_frame(q, "tool"), self.t_s)
        self.bias_ft()


def build_sim_cell(phantom="C", seed: int = 0, random_phantom_pose: bool = True, delay_cycles: int = 1) -> SimCell:
    """The cell with a phantom (a preset name or a PhantomSpec) at a seeded random pose on the table."""
    spec = load_phantom_spec(phantom) if not hasattr(phantom, "rib_pitch_m") else phantom
    rng = np.random.default_rng(seed)
    T_base_phantom = random_pose(spec, rng) if random_phantom_pose else None
    return SimCell(CellConfig(phantom=spec, seed=seed, delay_cycles=delay_cycles, T_base_phantom=T_base_phantom))


def build_sim_session(phantom="C", seed: int = 0, random_phantom_pose: bool = True, delay_cycles: int = 1,
                      realtime: bool = False):
    """The cell (phantom at a seeded random pose), the lock-step runner with a biased F/T, the devices."""
    cell = build_sim_cell(phantom, seed, random_phantom_pose, delay_cycles)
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
        truth_phantom = phantom.target_surface_points(0.5e-3)
        truth = phantom.to_base(truth_phantom)
        rec = result.target_points_base
        # Only the part of the true surface the scan covered counts (the path's extent along it) ...
        start, end = result.path_base
        d = (end - start) / np.linalg.norm(end - start)
        s_rec = (rec - start) @ d
        s_true = (truth - start) @ d
        covered = (s_true >= s_rec.min()) & (s_true <= s_rec.max())
        # ... and of that, what ultrasound can image at all: a straight beam from the skin, tilted in the
        # scan plane by at most the fan motion's tilt, must reach it without crossing bone.
        scan_dir_phantom = phantom.T_base_phantom[:3, :3].T @ d
        imageable = imageable_from_skin(phantom, truth_phantom, scan_dir_phantom, np.radians(IMAGEABLE_TILT_DEG))
        d_rec = _nn(rec, truth)
        out["target_mnnd_mm"] = float(np.mean(d_rec)) * 1e3
        seen = covered & imageable
        out["target_hausdorff_mm"] = float(max(d_rec.max(), _nn(truth[seen], rec).max())) * 1e3 if seen.any() else None
        out["target_hausdorff_covered_mm"] = hausdorff(rec, truth[covered]) * 1e3 if covered.any() else None
        out["target_imageable_fraction"] = float(seen.sum() / max(covered.sum(), 1))
        out["target_points"] = int(len(rec))
    out["fan_motions"] = len(result.fan_motions)
    out["frames"] = len(result.frames)
    return out


IMAGEABLE_TILT_DEG = 30.0   # Eq. 5 with L_adj = 10 mm: 26.6 deg at the target's 20 mm depth, 30 deg at its top


def imageable_from_skin(phantom, points_phantom: np.ndarray, scan_dir_phantom: np.ndarray, tilt_max_rad: float,
                        n_tilts: int = 31, step_m: float = 0.5e-3, reach_m: float = 0.04) -> np.ndarray:
    """(N,) bool: which phantom-frame points (N, 3; m) a B-mode beam can reach from the skin.

    A point is imageable when, for some tilt a in [-tilt_max_rad, tilt_max_rad] of the beam from the
    phantom's vertical towards scan_dir_phantom (the plane a linear probe's fan motion tilts in), the
    straight line from it up to the skin enters no bone (the rib or sternum slab under the bone top
    surface, as the B-mode simulator shadows it). Sampled every step_m (less than the bone's
    thickness) up to reach_m. Everything under a rib that no such beam reaches is in a shadow no
    probe pose of the method can avoid.
    """
    p = np.asarray(points_phantom, dtype=float)
    d = np.array([scan_dir_phantom[0], scan_dir_phantom[1], 0.0])
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError("points_phantom: expected (N, 3)")
    if not np.linalg.norm(d) > 0:
        raise ValueError("scan_dir_phantom: must not be vertical")
    if not 0 <= tilt_max_rad < np.pi / 2:
        raise ValueError("tilt_max_rad: must be in [0, pi/2)")
    d /= np.linalg.norm(d)
    thickness = phantom.spec.rib_thickness_m
    t = np.arange(step_m, reach_m, step_m)
    seen = np.zeros(len(p), dtype=bool)
    for a in np.linspace(-tilt_max_rad, tilt_max_rad, n_tilts) if tilt_max_rad > 0 else [0.0]:
        todo = np.flatnonzero(~seen)
        if not len(todo):
            break
        u = np.array([np.sin(a) * d[0], np.sin(a) * d[1], np.cos(a)])
        q = p[todo, None, :] + t[None, :, None] * u
        x, y, z = q[..., 0], q[..., 1], q[..., 2]
        top = phantom.bone_top_z(x, y)
        with np.errstate(invalid="ignore"):
            blocked = ((z <= top) & (z >= top - thickness) & (z < phantom.surface_z(x, y))).any(axis=1)
        seen[todo[~blocked]] = True
    return seen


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
