"""A target shallower than the session's search band: the second, three-class search of classify_frame_view
finds it (the pleural line crossing it opened away), its outline counts from its own band's top, and a fan
after it tilts no steeper than the motion plan checked."""

import numpy as np
import pytest

from rus_service.fan_policy import fan_c_h_px
from rus_service.perception.ultrasound import TargetSegmentation, classify_frame_view, segment_target
from rus_service.target_outline import target_outline_points

S = 0.067e-3  # m per pixel
H = W = 597  # 40 mm x 40 mm
BAND = (10e-3, 40e-3)  # procedure.US_TARGET_BAND_M
SHALLOW = (3e-3, 40e-3)  # procedure.US_SHALLOW_TARGET_BAND_M
MIN_HEIGHT = 3e-3


def _frame(target: bool, seed: int = 0):
    """A log-compressed intercostal frame (m per pixel S, 255 levels over 60 dB, as sim_backend's B-mode):
    tissue down to the pleural line at 10 mm, the lung 9 dB dimmer below, a 0.4 mm pleural line 19 dB over
    the tissue, and optionally a target 9 dB over it (centre 9 mm deep, 24 x 10 mm) in a 0.8 mm rim 14 dB
    under it, crossed by the pleural line; seeded speckle (5.6 dB std, Rayleigh amplitude in dB).
    Returns (image, target mask)."""
    db = 255.0 / 60.0
    z = (np.arange(H)[:, None] + 0.5) * S
    x = (np.arange(W)[None, :] + 0.5) * S - W * S / 2
    img = np.where(z < 10e-3, 140.0, 140.0 - 9 * db) * np.ones((H, W))
    r = np.sqrt((x / 12e-3) ** 2 + ((z - 9e-3) / 5e-3) ** 2)
    inside = r <= 1.0
    if target:
        img[(r > 1.0) & (r <= 1.0 + 0.8e-3 / 5e-3)] = 140.0 - 14 * db
        img[inside] = 140.0 + 9 * db
    img[((z >= 10e-3) & (z < 10.4e-3))[:, 0], :] = 140.0 + 19 * db
    rng = np.random.default_rng(seed)
    speckle = 20 * np.log10(rng.rayleigh(1.0, (H, W)) / np.sqrt(np.pi / 2))
    return np.clip(img + db * speckle, 0, 255), inside if target else np.zeros((H, W), bool)


def _iou(a, b) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def test_three_classes_find_a_target_above_the_pleural_line_that_two_miss():
    img, truth = _frame(target=True)
    kw = dict(pixel_spacing_m=S, min_height_m=MIN_HEIGHT, reject_band_top=True)
    # in the session's band the target's top is cut off: rejected; from 3 mm, two classes merge it with the tissue
    assert not segment_target(img, depth_band_m=BAND, **kw).found
    assert not segment_target(img, depth_band_m=SHALLOW, **kw).found
    seg = segment_target(img, depth_band_m=SHALLOW, levels=3, min_contrast=2.0, **kw)
    assert seg.found and _iou(seg.mask, truth) > 0.85
    assert not seg.mask[:, :100].any() and not seg.mask[:, -100:].any()  # not the pleural line beside it
    assert seg.band_rows == (int(SHALLOW[0] / S), H)


def test_classify_frame_view_searches_the_shallow_band_only_where_the_band_shows_nothing():
    img, truth = _frame(target=True)
    kw = dict(target_band_m=BAND, min_target_height_m=MIN_HEIGHT, reject_band_top=True)
    assert classify_frame_view(img, S, **kw).view.value == "none"
    fv = classify_frame_view(img, S, shallow_band_m=SHALLOW, **kw)
    assert fv.view.value == "target" and _iou(fv.target.mask, truth) > 0.85
    for seed in range(3):  # tissue, pleura and lung alone: nothing
        empty, _ = _frame(target=False, seed=seed)
        assert classify_frame_view(empty, S, shallow_band_m=SHALLOW, **kw).view.value == "none"


def test_three_classes_need_a_brighter_target():
    img, _ = _frame(target=True)
    for levels, brighter in ((4, True), (3, False), (1, True)):
        with pytest.raises(ValueError, match="levels"):
            segment_target(img, S, levels=levels, target_brighter=brighter)


def test_a_shallow_frames_outline_counts_from_its_own_bands_top():
    mask = np.zeros((H, W), bool)
    mask[80:220, 200:400] = True  # 5.4 .. 14.7 mm deep: its top above the session band's 10 mm
    v, u = np.nonzero(mask)

    def frame(band_rows):
        seg = TargetSegmentation(mask, 0.0, int(mask.sum()), 5.0, np.array([u.mean(), v.mean()]), None, None, band_rows)
        return (0.0, np.eye(4), "target", seg, np.zeros(W, bool))

    deep = target_outline_points([frame(None)], S, BAND)
    shallow = target_outline_points([frame((int(SHALLOW[0] / S), H))], S, BAND)
    assert deep[:, 2].min() > BAND[0]  # the band's top cut the outline
    assert shallow[:, 2].min() == pytest.approx((80 + 0.5) * S)  # the whole outline, its top too
    assert len(shallow) > len(deep)


def test_a_fan_after_a_shallow_target_tilts_no_steeper_than_at_the_band_top():
    mask = np.zeros((H, W), bool)
    mask[80:220, 200:400] = True
    band_top_px = BAND[0] / S
    assert fan_c_h_px(mask, 300.0, band_top_px) == band_top_px  # top at 80.5 px: clamped
    mask[:200] = False
    assert fan_c_h_px(mask, 300.0, band_top_px) == 200.5  # deeper: its own top
    assert fan_c_h_px(None, 50.0, band_top_px) == band_top_px  # the plan's depth, clamped too
    assert fan_c_h_px(None, 300.0, band_top_px) == 300.0
