"""Loop statistics every service publishes once a second, so that every loop's timing is visible.

Latencies and execution times are counted in a fixed histogram from the
service's start, so p50/p99/max cover the whole run (a five-minute benchmark
is five minutes, not its last few seconds) and both adding a sample and
summarising cost microseconds: the summary is taken inside the realtime
loops. Counters (misses, drops, rejects) only grow.
"""

from __future__ import annotations

import math

import numpy as np

_FINE_US, _FINE_STEP_US = 2_000, 1
_MID_US, _MID_STEP_US = 100_000, 50
_COARSE_US, _COARSE_STEP_US = 10_000_000, 10_000
_N_FINE = _FINE_US // _FINE_STEP_US
_N_MID = (_MID_US - _FINE_US) // _MID_STEP_US
_N_COARSE = (_COARSE_US - _MID_US) // _COARSE_STEP_US
N_BINS = _N_FINE + _N_MID + _N_COARSE + 1
"""1 µs bins up to 2 ms, 50 µs bins up to 100 ms, 10 ms bins up to 10 s, one bin beyond."""

_UPPER_EDGE_MS = np.concatenate((
    (np.arange(_N_FINE) + 1) * _FINE_STEP_US,
    _FINE_US + (np.arange(_N_MID) + 1) * _MID_STEP_US,
    _MID_US + (np.arange(_N_COARSE) + 1) * _COARSE_STEP_US,
    [math.inf],
)) * 1e-3


class LatencyHistogram:
    """Every sample of one latency since start, in seconds, binned (1 µs resolution below 2 ms)."""

    def __init__(self) -> None:
        self._counts = np.zeros(N_BINS, dtype=np.int64)
        self.count = 0
        self.max_s = 0.0

    def add(self, seconds: float) -> None:
        us = seconds * 1e6
        if us < _FINE_US:
            k = int(us) // _FINE_STEP_US if us > 0 else 0
        elif us < _MID_US:
            k = _N_FINE + int(us - _FINE_US) // _MID_STEP_US
        elif us < _COARSE_US:
            k = _N_FINE + _N_MID + int(us - _MID_US) // _COARSE_STEP_US
        else:
            k = N_BINS - 1
        self._counts[k] += 1
        self.count += 1
        if seconds > self.max_s:
            self.max_s = seconds

    def percentile_ms(self, q: float) -> float:
        """Upper edge of the bin that holds the ``q`` quantile (0 < q ≤ 1): a bound, never an underestimate."""
        k = int(np.searchsorted(np.cumsum(self._counts), q * self.count))
        return min(float(_UPPER_EDGE_MS[k]), self.max_s * 1e3)

    def summary(self) -> dict[str, float | int | None]:
        """``{"n", "p50_ms", "p99_ms", "max_ms"}`` over every sample so far."""
        if not self.count:
            return {"n": 0, "p50_ms": None, "p99_ms": None, "max_ms": None}
        return {"n": self.count, "p50_ms": self.percentile_ms(0.5), "p99_ms": self.percentile_ms(0.99),
                "max_ms": self.max_s * 1e3}


class LoopStats:
    """Named latency histograms and counters of one service loop."""

    def __init__(self, service: str) -> None:
        self.service = service
        self.latencies: dict[str, LatencyHistogram] = {}
        self.counters: dict[str, int] = {}
        self.values: dict[str, float | int | str | None] = {}

    def latency(self, name: str, seconds: float) -> None:
        histogram = self.latencies.get(name)
        if histogram is None:  # not setdefault: that would build (and zero) a 40 kB histogram per sample
            histogram = self.latencies[name] = LatencyHistogram()
        histogram.add(seconds)

    def link(self, name: str, header, now_wall_ns: int) -> int:
        """Record a message's time from its sender's wall stamp (``header.wall_ns``) to its
        arrival here (``header.rx_wall_ns``, else ``now_wall_ns``); the arrival time.

        A message its sender did not stamp is not timed."""
        arrived = header.rx_wall_ns or now_wall_ns
        if header.wall_ns:
            self.latency(name, max(arrived - header.wall_ns, 0) * 1e-9)
        return arrived

    def count(self, name: str, n: int = 1) -> None:
        self.counters[name] = self.counters.get(name, 0) + n

    def over_budget(self, name: str, seconds: float, budget_s: float) -> bool:
        """Count ``name`` if ``seconds`` is over ``budget_s``; True for the first one counted (the
        caller logs it, with who was too slow), False for every later one and within budget."""
        if seconds <= budget_s:
            return False
        first = not self.counters.get(name)
        self.count(name)
        return first

    def snapshot(self) -> dict:
        """A plain map for msgpack: service, counters, values and latency summaries."""
        return {
            "service": self.service,
            "counters": dict(self.counters),
            "values": dict(self.values),
            "latency": {name: w.summary() for name, w in self.latencies.items()},
        }
