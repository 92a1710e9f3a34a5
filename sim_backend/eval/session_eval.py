"""Evaluations over whole simulated scans (lock-step, in-process, the real control and perception path).

* `eval_registration_cell`: for each trial, the phantom at a seeded random pose, the tactile part of
  the session on the cell (corners from the simulated RGB-D, eight lines swept at 3 N with the
  shipped bone classifier, sternum paths, tactile cloud) and the registration; then the same sweeps
  without one random line (the paper's 7-of-8 protocol). Errors against the cell's true pose.
* `eval_sessions`: N whole sessions (tactile, registration, probe scan with fan motion,
  reconstruction), metrics aggregated with the seed paper's numbers beside them; on a preset, or on
  phantoms drawn from a session campaign spec's ranges (`phantoms`, one per trial seed).

Trials run in worker processes (spawn), each deterministic for its seed. A trial that raises is
recorded (seed, reason, traceback: "trial_failures", counted in "failed_trials") and the others go on;
a placement whose motion plan is refused in PLAN_TACTILE is counted in "plan_refused" with its reason.
"""

from __future__ import annotations

import multiprocessing
import time

import numpy as np

from rus_service.seed_paper import PAPER
from sim_backend.eval.trials import Guarded, split_failures


def _tactile_trial(args) -> dict:
    phantom, seed, template_phantom, fidelity, tactile, compensation = args
    from dataclasses import replace

    from rus_service.perception.shipped import load_shipped_classifier
    from rus_service.planning.cpd import RegistrationRefused
    from rus_service.procedure import ScanProcedure
    from rus_service.scan_state import ScanStateMachine
    from rus_service.session_types import SessionFault, SessionOptions
    from sim_backend.eval.respiration_eval import respiration_errors
    from sim_backend.eval.truth import session_metrics
    from sim_backend.fidelity.errors import annotate_template
    from sim_backend.phantom_template import build_template_bundle
    from sim_backend.sessions.sim_session import build_sim_session

    template = annotate_template(build_template_bundle(template_phantom), fidelity, seed)
    cell, runner, devices = build_sim_session(phantom, seed, fidelity=fidelity)
    options, scan_template = (
        (SessionOptions(), None) if tactile is None else (tactile.session_options(), tactile.scan_template())
    )
    options = replace(options, respiration_compensation=compensation)
    proc = ScanProcedure(
        runner, devices, template, ScanStateMachine(), options, scan_template, classifier=load_shipped_classifier()
    )
    out = {"seed": seed}
    t0 = time.perf_counter()
    proc.prepare()
    try:
        lines = proc.plan_tactile()
    except SessionFault as exc:  # the motion plan refused: nothing moved
        return {**out, "plan_refused": str(exc)}
    t_robot = proc.runner.t_s
    proc.tactile_sweeps(lines)
    out["tactile_robot_s"] = proc.runner.t_s - t_robot
    proc.sternum_sweeps()
    out["sternum_robot_s"] = proc.runner.t_s - t_robot - out["tactile_robot_s"]
    if proc.respiration is not None and cell.breathing is not None:
        out["respiration"] = {
            **respiration_errors(cell, proc.respiration, every=30),  # once a second of robot time
            "compensated_lines": len(proc.result.respiration.get("compensated_lines", [])),
        }
    all_rib = list(proc.result.rib_sweeps)
    runs = [("full", None)]
    if len(all_rib) > 1:  # the paper's 7-of-8 protocol: the same sweeps without one random line
        runs.append(("partial", int(np.random.default_rng(seed).integers(len(all_rib)))))
    for name, drop in runs:
        proc.result.rib_sweeps = all_rib if drop is None else all_rib[:drop] + all_rib[drop + 1 :]
        try:
            proc.build_cloud()
            t_reg = time.perf_counter()
            proc.register()
            out[name] = {
                **session_metrics(cell, template, proc.result),
                "register_s": time.perf_counter() - t_reg,
                "dropped_line": None if drop is None else all_rib[drop].name,
                "refused": None,
            }
        except RegistrationRefused as exc:
            out[name] = {"refused": exc.reason}
    out["scan_s"] = time.perf_counter() - t0
    return out


def _stats(values) -> dict:
    v = np.asarray([x for x in values if x is not None], dtype=float)
    return {"mean": float(v.mean()), "max": float(v.max())} if len(v) else {"mean": None, "max": None}


def _job_seed(job) -> int:
    return job[1]


