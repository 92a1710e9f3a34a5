"""A whole scan session on the simulated cell, in lock-step and in-process, with ground-truth metrics.

`SimDevices` gives the procedure the cell's RGB-D point cloud (through the HAL's point cloud from depth
and intrinsics) and B-mode frames with the probe pose at capture; `SimSessionRunner` is the lock-step
runner that also handles the simulated tool change (a new control model, F/T load and bias).
`run_sim_session` runs one and scores it against the cell's truth (`sim_backend.eval.truth`): registration error against the true
phantom pose, mapped path against the truly mapped path (MNND, Hausdorff, waypoint-paired) and the
reconstructed target against the phantom's target surface (the paper's "CT ground truth").
"""

from __future__ import annotations

import time

import numpy as np

from rus_service.control.core import ControlCore
from rus_service.control.lockstep import LockstepRunner
from rus_service.control.robot_model import RobotModel
from rus_service.control.safety import SafetyLimits
from rus_service.hal.rgbd import CameraIntrinsics, points_base_from_depth
from rus_service.procedure import ScanProcedure
from rus_service.scan_state import ScanStateMachine
from rus_service.session_types import SessionOptions
from rus_service.template_bundle import TemplateBundle
from sim_backend.cell.cell import CellConfig, SimCell
from sim_backend.cell.phantom import load_phantom_spec
from sim_backend.eval.registration_eval import random_pose
from sim_backend.eval.truth import session_metrics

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
        return points_base_from_depth(depth, intr, cam.T_base_camera_calibrated)  # the hand-eye calibration

    def chest_points_base(self, region_base: np.ndarray) -> np.ndarray:
        """(N, 3) base-frame points, m, of the RGB-D camera's pixels over the region whose corners are
        `region_base` (K, 3; base frame, m), with the chest where it is now: the respiration estimate's patch
        (rus_service.perception.respiration), rendered for those pixels alone."""
        cam = self.cell.depth_camera()
        square = np.asarray(region_base, dtype=float)
        uv, _ = cam.project_base(square)
        u0, v0 = np.floor(uv.min(axis=0)).astype(int)
        u1, v1 = np.ceil(uv.max(axis=0)).astype(int) + 1
        depth = cam.render_patch((u0, v0, u1, v1), self.cell.T_base_phantom_now(), frame_index=self.depth_frames)
        self.depth_frames += 1
        u0, v0 = max(0, u0), max(0, v0)
        intr = CameraIntrinsics(cam.fx, cam.fy, cam.cx - u0, cam.cy - v0, depth.shape[1], depth.shape[0])
        return points_base_from_depth(depth, intr, cam.T_base_camera_calibrated)

    def bmode_frame(self):
        seq, t_s, image = self.cell.capture_bmode()
        return seq, t_s, image, self.cell.tracked_probe_pose()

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


def build_sim_cell(
    phantom="C", seed: int = 0, random_phantom_pose: bool = True, delay_cycles: int | None = None, fidelity=None
) -> SimCell:
    """The cell with a phantom (a preset name or a PhantomSpec) at a seeded random pose on the table;
    delay_cycles None: the profile's; fidelity: profile name, file or profile (None: ideal)."""
    spec = load_phantom_spec(phantom) if not hasattr(phantom, "rib_pitch_m") else phantom
    rng = np.random.default_rng(seed)
    T_base_phantom = random_pose(spec, rng) if random_phantom_pose else None
    return SimCell(
        CellConfig(phantom=spec, seed=seed, delay_cycles=delay_cycles, T_base_phantom=T_base_phantom, fidelity=fidelity)
    )


def build_sim_session(
    phantom="C",
    seed: int = 0,
    random_phantom_pose: bool = True,
    delay_cycles: int | None = None,
    realtime: bool = False,
    limits: SafetyLimits | None = None,
    fidelity=None,
):
    """The cell (phantom at a seeded random pose; fidelity: its profile, None ideal), the lock-step runner with a
    biased F/T, the devices. limits: the safety supervisor's (default SafetyLimits(); the daemon's from its
    `[control]`)."""
    cell = build_sim_cell(phantom, seed, random_phantom_pose, delay_cycles, fidelity)
    q = np.array(cell.arm_snapshot().q)
    runner = SimSessionRunner(cell, ControlCore(RobotModel("indenter"), q, limits=limits), realtime=realtime)
    return cell, runner, SimDevices(cell)


def run_sim_session(
    template: TemplateBundle,
    phantom="C",
    seed: int = 0,
    options: SessionOptions | None = None,
    classifier=None,
    sm: ScanStateMachine | None = None,
    fidelity=None,
    random_phantom_pose: bool = True,
):
    """One whole session in lock-step; returns (procedure, result, metrics). random_phantom_pose=False:
    the phantom at its spec's pose (a campaign draws the pose into the spec)."""
    cell, runner, devices = build_sim_session(phantom, seed, random_phantom_pose, fidelity=fidelity)
    sm = sm or ScanStateMachine()
    proc = ScanProcedure(runner, devices, template, sm, options, classifier=classifier)
    result = proc.run()
    return proc, result, session_metrics(cell, template, result)
