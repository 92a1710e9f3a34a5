"""The simulator's commands of the `rus` command line: `rus sim ...`, `rus bench ...`, `rus eval registration|session`,
`rus demo`, and (`cli_perception`) `rus train bone`, `rus eval bone|template`, `rus calibrate temporal`.

Registered as the entry point `rus.commands: sim` (`register(sub, groups)`), so the product's CLI lists them
without importing the simulator; each command imports what it needs when it runs.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from rus_service.cli import add_group
from rus_service.config import SIM_TRANSPORTS
from rus_service.seed_paper import SWEEP_FORCE_N, SWEEP_SPEED_M_S
from sim_backend.cli_perception import register_perception
from sim_backend.fidelity.profile import add_fidelity_flag, fidelity_of

GROUPS = {
    "sim": "the simulated robot cell",
    "bench": "speed benchmarks (JSON)",
    "eval": "evaluations on the simulated cell (JSON)",
    "train": "train models from the simulator",
    "calibrate": "calibrations",
}


def _print_json(doc: dict) -> None:
    print(json.dumps(doc, indent=2))


# --- rus sim ... --------------------------------------------------------------------------------------


def cmd_sim_sweep(args) -> int:
    from sim_backend.cell.sweep import run_sim_sweep, summarize_sweep, write_sweep

    profile = fidelity_of(args)
    cell, record, arrays = run_sim_sweep(
        args.phantom,
        seed=args.seed,
        x_m=args.x_mm * 1e-3,
        y_start_m=args.y_start_mm * 1e-3,
        y_end_m=args.y_end_mm * 1e-3,
        fidelity=profile,
    )
    summary = summarize_sweep(record, arrays)
    meta = {
        "phantom": args.phantom,
        "seed": args.seed,
        "force_n": SWEEP_FORCE_N,
        "speed_mm_s": round(SWEEP_SPEED_M_S * 1e3, 9),
        "line_start_phantom_mm": [args.x_mm, args.y_start_mm, 0.0],
        "line_end_phantom_mm": [args.x_mm, args.y_end_mm, 0.0],
        "fidelity": profile.meta(),
    }
    out = Path(args.out)
    write_sweep(out, cell, arrays, summary, meta)
    _print_json(summary)
    print(f"wrote {out / 'sweep.npz'}, {out / 'sweep.json'}, {out / 'sweep.png'}", file=sys.stderr)
    return 0 if record.outcome == "done" else 1


def cmd_sim_bench(args) -> int:
    from sim_backend.bench.cell_bench import run_sim_bench

    _print_json(run_sim_bench(n_steps=args.steps, n_frames=args.frames))
    return 0


# --- rus bench ... ------------------------------------------------------------------------------------


def cmd_bench_fri(args) -> int:
    from sim_backend.bench.fri_bench import run_fri_bench

    _print_json(
        run_fri_bench(seconds=args.seconds, send_period_ms=args.period_ms, version=args.version, wait=args.wait)
    )
    return 0


def cmd_bench_view(args) -> int:
    from sim_backend.bench.view_bench import run_view_bench

    _print_json(run_view_bench(seconds=args.seconds, transport=args.transport, seed=args.seed, out_dir=args.out))
    return 0


def cmd_bench_control(args) -> int:
    from sim_backend.bench.control_bench import run_control_bench

    _print_json(run_control_bench(args.seconds, args.reference_seconds, not args.no_load, args.schedule))
    return 0


def cmd_bench_plan_check(args) -> int:
    from sim_backend.bench.plan_check_bench import run_plan_check_bench

    _print_json(run_plan_check_bench(seeds=args.seeds, phantom=args.phantom, advice=not args.no_advice))
    return 0


def cmd_bench_session(args) -> int:
    from sim_backend.bench.session_bench import TRANSPORTS, run_session_bench

    transports = TRANSPORTS if args.transport == "both" else (args.transport,)
    _print_json(
        run_session_bench(
            transports,
            seed=args.seed,
            fidelity=args.fidelity,
            baseline_ref=args.baseline_ref,
            repeats=args.repeats,
            pybullet_steps=args.pybullet_steps,
            log=lambda text: print(text, file=sys.stderr),
        )
    )
    return 0


def cmd_bench_soak(args) -> int:
    from sim_backend.bench.soak import run_soak

    doc = run_soak(
        args.sessions,
        lines=args.lines,
        transport=args.transport,
        idle_s=args.idle_s,
        seed=args.seed,
        phantom=args.phantom,
        out_dir=args.out,
        seed_step=args.seed_step,
    )
    _print_json(doc)
    return 0 if doc["summary"]["all_got_report"] else 1


def register_bench(groups: dict) -> None:
    p = groups["bench"].add_parser(
        "soak",
        help="N sessions on one daemon (memory, fds, threads, timing, reports), "
        "then an optional idle soak with a viewer",
    )
    p.add_argument("--json", action="store_true", help="print JSON (the only format)")
    p.add_argument("--sessions", type=int, default=10, help="sessions on the one daemon")
    p.add_argument("--lines", type=int, default=2, help="tactile lines per session (short sessions: 2)")
    p.add_argument(
        "--transport", default="inprocess", choices=("inprocess", "wire"), help="the daemon's session transport"
    )
    p.add_argument("--idle-s", type=float, default=0.0, help="then idle this long with a viewer subscribed, s")
    p.add_argument("--seed", type=int, default=0, help="seed of the first session")
    p.add_argument(
        "--seed-step",
        type=int,
        default=0,
        help="session i runs seed + i * this (default 0: the same session every time)",
    )
    p.add_argument("--phantom", default="C", help="phantom preset")
    p.add_argument("--out", help="the daemon's output folder (default: a new temporary one)")
    p.set_defaults(func=cmd_bench_soak)
    p = groups["bench"].add_parser(
        "control",
        help="the control process against the FRI emulator, real time, "
        "under CPU load, with a reference loop in the same command",
    )
    p.add_argument("--json", action="store_true", help="print JSON (the only format)")
    p.add_argument("--seconds", type=float, default=30.0)
    p.add_argument("--reference-seconds", type=float, default=None)
    p.add_argument("--no-load", action="store_true", help="without the CPU-loading process")
    p.add_argument(
        "--schedule",
        default="shared",
        choices=("shared", "isolated"),  # control.bench.SCHEDULES
        help="shared: the loop SCHED_FIFO on the last CPU, sleeping between cycles; isolated: the loop "
        "alone on the last CPU, busy-polling, everything else on the other CPUs (an isolated core)",
    )
    p.set_defaults(func=cmd_bench_control)
    p = groups["bench"].add_parser("plan-check", help="the motion-plan check's cost per session on seeded placements")
    p.add_argument("--json", action="store_true", help="print JSON (the only format)")
    p.add_argument("--seeds", type=int, default=6, help="placements per kind (the eval's and a wider one)")
    p.add_argument("--phantom", default="C", help="preset or phantom spec TOML file")
    p.add_argument("--no-advice", action="store_true", help="without the placement advice of refused placements")
    p.set_defaults(func=cmd_bench_plan_check)
    p = groups["bench"].add_parser(
        "session",
        help="a whole simulated session's robot time per wall-clock and CPU "
        "second, per stage, beside the bare pybullet step rate",
    )
    p.add_argument("--json", action="store_true", help="print JSON (the only format)")
    p.add_argument(
        "--transport",
        choices=("inprocess", "wire", "both"),
        default="inprocess",  # session_bench
        help="the session's transport (default inprocess; both: one of each)",
    )
    p.add_argument("--seed", type=int, default=0, help="the session's seed (phantom C at its random pose)")
    add_fidelity_flag(p)
    p.add_argument(
        "--baseline-ref",
        default=None,
        help="also run the sessions on this git ref's code (a temporary "
        "worktree), alternately, and report the speed-up",
    )
    p.add_argument("--repeats", type=int, default=1, help="sessions per transport (and per tree)")
    p.add_argument("--pybullet-steps", type=int, default=20000, help="bare physics steps timed for the ceiling")
    p.set_defaults(func=cmd_bench_session)
    p = groups["bench"].add_parser("fri", help="FRI client against the emulator on loopback, real-time")
    p.add_argument("--json", action="store_true", help="print JSON (the only format)")
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--period-ms", type=int, default=1, choices=(1, 2, 5, 10))
    p.add_argument("--version", default="2.7", choices=("1.11", "1.14", "1.15", "1.16", "2.5", "2.7"))
    p.add_argument(
        "--wait",
        default="busy",
        choices=("busy", "sleep"),
        help="busy: the client spins on its socket (one CPU at 100 %%); sleep: it sleeps in poll()",
    )
    p.set_defaults(func=cmd_bench_fri)
    p = groups["bench"].add_parser(
        "view",
        help="the live Foxglove bridge (rus view) against a running simulated "
        "session: rates, publication-to-client latency, bridge CPU",
    )
    p.add_argument("--json", action="store_true", help="print JSON (the only format)")
    p.add_argument("--seconds", type=float, default=None, help="measure this long (default: the whole session)")
    p.add_argument(
        "--transport",
        choices=SIM_TRANSPORTS,
        default="inprocess",
        help="the daemon's simulated transport (default inprocess, the faster)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="keep the daemon's output (log, report) here (default: a temp dir)")
    p.set_defaults(func=cmd_bench_view)


def register_sim(groups: dict) -> None:
    sim = groups["sim"]
    p = sim.add_parser("sweep", help="one tactile sweep across the ribs (3 N, 4.86 mm/s)")
    p.add_argument("--phantom", default="A", help="preset (A, B, stiff, C) or a phantom spec TOML file")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--x-mm", type=float, default=45.0, help="lateral position of the line (phantom frame)")
    p.add_argument("--y-start-mm", type=float, default=-90.0)
    p.add_argument("--y-end-mm", type=float, default=80.0)
    add_fidelity_flag(p)
    p.set_defaults(func=cmd_sim_sweep)
    p = sim.add_parser("bench", help="steps/s, B-mode frames/s, peak memory")
    p.add_argument("--json", action="store_true", help="print JSON (the only format)")
    p.add_argument("--steps", type=int, default=20000)
    p.add_argument("--frames", type=int, default=60)
    p.set_defaults(func=cmd_sim_bench)


# --- registration --------------------------------------------------------------------------------------


def cmd_eval_registration(args) -> int:
    from sim_backend.eval.trials import exit_code

    profile = fidelity_of(args)
    if args.mode == "ideal":
        from sim_backend.eval.registration_eval import eval_registration

        if profile.name != "ideal":
            raise ValueError("--fidelity: --mode ideal samples the ground truth without a cell; use --mode cell")
        result = {"mode": "ideal", **eval_registration(args.phantom, trials=args.trials, seed=args.seed)}
    else:
        from sim_backend.eval.session_eval import eval_registration_cell

        result = eval_registration_cell(
            args.phantom,
            trials=args.trials,
            seed=args.seed,
            workers=args.workers,
            fidelity=profile,
            compensation=not args.no_respiration_compensation,
        )
    _print_json(result)
    return exit_code(result)


def cmd_eval_session(args) -> int:
    from sim_backend.eval.session_eval import eval_sessions
    from sim_backend.eval.trials import exit_code

    result = eval_sessions(
        trials=args.trials,
        seed=args.seed,
        phantom=args.phantom,
        workers=args.workers,
        fidelity=fidelity_of(args),
        compensation=not args.no_respiration_compensation,
        phantoms=args.phantoms,
    )
    _print_json(result)
    return exit_code(result)


def cmd_eval_budget(args) -> int:
    from sim_backend.eval.budget import eval_budget

    groups = None if args.sources is None else [g for g in args.sources.split(",") if g]
    parts = [p for p in args.parts.split(",") if p]
    _print_json(
        eval_budget(
            fidelity_of(args),
            lines=args.lines,
            trials=args.trials,
            seed=args.seed,
            workers=args.workers,
            groups=groups,
            parts=parts,
            log=lambda text: print(text, file=sys.stderr),
        )
    )
    return 0


def cmd_eval_speed(args) -> int:
    from sim_backend.eval.speed_eval import curve_table, eval_speed

    given = {}  # the speeds and the seed default to eval_speed's
    if args.speeds_mm_s is not None:
        given["speeds_mm_s"] = [v for v in args.speeds_mm_s.split(",") if v]
    if args.seed is not None:
        given["seed"] = args.seed
    result = eval_speed(
        fidelity_of(args),
        **given,
        lines=args.lines,
        length_mm=args.length_mm,
        trials=args.trials,
        session_lines=args.session_lines,
        length_fraction=args.length_fraction,
        workers=args.workers,
        parts=[p for p in args.parts.split(",") if p],
        log=lambda text: print(text, file=sys.stderr),
    )
    if args.json:
        _print_json(result)
    else:
        print(curve_table(result))
    return 0


def cmd_eval_campaign(args) -> int:
    from sim_backend.campaign.executors import make_executor
    from sim_backend.campaign.runner import run_campaign
    from sim_backend.campaign.spec import load_campaign_spec

    spec = load_campaign_spec(args.spec)
    if args.trial is not None:
        return _run_one_trial(spec, args.trial, Path(args.out))
    executor = make_executor(args.executor, args.workers, args.ray_address)
    stats = run_campaign(
        spec, args.out, executor, progress=not args.no_progress, retry_failed=args.retry_failed, plots=not args.no_plots
    )
    summary = stats.pop("summary")
    _print_json(
        {
            **stats,
            "workers": getattr(executor, "workers", None),
            "executor": args.executor,
            "summary": str(Path(args.out) / "summary.json"),
            "failures": summary["failures"],
        }
    )
    return 1 if stats["lost"] else 0


def _run_one_trial(spec, index: int, out: Path) -> int:
    """`--trial K`: re-run trial K alone (every variant and fidelity) in this process; the records as JSON,
    each with `metrics_equal_stored` (its metrics equal to those in DIR/trials.jsonl; None if not there)."""
    from rus_service.report.primitives import jsonable
    from sim_backend.campaign.runner import TRIALS_FILE, latest_records, read_records
    from sim_backend.campaign.trials import execute_trial

    if not 0 <= index < spec.trials:
        print(f"rus eval campaign: --trial: must be in 0..{spec.trials - 1}, got {index}", file=sys.stderr)
        return 2
    stored = latest_records(read_records(out / TRIALS_FILE))
    records = [jsonable(execute_trial(spec, k), "record") for k in spec.keys() if k[0] == index]
    for r in records:
        r["metrics_equal_stored"] = r["metrics"] == stored[r["key"]]["metrics"] if r["key"] in stored else None
    _print_json({"records": records})
    return 1 if any(r["failure"] for r in records) else 0


def cmd_bench_registration(args) -> int:
    from sim_backend.bench.registration_bench import bench_registration

    _print_json(bench_registration(seed=args.seed))
    return 0


def add_compensation_flag(p) -> None:
    p.add_argument(
        "--no-respiration-compensation",
        action="store_true",
        help="the tactile samples (and B-mode frames' poses) as measured, not corrected to end-exhale by the "
        "respiration estimate",
    )


def register_planning(groups: dict) -> None:
    p = groups["eval"].add_parser("registration", help="tactile registration on simulated phantoms at random poses")
    p.add_argument("--json", action="store_true", help="print JSON (the only format)")
    p.add_argument("--phantom", default="C", help="preset or phantom spec TOML file")
    p.add_argument("--trials", type=int, default=4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--mode",
        choices=("cell", "ideal"),
        default="cell",
        help="cell: full tactile scans on the simulated cell with the shipped classifier; "
        "ideal: sweeps sampled from the ground truth (fast, isolates registration)",
    )
    p.add_argument("--workers", type=int, default=2, help="trials in parallel processes")
    add_compensation_flag(p)
    add_fidelity_flag(p)
    p.set_defaults(func=cmd_eval_registration)
    p = groups["eval"].add_parser("session", help="whole simulated sessions, metrics aggregated (paper beside)")
    p.add_argument("--json", action="store_true", help="print JSON (the only format)")
    p.add_argument("--trials", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--phantom", default="C", help="preset or spec with a target (C)")
    p.add_argument(
        "--phantoms",
        default=None,
        metavar="SPEC",
        help="randomised phantoms instead: trial k's drawn from this session campaign spec's ranges with "
        "seed + k (e.g. sim_backend/campaign/specs/session_random.toml); per-trial metrics in 'per_trial'",
    )
    p.add_argument("--workers", type=int, default=2)
    add_compensation_flag(p)
    add_fidelity_flag(p)
    p.set_defaults(func=cmd_eval_session)
    p = groups["eval"].add_parser(
        "budget",
        help="error budget: each error source of a profile alone, and all, "
        "on bone accuracy, registration and path Hausdorff",
    )
    p.add_argument("--json", action="store_true", help="print JSON (the only format)")
    p.add_argument("--fidelity", default="bench", help="the profile whose sources are budgeted (default bench)")
    p.add_argument("--lines", type=int, default=2, help="held-out bone lines per phantom (A, B, stiff)")
    p.add_argument("--trials", type=int, default=1, help="registration trials (phantom C at random poses)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument(
        "--sources",
        default=None,
        help="comma-separated groups to turn on alone (default: every "
        "group the profile changes: ft,robot,tissue,phantom,rgbd,us)",
    )
    p.add_argument("--parts", default="bone,registration", help="bone, registration or both (comma-separated)")
    p.set_defaults(func=cmd_eval_budget)
    p = groups["eval"].add_parser(
        "speed",
        help="sweep speed against accuracy: bone accuracy, registration and the tactile stage's robot time "
        "per speed, and the fastest speed still beating the paper",
    )
    p.add_argument("--json", action="store_true", help="print JSON (default: a table)")
    p.add_argument("--fidelity", default="bench", help="the cell's profile (default bench): ideal, bench or a file")
    p.add_argument("--speeds-mm-s", default=None, help="comma-separated sweep speeds, mm/s (default 2.5,5,...,15)")
    p.add_argument("--lines", type=int, default=3, help="held-out bone lines per phantom (A, B, stiff) per speed")
    p.add_argument("--length-mm", type=float, default=100.0, help="length of the bone lines, mm")
    p.add_argument("--trials", type=int, default=2, help="registration trials (phantom C at random poses) per speed")
    p.add_argument("--session-lines", type=int, default=8, help="the session's rib lines (the first N of 8)")
    p.add_argument(
        "--length-fraction", type=float, default=1.0, help="share of each session line swept, about its middle"
    )
    p.add_argument("--seed", type=int, default=None, help="first registration seed (default 1900000, held out)")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--parts", default="bone,registration", help="bone, registration or both (comma-separated)")
    p.set_defaults(func=cmd_eval_speed)
    p = groups["eval"].add_parser(
        "campaign",
        help="a campaign of seeded trials over a phantom distribution and "
        "method variants (docs/campaigns.md), resumable, with CIs",
    )
    p.add_argument("spec", help='campaign spec TOML (format = "rus-campaign-1")')
    p.add_argument(
        "--out",
        required=True,
        help="output folder: trials.jsonl, summary.json, summary.html, plots/; re-running with the same folder resumes",
    )
    p.add_argument(
        "--executor",
        choices=("local", "ray"),
        default="local",  # campaign.executors.EXECUTORS
        help="local: a process pool on this machine; ray: Ray tasks (num_cpus=1) on a cluster",
    )
    p.add_argument("--workers", type=int, default=None, help="local: processes (default: the usable CPUs)")
    p.add_argument("--ray-address", default="auto", help="ray: 'auto' (a cluster on this machine) or ray://HOST:10001")
    p.add_argument("--retry-failed", action="store_true", help="run again the trials that raised")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    p.add_argument("--no-plots", action="store_true", help="summary without the plots against the phantom parameters")
    p.add_argument(
        "--trial",
        type=int,
        default=None,
        help="re-run trial K alone (its variants and fidelities), "
        "in this process, printing its records (compared with DIR's); writes nothing",
    )
    p.set_defaults(func=cmd_eval_campaign)
    p = groups["bench"].add_parser("registration", help="the project's CPD against rustcpd on the same point sets")
    p.add_argument("--json", action="store_true", help="print JSON (the only format)")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=cmd_bench_registration)


def cmd_demo(args) -> int:
    from sim_backend.demo import run_demo

    if args.rt_busy_poll and args.transport != "wire":
        print("rus demo: --rt-busy-poll needs --transport wire", file=sys.stderr)
        return 2
    busy_poll = args.rt_busy_poll
    if busy_poll is None:  # the default: spin where the real-time process can have a CPU of its own
        busy_poll = args.transport == "wire" and len(os.sched_getaffinity(0)) >= 2
    fidelity_of(args)  # a bad profile is refused here, before the daemon starts
    return run_demo(
        Path(args.out),
        seed=args.seed,
        transport=args.transport,
        rt_busy_poll=busy_poll,
        view_port=args.view_port if args.view else None,
        fidelity=args.fidelity,
    )


# --- rus template export ------------------------------------------------------------------------------


def cmd_template_export(args) -> int:
    from rus_service.templates.format import write_template
    from rus_service.templates.library import template_file
    from sim_backend.phantom_template import build_template_bundle

    written = {}
    for name in args.phantom:
        path = write_template(build_template_bundle(name, seed=args.seed), template_file(args.dir, name))
        written[name] = str(path)
    _print_json({"written": written})
    return 0


def register_template_export(sub, groups: dict) -> None:
    from rus_service.cli_template import GROUP

    add_group(sub, groups, *GROUP)
    p = groups["template"].add_parser(
        "export",
        help="the simulated phantoms' templates as template files (the templates folder the daemon loads them from)",
    )
    p.add_argument("--dir", required=True, help="templates folder ([template] dir); one <phantom>.json each")
    p.add_argument("--phantom", nargs="+", default=["C"], help="phantom presets or spec files (default: C)")
    p.add_argument("--seed", type=int, default=0, help="seed of the simulated template sweep")
    p.set_defaults(func=cmd_template_export)


def register(sub, groups: dict) -> None:
    """Add the simulator's commands to the `rus` parser (`sub`: its sub-parsers; `groups`: the shared groups)."""
    for name, text in GROUPS.items():
        add_group(sub, groups, name, text)
    register_sim(groups)
    register_bench(groups)
    register_planning(groups)
    register_perception(groups)
    register_template_export(sub, groups)
    p = sub.add_parser("demo", help="the main job: a whole simulated scan session through the daemon and the client")
    p.add_argument("--out", required=True, help="output folder: report, figures, MCAP log")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--transport",
        choices=SIM_TRANSPORTS,
        default="wire",
        help="wire (default): the real-time process with the real FRI and Net F/T drivers against the "
        "cell's emulators; inprocess: the control core in the daemon (about 2.5x faster)",
    )
    p.add_argument(
        "--rt-busy-poll",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="wire: [sim] rt_busy_poll, the real-time process spins on its socket (default: on when "
        "this process may use two CPUs or more)",
    )
    p.add_argument("--view", action="store_true", help="run the live Foxglove bridge (`rus view`) beside the demo")
    p.add_argument("--view-port", type=int, default=8765, help="--view: its WebSocket port (default 8765)")
    add_fidelity_flag(p)
    p.set_defaults(func=cmd_demo)
