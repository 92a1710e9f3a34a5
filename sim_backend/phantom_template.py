"""The pre-planned template of a simulated phantom (`TemplateBundle`), as a template acquisition on the bench.

The bone surface is the phantom's (what the seed paper annotated by hand in tracked ultrasound); the
path comes from a simulated template ultrasound sweep over the target: the target's centroid in every
frame that shows it (segmented as in the session, outside bone and shadow: `template_frame_target`), PCA
of the centroids for the scan direction, start and stop from their projections, PATH_END_MARGIN_M beyond. The template frame is the phantom frame (the frame of its footprint corners).
`rus template export` writes it as a template file (rus_service.templates.format).
"""

from __future__ import annotations

import numpy as np

from rus_service.perception.ultrasound import DEFAULT_PIXEL_SPACING_M, classify_frame_view
from rus_service.planning.intercostal import path_from_target_centroids
from rus_service.procedure import US_SHALLOW_TARGET_BAND_M
from rus_service.template_bundle import TARGET_BAND_M, TARGET_MIN_HEIGHT_M, TEMPLATE_SPACING_M, TemplateBundle
from rus_service.templates.paths import probe_axes_along
from sim_backend.cell.bmode import BModeSimulator, probe_pose_on_surface
from sim_backend.cell.phantom import Phantom, PhantomSpec, load_phantom_spec

SWEEP_Y_M = (-0.06, 0.08)  # the template sweep's y range (phantom frame, m), covering phantom C's target
PATH_END_MARGIN_M = 0.010  # the path goes on past the first and last centroid by L_adj (the fan's move): the
# sweep reaches the ribs beyond the target's ends, whose edges get the fans that look under them


def template_frame_target(image: np.ndarray, pixel_spacing_m: float):
    """The target of one template frame (TargetSegmentation), classified as the session's frames are
    (classify_frame_view): outside the bone and shadow columns, in TARGET_BAND_M (the probe not pressed)
    or, where that shows none, from US_SHALLOW_TARGET_BAND_M's top."""
    return classify_frame_view(
        image,
        pixel_spacing_m,
        target_band_m=TARGET_BAND_M,
        min_target_height_m=TARGET_MIN_HEIGHT_M,
        reject_band_top=True,
        shallow_band_m=(US_SHALLOW_TARGET_BAND_M[0], TARGET_BAND_M[1]),
    ).target


def build_template_bundle(
    phantom_spec="C",
    seed: int = 0,
    x_m: float | None = None,
    y_range_m: tuple[float, float] | None = None,
    frame_step_m: float = 0.001,
) -> TemplateBundle:
    """A simulated template acquisition on `phantom_spec` (preset, file or spec) at its nominal pose: frames
    along y at x_m (None: the target's centre) over y_range_m (None: SWEEP_Y_M, widened to 10 mm past the
    target's ends and kept on the footprint)."""
    spec = phantom_spec if isinstance(phantom_spec, PhantomSpec) else load_phantom_spec(phantom_spec)
    phantom = Phantom(spec, seed=seed)
    if spec.target is None:
        raise ValueError(f"phantom {spec.name!r} has no target to plan a path on")
    x = spec.target.centre_x_m if x_m is None else x_m
    if y_range_m is None:
        reach = max(spec.target.semi_axis_x_m, spec.target.semi_axis_y_m) + 0.010
        half_y = spec.size_y_m / 2 - 0.008
        y_range_m = (
            max(min(SWEEP_Y_M[0], spec.target.centre_y_m - reach), -half_y),
            min(max(SWEEP_Y_M[1], spec.target.centre_y_m + reach), half_y),
        )
    sim = BModeSimulator(phantom, seed=seed)
    centroids = []
    for k, y in enumerate(np.arange(y_range_m[0], y_range_m[1], frame_step_m)):
        T_ph_probe = probe_pose_on_surface(phantom, x, y, aperture_dir_xy=(1.0, 0.0))
        image = sim.render(T_ph_probe, True, frame_index=k)
        seg = template_frame_target(image, DEFAULT_PIXEL_SPACING_M)
        if seg.found:
            centroids.append(T_ph_probe[:3, :3] @ seg.centroid_probe_m + T_ph_probe[:3, 3])
    if len(centroids) < 5:
        raise ValueError(f"the template sweep saw the target in only {len(centroids)} frames")
    c = np.array(centroids)
    path = path_from_target_centroids(c, reference_direction=(0.0, 1.0, 0.0))
    depth = float(np.mean(phantom.surface_z(c[:, 0], c[:, 1]) - c[:, 2]))
    bone = phantom.bone_surface_points(TEMPLATE_SPACING_M)
    along = (path.end - path.start) / np.linalg.norm(path.end - path.start)
    waypoints = np.array([path.start - PATH_END_MARGIN_M * along, path.end + PATH_END_MARGIN_M * along])
    probe_x, probe_z = probe_axes_along(waypoints)
    return TemplateBundle(
        spec.name,
        bone[:, :2],
        c,
        waypoints[0],
        waypoints[1],
        spec.rib_pitch_m,
        depth,
        bone_points_m=bone,
        path_m=waypoints,
        probe_x=probe_x,
        probe_z=probe_z,
        corners_m=phantom.footprint_corners(),
        T_source_template=np.eye(4),
        source="phantom",
        source_detail=f"preset {spec.name}, seed {seed}: the phantom's bone surface on a "
        f"{1e3 * TEMPLATE_SPACING_M:g} mm lattice, the path from a simulated "
        "B-mode sweep over the target",
    )
