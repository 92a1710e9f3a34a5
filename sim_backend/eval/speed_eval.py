"""`rus eval speed --json`: sweep speed against accuracy (issue 15, item 5).

For each tactile sweep speed (default 2.5 .. 15 mm/s) at one fidelity profile (default bench), on seeds that no
training line uses (sim_backend/cell/phantom_random.py EVAL_SEEDS):
* bone: the held-out lines of `rus eval bone` (phantoms A, B, stiff, the same cell seeds and lines at every
  speed, so the speeds are compared on the same draws), swept at that speed at 3 N: network accuracy (%) and
  centroid shift (mm) per phantom, the baseline's beside them;
* registration: the tactile part of a session on phantom C at seeded random poses (`rus eval registration
  --mode cell`, the session's rib lines at that speed, then the sternum paths at that speed): registration
  translation (mm) / rotation (deg), path MNND / Hausdorff (mm), failures, and the robot time of the tactile
  stage (`tactile_robot_s`: the rib lines, TACTILE_SWEEP; `sternum_robot_s`: STERNUM_PATHS; s).
Fewer lines (`session_lines`, the first n of the template's eight) and shorter lines (`length_fraction` of each
template line about its middle for the session, `length_mm` for the bone lines) are options.

Each speed `beats_paper` when every figure measured is at least as good as the seed paper's
(rus_service/seed_paper.py): accuracy >= Table I and centroid shift <= Table I on A, B, stiff; registration
translation mean <= 3.38 mm (Table II's better position), rotation mean <= 0.58 deg (its worse), path MNND <=
3.41 mm, Hausdorff <= 3.65 mm, and no failed or silently failed registration; `misses` lists the figures that
do not. `fastest_beating_paper_mm_s` is the fastest such speed (None: none), `all_slower_beat` whether every
slower speed measured also beats it. Small runs are noisy: a figure from one line or one trial is one draw.

Output: {"profile": {...}, "options": {...}, "paper": {...}, "curve": [{"speed_mm_s", "bone": {...},
"registration": {...}, "beats_paper", "misses", "wall_s"}, ...], "fastest_beating_paper_mm_s",
"all_slower_beat", "wall_s"}.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace

import numpy as np

from rus_service.planning.scan_template import ScanTemplate, TemplateLine, load_scan_template
from rus_service.seed_paper import PAPER, SWEEP_SPEED_M_S
from rus_service.session_types import SessionOptions

DEFAULT_SPEEDS_MM_S = (2.5, 5.0, 7.5, 10.0, 12.5, 15.0)
SPEED_RANGE_MM_S = (1.0, 20.0)  # accepted sweep speeds (the supervisor's tool speed limit is 100 mm/s)
PARTS = ("bone", "registration")
PAPER_KEYS = (
    "bone_accuracy_pct",
    "bone_centroid_shift_mm",
    "registration_translation_mm",
    "registration_rotation_deg",
    "path_mnnd_mm",
    "path_hausdorff_mm",
)
BONE_PHANTOMS = ("A", "B", "stiff")
# the registration trials' cell seeds: from the held-out range, clear of the bone lines' (EVAL_SEEDS.start +
# 1000 * phantom index + line)
REGISTRATION_SEED = 1_900_000


@dataclass(frozen=True)
class TactileOptions:
    """The tactile stage of a session: sweep speed (m/s), how many of the template's parallel lines (`lines`,
    spread evenly over both sides of the sternum: 2 are the outermost, 4 every other line), and the share of each
    template line's length swept, about its middle (1: the whole line)."""

    speed_m_s: float = SWEEP_SPEED_M_S
    lines: int = 8
    length_fraction: float = 1.0

    def __post_init__(self) -> None:
        lo, hi = SPEED_RANGE_MM_S
        if not (isinstance(self.speed_m_s, (int, float)) and lo <= self.speed_m_s * 1e3 <= hi):
            raise ValueError(f"speed_m_s: must be in {lo * 1e-3:g}..{hi * 1e-3:g} m/s, got {self.speed_m_s!r}")
        if isinstance(self.lines, bool) or not isinstance(self.lines, int) or not 2 <= self.lines <= 8:
            raise ValueError(f"session_lines: must be an integer in 2..8, got {self.lines!r}")
        if not (isinstance(self.length_fraction, (int, float)) and 0.3 <= self.length_fraction <= 1.0):
            raise ValueError(f"length_fraction: must be in 0.3..1, got {self.length_fraction!r}")

    def session_options(self) -> SessionOptions:
        return SessionOptions(speed_m_s=self.speed_m_s)

    def scan_template(self) -> ScanTemplate:
        """The packaged template with `lines` of its parallel lines, each cut to `length_fraction` about its
        middle."""
        template = load_scan_template()
        parallel = [line.name for line in template.of_kind("parallel")]
        keep = {parallel[int(round(k))] for k in np.linspace(0, len(parallel) - 1, min(self.lines, len(parallel)))}
        return shortened(template.without(*(n for n in parallel if n not in keep)), self.length_fraction)


