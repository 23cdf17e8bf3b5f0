"""EPVA truth model: the valve's mechanics on the 40 µs grid (docs/model.md §3, §5).

Forces on the moving mass m, by stage (x > 0 opens the valve):

1. Opening:  m ẍ = A·P_a(t) + A_c·P_oil − F_0 − k x − c_o ẋ − F_c·sgn(ẋ)
2. Dwell:    the check valve traps oil, P_oil,d = P_0 [V_0 / (V_0 − A_c (x_lock − x))]^n,
             damping c_d; x_lock follows x if the valve moves further open.
3. Closing:  free return with c_c, plus the orifice pressure of the oil leaving the
             cap chamber, ΔP = ρ A_c² ẋ² / (2 C_d² A_f(x)²), with A_f = A_f0 above x_h
             and shrinking linearly to A_f,min at the seat below it (the damper).
             The timing table of docs/model.md §11 (seat at 31.4 ms from 9 mm,
             29.3 ms from 2.94 mm) is met only with the orifice acting over the whole
             return; with it acting below x_h alone the 9 mm valve seats 0.75 ms early.

The cylinder pressure P_a charges towards P_s with τ_charge while the air force
acts (t2 ≤ t < t4) and exhausts with τ_exhaust otherwise; it is integrated in
closed form. The seat (x = 0) and the stroke stop are hard limits. The latch
engages at the first velocity reversal after t4 and holds until t6.
Coulomb friction uses F_c·tanh(ẋ/v_ε) so that the stiff latch does not chatter.

``advance`` integrates with RK4 sub-steps that are split at event times, so a
run gives the same samples whatever the frame size. The same source, not
compiled, is the fine-step pure-Python reference (``advance_reference``) used
as the test oracle and the speed baseline.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from common.params import ActuatorParams

# Stages
OPENING = 1.0
LATCHED = 2.0
CLOSING = 3.0

# State vector indices
S_X, S_V, S_PA, S_STAGE, S_XLOCK, S_P0, S_SEATED = range(7)
STATE_SIZE = 7

# Event-time vector indices (seconds, run time)
E_AIR_ON, E_AIR_OFF, E_RELEASE = range(3)
EVENT_SIZE = 3

# Truth-record indices (seconds, run time; metres)
R_OPEN_T, R_PEAK_X, R_PEAK_T, R_LATCH_T, R_DAMPER_T, R_SEAT_T, R_SEAT_V, R_AREA, R_OPENED = range(9)
RECORD_SIZE = 9

# Parameter vector indices
(
    P_M, P_K, P_F0, P_A, P_AC, P_PS, P_POIL, P_TAU_C, P_TAU_E, P_CO, P_CD, P_CC, P_FC, P_N, P_V0,
    P_XH, P_AF0, P_AFMIN, P_CDIS, P_RHO, P_XSTOP, P_VEPS, P_XOPEN,
) = range(23)
PARAM_SIZE = 23

FRICTION_VELOCITY_M_S = 5e-3
"""v_ε of the smoothed Coulomb friction."""


def param_vector(p: ActuatorParams, supply_pa: float | None = None, friction_n: float | None = None) -> np.ndarray:
    """Pack ``p`` (already at the oil temperature) into the kernel's parameter vector."""
    m = p.moving_mass_kg
    wn = math.sqrt(p.spring_rate_n_m / m)
    v = np.empty(PARAM_SIZE)
    v[P_M] = m
    v[P_K] = p.spring_rate_n_m
    v[P_F0] = p.spring_preload_n
    v[P_A] = p.piston_area_m2
    v[P_AC] = p.cap_area_m2
    v[P_PS] = p.supply_pressure_pa if supply_pa is None else supply_pa
    v[P_POIL] = p.oil_pressure_pa
    v[P_TAU_C] = p.tau_charge_s
    v[P_TAU_E] = p.tau_exhaust_s
    v[P_CO] = 2.0 * p.zeta_open * wn * m
    v[P_CD] = 2.0 * p.zeta_dwell * wn * m
    v[P_CC] = 2.0 * p.zeta_close * wn * m
    v[P_FC] = p.coulomb_friction_n if friction_n is None else friction_n
    v[P_N] = p.polytropic_n
    v[P_V0] = p.latch_volume_m3
    v[P_XH] = p.damper_height_m
    v[P_AF0] = p.damper_area0_m2
    v[P_AFMIN] = p.damper_area_min_m2
    v[P_CDIS] = p.discharge_coefficient
    v[P_RHO] = p.oil_density_kg_m3
    v[P_XSTOP] = p.stroke_stop_m
    v[P_VEPS] = FRICTION_VELOCITY_M_S
    v[P_XOPEN] = p.open_threshold_m
    return v


