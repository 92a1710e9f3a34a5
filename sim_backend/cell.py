"""The simulated robot cell: iiwa 7 + ATI Gamma + tool in pybullet, a chest phantom, tissue contact,
synthetic F/T, B-mode and RGB-D.

`SimCell` implements both `ArmBackend` and `FTBackend` (sim_backend/backend.py), so the wire-level
emulators and the in-process lock-step loop drive it alike. One `step()` is one millisecond:

1. the tissue contact of the tool at its true pose (phantom frame) -> force (+ torque for the probe);
2. that wrench applied to the tool link, the arm stepped (delayed, clamped user torque + the cell's
   own gravity compensation);
3. the F/T transducer sampled: contact wrench in the sensor frame + the tool's weight + bias + noise.

The probe's contact torque is applied as the force at the offset point r = F x M / |F|^2 from the
face centre, which reproduces the torque component perpendicular to the force (the pressure
torques); a twist about the force direction (from friction only) is not transmitted.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rus_service.control.ft_compensation import tool_load
from rus_service.control.iiwa7_urdf import INDENTER_TIP_RADIUS_M, PROBE_APERTURE_M, PROBE_ELEVATION_M
from rus_service.control.vec3 import cross3
from sim_backend.arm import Q_READY_RAD, SimArm
from sim_backend.backend import ArmSnapshot, FTReading
from sim_backend.ft_sim import FTSim
from sim_backend.phantom import Phantom, PhantomSpec, load_phantom_spec
from sim_backend.tissue import Contact, indenter_contact, probe_contact

BMODE_PERIOD_S = 1.0 / 30.0


@dataclass(frozen=True)
class CellConfig:
    phantom: str | Path | PhantomSpec = "A"   # preset name, TOML spec file, or a spec
    tool: str = "indenter"               # "indenter" or "probe"
    seed: int = 0
    delay_cycles: int = 1                # actuation delay of torque commands, cycles
    T_base_phantom: np.ndarray | None = None   # None: the spec's pose
    ft_noise_std: tuple[float, ...] | None = None  # None: FTSim's default


def tool_down_rotation(yaw_rad: float = 0.0) -> np.ndarray:
    """R_phantom_tool for a tool pointing into the phantom (tool z = -phantom z), tool x rotated by yaw
    from phantom x."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array([[c, s, 0.0], [s, -c, 0.0], [0.0, 0.0, -1.0]])


