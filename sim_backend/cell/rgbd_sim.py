"""Synthetic depth camera (Azure Kinect NFOV-like) looking at the phantom block on its table.

The scene, in the phantom frame (metres): the block's top surface z = surface_z(x, y) over its
rectangular footprint |x| <= size_x/2, |y| <= size_y/2; four vertical side walls from the top surface
down to the block base z = -block_thickness; and the table top, the plane z = -block_thickness,
extending `table_margin_m` beyond the footprint on every side (the table is the phantom frame's
plane, so it follows the phantom's pose on it). Nothing else returns light.

Each pixel (u, v) casts the ray d_camera = ((u - cx) / fx, (v - cy) / fy, 1) from the optical centre
(camera frame: z forward, x right, y down); with that scaling the ray parameter is the depth Z the
Kinect reports (distance along the optical axis, not along the ray). The top surface is hit by
fixed-point iteration on the height field, the walls and the table analytically; the nearest hit
wins. The noiseless image is computed once (the scene is static); each frame adds seeded Gaussian
noise of standard deviation noise_m + noise_per_m * depth, and a constant depth bias `bias_m` (systematic
error; 0 by default). `T_base_camera_calibrated` is the pose the system believes (the hand-eye calibration;
the true `T_base_camera` unless set otherwise). Pixels without a hit, or outside the
sensor's operating range, read 0 (no return), as on the real device.
"""

from __future__ import annotations

import numpy as np

from rus_service.geometry.transforms import checked_rigid

AZURE_KINECT_NFOV_RANGE_M = (0.5, 3.86)  # NFOV unbinned operating range
_SURFACE_ITERATIONS = 8  # fixed-point steps; surface slopes are small (waves >= 60 mm)


def default_camera_pose(phantom, height_m: float = 0.8, tilt_rad: float = np.radians(10.0)) -> np.ndarray:
    """T_base_camera about `height_m` above the phantom's top centre, looking at it with a small tilt.

    The camera sits `height_m` above the top centre and `height_m * tan(tilt_rad)` beyond it,
    horizontally away from the robot base; its optical axis points at the top centre.
    """
    if not (np.isfinite(height_m) and height_m > 0):
        raise ValueError(f"height_m must be a positive finite number, got {height_m!r}")
    if not (np.isfinite(tilt_rad) and 0 <= tilt_rad < np.radians(60)):
        raise ValueError(f"tilt_rad must be in [0, 60 deg), got {tilt_rad!r}")
    target = phantom.to_base(np.zeros(3))
    away = np.array([target[0], target[1], 0.0])
    away = away / np.linalg.norm(away) if np.linalg.norm(away) > 1e-9 else np.array([1.0, 0.0, 0.0])
    eye = target + np.array([0.0, 0.0, height_m]) + height_m * np.tan(tilt_rad) * away
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(z, away)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T


