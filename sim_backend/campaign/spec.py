"""The campaign spec (`format = "rus-campaign-1"`, TOML; docs/campaigns.md) and what a trial draws from it.

A trial is keyed by (index, variant, fidelity). Its seed depends only on the master seed and the index
(`trial_seed`), so every variant and fidelity profile of index k sees the same phantom, pose and noise
(the paired comparison), and any trial can be re-run alone. The phantom of a trial is the base phantom
with each ranged key drawn uniformly (log-uniformly under `log_ranges`; integers when both ends are
integers) from a generator seeded by the trial seed, redrawn up to MAX_PHANTOM_DRAWS times until the
phantom validates (a key named in `either_side` then takes a random sign: a target under the left or the
right ribs); the pose is the base pose shifted by up to `pose.shift_mm` in x and y and turned by up
to `pose.yaw_deg` (uniform).

`load_campaign_spec` / `campaign_spec_from_dict` refuse, with a ValueError naming the key, an unknown key,
a wrong type, an empty range (max < min), a range over a key the base phantom lacks, and a negative or zero
count.
"""

from __future__ import annotations

import copy
import inspect
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

FORMAT = "rus-campaign-1"
KINDS = ("bone", "registration", "session")
MAX_PHANTOM_DRAWS = 50
# register_rigid_cpd keywords a registration variant may set (the trial sets the prior, pitch and shift axis)
_CPD_FIXED = {"X_data", "Y_template", "T_prior_data_template", "rib_pitch_m", "shift_axis_data"}
_VARIANT_KEYS = {
    "bone": {"name", "detector", "weights"},
    "session": {"name", "weights"},
    "registration": {"name", "cpd"},
}
_KIND_OPTIONS = {  # [bone] / [registration] / [session] options: key -> (default, kind)
    "bone": {"n_lines": (3, "count"), "length_mm": (100.0, "pos")},
    "registration": {
        "mode": ("ideal", "str"),
        "corner_noise_mm": (3.0, "nonneg"),
        "n_data": (1500, "count"),
        "drop_lines": (0, "count0"),
    },
    "session": {},
}
_TOP_KEYS = {
    "format",
    "name",
    "description",
    "kind",
    "trials",
    "master_seed",
    "fidelity",
    "phantom",
    "pose",
    "breathing",
    "variants",
    *KINDS,
}


@dataclass(frozen=True)
class Variant:
    """A method variant: `name`, and for bone `detector` ("network" | "baseline") and `weights` (a classifier
    file, None: the shipped one), for session `weights`, for registration `cpd` (register_rigid_cpd keywords)."""

    name: str
    detector: str = "network"
    weights: str | None = None
    cpd: dict = field(default_factory=dict)


@dataclass(frozen=True)
class CampaignSpec:
    """A validated campaign spec (edge units as in the TOML). `base_phantom` is the base phantom's TOML dict."""

    name: str
    description: str
    kind: str
    trials: int
    master_seed: int
    fidelity: tuple[str | None, ...]
    base_name: str
    base_phantom: dict
    ranges: dict  # "section.key" -> (lo, hi)
    log_ranges: dict  # "section.key" -> (lo, hi), lo > 0
    pose_shift_mm: float
    pose_yaw_deg: float
    options: dict  # the kind's options, defaults filled in
    variants: tuple[Variant, ...]
    source: dict  # the TOML as given (for DIR/campaign.json and the resume check)
    either_side: tuple[str, ...] = ()  # ranged keys whose drawn value takes a random sign (phantom.either_side)

    def keys(self) -> list[tuple[int, str, str | None]]:
        """Every trial key (index, variant name, fidelity), index-major."""
        return [(i, v.name, f) for i in range(self.trials) for v in self.variants for f in self.fidelity]

    def variant(self, name: str) -> Variant:
        return next(v for v in self.variants if v.name == name)


def trial_seed(master_seed: int, index: int) -> int:
    """The seed of trial `index` (uint32), from numpy's SeedSequence of (master_seed, index)."""
    return int(np.random.SeedSequence([int(master_seed), int(index)]).generate_state(1, np.uint32)[0])


