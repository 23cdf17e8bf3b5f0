"""Solenoid delay detection from the coil-current traces (MODEL.md §4, [P]).

The current rises after the command, peaks when the armature starts to move
(end of the electrical delay), dips while it travels and peaks again at the end
of travel (end of the magnetic delay, i.e. the whole delay δ = δ_e + δ_m). Both
peaks are kinks: each is located to a fraction of a sample by intersecting
straight lines fitted to the samples on either side of the highest sample,
leaving that sample out since it may lie on either side of the kink. Over the
plant's waveforms this is within 6 µs without noise and 9 µs with its noise
(tests/test_cpu2.py), the size of the delays' own per-event jitter.
"""

from __future__ import annotations

import math

import numpy as np

LEFT_SAMPLES = 3
RIGHT_SAMPLES = 2
FALL_SAMPLES = 3
"""The first peak is the first sample the next FALL_SAMPLES all lie below."""
FALL_MARGIN_A = 0.01
"""…by this much (2.5 σ of the plant's current noise)."""


def _line(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """Least-squares slope and intercept of y against x."""
    xm, ym = x.mean(), y.mean()
    dx = x - xm
    slope = float(np.dot(dx, y - ym) / np.dot(dx, dx))
    return slope, float(ym - slope * xm)


def _kink_time(i: np.ndarray, k: int, dt_s: float) -> float:
    """Time of the kink at the highest sample k: intersection of the side lines."""
    lo, hi = k - LEFT_SAMPLES, k + 1 + RIGHT_SAMPLES
    if lo < 0 or hi > i.shape[0]:
        return k * dt_s
    left = np.arange(lo, k, dtype=float)
    right = np.arange(k + 1, hi, dtype=float)
    a1, b1 = _line(left, i[lo:k])
    a2, b2 = _line(right, i[k + 1 : hi])
    if a1 - a2 < 1e-12:  # not a peak: the left side must rise faster than the right
        return k * dt_s
    k_star = (b2 - b1) / (a1 - a2)
    if not (k - 1.0 <= k_star <= k + 1.0):
        return k * dt_s
    return float(k_star) * dt_s


def detect_delays(current_a: np.ndarray, dt_s: float) -> tuple[float, float]:
    """Return (δ_e, δ) in seconds from a current trace that starts at the command.

    Returns NaNs when the trace shows no two-peak signature (coil open, too short).
    """
    i = np.asarray(current_a, dtype=float)
    if i.shape[0] < 4 * LEFT_SAMPLES or not np.all(np.isfinite(i)):
        return math.nan, math.nan
    k2 = int(np.argmax(i))
    if i[k2] < 0.5:
        return math.nan, math.nan
    delta = _kink_time(i, k2, dt_s)
    above = np.nonzero(i[:k2] > 0.5 * i[k2])[0]
    if above.shape[0] == 0:
        return math.nan, delta
    ka = int(above[0])
    seg = i[ka : k2 + 1]
    n = seg.shape[0] - FALL_SAMPLES
    if n <= 0:
        return math.nan, delta
    ahead = np.max(np.lib.stride_tricks.sliding_window_view(seg[1:], FALL_SAMPLES)[:n], axis=1)
    falls = np.nonzero(seg[:n] > ahead + FALL_MARGIN_A)[0]
    if falls.shape[0] == 0:
        return math.nan, delta
    return _kink_time(i, ka + int(falls[0]), dt_s), delta
