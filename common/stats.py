"""Loop statistics every service publishes once a second (STYLE.md §11).

Latencies and execution times are kept in a bounded window and summarised as
p50/p99/max; counters (misses, drops, rejects) only grow.
"""

from __future__ import annotations

from collections import deque

import numpy as np

WINDOW = 20000


class LatencyWindow:
    """The last WINDOW samples of one latency, in seconds."""

    def __init__(self) -> None:
        self._values: deque[float] = deque(maxlen=WINDOW)
        self.count = 0

    def add(self, seconds: float) -> None:
        self._values.append(seconds)
        self.count += 1

    def summary(self) -> dict[str, float | int]:
        """``{"n", "p50_ms", "p99_ms", "max_ms"}`` over the window (n counts every sample)."""
        if not self._values:
            return {"n": self.count, "p50_ms": None, "p99_ms": None, "max_ms": None}
        v = np.fromiter(self._values, dtype=float) * 1e3
        return {"n": self.count, "p50_ms": float(np.percentile(v, 50)), "p99_ms": float(np.percentile(v, 99)),
                "max_ms": float(v.max())}


class LoopStats:
    """Named latency windows and counters of one service loop."""

    def __init__(self, service: str) -> None:
        self.service = service
        self.latencies: dict[str, LatencyWindow] = {}
        self.counters: dict[str, int] = {}
        self.values: dict[str, float | int | str | None] = {}

    def latency(self, name: str, seconds: float) -> None:
        self.latencies.setdefault(name, LatencyWindow()).add(seconds)

    def count(self, name: str, n: int = 1) -> None:
        self.counters[name] = self.counters.get(name, 0) + n

    def snapshot(self) -> dict:
        """A plain map for msgpack: service, counters, values and latency summaries."""
        return {
            "service": self.service,
            "counters": dict(self.counters),
            "values": dict(self.values),
            "latency": {name: w.summary() for name, w in self.latencies.items()},
        }