# --- validation ------------------------------------------------------------------------------------


def _check_keys(table: dict, allowed, where: str) -> None:
    for key in table:
        if key not in allowed:
            raise ValueError(f"{where}{key}: unknown key")


def _number(value, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ValueError(f"{where}: expected a finite number, got {value!r}")
    return value


def _option(value, kind: str, where: str):
    if kind == "str":
        if not isinstance(value, str):
            raise ValueError(f"{where}: expected a string, got {value!r}")
        return value
    if kind in ("count", "count0"):
        low = 1 if kind == "count" else 0
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise ValueError(f"{where}: expected an integer >= {low}, got {value!r}")
        return value
    v = _number(value, where)
    if (kind == "pos" and v <= 0) or (kind == "nonneg" and v < 0):
        raise ValueError(f"{where}: must be {'> 0' if kind == 'pos' else '>= 0'}, got {value!r}")
    return float(v)


def _table(d: dict, key: str, where: str = "") -> dict:
    value = d.get(key, {})
    if not isinstance(value, dict):
        raise ValueError(f"{where}{key}: expected a table, got {value!r}")
    return value


def _base_phantom(name: str, spec_dir: Path) -> dict:
    from sim_backend.cell.phantom import PRESET_NAMES, phantom_spec_from_dict, preset_path

    path = preset_path(name) if name in PRESET_NAMES else spec_dir / name
    if not path.is_file():
        raise ValueError(f"phantom.base: {name!r} is neither a preset ({', '.join(PRESET_NAMES)}) nor a file")
    with open(path, "rb") as f:
        d = tomllib.load(f)
    try:
        phantom_spec_from_dict(d)
    except ValueError as exc:
        raise ValueError(f"phantom.base: {name!r} is not a valid phantom: {exc}") from None
    return d


def _ranges(table: dict, base: dict, where: str, log: bool) -> dict:
    out = {}
    for key, value in table.items():
        name = f"{where}.{key}"
        section, _, leaf = key.rpartition(".")
        if not section or not isinstance(base.get(section), dict) or leaf not in base[section]:
            raise ValueError(f"{name}: unknown key (not a 'section.key' of the base phantom)")
        if isinstance(base[section][leaf], (str, bool)):
            raise ValueError(f"{name}: not a numeric phantom key")
        if not isinstance(value, list) or len(value) != 2:
            raise ValueError(f"{name}: expected [min, max], got {value!r}")
        lo, hi = (_number(v, name) for v in value)
        if hi < lo:
            raise ValueError(f"{name}: empty range [{lo}, {hi}] (max < min)")
        if log and lo <= 0:
            raise ValueError(f"{name}: a log range needs min > 0, got {lo}")
        out[key] = (lo, hi)
    return out


def _variants(items, kind: str) -> tuple[Variant, ...]:
    if items is None:
        return (Variant("default"),)
    if not isinstance(items, list) or not items:
        raise ValueError("variants: expected a non-empty array of tables ([[variants]])")
    from rus_service.planning.cpd import register_rigid_cpd

    cpd_keys = set(inspect.signature(register_rigid_cpd).parameters) - _CPD_FIXED
    out, names = [], set()
    for k, item in enumerate(items):
        where = f"variants[{k}]."
        if not isinstance(item, dict):
            raise ValueError(f"variants[{k}]: expected a table, got {item!r}")
        _check_keys(item, _VARIANT_KEYS[kind], where)
        name = item.get("name")
        if not isinstance(name, str) or not name or "/" in name:
            raise ValueError(f"{where}name: expected a non-empty string without '/', got {name!r}")
        if name in names:
            raise ValueError(f"{where}name: {name!r} given twice")
        names.add(name)
        detector = item.get("detector", "network")
        if detector not in ("network", "baseline"):
            raise ValueError(f"{where}detector: must be 'network' or 'baseline', got {detector!r}")
        weights = item.get("weights")
        if weights is not None and not isinstance(weights, str):
            raise ValueError(f"{where}weights: expected a file path, got {weights!r}")
        cpd = _table(item, "cpd", where)
        _check_keys(cpd, cpd_keys, f"{where}cpd.")
        out.append(Variant(name, detector, weights, dict(cpd)))
    return tuple(out)


def campaign_spec_from_dict(d: dict, spec_dir: str | Path = ".") -> CampaignSpec:
    """Validate a campaign TOML dict (docs/campaigns.md). Relative phantom and weights files are taken
    from `spec_dir` (the spec file's folder)."""
    spec_dir = Path(spec_dir)
    if not isinstance(d, dict):
        raise ValueError("spec: expected a table")
    _check_keys(d, _TOP_KEYS, "")
    if d.get("format") != FORMAT:
        raise ValueError(f"format: expected {FORMAT!r}, got {d.get('format')!r}")
    kind = d.get("kind")
    if kind not in KINDS:
        raise ValueError(f"kind: must be one of {', '.join(KINDS)}, got {kind!r}")
    for other in KINDS:
        if other != kind and other in d:
            raise ValueError(f"{other}: options of kind {other!r} in a {kind!r} campaign")
    trials = _option(d.get("trials"), "count", "trials")
    seed = d.get("master_seed")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"master_seed: expected an integer >= 0, got {seed!r}")
    for key in ("name", "description"):
        if not isinstance(d.get(key, ""), str):
            raise ValueError(f"{key}: expected a string")
    fidelity = d.get("fidelity", [None])
    fidelity = [fidelity] if isinstance(fidelity, str) else fidelity
    if (
        not isinstance(fidelity, list)
        or not fidelity
        or len(set(fidelity)) != len(fidelity)
        or not all(f is None or (isinstance(f, str) and f and "/" not in f) for f in fidelity)
    ):
        raise ValueError(f"fidelity: expected a profile name or a non-empty array of distinct names, got {fidelity!r}")

    phantom = _table(d, "phantom")
    _check_keys(phantom, {"base", "ranges", "log_ranges", "either_side"}, "phantom.")
    base_name = phantom.get("base", "A")
    if not isinstance(base_name, str):
        raise ValueError(f"phantom.base: expected a preset name or file, got {base_name!r}")
    base = _base_phantom(base_name, spec_dir)
    ranges = _ranges(_table(phantom, "ranges", "phantom."), base, "phantom.ranges", log=False)
    log_ranges = _ranges(_table(phantom, "log_ranges", "phantom."), base, "phantom.log_ranges", log=True)
    for key in set(ranges) & set(log_ranges):
        raise ValueError(f"phantom.log_ranges.{key}: also in phantom.ranges")
    either_side = phantom.get("either_side", [])
    if not isinstance(either_side, list) or not all(isinstance(k, str) for k in either_side):
        raise ValueError(f"phantom.either_side: expected an array of 'section.key' names, got {either_side!r}")
    for key in either_side:
        if key not in ranges and key not in log_ranges:
            raise ValueError(f"phantom.either_side.{key}: not a key of phantom.ranges or phantom.log_ranges")
        if key in ranges and all(isinstance(v, int) for v in ranges[key]):
            raise ValueError(f"phantom.either_side.{key}: an integer range (a count) has no side")
    if kind == "session" and "target" not in base:
        raise ValueError(f"phantom.base: a session campaign needs a phantom with a [target], {base_name!r} has none")

    pose = _table(d, "pose")
    _check_keys(pose, {"shift_mm", "yaw_deg"}, "pose.")
    shift = _option(pose.get("shift_mm", 0.0), "nonneg", "pose.shift_mm")
    yaw = _option(pose.get("yaw_deg", 0.0), "nonneg", "pose.yaw_deg")

    breathing = _table(d, "breathing")
    _check_keys(breathing, {"enabled"}, "breathing.")
    if breathing.get("enabled", False) is not False:
        raise ValueError("breathing.enabled: breathing is not simulated yet (the section is reserved); must be false")

    given = _table(d, kind)
    _check_keys(given, _KIND_OPTIONS[kind], f"{kind}.")
    options = {k: _option(given.get(k, default), t, f"{kind}.{k}") for k, (default, t) in _KIND_OPTIONS[kind].items()}
    if kind == "registration" and options["mode"] != "ideal":
        raise ValueError(
            f"registration.mode: campaigns run the 'ideal' registration trial (whole tactile "
            f"scans on the cell: kind = 'session'), got {options['mode']!r}"
        )
    if kind == "registration" and options["drop_lines"] > 7:
        raise ValueError(
            f"registration.drop_lines: at most 7 of the template's 8 rib lines, got {options['drop_lines']}"
        )

    variants = _variants(d.get("variants"), kind)
    for v in variants:
        if v.weights is not None and not (spec_dir / v.weights).is_file():
            raise ValueError(f"variants.{v.name}.weights: {v.weights!r} is not a file")
    variants = tuple(
        Variant(v.name, v.detector, None if v.weights is None else str((spec_dir / v.weights).resolve()), v.cpd)
        for v in variants
    )
    return CampaignSpec(
        d.get("name", ""),
        d.get("description", ""),
        kind,
        trials,
        seed,
        tuple(fidelity),
        base_name,
        base,
        ranges,
        log_ranges,
        shift,
        yaw,
        options,
        variants,
        copy.deepcopy(d),
        tuple(either_side),
    )


