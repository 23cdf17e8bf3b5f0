"""The crank angle as the plant integrates it: absolute degrees since the start of the run.

The engine speed is piecewise linear in simulated time: constant, or ramping at a
constant rate. Over one piece (a *segment*, from its anchor tick) the angle is the
exact integral of the speed,

    θ(n) = θ₀ + 6·(N₀·t + ½·a·t²),   t = n · 40 µs,

with N₀ in r/min and a in r/min per second (6 deg/s per r/min). At constant speed this is
θ₀ + n·Δθ, Δθ = 6·N₀·40 µs, the formula the bench always used, so constant-speed runs are
unchanged to the last bit. The plant starts a new segment at every cycle start (its angle
snapped to 720·k: a cycle starts at the first tick at or past its 0°), at every speed
change and at the end of a ramp. Everything that happens at a crank angle (a cycle start,
a solenoid edge, a lockstep horizon) is found with `first_tick_at_or_past` within the
segment, the same rule everywhere.

Pure: no I/O, no clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from common.timebase import TICK_S, deg_per_tick, ticks_to_reach

DEG_PER_S_PER_RPM = 6.0
"""A crank at 1 r/min turns 6 degrees a second."""


class _Keep:
    """`Segment.at`'s default for the end tick: keep the segment's own."""


KEEP = _Keep()


@dataclass(frozen=True)
class Segment:
    """The crank from ``tick0`` on: at ``deg0`` there, turning at ``rpm0`` and gaining
    ``rpm_per_s`` every second, until ``end_tick`` (exclusive; None: no end planned)."""

    tick0: int
    deg0: float
    rpm0: float
    rpm_per_s: float = 0.0
    end_tick: int | None = None

    def angle_at(self, ticks: np.ndarray | int) -> np.ndarray | float:
        """Absolute crank angle (deg) at ``ticks`` (one tick or an array of them)."""
        n = ticks - self.tick0
        if self.rpm_per_s == 0.0:
            return self.deg0 + n * deg_per_tick(self.rpm0)
        t_s = n * TICK_S
        return self.deg0 + DEG_PER_S_PER_RPM * (self.rpm0 * t_s + 0.5 * self.rpm_per_s * t_s * t_s)

    def angles_into(self, tick: int, out: np.ndarray) -> None:
        """``out[k] = angle_at(tick + k)``, the same numbers, written in place."""
        if self.rpm_per_s != 0.0:
            out[:] = self.angle_at(np.arange(tick, tick + out.shape[0]))
            return
        fill_constant_speed(out, tick - self.tick0, deg_per_tick(self.rpm0), self.deg0)

    def rpm_at(self, tick: int) -> float:
        """Engine speed (r/min) at ``tick``."""
        return self.rpm0 + self.rpm_per_s * (tick - self.tick0) * TICK_S

    def first_tick_at_or_past(self, angle_deg: float) -> int | None:
        """The first tick from ``tick0`` on whose angle is at or past ``angle_deg``; None if it
        lies at or after ``end_tick`` (the next segment decides) or the crank never gets there."""
        if self.rpm_per_s == 0.0:
            tick = self.tick0 + max(ticks_to_reach(self.deg0, angle_deg, self.rpm0), 0)
        else:
            tick = self._first_tick_on_a_ramp(angle_deg)
        if tick is None or (self.end_tick is not None and tick >= self.end_tick):
            return None
        return tick

    def _first_tick_on_a_ramp(self, angle_deg: float) -> int | None:
        distance = angle_deg - self.deg0
        if distance <= 0.0:
            return self.tick0
        # 3a·t² + 6·N₀·t − distance = 0, for the positive root
        a, b = 3.0 * self.rpm_per_s, DEG_PER_S_PER_RPM * self.rpm0
        if a == 0.0:
            t_s = distance / b
        else:
            discriminant = b * b + 4.0 * a * distance
            if discriminant < 0.0:
                return None  # decelerating to a stop short of the angle
            t_s = 2.0 * distance / (b + math.sqrt(discriminant))
        tick = self.tick0 + max(int(math.ceil(t_s / TICK_S - 1e-9)), 0)
        # the root is rounded; the angles the plant publishes decide
        while tick > self.tick0 and self.angle_at(tick - 1) >= angle_deg:
            tick -= 1
        while self.angle_at(tick) < angle_deg:
            tick += 1
        return tick

    def at(self, tick: int, deg: float | None = None, rpm: float | None = None, rpm_per_s: float | None = None,
           end_tick: int | None | _Keep = KEEP) -> Segment:
        """The segment that continues this one from ``tick``: at its angle there (or ``deg``),
        at its speed there (or ``rpm``), at its rate (or ``rpm_per_s``), to its end (or ``end_tick``)."""
        return Segment(tick, self.angle_at(tick) if deg is None else deg, self.rpm_at(tick) if rpm is None else rpm,
                       self.rpm_per_s if rpm_per_s is None else rpm_per_s,
                       self.end_tick if end_tick is KEEP else end_tick)


@numba.njit(cache=True)
def fill_constant_speed(out, n0, deg_per_tick, deg0):
    """``out[k]`` = θ₀ + n·Δθ at n = n0 + k ticks from a constant-speed segment's anchor
    (`Segment.angle_at`'s numbers)."""
    for k in range(out.shape[0]):
        out[k] = (n0 + k) * deg_per_tick + deg0
