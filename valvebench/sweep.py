"""The actuator's open-loop map: lift and timings against lag, speed and oil temperature.

Noise off, one valve event per point, through the plant core and a solenoid
schedule like CPU2 would send (solenoid 1 for 25 % of the cycle). Times are
from the solenoid-1 command (the timing table of docs/model.md §11).
"""

from __future__ import annotations

import math
from collections.abc import Callable

from common.messages import Header, SolenoidSchedule
from common.timebase import DEG_PER_CYCLE, TICK_S, cycle_period_s, deg_per_tick
from services.plant_bench.core import PlantConfig, PlantCore

T1_TICK = 10
"""Solenoid 1 is commanded at this tick of the first cycle."""
SOL2_HOLD_TICKS = 100
"""Solenoid 2 is released 4 ms after it switched on."""
MAX_AXIS_POINTS = 1000
"""Values one axis of a sweep may take."""
MAX_POINTS = 20_000
"""Points a whole sweep may take (each simulates one valve event: about 10 ms here)."""


def sweep_point(rpm: float, oil_temp_c: float, lag_s: float, duty: float = 0.25) -> dict[str, float]:
    """One noise-free valve event at ``lag_s``; returns the map's fields (ms, mm, m/s)."""
    plant = PlantCore(PlantConfig(rpm=rpm, oil_temp_c=oil_temp_c, noise=False))
    period_ticks = int(round(cycle_period_s(rpm) / TICK_S))
    lag_ticks = int(round(lag_s / TICK_S))
    off_tick = T1_TICK + int(round(duty * period_ticks))
    step_deg = deg_per_tick(rpm)
    plant.apply_schedule(SolenoidSchedule(
        header=Header(sender="sweep"), cycle=0, active=True, sol1_on_deg=T1_TICK * step_deg, lag_ticks=lag_ticks,
        sol1_off_deg=off_tick * step_deg, hold_ticks=SOL2_HOLD_TICKS, horizon_deg=DEG_PER_CYCLE))
    truths = []
    while not truths and plant.tick < 2 * period_ticks:
        truths = plant.step(period_ticks)[1]
    t = truths[0] if truths else None

    def ms(value: float | None) -> float:
        return value * 1e3 if value is not None and math.isfinite(value) else math.nan

    return {
        "rpm": rpm,
        "oil_temp_c": oil_temp_c,
        "lag_ms": lag_ticks * TICK_S * 1e3,
        "lift_mm": t.lift_m * 1e3 if t else math.nan,
        "open_ms": ms(t.open_s if t else None),
        "peak_ms": ms(t.peak_s if t else None),
        "dwell_ms": ms(t.dwell_s if t else None),
        "close_ms": ms(t.close_s if t else None),
        "seat_ms": ms(t.seat_s if t else None),
        "seat_speed_m_s": t.seat_speed_m_s if t else math.nan,
    }


def parse_range(text: str) -> list[float]:
    """'3.0:5.8:0.4' → [3.0, 3.4, …, 5.8]; '5' → [5.0]; '1200,5000' → [1200.0, 5000.0].

    Raises ``ValueError`` with a message naming the problem.
    """
    text = text.strip()
    if "," in text:
        values = [_number(v, text) for v in text.split(",") if v.strip()]
        if not values:
            raise ValueError(f"{text!r}: no value")
    else:
        parts = text.split(":")
        if len(parts) == 1:
            return [_number(parts[0], text)]
        if len(parts) != 3:
            raise ValueError(f"{text!r}: use START:STOP:STEP, a list A,B,C or one value")
        start, stop, step = (_number(p, text) for p in parts)
        if step <= 0 or stop < start:
            raise ValueError(f"{text!r}: STEP must be > 0 and STOP ≥ START")
        n = int(math.floor((stop - start) / step + 1e-9)) + 1
        if n > MAX_AXIS_POINTS:
            raise ValueError(f"{text!r} has {n} points; at most {MAX_AXIS_POINTS} per axis")
        values = [round(start + k * step, 10) for k in range(n)]
    if len(values) > MAX_AXIS_POINTS:
        raise ValueError(f"{text!r} has {len(values)} points; at most {MAX_AXIS_POINTS} per axis")
    return values


def _number(part: str, text: str) -> float:
    try:
        value = float(part)
    except ValueError:
        raise ValueError(f"{text!r}: {part.strip()!r} is not a number") from None
    if not math.isfinite(value):
        raise ValueError(f"{text!r}: {part.strip()!r} is not a finite number")
    return value


def sweep(rpms: list[float], temps_c: list[float], lags_ms: list[float],
          on_point: Callable[[int, int], None] | None = None) -> list[dict[str, float]]:
    """The map over every combination, rpm outermost; ``on_point(done, total)`` after each point."""
    points = [(r, t, lag) for r in rpms for t in temps_c for lag in lags_ms]
    rows = []
    for done, (rpm, temp_c, lag_ms) in enumerate(points, start=1):
        rows.append(sweep_point(rpm, temp_c, lag_ms * 1e-3))
        if on_point is not None:
            on_point(done, len(points))
    return rows