class DepthCameraSim:
    """Depth images (float32, metres, 0 = no return) of the phantom and the table.

    Args:
        phantom: a sim_backend.cell.phantom.Phantom (its spec gives the footprint and block thickness).
        T_base_camera: camera optical frame -> base frame; None for `default_camera_pose(phantom)`.
        width, height: image size, px (Azure Kinect NFOV unbinned: 640 x 576).
        fx, fy, cx, cy: pinhole intrinsics, px (NFOV unbinned calibrations give fx ~ fy ~ 504 px).
        noise_m: depth noise standard deviation at zero depth, m.
        noise_per_m: additional standard deviation per metre of depth (depth-proportional part), m/m.
        seed: noise seed; the same seed and frame index give the same image.
        table_margin_m: how far the table extends beyond the phantom footprint on each side, m.
        bias_m: constant depth bias added to every return, m (the systematic error).
    """

    def __init__(
        self,
        phantom,
        T_base_camera: np.ndarray | None = None,
        width: int = 640,
        height: int = 576,
        fx: float = 504.0,
        fy: float = 504.0,
        cx: float = 319.5,
        cy: float = 287.5,
        noise_m: float = 0.001,
        noise_per_m: float = 0.0,
        seed: int = 0,
        table_margin_m: float = 0.25,
        bias_m: float = 0.0,
    ):
        for name, value in (("width", width), ("height", height)):
            if not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        for name, value in (("fx", fx), ("fy", fy), ("table_margin_m", table_margin_m)):
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive finite number, got {value!r}")
        for name, value in (("cx", cx), ("cy", cy), ("bias_m", bias_m)):
            if not np.isfinite(value):
                raise ValueError(f"{name} must be finite, got {value!r}")
        for name, value in (("noise_m", noise_m), ("noise_per_m", noise_per_m)):
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a non-negative finite number, got {value!r}")
        if not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
        T = checked_rigid(default_camera_pose(phantom) if T_base_camera is None else T_base_camera, "T_base_camera")
        self.phantom = phantom
        self.T_base_camera = T.copy()
        self.T_base_camera_calibrated = T.copy()
        self.bias_m = float(bias_m)
        self.width, self.height = int(width), int(height)
        self.fx, self.fy, self.cx, self.cy = float(fx), float(fy), float(cx), float(cy)
        self.noise_m, self.noise_per_m = float(noise_m), float(noise_per_m)
        self.seed = int(seed)
        self.table_margin_m = float(table_margin_m)
        self._depth_clean = self._cast_rays()

    @property
    def K(self) -> np.ndarray:
        """3x3 pinhole camera matrix (px)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def true_corners_base(self) -> np.ndarray:
        """(4, 3) the block's top corners in the base frame (m): (-x,-y), (+x,-y), (+x,+y), (-x,+y) in phantom axes.

        Each corner's z is the top surface height at that corner (the waves included).
        """
        s = self.phantom.spec
        hx, hy = s.size_x_m / 2, s.size_y_m / 2
        x = np.array([-hx, hx, hx, -hx])
        y = np.array([-hy, -hy, hy, hy])
        p_phantom = np.stack([x, y, self.phantom.surface_z(x, y)], axis=1)
        return self.phantom.to_base(p_phantom)

    def project_base(self, p_base: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project (N, 3) base-frame points: returns ((N, 2) pixel (u, v), (N,) depth Z in m)."""
        p = np.asarray(p_base, dtype=float)
        if p.ndim != 2 or p.shape[1] != 3:
            raise ValueError(f"p_base: expected shape (N, 3), got {p.shape}")
        R, t = self.T_base_camera[:3, :3], self.T_base_camera[:3, 3]
        p_camera = (p - t) @ R
        z = p_camera[:, 2]
        uv = np.stack([self.fx * p_camera[:, 0] / z + self.cx, self.fy * p_camera[:, 1] / z + self.cy], axis=1)
        return uv, z

    def render_depth(self, frame_index: int = 0) -> np.ndarray:
        """(H, W) float32 depth Z (m) with seeded noise; 0 where there is no return."""
        if not isinstance(frame_index, (int, np.integer)) or frame_index < 0:
            raise ValueError(f"frame_index must be a non-negative integer, got {frame_index!r}")
        depth = self._depth_clean
        if self.bias_m != 0:
            depth = np.where(depth > 0, depth + np.float32(self.bias_m), 0.0).astype(np.float32)
        if self.noise_m == 0 and self.noise_per_m == 0:
            return depth.copy()
        rng = np.random.default_rng([self.seed, int(frame_index)])
        sigma = self.noise_m + self.noise_per_m * depth
        noisy = depth + sigma * rng.standard_normal(depth.shape, dtype=np.float32)
        return np.where(depth > 0, np.maximum(noisy, 0.0), 0.0).astype(np.float32)

    def render_patch(self, box_px: tuple[int, int, int, int], T_base_phantom: np.ndarray, frame_index: int = 0):
        """(v1 - v0, u1 - u0) float32 depth Z (m, 0 = no return) of the pixels u0 <= u < u1, v0 <= v < v1 (box_px
        = (u0, v0, u1, v1), clipped to the image) with the phantom body at T_base_phantom (a breathing chest's
        pose now), cast for those pixels alone; noise as `render_depth` (seeded by frame_index), bias added."""
        u0, v0 = max(0, int(box_px[0])), max(0, int(box_px[1]))
        u1, v1 = min(self.width, int(box_px[2])), min(self.height, int(box_px[3]))
        if u1 <= u0 or v1 <= v0:
            raise ValueError(
                f"box_px: an empty pixel box inside the {self.width} x {self.height} image, got {box_px!r}"
            )
        depth = self._cast_rays(T_base_phantom, (u0, v0, u1, v1))
        rng = np.random.default_rng([self.seed, int(frame_index), 0x7061])  # "pa": patches, apart from full frames
        sigma = self.noise_m + self.noise_per_m * depth
        noisy = depth + np.float32(self.bias_m) + sigma * rng.standard_normal(depth.shape, dtype=np.float32)
        return np.where(depth > 0, np.maximum(noisy, 0.0), 0.0).astype(np.float32)

    def _cast_rays(self, T_base_phantom: np.ndarray | None = None, box_px: tuple | None = None) -> np.ndarray:
        """Noiseless depth image: nearest hit of top surface, side walls and table; 0 = none. T_base_phantom:
        the phantom body's pose (default its rest pose); box_px (u0, v0, u1, v1): those pixels only."""
        ph, s = self.phantom, self.phantom.spec
        hx, hy, z_base = s.size_x_m / 2, s.size_y_m / 2, -s.block_thickness_m
        u0, v0, u1, v1 = (0, 0, self.width, self.height) if box_px is None else box_px
        u, v = np.meshgrid(np.arange(u0, u1, dtype=float), np.arange(v0, v1, dtype=float))
        d_camera = np.stack([(u - self.cx) / self.fx, (v - self.cy) / self.fy, np.ones_like(u)], axis=-1)
        T_base_phantom = ph.T_base_phantom if T_base_phantom is None else T_base_phantom
        T_phantom_camera = np.linalg.inv(T_base_phantom) @ self.T_base_camera
        d = (d_camera @ T_phantom_camera[:3, :3].T).reshape(-1, 3)  # ray directions, phantom frame
        o = T_phantom_camera[:3, 3]  # optical centre, phantom frame
        best = np.full(d.shape[0], np.inf)

        def keep(t, ok):
            np.minimum(best, np.where(ok & (t > 0), t, np.inf), out=best)

        def ray_at(t):
            return o[None, :] + t[:, None] * d

        def surface_at(p):
            return ph.surface_z(np.clip(p[:, 0], -hx, hx), np.clip(p[:, 1], -hy, hy))

        amp = s.surface_wave_amplitude_m
        with np.errstate(divide="ignore", invalid="ignore"):
            down = d[:, 2] < 0
            # Top surface, on the rays that can reach it (|surface_z| <= amp): fixed-point iteration
            # t = (surface_z(xy(t)) - o_z) / d_z, with xy clamped to the footprint.
            t0 = np.where(down, -o[2] / d[:, 2], np.nan)
            p0 = ray_at(t0)
            slack = amp * np.hypot(d[:, 0], d[:, 1]) / np.abs(d[:, 2]) + 1e-6
            idx = np.nonzero(down & (np.abs(p0[:, 0]) <= hx + slack) & (np.abs(p0[:, 1]) <= hy + slack))[0]
            t, di = t0[idx], d[idx]
            for _ in range(_SURFACE_ITERATIONS):
                t = (surface_at(o[None, :] + t[:, None] * di) - o[2]) / di[:, 2]
            p = o[None, :] + t[:, None] * di
            t_top = np.full(d.shape[0], np.nan)
            t_top[idx] = t
            ok = np.zeros(d.shape[0], dtype=bool)
            ok[idx] = (np.abs(p[:, 0]) <= hx) & (np.abs(p[:, 1]) <= hy)
            keep(t_top, ok)
            # Side walls x = +-hx, y = +-hy, entered from outside, between the base and the top surface.
            for axis, half in ((0, hx), (1, hy)):
                other, other_half = 1 - axis, (hy if axis == 0 else hx)
                for sign in (1.0, -1.0):
                    t = (sign * half - o[axis]) / d[:, axis]
                    p = ray_at(t)
                    idx = np.nonzero(
                        (sign * d[:, axis] < 0)
                        & (np.abs(p[:, other]) <= other_half)
                        & (p[:, 2] >= z_base)
                        & (p[:, 2] <= amp)
                    )[0]
                    ok = np.zeros(d.shape[0], dtype=bool)
                    ok[idx] = p[idx, 2] <= surface_at(p[idx])
                    keep(t, ok)
            # Table top around the block.
            t = (z_base - o[2]) / d[:, 2]
            p = ray_at(t)
            m = self.table_margin_m
            keep(t, down & (np.abs(p[:, 0]) <= hx + m) & (np.abs(p[:, 1]) <= hy + m))
        lo, hi = AZURE_KINECT_NFOV_RANGE_M
        depth = np.where((best >= lo) & (best <= hi), best, 0.0)
        return depth.reshape(v1 - v0, u1 - u0).astype(np.float32)
