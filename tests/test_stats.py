"""Loop statistics: whole-run latency histograms (common.stats)."""

from __future__ import annotations

import numpy as np

from common.stats import LoopStats


def test_loop_statistics_cover_every_sample_to_a_microsecond() -> None:
    """p50/p99 from the histogram bound numpy's percentiles from above by at most one bin; max is exact."""
    rng = np.random.default_rng(7)
    samples = np.concatenate((rng.exponential(3e-4, 60000), [0.0, 0.05, 12.0]))  # incl. a 50 ms and a 12 s stall
    stats = LoopStats("test")
    for x in samples.tolist():
        stats.latency("lat", x)
    summary = stats.snapshot()["latency"]["lat"]
    assert summary["n"] == samples.shape[0]
    assert summary["max_ms"] == samples.max() * 1e3
    for key, q in (("p50_ms", 50), ("p99_ms", 99)):
        exact = float(np.percentile(samples, q, method="inverted_cdf")) * 1e3
        assert exact <= summary[key] <= exact + 1e-3


def test_no_samples_summarise_as_none() -> None:
    stats = LoopStats("test")
    stats.latency("lat", 1e-3)
    stats.latencies["empty"] = type(stats.latencies["lat"])()
    assert stats.snapshot()["latency"]["empty"] == {"n": 0, "p50_ms": None, "p99_ms": None, "max_ms": None}


def test_the_wakeup_stall_probe_tells_a_stall_of_one_core_from_a_stall_of_all() -> None:
    """benchmarks/wakeup_stalls.py: only a stall over 5 ms with no overlapping stall elsewhere is 'alone'."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "wakeup_stalls.py"
    spec = importlib.util.spec_from_file_location("wakeup_stalls", path)
    probe = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(probe)
    late = {0: [(1.000, 0.050), (2.000, 0.008), (3.000, 0.002)],  # (start s, length s)
            1: [(1.010, 0.020), (5.000, 0.004)]}
    out = probe.summary(late, 60.0)
    assert out["cpu0"] == {"late_over_1ms_per_min": 3.0, "worst_ms": 50.0, "alone_over_5ms": 1, "alone_worst_ms": 8.0}
    assert out["cpu1"] == {"late_over_1ms_per_min": 2.0, "worst_ms": 20.0, "alone_over_5ms": 0, "alone_worst_ms": 0.0}
