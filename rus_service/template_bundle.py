"""The pre-planned template of a session: the bone surface cloud and the intercostal scan path, both in
the template frame (the phantom frame of the template acquisition), as in the seed paper Sec. II-B/III-D.

`build_template_bundle` makes one on the simulated cell: the bone surface is the phantom's (what the
paper annotated by hand in tracked ultrasound), and the path comes from a simulated template
ultrasound sweep over the target: the Otsu-segmented target's centroid in every frame that shows it,
PCA of the centroids for the scan direction, start and stop from their projections.
Saved as one `.npz` (arrays in m) with a JSON header.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rus_service.perception.ultrasound import segment_target
from rus_service.planning.intercostal import path_from_target_centroids

TARGET_BAND_M = (14e-3, 40e-3)     # below the pleural line: where the target can be (sim B-mode)
TARGET_MIN_HEIGHT_M = 3e-3        # a target blob is taller than the ~1 mm reverberation lines
TEMPLATE_SPACING_M = 0.002         # regular lattice of the bone template (2-D)


@dataclass(frozen=True)
class TemplateBundle:
    name: str
    bone_2d_m: np.ndarray            # (M, 2) template bone cloud, top view, template frame
    target_centroids_m: np.ndarray   # (K, 3) target centroids of the template sweep, template frame
    path_start_m: np.ndarray         # (3,) intercostal path start, template frame (on the target axis)
    path_end_m: np.ndarray           # (3,)
    rib_pitch_m: float
    target_depth_m: float            # mean depth of the target centroids below the surface

    def save(self, path: str | Path) -> None:
        header = {"name": self.name, "rib_pitch_m": self.rib_pitch_m, "target_depth_m": self.target_depth_m,
                  "format": "rus-template-1"}
        np.savez_compressed(Path(path), header=json.dumps(header), bone_2d_m=self.bone_2d_m,
                            target_centroids_m=self.target_centroids_m, path_start_m=self.path_start_m,
                            path_end_m=self.path_end_m)


def load_template_bundle(path: str | Path) -> TemplateBundle:
    p = Path(path)
    try:
        data = np.load(p, allow_pickle=False)
        header = json.loads(str(data["header"]))
    except (OSError, KeyError, ValueError) as exc:
        raise ValueError(f"{p}: not a template bundle ({exc})") from None
    if header.get("format") != "rus-template-1":
        raise ValueError(f"{p}: unknown template format {header.get('format')!r}")
    bone = np.asarray(data["bone_2d_m"], dtype=float)
    if bone.ndim != 2 or bone.shape[1] != 2 or len(bone) < 100:
        raise ValueError(f"{p}: bone_2d_m must be (M >= 100, 2)")
    return TemplateBundle(header["name"], bone, np.asarray(data["target_centroids_m"]), np.asarray(data["path_start_m"]),
                          np.asarray(data["path_end_m"]), float(header["rib_pitch_m"]), float(header["target_depth_m"]))


def build_template_bundle(phantom_spec="C", seed: int = 0, x_m: float | None = None, y_range_m=(-0.06, 0.08),
                          frame_step_m: float = 0.001) -> TemplateBundle:
    """A simulated template acquisition on `phantom_spec` (preset, file or spec) at its nominal pose."""
    from sim_backend.bmode import BModeSimulator, probe_pose_on_surface
    from sim_backend.phantom import Phantom, PhantomSpec, load_phantom_spec

    spec = phantom_spec if isinstance(phantom_spec, PhantomSpec) else load_phantom_spec(phantom_spec)
    phantom = Phantom(spec, seed=seed)
    if spec.target is None:
        raise ValueError(f"phantom {spec.name!r} has no target to plan a path on")
    x = spec.target.centre_x_m if x_m is None else x_m
    sim = BModeSimulator(phantom, seed=seed)
    centroids = []
    for k, y in enumerate(np.arange(y_range_m[0], y_range_m[1], frame_step_m)):
        T_ph_probe = probe_pose_on_surface(phantom, x, y, aperture_dir_xy=(1.0, 0.0))
        image = sim.render(T_ph_probe, True, frame_index=k)
        seg = segment_target(image, depth_band_m=TARGET_BAND_M, min_height_m=TARGET_MIN_HEIGHT_M)
        if seg.found:
            centroids.append(T_ph_probe[:3, :3] @ seg.centroid_probe_m + T_ph_probe[:3, 3])
    if len(centroids) < 5:
        raise ValueError(f"the template sweep saw the target in only {len(centroids)} frames")
    c = np.array(centroids)
    path = path_from_target_centroids(c, reference_direction=(0.0, 1.0, 0.0))
    depth = float(np.mean(phantom.surface_z(c[:, 0], c[:, 1]) - c[:, 2]))
    return TemplateBundle(spec.name, phantom.bone_surface_points(TEMPLATE_SPACING_M)[:, :2], c,
                          np.asarray(path.start), np.asarray(path.end), spec.rib_pitch_m, depth)