def new_state() -> np.ndarray:
    """A seated valve at rest, cylinder vented."""
    s = np.zeros(STATE_SIZE)
    s[S_STAGE] = CLOSING
    s[S_SEATED] = 1.0
    return s


def new_record() -> np.ndarray:
    """An empty truth record for one event."""
    r = np.full(RECORD_SIZE, np.nan)
    r[R_PEAK_X] = 0.0
    r[R_AREA] = 0.0
    r[R_OPENED] = 0.0
    return r


def new_events() -> np.ndarray:
    """No event scheduled."""
    return np.full(EVENT_SIZE, np.inf)


_INTERPRETED = globals().get("_INTERPRETED", False)
"""True in the interpreted copy of this module that ``advance_reference`` comes from."""
_kernel = (lambda f: f) if _INTERPRETED else numba.njit(cache=True, fastmath=False)
"""The kernels are module-level functions, so numba's on-disk cache is reused by every
process (kernels built in a closure were keyed by their dispatchers and compiled anew,
~1.1 s, at every start)."""


@_kernel
def pressure(pa0, t, air_on, prm):
    """Closed-form first-order charge/exhaust of the cylinder after time t."""
    if air_on:
        return prm[P_PS] + (pa0 - prm[P_PS]) * math.exp(-t / prm[P_TAU_C])
    return pa0 * math.exp(-t / prm[P_TAU_E])

@_kernel
def accel(x, v, pa, stage, x_lock, p0, prm):
    """ẍ from the force balance of the current stage."""
    f = prm[P_A] * pa - prm[P_F0] - prm[P_K] * x - prm[P_FC] * math.tanh(v / prm[P_VEPS])
    if stage == LATCHED:
        dv = prm[P_AC] * (x_lock - x)
        if dv < 0.0:
            dv = 0.0
        gap = prm[P_V0] - dv
        if gap < 0.05 * prm[P_V0]:
            gap = 0.05 * prm[P_V0]
        f += prm[P_AC] * p0 * (prm[P_V0] / gap) ** prm[P_N] - prm[P_CD] * v
    elif stage == CLOSING:
        f += prm[P_AC] * prm[P_POIL] - prm[P_CC] * v
        if v < 0.0:
            # oil leaves the cap chamber through the orifice over the whole
            # return; the damper spear narrows it below x_h
            xf = x if x > 0.0 else 0.0
            if xf > prm[P_XH]:
                xf = prm[P_XH]
            af = prm[P_AFMIN] + (prm[P_AF0] - prm[P_AFMIN]) * xf / prm[P_XH]
            dp = prm[P_RHO] * prm[P_AC] ** 2 * v * v / (2.0 * prm[P_CDIS] ** 2 * af * af)
            f += prm[P_AC] * dp
    else:
        f += prm[P_AC] * prm[P_POIL] - prm[P_CO] * v
    return f / prm[P_M]

