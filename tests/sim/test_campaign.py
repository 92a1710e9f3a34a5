"""Evaluation campaigns (sim_backend/campaign, `rus eval campaign`): the spec's refusals, the seeds and draws,
the bootstrap intervals on synthetic data with a known mean, the local and Ray executors giving identical
per-trial metrics, a raising trial recorded while the campaign goes on, and a resume after SIGKILL.

The campaigns here run the cheap `ideal` registration trial (sweeps sampled from the ground truth) on
randomised phantoms with a small point budget; a 20-trial campaign of the shipped spec is opt-in (-m slow).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from sim_backend.campaign.executors import LocalExecutor, RayExecutor
from sim_backend.campaign.runner import TRIALS_FILE, read_records, run_campaign
from sim_backend.campaign.spec import campaign_spec_from_dict, draw_phantom, load_campaign_spec, trial_seed
from sim_backend.campaign.summary import bootstrap_ci, summarise, write_summary
from sim_backend.campaign.trials import execute_trial

REPO = Path(__file__).resolve().parents[2]
SHIPPED_SPEC = REPO / "sim_backend" / "campaign" / "specs" / "registration_random.toml"

SPEC = """
format = "rus-campaign-1"
name = "test campaign"
kind = "registration"
trials = {trials}
master_seed = 7

