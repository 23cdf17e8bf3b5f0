"""Solenoid coil currents with the two-peak signature CPU2 reads delays from.

After the command the current rises as an RL circuit, i = (V/R)(1 − e^{−t/τ_L}),
τ_L = L/R. The armature starts to move when it reaches a fixed threshold: that
instant ends the electrical delay δ_e and is the first peak. While the armature
travels its back-EMF makes a dip, i = i_th + (i_p2 − i_th)u − D sin(πu) with
u = (t − δ_e)/δ_m; the end of travel (δ_e + δ_m, the magnetic delay) is the second
peak, where the peak-and-hold driver drops to the hold current. After the off
command the current decays with τ_off.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numba
import numpy as np

from services.plant_bench.oil import COIL_TEMPCO_PER_K, ELECTRICAL_THRESHOLD_FRACTION

STEADY_CURRENT_40_A = 4.0
SECOND_PEAK_40_A = 3.2
SECOND_PEAK_OFFSET_A = 0.25
DIP_A = 1.0
HOLD_CURRENT_A = 1.0
TAU_HOLD_S = 0.3e-3
TAU_OFF_S = 0.2e-3


@dataclass(frozen=True)
class CoilActivation:
    """One on/off activation of a coil, times in run seconds."""

    t_on_s: float
    t_off_s: float
    delta_e_s: float
    delta_m_s: float
    delta_e40_s: float
    temp_c: float

    def switched_off(self, t_off_s: float) -> CoilActivation:
        """This activation, switched off at ``t_off_s`` (built directly: ``dataclasses.replace``
        costs 5 µs, at every edge)."""
        return CoilActivation(self.t_on_s, t_off_s, self.delta_e_s, self.delta_m_s, self.delta_e40_s, self.temp_c)

    @cached_property
    def kernel_params(self) -> np.ndarray:
        """(t_on, t_off, δe, δm, i_ss, τ_L, i_th, i_p2): what `fill_current` takes, worked out
        once per activation rather than once per stretch of samples."""
        r_ratio = 1.0 + COIL_TEMPCO_PER_K * (self.temp_c - 40.0)
        i_ss = STEADY_CURRENT_40_A / r_ratio
        tau_l = self.delta_e40_s / -math.log(1.0 - ELECTRICAL_THRESHOLD_FRACTION) / r_ratio
        i_th = ELECTRICAL_THRESHOLD_FRACTION * STEADY_CURRENT_40_A
        i_p2 = SECOND_PEAK_40_A / r_ratio + SECOND_PEAK_OFFSET_A
        t_off = self.t_off_s if math.isfinite(self.t_off_s) else 1e301
        return np.array((self.t_on_s, t_off, self.delta_e_s, self.delta_m_s, i_ss, tau_l, i_th, i_p2))


NO_CURRENT = np.array((math.inf, 1e301, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0))
"""`CoilActivation.kernel_params` of a coil not switched on: no current at any time."""


@numba.njit(cache=True)
def _on_current(t, delta_e, delta_m, i_ss, tau_l, i_th, i_p2):
    """Current t seconds after the on command."""
    if t < 0.0:
        return 0.0
    if t < delta_e:
        return i_ss * (1.0 - math.exp(-t / tau_l))
    t_end = delta_e + delta_m
    if t < t_end:
        u = (t - delta_e) / delta_m
        return i_th + (i_p2 - i_th) * u - DIP_A * math.sin(math.pi * u)
    return HOLD_CURRENT_A + (i_p2 - HOLD_CURRENT_A) * math.exp(-(t - t_end) / TAU_HOLD_S)


@numba.njit(cache=True)
def fill_current(out, tick0, dt, params):
    """``out[k]`` = the current at run time (tick0 + k)·dt of the activation with ``params``
    (`CoilActivation.kernel_params`, or `NO_CURRENT`)."""
    t_on, t_off, delta_e, delta_m, i_ss, tau_l, i_th, i_p2 = (params[0], params[1], params[2], params[3],
                                                             params[4], params[5], params[6], params[7])
    i_off = _on_current(t_off - t_on, delta_e, delta_m, i_ss, tau_l, i_th, i_p2) if t_off < 1e300 else 0.0
    for k in range(out.shape[0]):
        t = (tick0 + k) * dt
        if t < t_off:
            out[k] = _on_current(t - t_on, delta_e, delta_m, i_ss, tau_l, i_th, i_p2)
        else:
            out[k] = i_off * math.exp(-(t - t_off) / TAU_OFF_S)


def coil_current(tick0: int, dt_s: float, n: int, act: CoilActivation | None,
                 out: np.ndarray | None = None) -> np.ndarray:
    """Coil current in amperes at run times (tick0 + k)·dt_s, k < n, for activation ``act``
    (written into ``out`` when given)."""
    if out is None:
        out = np.empty(n)
    fill_current(out, tick0, dt_s, NO_CURRENT if act is None else act.kernel_params)
    return out