def load_campaign_spec(path: str | Path) -> CampaignSpec:
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"SPEC: {path} is not a file")
    try:
        with open(path, "rb") as f:
            d = tomllib.load(f)
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"SPEC: {path} is not valid TOML: {exc}") from None
    return campaign_spec_from_dict(d, path.resolve().parent)


# --- what a trial draws -------------------------------------------------------------------------------


def _draw(rng: np.random.Generator, lo, hi, log: bool):
    if isinstance(lo, int) and isinstance(hi, int) and not log:
        return int(rng.integers(lo, hi + 1))
    if log:
        return float(math.exp(rng.uniform(math.log(lo), math.log(hi))))
    return float(rng.uniform(lo, hi))


def draw_phantom(spec: CampaignSpec, seed: int):
    """(PhantomSpec, parameters) of the trial with this seed: the base phantom with the ranged keys drawn
    and the pose moved (see the module docstring). `parameters` maps each drawn key ("ribs.pitch_mm", ...,
    "pose.dx_mm", "pose.dy_mm", "pose.dyaw_deg") to its value. ValueError if no draw validates."""
    from sim_backend.cell.phantom import phantom_spec_from_dict

    rng = np.random.default_rng([seed, 1])
    last = None
    for _ in range(MAX_PHANTOM_DRAWS):
        d = copy.deepcopy(spec.base_phantom)
        params = {}
        for table, log in ((spec.ranges, False), (spec.log_ranges, True)):
            for key, (lo, hi) in table.items():
                section, _, leaf = key.rpartition(".")
                d[section][leaf] = params[key] = _draw(rng, lo, hi, log)
        for key in spec.either_side:  # after the ranges: a spec without either_side draws as before
            section, _, leaf = key.rpartition(".")
            if rng.random() < 0.5:
                d[section][leaf] = params[key] = -d[section][leaf]
        try:
            phantom_spec_from_dict(d)
        except ValueError as exc:
            last = exc
            continue
        break
    else:
        raise ValueError(f"phantom: no valid phantom in {MAX_PHANTOM_DRAWS} draws of the ranges (last: {last})")
    pose_rng = np.random.default_rng([seed, 2])
    dx, dy = pose_rng.uniform(-spec.pose_shift_mm, spec.pose_shift_mm, 2) if spec.pose_shift_mm else (0.0, 0.0)
    dyaw = pose_rng.uniform(-spec.pose_yaw_deg, spec.pose_yaw_deg) if spec.pose_yaw_deg else 0.0
    d["pose"] = {
        **d["pose"],
        "x_mm": d["pose"]["x_mm"] + dx,
        "y_mm": d["pose"]["y_mm"] + dy,
        "yaw_deg": d["pose"]["yaw_deg"] + dyaw,
    }
    if spec.pose_shift_mm:
        params["pose.dx_mm"], params["pose.dy_mm"] = float(dx), float(dy)
    if spec.pose_yaw_deg:
        params["pose.dyaw_deg"] = float(dyaw)
    return phantom_spec_from_dict(d), params