[phantom]
base = "A"
[phantom.ranges]
"ribs.pitch_mm" = [28.0, 34.0]
"soft.over_bone_mm" = [6.0, 10.0]
"ribs.count" = [4, 5]
[pose]
shift_mm = 20.0
yaw_deg = 10.0
[registration]
n_data = 400
{variants}
"""
ONE_VARIANT = '[[variants]]\nname = "default"\n'
BAD_VARIANT = ONE_VARIANT + '[[variants]]\nname = "bad-w"\ncpd = { w = 1.5 }\n'


def write_spec(path: Path, trials: int, variants: str = ONE_VARIANT) -> Path:
    path.write_text(SPEC.format(trials=trials, variants=variants))
    return path


def spec_dict(**changes) -> dict:
    import tomllib

    d = tomllib.loads(SPEC.format(trials=3, variants=ONE_VARIANT))
    for dotted, value in changes.items():
        *path, leaf = dotted.split("/")
        t = d
        for p in path:
            t = t[p]
        t[leaf] = value
    return d


def summary_of(out: Path) -> str:
    return (out / "summary.json").read_text()


# --- the spec ----------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "changes, key",
    [
        ({"colour": "blue"}, "colour: unknown key"),
        ({"phantom/ranges/ribs.flavour_mm": [1.0, 2.0]}, "phantom.ranges.ribs.flavour_mm: unknown key"),
        ({"phantom/ranges/target.depth_mm": [15.0, 20.0]}, "phantom.ranges.target.depth_mm: unknown key"),
        ({"phantom/ranges/ribs.pitch_mm": [34.0, 28.0]}, "phantom.ranges.ribs.pitch_mm: empty range"),
        ({"phantom/ranges/ribs.pitch_mm": []}, "phantom.ranges.ribs.pitch_mm: expected [min, max]"),
        ({"trials": -3}, "trials: expected an integer >= 1"),
        ({"registration/n_data": -400}, "registration.n_data: expected an integer >= 1"),
        ({"registration/drop_lines": -1}, "registration.drop_lines: expected an integer >= 0"),
        ({"pose/shift_mm": -1.0}, "pose.shift_mm: must be >= 0"),
        ({"pose/roll_deg": 3.0}, "pose.roll_deg: unknown key"),
        ({"variants": [{"name": "a", "weights": "x.pt"}]}, "variants[0].weights: unknown key"),
        ({"variants": [{"name": "a", "cpd": {"colour": 1}}]}, "variants[0].cpd.colour: unknown key"),
        ({"variants": [{"name": "a"}, {"name": "a"}]}, "variants[1].name: 'a' given twice"),
        ({"format": "rus-campaign-0"}, "format: expected 'rus-campaign-1'"),
        ({"kind": "dance"}, "kind: must be one of"),
        ({"breathing": {"enabled": True}}, "breathing.enabled: breathing is not simulated yet"),
        ({"fidelity": []}, "fidelity: expected a profile name"),
    ],
)
def test_spec_refuses_naming_the_key(changes, key):
    with pytest.raises(ValueError) as err:
        campaign_spec_from_dict(spec_dict(**changes))
    assert str(err.value).startswith(key), str(err.value)


def test_seeds_depend_on_master_seed_and_index_only_and_draws_stay_in_range():
    spec = campaign_spec_from_dict(spec_dict())
    more = campaign_spec_from_dict(spec_dict(trials=30))
    assert [trial_seed(7, i) for i in range(3)] == [trial_seed(7, i) for i in range(3)]
    assert len({trial_seed(7, i) for i in range(100)}) == 100
    assert trial_seed(7, 0) != trial_seed(8, 0)
    assert more.keys()[:3] == spec.keys() == [(0, "default", None), (1, "default", None), (2, "default", None)]
    for i in range(10):
        ph, params = draw_phantom(spec, trial_seed(7, i))
        assert (ph, params) == draw_phantom(more, trial_seed(7, i))
        assert 28.0 <= params["ribs.pitch_mm"] <= 34.0 and abs(ph.rib_pitch_m * 1e3 - params["ribs.pitch_mm"]) < 1e-9
        assert params["ribs.count"] in (4, 5) and ph.rib_count == params["ribs.count"]
        assert abs(params["pose.dx_mm"]) <= 20.0 and abs(params["pose.dyaw_deg"]) <= 10.0
        assert abs(ph.pose_x_m * 1e3 - (550.0 + params["pose.dx_mm"])) < 1e-9


# --- the intervals ----------------------------------------------------------------------------------------


def test_bootstrap_ci_covers_a_known_mean_at_about_the_stated_level():
    rng = np.random.default_rng(0)
    true_mean, sigma, n = 2.5, 0.8, 60
    covered, widths = 0, []
    for k in range(300):
        data = rng.normal(true_mean, sigma, n)
        lo, hi = bootstrap_ci(data, np.random.default_rng(k), n_boot=1000)
        covered += lo <= true_mean <= hi
        widths.append(hi - lo)
    assert 0.90 <= covered / 300 <= 0.98  # 95 % nominal; the percentile bootstrap is slightly narrow
    assert np.mean(widths) == pytest.approx(2 * 1.96 * sigma / np.sqrt(n), rel=0.1)
    assert bootstrap_ci([1.0], np.random.default_rng(0)) is None


def test_summary_on_synthetic_records_recovers_means_and_paired_difference():
    spec = campaign_spec_from_dict(spec_dict(trials=200, variants=[{"name": "a"}, {"name": "b"}]))
    rng = np.random.default_rng(1)

    def centred(std):  # sample mean exactly 0: the known means below are exact
        x = rng.normal(0.0, std, 200)
        return x - x.mean()

    base = 3.0 + centred(1.0)  # per-trial (phantom) spread, shared by the pair
    values = {"a": base + centred(0.1), "b": base + 0.5 + centred(0.1)}
    records = [
        {
            "key": f"{i}/{name}/-",
            "index": i,
            "variant": name,
            "fidelity": None,
            "failure": None,
            "phantom": {"ribs.pitch_mm": 30.0},
            "metrics": {"registration_translation_mm": values[name][i]},
        }
        for i in range(200)
        for name in ("a", "b")
    ]
    s = summarise(spec, records[::-1])  # order of the records does not matter
    a, b = (g["metrics"]["registration_translation_mm"] for g in s["groups"])
    for g, mean in ((a, 3.0), (b, 3.5)):
        assert g["mean"] == pytest.approx(mean) and g["ci95"][0] <= mean <= g["ci95"][1] and g["n"] == 200
        assert g["ci95"][1] - g["ci95"][0] == pytest.approx(2 * 1.96 / np.sqrt(200), rel=0.15)
        assert g["paper"] == [3.38, 3.58]  # rus_service.seed_paper.PAPER beside it
    d = s["paired"][0]["metrics"]["registration_translation_mm"]
    assert d["n_pairs"] == 200 and d["mean_diff"] == pytest.approx(0.5) and d["ci95"][0] <= 0.5 <= d["ci95"][1]
    assert d["ci95"][1] - d["ci95"][0] < 0.1  # pairing removes the phantom-to-phantom spread (std 1)
    assert s == summarise(spec, records)


# --- executors, failures, resume -----------------------------------------------------------------------


@pytest.fixture(scope="module")
def local_run(tmp_path_factory):
    """An uninterrupted 3-trial campaign on the local executor (2 processes)."""
    d = tmp_path_factory.mktemp("campaign")
    spec = load_campaign_spec(write_spec(d / "spec.toml", 3))
    stats = run_campaign(spec, d / "local", LocalExecutor(2), progress=False, plots=False)
    return spec, d / "local", stats


def test_local_campaign_writes_records_and_summary(local_run, tmp_path):
    spec, out, stats = local_run
    records = read_records(out / TRIALS_FILE)
    assert stats["ran"] == 3 and stats["failed"] == 0 and stats["lost"] == 0
    assert sorted(r["key"] for r in records) == ["0/default/-", "1/default/-", "2/default/-"]
    for r in records:
        assert r["seed"] == trial_seed(7, r["index"]) and r["failure"] is None and r["wall_s"] > 0
        assert set(r["phantom"]) == {
            "ribs.pitch_mm",
            "soft.over_bone_mm",
            "ribs.count",
            "pose.dx_mm",
            "pose.dy_mm",
            "pose.dyaw_deg",
        }
        assert r["metrics"]["refused"] in (0.0, 1.0)
        if not r["metrics"]["refused"]:
            assert r["metrics"]["registration_translation_mm"] < 5.0
    s = json.loads(summary_of(out))
    assert s["groups"][0]["metrics"]["registration_translation_mm"]["paper"] == [3.38, 3.58]
    with_plots = write_summary(spec, records, tmp_path)
    assert {k: v for k, v in with_plots.items() if k != "plots"} == {k: v for k, v in s.items() if k != "plots"}
    assert "plots/registration_translation_mm.png" in with_plots["plots"]
    assert (tmp_path / "summary.html").read_text().count("<img") == len(with_plots["plots"])
    assert all((tmp_path / p).stat().st_size > 1000 for p in with_plots["plots"])


@pytest.mark.long
def test_ray_executor_gives_identical_per_trial_metrics(local_run, tmp_path):
    ray = pytest.importorskip("ray")
    spec, out, _ = local_run
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        stats = run_campaign(spec, tmp_path / "ray", RayExecutor(address=None), progress=False, plots=False)
    finally:
        ray.shutdown()
    assert stats["ran"] == 3 and stats["lost"] == 0
    local = {r["key"]: r for r in read_records(out / TRIALS_FILE)}
    remote = {r["key"]: r for r in read_records(tmp_path / "ray" / TRIALS_FILE)}
    assert local.keys() == remote.keys()
    for key in local:
        assert remote[key]["metrics"] == local[key]["metrics"], key
        assert (remote[key]["seed"], remote[key]["phantom"]) == (local[key]["seed"], local[key]["phantom"])
    assert summary_of(tmp_path / "ray") == summary_of(out)


def test_a_raising_trial_is_recorded_with_its_traceback_and_the_campaign_goes_on(tmp_path):
    spec = load_campaign_spec(write_spec(tmp_path / "spec.toml", 2, BAD_VARIANT))
    stats = run_campaign(spec, tmp_path / "out", LocalExecutor(2), progress=False, plots=False)
    records = {r["key"]: r for r in read_records(tmp_path / "out" / TRIALS_FILE)}
    assert stats["ran"] == 4 and stats["failed"] == 2 and len(records) == 4
    for i in range(2):
        bad, good = records[f"{i}/bad-w/-"], records[f"{i}/default/-"]
        assert bad["failure"].startswith("ValueError: w: outlier weight 1.5")
        assert "register_rigid_cpd" in bad["traceback"] and bad["phantom"] == good["phantom"]
        assert good["failure"] is None and "registration_translation_mm" in good["metrics"]
    s = json.loads(summary_of(tmp_path / "out"))
    assert [f["key"] for f in s["failures"]] == ["0/bad-w/-", "1/bad-w/-"]
    assert s["groups"][1]["failed"] == 2 and s["paired"][0]["metrics"]["refused"]["n_pairs"] == 0


def test_resume_after_sigkill_loses_no_trial_and_runs_none_twice(local_run, tmp_path):
    spec_path = write_spec(tmp_path / "spec.toml", 3)
    out = tmp_path / "out"
    cmd = [
        sys.executable,
        "-m",
        "rus_service.cli",
        "eval",
        "campaign",
        str(spec_path),
        "--out",
        str(out),
        "--workers",
        "1",
        "--no-progress",
        "--no-plots",
    ]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    trials = out / TRIALS_FILE
    deadline = time.monotonic() + 120
    while not (trials.is_file() and trials.read_text().count("\n") >= 1):
        assert proc.poll() is None, proc.stderr.read().decode()
        assert time.monotonic() < deadline
        time.sleep(0.02)
    os.killpg(proc.pid, signal.SIGKILL)  # the CLI and its pool worker
    proc.wait()
    before = read_records(trials)
    assert 1 <= len(before) < 3, "killed too late to test a resume"
    with open(trials, "a") as f:  # and a record torn mid-write
        f.write('{"key": "2/default/-", "metr')
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    stats = json.loads(done.stdout)
    assert stats["skipped"] == len(before) and stats["ran"] == 3 - len(before)
    after = read_records(trials)
    assert sorted(r["key"] for r in after) == ["0/default/-", "1/default/-", "2/default/-"]  # each once
    assert after[: len(before)] == before
    _, reference, _ = local_run
    assert summary_of(out) == summary_of(reference)


def test_a_folder_of_another_campaign_is_refused(local_run, tmp_path):
    _, out, _ = local_run
    other = load_campaign_spec(write_spec(tmp_path / "spec.toml", 3, BAD_VARIANT))
    with pytest.raises(ValueError, match="holds another campaign.*variants"):
        run_campaign(other, out, LocalExecutor(1), progress=False)


@pytest.mark.slow
def test_twenty_trial_registration_campaign_over_randomised_phantoms(tmp_path):
    spec = load_campaign_spec(SHIPPED_SPEC)
    assert spec.trials == 20
    stats = run_campaign(spec, tmp_path / "out", LocalExecutor(2), progress=False)
    assert stats["ran"] == 40 and stats["failed"] == 0 and stats["lost"] == 0
    s = json.loads(summary_of(tmp_path / "out"))
    for g in s["groups"]:
        t = g["metrics"]["registration_translation_mm"]
        assert t["n"] >= 15 and t["ci95"][0] <= t["mean"] <= t["ci95"][1]
    assert s["paired"][0]["metrics"]["registration_translation_mm"]["n_pairs"] >= 15
    print(json.dumps({"wall_s": stats["wall_s"], "trial_s_sum": stats["trial_s_sum"]}))


def test_a_tiny_bone_trial_scores_network_and_baseline_on_the_same_line():
    d = {
        "format": "rus-campaign-1",
        "kind": "bone",
        "trials": 1,
        "master_seed": 3,
        "phantom": {"base": "A", "ranges": {"soft.over_bone_mm": [6.0, 9.0]}},
        "bone": {"n_lines": 1, "length_mm": 30.0},
        "variants": [{"name": "net"}, {"name": "baseline", "detector": "baseline"}],
    }
    spec = campaign_spec_from_dict(d)
    net, base = (execute_trial(spec, k) for k in spec.keys())
    for r in (net, base):
        assert r["failure"] is None, r["traceback"]
        assert 0.0 <= r["metrics"]["bone_accuracy_pct"] <= 100.0 and r["metrics"]["failed_lines"] == 0
        assert 6.0 <= r["phantom"]["soft.over_bone_mm"] <= 9.0 and r["robot_s"] is None
    assert net["seed"] == base["seed"] and net["phantom"] == base["phantom"]


def test_one_trial_re_runs_alone_with_the_metrics_dir_recorded(local_run, capsys):
    from rus_service.cli import main

    spec, out, _ = local_run
    spec_path = out.parent / "spec.toml"
    assert main(["eval", "campaign", str(spec_path), "--out", str(out), "--trial", "1"]) == 0
    (record,) = json.loads(capsys.readouterr().out)["records"]
    assert record["key"] == "1/default/-" and record["metrics_equal_stored"] is True
    assert main(["eval", "campaign", str(spec_path), "--out", str(out), "--trial", "3"]) == 2


@pytest.mark.slow
def test_a_one_trial_session_campaign_runs_a_whole_session_at_the_drawn_pose(tmp_path):
    d = {
        "format": "rus-campaign-1",
        "kind": "session",
        "trials": 1,
        "master_seed": 11,
        "phantom": {"base": "C", "ranges": {"heterogeneity.amplitude": [0.05, 0.15]}},
        "pose": {"shift_mm": 20.0, "yaw_deg": 10.0},
    }
    spec = campaign_spec_from_dict(d)
    stats = run_campaign(spec, tmp_path / "out", LocalExecutor(1), progress=False, plots=False)
    (record,) = read_records(tmp_path / "out" / TRIALS_FILE)
    assert stats["ran"] == 1 and record["failure"] is None, record["traceback"]
    assert record["outcome"] == "DONE" and record["metrics"]["completed"] == 1.0 and record["robot_s"] > 60.0
    assert record["metrics"]["registration_translation_mm"] < 5.0 and "target_mnnd_mm" in record["metrics"]