def _pool_map(fn, jobs, workers: int):
    """fn over jobs (tuples whose second item is the trial's seed), guarded: a trial that raises gives its
    failure record (sim_backend.eval.trials)."""
    fn = Guarded(fn, _job_seed)
    if workers <= 1:
        return [fn(j) for j in jobs]
    with multiprocessing.get_context("spawn").Pool(workers) as pool:
        return pool.map(fn, jobs)


def _failures(results: list, failed: list[dict], trials: int) -> dict:
    return {
        "trials": trials,
        "failed_trials": len(failed),
        "trial_failures": failed,
        "plan_refused": {r["seed"]: r["plan_refused"] for r in results if "plan_refused" in r},
    }


def eval_registration_cell(
    phantom: str = "C",
    trials: int = 4,
    seed: int = 0,
    workers: int = 2,
    fidelity=None,
    tactile=None,
    compensation: bool = True,
) -> dict:
    """fidelity: the cells' profile (sim_backend/fidelity: a name, file or profile; None: ideal); tactile: the
    tactile stage's speed and lines (sim_backend.eval.speed_eval.TactileOptions; None: the session's defaults);
    compensation: the tactile samples corrected by the respiration estimate
    (SessionOptions.respiration_compensation).
    `tactile_robot_s` / `sternum_robot_s`: robot time of the rib lines / the sternum paths (mean, max), s."""
    from sim_backend.fidelity.profile import load_profile

    profile = load_profile(fidelity)
    ran, failed = split_failures(
        _pool_map(
            _tactile_trial,
            [(phantom, seed + k, phantom, profile, tactile, compensation) for k in range(trials)],
            workers,
        )
    )
    results = [r for r in ran if "plan_refused" not in r]
    full = [r["full"] for r in results]
    ok = [f for f in full if f.get("refused") is None]
    partial = [r["partial"] for r in results if "partial" in r and r["partial"].get("refused") is None]
    silent = [f for f in ok if f["registration"]["translation_mm"] > 5.0 or f["registration"]["rotation_deg"] > 2.0]
    return {
        "mode": "cell",
        "phantom": phantom,
        "seed": seed,
        "translation_mm": _stats(f["registration"]["translation_mm"] for f in ok),
        "rotation_deg": _stats(f["registration"]["rotation_deg"] for f in ok),
        "path_mnnd_mm": _stats(f["path_mnnd_mm"] for f in ok),
        "path_hausdorff_mm": _stats(f["path_hausdorff_mm"] for f in ok),
        "path_paired_mm": _stats(f["path_paired_mm"] for f in ok),
        "two_positions": [
            {"translation_mm": f["registration"]["translation_mm"], "rotation_deg": f["registration"]["rotation_deg"]}
            for f in ok[:2]
        ],
        "partial_lines": {
            "trials": len(partial),
            "refused": len(results) - len(partial),
            "translation_mm": _stats(p["registration"]["translation_mm"] for p in partial),
            "rotation_deg": _stats(p["registration"]["rotation_deg"] for p in partial),
            "path_hausdorff_mm": _stats(p["path_hausdorff_mm"] for p in partial),
        },
        "failures": len(full) - len(ok),
        "silent_failures": len(silent),
        "tactile_robot_s": _stats(r["tactile_robot_s"] for r in results),
        "sternum_robot_s": _stats(r["sternum_robot_s"] for r in results),
        "register_s_p50": float(np.median([f["register_s"] for f in ok])) if ok else None,
        "scan_s_p50": float(np.median([r["scan_s"] for r in results])) if results else None,
        "paper": PAPER,
        "fidelity": profile.meta(),
        "respiration_compensation": compensation,
        "respiration": [{"seed": r["seed"], **r["respiration"]} for r in results if "respiration" in r],
        "per_trial": [
            {
                "seed": r["seed"],
                **{k: r["full"].get("registration", {}).get(k) for k in ("translation_mm", "rotation_deg")},
                "path_hausdorff_mm": r["full"].get("path_hausdorff_mm"),
                "refused": r["full"].get("refused"),
            }
            for r in results
        ],
        **_failures(ran, failed, trials),
    }


def _session_trial(args) -> dict:
    phantom, seed, fidelity, random_pose, compensation = args
    from rus_service.perception.shipped import load_shipped_classifier
    from rus_service.session_types import SessionOptions
    from sim_backend.fidelity.errors import annotate_template
    from sim_backend.phantom_template import build_template_bundle
    from sim_backend.sessions.sim_session import run_sim_session

    template = annotate_template(build_template_bundle(phantom), fidelity, seed)
    t0 = time.perf_counter()
    proc, result, metrics = run_sim_session(
        template,
        phantom,
        seed,
        options=SessionOptions(respiration_compensation=compensation),
        classifier=load_shipped_classifier(),
        fidelity=fidelity,
        random_phantom_pose=random_pose,
    )
    return {
        "seed": seed,
        "state": proc.sm.state.value,
        "fault": proc.sm.fault_reason,
        "metrics": metrics,
        "session_s": time.perf_counter() - t0,
        "stage_s": result.stage_s,
        "respiration": {k: v for k, v in result.respiration.items() if k != "displacement_m"},
    }


