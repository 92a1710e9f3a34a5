"""Sessions over randomised phantoms with a target (`rus eval session --phantoms SPEC`): the shipped spec's
draws (every ranged key drawn, the target on either side, never phantom C itself), the spec's refusals, the
template sweep covering a target beyond C's y range, and the shallow targets it draws found by the US
stage's second search on simulated frames. A whole session over drawn phantoms is opt-in (-m slow)."""

from __future__ import annotations

import copy
import json
import tomllib
from pathlib import Path

import numpy as np
import pytest

from sim_backend.campaign.spec import campaign_spec_from_dict, draw_phantom, load_campaign_spec
from sim_backend.cell.phantom import load_phantom_spec

REPO = Path(__file__).resolve().parents[2]
SPEC_FILE = REPO / "sim_backend" / "campaign" / "specs" / "session_random.toml"


def shipped() -> dict:
    with open(SPEC_FILE, "rb") as f:
        return tomllib.load(f)


def test_the_shipped_spec_draws_every_ranged_key_on_either_side_never_c_itself():
    spec = load_campaign_spec(SPEC_FILE)
    c = load_phantom_spec("C")
    sides = set()
    for seed in range(12):
        phantom, params = draw_phantom(spec, seed)
        assert phantom != c and phantom.target is not None
        assert set(spec.ranges) <= set(params)
        lo, hi = spec.ranges["target.centre_x_mm"]
        assert lo <= abs(params["target.centre_x_mm"]) <= hi
        assert phantom.target.centre_x_m == pytest.approx(params["target.centre_x_mm"] * 1e-3)
        sides.add(np.sign(params["target.centre_x_mm"]))
        assert draw_phantom(spec, seed) == (phantom, params)  # seeded
    assert sides == {-1.0, 1.0}


def test_either_side_is_refused_for_an_unranged_or_integer_key_and_changes_no_other_spec():
    d = shipped()
    bad = copy.deepcopy(d)
    bad["phantom"]["either_side"] = ["target.semi_axis_z_mm_typo"]
    with pytest.raises(ValueError, match="phantom.either_side.target.semi_axis_z_mm_typo"):
        campaign_spec_from_dict(bad, SPEC_FILE.parent)
    bad["phantom"]["either_side"] = "target.centre_x_mm"
    with pytest.raises(ValueError, match="phantom.either_side: expected an array"):
        campaign_spec_from_dict(bad, SPEC_FILE.parent)
    bad["phantom"]["either_side"] = ["ribs.count"]
    bad["phantom"]["ranges"]["ribs.count"] = [4, 5]
    with pytest.raises(ValueError, match="phantom.either_side.ribs.count: an integer range"):
        campaign_spec_from_dict(bad, SPEC_FILE.parent)
    plain = copy.deepcopy(d)
    del plain["phantom"]["either_side"]
    a, b = campaign_spec_from_dict(plain, SPEC_FILE.parent), load_campaign_spec(SPEC_FILE)
    pa, pb = draw_phantom(a, 3)[1], draw_phantom(b, 3)[1]
    assert {k: abs(v) for k, v in pa.items()} == {k: abs(v) for k, v in pb.items()}  # the sign, nothing else


def test_eval_session_refuses_a_spec_that_draws_nothing_or_is_not_a_session(tmp_path):
    from sim_backend.eval.session_eval import _random_phantoms

    path = tmp_path / "none.toml"
    path.write_text('format = "rus-campaign-1"\nkind = "session"\ntrials = 1\nmaster_seed = 0\n[phantom]\nbase = "C"\n')
    with pytest.raises(ValueError, match="--phantoms: .* draws nothing"):
        _random_phantoms(path, [0])
    reg = REPO / "sim_backend" / "campaign" / "specs" / "registration_random.toml"
    with pytest.raises(ValueError, match="--phantoms: .* 'registration' campaign"):
        _random_phantoms(reg, [0])
    phantoms, params = _random_phantoms(SPEC_FILE, [5, 6])
    assert [p.target.centre_x_m for p in phantoms] == pytest.approx(
        [params[0]["target.centre_x_mm"] * 1e-3, params[1]["target.centre_x_mm"] * 1e-3]
    )
    json.dumps(params)  # plain numbers: they go into the JSON report


