"""B-mode perception: Otsu target segmentation, bone-surface detection, fan-motion trigger.

Image frame (docs/contracts.md): pixel (u, v) = (column, row); u along the probe x axis
(lateral, 40 mm aperture), v along the probe z axis (depth), origin at the top-left, at the
probe face. Pixel (u, v) covers [u, u+1) x [v, v+1); its centre maps to the probe (tool) frame as
    x = (u + 0.5) * spacing_u - W * spacing_u / 2,  y = 0,  z = (v + 0.5) * spacing_v      [m]
i.e. the image is centred on the probe axis (the convention of sim_backend/cell/bmode.py); fractional
(u, v) interpolate between pixel centres. Pixel spacing is 0.067 mm by default (seed
paper's s_h); pass one float (square pixels) or (spacing_u, spacing_v), in m.
Images are 2-D arrays of any real dtype (grey levels; only relative levels matter).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

import numpy as np
from scipy import ndimage

DEFAULT_PIXEL_SPACING_M = 0.067e-3
LIGHT_SMOOTHING_M = 0.1e-3  # Gaussian sigma of the bone and shadow detectors, m (one image for both)
TARGET_LINE_OPENING_M = 1.0e-3  # segment_target(levels=3): bright lines thinner than this along the beam are
# not the target (the pleural line and A-lines are about 0.4 mm; a target is millimetres tall)
SHALLOW_MIN_CONTRAST = 2.0  # classify_frame_view's second search: contrast against the tissue class alone
# (lung excluded) is lower than segment_target's default 4 against the whole band; the targets found there on
# simulated phantoms scored 1.1..4.6, and nothing that was not the target was found at any contrast
_TRUNCATE = 4.0  # ndimage.gaussian_filter's default: the kernel reaches round(4 sigma) pixels


def _spacing(pixel_spacing_m) -> tuple[float, float]:
    s = np.broadcast_to(np.asarray(pixel_spacing_m, dtype=float), (2,))
    if not np.all(np.isfinite(s)) or np.any(s <= 0):
        raise ValueError("pixel_spacing_m: must be positive (one value or (u, v))")
    return float(s[0]), float(s[1])


def _image(image: np.ndarray) -> np.ndarray:
    img = np.asarray(image, dtype=float)
    if img.ndim != 2 or min(img.shape) < 3:
        raise ValueError(f"image: must be a 2-D array of at least 3x3 pixels, got shape {img.shape}")
    if not np.all(np.isfinite(img)):
        raise ValueError("image: must be finite")
    return img


def _gaussian(
    img: np.ndarray,
    smoothing_m: float,
    su: float,
    sv: float,
    rows: tuple[int, int] | None = None,
    cols: tuple[int, int] | None = None,
) -> np.ndarray:
    """ndimage.gaussian_filter(img, sigma=(smoothing_m / sv, smoothing_m / su))[r0:r1, c0:c1], bit for bit.

    smoothing_m: sigma, m (<= 0: no smoothing, a float64 copy of the crop, as scipy); su, sv: pixel spacing, m;
    rows, cols: (start, stop) pixel ranges kept, None = all. Only the crop widened by the kernel
    radius round(4 sigma) is filtered: an output pixel sees no input farther than that, and where
    the widened crop reaches the image's edge the reflected border is the image's own.
    """
    (r0, r1), (c0, c1) = rows or (0, img.shape[0]), cols or (0, img.shape[1])
    if smoothing_m <= 0:
        return np.array(img[r0:r1, c0:c1], dtype=float)
    sigma = (smoothing_m / sv, smoothing_m / su)
    mr, mc = (int(_TRUNCATE * float(s) + 0.5) for s in sigma)
    a0, b0 = max(r0 - mr, 0), max(c0 - mc, 0)
    wide = img[a0 : min(r1 + mr, img.shape[0]), b0 : min(c1 + mc, img.shape[1])]
    return ndimage.gaussian_filter(wide, sigma, truncate=_TRUNCATE)[r0 - a0 : r1 - a0, c0 - b0 : c1 - b0]


def _rows(depth_band_m, n_rows: int, spacing_v: float) -> tuple[int, int]:
    if depth_band_m is None:
        return 0, n_rows
    z0, z1 = depth_band_m
    if not 0 <= z0 < z1:
        raise ValueError("depth_band_m: must be (z0, z1) with 0 <= z0 < z1, m")
    r0 = min(int(np.floor(z0 / spacing_v)), n_rows)
    r1 = min(int(np.ceil(z1 / spacing_v)), n_rows)
    if r1 - r0 < 1:
        raise ValueError("depth_band_m: lies outside the image")
    return r0, r1


def pixel_to_probe(
    u: np.ndarray, v: np.ndarray, image_width: int, pixel_spacing_m=DEFAULT_PIXEL_SPACING_M
) -> np.ndarray:
    """Pixel coordinates (column u, row v; may be fractional) -> (N, 3) points in the probe frame, m."""
    su, sv = _spacing(pixel_spacing_m)
    u = np.atleast_1d(np.asarray(u, dtype=float))
    v = np.atleast_1d(np.asarray(v, dtype=float))
    if u.shape != v.shape:
        raise ValueError("v: must have the same shape as u")
    return np.stack([(u + 0.5 - image_width / 2.0) * su, np.zeros_like(u), (v + 0.5) * sv], axis=-1)


def T_probe_image(image_width: int, spacing_u_m: float) -> np.ndarray:
    """The image plane as a frame in the probe frame (4x4, m): x along u (right), y along v (down, the
    depth), origin at the top-left corner of the top-left pixel, z = x cross y; a pixel centre (u, v) sits
    at ((u + 0.5) s_u, (v + 0.5) s_v, 0) in it, which is where `pixel_to_probe` puts it."""
    T = np.eye(4)
    T[:3, :3] = [[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]  # u -> probe x, v -> probe z
    T[:3, 3] = (-image_width * spacing_u_m / 2.0, 0.0, 0.0)  # the face's left end
    return T


def otsu_threshold(values: np.ndarray, n_bins: int = 256) -> float:
    """Otsu's threshold: the level maximising the between-class variance of the histogram."""
    v = np.asarray(values, dtype=float).ravel()
    finite = np.isfinite(v)
    if not finite.all():
        v = v[finite]
    if v.size < 2 or v.min() == v.max():
        raise ValueError("values: need at least two distinct finite values")
    if n_bins < 2:
        raise ValueError("n_bins: must be >= 2")
    hist, edges = np.histogram(v, bins=n_bins)
    centres = (edges[:-1] + edges[1:]) / 2.0
    w0 = np.cumsum(hist).astype(float)
    w1 = w0[-1] - w0
    s0 = np.cumsum(hist * centres)
    with np.errstate(divide="ignore", invalid="ignore"):
        between = w0 * w1 * (s0 / w0 - (s0[-1] - s0) / w1) ** 2
    between[(w0 == 0) | (w1 == 0)] = -1.0
    # Between two separated populations every level in the empty gap is optimal: take its middle.
    best = np.flatnonzero(between >= between.max() * (1 - 1e-12))
    return float((edges[best[0] + 1] + edges[best[-1] + 1]) / 2.0)


