"""Compiled numerics of one valve event's lift trace, for CPU2 (docs/control.md §2.1, §2.4).

The moment the closing window ends is the moment CPU2's estimates fall due
(within 1 ms), so what runs then is compiled: the incremental search for the
window end (each frame scans only its new samples), the latch-release dating
for δ̂1,off, the crossing times and the lift area. Pure numerics: arrays in,
numbers out; no state, no I/O.
"""

from __future__ import annotations

import math

import numba
import numpy as np

RELEASE_SPAN = 8
"""Samples over which the free fall after the latch release is told from the sag."""
RELEASE_DROP_MIN_M = 90e-6
"""Least drop over RELEASE_SPAN samples taken for the free fall (the latch sag stays below it)."""
FALL_THRESHOLD_M = 40e-6
"""Drop below the pre-release level that dates the release."""


@numba.njit(cache=True)
def scan_window_end(ring, first_tick, last_tick, t5_tick, running_max, damper_height_m, min_lift_m):
    """Scan ticks ``first_tick … last_tick`` of the ring for the end of the closing window.

    The window ends at the first tick at or after t5 where the lift, having
    risen to at least ``min_lift_m``, falls below min(x_h, half its running
    maximum). ``running_max`` is the maximum of the ticks scanned before (from
    t1). Returns ``(end tick or −1, running maximum so far)``: calling it frame
    by frame finds the same tick as one scan from t1.
    """
    mask = ring.shape[0] - 1
    for t in range(first_tick, last_tick + 1):
        x = ring[t & mask]
        if x > running_max:
            running_max = x
        threshold = min(damper_height_m, 0.5 * running_max)
        if t >= t5_tick and running_max >= min_lift_m and x < threshold:
            return t, running_max
    return -1, running_max


@numba.njit(cache=True)
def release_time(lift, k_from, accel_m_s2, dt_s):
    """Time (from sample 0) the valve left its dwell: t6, for δ̂1,off [P].

    The free fall after the release is told from the latch's slow sag by its
    drop over RELEASE_SPAN samples: more than 60 % of what a fall from rest at
    ``accel_m_s2`` covers in that span, and at least RELEASE_DROP_MIN_M. It is
    dated from the first sample FALL_THRESHOLD_M below the level just before
    the span, less the time a fall from rest takes to drop that far. NaN if
    there is no such fall after ``k_from``.
    """
    m = RELEASE_SPAN
    n = lift.shape[0]
    if n - k_from <= m or accel_m_s2 <= 0.0:
        return math.nan
    span_drop = max(0.6 * 0.5 * accel_m_s2 * (m * dt_s) ** 2, RELEASE_DROP_MIN_M)
    k0 = -1
    for k in range(k_from, n - m):
        if lift[k] - lift[k + m] > span_drop:
            k0 = k
            break
    if k0 < 0:
        return math.nan
    level = lift[k0]
    for k in range(max(k_from, k0 - 2), k0):
        level = max(level, lift[k])
    # lift[k0 + m] lies more than span_drop ≥ FALL_THRESHOLD_M below level: the loop finds one
    kc = k0 + m
    for k in range(k0, k0 + m + 1):
        if level - lift[k] > FALL_THRESHOLD_M:
            kc = k
            break
    return kc * dt_s - math.sqrt(2.0 * (level - lift[kc]) / accel_m_s2)


@numba.njit(cache=True)
def crossing_time(x, level, rising, start, dt_s):
    """Interpolated time (from sample 0) of the first crossing of ``level`` after sample ``start``.

    NaN if ``x`` never crosses, or is already past ``level`` at ``start``.
    """
    for k in range(start, x.shape[0]):
        if (x[k] > level) if rising else (x[k] < level):
            if k == start:
                return math.nan
            frac = (level - x[k - 1]) / (x[k] - x[k - 1]) if x[k] != x[k - 1] else 0.0
            return (k - 1 + frac) * dt_s
    return math.nan


@numba.njit(cache=True)
def interpolate(x, k):
    """``x`` linearly interpolated at the fractional sample index ``k`` (0 ≤ k ≤ len − 1)."""
    j = min(int(math.floor(k)), x.shape[0] - 2)
    return (x[j + 1] - x[j]) * (k - j) + x[j]


@numba.njit(cache=True)
def positive_area(x, dt_s):
    """∫ max(x, 0) dt over the samples (rectangle rule)."""
    total = 0.0
    for k in range(x.shape[0]):
        if x[k] > 0.0:
            total += x[k]
    return total * dt_s


def ring_window(ring: np.ndarray, first_tick: int, last_tick: int) -> np.ndarray:
    """Ticks ``first_tick … last_tick`` of a power-of-two ring, in order (a view when contiguous)."""
    n = ring.shape[0]
    a, b = first_tick % n, last_tick % n
    if a <= b and last_tick - first_tick < n:
        return ring[a:b + 1]
    return np.concatenate((ring[a:], ring[:b + 1]))


def ring_write(ring: np.ndarray, first_tick: int, values: np.ndarray) -> None:
    """Store ``values`` at ticks ``first_tick …`` of a ring (len(values) ≤ len(ring))."""
    n = ring.shape[0]
    a = first_tick % n
    k = min(values.shape[0], n - a)
    ring[a:a + k] = values[:k]
    if k < values.shape[0]:
        ring[:values.shape[0] - k] = values[k:]


def warm_up() -> None:
    """Load the compiled kernels from numba's cache (or compile them) once."""
    x = np.zeros(64)
    scan_window_end(x, 0, 63, 0, 0.0, 1e-3, 1e-3)
    release_time(x, 0, 1.0, 4e-5)
    crossing_time(x, 0.5, True, 0, 4e-5)
    crossing_time(x, 0.5, False, 0, 4e-5)
    interpolate(x, 1.5)
    positive_area(x, 4e-5)
