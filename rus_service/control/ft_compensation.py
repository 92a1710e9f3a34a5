"""Force observation: the F/T reading compensated for the tool's weight and the sensor bias.

Convention: the raw reading (sensor frame, N and Nm about the sensor origin) is the wrench of every
external load on the tool side: contact + the tool's gravity load + bias. `contact_wrench_tool`
returns the wrench the tool applies to the environment, about the tool tip, in tool axes, so that a
tool pressing into tissue with 3 N reads F_z = +3 N (the same sign as the impedance law's F_d).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rus_service.control.iiwa7_urdf import TOOL_BODIES, TOOL_LENGTH_M, link_inertial

GRAVITY_BASE_M_S2 = np.array([0.0, 0.0, -9.81])


@dataclass(frozen=True)
class ToolLoad:
    """Everything beyond the sensor's measuring frame."""

    mass_kg: float
    com_sensor_m: np.ndarray     # (3,) centre of mass in the ft_sensor frame
    p_sensor_tool_m: np.ndarray  # (3,) tool tip in the ft_sensor frame (axes are parallel)


def tool_load(tool: str, mass_scale: float = 1.0) -> ToolLoad:
    """The tool's load from the project's URDF description; `mass_scale` models a mass error."""
    body = TOOL_BODIES[tool]
    com_tool, _ = link_inertial(body)
    offset = np.array([0.0, 0.0, TOOL_LENGTH_M[tool]])
    return ToolLoad(body.mass_kg * mass_scale, offset + com_tool, offset)


def _gravity_wrench_floats(load: ToolLoad, R_base_sensor: np.ndarray) -> tuple[float, ...]:
    """The tool's weight as seen by the sensor: f = R^T (m g) and com x f, as 6 plain floats."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = np.asarray(R_base_sensor, dtype=float).tolist()
    gx, gy, gz = (load.mass_kg * GRAVITY_BASE_M_S2).tolist()
    fx = r00 * gx + r10 * gy + r20 * gz
    fy = r01 * gx + r11 * gy + r21 * gz
    fz = r02 * gx + r12 * gy + r22 * gz
    cx, cy, cz = np.asarray(load.com_sensor_m, dtype=float).tolist()
    return fx, fy, fz, cy * fz - cz * fy, cz * fx - cx * fz, cx * fy - cy * fx


def gravity_wrench_sensor(load: ToolLoad, R_base_sensor: np.ndarray) -> np.ndarray:
    """(6,) the tool's weight as seen by the sensor (sensor frame, about its origin)."""
    return np.array(_gravity_wrench_floats(load, R_base_sensor))


class FTCompensator:
    def __init__(self, load: ToolLoad):
        self.load = load
        self.bias = np.zeros(6)

    def set_bias(self, reading_sensor: np.ndarray, R_base_sensor: np.ndarray) -> None:
        """Take the bias from a reading made with the tool in free space (no contact)."""
        self.bias = np.asarray(reading_sensor, dtype=float) - gravity_wrench_sensor(self.load, R_base_sensor)

    def contact_wrench_tool(self, reading_sensor: np.ndarray, R_base_sensor: np.ndarray) -> np.ndarray:
        """(6,) wrench the tool applies to the environment: N, Nm about the tool tip, tool axes."""
        env = (np.asarray(reading_sensor, dtype=float) - self.bias).tolist()
        gravity = _gravity_wrench_floats(self.load, R_base_sensor)
        fx, fy, fz, mx, my, mz = (e - g for e, g in zip(env, gravity))
        px, py, pz = np.asarray(self.load.p_sensor_tool_m, dtype=float).tolist()
        # about the tip: m - p x f; the tool's action on the environment is the negative
        return np.array((-fx, -fy, -fz, -(mx - (py * fz - pz * fy)), -(my - (pz * fx - px * fz)),
                         -(mz - (px * fy - py * fx))))
