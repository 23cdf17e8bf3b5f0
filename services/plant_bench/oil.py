"""Oil-temperature laws of the actuator (docs/model.md §9).

Viscosity of an SAE 5W-20-like oil (ν40 = 48 cSt, ν100 = 8.5 cSt) follows a
Vogel law ν(T) = a·exp(b / (T + c)), fitted through the Walther (ASTM D341)
line at 0, 40 and 100 °C. Density ρ(T) = 860 [1 − 6.5e-4 (T − 15)].
The ratio r = μ(T)/μ(40 °C) scales damping, damper areas and solenoid delays.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from functools import lru_cache

from common.params import ActuatorParams

NU40_CST = 48.0
NU100_CST = 8.5
COIL_TEMPCO_PER_K = 0.00393
"""Copper resistance temperature coefficient."""
ELECTRICAL_THRESHOLD_FRACTION = 0.6
"""At 40 °C the armature starts moving when the coil current reaches 60 % of V/R_40."""


def _walther_nu_cst(temp_c: float) -> float:
    """ASTM D341: log10 log10(ν + 0.7) = A − B log10(T_K), through ν40 and ν100."""
    t40, t100 = math.log10(313.15), math.log10(373.15)
    w40 = math.log10(math.log10(NU40_CST + 0.7))
    w100 = math.log10(math.log10(NU100_CST + 0.7))
    slope = (w40 - w100) / (t100 - t40)
    intercept = w40 + slope * t40
    w = intercept - slope * math.log10(temp_c + 273.15)
    return 10.0 ** (10.0**w) - 0.7


@lru_cache(maxsize=1)
def vogel_coefficients() -> tuple[float, float, float]:
    """Return (a_cst, b_k, c_k) of ν = a·exp(b/(T + c)) through the Walther line at 0, 40, 100 °C."""
    temps = (0.0, 40.0, 100.0)
    logs = [math.log(_walther_nu_cst(t)) for t in temps]
    # ln ν = ln a + b/(T + c): eliminate ln a and b, solve for c by bisection.
    ratio = (logs[0] - logs[1]) / (logs[1] - logs[2])

    def residual(c: float) -> float:
        return (1 / (temps[0] + c) - 1 / (temps[1] + c)) / (1 / (temps[1] + c) - 1 / (temps[2] + c)) - ratio

    lo, hi = 1.0, 1000.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if residual(lo) * residual(mid) <= 0:
            hi = mid
        else:
            lo = mid
    c = 0.5 * (lo + hi)
    b = (logs[0] - logs[1]) / (1 / (temps[0] + c) - 1 / (temps[1] + c))
    a = math.exp(logs[1] - b / (temps[1] + c))
    return a, b, c


def kinematic_viscosity_cst(temp_c: float) -> float:
    """Vogel law ν(T) in cSt."""
    a, b, c = vogel_coefficients()
    return a * math.exp(b / (temp_c + c))


def density_kg_m3(temp_c: float) -> float:
    """ρ(T) = 860 [1 − 6.5e-4 (T − 15)]."""
    return 860.0 * (1.0 - 6.5e-4 * (temp_c - 15.0))


def viscosity_ratio(temp_c: float) -> float:
    """r = μ(T) / μ(40 °C), dynamic viscosity μ = ν ρ."""
    return (kinematic_viscosity_cst(temp_c) * density_kg_m3(temp_c)) / (
        kinematic_viscosity_cst(40.0) * density_kg_m3(40.0)
    )


def electrical_delay_s(delay40_s: float, temp_c: float) -> float:
    """RL delay to the armature threshold current; R = R_40 (1 + 0.00393 (T − 40)).

    i(t) = (V/R)(1 − e^{−tR/L}) reaches the fixed threshold f·V/R_40 at
    t = −(L/R) ln(1 − f R/R_40); calibrated so that t = delay40_s at 40 °C.
    """
    resistance_ratio = 1.0 + COIL_TEMPCO_PER_K * (temp_c - 40.0)
    f = ELECTRICAL_THRESHOLD_FRACTION
    tau40_s = delay40_s / -math.log(1.0 - f)
    return -(tau40_s / resistance_ratio) * math.log(1.0 - min(f * resistance_ratio, 0.999))


@dataclass(frozen=True)
class OilState:
    """Parameters that depend on oil temperature, evaluated at one temperature."""

    temp_c: float
    viscosity_ratio: float
    params: ActuatorParams


def at_temperature(base: ActuatorParams, temp_c: float) -> OilState:
    """Return ``base`` with damping, damper areas, density and delays at ``temp_c``."""
    r = viscosity_ratio(temp_c)
    sr = math.sqrt(r)
    area_scale = 1.0 / (0.7 + 0.3 * sr)
    params = replace(
        base,
        zeta_open=base.zeta_open * (0.70 + 0.30 * sr),
        zeta_close=base.zeta_close * (0.5 + 0.5 * sr),
        zeta_dwell=base.zeta_dwell * (0.5 + 0.5 * sr),
        damper_area0_m2=base.damper_area0_m2 * area_scale,
        damper_area_min_m2=base.damper_area_min_m2 * area_scale,
        oil_density_kg_m3=density_kg_m3(temp_c),
        delta1_electrical_s=electrical_delay_s(base.delta1_electrical_s, temp_c),
        delta2_electrical_s=electrical_delay_s(base.delta2_electrical_s, temp_c),
        delta1_magnetic_s=base.delta1_magnetic_s * (0.85 + 0.15 * sr),
        delta2_magnetic_s=base.delta2_magnetic_s * (0.85 + 0.15 * sr),
        delta1_off_s=base.delta1_off_s * (0.6 + 0.4 * sr),
    )
    return OilState(temp_c=temp_c, viscosity_ratio=r, params=params)