def _random_phantoms(path, seeds) -> tuple[list, list[dict]]:
    """The phantoms of a session campaign spec's ranges (sim_backend/campaign/spec.py draw_phantom), one per
    seed, and the drawn parameters of each (edge units). Refused (ValueError) for a spec of another kind or
    one without ranges: a randomised session never runs on its base phantom itself."""
    from sim_backend.campaign.spec import draw_phantom, load_campaign_spec

    spec = load_campaign_spec(path)
    if spec.kind != "session":
        raise ValueError(f"--phantoms: {path} is a {spec.kind!r} campaign, not a 'session' one")
    if not spec.ranges and not spec.log_ranges:
        raise ValueError(f"--phantoms: {path} draws nothing (no phantom.ranges): every trial would be its base")
    draws = [draw_phantom(spec, s) for s in seeds]
    return [d[0] for d in draws], [d[1] for d in draws]


def eval_sessions(
    trials: int = 2,
    seed: int = 0,
    phantom: str = "C",
    workers: int = 2,
    fidelity=None,
    phantoms=None,
    compensation: bool = True,
) -> dict:
    """fidelity: the cells' profile (a name, file or profile; None: ideal); compensation: the tactile samples and
    the B-mode frames' poses corrected by the respiration estimate (SessionOptions.respiration_compensation).
    phantoms: a session campaign spec
    (TOML path, sim_backend/campaign/specs/session_random.toml): trial k's phantom is drawn from its ranges
    with seed + k (instead of `phantom`), its pose moved as for a preset (the spec's [pose] is the campaign's
    own); the drawn parameters and each trial's metrics are listed in "per_trial"."""
    from sim_backend.fidelity.profile import load_profile

    profile = load_profile(fidelity)
    seeds = [seed + k for k in range(trials)]
    specs, params = _random_phantoms(phantoms, seeds) if phantoms is not None else ([phantom] * trials, None)
    results, failed = split_failures(
        _pool_map(_session_trial, [(specs[k], s, profile, True, compensation) for k, s in enumerate(seeds)], workers)
    )
    done = [r for r in results if r["state"] == "DONE"]
    m = [r["metrics"] for r in done]
    out = {
        "seed": seed,
        "phantom": phantom if phantoms is None else str(phantoms),
        "done": len(done),
        "ended": {r["seed"]: (r["state"], r["fault"]) for r in results if r["state"] != "DONE"},
        "registration_translation_mm": _stats(x["registration"]["translation_mm"] for x in m),
        "registration_rotation_deg": _stats(x["registration"]["rotation_deg"] for x in m),
        "path_mnnd_mm": _stats(x["path_mnnd_mm"] for x in m),
        "path_hausdorff_mm": _stats(x["path_hausdorff_mm"] for x in m),
        "path_paired_mm": _stats(x["path_paired_mm"] for x in m),
        "target_mnnd_mm": _stats(x.get("target_mnnd_mm") for x in m),
        "target_hausdorff_mm": _stats(x.get("target_hausdorff_mm") for x in m),
        "target_hausdorff_covered_mm": _stats(x.get("target_hausdorff_covered_mm") for x in m),
        "fan_motions": _stats(x["fan_motions"] for x in m),
        "session_s": _stats(r["session_s"] for r in results),
        "respiration_compensation": compensation,
        "respiration": {r["seed"]: r["respiration"] for r in results if r.get("respiration")},
        "paper": PAPER,
        "fidelity": profile.meta(),
        **_failures([], failed, trials),
        "plan_refused": {
            r["seed"]: r["fault"]
            for r in results
            if r["state"] == "FAULT" and (r["fault"] or "").startswith("motion plan refused")
        },
    }
    if params is not None:
        by_seed = {r["seed"]: r for r in results}
        out["per_trial"] = [
            {
                "seed": s,
                "phantom": params[k],
                **(
                    {"state": by_seed[s]["state"], "fault": by_seed[s]["fault"], "metrics": by_seed[s]["metrics"]}
                    if s in by_seed
                    else {"state": "failed"}
                ),
            }
            for k, s in enumerate(seeds)
        ]
    return out
