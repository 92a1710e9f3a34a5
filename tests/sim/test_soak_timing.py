"""The soak's control-timing histogram (sim_backend/bench/soak.py `CycleTimes`): percentiles from 1 us bins
(the upper edge of the bin), late cycles beyond the 1 ms cycle, and the keys the JSON names."""

from sim_backend.bench.soak import CycleTimes


def test_percentiles_are_the_bins_upper_edges_and_late_cycles_count_beyond_the_cycle():
    times = CycleTimes()
    for _ in range(98):
        times.add(20.5e-6)  # bin 20: upper edge 21 us
    times.add(300.2e-6)
    times.add(2.5e-3)  # late
    assert times.percentiles("compute_cpu") == {
        "compute_cpu_p50_us": 21.0,
        "compute_cpu_p99_us": 301.0,
        "compute_cpu_max_us": 2500.0,
    }
    summary = times.summary()
    assert summary["cycles"] == 100 and summary["late_cycles"] == 1 and summary["compute_p50_us"] == 21.0
    times.reset()
    assert times.summary() == {
        "cycles": 0,
        "compute_p50_us": None,
        "compute_p99_us": None,
        "compute_max_us": None,
        "late_cycles": 0,
    }
