"""The perception commands register under the shared `rus` groups and parse their options."""

import argparse

from sim_backend.cli_perception import (
    cmd_calibrate_temporal,
    cmd_eval_bone,
    cmd_eval_template,
    cmd_train_bone,
    register_perception,
)


def _parser():
    parser = argparse.ArgumentParser(prog="rus")
    sub = parser.add_subparsers(dest="command", required=True)
    groups = {
        name: sub.add_parser(name).add_subparsers(dest=f"{name}_command", required=True)
        for name in ("train", "eval", "calibrate")
    }
    register_perception(groups)
    groups["eval"].add_parser("registration")  # other areas add theirs to the same groups
    return parser


def test_commands_parse():
    p = _parser()
    a = p.parse_args(["train", "bone", "--seed", "3", "--out", "w.pt"])
    assert (a.func, a.seed, a.out, a.lines, a.data_cache, a.fidelity) == (cmd_train_bone, 3, "w.pt", 96, None, "ideal")
    a = p.parse_args(["eval", "bone", "--json", "--phantom", "mine.toml"])
    assert (a.func, a.json, a.phantom, a.weights, a.lines) == (cmd_eval_bone, True, "mine.toml", None, 10)
    a = p.parse_args(["eval", "template", "--json"])
    assert (a.func, a.phantom) == (cmd_eval_template, "C")
    a = p.parse_args(["calibrate", "temporal", "--json", "--write-config", "rus.toml"])
    assert (a.func, a.write_config, a.random) == (cmd_calibrate_temporal, "rus.toml", 3)
    assert p.parse_args(["eval", "registration"]).eval_command == "registration"
