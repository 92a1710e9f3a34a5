"""Randomised phantoms, simulated training lines and the training recipe (short lines, tiny sets)."""

import numpy as np
import pytest

from rus_service.perception.tactile_signal import BONE, ENTRANCE, EXIT, GAP, IGNORE_LABEL, TactilePreprocessing
from sim_backend.cell.phantom import phantom_spec_from_dict
from sim_backend.cell.phantom_random import (
    EVAL_SEEDS,
    TRAIN_SEEDS,
    check_seed,
    random_phantom_dict,
    random_sweep_conditions,
)
from sim_backend.training.bone_training import TrainingRecipe, random_crops, training_arrays
from sim_backend.training.training_data import (
    LabelledLine,
    TrainingSet,
    generate_training_set,
    load_training_set,
    save_training_set,
    training_jobs,
    windows_from_lines,
)

PREP = TactilePreprocessing()


def test_random_phantoms_are_valid_deterministic_and_span_the_ranges():
    dicts = [random_phantom_dict(s) for s in range(150)]
    assert random_phantom_dict(7) == dicts[7]
    specs = [phantom_spec_from_dict(d) for d in dicts]
    over_bone = np.array([s.tissue_over_bone_m for s in specs])
    e0 = np.array([s.tissue.e0_pa for s in specs])
    waves = np.array([s.surface_wave_amplitude_m for s in specs])
    assert 5e-3 <= over_bone.min() < 6e-3 and 15e-3 < over_bone.max() <= 16e-3
    assert e0.min() < 2e4 and e0.max() > 8e5  # gelatin to the stiff elastomer
    assert waves.min() < 0.3e-3 and waves.max() > 3e-3
    assert len({s.rib_count for s in specs}) == 3


def test_seed_split_is_disjoint_and_enforced():
    assert set(TRAIN_SEEDS).isdisjoint(range(EVAL_SEEDS.start, EVAL_SEEDS.start + 10))
    assert check_seed(5, "train") == 5
    with pytest.raises(ValueError, match="seed"):
        check_seed(EVAL_SEEDS.start, "train")
    with pytest.raises(ValueError, match="seed"):
        check_seed(3, "eval")
    with pytest.raises(ValueError, match="n_lines"):
        training_jobs(0, 0)


def test_sweep_lines_stay_on_the_footprint_clear_of_the_sternum():
    spec = phantom_spec_from_dict(random_phantom_dict(3))
    for seed in range(50):
        c = random_sweep_conditions(seed, spec, 0.1)
        assert spec.sternum_width_m / 2 < abs(c.x_m) < spec.size_x_m / 2
        assert abs(abs(c.y_end_m - c.y_start_m) - 0.1) < 1e-12
        assert max(abs(c.y_start_m), abs(c.y_end_m)) < spec.size_y_m / 2
        assert 3.5e-3 <= c.speed_m_s <= 8e-3 and 2.5 <= c.force_n <= 3.5
    paper = random_sweep_conditions(1, spec, 0.1, randomise_dynamics=False)
    assert (paper.speed_m_s, paper.force_n, paper.tracking_noise_m) == (4.86e-3, 3.0, 0.0)


@pytest.fixture(scope="module")
def tiny_set():
    """Two simulated 40 mm training lines, in two worker processes."""
    return generate_training_set(0, 2, workers=2, length_m=0.04)


def test_training_lines_are_labelled_sweeps_identical_for_any_worker_count(tiny_set):
    assert tiny_set.meta["completed_lines"] == 2
    for line in tiny_set.lines:
        assert line.outcome == "done"
        assert 140 <= line.depth_m.size <= 165  # 40 mm at 0.25 mm
        assert line.is_bone.dtype == bool and line.is_bone.shape == line.depth_m.shape
        assert 0 < np.ptp(line.depth_m) < 0.02
    serial = generate_training_set(0, 1, workers=1, length_m=0.04)
    np.testing.assert_array_equal(serial.lines[0].depth_m, tiny_set.lines[0].depth_m)
    np.testing.assert_array_equal(serial.lines[0].is_bone, tiny_set.lines[0].is_bone)


