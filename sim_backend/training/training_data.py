"""Labelled tactile sweeps from the simulated cell: the training set of the bone classifier.

Every line is one full dynamic sweep (`sim_backend.cell.sweep.run_sim_sweep`: approach, constant-force
sweep, lift, in lock-step through the real control path) across the ribs, at a random lateral x and
a random start (sim_backend/cell/phantom_random.py). The tracked tool-tip positions (base frame) are
resampled by arc length (`resample_sweep`), the drawn tracking noise is added to the resampled
indentation, the ground truth "bone below the tip" is read from the phantom at the resampled tip
positions, and the signal is cut into the network's windows with the four-class labels.

A training line `i` of data set seed `S` uses line seed `S * LINES_PER_DATASET_SEED + i` (in
`TRAIN_SEEDS`) for everything random about it: the phantom spec, the cell (surface waves, stiffness
field, F/T noise), the sweep conditions and, trained for a fidelity profile, the line's error sources
between the ideal cell and that profile (sim_backend/training/fidelity_random.py). Lines are simulated in parallel worker processes
(multiprocessing, spawn); each depends only on its own seed, so the data set is identical for any
worker count.

Cache: `save_lines` / `load_lines` (and the TrainingSet wrappers) write an .npz with the
per-line resampled signals concatenated (`depth_m`, `is_bone`, `line_offsets`, `line_outcomes`),
`line_seeds` and a JSON `meta`; windows are cut from the lines when needed (`windows_from_lines`).
"""

from __future__ import annotations

import json
import multiprocessing
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rus_service.perception.tactile_signal import TactilePreprocessing, four_class_labels, resample_sweep, sweep_windows
from sim_backend.eval.trials import Guarded, is_failed

LINES_PER_DATASET_SEED = 1000
LINE_LENGTH_M = 0.100


@dataclass(frozen=True)
class LineJob:
    """One sweep to simulate: phantom (preset name, TOML path or PhantomSpec), cell seed, conditions, and the
    cell's fidelity profile (sim_backend/fidelity; None: ideal)."""

    phantom: object
    cell_seed: int
    conditions: object  # sim_backend.cell.phantom_random.SweepConditions
    fidelity: object = None


@dataclass(frozen=True)
class LabelledLine:
    """A simulated sweep resampled by arc length: depth_m (M,) raw indentation along the tool axis
    (m, relative to the first sample), is_bone (M,) ground truth below the tip, outcome of the sweep
    ("done" or the failure; then the arrays are empty), spacing_m of the samples."""

    depth_m: np.ndarray
    is_bone: np.ndarray
    outcome: str
    spacing_m: float


def simulate_line(job: LineJob, spacing_m: float = TactilePreprocessing().spacing_m) -> LabelledLine:
    """Run one sweep on the simulated cell and resample it (see the module docstring)."""
    from sim_backend.cell.sweep import run_sim_sweep

    c = job.conditions
    cell, record, arrays = run_sim_sweep(
        job.phantom,
        seed=job.cell_seed,
        x_m=c.x_m,
        y_start_m=c.y_start_m,
        y_end_m=c.y_end_m,
        force_n=c.force_n,
        speed_m_s=c.speed_m_s,
        fidelity=job.fidelity,
    )
    if record.outcome != "done" or len(arrays["t_s"]) < 2:
        return LabelledLine(np.zeros(0), np.zeros(0, dtype=bool), record.outcome or "empty", spacing_m)
    sweep = resample_sweep(arrays["p_base_tool_m"], arrays["axis_base_tool"], arrays["t_s"], spacing_m=spacing_m)
    p_phantom = cell.phantom.to_phantom(sweep.p_tip)
    is_bone = np.asarray(cell.phantom.is_bone(p_phantom[:, 0], p_phantom[:, 1]), dtype=bool)
    depth = sweep.depth_m
    if c.tracking_noise_m > 0:
        # on the resampled indentation: white noise on the raw 1 kHz positions would add zig-zag arc
        # length and stretch the signal (20 um of noise stretches it by half)
        depth = depth + np.random.default_rng([job.cell_seed, 7003]).normal(0.0, c.tracking_noise_m, depth.shape)
    return LabelledLine(depth, is_bone, "done", spacing_m)


def _simulate_job(args) -> LabelledLine:
    return simulate_line(*args)


def _job_cell_seed(args) -> int:
    return args[0].cell_seed


def simulate_lines(
    jobs: list[LineJob],
    workers: int = 2,
    spacing_m: float = TactilePreprocessing().spacing_m,
    failures: list | None = None,
) -> list[LabelledLine]:
    """simulate_line over jobs, in `workers` spawned processes (1: in this process); results in job order.
    With a `failures` list, a line whose simulation raises is recorded there (sim_backend.eval.trials: its
    cell seed, reason, traceback) and kept as an empty line with outcome "error: <reason>"."""
    if workers < 1:
        raise ValueError(f"workers: must be >= 1, got {workers!r}")
    fn = _simulate_job if failures is None else Guarded(_simulate_job, _job_cell_seed)
    args = [(j, spacing_m) for j in jobs]
    if workers == 1 or len(jobs) <= 1:
        out = [fn(a) for a in args]
    else:
        with multiprocessing.get_context("spawn").Pool(min(workers, len(jobs))) as pool:
            out = pool.map(fn, args, chunksize=1)
    for k, line in enumerate(out):
        if is_failed(line):
            failures.append(line["failed"])
            out[k] = LabelledLine(np.zeros(0), np.zeros(0, dtype=bool), f"error: {line['failed']['reason']}", spacing_m)
    return out


