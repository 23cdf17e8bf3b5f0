"""Simulated time base: integer nanoseconds, one tick = 40 µs (25 kHz, docs/model.md §1).

Algorithms never read a wall clock; they receive ``t_ns`` or a tick index.
Conversions to seconds and crank degrees happen only at the edges.
"""

from __future__ import annotations

import math

TICK_NS: int = 40_000
"""One sample period of CPU2 and the plant, in nanoseconds."""

TICK_S: float = TICK_NS * 1e-9
DEG_PER_CYCLE: float = 720.0
"""A four-stroke valve event repeats every two crank revolutions."""
CRANK_RESOLUTION_DEG: float = 1.0 / 3.0
"""CPU1's digital outputs are synchronised to crank angle at 1/3 degree (docs/control.md §3.9)."""


FRAME_CRANK_DEG: float = 36.0
"""A realtime bench's frame (what the plant publishes at once) spans this much crank: a frame
delays what CPU2 sees of an event by up to its length, so at a fixed angle it costs every engine
speed the same share of the controllers' margin, and the bench's load (nearly all of it per frame)
falls with the speed: 5 ms frames at 1200 r/min, 1.2 ms at 5000 (`frame_ticks_at`)."""
FRAME_TICKS_RANGE: tuple[int, int] = (25, 125)
"""The frames of `FRAME_CRANK_DEG` are kept within 1 and 5 ms (ticks): at most 5 ms, so that below
1200 r/min too a live view and an injection act within a few milliseconds; at least 1 ms (above
6000 r/min), the frame rate the services' timing was measured at."""


def s_to_ticks(t_s: float) -> int:
    """Round a duration in seconds to the nearest whole tick (halves away from zero,
    so that a bound on the 40 µs grid, 2.5 ms say, stays on it)."""
    q = t_s / TICK_S
    return int(math.floor(q + 0.5)) if q >= 0 else -int(math.floor(-q + 0.5))


def cycle_period_s(rpm: float) -> float:
    """Valve period in seconds: two crank revolutions at ``rpm``."""
    return 120.0 / rpm


def deg_per_s(rpm: float) -> float:
    """Crank angular speed in degrees per second."""
    return rpm * 6.0


def quantise_deg(angle_deg: float) -> float:
    """Round a crank angle to CPU1's 1/3 degree output resolution."""
    return round(angle_deg / CRANK_RESOLUTION_DEG) * CRANK_RESOLUTION_DEG


def quantise_s_to_tick(t_s: float) -> float:
    """Round a duration to the 40 µs grid and return it in seconds."""
    return s_to_ticks(t_s) * TICK_S


def deg_per_tick(rpm: float) -> float:
    """Crank degrees travelled in one 40 µs tick."""
    return deg_per_s(rpm) * TICK_S


def ticks_to_reach(angle_from_deg: float, angle_to_deg: float, rpm: float) -> int:
    """Ticks from the crank at ``angle_from_deg`` to the first tick at or past ``angle_to_deg``.

    Angles are absolute (they may exceed 720); the result is negative when the
    target lies behind. The plant (cycle starts) and CPU2 (solenoid edges) use
    this one rule, so they agree to the tick.
    """
    return int(math.ceil((angle_to_deg - angle_from_deg) / deg_per_tick(rpm) - 1e-9))


def frame_ticks_at(rpm: float) -> int:
    """Ticks of a realtime frame at ``rpm``: `FRAME_CRANK_DEG` of crank, within `FRAME_TICKS_RANGE`."""
    low, high = FRAME_TICKS_RANGE
    return min(max(round(FRAME_CRANK_DEG / deg_per_tick(rpm)), low), high)


def frame_rule() -> str:
    """`frame_ticks_at` in words, for help texts."""
    low, high, at_1200, at_5000 = (ticks * TICK_S * 1e3 for ticks in (*FRAME_TICKS_RANGE, frame_ticks_at(1200),
                                                                      frame_ticks_at(5000)))
    return (f"frames of {FRAME_CRANK_DEG:g}° of crank at the engine's speed, within {low:g}-{high:g} ms: "
            f"{at_1200:g} ms at 1200 r/min, {at_5000:g} ms at 5000")
