"""Solenoid delay detection from the coil-current traces (MODEL.md §4, [P]).

The current rises after the command, peaks when the armature starts to move
(end of the electrical delay), dips while it travels and peaks again at the end
of travel (end of the magnetic delay, i.e. the whole delay δ = δ_e + δ_m). Both
peaks are kinks: each is located to a fraction of a sample by intersecting
straight lines fitted to the samples on either side.
"""

from __future__ import annotations

import math

import numpy as np

FIT_SAMPLES = 3


def _line(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """Least-squares slope and intercept of y against x."""
    xm, ym = x.mean(), y.mean()
    dx = x - xm
    slope = float(np.dot(dx, y - ym) / np.dot(dx, dx))
    return slope, float(ym - slope * xm)


def _kink_time(i: np.ndarray, k: int, dt_s: float) -> float:
    """Time of the kink near sample k: intersection of left and right line fits."""
    lo, hi = k - FIT_SAMPLES, k + FIT_SAMPLES + 1
    if lo < 0 or hi > i.shape[0]:
        return k * dt_s
    a1, b1 = _line(np.arange(lo, k + 1, dtype=float), i[lo : k + 1])
    a2, b2 = _line(np.arange(k, hi, dtype=float), i[k:hi])
    if abs(a1 - a2) < 1e-12:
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
    if i.shape[0] < 4 * FIT_SAMPLES or not np.all(np.isfinite(i)):
        return math.nan, math.nan
    k2 = int(np.argmax(i))
    if i[k2] < 0.5:
        return math.nan, math.nan
    above = np.nonzero(i[:k2] > 0.5 * i[k2])[0]
    if above.shape[0] == 0:
        return math.nan, math.nan
    ka = int(above[0])
    kd = ka + int(np.argmin(i[ka:k2 + 1]))
    if kd <= ka:
        return math.nan, _kink_time(i, k2, dt_s)
    k1 = ka + int(np.argmax(i[ka:kd + 1]))
    return _kink_time(i, k1, dt_s), _kink_time(i, k2, dt_s)
