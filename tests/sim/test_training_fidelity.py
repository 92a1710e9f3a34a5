"""Training lines randomised over a fidelity profile's ranges (sim_backend/training/fidelity_random.py), and
cached evaluation lines tied to their profile."""

import numpy as np
import pytest

from sim_backend.fidelity.profile import SCHEMA, SOURCE_GROUPS, load_profile
from sim_backend.training.fidelity_random import group_scales, randomised_profile
from sim_backend.training.training_data import training_jobs

IDEAL, BENCH = load_profile("ideal"), load_profile("bench")


def test_the_ideal_profile_randomises_to_itself():
    assert randomised_profile("ideal", 3) is IDEAL
    assert randomised_profile(None, 3) is IDEAL
    assert {j.fidelity.digest() for j in training_jobs(0, 3)} == {IDEAL.digest()}


def test_draws_are_deterministic_per_line_and_differ_between_lines():
    assert randomised_profile("bench", 17).digest() == randomised_profile(BENCH, 17).digest()
    assert len({randomised_profile(BENCH, s).digest() for s in range(20)}) == 20
    jobs = training_jobs(0, 3, fidelity=BENCH)
    assert [j.fidelity.digest() for j in jobs] == [randomised_profile(BENCH, j.cell_seed).digest() for j in jobs]


def test_every_source_lies_between_ideal_and_the_profile_and_is_at_the_profile_on_about_half_the_lines():
    draws = [randomised_profile(BENCH, s) for s in range(200)]
    for key, param in SCHEMA.items():
        lo = np.minimum(IDEAL.entries[key].value, BENCH.entries[key].value)
        hi = np.maximum(IDEAL.entries[key].value, BENCH.entries[key].value)
        for d in draws:
            v = np.asarray(d.entries[key].value)
            assert np.all(lo <= v) and np.all(v <= hi), key
            if param.kind == "count":
                assert all(isinstance(x, int) for x in d.entries[key].value), key
    for group in SOURCE_GROUPS:
        at_profile = np.mean([group_scales(s)[group] == 1.0 for s in range(200)])
        assert 0.35 < at_profile < 0.65, group
    noise = np.array([d.si("ft.noise_std_force")[2] for d in draws])
    between = (noise > IDEAL.si("ft.noise_std_force")[2]) & (noise < BENCH.si("ft.noise_std_force")[2])
    assert between.mean() > 0.3 and (noise == BENCH.si("ft.noise_std_force")[2]).mean() > 0.3


def test_cached_eval_lines_are_refused_for_another_profile(tmp_path):
    from sim_backend.eval.bone_eval import load_eval_lines, save_eval_lines
    from sim_backend.training.training_data import LabelledLine

    line = LabelledLine(np.linspace(0, 1e-3, 50), np.arange(50) > 20, "done", 0.25e-3)
    save_eval_lines(tmp_path / "bench.npz", {"A": [line]}, BENCH)
    back = load_eval_lines(tmp_path / "bench.npz", "bench")
    np.testing.assert_array_equal(back["A"][0].depth_m, line.depth_m)
    with pytest.raises(ValueError, match="^lines_cache:"):
        load_eval_lines(tmp_path / "bench.npz")  # ideal


@pytest.mark.slow
def test_training_for_the_bench_is_bit_reproducible(tmp_path):
    """Same seed, same recipe: the same randomised lines (any worker count) and identical weights."""
    from sim_backend.training.bone_training import TrainingRecipe, compare_weights, train_bone
    from sim_backend.training.training_data import generate_training_set

    serial = generate_training_set(0, 2, workers=1, length_m=0.04, fidelity="bench")
    parallel = generate_training_set(0, 2, workers=2, length_m=0.04, fidelity="bench")
    assert serial.meta["fidelity_digest"] == BENCH.digest()
    for a, b in zip(serial.lines, parallel.lines):
        assert a.outcome == "done"
        np.testing.assert_array_equal(a.depth_m, b.depth_m)
    ideal = generate_training_set(0, 1, workers=1, length_m=0.04)
    assert not np.array_equal(ideal.lines[0].depth_m, serial.lines[0].depth_m)
    recipe = TrainingRecipe(seed=0, n_lines=2, crops_per_line=2, epochs=1, fidelity="bench")
    a = train_bone(recipe, tmp_path / "a.pt")
    b = train_bone(recipe, tmp_path / "b.pt")
    assert a["data_sha256"] == b["data_sha256"] and a["weights_sha256"] == b["weights_sha256"]
    assert compare_weights(tmp_path / "a.pt", tmp_path / "b.pt") == {"identical": True, "max_abs_diff": 0.0}
    assert a["fidelity"] == {"name": "bench", "digest": BENCH.digest()}
