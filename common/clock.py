"""Wall clocks for the service shells only: numerics never read one, they are given the time."""

from __future__ import annotations

import time


class MonotonicClock:
    """Monotonic nanoseconds for pacing and latency; wall nanoseconds for stamps across processes."""

    def now_ns(self) -> int:
        return time.monotonic_ns()

    def wall_ns(self) -> int:
        return time.time_ns()

    def sleep_until(self, t_ns: int) -> None:
        """Sleep until monotonic time ``t_ns`` (returns at once if it has passed)."""
        delay = (t_ns - time.monotonic_ns()) * 1e-9
        if delay > 0:
            time.sleep(delay)
