"""Cartesian impedance in the tool frame (the seed paper's Eq. 4), for FRI TORQUE mode.

    tau = J^T [ K (x_d - x) - D v + F_d ] + N^T (k_n (q_n - q) - d_n dq) + C(q, dq) dq

with per-axis stiffness K and damping D in the `tool` frame (docs/contracts.md), the desired wrench
feed-forward F_d (the wrench the tool applies to the environment, tool frame: +F_z pushes into the
tissue), a null-space posture term projected with the damped pseudo-inverse, and Coriolis compensation.
Gravity is the robot's: the KUKA controller superposes its own gravity compensation on TORQUE-mode
commands (fri-wire-facts.md), and so does the simulated cell.

Controllers follow one shape: `update(state) -> tau` (Nm, (7,)). Gains change without a torque jump
through `set_gains(gains, blend_s)`, which interpolates every parameter linearly over `blend_s`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from rus_service.control.robot_model import N_JOINTS, RobotModel

# Seed-paper defaults: 1 N/m along the tool axis with a 3 N desired force, 500 N/m laterally.
SCAN_FORCE_N = 3.0
SCAN_AXIAL_STIFFNESS_N_M = 1.0
SCAN_LATERAL_STIFFNESS_N_M = 500.0
# Axial damping: force error D * v_z while the tip rides over a bone edge (v_z ~ 3 mm/s at 4.86 mm/s).
SCAN_AXIAL_DAMPING_NS_M = 30.0
# Rotational stiffness that keeps the tool normal to the surface against friction torques.
SCAN_ROT_STIFFNESS_NM_RAD = 40.0
# The twist about the tool axis moves only joint A7, whose link-side inertia with a slim tool is about
# 4e-4 kg m^2: its damping must stay near 0.1 Nms/rad for D*dt/I < 0.5 with one cycle of delay.
TWIST_STIFFNESS_NM_RAD = 5.0
TWIST_DAMPING_NMS_RAD = 0.1
NULLSPACE_DAMPING_RATIO = 0.7
DELAY_STABILITY_LIMIT = 0.5   # D_joint * dt / M_jj below this per joint (one cycle of actuation delay)


def _vec6(value, name: str) -> np.ndarray:
    v = np.asarray(value, dtype=float).reshape(-1)
    if v.shape != (6,) or not np.all(np.isfinite(v)):
        raise ValueError(f"{name} must be 6 finite numbers, got {value!r}")
    return v


@dataclass(frozen=True)
class ImpedanceGains:
    """Impedance parameters. Order of 6-vectors: x, y, z (N/m, Ns/m, N), rx, ry, rz (Nm/rad, Nms/rad, Nm),
    all in the tool frame."""

    stiffness: np.ndarray
    damping: np.ndarray
    wrench_ff: np.ndarray = field(default_factory=lambda: np.zeros(6))
    nullspace_stiffness_nm_rad: float = 10.0
    max_position_error_m: float = 0.02     # Cartesian error clipping
    max_rotation_error_rad: float = 0.2

    def __post_init__(self):
        for name in ("stiffness", "damping", "wrench_ff"):
            object.__setattr__(self, name, _vec6(getattr(self, name), name))
        if np.any(self.stiffness < 0) or np.any(self.damping < 0):
            raise ValueError("stiffness and damping must be non-negative")
        for name in ("nullspace_stiffness_nm_rad", "max_position_error_m",
                     "max_rotation_error_rad"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a non-negative finite number, got {value!r}")


def scan_gains(force_n: float = SCAN_FORCE_N, axial_stiffness_n_m: float = SCAN_AXIAL_STIFFNESS_N_M,
               lateral_stiffness_n_m: float = SCAN_LATERAL_STIFFNESS_N_M,
               rot_stiffness_nm_rad: float = SCAN_ROT_STIFFNESS_NM_RAD) -> ImpedanceGains:
    """Constant-force scanning: soft along the tool axis with `force_n` pushed into the surface."""
    return ImpedanceGains(
        stiffness=[lateral_stiffness_n_m, lateral_stiffness_n_m, axial_stiffness_n_m,
                   rot_stiffness_nm_rad, rot_stiffness_nm_rad, TWIST_STIFFNESS_NM_RAD],
        damping=[60.0, 60.0, SCAN_AXIAL_DAMPING_NS_M, 1.5, 1.5, TWIST_DAMPING_NMS_RAD],
        wrench_ff=[0.0, 0.0, force_n, 0.0, 0.0, 0.0],
    )


def hold_gains(translational_n_m: float = 800.0, rotational_nm_rad: float = 50.0) -> ImpedanceGains:
    """Stiff in every direction with no feed-forward: positioning, free-space moves and holding."""
    return ImpedanceGains(stiffness=[translational_n_m] * 3 + [rotational_nm_rad] * 2 + [TWIST_STIFFNESS_NM_RAD],
                          damping=[70.0, 70.0, 70.0, 1.5, 1.5, TWIST_DAMPING_NMS_RAD])


def blend_gains(a: ImpedanceGains, b: ImpedanceGains, s: float) -> ImpedanceGains:
    """Linear interpolation between two gain sets, s in [0, 1]."""
    s = min(max(float(s), 0.0), 1.0)
    mix = lambda u, v: (1.0 - s) * u + s * v  # noqa: E731
    return ImpedanceGains(
        stiffness=mix(a.stiffness, b.stiffness), damping=mix(a.damping, b.damping),
        wrench_ff=mix(a.wrench_ff, b.wrench_ff),
        nullspace_stiffness_nm_rad=mix(a.nullspace_stiffness_nm_rad, b.nullspace_stiffness_nm_rad),
        max_position_error_m=mix(a.max_position_error_m, b.max_position_error_m),
        max_rotation_error_rad=mix(a.max_rotation_error_rad, b.max_rotation_error_rad),
    )


def nullspace_damping(model: RobotModel, q: np.ndarray, stiffness_nm_rad: float) -> np.ndarray:
    """(7,) per-joint null-space damping, Nms/rad: damping ratio 0.7 for each joint's own inertia at q."""
    return 2.0 * NULLSPACE_DAMPING_RATIO * np.sqrt(stiffness_nm_rad * np.diag(model.mass_matrix(q)))


