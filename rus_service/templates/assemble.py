"""A template bundle from what an import found in its source frame: the corners' frame becomes the template
frame (`frame_from_corners`), the path and the corners are moved into it, and the probe's axes follow the path
(`probe_axes_along`)."""

from __future__ import annotations

import numpy as np

from rus_service.geometry.transforms import frame_from_corners, transform_points
from rus_service.template_bundle import TemplateBundle
from rus_service.templates.paths import probe_axes_along


def source_frame(corners_source: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(T_source_template, T_template_source) of the corners (4, 3; source frame, m)."""
    T_source_template = frame_from_corners(corners_source)
    return T_source_template, np.linalg.inv(T_source_template)


def bundle_in_template_frame(
    name: str,
    bone_template_m: np.ndarray,
    path_source_m: np.ndarray,
    corners_source_m: np.ndarray,
    T_source_template: np.ndarray,
    rib_pitch_m: float,
    target_depth_m: float,
    source: str,
    source_detail: str,
) -> TemplateBundle:
    """The bundle of bone points already in the template frame (N, 3; m), a path and corners in the source
    frame (m), and T_source_template (from `source_frame`)."""
    T_template_source = np.linalg.inv(T_source_template)
    waypoints = transform_points(T_template_source, np.asarray(path_source_m, dtype=float))
    probe_x, probe_z = probe_axes_along(waypoints)
    return TemplateBundle(
        name,
        bone_template_m[:, :2],
        np.zeros((0, 3)),
        waypoints[0],
        waypoints[-1],
        float(rib_pitch_m),
        float(target_depth_m),
        bone_points_m=bone_template_m,
        path_m=waypoints,
        probe_x=probe_x,
        probe_z=probe_z,
        corners_m=transform_points(T_template_source, corners_source_m),
        T_source_template=T_source_template,
        source=source,
        source_detail=source_detail,
    )