@dataclass(frozen=True)
class TargetSegmentation:
    """Largest connected Otsu region of the target in one frame.

    mask: (H, W) bool; threshold: Otsu level on the smoothed image; area_px: pixels in mask;
    contrast: |mean inside - mean of the rest of the search region| / std of the rest (smoothed
    image), the evidence that the region is a distinct target and not a half of plain speckle;
    centroid_px: (u, v) in pixels or None if nothing was found; centroid_mm: (lateral from the
    image's left edge, depth from the probe face) in mm, i.e. ((u + 0.5) s_u, (v + 0.5) s_v), or None; centroid_probe_m: (3,) in the
    probe frame, m, or None. The paper's c_h (centroid height in pixels) is centroid_px[1].
    band_rows: (first, stop) image rows searched (None: not recorded), where the view of the target began and
    ended along the beam (rus_service.target_outline).
    """

    mask: np.ndarray
    threshold: float
    area_px: int
    contrast: float
    centroid_px: np.ndarray | None
    centroid_mm: np.ndarray | None
    centroid_probe_m: np.ndarray | None
    band_rows: tuple[int, int] | None = None

    @property
    def found(self) -> bool:
        return self.centroid_px is not None


def segment_target(
    image: np.ndarray,
    pixel_spacing_m=DEFAULT_PIXEL_SPACING_M,
    depth_band_m: tuple[float, float] | None = None,
    target_brighter: bool = True,
    smoothing_m: float = 0.4e-3,
    min_area_m2: float = 4e-6,
    min_contrast: float = 4.0,
    exclude_columns: np.ndarray | None = None,
    min_height_m: float = 0.0,
    reject_band_top: bool = False,
    levels: int = 2,
) -> TargetSegmentation:
    """Segment the target: smooth the speckle, Otsu threshold inside the depth band, keep the largest component.

    depth_band_m: (z0, z1) depth range searched, m (e.g. below the bone/skin region); None = whole image.
    exclude_columns: (W,) bool, columns left out (e.g. under a detected bone surface, whose shadow
    would otherwise be Otsu's second class).
    min_area_m2, min_contrast: a smaller or less distinct largest component means "no target"
    (default 4 mm^2; 4 background standard deviations: plain speckle split at its Otsu level
    scores about 1, a target 4 x brighter about 14).
    min_height_m: components thinner than this along the depth axis in every column are not candidates
    (the pleural line and the reverberation A-lines below it are bright, wide and about 1 mm thin,
    oblique ones too; a target is a blob).
    reject_band_top: components reaching the band's top row are not candidates: with the band's top
    above the pleural line, the tissue between them is Otsu's bright class against the dimmer lung,
    and a target whose top the band cuts is not seen whole.
    levels: 2, the target is Otsu's brighter (darker) class; 3, the target is the brightest of three
    (target_brighter only): a band that starts in the tissue above the pleural line holds the dim lung,
    the tissue and a target brighter than that tissue, and two-class Otsu splits lung from tissue, so the
    target merges with the tissue over it. Then the brighter class is split by Otsu again (level t2 over
    the first level t1), the target is grown from its pixels above t2 into those above (t1 + t2) / 2 (the
    speckle at t2 cuts into the target's edge), thin bright lines (pleura, A-lines) are opened away with a
    vertical line of TARGET_LINE_OPENING_M, and its contrast is taken against the rest of the tissue class
    (above t1): against the lung too, the tissue's spread would hide it.
    """
    img = _image(image)
    su, sv = _spacing(pixel_spacing_m)
    if smoothing_m < 0 or min_area_m2 < 0 or min_contrast < 0:
        raise ValueError("smoothing_m, min_area_m2, min_contrast: must be >= 0")
    if levels not in (2, 3) or (levels == 3 and not target_brighter):
        raise ValueError(f"levels: must be 2, or 3 with target_brighter, got {levels!r}")
    r0, r1 = _rows(depth_band_m, img.shape[0], sv)
    searched = np.ones(img.shape[1], dtype=bool)  # (W,) columns searched
    if exclude_columns is not None:
        cols = np.asarray(exclude_columns)
        if cols.shape != (img.shape[1],) or cols.dtype != bool:
            raise ValueError(f"exclude_columns: must be a ({img.shape[1]},) bool array")
        searched = ~cols

    def not_found(threshold: float, contrast: float) -> TargetSegmentation:
        return TargetSegmentation(
            np.zeros(img.shape, dtype=bool), threshold, 0, contrast, None, None, None, band_rows=(r0, r1)
        )

    if not searched.any():
        return not_found(float("nan"), 0.0)
    # All below works on the crop rows r0:r1, columns c0:c1 (first to last searched column): pixels
    # outside the search region take no part, and indexing and labelling visit the search pixels in
    # the same raster order as on the whole image, so every value is the same.
    c0, c1 = int(np.argmax(searched)), img.shape[1] - int(np.argmax(searched[::-1]))
    smooth = _gaussian(img, smoothing_m, su, sv, (r0, r1), (c0, c1))
    search = np.broadcast_to(searched[c0:c1], smooth.shape)
    values = smooth[search]
    if np.ptp(values) == 0:
        return not_found(float("nan"), 0.0)
    threshold = otsu_threshold(values)
    background = search  # the pixels the target's contrast is measured against (with the target's own)
    if levels == 2:
        mask = search & ((smooth > threshold) if target_brighter else (smooth <= threshold))
    else:
        upper = values[values > threshold]
        if upper.size < 2 or np.ptp(upper) == 0:
            return not_found(threshold, 0.0)
        t1, threshold = threshold, otsu_threshold(upper)
        grown, _ = ndimage.label(search & (smooth > 0.5 * (t1 + threshold)))
        seeds = np.unique(grown[search & (smooth > threshold)])
        mask = np.isin(grown, seeds[seeds > 0])
        line = max(int(round(TARGET_LINE_OPENING_M / sv)), 1)
        mask = ndimage.binary_opening(mask, structure=np.ones((line, 1), dtype=bool))
        background = search & (smooth > t1)
    labels, n = ndimage.label(mask)
    if n == 0:
        return not_found(threshold, 0.0)
    if min_height_m > 0:
        # A component's height is its tallest column: an oblique thin line spans many rows but is
        # thin in every column.
        w = labels.shape[1]
        per_column = np.bincount((labels * w + np.arange(w)).ravel(), minlength=(n + 1) * w).reshape(n + 1, w)[1:]
        sizes = np.where(per_column.max(axis=1) * sv >= min_height_m, per_column.sum(axis=1), 0)
    else:
        sizes = np.bincount(labels.ravel())[1:]
    if reject_band_top:
        sizes[np.unique(labels[0][labels[0] > 0]) - 1] = 0
    if not sizes.any():
        return not_found(threshold, 0.0)
    k = int(np.argmax(sizes)) + 1
    box = ndimage.find_objects(labels, max_label=k)[k - 1]
    largest = np.zeros(labels.shape, dtype=bool)
    # The holes of a component lie inside its bounding box, whose edge pixels not in it are
    # connected to the background outside (fill_holes treats the array's border as background).
    largest[box] = ndimage.binary_fill_holes(labels[box] == k)
    largest &= search
    area = int(largest.sum())
    rest = smooth[background & ~largest]
    contrast = float(abs(smooth[largest].mean() - rest.mean()) / max(rest.std(), 1e-12)) if rest.size > 1 else 0.0
    if area * su * sv < min_area_m2 or contrast < min_contrast:
        return not_found(threshold, contrast)
    v, u = np.nonzero(largest)
    centroid_px = np.array([(u + c0).mean(), (v + r0).mean()])
    full_mask = np.zeros(img.shape, dtype=bool)
    full_mask[r0:r1, c0:c1] = largest
    return TargetSegmentation(
        mask=full_mask,
        threshold=threshold,
        area_px=area,
        contrast=contrast,
        centroid_px=centroid_px,
        centroid_mm=np.array([(centroid_px[0] + 0.5) * su, (centroid_px[1] + 0.5) * sv]) * 1e3,
        centroid_probe_m=pixel_to_probe(centroid_px[0], centroid_px[1], img.shape[1], (su, sv))[0],
        band_rows=(r0, r1),
    )


