"""`rus train bone --seed S --out FILE`: simulate the training set, train BoneNet, save the weights.

Recipe (`TrainingRecipe`, stored in the weights' metadata): `n_lines` randomised 100 mm sweeps of
data set `seed` (sim_backend/training/training_data.py: random phantom geometry and stiffness, random sweep
conditions, and each line's error sources drawn between the ideal cell and the `fidelity` profile, e.g.
bench: sim_backend/training/fidelity_random.py; default ideal, no error source randomised), each cut into the network's windows
plus `crops_per_line` random crops (a stretch of the line starting at a random sample, at least
half a window long, windowed like a line of that length: it shows the network bone sections at
other positions in the window and line ends where they really occur), then `epochs` of Adam on
cross-entropy (`train_bone_classifier`, deterministic, one thread).

Reproducibility: the simulation is deterministic per line seed, the crops come from a generator
seeded with the recipe seed and the training is deterministic, so the same seed on this software
stack reproduces the shipped weights bit for bit (`data_sha256` and `weights_sha256` in the metadata
let a re-run prove it; `compare_weights` checks two files).
"""

from __future__ import annotations

import hashlib
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from rus_service.perception.bone_net import BoneClassifier, train_bone_classifier
from rus_service.perception.tactile_signal import TactilePreprocessing, four_class_labels, sweep_windows
from sim_backend.fidelity.profile import load_profile
from sim_backend.training.training_data import (
    LabelledLine,
    TrainingSet,
    generate_training_set,
    load_training_set,
    save_training_set,
    windows_from_lines,
)

# the ideal profile's digest: a data cache written before fidelity profiles holds lines of the ideal cell
IDEAL_DIGEST = load_profile("ideal").digest()


@dataclass(frozen=True)
class TrainingRecipe:
    """How the shipped weights were made (seeds, sizes, optimiser settings)."""

    seed: int = 0
    n_lines: int = 96
    crops_per_line: int = 8
    epochs: int = 24
    batch_size: int = 32
    learning_rate: float = 3e-3
    # the profile whose ranges the lines' error sources span (name or file); "ideal": none randomised, the
    # recipe of the shipped weights
    fidelity: str = "ideal"

    def __post_init__(self) -> None:
        for name in ("n_lines", "epochs", "batch_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}: must be >= 1")
        if self.crops_per_line < 0:
            raise ValueError("crops_per_line: must be >= 0")
        if not self.learning_rate > 0:
            raise ValueError("learning_rate: must be > 0")


def random_crops(
    lines: list[LabelledLine], n_per_line: int, seed: int, prep: TactilePreprocessing
) -> tuple[np.ndarray, np.ndarray]:
    """Windows and labels of `n_per_line` random crops of every completed line (see the module docstring)."""
    rng = np.random.default_rng([int(seed), 7101])
    min_len = prep.window_length // 2
    xs, ys = [], []
    for line in lines:
        m = line.depth_m.size
        if line.outcome != "done" or m < min_len + 1:
            continue
        labels = four_class_labels(line.is_bone, prep.spacing_m, prep.transition_half_width_m)
        for _ in range(n_per_line):
            start = int(rng.integers(0, m - min_len))
            stop = int(rng.integers(start + min_len, m + 1))
            w, _, lab = sweep_windows(line.depth_m[start:stop], prep, labels[start:stop])
            xs.append(w[:1].astype(np.float32))
            ys.append(lab[:1].astype(np.int8))
    if not xs:
        return np.zeros((0, prep.window_length), np.float32), np.zeros((0, prep.window_length), np.int8)
    return np.concatenate(xs), np.concatenate(ys)


def dataset_sha256(data: TrainingSet) -> str:
    """Digest of the simulated lines (depth and labels of every line, in order)."""
    h = hashlib.sha256()
    for line in data.lines:
        h.update(np.ascontiguousarray(line.depth_m, dtype=np.float64).tobytes())
        h.update(np.ascontiguousarray(line.is_bone, dtype=bool).tobytes())
        h.update(line.outcome.encode())
    return h.hexdigest()


