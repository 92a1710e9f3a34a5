"""The ultrasound scan's fan motions: which transitions get one (FanSchedule), where along the path the probe
tilts, by how much about which axis, and the target band seen through a tilted probe."""

from __future__ import annotations

import numpy as np

from rus_service.perception.ultrasound import FanMotionTrigger, View

FAN_MIN_RUN = 3  # frames that confirm a view before a transition counts
MIN_BAND_COS_TILT = 0.5  # tilted_band: no deeper band top than for a 60 deg tilt (the fan tilts 33..38)
FAN_MOVE_FRACTIONS = (-0.4, -0.05, 0.3, 0.65, 1.0)  # of L_adj: where the fan motion tilts (see fan_moves)


def bone_or_window(view: View) -> View:
    """BONE, else TARGET for every frame between ribs (the intercostal window), whether it shows the
    target or not: the view that finds the edges of the ribs."""
    return View.BONE if View(view) is View.BONE else View.TARGET


class FanSchedule:
    """Which fan motions the sweep makes, decided online from the frames' views.

    The paper fans at every bone <-> target transition (Sec. III-D-2): leaving a rib into a window
    (gap) that shows the target, looking back, and reaching a rib from one, looking forward. An end of
    the target can also lie under a rib whose other window shows no target (phantom C: its caudal
    tip under the first rib the path meets, seen only by a forward tilt from the window before it;
    Hausdorff 5.4-6.0 mm without that fan), so every edge of a rib beside a window that shows the
    target gets one:
    * an exit (bone -> window) when the window after the rib shows the target or the one before did
      (one look-back fan per exit);
    * an entry (window -> bone) when the window before shows the target; when only the window after
      the rib does, that is known at the rib's exit, and the entry's fan is made then, late, from the
      pose stored at the entry.
    """

    def __init__(self, min_run: int):
        self._paper = FanMotionTrigger(min_run)  # bone <-> target
        self._edges = FanMotionTrigger(min_run)  # bone <-> window
        self._entry = None  # commanded pose at the current rib's entry
        self._target_before = False  # the window before the current rib showed the target
        self._target_now = False  # the current window shows the target
        self._exit_done = False  # the current rib's exit had its fan

    def update(self, view: View | str, T_commanded: np.ndarray) -> list[tuple[bool, np.ndarray | None]]:
        """The fans due after a frame of `view`, taken at the sweep's commanded pose T_commanded (base
        frame): (leaving_bone, pose) each, leaving_bone True to look back; pose None: here, else the
        earlier pose on the path to fan from."""
        view = View(view)
        edge = self._edges.update(bone_or_window(view))
        paper = self._paper.update(view)
        if edge is not None and edge.to_view is View.BONE:
            self._entry, self._target_before = T_commanded, self._target_now
            self._target_now = self._exit_done = False
        self._target_now |= view is View.TARGET
        fans = []
        if edge is not None and edge.to_view is not View.BONE and self._target_before:
            fans.append((True, None))
            self._exit_done = True
        if paper is not None and paper.to_view is View.BONE:
            fans.append((False, None))
        elif paper is not None and not self._exit_done:
            fans.append((True, None))
            self._exit_done = True
            if not self._target_before and self._entry is not None:
                fans.append((False, self._entry))
        return fans


def tilted_band(band_m: tuple[float, float], cos_tilt: float) -> tuple[float, float]:
    """The target search band (top, bottom: depth along the beam, m) of a frame whose beam is tilted
    from the untilted scan's (cos_tilt = its cosine, e.g. -z_probe . n_out).

    band_m is set for the untilted probe: its top lies just below the pleural line. A beam tilted by
    a reaches the same depth under the skin only after 1/cos(a) of its length, so the pleural line and
    the bright tissue above it lie that much deeper in the image: with the band's top left where it
    was, that tissue falls into the band (rows 10..13 mm of fan frames at 20..28 deg), where the
    segmentation's contrast test counts it as the target's background and rejects a correctly found
    target (contrast 3.0..3.5 < 4 at IoU 0.87..0.91 with the visible target). So the top moves down
    by 1/cos(a) (at most 1/MIN_BAND_COS_TILT); the bottom, the image's depth, stays."""
    if not np.isfinite(cos_tilt):
        raise ValueError(f"cos_tilt: {cos_tilt} is not finite")
    top, bottom = band_m
    return min(top / max(cos_tilt, MIN_BAND_COS_TILT), bottom), bottom