def shortened(template: ScanTemplate, fraction: float) -> ScanTemplate:
    """`template` with each parallel line cut to `fraction` of its length about its middle (template u, v)."""
    out = []
    for line in template.lines:
        if line.kind == "parallel" and fraction != 1.0:
            mid = [(a + b) / 2 for a, b in zip(line.start_uv, line.end_uv)]
            start = tuple(m + fraction * (a - m) for m, a in zip(mid, line.start_uv))
            end = tuple(m + fraction * (b - m) for m, b in zip(mid, line.end_uv))
            line = TemplateLine(line.name, line.kind, start, end)
        out.append(line)
    return ScanTemplate(tuple(out))


def _bone_figures(speed_m_s: float, profile, n_lines: int, length_m: float, workers: int) -> dict:
    from rus_service.perception.shipped import load_shipped_classifier
    from sim_backend.eval.bone_eval import eval_jobs, evaluate_bone
    from sim_backend.training.training_data import simulate_lines

    named = {
        name: [
            replace(j, conditions=replace(j.conditions, speed_m_s=speed_m_s))
            for j in eval_jobs(name, k, n_lines, length_m, profile)
        ]
        for k, name in enumerate(BONE_PHANTOMS)
    }
    failures: list = []
    lines = simulate_lines([j for js in named.values() for j in js], workers, failures=failures)
    phantoms = {name: lines[k * n_lines : (k + 1) * n_lines] for k, name in enumerate(named)}
    result = evaluate_bone(load_shipped_classifier(), phantoms, bench_n=1)
    out: dict = {"failed_lines": result["failed_trials"], "line_failures": [f["reason"] for f in failures]}
    for name in BONE_PHANTOMS:
        net, base = result.get(name), result["baseline"].get(name)
        out[name] = (
            None
            if net is None
            else {
                "accuracy": net["accuracy"],
                "centroid_shift_mm": net["centroid_shift_mm"],
                "bone_recall": net["bone_recall"],
                "baseline_accuracy": base["accuracy"],
                "baseline_centroid_shift_mm": base["centroid_shift_mm"],
            }
        )
    return out


def _registration_figures(tactile: TactileOptions, profile, trials: int, seed: int, workers: int) -> dict:
    from sim_backend.eval.session_eval import eval_registration_cell

    r = eval_registration_cell("C", trials=trials, seed=seed, workers=workers, fidelity=profile, tactile=tactile)
    keys = ("translation_mm", "rotation_deg", "path_mnnd_mm", "path_hausdorff_mm", "tactile_robot_s", "sternum_robot_s")
    out = {k: r[k] for k in keys}
    t, s = r["tactile_robot_s"]["mean"], r["sternum_robot_s"]["mean"]
    out["tactile_stage_robot_s"] = None if t is None or s is None else t + s
    for k in ("failures", "silent_failures", "failed_trials", "plan_refused", "trials"):
        out[k] = r[k]
    out["trial_failures"] = [f["reason"] for f in r["trial_failures"]]
    return out