@dataclass(frozen=True)
class BoneSurface:
    """Per-column bone surface: rows_px (W,) sub-pixel row of the bone surface (the upper,
    leading edge of the bright cortical line), NaN where there is none."""

    rows_px: np.ndarray

    @property
    def columns(self) -> np.ndarray:
        """(W,) bool, columns with a detected bone surface."""
        return np.isfinite(self.rows_px)

    @property
    def fraction(self) -> float:
        """Fraction of image columns with a bone surface."""
        return float(self.columns.mean())


def detect_bone_surface(
    image: np.ndarray,
    pixel_spacing_m=DEFAULT_PIXEL_SPACING_M,
    depth_band_m: tuple[float, float] = (0.5e-3, 20e-3),
    shadow_gap_m: float = 1.0e-3,
    shadow_depth_m: float = 5.0e-3,
    min_peak_ratio: float = 1.3,
    max_shadow_ratio: float = 0.25,
    max_shadow_to_tissue: float = 0.5,
    min_width_m: float = 1.5e-3,
    smoothing_m: float = LIGHT_SMOOTHING_M,
    edge_search_m: float = 1.5e-3,
    *,
    smoothed: np.ndarray | None = None,
) -> BoneSurface:
    """Find a bright line with an acoustic shadow beneath it in each column.

    Levels are compared as ratios to the tissue level of the log-compressed grey image (what the
    scanner outputs): 1.3 x tissue is about +8 dB on a 60 dB / 255-level map at typical gain.
    In each column of the smoothed image (smoothing_m, plus a 0.5 mm lateral average against
    speckle) the brightest row inside depth_band_m is the candidate. It is bone when
      - its brightness >= min_peak_ratio * tissue level (median of the smoothed pixels between
        the top of the band and the candidates: the tissue the beam crossed, whatever lies below),
      - the mean over shadow_depth_m starting shadow_gap_m below it is <= max_shadow_ratio * peak
        and <= max_shadow_to_tissue * tissue level (a complete shadow, not just a bright speck).
    Runs of bone columns narrower than min_width_m are dropped. The surface is the line's upper
    edge: where, going up from the peak (at most edge_search_m), the brightness falls below
    halfway between the peak and the tissue level, interpolated between pixel centres. (The echo
    starts at the interface; the peak of a 0.6 mm cortical band lies ~0.3 mm deeper.)
    smoothed: the image already Gaussian-smoothed by smoothing_m (as ndimage.gaussian_filter, float64;
    classify_frame_view shares it with detect_shadow_columns); None = smoothed here.
    """
    img = _image(image)
    su, sv = _spacing(pixel_spacing_m)
    r0, r1 = _rows(depth_band_m, img.shape[0], sv)
    smooth = _smoothed(img, smoothing_m, su, sv, smoothed, (0, img.shape[0]))
    smooth = ndimage.uniform_filter1d(smooth, size=max(int(round(0.5e-3 / su)), 1), axis=1)
    band = smooth[r0:r1]
    peak_rows = r0 + np.argmax(band, axis=0)
    cols = np.arange(img.shape[1])
    peak = smooth[peak_rows, cols]
    k = max(int(round(edge_search_m / sv)), 1)
    tissue = _tissue_level(smooth, r0, peak_rows - k)
    gap, depth = int(round(shadow_gap_m / sv)), max(int(round(shadow_depth_m / sv)), 1)
    lo = np.minimum(peak_rows + gap, img.shape[0])
    hi = np.minimum(lo + depth, img.shape[0])
    # Column sums of rows 0..r-1 (cumulative[r]), up to the deepest row used.
    cumulative = np.zeros((int(hi.max()) + 1, img.shape[1]))
    np.cumsum(smooth[: len(cumulative) - 1], axis=0, out=cumulative[1:])
    has_shadow_rows = hi > lo
    shadow = (cumulative[hi, cols] - cumulative[lo, cols]) / np.maximum(hi - lo, 1)
    is_bone = (
        has_shadow_rows
        & (peak >= min_peak_ratio * tissue)
        & (shadow <= max_shadow_ratio * peak)
        & (shadow <= max_shadow_to_tissue * tissue)
    )
    labels, n = ndimage.label(is_bone)
    if n:
        widths = np.bincount(labels)[1:] * su
        is_bone &= np.isin(labels, np.flatnonzero(widths >= min_width_m) + 1)
    # Leading edge: rows peak-K .. peak of each column; the last one below half-maximum.
    window_rows = np.clip(peak_rows[None, :] + np.arange(-k, 1)[:, None], 0, None)
    window = smooth[window_rows, cols[None, :]]  # (K+1, W), last row = peak
    half = (peak + tissue) / 2.0
    below = window[:-1] < half[None, :]
    j = np.where(below.any(axis=0), k - 1 - np.argmax(below[::-1], axis=0), 0)
    lower, upper = window[j, cols], window[j + 1, cols]
    with np.errstate(divide="ignore", invalid="ignore"):
        frac = np.where(upper > lower, (half - lower) / (upper - lower), 0.0)
    edge = window_rows[j, cols] + np.clip(frac, 0.0, 1.0) * (window_rows[j + 1, cols] - window_rows[j, cols])
    return BoneSurface(rows_px=np.where(is_bone, edge, np.nan))