def test_cache_round_trip_and_windows(tiny_set, tmp_path):
    path = tmp_path / "lines.npz"
    save_training_set(tiny_set, path)
    back = load_training_set(path)
    assert back.meta["seed"] == 0 and list(back.line_seeds) == list(tiny_set.line_seeds)
    for a, b in zip(back.lines, tiny_set.lines):
        np.testing.assert_array_equal(a.depth_m, b.depth_m)
    windows, labels, owner = windows_from_lines(back.lines, PREP)
    assert windows.shape == labels.shape == (2, PREP.window_length) and list(owner) == [0, 1]
    assert set(np.unique(labels)) <= {BONE, GAP, ENTRANCE, EXIT, IGNORE_LABEL}
    assert (labels == IGNORE_LABEL).sum() > 0  # 40 mm lines are shorter than a window


def test_random_crops_are_seeded_and_labelled_like_their_line():
    rng = np.random.default_rng(0)
    is_bone = (np.arange(400) // 60) % 2 == 1
    line = LabelledLine(rng.normal(0, 1e-4, 400), is_bone, "done", PREP.spacing_m)
    a_x, a_y = random_crops([line], 5, seed=1, prep=PREP)
    b_x, b_y = random_crops([line], 5, seed=1, prep=PREP)
    c_x, _ = random_crops([line], 5, seed=2, prep=PREP)
    np.testing.assert_array_equal(a_x, b_x)
    assert not np.array_equal(a_x, c_x)
    assert a_x.shape == (5, PREP.window_length)
    for y in a_y:
        valid = y[y != IGNORE_LABEL]
        assert valid.size >= PREP.window_length // 2
    x, y = training_arrays(TrainingSet([line], np.array([0]), {}), TrainingRecipe(crops_per_line=3), PREP)
    assert len(x) == len(y) == 1 + 3


def test_recipe_rejects_bad_values():
    with pytest.raises(ValueError, match="epochs"):
        TrainingRecipe(epochs=0)
    with pytest.raises(ValueError, match="crops_per_line"):
        TrainingRecipe(crops_per_line=-1)


def test_train_bone_is_bit_reproducible_from_the_same_data(tiny_set, tmp_path):
    from rus_service.perception.bone_net import BoneClassifier
    from sim_backend.training.bone_training import compare_weights, train_bone, weights_sha256

    cache = tmp_path / "lines.npz"
    save_training_set(tiny_set, cache)
    recipe = TrainingRecipe(seed=0, n_lines=2, crops_per_line=2, epochs=1, fidelity="ideal")
    a = train_bone(recipe, tmp_path / "a.pt", data_cache=cache)
    b = train_bone(recipe, tmp_path / "b.pt", data_cache=cache)
    assert a["weights_sha256"] == b["weights_sha256"] and a["data_sha256"] == b["data_sha256"]
    assert compare_weights(tmp_path / "a.pt", tmp_path / "b.pt") == {"identical": True, "max_abs_diff": 0.0}
    loaded = BoneClassifier.load(tmp_path / "a.pt")
    assert loaded.metadata["recipe"]["n_lines"] == 2
    assert weights_sha256(loaded) == a["weights_sha256"]
    assert a["n_windows"] == 2  # 40 mm lines are too short for crops (half a window)
    with pytest.raises(ValueError, match="data_cache"):
        train_bone(TrainingRecipe(seed=1, n_lines=2, epochs=1, fidelity="ideal"), tmp_path / "c.pt", data_cache=cache)
    with pytest.raises(ValueError, match="data_cache"):  # lines of the ideal cell are no bench training set
        train_bone(TrainingRecipe(seed=0, n_lines=2, epochs=1, fidelity="bench"), tmp_path / "d.pt", data_cache=cache)
