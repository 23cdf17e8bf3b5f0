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

import numpy as np

from services.plant_bench.oil import COIL_TEMPCO_PER_K, ELECTRICAL_THRESHOLD_FRACTION

STEADY_CURRENT_40_A = 4.0
SECOND_PEAK_40_A = 3.2
DIP_A = 0.6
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


def _on_current(t: np.ndarray, act: CoilActivation) -> np.ndarray:
    """Current while the coil is commanded on, t measured from the command."""
    r_ratio = 1.0 + COIL_TEMPCO_PER_K * (act.temp_c - 40.0)
    i_ss = STEADY_CURRENT_40_A / r_ratio
    tau_l = act.delta_e40_s / -math.log(1.0 - ELECTRICAL_THRESHOLD_FRACTION) / r_ratio
    i_th = ELECTRICAL_THRESHOLD_FRACTION * STEADY_CURRENT_40_A
    i_p2 = SECOND_PEAK_40_A / r_ratio + 0.25
    t_end = act.delta_e_s + act.delta_m_s
    rise = i_ss * (1.0 - np.exp(-np.clip(t, 0.0, None) / tau_l))
    u = np.clip((t - act.delta_e_s) / act.delta_m_s, 0.0, 1.0)
    travel = i_th + (i_p2 - i_th) * u - DIP_A * np.sin(np.pi * u)
    hold = HOLD_CURRENT_A + (i_p2 - HOLD_CURRENT_A) * np.exp(-np.clip(t - t_end, 0.0, None) / TAU_HOLD_S)
    return np.where(t < 0.0, 0.0, np.where(t < act.delta_e_s, rise, np.where(t < t_end, travel, hold)))


def coil_current(t_s: np.ndarray, act: CoilActivation | None) -> np.ndarray:
    """Coil current in amperes at run times ``t_s`` for activation ``act``."""
    if act is None:
        return np.zeros_like(t_s)
    t = t_s - act.t_on_s
    on = _on_current(t, act)
    if math.isinf(act.t_off_s):
        return on
    t_off_rel = act.t_off_s - act.t_on_s
    i_off = float(_on_current(np.array([t_off_rel]), act)[0])
    decay = i_off * np.exp(-np.clip(t_s - act.t_off_s, 0.0, None) / TAU_OFF_S)
    return np.where(t_s < act.t_off_s, on, decay)