def paper_misses(point: dict) -> list[str]:
    """The figures of one curve point (`bone`, `registration` as eval_speed gives them; either may be absent)
    that are worse than the seed paper's, by name; [] when it beats the paper on everything measured."""
    misses = []
    bone = point.get("bone")
    if bone is not None:
        for k, name in enumerate(BONE_PHANTOMS):
            r = bone.get(name)
            if r is None:
                misses.append(f"bone {name}: no completed line")
                continue
            if not r["accuracy"] >= PAPER["bone_accuracy_pct"][k]:
                misses.append(f"bone accuracy {name}")
            if not r["centroid_shift_mm"] <= PAPER["bone_centroid_shift_mm"][k]:
                misses.append(f"bone centroid shift {name}")
    reg = point.get("registration")
    if reg is not None:
        limits = (
            ("translation_mm", min(PAPER["registration_translation_mm"])),
            ("rotation_deg", max(PAPER["registration_rotation_deg"])),
            ("path_mnnd_mm", PAPER["path_mnnd_mm"][0]),
            ("path_hausdorff_mm", PAPER["path_hausdorff_mm"][0]),
        )
        for key, limit in limits:
            mean = reg[key]["mean"]
            if mean is None or not mean <= limit:
                misses.append(f"registration {key}")
        for key in ("failures", "silent_failures", "failed_trials"):
            if reg[key]:
                misses.append(f"registration {key}")
        if reg["plan_refused"]:
            misses.append("registration plan_refused")
    return misses


def fastest_beating(curve: list[dict]) -> tuple[float | None, bool | None]:
    """(the fastest speed, mm/s, whose point beats the paper; whether every slower point beats it too)."""
    good = [p["speed_mm_s"] for p in curve if p["beats_paper"]]
    if not good:
        return None, None
    fastest = max(good)
    return fastest, all(p["beats_paper"] for p in curve if p["speed_mm_s"] <= fastest)


def check_speeds(speeds_mm_s) -> list[float]:
    """The speeds as floats, ascending; ValueError naming `speeds_mm_s` for an empty list, a duplicate or a
    speed outside SPEED_RANGE_MM_S."""
    lo, hi = SPEED_RANGE_MM_S
    try:
        speeds = [float(v) for v in speeds_mm_s]
    except (TypeError, ValueError):
        raise ValueError(f"speeds_mm_s: expected numbers, got {speeds_mm_s!r}") from None
    if not speeds:
        raise ValueError("speeds_mm_s: at least one speed")
    bad = [v for v in speeds if not (math.isfinite(v) and lo <= v <= hi)]
    if bad:
        raise ValueError(f"speeds_mm_s: each must be in {lo}..{hi} mm/s, got {bad}")
    if len(set(speeds)) != len(speeds):
        raise ValueError(f"speeds_mm_s: duplicate speeds in {speeds}")
    return sorted(speeds)