def training_jobs(seed: int, n_lines: int, length_m: float = LINE_LENGTH_M, fidelity=None) -> list[LineJob]:
    """The jobs of training data set `seed`: one randomised phantom and randomised sweep per line, and (with a
    fidelity profile: name, file or profile; None: ideal) the line's error sources drawn between the ideal cell
    and that profile (sim_backend/training/fidelity_random.py)."""
    from sim_backend.cell.phantom_random import check_seed, random_phantom_spec, random_sweep_conditions
    from sim_backend.training.fidelity_random import randomised_profile

    if not 1 <= n_lines <= LINES_PER_DATASET_SEED:
        raise ValueError(f"n_lines: must be in 1..{LINES_PER_DATASET_SEED}, got {n_lines!r}")
    jobs = []
    for i in range(n_lines):
        line_seed = check_seed(int(seed) * LINES_PER_DATASET_SEED + i, "train")
        spec = random_phantom_spec(line_seed)
        profile = randomised_profile(fidelity, line_seed)
        jobs.append(LineJob(spec, line_seed, random_sweep_conditions(line_seed, spec, length_m), profile))
    return jobs


@dataclass(frozen=True)
class TrainingSet:
    lines: list[LabelledLine]  # the resampled lines in job order (failed ones have empty arrays)
    line_seeds: np.ndarray  # (n_lines,) cell seed of each line
    meta: dict


def windows_from_lines(
    lines: list[LabelledLine], prep: TactilePreprocessing
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(windows (K, L) float32 m, labels (K, L) int8, window_line (K,)) of every completed line."""
    xs, ys, owner = [], [], []
    for k, line in enumerate(lines):
        if line.outcome != "done" or line.depth_m.size < 2:
            continue
        labels = four_class_labels(line.is_bone, prep.spacing_m, prep.transition_half_width_m)
        w, _, lab = sweep_windows(line.depth_m, prep, labels)
        xs.append(w.astype(np.float32))
        ys.append(lab.astype(np.int8))
        owner.append(np.full(len(w), k))
    if not xs:
        raise ValueError("lines: no completed sweep to cut windows from")
    return np.concatenate(xs), np.concatenate(ys), np.concatenate(owner)


def generate_training_set(
    seed: int,
    n_lines: int,
    workers: int = 2,
    length_m: float = LINE_LENGTH_M,
    prep: TactilePreprocessing = TactilePreprocessing(),
    fidelity=None,
) -> TrainingSet:
    """Simulate and label data set `seed` (n_lines randomised sweeps of length_m, m; their error sources
    randomised over the `fidelity` profile's ranges, None: the ideal cell)."""
    from sim_backend.fidelity.profile import load_profile

    profile = load_profile(fidelity)
    jobs = training_jobs(seed, n_lines, length_m, profile)
    lines = simulate_lines(jobs, workers, prep.spacing_m)
    outcomes = [line.outcome for line in lines]
    meta = {
        "seed": int(seed),
        "n_lines": int(n_lines),
        "length_m": float(length_m),
        "completed_lines": int(sum(o == "done" for o in outcomes)),
        "failed": {str(j.cell_seed): o for j, o in zip(jobs, outcomes) if o != "done"},
        "spacing_m": prep.spacing_m,
        "fidelity": profile.name,
        "fidelity_digest": profile.digest(),
    }
    return TrainingSet(lines, np.array([j.cell_seed for j in jobs]), meta)


def save_lines(path: str | Path, lines: list[LabelledLine], line_seeds, meta: dict) -> None:
    """Cache labelled lines (and their seeds and a JSON-able meta) to an .npz."""
    offsets = np.cumsum([0] + [line.depth_m.size for line in lines])
    spacings = {line.spacing_m for line in lines}
    if len(spacings) > 1:
        raise ValueError("lines: must share one spacing_m")
    np.savez_compressed(
        Path(path),
        depth_m=np.concatenate([line.depth_m for line in lines]),
        is_bone=np.concatenate([line.is_bone for line in lines]),
        line_offsets=offsets,
        line_outcomes=np.array([line.outcome for line in lines]),
        line_seeds=np.asarray(line_seeds),
        meta=json.dumps({**meta, "spacing_m": spacings.pop() if spacings else None}),
    )


def load_lines(path: str | Path) -> tuple[list[LabelledLine], np.ndarray, dict]:
    """(lines, line_seeds, meta) from a `save_lines` file."""
    with np.load(Path(path), allow_pickle=False) as z:
        meta = json.loads(str(z["meta"]))
        off = z["line_offsets"]
        lines = [
            LabelledLine(z["depth_m"][a:b].copy(), z["is_bone"][a:b].copy(), str(o), float(meta["spacing_m"]))
            for a, b, o in zip(off[:-1], off[1:], z["line_outcomes"])
        ]
        return lines, z["line_seeds"].copy(), meta


def save_training_set(data: TrainingSet, path: str | Path) -> None:
    save_lines(path, data.lines, data.line_seeds, data.meta)


def load_training_set(path: str | Path) -> TrainingSet:
    return TrainingSet(*load_lines(path))
