"""Evaluations never die of one trial (sim_backend/eval/trials.py): a trial that raises is recorded with its
seed, reason and traceback, the others go on, failures are counted in the JSON, and `rus eval ...` exits 0
when it could run, 1 only if every trial failed."""

from __future__ import annotations

import argparse

from sim_backend.cell.phantom import PhantomSpec, load_phantom_spec
from sim_backend.eval.trials import Guarded, exit_code, split_failures


def test_a_raising_trial_is_recorded_and_the_others_go_on():
    guarded = Guarded(load_phantom_spec, lambda name: f"seed-of-{name}")
    ran, failed = split_failures([guarded(name) for name in ("A", "no-such-phantom", "C")])
    assert [spec.name for spec in ran] == ["A", "C"] and all(isinstance(s, PhantomSpec) for s in ran)
    assert len(failed) == 1
    f = failed[0]
    assert f["seed"] == "seed-of-no-such-phantom"
    assert f["reason"].startswith("ValueError: ") and "no-such-phantom" in f["reason"]
    assert "Traceback (most recent call last)" in f["traceback"] and "load_phantom_spec" in f["traceback"]
    assert exit_code({"trials": 3, "failed_trials": 1}) == 0
    assert exit_code({"trials": 3, "failed_trials": 3}) == 1
    assert exit_code({"trials": 3, "failed_trials": 0}) == 0


def test_eval_registration_and_session_record_every_failed_trial_and_exit_1_when_all_failed(capsys):
    import json

    from sim_backend.cli import cmd_eval_registration, cmd_eval_session

    args = argparse.Namespace(
        mode="cell",
        phantom="no-such-phantom",
        trials=2,
        seed=5,
        workers=1,
        fidelity="ideal",
        no_respiration_compensation=False,
    )
    assert cmd_eval_registration(args) == 1
    out = json.loads(capsys.readouterr().out)
    assert out["trials"] == 2 and out["failed_trials"] == 2
    assert [f["seed"] for f in out["trial_failures"]] == [5, 6]
    assert all("no-such-phantom" in f["reason"] and f["traceback"] for f in out["trial_failures"])
    assert out["translation_mm"] == {"mean": None, "max": None}
    args = argparse.Namespace(
        phantom="no-such-phantom",
        trials=2,
        seed=0,
        workers=1,
        fidelity="ideal",
        no_respiration_compensation=False,
        phantoms=None,
    )
    assert cmd_eval_session(args) == 1
    out = json.loads(capsys.readouterr().out)
    assert out["failed_trials"] == 2 and out["done"] == 0 and out["plan_refused"] == {}


def test_bone_eval_lines_that_raise_are_recorded_and_scored_without():
    from sim_backend.cell.phantom_random import random_sweep_conditions
    from sim_backend.eval.bone_eval import NOT_PHANTOMS
    from sim_backend.training.training_data import LineJob, simulate_lines

    spec = load_phantom_spec("A")
    bad = LineJob("no-such-phantom", 1_000_000, random_sweep_conditions(1_000_000, spec))
    failures: list = []
    lines = simulate_lines([bad, bad], workers=1, failures=failures)
    assert [l.outcome.startswith("error: ValueError") for l in lines] == [True, True]
    assert [f["seed"] for f in failures] == [1_000_000, 1_000_000] and failures[0]["traceback"]
    from rus_service.perception.shipped import load_shipped_classifier
    from sim_backend.eval.bone_eval import evaluate_bone

    result = evaluate_bone(load_shipped_classifier(), {"bad": lines}, bench_n=5)
    assert result["phantoms_without_lines"] == ["bad"] and "bad" not in result
    assert result["trials"] == 2 and result["failed_trials"] == 2 and exit_code(result) == 1
    assert "trial_failures" in NOT_PHANTOMS
