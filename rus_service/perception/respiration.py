"""The respiration estimate: how the chest moves, measured on the RGB-D camera's view of a patch of it.

The patch: a square of half size PATCH_HALF_M about one corner of the scan region (`corners_base`, template
order; corner PATCH_CORNER by default), moved in along both edges by PATCH_INSET of its half size, so that it
holds the chest surface inside the corner and its two edges (the sim's corners are off by up to ~8 mm).
In the corners' frame F (`frame_from_corners`: x, y in the surface, z out of it) each depth frame of the patch
gives the chest's displacement since the first frame:

- ventral (F z): the mean height of the surface inside the corner (EDGE_MARGIN_M in from both edges), within
  TOP_BAND_M of its median (a robust mean);
- in-plane (F x, y): the shift of each edge, from the share of the surface's points in a strip across it
  (`patch_measurement`).

Over time (`RespirationEstimate`) the displacement series is smoothed (Savitzky-Golay over SMOOTH_S);
end-exhales are the minima of the ventral displacement (prominence >= MIN_PROMINENCE_M, refined by a parabola
over +-VERTEX_S); the rate is 1 / the median breath interval; the phase at t is the fraction of the current
breath since the last end-exhale (of the interval to the next, or of the median one at the newest breath: 0 at
end-exhale, as the simulated truth); the displacement is relative to end-exhale (the baseline interpolated
between end-exhales, so a slow drift is not breathing); the confidence is 0 below two breaths or when the
amplitude is under MIN_AMPLITUDE_M (a still chest), else 1 - the breath intervals' coefficient of variation
(clipped to [0, 1]). Units: m, s, Hz; displacements in the base frame unless named `_F`.

The robot's own axial motion under constant force is not used: along a tactile line the rib pattern passes
under the tool at about the breathing frequency (rib pitch ~20 mm at 4.86 mm/s: ~0.24 Hz), so the two cannot be
told apart in it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.signal import find_peaks, savgol_filter

from rus_service.geometry.transforms import frame_from_corners, transform_points

PATCH_CORNER = 0  # corner of the scan region whose patch is watched (template order)
PATCH_HALF_M = 0.025  # the patch: a square of this half size about the corner, moved in by PATCH_INSET of it
PATCH_INSET = 0.4  # so that it holds the surface although the corners are off by millimetres (an RGB-D estimate)
FRAME_PERIOD_S = 1.0 / 30.0  # a patch frame at 30 Hz of robot time (the camera's rate)
EDGE_MARGIN_M = 0.008  # the surface inside the corner, this far from both edges (beyond a breath's motion)
TOP_BAND_M = 0.005  # points within this of the surface's height are on it
MIN_POINTS = 30  # a frame with fewer points on the surface is skipped
SMOOTH_S = 0.35  # Savitzky-Golay window of the displacement series
MIN_PROMINENCE_M = 0.3e-3  # an end-exhale: a minimum of the ventral displacement at least this deep
MIN_BREATH_S = 1.0  # end-exhales at least this far apart (60 breaths a minute)
VERTEX_S = 0.4  # the parabola refining an end-exhale's time spans +- this
MIN_AMPLITUDE_M = 0.5e-3  # below it the chest counts as still (confidence 0: no compensation)


@dataclass(frozen=True)
class PatchGeometry:
    """The watched patch: the corners' frame T_base_F, the corner in F, the inward signs of F x and y, the square's
    half size and how far in from the corner its centre lies (m)."""

    T_base_F: np.ndarray
    corner_F: np.ndarray
    inward: np.ndarray  # (2,) +-1: the chest lies at sign * (p - corner) > 0 along F x and F y
    half_size_m: float
    inset_m: float  # the patch's centre lies this far in from the corner along both edges

    @classmethod
    def from_corners(
        cls, corners_base: np.ndarray, corner: int = PATCH_CORNER, half_size_m: float = PATCH_HALF_M
    ) -> PatchGeometry:
        c = np.asarray(corners_base, dtype=float)
        if c.shape != (4, 3) or not np.all(np.isfinite(c)):
            raise ValueError(f"corners_base: (4, 3) finite base-frame points, m, got shape {c.shape}")
        if corner not in range(4):
            raise ValueError(f"corner: 0..3 (template order), got {corner!r}")
        if not (np.isfinite(half_size_m) and 0 < half_size_m <= 0.1):
            raise ValueError(f"half_size_m: in (0, 0.1] m, got {half_size_m!r}")
        T = frame_from_corners(c)
        corner_F = transform_points(np.linalg.inv(T), c[corner : corner + 1])[0]
        inward = -np.sign(corner_F[:2])
        return cls(T, corner_F, inward, float(half_size_m), PATCH_INSET * half_size_m)

    def square_base(self) -> np.ndarray:
        """(4, 3) the patch's corners in the base frame, m (on the corners' plane)."""
        lo, hi = self.inset_m - self.half_size_m, self.inset_m + self.half_size_m
        q = np.array([[lo, lo, 0.0], [hi, lo, 0.0], [hi, hi, 0.0], [lo, hi, 0.0]])
        q[:, :2] *= self.inward
        return transform_points(self.T_base_F, q + self.corner_F)

    def local(self, points_base: np.ndarray) -> np.ndarray:
        """(N, 3) points in the corner's own axes: F axes flipped so that the chest lies at x > 0, y > 0,
        origin at the corner (z: F's, along the surface normal), inside the patch only."""
        q = transform_points(np.linalg.inv(self.T_base_F), np.asarray(points_base, dtype=float)) - self.corner_F
        q[:, :2] *= self.inward
        lo, hi = self.inset_m - self.half_size_m, self.inset_m + self.half_size_m
        return q[(q[:, 0] >= lo) & (q[:, 0] <= hi) & (q[:, 1] >= lo) & (q[:, 1] <= hi)]


def patch_measurement(points_base: np.ndarray, patch: PatchGeometry) -> np.ndarray | None:
    """(edge x, edge y, surface height) of one patch frame in the corner's axes, m; None when the frame does not
    show the surface inside the corner. The surface: the points within TOP_BAND_M of the patch's upper height
    (its 90th percentile), then of the mean height inside the corner (EDGE_MARGIN_M in from the edges, taken
    coarsely as the surface's 2nd percentile). An edge from the share of the surface's points: in the strip
    across the x edge (every x of the patch, y inside the corner) the surface covers (hi - x_e) of its length,
    and the inside (x from X0 to hi, the same y) covers (hi - X0) of it, so x_e = hi - (hi - X0) N_strip / N_in
    (the camera's rays sample the surface evenly); y likewise. Sub-pixel: the counts run over many rows."""
    q = patch.local(points_base)
    if len(q) < MIN_POINTS:
        return None
    on_top = q[:, 2] >= np.percentile(q[:, 2], 90) - TOP_BAND_M
    if on_top.sum() < MIN_POINTS:
        return None
    x0, y0 = np.percentile(q[on_top, :2], 2, axis=0) + EDGE_MARGIN_M
    hi = patch.inset_m + patch.half_size_m
    inside = on_top & (q[:, 0] >= x0) & (q[:, 1] >= y0)
    n_in = int(inside.sum())
    if n_in < MIN_POINTS:
        return None
    z = q[inside, 2]
    z = z[np.abs(z - np.median(z)) <= TOP_BAND_M]
    height = float(z.mean())
    on_top = q[:, 2] >= height - TOP_BAND_M
    n_in = int((on_top & (q[:, 0] >= x0) & (q[:, 1] >= y0)).sum())
    strip_x = int((on_top & (q[:, 1] >= y0)).sum())  # across the x edge: every x, y inside
    strip_y = int((on_top & (q[:, 0] >= x0)).sum())
    return np.array([hi - (hi - x0) * strip_x / n_in, hi - (hi - y0) * strip_y / n_in, height])


class RespirationEstimate:
    """The chest's motion from patch frames pushed as they come (`push(t_s, points_base)`, robot time)."""

    def __init__(self, patch: PatchGeometry):
        self.patch = patch
        self._t: list[float] = []
        self._m: list[np.ndarray] = []  # patch_measurement per kept frame
        self.frames = 0  # frames pushed (kept or not)
        self._R = patch.T_base_F[:3, :3] @ np.diag([patch.inward[0], patch.inward[1], 1.0])  # corner axes -> base
        self._cache: dict = {}  # what the kept frames give (series, end-exhales), until the next kept frame

    def push(self, t_s: float, points_base: np.ndarray) -> None:
        self.frames += 1
        m = patch_measurement(points_base, self.patch)
        if m is not None and (not self._t or t_s > self._t[-1]):
            self._t.append(float(t_s))
            self._m.append(m)
            self._cache = {}

    def until(self, t_s: float) -> RespirationEstimate:
        """The estimate as it stood at t_s: the frames kept up to t_s alone (what was published then)."""
        past = RespirationEstimate(self.patch)
        n = int(np.searchsorted(self._t, t_s, side="right"))
        past._t, past._m, past.frames = self._t[:n], self._m[:n], n
        return past

    # --- the series ---------------------------------------------------------------------------------

    def _series(self) -> tuple[np.ndarray, np.ndarray]:
        """(t (K,), displacement since the first kept frame (K, 3), corner axes, smoothed)."""
        if "series" not in self._cache:
            self._cache["series"] = self._smoothed()
        return self._cache["series"]

    def _smoothed(self) -> tuple[np.ndarray, np.ndarray]:
        t, m = np.asarray(self._t), np.asarray(self._m) - self._m[0]
        dt = float(np.median(np.diff(t))) if len(t) > 1 else 1.0
        window = int(round(SMOOTH_S / dt)) | 1
        if len(t) > window > 3:
            m = savgol_filter(m, window, 2, axis=0)
        return t, m

    def end_exhales(self) -> tuple[np.ndarray, np.ndarray]:
        """(times (B,), displacement there (B, 3), corner axes) of the end-exhales found so far."""
        if "end_exhales" not in self._cache:
            self._cache["end_exhales"] = self._end_exhales()
        return self._cache["end_exhales"]

    def _end_exhales(self) -> tuple[np.ndarray, np.ndarray]:
        if len(self._t) < 10:
            return np.zeros(0), np.zeros((0, 3))
        t, m = self._series()
        dt = float(np.median(np.diff(t)))
        idx, _ = find_peaks(-m[:, 2], prominence=MIN_PROMINENCE_M, distance=max(1, int(MIN_BREATH_S / dt)))
        times, values = [], []
        half = max(2, int(round(VERTEX_S / dt)))
        for i in idx:
            lo, hi = max(0, i - half), min(len(t), i + half + 1)
            a, b, _ = np.polyfit(t[lo:hi] - t[i], m[lo:hi, 2], 2)
            shift = -b / (2 * a) if a > 0 else 0.0
            times.append(t[i] + float(np.clip(shift, t[lo] - t[i], t[hi - 1] - t[i])))
            values.append(m[i])
        return np.asarray(times), np.asarray(values).reshape(-1, 3)

    def displacement(self, t_s) -> np.ndarray:
        """(N, 3) base-frame displacement of the chest from end-exhale at the times t_s (N,) (zeros before the
        first frame and without two end-exhales: nothing to compensate)."""
        t_q = np.atleast_1d(np.asarray(t_s, dtype=float))
        t_ee, d_ee = self.end_exhales()
        if len(t_ee) < 2:
            return np.zeros((len(t_q), 3))
        t, m = self._series()
        d = np.column_stack([np.interp(t_q, t, m[:, k]) - np.interp(t_q, t_ee, d_ee[:, k]) for k in range(3)])
        return d @ self._R.T

    def state(self, t_s: float) -> dict:
        """The estimate at t_s (the newest frames' time, online): displacement from end-exhale (base, m), phase
        in [0, 1), rate (Hz), amplitude (ventral, end-exhale to end-inhale, m), confidence in [0, 1], breaths."""
        t_ee, _ = self.end_exhales()
        out = {
            "t_s": float(t_s),
            "displacement_m": self.displacement(t_s)[0].tolist(),
            "phase": None,
            "rate_hz": None,
            "amplitude_m": None,
            "confidence": 0.0,
            "breaths": max(0, len(t_ee) - 1),
            "frames": self.frames,
        }
        if len(t_ee) < 2:
            return out
        intervals = np.diff(t_ee)
        period = float(np.median(intervals))
        past = t_ee[t_ee <= t_s]
        if len(past):
            k = len(past) - 1
            span = t_ee[k + 1] - t_ee[k] if k + 1 < len(t_ee) else period
            out["phase"] = float(np.clip((t_s - past[-1]) / span, 0.0, 1.0 - 1e-9))
        amplitude = self.amplitude_m()
        cv = float(np.std(intervals) / period) if len(intervals) > 1 else 0.5
        out.update(
            rate_hz=1.0 / period,
            amplitude_m=amplitude,
            confidence=float(np.clip(1.0 - cv, 0.0, 1.0)) if amplitude >= MIN_AMPLITUDE_M else 0.0,
        )
        return out

    def amplitude_m(self) -> float:
        """Median over breaths of the ventral displacement's rise from end-exhale to its peak, m."""
        t_ee, d_ee = self.end_exhales()
        if len(t_ee) < 2:
            return 0.0
        t, m = self._series()
        rises = []
        for (a, b), base in zip(zip(t_ee[:-1], t_ee[1:]), d_ee[:-1, 2]):
            inside = (t >= a) & (t <= b)
            if inside.any():
                rises.append(float(m[inside, 2].max() - base))
        return float(np.median(rises)) if rises else 0.0

    def compensates(self) -> bool:
        """Whether the estimate is good enough to correct by: two breaths or more of a chest that moves."""
        t_ee, _ = self.end_exhales()
        return len(t_ee) >= 2 and self.amplitude_m() >= MIN_AMPLITUDE_M


def phase_error(estimated: np.ndarray, true: np.ndarray) -> np.ndarray:
    """Circular difference of phases in [0, 1) (cycles, in [-0.5, 0.5))."""
    return (np.asarray(estimated) - np.asarray(true) + 0.5) % 1.0 - 0.5