def _tissue_level(smooth: np.ndarray, top_row: int, bottom_rows: np.ndarray, min_pixels: int = 200) -> float:
    """Median of the pixels from top_row down to bottom_rows[col] in each column (the crossed
    tissue); the median of the whole image if that is fewer than min_pixels."""
    bottom = max(int(bottom_rows.max()), top_row)
    above = np.arange(top_row, bottom)[:, None] < bottom_rows[None, :]  # rows top_row..bottom-1
    values = smooth[top_row:bottom][above] if above.sum() >= min_pixels else smooth.ravel()
    return float(np.median(values))


def _smoothed(
    img: np.ndarray, smoothing_m: float, su: float, sv: float, smoothed: np.ndarray | None, rows: tuple[int, int]
) -> np.ndarray:
    """Rows rows[0]:rows[1] of the image Gaussian-smoothed by smoothing_m (m): of `smoothed` (the whole
    image smoothed so) if the caller has it, else computed on that crop (see _gaussian)."""
    if smoothed is None:
        return _gaussian(img, smoothing_m, su, sv, rows)
    if smoothed.shape != img.shape:
        raise ValueError(f"smoothed: must have the image's shape {img.shape}")
    return smoothed[rows[0] : rows[1]]


def bone_surface_points_from_frame(
    image: np.ndarray, T_base_probe: np.ndarray, pixel_spacing_m=DEFAULT_PIXEL_SPACING_M, **detect_kwargs
) -> np.ndarray:
    """Bone-surface points of one tracked frame in the base frame: (K, 3), m.

    T_base_probe: 4x4 pose of the probe (tool) frame in the base frame at the frame's (calibrated)
    time. detect_kwargs go to detect_bone_surface.
    """
    T = np.asarray(T_base_probe, dtype=float)
    if T.shape != (4, 4) or not np.allclose(T[3], [0, 0, 0, 1]):
        raise ValueError("T_base_probe: must be a 4x4 homogeneous transform")
    surface = detect_bone_surface(image, pixel_spacing_m, **detect_kwargs)
    u = np.flatnonzero(surface.columns)
    p_probe = pixel_to_probe(u, surface.rows_px[u], np.asarray(image).shape[1], pixel_spacing_m)
    return p_probe @ T[:3, :3].T + T[:3, 3]