class SimCell:
    def __init__(self, config: CellConfig = CellConfig()):
        self.config = config
        spec = config.phantom if isinstance(config.phantom, PhantomSpec) else load_phantom_spec(config.phantom)
        self.phantom = Phantom(spec, config.T_base_phantom, seed=config.seed)
        self._T_phantom_base = np.linalg.inv(self.phantom.T_base_phantom)
        self.dt_s = 1e-3
        self.last_contact: Contact | None = None
        self._ft_reading: FTReading | None = None
        self._bmode = None
        self._bmode_seq = 0
        self._camera = None
        self._build_tool(config.tool, Q_READY_RAD)

    def _build_tool(self, tool: str, q) -> None:
        t_s = getattr(self, "arm", None).arm_snapshot().t_s if hasattr(self, "arm") else 0.0
        self.tool = tool
        self.arm = SimArm(tool, q0=q, delay_cycles=self.config.delay_cycles)
        self.arm._t_s = t_s
        load = tool_load(tool)
        kwargs = {} if self.config.ft_noise_std is None else {"noise_std": self.config.ft_noise_std}
        self.ft = FTSim(load.mass_kg, load.com_sensor_m, seed=self.config.seed, **kwargs)
        self._ft_reading = None
        self._sample_ft(np.zeros(6))

    # --- set-up -------------------------------------------------------------------------------------

    def change_tool(self, tool: str) -> None:
        """Simulated tool change (operator-confirmed in the procedure): same joint angles, other tool."""
        if tool not in ("indenter", "probe"):
            raise ValueError(f"tool must be 'indenter' or 'probe', got {tool!r}")
        self._build_tool(tool, self.arm.arm_snapshot().q)

    def T_base_tool_above(self, x_m: float, y_m: float, height_m: float, yaw_rad: float | None = None) -> np.ndarray:
        """Tool pose pointing into the phantom, its tip `height_m` above the surface at phantom (x, y).

        yaw_rad turns the tool about its axis (tool x from phantom x); None picks the twist that puts
        joint A7 at the middle of its range (the indenter is symmetric about its axis).
        """
        z = float(self.phantom.surface_z(np.array(x_m), np.array(y_m))) + height_m
        T_ph = np.eye(4)
        T_ph[:3, :3] = tool_down_rotation(0.0 if yaw_rad is None else yaw_rad)
        T_ph[:3, 3] = (x_m, y_m, z)
        T = self.phantom.T_base_phantom @ T_ph
        if yaw_rad is None:
            q = self.arm.model.solve_ik(T, Q_READY_RAD)
            q[6] = 0.0        # A7 turns the tool about its own axis through the tip
            T = self.arm.model.T_base_frame(q, "tool")
        return T

    def place_tool(self, T_base_tool: np.ndarray) -> np.ndarray:
        """Reset the arm (no dynamics) to the IK solution of a tool pose; returns q."""
        q = self.arm.model.solve_ik(T_base_tool, Q_READY_RAD)
        self.arm.reset(q)
        self._sample_ft(np.zeros(6))
        return q

    # --- ArmBackend / FTBackend ---------------------------------------------------------------------

    def arm_snapshot(self) -> ArmSnapshot:
        return self.arm.arm_snapshot()

    def command_torque(self, tau_nm: np.ndarray) -> np.ndarray:
        return self.arm.command_torque(tau_nm)

    def ft_reading(self) -> FTReading:
        return self._ft_reading

    def step(self) -> None:
        T, _, v = self._kin
        contact = self._contact(T, v)
        self.last_contact = contact
        R = self.phantom.T_base_phantom[:3, :3]
        wrench_base = np.zeros(6)
        if contact.in_contact:
            f_base = R @ contact.force_n
            m_base = R @ contact.torque_nm
            p_base = self.phantom.T_base_phantom[:3, :3] @ contact.point_m + self.phantom.T_base_phantom[:3, 3]
            f2 = float(f_base @ f_base)
            offset = cross3(f_base, m_base) / f2 if f2 > 1e-12 else np.zeros(3)
            self.arm.apply_tool_wrench(f_base, p_base + offset)
            # wrench about the tool tip (base axes), for the F/T
            wrench_base[:3] = f_base
            wrench_base[3:] = cross3(p_base + offset - T[:3, 3], f_base)
        self.arm.step()
        self._sample_ft(wrench_base)

    # --- internals ----------------------------------------------------------------------------------

    def _contact(self, T_base_tool: np.ndarray, v_base_tool: np.ndarray) -> Contact:
        Rpb = self._T_phantom_base[:3, :3]
        p_ph = Rpb @ T_base_tool[:3, 3] + self._T_phantom_base[:3, 3]
        v_ph = Rpb @ v_base_tool[:3]
        if self.tool == "indenter":
            return indenter_contact(self.phantom, p_ph, v_ph, INDENTER_TIP_RADIUS_M)
        T_ph = self._T_phantom_base @ T_base_tool
        return probe_contact(self.phantom, T_ph, v_ph, Rpb @ v_base_tool[3:], PROBE_APERTURE_M, PROBE_ELEVATION_M)

    def _sample_ft(self, wrench_tip_base: np.ndarray) -> None:
        """F/T sample of the contact wrench given about the tool tip in base axes; refreshes the true
        tool and sensor poses and the tool twist for the next step."""
        snap = self.arm.arm_snapshot()
        self._kin = self.arm.model.frame_poses_and_tool_twist(snap.q, snap.dq)
        T_t, T_s, _ = self._kin
        Rs = T_s[:3, :3]
        f = wrench_tip_base[:3]
        m_sensor_base = wrench_tip_base[3:] + cross3(T_t[:3, 3] - T_s[:3, 3], f)
        wrench_sensor = np.concatenate((Rs.T @ f, Rs.T @ m_sensor_base))
        self._ft_reading = self.ft.read(snap.t_s, wrench_sensor, Rs)

    # --- imaging ------------------------------------------------------------------------------------

    def capture_bmode(self) -> tuple[int, float, np.ndarray]:
        """(sequence, simulated capture time s, uint8 image) of the probe's current image plane."""
        from sim_backend.bmode import BModeSimulator

        if self.tool != "probe":
            raise ValueError("B-mode needs the probe mounted (change_tool('probe'))")
        if self._bmode is None:
            self._bmode = BModeSimulator(self.phantom, seed=self.config.seed)
        T_ph = self._T_phantom_base @ self._kin[0]
        in_contact = bool(self.last_contact is not None and self.last_contact.in_contact)
        self._bmode_seq += 1
        image = self._bmode.render(T_ph, in_contact, frame_index=self._bmode_seq)
        return self._bmode_seq, self.arm.arm_snapshot().t_s, image

    def depth_camera(self):
        """The cell's RGB-D camera over the phantom (created on first use)."""
        from sim_backend.rgbd_sim import DepthCameraSim

        if self._camera is None:
            self._camera = DepthCameraSim(self.phantom, seed=self.config.seed)
        return self._camera