def delay_stability_margin(model: RobotModel, q: np.ndarray, gains: ImpedanceGains, dt_s: float) -> np.ndarray:
    """Per-joint D_jj * dt / M_jj for the joint-space damping J^T D J + D_n at q (must stay below 0.5).

    With one cycle of actuation delay (real FRI has it), damping that is stable without delay diverges
    through the light wrist joints when this ratio approaches 1 (physics-and-method-facts.md).
    """
    T, jac = model.kinematics(q)
    R = T[:3, :3]
    rot6 = np.zeros((6, 6))
    rot6[:3, :3] = R
    rot6[3:, 3:] = R
    d_base = rot6 @ np.diag(gains.damping) @ rot6.T
    d_joint = jac.T @ d_base @ jac + np.diag(nullspace_damping(model, q, gains.nullspace_stiffness_nm_rad))
    return np.diag(d_joint) * dt_s / np.diag(model.mass_matrix(q))


def check_delay_stability(model: RobotModel, q: np.ndarray, gains: ImpedanceGains, dt_s: float) -> None:
    """Raise ValueError naming the joint when the gains are too high for one cycle of delay."""
    margin = delay_stability_margin(model, q, gains, dt_s)
    worst = int(np.argmax(margin))
    if margin[worst] >= DELAY_STABILITY_LIMIT:
        raise ValueError(f"damping too high for one cycle of delay at joint A{worst + 1}: "
                         f"D*dt/I = {margin[worst]:.2f} >= {DELAY_STABILITY_LIMIT}")


@dataclass(frozen=True)
class JointState:
    """What a controller sees each cycle: measured positions and estimated velocities."""

    t_s: float
    q: np.ndarray    # rad
    dq: np.ndarray   # rad/s (estimated from positions: FRI sends none)


