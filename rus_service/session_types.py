"""What a scan session takes and gives: its options, its devices, its result, and the errors that end it."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from rus_service.planning.tactile_cloud import TactileCloud
from rus_service.seed_paper import SWEEP_FORCE_N, SWEEP_SPEED_M_S

US_SPEED_M_S = 5e-3  # probe speed along the intercostal path, m/s


class SessionAborted(Exception):
    pass


class SessionFault(Exception):
    pass


class MotionPlanRefused(SessionFault):
    """The motion-plan check refused the session before its motions began (PLAN_TACTILE or PLAN_US)."""


class Devices(Protocol):
    """The session's devices. Optional: `chest_points_base(region_base (K, 3)) -> (N, 3)`, the RGB-D points (base
    frame, m) over a region of the chest now, which the respiration estimate watches (the simulator's devices
    have it; without it the session runs without the estimate, and its result says so)."""

    pixel_spacing_m: float

    def depth_points_base(self) -> np.ndarray:
        """(N, 3) RGB-D point cloud of the workspace in the base frame, m (NaN-free)."""

    def bmode_frame(self) -> tuple[int, float, np.ndarray, np.ndarray]:
        """(sequence, t_s, uint8 image, T_base_probe at capture) of the newest ultrasound frame."""

    def change_tool(self, tool: str) -> None: ...


@dataclass
class SessionOptions:
    corners_base: np.ndarray | None = None  # operator corners (4, 3); None: from the RGB-D cloud
    force_n: float = SWEEP_FORCE_N  # tactile sweep force set-point, N
    speed_m_s: float = SWEEP_SPEED_M_S
    probe_force_n: float = SWEEP_FORCE_N  # US scan force set-point, N
    us_speed_m_s: float = US_SPEED_M_S  # probe speed along the intercostal path, m/s
    lift_m: float = 0.03  # lift off the surface after each tactile line, m
    lines: int = 8  # how many of the eight parallel lines to sweep
    drop_lines: tuple[str, ...] = ()
    fan_l_adj_m: float = 0.010
    # the tactile samples corrected by the respiration estimate to end-exhale (rus_service.perception.respiration;
    # the estimate is made and published either way, where the devices show the chest: chest_points_base)
    respiration_compensation: bool = True
    respiration_patch_m: float = 0.025  # half size of the watched patch of chest about corner 0, m
    confirm_tool_change: Callable[[str], bool] = lambda tool: True
    on_progress: Callable[[str, float, str], None] = lambda stage, fraction, message: None
    on_data: Callable[[str, dict], None] = lambda topic, payload: None


@dataclass
class SessionResult:
    corners_base: np.ndarray | None = None
    rib_sweeps: list = field(default_factory=list)  # TactileSweep per line (base frame)
    sternum_sweeps: list = field(default_factory=list)
    cloud: TactileCloud | None = None
    T_scan_template: np.ndarray | None = None  # 3x3, the registration (template -> scan frame)
    registration: dict = field(default_factory=dict)
    path_template: np.ndarray | None = None  # (2, 3) template path start, end
    path_base: np.ndarray | None = None  # (2, 3) mapped start, end (base frame)
    frames: list = field(default_factory=list)  # (t_s, T_base_probe, view, TargetSegmentation, unseen columns)
    fan_motions: list = field(default_factory=list)
    target_points_base: np.ndarray | None = None
    stage_s: dict = field(default_factory=dict)  # wall-clock time per stage, s
    stage_robot_s: dict = field(default_factory=dict)  # robot (simulated) time per stage, s
    signals: list = field(default_factory=list)  # per line: (s_m, depth_m, is_bone) for the report
    error: str | None = None  # the exception that ended the session in FAULT
    respiration: dict = field(default_factory=dict)  # the estimate after the tactile stage, lines compensated
    plan_checks: dict = field(
        default_factory=dict
    )  # "tactile", "us_ahead" (PLAN_TACTILE), "us" (PLAN_US): PlanReport.as_dict
