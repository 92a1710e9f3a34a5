"""`run_control_bench` end to end, briefly (1 s of control, 1 s of reference): the numbers exist and are
consistent with each other. No speed is asserted (the machine is shared); the command measures it."""
import json

import pytest

from rus_service.control.bench import run_control_bench

KEYS = ("cycles", "late_cycles", "miss_rate", "compute_us_p50", "compute_us_p99", "period_jitter_us_p99",
        "reference_miss_rate")


def test_control_bench_reports_the_issue_keys_for_both_loops():
    result = run_control_bench(seconds=1.0, reference_seconds=1.0)
    json.dumps(result)                                         # JSON-able
    assert all(key in result for key in KEYS)
    assert result["cycles"] == 1000 and result["reference_cycles"] == 1000
    assert 0 <= result["late_cycles"] <= result["cycles"]
    assert result["miss_rate"] == result["late_cycles"] / result["cycles"]
    assert 0.0 <= result["reference_miss_rate"] <= 1.0
    assert 0 < result["compute_us_p50"] <= result["compute_us_p99"]
    assert result["compute_us_p50"] < result["cycle_us_p50"]  # the compute is part of the cycle
    assert result["period_jitter_us_p99"] >= 0
    assert result["termination"] == "session_closed" and result["reference_termination"] == "session_closed"
    assert set(result["granted"]) == {"sched_fifo", "cpu", "mlockall", "blas_threads"}
    assert result["granted"]["blas_threads"]["granted"]


def test_control_bench_refuses_bad_durations():
    with pytest.raises(ValueError, match="seconds"):
        run_control_bench(seconds=0)
    with pytest.raises(ValueError, match="reference_seconds"):
        run_control_bench(seconds=1.0, reference_seconds=float("nan"))
