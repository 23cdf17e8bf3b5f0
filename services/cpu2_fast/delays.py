"""Solenoid delay detection from the coil-current traces (docs/control.md §2.2).

The current rises after the command, peaks when the armature starts to move
(end of the electrical delay), dips while it travels and peaks again at the end
of travel (end of the magnetic delay, i.e. the whole delay δ = δ_e + δ_m). Both
peaks are kinks: each is located to a fraction of a sample by intersecting
straight lines fitted to the samples on either side of the highest sample,
leaving that sample out since it may lie on either side of the kink. Over the
plant's waveforms this is within 6 µs without noise and, with its noise, 8 µs in 99 %
of traces (15 µs the worst seen; tests/test_cpu2.py), the size of the delays' own
per-event jitter.
"""

from __future__ import annotations

import math

import numba
import numpy as np

LEFT_SAMPLES = 3
RIGHT_SAMPLES = 2
FALL_SAMPLES = 3
"""The first peak is the first sample the next FALL_SAMPLES all lie below."""
FALL_MARGIN_A = 0.01
"""…by this much (2.5 σ of the plant's current noise)."""


@numba.njit(cache=True)
def _kink_index(i, k):
    """Fractional sample index of the kink at the highest sample k (k itself if none).

    Least-squares lines through LEFT_SAMPLES samples before k and RIGHT_SAMPLES
    after it, intersected.
    """
    lo, hi = k - LEFT_SAMPLES, k + 1 + RIGHT_SAMPLES
    if lo < 0 or hi > i.shape[0]:
        return float(k)
    slopes = np.empty(2)
    offsets = np.empty(2)
    for side in range(2):
        first, count = (lo, LEFT_SAMPLES) if side == 0 else (k + 1, RIGHT_SAMPLES)
        xm = first + (count - 1) / 2.0
        ym = 0.0
        for j in range(count):
            ym += i[first + j]
        ym /= count
        sxy = 0.0
        sxx = 0.0
        for j in range(count):
            dx = first + j - xm
            sxy += dx * (i[first + j] - ym)
            sxx += dx * dx
        slopes[side] = sxy / sxx
        offsets[side] = ym - slopes[side] * xm
    if slopes[0] - slopes[1] < 1e-12:  # not a peak: the left side must rise faster than the right
        return float(k)
    k_star = (offsets[1] - offsets[0]) / (slopes[0] - slopes[1])
    if not (k - 1.0 <= k_star <= k + 1.0):
        return float(k)
    return k_star


@numba.njit(cache=True)
def _peaks(i):
    """(first-peak index or −1, second-peak index or −1) of a coil trace."""
    n = i.shape[0]
    k2 = 0
    for k in range(n):
        if i[k] > i[k2]:
            k2 = k
    if i[k2] < 0.5:
        return -1, -1
    ka = -1
    for k in range(k2):
        if i[k] > 0.5 * i[k2]:
            ka = k
            break
    if ka < 0:
        return -1, k2
    for k in range(ka, k2 + 1 - FALL_SAMPLES):
        ahead = i[k + 1]
        for j in range(2, FALL_SAMPLES + 1):
            if i[k + j] > ahead:
                ahead = i[k + j]
        if i[k] > ahead + FALL_MARGIN_A:
            return k, k2
    return -1, k2


def detect_delays(current_a: np.ndarray, dt_s: float) -> tuple[float, float]:
    """Return (δ_e, δ) in seconds from a current trace that starts at the command.

    Returns NaNs when the trace shows no two-peak signature (coil open, too short).
    """
    i = np.ascontiguousarray(current_a, dtype=np.float64)
    if i.shape[0] < 4 * LEFT_SAMPLES or not np.all(np.isfinite(i)):
        return math.nan, math.nan
    k1, k2 = _peaks(i)
    if k2 < 0:
        return math.nan, math.nan
    delta = _kink_index(i, k2) * dt_s
    return (math.nan if k1 < 0 else _kink_index(i, k1) * dt_s), delta


def warm_up() -> None:
    """Load the compiled kernels from numba's cache (or compile them) once, before a bench must keep up.
    Each is called itself: `detect_delays` turns a flat trace away before either runs, and the first
    event then loaded them (6–7 ms, over CPU2's frame budget at every bench's start)."""
    x = np.zeros(64)
    _peaks(x)
    _kink_index(x, 2 * LEFT_SAMPLES)