def detect_shadow_columns(
    image: np.ndarray,
    pixel_spacing_m=DEFAULT_PIXEL_SPACING_M,
    depth_band_m: tuple[float, float] | None = None,
    max_ratio: float = 0.25,
    smoothing_m: float = LIGHT_SMOOTHING_M,
    *,
    smoothed: np.ndarray | None = None,
) -> np.ndarray:
    """(W,) bool: columns in acoustic shadow over depth_band_m (m; None = the whole image).

    A column is shadowed when the median of its smoothed levels in the band is at most max_ratio
    times the level of the lit columns (the 90th percentile of the column medians). A complete
    shadow is black whatever lies beneath it, while tissue, lung and a hypoechoic rim keep a
    speckle level well above a quarter of the lit one. This finds the shadow of bone whose echo
    the bone-surface detector misses (a rib's steep flanks reflect little at oblique incidence);
    a band with no lit column at all is shadowed everywhere (nothing is seen). The smoothing is
    light (the median over the band already averages the speckle) so that the thin shadow of a
    rib's corner, a few columns wide, is found too.
    smoothed: the image already smoothed by smoothing_m (see detect_bone_surface); None = smoothed here.
    """
    img = _image(image)
    su, sv = _spacing(pixel_spacing_m)
    if not 0 < max_ratio < 1:
        raise ValueError("max_ratio: must be in (0, 1)")
    if smoothing_m < 0:
        raise ValueError("smoothing_m: must be >= 0")
    r0, r1 = _rows(depth_band_m, img.shape[0], sv)
    level = np.median(_smoothed(img, smoothing_m, su, sv, smoothed, (r0, r1)), axis=0)
    return level <= max_ratio * np.percentile(level, 90)


