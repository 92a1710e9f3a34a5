"""`rus template import`: a template from a bone surface mesh (PLY, STL, VTK, ... read by meshio) and a path
drawn in 3D Slicer (`.mrk.json` curve), the formats clinicians and researchers annotate in.

The mesh and the markups are in one patient frame (the mesh in `bone_space`, LPS as Slicer writes models,
or RAS; in `bone_units`); the four corners of the chest region (a markup named "corners" in the path file, or
a `--corners` file) give the template frame (`frame_from_corners`, z out of the chest), into which
everything is moved. Of a triangle mesh only the triangles facing out of the chest (normal . z > 0: the
bone surface the indenter and the probe meet) give points; a point cloud gives all its points. With
`cell_m` > 0 the points are reduced to one per cell of the top view (`perception.us_template.uniform_template`,
as for a template built from ultrasound).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from rus_service.geometry.transforms import transform_points
from rus_service.perception.us_template import uniform_template
from rus_service.template_bundle import TEMPLATE_SPACING_M, TemplateBundle
from rus_service.templates.assemble import bundle_in_template_frame, source_frame
from rus_service.templates.format import template_to_doc
from rus_service.templates.slicer import LPS_TO_RAS, corner_points, path_points

MESH_UNITS = {"mm": 1e-3, "m": 1.0}
MESH_SPACES = ("LPS", "RAS")


def read_bone_mesh(path: str | Path, units: str = "mm", space: str = "LPS") -> tuple[np.ndarray, np.ndarray]:
    """(points (N, 3) RAS m, triangles (T, 3) vertex indices, empty for a point cloud) of a mesh file."""
    import meshio

    if units not in MESH_UNITS:
        raise ValueError(f"bone_units: must be one of {list(MESH_UNITS)}, got {units!r}")
    if space not in MESH_SPACES:
        raise ValueError(f"bone_space: must be one of {list(MESH_SPACES)}, got {space!r}")
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"bone: no file {p}")
    try:
        mesh = meshio.read(p)
    except Exception as exc:  # noqa: BLE001 - meshio raises its own errors and struct/value errors
        raise ValueError(f"bone: {p} is not a mesh meshio reads ({type(exc).__name__}: {exc})") from None
    points = np.asarray(mesh.points, dtype=float)
    if points.ndim != 2 or points.shape[1] != 3 or not np.all(np.isfinite(points)):
        raise ValueError(f"bone: {p}: expected finite 3-D points, got shape {points.shape}")
    triangles = [np.asarray(c.data) for c in mesh.cells if c.type == "triangle"]
    tri = np.concatenate(triangles) if triangles else np.zeros((0, 3), dtype=np.int64)
    points = points * MESH_UNITS[units]
    return (points * LPS_TO_RAS if space == "LPS" else points), tri


def skin_facing_points(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """The vertices of the triangles whose normal points along +z (template frame): all points without triangles."""
    if len(triangles) == 0:
        return points
    a, b, c = points[triangles[:, 0]], points[triangles[:, 1]], points[triangles[:, 2]]
    up = np.cross(b - a, c - a)[:, 2] > 0.0
    return points[np.unique(triangles[up])]


def import_template(
    bone_file,
    path_file,
    *,
    name: str,
    rib_pitch_m: float,
    target_depth_m: float,
    corners_file=None,
    bone_units: str = "mm",
    bone_space: str = "LPS",
    cell_m: float = TEMPLATE_SPACING_M,
) -> TemplateBundle:
    """The template of a bone mesh and a Slicer path (module docstring); ValueError naming the field."""
    if not cell_m >= 0:
        raise ValueError(f"cell_m: must be >= 0 (0: keep every point), got {cell_m!r}")
    points_ras, triangles = read_bone_mesh(bone_file, bone_units, bone_space)
    path_ras = path_points(path_file)
    corners_ras = corner_points(corners_file, named_only=False) if corners_file else corner_points(path_file, True)
    if corners_ras is None:
        raise ValueError(
            f"corners: neither {path_file} holds a markup named 'corners' nor is a --corners file given "
            "(the four corners of the chest region, 0: -x -y, 1: +x -y, 2: +x +y, 3: -x +y)"
        )
    T_ras_template, T_template_ras = source_frame(corners_ras)
    bone = skin_facing_points(transform_points(T_template_ras, points_ras), triangles)
    if cell_m > 0:
        bone = uniform_template(bone, cell_m)
    bundle = bundle_in_template_frame(
        name,
        bone,
        path_ras,
        corners_ras,
        T_ras_template,
        rib_pitch_m,
        target_depth_m,
        source="import",
        source_detail=f"bone {Path(bone_file).name} ({bone_space}, {bone_units}), path "
        f"{Path(path_file).name}; source frame RAS, m",
    )
    template_to_doc(bundle)  # the checks of the format (TemplateError naming the field), before any write
    return bundle