def test_a_shallow_drawn_target_is_found_by_the_second_search_where_the_session_band_shows_none():
    from rus_service.perception.ultrasound import classify_frame_view
    from rus_service.procedure import US_SHALLOW_TARGET_BAND_M, US_TARGET_BAND_M
    from rus_service.template_bundle import TARGET_MIN_HEIGHT_M
    from sim_backend.cell.bmode import BModeSimulator, probe_pose_on_surface
    from sim_backend.cell.phantom import Phantom

    spec = draw_phantom(load_campaign_spec(SPEC_FILE), 6)[0]  # 15.4 mm deep, 5.8 mm half-thick, left ribs
    phantom = Phantom(spec, seed=0)
    sim = BModeSimulator(phantom, seed=0)
    kw = dict(target_band_m=US_TARGET_BAND_M, min_target_height_m=TARGET_MIN_HEIGHT_M, reject_band_top=True)
    for k, y in enumerate((0.004,)):  # the window over the target's middle, probe pressed 3 mm
        T = probe_pose_on_surface(phantom, spec.target.centre_x_m, y, aperture_dir_xy=(1.0, 0.0), indent_m=3e-3)
        image, truth = sim.render_with_truth(T, True, frame_index=k)
        assert not classify_frame_view(image, 0.067e-3, **kw).target.found
        fv = classify_frame_view(image, 0.067e-3, shallow_band_m=US_SHALLOW_TARGET_BAND_M, **kw)
        visible = truth.target_visible & ~fv.unseen_columns[None, :]
        iou = (fv.target.mask & visible).sum() / (fv.target.mask | visible).sum()
        assert fv.view.value == "target" and iou > 0.9


def test_the_template_sweep_covers_a_target_beyond_c_y_range():
    from sim_backend.cell.phantom import phantom_spec_from_dict, preset_path
    from sim_backend.phantom_template import SWEEP_Y_M, build_template_bundle

    with open(preset_path("C"), "rb") as f:
        d = tomllib.load(f)
    d["target"]["centre_y_mm"] = 60.0  # to 95 mm: past the 80 mm that covers C's target
    bundle = build_template_bundle(phantom_spec_from_dict(d), frame_step_m=0.010)
    assert bundle.target_centroids_m[:, 1].max() > SWEEP_Y_M[1] + 0.005


@pytest.mark.slow
def test_sessions_on_drawn_phantoms_reconstruct_the_target_within_5_mm():
    from sim_backend.eval.session_eval import eval_sessions

    r = eval_sessions(trials=2, seed=1, workers=2, fidelity="bench", phantoms=SPEC_FILE)  # seeds 0 and 3: plan refused
    assert r["done"] == 2 and r["failed_trials"] == 0
    assert r["target_hausdorff_mm"]["max"] <= 5.0, r["per_trial"]


def test_the_template_sweep_takes_no_lung_beside_a_rib_shadow_for_the_target():
    """A template frame of phantom C beside a rib: Otsu over the whole band (bone and shadow columns in)
    splits the black shadow from the lung and took the lung for the target (centroids 27 mm deep across the
    sweep, up to 12 mm off the target's axis); the template sweep classifies frames as the session does."""
    from rus_service.perception.ultrasound import DEFAULT_PIXEL_SPACING_M, segment_target
    from rus_service.template_bundle import TARGET_BAND_M, TARGET_MIN_HEIGHT_M
    from sim_backend.cell.bmode import BModeSimulator, probe_pose_on_surface
    from sim_backend.cell.phantom import Phantom
    from sim_backend.phantom_template import template_frame_target

    phantom = Phantom(load_phantom_spec("C"), seed=0)
    T = probe_pose_on_surface(phantom, 0.045, -0.040, aperture_dir_xy=(1.0, 0.0))  # 65 mm from the target's end
    image = BModeSimulator(phantom, seed=0).render(T, True, frame_index=3)
    assert segment_target(image, depth_band_m=TARGET_BAND_M, min_height_m=TARGET_MIN_HEIGHT_M).found  # the lung
    assert not template_frame_target(image, DEFAULT_PIXEL_SPACING_M).found