class View(str, Enum):
    """What a frame shows under the probe."""

    BONE = "bone"
    TARGET = "target"
    NONE = "none"


@dataclass(frozen=True)
class FrameView:
    """What a frame shows: its view, the bone surface, the columns in acoustic shadow over the
    target band ((W,) bool) and the target segmented outside bone and shadow."""

    view: View
    bone: BoneSurface
    shadow_columns: np.ndarray
    target: TargetSegmentation

    @property
    def unseen_columns(self) -> np.ndarray:
        """(W,) bool: columns where the target band is not seen (bone surface or shadow)."""
        return self.bone.columns | self.shadow_columns


def classify_frame_view(
    image: np.ndarray,
    pixel_spacing_m=DEFAULT_PIXEL_SPACING_M,
    target_band_m: tuple[float, float] | None = None,
    min_bone_fraction: float = 0.2,
    target_brighter: bool = True,
    min_target_height_m: float = 0.0,
    reject_band_top: bool = False,
    shallow_band_m: tuple[float, float] | None = None,
) -> FrameView:
    """BONE if a bone surface spans >= min_bone_fraction of the columns, else TARGET if the
    target is segmented (outside the bone and shadow columns, inside target_band_m), else NONE.
    min_target_height_m, reject_band_top: see segment_target.
    shallow_band_m: where no target is found in target_band_m, it is searched again in this band, which
    starts above it (a target shallower than target_band_m's top is cut by it, and rejected with
    reject_band_top): the brightest of three Otsu classes (segment_target levels=3), with at least
    SHALLOW_MIN_CONTRAST against the tissue around it. None: no second search."""
    if not 0 < min_bone_fraction <= 1:
        raise ValueError("min_bone_fraction: must be in (0, 1]")
    img = _image(image)
    su, sv = _spacing(pixel_spacing_m)
    light = _gaussian(img, LIGHT_SMOOTHING_M, su, sv)  # both detectors' smoothing, computed once
    bone = detect_bone_surface(img, pixel_spacing_m, smoothed=light)
    shadow = detect_shadow_columns(img, pixel_spacing_m, depth_band_m=target_band_m, smoothed=light)
    target = segment_target(
        img,
        pixel_spacing_m,
        depth_band_m=target_band_m,
        target_brighter=target_brighter,
        exclude_columns=bone.columns | shadow,
        min_height_m=min_target_height_m,
        reject_band_top=reject_band_top,
    )
    if shallow_band_m is not None and not target.found and target_brighter:
        shallow = segment_target(
            img,
            pixel_spacing_m,
            depth_band_m=shallow_band_m,
            exclude_columns=bone.columns | shadow,
            min_contrast=SHALLOW_MIN_CONTRAST,
            min_height_m=min_target_height_m,
            reject_band_top=reject_band_top,
            levels=3,
        )
        target = shallow if shallow.found else target
    if bone.fraction >= min_bone_fraction:
        view = View.BONE
    elif target.found:
        view = View.TARGET
    else:
        view = View.NONE
    return FrameView(view=view, bone=bone, shadow_columns=shadow, target=target)