def eval_speed(
    profile="bench",
    speeds_mm_s=DEFAULT_SPEEDS_MM_S,
    lines: int = 3,
    length_mm: float = 100.0,
    trials: int = 2,
    session_lines: int = 8,
    length_fraction: float = 1.0,
    seed: int = REGISTRATION_SEED,
    workers: int = 2,
    parts=PARTS,
    log=None,
) -> dict:
    """The speed-accuracy curve of `profile` (name, file or profile); see the module docstring. lines: bone
    lines per phantom at each speed; length_mm: their length; trials: registration trials at each speed
    (cell seeds seed .. seed + trials - 1, in EVAL_SEEDS)."""
    from sim_backend.cell.phantom_random import EVAL_SEEDS
    from sim_backend.fidelity.profile import load_profile

    speeds = check_speeds(speeds_mm_s)
    if isinstance(lines, bool) or not isinstance(lines, int) or not 1 <= lines <= 10:
        raise ValueError(f"lines: must be an integer in 1..10 per phantom, got {lines!r}")
    if not (isinstance(length_mm, (int, float)) and 20.0 <= length_mm <= 150.0):
        raise ValueError(f"length_mm: must be in 20..150 mm, got {length_mm!r}")
    if isinstance(trials, bool) or not isinstance(trials, int) or not 1 <= trials <= 10:
        raise ValueError(f"trials: must be an integer in 1..10, got {trials!r}")
    if (
        isinstance(seed, bool)
        or not isinstance(seed, int)
        or not (EVAL_SEEDS.start + 100_000 <= seed and seed + trials <= EVAL_SEEDS.stop)
    ):
        raise ValueError(
            f"seed: registration seeds must lie in [{EVAL_SEEDS.start + 100_000}, {EVAL_SEEDS.stop}) "
            f"(held out, clear of the bone lines' seeds), got {seed!r}"
        )
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers: must be an integer >= 1, got {workers!r}")
    bad = [p for p in parts if p not in PARTS]
    if bad or not parts:
        raise ValueError(f"parts: choose from {list(PARTS)}, got {list(parts)!r}")
    first = TactileOptions(speeds[0] * 1e-3, session_lines, length_fraction)  # bad options refused before simulating
    prof = load_profile(profile)
    t0 = time.perf_counter()
    curve = []
    for v in speeds:
        t1 = time.perf_counter()
        tactile = TactileOptions(v * 1e-3, session_lines, length_fraction)
        point: dict = {"speed_mm_s": v}
        if "bone" in parts:
            point["bone"] = _bone_figures(tactile.speed_m_s, prof, lines, length_mm * 1e-3, workers)
        if "registration" in parts:
            point["registration"] = _registration_figures(tactile, prof, trials, seed, workers)
        point["misses"] = paper_misses(point)
        point["beats_paper"] = not point["misses"]
        point["wall_s"] = time.perf_counter() - t1
        curve.append(point)
        if log is not None:
            log(f"speed {v:g} mm/s done in {point['wall_s']:.0f} s: beats the paper: {point['beats_paper']}")
    fastest, all_slower = fastest_beating(curve)
    return {
        "profile": {"name": prof.name, "origin": prof.origin, "digest": prof.digest()},
        "options": {
            "speeds_mm_s": speeds,
            "lines": lines,
            "length_mm": length_mm,
            "trials": trials,
            "seed": seed,
            "parts": list(parts),
            "session_lines": first.lines,
            "length_fraction": first.length_fraction,
        },
        "paper": {k: PAPER[k] for k in PAPER_KEYS},
        "paper_speed_mm_s": SWEEP_SPEED_M_S * 1e3,
        "curve": curve,
        "fastest_beating_paper_mm_s": fastest,
        "all_slower_beat": all_slower,
        "wall_s": time.perf_counter() - t0,
    }


def _fmt(value, digits: int) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def curve_table(result: dict) -> str:
    """The curve as a human-readable table (one row per speed)."""
    rows = [
        f"{'mm/s':>6} {'acc A/B/stiff %':>18} {'shift A/B/stiff mm':>19} {'trans mm':>9} {'rot deg':>8} "
        f"{'Haus mm':>8} {'tactile s':>10}  beats paper"
    ]
    for p in result["curve"]:
        bone, reg = p.get("bone") or {}, p.get("registration") or {}
        acc = "/".join(_fmt((bone.get(n) or {}).get("accuracy"), 1) for n in BONE_PHANTOMS)
        shift = "/".join(_fmt((bone.get(n) or {}).get("centroid_shift_mm"), 2) for n in BONE_PHANTOMS)
        trans, rot, haus = (
            _fmt(reg.get(k, {}).get("mean"), 2) for k in ("translation_mm", "rotation_deg", "path_hausdorff_mm")
        )
        rows.append(
            f"{p['speed_mm_s']:>6.1f} {acc:>18} {shift:>19} {trans:>9} {rot:>8} {haus:>8} "
            f"{_fmt(reg.get('tactile_stage_robot_s'), 0):>10}  {p['beats_paper']}"
        )
    rows.append(f"fastest speed beating the paper: {result['fastest_beating_paper_mm_s']} mm/s")
    return "\n".join(rows)
