"""`rus eval bone --json`: the seed paper's Table I on held-out simulated phantoms, network vs baseline.

Held-out phantoms: the presets A (7 mm over the ribs), B (10 mm) and stiff, each with cell seeds from
`EVAL_SEEDS` (sim_backend/cell/phantom_random.py) that no training line ever uses, so the surface
waves, stiffness fields, F/T noise and line positions are unseen. 10 lines per phantom, each a
100 mm dynamic sweep at the paper's 3 N and 4.86 mm/s across the ribs at a random lateral x and a
random start. Per phantom, for the network (shipped weights unless given) and the hysteresis
baseline: accuracy (%, the paper's: predicted bone samples inside the labelled bone region, mean
over lines), accuracy_std (%, across lines), centroid_shift_mm (mean over matched bone sections).
`inference_ms_p50` is the median single-window inference time (one thread).

Output: {"A": {...}, "B": {...}, "stiff": {...}, "baseline": {"A": {...}, ...},
"inference_ms_p50": ..., "targets": {...}, "targets_met": bool} (the per-phantom dicts also carry
bone_recall, n_lines, n_sections, missed_sections). With `phantom_file`, the single phantom of
that spec (key: its name) replaces the presets.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from rus_service.perception.bone_baseline import HysteresisBaseline
from rus_service.perception.bone_metrics import evaluate_lines
from rus_service.perception.bone_net import BoneClassifier, bench_inference
from sim_backend.training.training_data import (
    LINE_LENGTH_M,
    LabelledLine,
    LineJob,
    load_lines,
    save_lines,
    simulate_lines,
)

EVAL_PHANTOMS = ("A", "B", "stiff")
LINES_PER_PHANTOM = 10
# Issue 5's targets: accuracy %, centroid shift mm (None: no target).
TARGETS = {"A": (95.0, 1.0), "B": (95.0, 1.0), "stiff": (88.0, None)}


def eval_jobs(
    phantom,
    phantom_index: int,
    n_lines: int = LINES_PER_PHANTOM,
    length_m: float = LINE_LENGTH_M,
    fidelity=None,
    first_seed: int | None = None,
) -> list[LineJob]:
    """The held-out lines of one phantom (preset name, TOML path or PhantomSpec): cell seeds
    first_seed + i (default EVAL_SEEDS.start + 1000 * phantom_index + i; must stay in EVAL_SEEDS), the
    paper's sweep on a random line; fidelity: the cells' profile (sim_backend/fidelity; None: ideal)."""
    from sim_backend.cell.phantom import PhantomSpec, load_phantom_spec
    from sim_backend.cell.phantom_random import EVAL_SEEDS, check_seed, random_sweep_conditions

    if not 1 <= n_lines <= 1000:
        raise ValueError(f"n_lines: must be in 1..1000, got {n_lines!r}")
    spec = phantom if isinstance(phantom, PhantomSpec) else load_phantom_spec(phantom)
    first = EVAL_SEEDS.start + 1000 * phantom_index if first_seed is None else first_seed
    jobs = []
    for i in range(n_lines):
        seed = check_seed(first + i, "eval")
        jobs.append(
            LineJob(spec, seed, random_sweep_conditions(seed, spec, length_m, randomise_dynamics=False), fidelity)
        )
    return jobs


NOT_PHANTOMS = (
    "baseline",
    "inference_ms_p50",
    "targets",
    "targets_met",
    "trials",
    "failed_trials",
    "trial_failures",
    "phantoms_without_lines",
    "fidelity",
)


def score_lines(detector, lines: list[LabelledLine]) -> dict:
    """evaluate_lines of a detector (anything with classify_depth) over the completed lines."""
    done = [line for line in lines if line.outcome == "done"]
    if not done:
        raise ValueError("lines: no completed sweep to score")
    preds = [detector.classify_depth(line.depth_m).is_bone for line in done]
    result = evaluate_lines(preds, [line.is_bone for line in done], done[0].spacing_m)
    result["failed_lines"] = len(lines) - len(done)
    return result


def targets_met(result: dict) -> bool:
    """Issue 5's targets on A, B, stiff: accuracy, centroid shift, and the network ahead of the baseline."""
    for name, (min_acc, max_shift) in TARGETS.items():
        if name not in result:
            return False
        net, base = result[name], result["baseline"][name]
        if net["accuracy"] < min_acc or net["accuracy"] <= base["accuracy"]:
            return False
        if max_shift is not None and not net["centroid_shift_mm"] <= max_shift:
            return False
    return True