@dataclass(frozen=True)
class ViewTransition:
    """A confirmed change between BONE and TARGET; frame_index is the first frame of the new view."""

    frame_index: int
    from_view: View
    to_view: View


class FanMotionTrigger:
    """Online detector of "bone surface -> target region or back" over a frame sequence.

    A view is confirmed after `min_run` consecutive frames showing it; NONE frames are ignored.
    `update` returns a ViewTransition when the confirmed view flips between BONE and TARGET.
    """

    def __init__(self, min_run: int = 3) -> None:
        if min_run < 1:
            raise ValueError("min_run: must be >= 1")
        self.min_run = min_run
        self.confirmed: View | None = None
        self._candidate: View | None = None
        self._run_start = 0
        self._run = 0
        self._index = -1

    def update(self, view: View | str) -> ViewTransition | None:
        view = View(view)
        self._index += 1
        if view is View.NONE:
            return None
        if view is not self._candidate:
            self._candidate, self._run_start, self._run = view, self._index, 0
        self._run += 1
        if self._run < self.min_run or view is self.confirmed:
            return None
        previous, self.confirmed = self.confirmed, view
        return None if previous is None else ViewTransition(self._run_start, previous, view)


def view_transitions(views, min_run: int = 3) -> list[ViewTransition]:
    """All confirmed BONE <-> TARGET transitions of a sequence of views (see FanMotionTrigger)."""
    trigger = FanMotionTrigger(min_run)
    return [t for t in (trigger.update(v) for v in views) if t is not None]
