"""The `rus` command line. Each command imports what it needs when it runs."""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from rus_service.cli_client import register as register_client
from rus_service.cli_perception import register_perception
from rus_service.config import SIM_TRANSPORTS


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

    _print_json(run_fri_bench(seconds=args.seconds, send_period_ms=args.period_ms, version=args.version,
                              wait=args.wait))
    return 0


# --- rus log ... / rus record -------------------------------------------------------------------------

def cmd_log_info(args) -> int:
    from rus_service.recording.logtools import log_info

    _print_json(log_info(Path(args.file)))
    return 0


def cmd_log_recover(args) -> int:
    from rus_service.recording.logtools import log_recover

    report = log_recover(Path(args.file), Path(args.out))
    _print_json(report)
    return 0


def cmd_record(args) -> int:
    from rus_service.recording.recorder import run_recorder
    from rus_service.recording.writer import RotationPolicy

    report = run_recorder(args.robot, args.connect, Path(args.out), listen=args.listen,
                          flush_period_s=args.flush_period,
                          rotation=RotationPolicy(max_bytes=int(args.max_mb * 2**20),
                                                  max_duration_s=args.max_minutes * 60.0))
    _print_json(report)
    return 0


# --- registration --------------------------------------------------------------------------------------

def cmd_eval_registration(args) -> int:
    if args.mode == "ideal":
        from rus_service.planning.registration_eval import eval_registration

        _print_json({"mode": "ideal", **eval_registration(args.phantom, trials=args.trials, seed=args.seed)})
    else:
        from sim_backend.session_eval import eval_registration_cell

        _print_json(eval_registration_cell(args.phantom, trials=args.trials, seed=args.seed, workers=args.workers))
    return 0


def cmd_eval_session(args) -> int:
    from sim_backend.session_eval import eval_sessions

    _print_json(eval_sessions(trials=args.trials, seed=args.seed, phantom=args.phantom, workers=args.workers))
    return 0


def cmd_bench_registration(args) -> int:
    from rus_service.planning.registration_bench import bench_registration

    _print_json(bench_registration(seed=args.seed))
    return 0


def register_planning(groups: dict) -> None:
    p = groups["eval"].add_parser("registration", help="tactile registration on simulated phantoms at random poses")
    p.add_argument("--json", action="store_true", help="print JSON (the only format)")
    p.add_argument("--phantom", default="C", help="preset or phantom spec TOML file")
    p.add_argument("--trials", type=int, default=4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--mode", choices=("cell", "ideal"), default="cell",
                   help="cell: full tactile scans on the simulated cell with the shipped classifier; "
                        "ideal: sweeps sampled from the ground truth (fast, isolates registration)")
    p.add_argument("--workers", type=int, default=2, help="trials in parallel processes")
    p.set_defaults(func=cmd_eval_registration)
    p = groups["eval"].add_parser("session", help="whole simulated sessions, metrics aggregated (paper beside)")
    p.add_argument("--json", action="store_true", help="print JSON (the only format)")
    p.add_argument("--trials", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--phantom", default="C", help="preset or spec with a target (C)")
    p.add_argument("--workers", type=int, default=2)
    p.set_defaults(func=cmd_eval_session)
    p = groups["bench"].add_parser("registration", help="the project's CPD against rustcpd on the same point sets")
    p.add_argument("--json", action="store_true", help="print JSON (the only format)")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=cmd_bench_registration)


# --- the service ---------------------------------------------------------------------------------------

def cmd_daemon(args) -> int:
    from dataclasses import replace

    from rus_service.config import Config, ConfigError, checked, load_config
    from rus_service.daemon import run_daemon

    if not args.sim and not args.config:
        print("rus daemon: give --config FILE (robot PC) or --sim (simulated cell)", file=sys.stderr)
        return 2
    try:
        config = load_config(args.config) if args.config else Config()
    except ConfigError as exc:
        print(f"rus daemon: config error: {exc}", file=sys.stderr)
        return 2
    if args.listen:
        config = replace(config, bus=replace(config.bus, listen=tuple(args.listen)))
    if args.robot:
        config = replace(config, bus=replace(config.bus, robot=args.robot))
    if args.phantom:
        config = replace(config, sim=replace(config.sim, phantom=args.phantom))
    if args.transport:
        try:
            config = checked(replace(config, sim=replace(config.sim, transport=args.transport)))
        except ConfigError as exc:
            print(f"rus daemon: config error: {exc}", file=sys.stderr)
            return 2
    if args.rt_busy_poll:
        if not args.sim or config.sim.transport != "wire":
            print("rus daemon: --rt-busy-poll is for a simulation over the wire (--sim, [sim] transport = \"wire\")",
                  file=sys.stderr)
            return 2
        config = replace(config, sim=replace(config.sim, rt_busy_poll=True))
    out = Path(args.out or config.recording.out_dir)
    return run_daemon(config, out, sim=args.sim)


