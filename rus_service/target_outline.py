"""The mapped target's surface from the scan's segmented frames: outline points where the view did not end,
and the largest clusters of them."""

from __future__ import annotations

import numpy as np

from rus_service.geometry.transforms import transform_points
from rus_service.perception.ultrasound import pixel_to_probe

VIEW_LIMIT_MARGIN_M = 1.0e-3  # outline pixels this close to where the view ends are not the target's
# (the segmentation's 0.4 mm smoothing blurs the edge of a shadow)


def target_outline_points(
    frames, pixel_spacing_m: float, band_m: tuple[float, float], margin_m: float = VIEW_LIMIT_MARGIN_M
) -> np.ndarray:
    """(N, 3) points (base frame, m) on the target's outline in every frame that shows it.

    frames: SessionResult.frames, (t_s, T_base_probe, view, TargetSegmentation or None, unseen
    columns (W,) bool). An outline pixel counts only where the view did not end: pixels within
    margin_m of the search band's top or bottom, of the image's sides or of a column that is not
    seen (bone surface or acoustic shadow) lie where the view stopped, not where the target does.
    The band's top is band_m's, or the frame's own search band's where that starts shallower (a shallow
    target found by classify_frame_view's second search, TargetSegmentation.band_rows).
    Pixel centres map to the probe frame by pixel_to_probe (docs/contracts.md: x lateral, z depth).
    """
    s = float(pixel_spacing_m)
    margin = int(np.ceil(margin_m / s))
    r0, r1 = int(band_m[0] / s), int(np.ceil(band_m[1] / s))
    pts = []
    for _, T_base_probe, _, seg, unseen_columns in frames:
        if seg is None or not seg.found:
            continue
        mask = seg.mask
        edge = mask & ~_eroded(mask)
        rows = np.arange(mask.shape[0])
        cols_ok = ~_dilated_columns(np.asarray(unseen_columns, dtype=bool), margin)
        cols_ok[:margin] = cols_ok[len(cols_ok) - margin :] = False
        top = r0 if seg.band_rows is None else min(r0, seg.band_rows[0])
        rows_ok = (rows >= top + margin) & (rows < r1 - margin)
        v, u = np.nonzero(edge & rows_ok[:, None] & cols_ok[None, :])
        pts.append(transform_points(T_base_probe, pixel_to_probe(u, v, mask.shape[1], s)))
    return np.vstack(pts) if pts else np.zeros((0, 3))


def largest_clusters(
    points: np.ndarray, voxel_m: float = 0.5e-3, eps_m: float = 2e-3, min_fraction: float = 0.02
) -> np.ndarray:
    """The reconstructed surface without stray detections: points on a voxel lattice, DBSCAN, and only
    the clusters holding at least `min_fraction` of the voxels (a false segmentation in a frame or two
    is a small island far from the target)."""
    from sklearn.cluster import DBSCAN

    voxels = np.unique(np.round(points / voxel_m).astype(np.int64), axis=0) * voxel_m
    labels = DBSCAN(eps=eps_m, min_samples=5).fit_predict(voxels)
    sizes = np.bincount(labels[labels >= 0]) if (labels >= 0).any() else np.zeros(0, dtype=int)
    keep = np.flatnonzero(sizes >= min_fraction * len(voxels))
    return voxels[np.isin(labels, keep)]


def _eroded(mask: np.ndarray) -> np.ndarray:
    from scipy import ndimage

    return ndimage.binary_erosion(mask)


def _dilated_columns(columns: np.ndarray, width: int) -> np.ndarray:
    from scipy import ndimage

    return ndimage.binary_dilation(columns, iterations=width) if width > 0 and columns.any() else columns.copy()
