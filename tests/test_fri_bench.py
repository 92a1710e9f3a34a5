"""The FRI bench runs end to end (client here, emulator in its own process, real time); no timing asserted."""
import json

import pytest

from rus_service.hal.fri.bench import run_fri_bench


def test_bench_returns_the_documented_numbers():
    result = run_fri_bench(seconds=0.5, send_period_ms=2, version="1.14")
    json.dumps(result)
    for key in ("cycles", "answered", "late_answers", "rtt_us_p50", "rtt_us_p99", "client_us_p50", "client_us_p99"):
        assert key in result
    assert result["cycles"] == 250
    assert 0 < result["answered"] <= result["cycles"]
    assert result["late_answers"] <= result["answered"]
    assert 0 < result["client_us_p50"] <= result["client_us_p99"]
    assert 0 < result["rtt_us_p50"] <= result["rtt_us_p99"]
    assert result["emulator_rejected"] == {}


def test_bench_rejects_bad_arguments():
    with pytest.raises(ValueError, match="seconds"):
        run_fri_bench(seconds=0)
    with pytest.raises(ValueError, match="version"):
        run_fri_bench(seconds=1, version="2.6")
