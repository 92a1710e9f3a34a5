"""The `rus` command line. Each command imports what it needs when it runs."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def _print_json(doc: dict) -> None:
    print(json.dumps(doc, indent=2))


# --- rus sim ... --------------------------------------------------------------------------------------

def cmd_sim_sweep(args) -> int:
    from sim_backend.sweep import run_sim_sweep, summarize_sweep, write_sweep

    cell, record, arrays = run_sim_sweep(args.phantom, seed=args.seed, x_m=args.x_mm * 1e-3,
                                         y_start_m=args.y_start_mm * 1e-3, y_end_m=args.y_end_mm * 1e-3)
    summary = summarize_sweep(record, arrays)
    meta = {"phantom": args.phantom, "seed": args.seed, "force_n": 3.0, "speed_mm_s": 4.86,
            "line_start_phantom_mm": [args.x_mm, args.y_start_mm, 0.0],
            "line_end_phantom_mm": [args.x_mm, args.y_end_mm, 0.0]}
    out = Path(args.out)
    write_sweep(out, cell, arrays, summary, meta)
    _print_json(summary)
    print(f"wrote {out / 'sweep.npz'}, {out / 'sweep.json'}, {out / 'sweep.png'}", file=sys.stderr)
    return 0 if record.outcome == "done" else 1


def cmd_sim_bench(args) -> int:
    from sim_backend.bench import run_sim_bench

    _print_json(run_sim_bench(n_steps=args.steps, n_frames=args.frames))
    return 0


# --- rus bench ... ------------------------------------------------------------------------------------

def cmd_bench_fri(args) -> int:
    from rus_service.hal.fri.bench import run_fri_bench

    _print_json(run_fri_bench(seconds=args.seconds, send_period_ms=args.period_ms, version=args.version))
    return 0


GROUPS = {
    "sim": "the simulated robot cell",
    "bench": "speed benchmarks (JSON)",
    "eval": "evaluations on the simulated cell (JSON)",
    "train": "train models from the simulator",
    "calibrate": "calibrations",
    "log": "MCAP session logs",
}


def build_parser() -> argparse.ArgumentParser:
    """The whole command tree. Each area registers its commands under the shared groups."""
    parser = argparse.ArgumentParser(prog="rus", description="rus-service: tactile-guided robotic intercostal ultrasound")
    sub = parser.add_subparsers(dest="command", required=True)
    groups = {name: sub.add_parser(name, help=text).add_subparsers(dest=f"{name}_command", required=True)
              for name, text in GROUPS.items()}
    register_sim(groups)
    register_bench(groups)
    return parser


def register_bench(groups: dict) -> None:
    p = groups["bench"].add_parser("fri", help="FRI client against the emulator on loopback, real-time")
    p.add_argument("--json", action="store_true", help="print JSON (the only format)")
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--period-ms", type=int, default=1, choices=(1, 2, 5, 10))
    p.add_argument("--version", default="2.7", choices=("1.11", "1.14", "1.15", "1.16", "2.5", "2.7"))
    p.set_defaults(func=cmd_bench_fri)


def register_sim(groups: dict) -> None:
    sim = groups["sim"]
    p = sim.add_parser("sweep", help="one tactile sweep across the ribs (3 N, 4.86 mm/s)")
    p.add_argument("--phantom", default="A", help="preset (A, B, stiff, C) or a phantom spec TOML file")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--x-mm", type=float, default=45.0, help="lateral position of the line (phantom frame)")
    p.add_argument("--y-start-mm", type=float, default=-90.0)
    p.add_argument("--y-end-mm", type=float, default=80.0)
    p.set_defaults(func=cmd_sim_sweep)
    p = sim.add_parser("bench", help="steps/s, B-mode frames/s, peak memory")
    p.add_argument("--json", action="store_true", help="print JSON (the only format)")
    p.add_argument("--steps", type=int, default=20000)
    p.add_argument("--frames", type=int, default=60)
    p.set_defaults(func=cmd_sim_bench)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
