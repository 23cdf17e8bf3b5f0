"""Control-oriented model (COM) of the valve, shared by CPU2 and CPU1 (docs/control.md §1).

COM of one stage (eqs. 8–10):  ÿ + 2ζω_n ẏ + ω_n² y = ω_n² u(t),  y = x − x_e0,
u = x_ss − x_e0 while the air force acts (a pulse of width Δt), 0 otherwise.

MIT-rule sensitivity (eqs. 14–17): s = ∂x_m/∂ζ obeys
s̈ + 2ζω_n ṡ + ω_n² s = −2ω_n ẏ_m.

First-order approximation (eqs. 20–21, 26–27): dominant pole
a = ω_n (ζ − √(ζ² − 1)) for ζ > 1, a = ζ ω_n for ζ ≤ 1.

Pure numerics (numba); no I/O.
"""

from __future__ import annotations

import math

import numba


@numba.njit(cache=True)
def _deriv(y, v, s, sv, u, zeta, wn):
    a = wn * wn * (u - y) - 2.0 * zeta * wn * v
    sa = -2.0 * wn * v - 2.0 * zeta * wn * sv - wn * wn * s
    return a, sa


@numba.njit(cache=True)
def simulate(zeta, wn, y0, v0, u_height, pulse_s, t_first, dt, n, substeps, y_out, s_out):
    """Integrate COM and sensitivity from rest state (y0, v0) at t = 0.

    Sample k is taken at t_first + k·dt. ``u = u_height`` for 0 ≤ t < pulse_s,
    else 0 (pulse_s ≤ 0: no input). Writes y (relative to x_e0) to ``y_out``
    and s to ``s_out`` (length n).
    """
    y, v, s, sv = y0, v0, 0.0, 0.0
    t = 0.0
    for k in range(n):
        t_end = t_first + k * dt
        while t < t_end - 1e-15:
            t_next = t_end
            if t < pulse_s < t_next:
                t_next = pulse_s
            u = u_height if t < pulse_s else 0.0
            m = int(math.ceil((t_next - t) / (dt / substeps) - 1e-9))
            if m < 1:
                m = 1
            h = (t_next - t) / m
            for _ in range(m):
                a1, b1 = _deriv(y, v, s, sv, u, zeta, wn)
                y2, v2, s2, sv2 = y + 0.5 * h * v, v + 0.5 * h * a1, s + 0.5 * h * sv, sv + 0.5 * h * b1
                a2, b2 = _deriv(y2, v2, s2, sv2, u, zeta, wn)
                y3, v3, s3, sv3 = y + 0.5 * h * v2, v + 0.5 * h * a2, s + 0.5 * h * sv2, sv + 0.5 * h * b2
                a3, b3 = _deriv(y3, v3, s3, sv3, u, zeta, wn)
                y4, v4, s4, sv4 = y + h * v3, v + h * a3, s + h * sv3, sv + h * b3
                a4, b4 = _deriv(y4, v4, s4, sv4, u, zeta, wn)
                y += h * (v + 2.0 * v2 + 2.0 * v3 + v4) / 6.0
                v += h * (a1 + 2.0 * a2 + 2.0 * a3 + a4) / 6.0
                s += h * (sv + 2.0 * sv2 + 2.0 * sv3 + sv4) / 6.0
                sv += h * (b1 + 2.0 * b2 + 2.0 * b3 + b4) / 6.0
            t = t_next
        y_out[k] = y
        s_out[k] = s


@numba.njit(cache=True)
def pulse_peak(zeta, wn, y0, u_height, pulse_s):
    """Peak of y after a pulse of width ``pulse_s`` from rest at ``y0`` (RK4, 10 µs)."""
    h_max = 10e-6
    y, v, s, sv = y0, 0.0, 0.0, 0.0
    t = 0.0
    peak = y0
    while t < pulse_s + 0.05:
        u = u_height if t < pulse_s else 0.0
        h = h_max
        if t < pulse_s < t + h:
            h = pulse_s - t
        a1, b1 = _deriv(y, v, s, sv, u, zeta, wn)
        y2, v2 = y + 0.5 * h * v, v + 0.5 * h * a1
        a2, b2 = _deriv(y2, v2, s, sv, u, zeta, wn)
        y3, v3 = y + 0.5 * h * v2, v + 0.5 * h * a2
        a3, b3 = _deriv(y3, v3, s, sv, u, zeta, wn)
        y4, v4 = y + h * v3, v + h * a3
        a4, b4 = _deriv(y4, v4, s, sv, u, zeta, wn)
        y += h * (v + 2.0 * v2 + 2.0 * v3 + v4) / 6.0
        v += h * (a1 + 2.0 * a2 + 2.0 * a3 + a4) / 6.0
        t += h
        if y > peak:
            peak = y
        if t >= pulse_s and v <= 0.0:
            break
    return peak


def dominant_pole(zeta: float, omega_n: float) -> float:
    """First-order approximation of the COM: a = ω_n(ζ − √(ζ²−1)) for ζ > 1, else ζω_n."""
    if zeta > 1.0:
        return omega_n * (zeta - math.sqrt(zeta * zeta - 1.0))
    return zeta * omega_n


def pulse_for_peak(zeta: float, omega_n: float, y0: float, u_height: float, y_peak: float,
                   lo_s: float = 0.0, hi_s: float = 0.012) -> float:
    """Pulse width whose COM peak is ``y_peak`` (bisection; monotone in the width)."""
    if y_peak <= y0:
        return lo_s
    if pulse_peak(zeta, omega_n, y0, u_height, hi_s) < y_peak:
        return hi_s
    for _ in range(24):
        mid = 0.5 * (lo_s + hi_s)
        if pulse_peak(zeta, omega_n, y0, u_height, mid) < y_peak:
            lo_s = mid
        else:
            hi_s = mid
    return 0.5 * (lo_s + hi_s)