def fan_tilt_depth_px(target_mask: np.ndarray) -> float:
    """c_h for Eq. 5, pixels: the depth of the top of the segmented target (its shallowest row's centre).

    Over a tilt from 0 to Eq. 5's theta, taken L_adj away from the transition and imaging all the way,
    the beam's centre line meets the line below the transition's contact at every depth from c_h
    down; with the paper's centroid depth the target's upper half is never met there, and the tilt
    ends at about 29 deg (c_h about 17.6 mm in the pressed image), so the parts of the target under a
    rib that only a steeper beam reaches past the rib's lower corner stay unseen (4.9-5.0 mm
    Hausdorff on phantom C, seeds 0 and 1). The top gives 33-38 deg."""
    rows = np.flatnonzero(np.asarray(target_mask, dtype=bool).any(axis=1))
    if not len(rows):
        raise ValueError("target_mask: empty, the target's top is undefined")
    return float(rows[0] + 0.5)


def fan_c_h_px(target_mask: np.ndarray | None, plan_depth_px: float, min_depth_px: float) -> float:
    """c_h for Eq. 5, pixels: the top of the target in the newest frame that showed it (fan_tilt_depth_px),
    else (target_mask None) the plan's target depth; at least min_depth_px, the search band's top: a
    shallower target (found by classify_frame_view's shallow search) or plan gets the tilt of a target
    there, the steepest tilt the motion plan checked (session_plan.max_fan_tilt_rad), not a steeper one."""
    c_h = fan_tilt_depth_px(target_mask) if target_mask is not None else float(plan_depth_px)
    return max(c_h, float(min_depth_px))


def fan_moves(l_adj_m: float) -> tuple[float, ...]:
    """Where a fan motion tilts, as moves along the scan direction from the transition pose (m, signed):
    from 0.4 L_adj back over the rib to L_adj into the gap, 0.35 L_adj (3.5 mm) apart.

    Frames are taken all through a tilt, so every angle up to theta (Eq. 5, 33..38 deg) is imaged; a
    beam at angle a sees furthest under a rib when the probe stands about 16 mm x tan(a) from the
    rib's edge (8 mm at 27 deg, 12 mm at 37 deg: the beam just passes under the rib's lower corner).
    An oblique rib's edge crosses the target's width over about 12 mm of path, and the confirmed
    transition comes when most of it has been passed (leaving) or reached (approaching); the tilts
    put the probe within about 2 mm of that distance from every part of the edge (a tilt's reach
    under the rib falls by the probe's distance from it)."""
    return tuple(f * l_adj_m for f in FAN_MOVE_FRACTIONS)


def fan_tilt_about_aperture(l_adj_m: float, elevation_along_scan: float, theta_rad: float) -> float:
    """Tilt angle about the probe's aperture axis (tool x), rad, for a fan motion that moved by l_adj_m
    (positive: with the scan direction) and looks back at the target the rib hid.

    A rotation by +a about tool x turns the beam (tool z) towards -y_tool (z' = cos a z - sin a y), so
    looking against sgn(l_adj) along the scan direction needs sgn(a) = sgn(l_adj) when the elevation
    axis y_tool points along the scan direction (elevation_along_scan = y_tool . direction > 0), the
    opposite when the probe is turned by 180 deg."""
    if not (np.isfinite(l_adj_m) and l_adj_m != 0):
        raise ValueError(f"l_adj_m: {l_adj_m} must be finite and non-zero")
    if not (np.isfinite(elevation_along_scan) and elevation_along_scan != 0):
        raise ValueError("elevation_along_scan: the elevation axis must not be normal to the scan direction")
    return float(np.sign(l_adj_m * elevation_along_scan) * abs(theta_rad))