class CartesianImpedanceController:
    """Tool-frame Cartesian impedance about a target pose `T_base_tool_d` (set by motion primitives)."""

    def __init__(self, model: RobotModel, gains: ImpedanceGains, q_posture: np.ndarray, dt_s: float = 1e-3):
        self.model = model
        self.dt_s = float(dt_s)
        self.q_posture = np.asarray(q_posture, dtype=float).copy()
        self.T_base_tool_d = model.T_base_frame(self.q_posture, "tool")
        self._gains_from = gains
        self._gains_to = gains
        self._blend_cycles = 0
        self._blend_done = 0
        self.gains = gains
        self._lambda_eye6 = 1e-4 * np.eye(6)   # damping of the pseudo-inverse
        self.last_wrench_tool = np.zeros(6)   # the commanded task wrench, tool frame (for logs)
        # Per-joint null-space damping from the inertia at the posture (it varies little over a scan).
        self._nullspace_damping = nullspace_damping(model, self.q_posture, gains.nullspace_stiffness_nm_rad)

    def set_target(self, T_base_tool_d: np.ndarray) -> None:
        T = np.asarray(T_base_tool_d, dtype=float)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError("T_base_tool_d must be a finite 4x4 matrix")
        self.T_base_tool_d = T.copy()

    def set_gains(self, gains: ImpedanceGains, blend_s: float = 0.5) -> None:
        """Move to `gains` linearly over `blend_s` seconds (0: at once)."""
        self._gains_from = self.gains
        self._gains_to = gains
        self._blend_cycles = max(int(round(blend_s / self.dt_s)), 0)
        self._blend_done = 0
        if self._blend_cycles == 0:
            self.gains = gains

    @property
    def blending(self) -> bool:
        return self._blend_done < self._blend_cycles

    def _advance_blend(self) -> None:
        if self._blend_done < self._blend_cycles:
            self._blend_done += 1
            self.gains = blend_gains(self._gains_from, self._gains_to, self._blend_done / self._blend_cycles)

    def update(self, state: JointState, kinematics: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
        """Joint torque command (Nm, (7,)), without gravity (the robot adds its own).

        `kinematics` = (T_base_tool, base-aligned tool Jacobian) at state.q when the caller has them.
        """
        self._advance_blend()
        g = self.gains
        q, dq = state.q, state.dq
        T, jac = self.model.kinematics(q) if kinematics is None else kinematics
        R = T[:3, :3]
        Rd = self.T_base_tool_d[:3, :3]
        e_pos = R.T @ (self.T_base_tool_d[:3, 3] - T[:3, 3])
        n = math.sqrt(e_pos @ e_pos)
        if n > g.max_position_error_m:
            e_pos *= g.max_position_error_m / n
        e_rot = pin.log3(R.T @ Rd)
        n = math.sqrt(e_rot @ e_rot)
        if n > g.max_rotation_error_rad:
            e_rot *= g.max_rotation_error_rad / n
        twist_base = jac @ dq
        v_tool = R.T @ twist_base[:3]
        w_tool = R.T @ twist_base[3:]
        k, d = g.stiffness, g.damping
        f_tool = k[:3] * e_pos - d[:3] * v_tool + g.wrench_ff[:3]
        m_tool = k[3:] * e_rot - d[3:] * w_tool + g.wrench_ff[3:]
        self.last_wrench_tool[:3] = f_tool
        self.last_wrench_tool[3:] = m_tool
        wrench_base = np.concatenate((R @ f_tool, R @ m_tool))
        tau = jac.T @ wrench_base
        # Null-space posture: N^T = I - J^T (J J^T + lambda I)^-1 J.
        tau_posture = g.nullspace_stiffness_nm_rad * (self.q_posture - q) - self._nullspace_damping * dq
        tau += tau_posture - jac.T @ np.linalg.solve(jac @ jac.T + self._lambda_eye6, jac @ tau_posture)
        tau += self.model.coriolis(q, dq)
        return tau