def cmd_demo(args) -> int:
    from rus_service.demo import run_demo

    if args.rt_busy_poll and args.transport != "wire":
        print("rus demo: --rt-busy-poll needs --transport wire", file=sys.stderr)
        return 2
    busy_poll = args.rt_busy_poll
    if busy_poll is None:           # the default: spin where the real-time process can have a CPU of its own
        busy_poll = args.transport == "wire" and len(os.sched_getaffinity(0)) >= 2
    return run_demo(Path(args.out), seed=args.seed, transport=args.transport, rt_busy_poll=busy_poll)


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
    register_log(groups)
    register_planning(groups)
    p = sub.add_parser("demo", help="the main job: a whole simulated scan session through the daemon and the client")
    p.add_argument("--out", required=True, help="output folder: report, figures, MCAP log")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--transport", choices=SIM_TRANSPORTS, default="wire",
                   help="wire (default): the real-time process with the real FRI and Net F/T drivers against the "
                        "cell's emulators; inprocess: the control core in the daemon (about 2.5x faster)")
    p.add_argument("--rt-busy-poll", action=argparse.BooleanOptionalAction, default=None,
                   help="wire: [sim] rt_busy_poll, the real-time process spins on its socket (default: on when "
                        "this process may use two CPUs or more)")
    p.set_defaults(func=cmd_demo)
    register_client(sub)
    register_perception(groups)
    p = sub.add_parser("daemon", help="the long-running service (Zenoh RPC, state, logs, scan sessions)")
    p.add_argument("--config", help="daemon TOML config (robot PC)")
    p.add_argument("--sim", action="store_true", help="run against the simulated cell")
    p.add_argument("--out", help="sessions, reports and MCAP logs (default: [recording] out_dir)")
    p.add_argument("--listen", nargs="*", help="Zenoh listen endpoints (override the config)")
    p.add_argument("--robot", help="robot name (override the config)")
    p.add_argument("--phantom", help="simulation: phantom preset or spec (override the config)")
    p.add_argument("--transport", choices=SIM_TRANSPORTS, help="simulation: [sim] transport (override the config)")
    p.add_argument("--rt-busy-poll", action="store_true",
                   help="simulation over the wire: the real-time process spins on its socket ([sim] rt_busy_poll)")
    p.set_defaults(func=cmd_daemon)
    p = sub.add_parser("record", help="record a robot's Zenoh streams to MCAP (runs until SIGTERM)")
    p.add_argument("--robot", required=True)
    p.add_argument("--connect", nargs="*", default=[], help="Zenoh endpoints, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--listen", nargs="*", default=[])
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--flush-period", type=float, default=0.5, help="s between chunk flushes (<= 1)")
    p.add_argument("--max-mb", type=float, default=512.0, help="rotate files at this size")
    p.add_argument("--max-minutes", type=float, default=60.0, help="rotate files after this duration")
    p.set_defaults(func=cmd_record)
    return parser


def register_log(groups: dict) -> None:
    p = groups["log"].add_parser("info", help="channels, counts and time range of an MCAP file")
    p.add_argument("file")
    p.add_argument("--json", action="store_true", help="print JSON (the only format)")
    p.set_defaults(func=cmd_log_info)
    p = groups["log"].add_parser("recover", help="rewrite a truncated MCAP file into a valid indexed one")
    p.add_argument("file")
    p.add_argument("out")
    p.set_defaults(func=cmd_log_recover)


def cmd_bench_control(args) -> int:
    from rus_service.control.bench import run_control_bench

    _print_json(run_control_bench(args.seconds, args.reference_seconds, not args.no_load, args.schedule))
    return 0


def register_bench(groups: dict) -> None:
    p = groups["bench"].add_parser("control", help="the control process against the FRI emulator, real time, "
                                                   "under CPU load, with a reference loop in the same command")
    p.add_argument("--json", action="store_true", help="print JSON (the only format)")
    p.add_argument("--seconds", type=float, default=30.0)
    p.add_argument("--reference-seconds", type=float, default=None)
    p.add_argument("--no-load", action="store_true", help="without the CPU-loading process")
    p.add_argument("--schedule", default="shared", choices=("shared", "isolated"),   # control.bench.SCHEDULES
                   help="shared: the loop SCHED_FIFO on the last CPU, sleeping between cycles; isolated: the loop "
                        "alone on the last CPU, busy-polling, everything else on the other CPUs (an isolated core)")
    p.set_defaults(func=cmd_bench_control)
    p = groups["bench"].add_parser("fri", help="FRI client against the emulator on loopback, real-time")
    p.add_argument("--json", action="store_true", help="print JSON (the only format)")
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--period-ms", type=int, default=1, choices=(1, 2, 5, 10))
    p.add_argument("--version", default="2.7", choices=("1.11", "1.14", "1.15", "1.16", "2.5", "2.7"))
    p.add_argument("--wait", default="busy", choices=("busy", "sleep"),
                   help="busy: the client spins on its socket (one CPU at 100 %%); sleep: it sleeps in poll()")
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
    """Run one command. Bad input (a missing or malformed file, an out-of-range value) ends with exit
    status 2 and a one-line message; a run that fails (a bench whose emulator never got going, a device
    that does not answer) with 1. Anything else is a bug and keeps its traceback."""
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (RuntimeError, ConnectionError, TimeoutError) as exc:
        print(f"rus: failed: {exc}", file=sys.stderr)
        return 1
    except (ValueError, OSError) as exc:
        print(f"rus: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