def evaluate_bone(
    classifier: BoneClassifier,
    phantoms: dict[str, list[LabelledLine]],
    baseline: HysteresisBaseline | None = None,
    bench_n: int = 200,
) -> dict:
    """The `rus eval bone` result for already simulated lines {phantom name: lines}."""
    baseline = baseline or HysteresisBaseline(prep=classifier.prep)
    result: dict = {}
    base: dict = {}
    empty = []
    for name, lines in phantoms.items():
        if not any(line.outcome == "done" for line in lines):
            empty.append(name)  # every sweep of it failed: nothing to score
            continue
        result[name] = score_lines(classifier, lines)
        base[name] = score_lines(baseline, lines)
    result["baseline"] = base
    all_lines = [line for lines in phantoms.values() for line in lines]
    result["trials"] = len(all_lines)
    result["failed_trials"] = sum(line.outcome != "done" for line in all_lines)
    result["phantoms_without_lines"] = empty
    result["inference_ms_p50"] = bench_inference(bench_n, classifier)["inference_ms_p50"]
    if set(EVAL_PHANTOMS) <= set(phantoms):
        result["targets"] = {k: {"min_accuracy": a, "max_centroid_shift_mm": s} for k, (a, s) in TARGETS.items()}
        result["targets_met"] = targets_met(result)
    return result


def simulate_eval_lines(
    phantom_file: str | Path | None = None,
    n_lines: int = LINES_PER_PHANTOM,
    workers: int = 2,
    failures: list | None = None,
    fidelity=None,
) -> dict[str, list[LabelledLine]]:
    """Simulate the held-out lines: of A, B, stiff, or of the single phantom in phantom_file. A line whose
    simulation raises goes into `failures` (simulate_lines) when given; fidelity: the cells' profile
    (None: ideal)."""
    if phantom_file is not None:
        from sim_backend.cell.phantom import load_phantom_spec

        path = Path(phantom_file)
        if not path.is_file():
            raise ValueError(f"phantom_file: {path} is not a file")
        spec = load_phantom_spec(path)
        named = {spec.name: eval_jobs(spec, len(EVAL_PHANTOMS), n_lines, fidelity=fidelity)}
    else:
        named = {name: eval_jobs(name, k, n_lines, fidelity=fidelity) for k, name in enumerate(EVAL_PHANTOMS)}
    jobs = [j for js in named.values() for j in js]
    lines = simulate_lines(jobs, workers, failures=failures)
    out, k = {}, 0
    for name, js in named.items():
        out[name] = lines[k : k + len(js)]
        k += len(js)
    return out


def save_eval_lines(path: str | Path, phantoms: dict[str, list[LabelledLine]], fidelity=None) -> None:
    """Cache simulated held-out lines {phantom name: lines} of the cells of profile `fidelity` (None: ideal) to an
    .npz (see training_data.save_lines); the profile's digest goes with them."""
    from sim_backend.fidelity.profile import load_profile

    lines = [line for ls in phantoms.values() for line in ls]
    meta = {"phantoms": {k: len(v) for k, v in phantoms.items()}, "fidelity_digest": load_profile(fidelity).digest()}
    save_lines(path, lines, np.arange(len(lines)), meta)


def load_eval_lines(path: str | Path, fidelity=None) -> dict[str, list[LabelledLine]]:
    """The cached lines of `save_eval_lines`; ValueError naming lines_cache when they were simulated with another
    profile than `fidelity` (None: ideal; a cache without a digest holds lines of the ideal cell)."""
    from sim_backend.fidelity.profile import load_profile

    lines, _, meta = load_lines(path)
    want, held = load_profile(fidelity).digest(), meta.get("fidelity_digest", load_profile("ideal").digest())
    if held != want:
        raise ValueError(f"lines_cache: {path} holds lines of fidelity {held}, not of the profile asked for ({want})")
    out, k = {}, 0
    for name, n in meta["phantoms"].items():
        out[name] = lines[k : k + n]
        k += n
    return out


def summary_table(result: dict) -> str:
    """Human-readable Table I of a result."""
    rows = [
        f"{'phantom':<10}{'net acc %':>11}{'std':>7}{'shift mm':>10}   {'base acc %':>11}{'std':>7}{'shift mm':>10}"
    ]
    for name, r in result.items():
        if name in NOT_PHANTOMS:
            continue
        b = result["baseline"][name]
        rows.append(
            f"{name:<10}{r['accuracy']:>11.2f}{r['accuracy_std']:>7.2f}{r['centroid_shift_mm']:>10.2f}   "
            f"{b['accuracy']:>11.2f}{b['accuracy_std']:>7.2f}{b['centroid_shift_mm']:>10.2f}"
        )
    rows.append(f"inference p50: {result['inference_ms_p50']:.2f} ms per window")
    if "targets_met" in result:
        rows.append(f"targets met: {result['targets_met']}")
    return "\n".join(rows)