@_kernel
def substep(s, prm, t, h, air_on, rec):
    """Advance the state by h from time t with no event inside (t, t+h)."""
    pa0 = s[S_PA]
    pa_end = pressure(pa0, h, air_on, prm)
    if s[S_SEATED] > 0.0:
        net = prm[P_A] * pa0 + prm[P_AC] * prm[P_POIL] - prm[P_F0]
        if net <= prm[P_FC]:
            s[S_PA] = pa_end
            return
        s[S_SEATED] = 0.0
    x, v = s[S_X], s[S_V]
    stage, x_lock, p0 = s[S_STAGE], s[S_XLOCK], s[S_P0]
    pa_mid = pressure(pa0, 0.5 * h, air_on, prm)
    a1 = accel(x, v, pa0, stage, x_lock, p0, prm)
    x2, v2 = x + 0.5 * h * v, v + 0.5 * h * a1
    a2 = accel(x2, v2, pa_mid, stage, x_lock, p0, prm)
    x3, v3 = x + 0.5 * h * v2, v + 0.5 * h * a2
    a3 = accel(x3, v3, pa_mid, stage, x_lock, p0, prm)
    x4, v4 = x + h * v3, v + h * a3
    a4 = accel(x4, v4, pa_end, stage, x_lock, p0, prm)
    xn = x + h * (v + 2.0 * v2 + 2.0 * v3 + v4) / 6.0
    vn = v + h * (a1 + 2.0 * a2 + 2.0 * a3 + a4) / 6.0
    t_end = t + h
    if xn > prm[P_XSTOP]:
        xn = prm[P_XSTOP]
        if vn > 0.0:
            vn = 0.0
    seated = False
    if xn <= 0.0:
        frac = x / (x - xn) if x > xn else 1.0
        if stage == CLOSING and rec[R_OPENED] > 0.0 and math.isnan(rec[R_SEAT_T]):
            rec[R_SEAT_T] = t + frac * h
            rec[R_SEAT_V] = -(v + frac * (vn - v))
        xn, vn, seated = 0.0, 0.0, True
    # truth record
    rec[R_AREA] += 0.5 * (x + xn) * h
    thr = prm[P_XOPEN]
    if x <= thr < xn and math.isnan(rec[R_OPEN_T]):
        rec[R_OPEN_T] = t + h * (thr - x) / (xn - x)
        rec[R_OPENED] = 1.0
    if stage != CLOSING and xn > rec[R_PEAK_X]:
        rec[R_PEAK_X] = xn
        rec[R_PEAK_T] = t_end
    if stage == CLOSING and x >= prm[P_XH] > xn and math.isnan(rec[R_DAMPER_T]):
        rec[R_DAMPER_T] = t + h * (x - prm[P_XH]) / (x - xn)
    # latch: the valve stops opening once the air force is gone (a velocity
    # reversal, or resting at the stroke stop where the velocity was clamped)
    if stage == OPENING and not air_on and vn <= 0.0 and xn > 0.0:
        s[S_STAGE] = LATCHED
        s[S_XLOCK] = xn
        s[S_P0] = prm[P_POIL]
        rec[R_LATCH_T] = t_end
    elif stage == LATCHED and xn > x_lock:
        s[S_XLOCK] = xn
    s[S_X], s[S_V], s[S_PA] = xn, vn, pa_end
    s[S_SEATED] = 1.0 if seated else 0.0

@_kernel
def advance(s, prm, ev, rec, tick0, n_ticks, dt, n_sub, out_x):
    """Integrate n_ticks ticks of length dt from tick ``tick0`` (run time tick0·dt).

    ``out_x[j]`` receives the displacement at the start of tick j. Stage
    changes happen exactly at the event times in ``ev``. Times are formed
    from whole tick numbers so that any split into frames gives the same bits.
    """
    h_max = dt / n_sub
    for j in range(n_ticks):
        out_x[j] = s[S_X]
        t = (tick0 + j) * dt
        t_stop = (tick0 + j + 1) * dt
        while t < t_stop - 1e-15:
            # stage changes due at t
            if t >= ev[E_AIR_ON] and s[S_STAGE] == CLOSING and t < ev[E_RELEASE] and rec[R_OPENED] == 0.0 and math.isnan(rec[R_LATCH_T]):
                s[S_STAGE] = OPENING
            if t >= ev[E_RELEASE] and s[S_STAGE] != CLOSING:
                s[S_STAGE] = CLOSING
            air_on = ev[E_AIR_ON] <= t < ev[E_AIR_OFF]
            t_next = t_stop
            for k in range(EVENT_SIZE):
                if t < ev[k] < t_next:
                    t_next = ev[k]
            if s[S_SEATED] > 0.0 and not air_on and s[S_PA] * prm[P_A] + prm[P_AC] * prm[P_POIL] - prm[P_F0] <= prm[P_FC]:
                # at rest on the seat with no air coming: closed form for the pressure
                s[S_PA] = pressure(s[S_PA], t_next - t, False, prm)
                t = t_next
                continue
            n = int(math.ceil((t_next - t) / h_max - 1e-9))
            if n < 1:
                n = 1
            h = (t_next - t) / n
            for _ in range(n):
                substep(s, prm, t, h, air_on, rec)
                t += h
            t = t_next


def _interpreted_copy():
    """This module's source executed again with the kernels left as plain Python."""
    import importlib.util
    import sys

    spec = importlib.util.spec_from_file_location(__name__ + "_interpreted", __file__)
    module = importlib.util.module_from_spec(spec)
    module._INTERPRETED = True
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


if not _INTERPRETED:
    advance_reference = _interpreted_copy().advance
    """The same equations, interpreted: the fine-step oracle (use n_sub ≥ 40)."""