def weights_sha256(classifier: BoneClassifier) -> str:
    """Digest of the network parameters (names, shapes and float32 values, in state_dict order)."""
    h = hashlib.sha256()
    for name, tensor in classifier.net.state_dict().items():
        h.update(name.encode())
        h.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def compare_weights(path_a: str | Path, path_b: str | Path) -> dict:
    """{"identical": bool, "max_abs_diff": float} between the parameters of two weight files."""
    a, b = BoneClassifier.load(path_a).net.state_dict(), BoneClassifier.load(path_b).net.state_dict()
    if a.keys() != b.keys():
        return {"identical": False, "max_abs_diff": float("inf")}
    diff = max(float((a[k].float() - b[k].float()).abs().max()) for k in a)
    return {"identical": diff == 0.0, "max_abs_diff": diff}


def training_arrays(
    data: TrainingSet, recipe: TrainingRecipe, prep: TactilePreprocessing
) -> tuple[np.ndarray, np.ndarray]:
    """The full-line windows plus the random crops of a training set."""
    windows, labels, _ = windows_from_lines(data.lines, prep)
    crop_x, crop_y = random_crops(data.lines, recipe.crops_per_line, recipe.seed, prep)
    return np.concatenate([windows, crop_x]), np.concatenate([labels, crop_y])


def train_bone(
    recipe: TrainingRecipe, out: str | Path, data_cache: str | Path | None = None, workers: int = 2, log=None
) -> dict:
    """Generate (or load from data_cache, creating it if missing) the data, train, save to `out`.

    Returns a JSON-able summary (digests, sizes, losses, wall times in s).
    """
    prep = TactilePreprocessing()
    out = Path(out)
    t0 = time.perf_counter()
    cache = Path(data_cache) if data_cache is not None else None
    profile = load_profile(recipe.fidelity)
    if cache is not None and cache.is_file():
        data = load_training_set(cache)
        held = (data.meta.get("seed"), data.meta.get("n_lines"), data.meta.get("fidelity_digest", IDEAL_DIGEST))
        if held != (recipe.seed, recipe.n_lines, profile.digest()):
            raise ValueError(
                f"data_cache: {cache} holds seed {held[0]} / {held[1]} lines / fidelity {held[2]}, "
                f"the recipe asks for seed {recipe.seed} / {recipe.n_lines} / {profile.name} {profile.digest()}"
            )
    else:
        data = generate_training_set(recipe.seed, recipe.n_lines, workers=workers, prep=prep, fidelity=profile)
        if cache is not None:
            save_training_set(data, cache)
    t_data = time.perf_counter() - t0
    if log:
        log(f"data: {data.meta['completed_lines']}/{recipe.n_lines} lines in {t_data:.0f} s")
    x, y = training_arrays(data, recipe, prep)
    classifier, history = train_bone_classifier(
        x,
        y,
        seed=recipe.seed,
        epochs=recipe.epochs,
        batch_size=recipe.batch_size,
        learning_rate=recipe.learning_rate,
        prep=prep,
    )
    t_train = time.perf_counter() - t0 - t_data
    classifier.metadata.update(
        {
            "recipe": asdict(recipe),
            "data_sha256": dataset_sha256(data),
            "fidelity_digest": profile.digest(),
            "completed_lines": data.meta["completed_lines"],
            "final_train_loss": history["train_loss"][-1],
        }
    )
    classifier.metadata["weights_sha256"] = weights_sha256(classifier)
    out.parent.mkdir(parents=True, exist_ok=True)
    classifier.save(out)
    return {
        "out": str(out),
        "n_windows": int(len(x)),
        "data_s": t_data,
        "train_s": t_train,
        "train_loss": history["train_loss"],
        "fidelity": {"name": profile.name, "digest": profile.digest()},
        **{k: classifier.metadata[k] for k in ("data_sha256", "weights_sha256", "completed_lines")},
    }
