"""Perception commands of the `rus` command line: `train bone`, `eval bone`, `eval template`,
`calibrate temporal`. `register_perception(groups)` adds them to the shared sub-parser groups of
rus_service/cli.py ("train", "eval", "calibrate"); each command imports what it needs when it runs.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from sim_backend.fidelity.profile import add_fidelity_flag, fidelity_of


def _print_json(doc: dict) -> None:
    print(json.dumps(doc, indent=2))


def cmd_train_bone(args) -> int:
    from sim_backend.training.bone_training import TrainingRecipe, train_bone

    recipe = TrainingRecipe(seed=args.seed, n_lines=args.lines, epochs=args.epochs, fidelity=args.fidelity)
    summary = train_bone(
        recipe,
        Path(args.out),
        data_cache=args.data_cache,
        workers=args.workers,
        log=lambda text: print(text, file=sys.stderr),
    )
    _print_json(summary)
    return 0


def cmd_eval_bone(args) -> int:
    from rus_service.perception.bone_net import BoneClassifier
    from rus_service.perception.shipped import load_shipped_classifier
    from sim_backend.eval.bone_eval import (
        evaluate_bone,
        load_eval_lines,
        save_eval_lines,
        simulate_eval_lines,
        summary_table,
    )
    from sim_backend.eval.trials import exit_code

    profile = fidelity_of(args)
    classifier = BoneClassifier.load(args.weights) if args.weights else load_shipped_classifier()
    # the cache holds the presets' lines of one profile (its digest checked)
    cache = Path(args.lines_cache) if args.lines_cache and args.phantom is None else None
    failures: list = []
    if cache is not None and cache.is_file():
        lines = load_eval_lines(cache, profile)
    else:
        lines = simulate_eval_lines(
            args.phantom, n_lines=args.lines, workers=args.workers, failures=failures, fidelity=profile
        )
        if cache is not None and not failures:
            save_eval_lines(cache, lines, profile)
    result = evaluate_bone(classifier, lines)
    result["trial_failures"] = failures
    result["fidelity"] = profile.meta()
    if args.json:
        _print_json(result)
    else:
        print(summary_table(result))
        print(f"fidelity: {profile.name} ({profile.digest()})")
    return exit_code(result)


def cmd_eval_template(args) -> int:
    from sim_backend.eval.template_eval import eval_template

    result = eval_template(args.phantom, seed=args.seed, fidelity=fidelity_of(args))
    _print_json(result)
    return 0 if result["target_met"] else 1


def cmd_calibrate_temporal(args) -> int:
    from sim_backend.eval.temporal_eval import TemporalOffsets, calibrate_temporal, write_temporal_config

    result = calibrate_temporal(seed=args.seed, n_random=args.random)
    if args.write_config:
        write_temporal_config(args.write_config, TemporalOffsets(**result["offsets"]))
        result["config_written"] = str(args.write_config)
    _print_json(result)
    return 0 if result["within_tolerance"] else 1


def register_perception(groups: dict) -> None:
    """Add the perception commands to the shared groups {"train": ..., "eval": ..., "calibrate": ...}
    (argparse sub-parser actions)."""
    p = groups["train"].add_parser("bone", help="simulate the training sweeps, train the bone classifier, save it")
    p.add_argument("--seed", type=int, default=0, help="data set and training seed (0 made the shipped weights)")
    p.add_argument("--out", required=True, help="output weights file (.pt)")
    p.add_argument("--lines", type=int, default=96, help="training sweeps to simulate")
    p.add_argument("--epochs", type=int, default=24)
    p.add_argument("--workers", type=int, default=2, help="simulation processes")
    p.add_argument("--data-cache", default=None, help=".npz of the simulated lines: read if present, else written")
    p.add_argument(
        "--fidelity",
        default="ideal",
        help="profile whose ranges the lines' error sources span, from the ideal cell to it, e.g. bench "
        "(default ideal: no error source randomised, the recipe of the shipped weights)",
    )
    p.set_defaults(func=cmd_train_bone)

    p = groups["eval"].add_parser("bone", help="bone detection on held-out phantoms A, B, stiff: network vs baseline")
    p.add_argument("--json", action="store_true", help="print JSON (default: a table)")
    p.add_argument("--phantom", default=None, help="a phantom spec TOML file instead of the presets")
    p.add_argument("--weights", default=None, help="weights file (default: the shipped weights)")
    p.add_argument("--lines", type=int, default=10, help="held-out lines per phantom")
    p.add_argument("--workers", type=int, default=2, help="simulation processes")
    p.add_argument(
        "--lines-cache",
        default=None,
        help=".npz of the simulated held-out lines: read if present (of the same --fidelity), else written (presets only)",
    )
    add_fidelity_flag(p)
    p.set_defaults(func=cmd_eval_bone)

    p = groups["eval"].add_parser("template", help="automatic bone-surface template from tracked B-mode frames")
    p.add_argument("--json", action="store_true", help="print JSON (the only format)")
    p.add_argument("--phantom", default="C", help="preset or phantom spec TOML file")
    p.add_argument("--seed", type=int, default=0)
    add_fidelity_flag(p)
    p.set_defaults(func=cmd_eval_template)

    p = groups["calibrate"].add_parser(
        "temporal", help="image/force vs tracking offsets on the simulated cell with injected latencies"
    )
    p.add_argument("--json", action="store_true", help="print JSON (the only format)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--random", type=int, default=3, help="random latency pairs besides the paper's 268 / 32 ms")
    p.add_argument("--write-config", default=None, help="write the [temporal] offsets to this TOML file")
    p.set_defaults(func=cmd_calibrate_temporal)
