"""`rus eval speed`: bad input refused naming the field, the shortened session lines, the paper comparison of a
curve point, and (slow) a tiny curve on the simulated cell."""

import numpy as np
import pytest

from rus_service.cli import main
from rus_service.planning.scan_template import load_scan_template
from rus_service.seed_paper import PAPER
from sim_backend.eval.speed_eval import (
    TactileOptions,
    check_speeds,
    eval_speed,
    fastest_beating,
    paper_misses,
    shortened,
)


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"speeds_mm_s": []}, "speeds_mm_s"),
        ({"speeds_mm_s": [5, 30]}, "speeds_mm_s"),
        ({"speeds_mm_s": [5, 5]}, "speeds_mm_s"),
        ({"speeds_mm_s": ["fast"]}, "speeds_mm_s"),
        ({"speeds_mm_s": [float("nan")]}, "speeds_mm_s"),
        ({"lines": 0}, "lines"),
        ({"length_mm": 5.0}, "length_mm"),
        ({"trials": 0}, "trials"),
        ({"seed": 0}, "seed"),  # a training seed
        ({"seed": 1_000_005}, "seed"),  # the bone lines' held-out seeds
        ({"session_lines": 1}, "session_lines"),
        ({"length_fraction": 0.1}, "length_fraction"),
        ({"workers": 0}, "workers"),
        ({"parts": ["bone", "pose"]}, "parts"),
    ],
)
def test_bad_input_is_refused_naming_the_field_before_anything_runs(kwargs, field):
    with pytest.raises(ValueError, match=f"^{field}:"):
        eval_speed(**kwargs)


def test_the_command_refuses_a_bad_speed_with_exit_status_2(capsys):
    assert main(["eval", "speed", "--json", "--speeds-mm-s", "5,40"]) == 2
    assert "speeds_mm_s" in capsys.readouterr().err


def test_speeds_are_sorted_and_tactile_options_checked():
    assert check_speeds(["10", 2.5]) == [2.5, 10.0]
    with pytest.raises(ValueError, match="^speed_m_s:"):
        TactileOptions(speed_m_s=0.1)
    tactile = TactileOptions(speed_m_s=0.01, lines=4)
    assert tactile.session_options().speed_m_s == 0.01
    kept = [line.name for line in tactile.scan_template().of_kind("parallel")]
    assert kept == ["P1", "P3", "P6", "P8"]  # both sides of the sternum
    assert [line.name for line in TactileOptions(lines=2).scan_template().of_kind("parallel")] == ["P1", "P8"]
    assert TactileOptions().scan_template() == load_scan_template()


def test_shortened_lines_keep_their_middle_and_direction():
    template = load_scan_template()
    short = shortened(template, 0.5)
    assert shortened(template, 1.0) == template
    for a, b in zip(template.lines, short.lines):
        if a.kind != "parallel":
            assert a == b
            continue
        sa, ea, sb, eb = (np.array(x) for x in (a.start_uv, a.end_uv, b.start_uv, b.end_uv))
        np.testing.assert_allclose((sa + ea) / 2, (sb + eb) / 2)
        np.testing.assert_allclose(eb - sb, 0.5 * (ea - sa))


def _point(speed, acc=(95.0, 93.0, 85.0), shift=(0.5, 0.6, 1.0), trans=1.0, rot=0.2, failures=0):
    bone = {name: {"accuracy": a, "centroid_shift_mm": s} for name, a, s in zip(("A", "B", "stiff"), acc, shift)}
    reg = {
        "translation_mm": {"mean": trans},
        "rotation_deg": {"mean": rot},
        "path_mnnd_mm": {"mean": 1.0},
        "path_hausdorff_mm": {"mean": 1.5},
        "failures": failures,
        "silent_failures": 0,
        "failed_trials": 0,
        "plan_refused": {},
    }
    point = {"speed_mm_s": speed, "bone": bone, "registration": reg}
    point["misses"] = paper_misses(point)
    point["beats_paper"] = not point["misses"]
    return point


def test_a_point_beats_the_paper_only_on_every_figure():
    assert _point(5.0)["misses"] == []
    paper_a = PAPER["bone_accuracy_pct"][0]
    assert _point(5.0, acc=(paper_a - 0.01, 93.0, 85.0))["misses"] == ["bone accuracy A"]
    assert _point(5.0, shift=(0.5, 0.6, 3.4))["misses"] == ["bone centroid shift stiff"]
    assert _point(5.0, trans=3.39)["misses"] == ["registration translation_mm"]
    assert _point(5.0, rot=0.59)["misses"] == ["registration rotation_deg"]
    assert _point(5.0, failures=1)["misses"] == ["registration failures"]
    assert paper_misses({"bone": {"A": None, "B": None, "stiff": None}})[0] == "bone A: no completed line"


def test_the_fastest_speed_beating_the_paper():
    curve = [_point(2.5), _point(5.0), _point(7.5, trans=4.0), _point(10.0)]
    assert fastest_beating(curve) == (10.0, False)
    assert fastest_beating(curve[:2]) == (5.0, True)
    assert fastest_beating([_point(5.0, trans=4.0)]) == (None, None)


@pytest.mark.slow
@pytest.mark.timeout(1200)
def test_a_tiny_curve_on_the_bench_cell():
    """2 speeds, 1 short bone line per phantom, 1 registration trial with 4 half-length lines."""
    result = eval_speed(
        "bench", [5.0, 10.0], lines=1, length_mm=40.0, trials=1, session_lines=4, length_fraction=0.5, workers=2
    )
    assert [p["speed_mm_s"] for p in result["curve"]] == [5.0, 10.0]
    slow, fast = (p["registration"] for p in result["curve"])
    assert slow["trials"] == 1 and slow["failed_trials"] == 0
    # twice the speed: the lines take about half the robot time (the approach and lift do not scale)
    assert 0.4 < fast["tactile_robot_s"]["mean"] / slow["tactile_robot_s"]["mean"] < 0.8
    for p in result["curve"]:
        assert set(p["bone"]) >= {"A", "B", "stiff"}
        assert p["beats_paper"] == (not p["misses"])
    assert result["profile"]["name"] == "bench"
