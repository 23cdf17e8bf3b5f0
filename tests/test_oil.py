"""Oil-temperature laws (services/plant_bench/oil.py) and their effect on the lift (docs/model.md §9)."""

from __future__ import annotations

import math
from dataclasses import fields

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.params import ActuatorParams
from services.plant_bench import oil
from valvebench.sweep import sweep_point

from oracles import bisect_root, first_crossing

TEMPS = st.floats(-30.0, 150.0)


def _walther_cst(temp_c: float) -> float:
    """ASTM D341 through ν40 = 48 and ν100 = 8.5 cSt, written out independently of oil.py."""
    def w(nu: float) -> float:
        return math.log10(math.log10(nu + 0.7))

    x40, x100 = math.log10(313.15), math.log10(373.15)
    b = (w(48.0) - w(8.5)) / (x100 - x40)
    a = w(48.0) + b * x40
    return 10.0 ** (10.0 ** (a - b * math.log10(temp_c + 273.15))) - 0.7


@pytest.mark.parametrize(("temp_c", "nu_cst"), [(40.0, 48.0), (100.0, 8.5)])
def test_vogel_fit_passes_through_the_grade_points(temp_c, nu_cst):
    assert oil.kinematic_viscosity_cst(temp_c) == pytest.approx(nu_cst, rel=0.005)


@pytest.mark.parametrize("temp_c", [0.0, 40.0, 100.0])
def test_vogel_fit_passes_through_the_walther_line_at_its_fit_points(temp_c):
    assert oil.kinematic_viscosity_cst(temp_c) == pytest.approx(_walther_cst(temp_c), rel=1e-6)


@pytest.mark.parametrize("temp_c", [20.0, 60.0, 80.0])
def test_vogel_stays_near_the_walther_line_between_fit_points(temp_c):
    assert oil.kinematic_viscosity_cst(temp_c) == pytest.approx(_walther_cst(temp_c), rel=0.03)


@settings(max_examples=60, deadline=None)
@given(a=TEMPS, b=TEMPS)
def test_viscosity_decreases_with_temperature(a, b):
    lo, hi = sorted((a, b))
    if hi - lo < 1e-6:
        return
    assert oil.kinematic_viscosity_cst(hi) < oil.kinematic_viscosity_cst(lo)
    assert oil.viscosity_ratio(hi) < oil.viscosity_ratio(lo)


def test_density_law():
    assert oil.density_kg_m3(15.0) == 860.0
    assert oil.density_kg_m3(115.0) == pytest.approx(860.0 * (1.0 - 0.065))
    assert oil.density_kg_m3(40.0) < oil.density_kg_m3(0.0)


def test_viscosity_ratio_is_one_at_40c():
    assert oil.viscosity_ratio(40.0) == pytest.approx(1.0, rel=1e-12)


@settings(max_examples=60, deadline=None)
@given(a=TEMPS, b=TEMPS, delay_ms=st.floats(0.2, 2.0))
def test_electrical_delay_is_longer_when_hotter(a, b, delay_ms):
    lo, hi = sorted((a, b))
    if hi - lo < 1e-3:
        return
    assert oil.electrical_delay_s(delay_ms * 1e-3, hi) > oil.electrical_delay_s(delay_ms * 1e-3, lo)


def _rl_threshold_time_s(inductance_h: float, resistance_ohm: float, volts: float, threshold_a: float) -> float:
    """When the current of L di/dt = V − R i from 0 reaches ``threshold_a``, by numerical integration
    (steps of a two-thousandth of L/R)."""
    hit = first_crossing(lambda t, i: ((volts - resistance_ohm * i[0]) / inductance_h,), (0.0,), 0.1,
                         inductance_h / resistance_ohm / 2000.0, lambda i: i[0] - threshold_a)
    return hit[0] if hit is not None else math.inf


def test_electrical_delay_is_an_rl_circuit_reaching_a_fixed_threshold():
    """The coil as a circuit: V = 12 V, R_40 = 3 Ω (4 A), threshold 60 % of 4 A, L chosen so
    that 40 °C gives 1 ms; warmer copper (R = R_40 (1 + 0.00393 ΔT)) reaches it later."""
    volts, r40 = 12.0, 3.0
    threshold = 0.6 * volts / r40
    inductance = bisect_root(lambda ell: _rl_threshold_time_s(ell, r40, volts, threshold) - 1.0e-3, 1e-4, 1e-1,
                             xtol=1e-14)
    for temp_c in (0.0, 40.0, 90.0, 140.0):
        resistance = r40 * (1.0 + 0.00393 * (temp_c - 40.0))
        expected = _rl_threshold_time_s(inductance, resistance, volts, threshold)
        assert oil.electrical_delay_s(1.0e-3, temp_c) == pytest.approx(expected, rel=1e-6), temp_c
    assert oil.electrical_delay_s(1.0e-3, 40.0) == pytest.approx(1.0e-3, rel=1e-12)


def test_at_40c_the_parameters_are_the_design_values():
    base = ActuatorParams()
    warm = oil.at_temperature(base, 40.0).params
    for f in fields(ActuatorParams):
        if f.name == "oil_density_kg_m3":
            assert getattr(warm, f.name) == pytest.approx(860.0 * (1.0 - 6.5e-4 * 25.0))
        else:
            assert getattr(warm, f.name) == pytest.approx(getattr(base, f.name), rel=1e-12), f.name


def test_cold_oil_damps_more_and_slows_the_solenoids():
    base = ActuatorParams()
    cold, hot = oil.at_temperature(base, 0.0).params, oil.at_temperature(base, 80.0).params
    for name in ("zeta_open", "zeta_close", "zeta_dwell", "delta1_magnetic_s", "delta2_magnetic_s", "delta1_off_s"):
        assert getattr(cold, name) > getattr(base, name) > getattr(hot, name), name
    assert cold.damper_area0_m2 < base.damper_area0_m2 < hot.damper_area0_m2
    # the laws of the model at a viscosity ratio taken from the Walther line and the density
    # law written out here, not from oil.py (the Vogel fit passes through the line at 0 °C)
    rho = lambda t: 860.0 * (1.0 - 6.5e-4 * (t - 15.0))  # noqa: E731
    r = _walther_cst(0.0) * rho(0.0) / (_walther_cst(40.0) * rho(40.0))
    assert r == pytest.approx(oil.viscosity_ratio(0.0), rel=1e-5)
    assert cold.zeta_open == pytest.approx(0.95 * (0.70 + 0.30 * math.sqrt(r)))
    assert cold.zeta_close == pytest.approx(1.0 * (0.5 + 0.5 * math.sqrt(r)))
    assert cold.delta1_off_s == pytest.approx(1.8e-3 * (0.6 + 0.4 * math.sqrt(r)))
    assert cold.zeta_dwell == pytest.approx(8.0 * (0.5 + 0.5 * math.sqrt(r)))
    assert cold.delta1_magnetic_s == pytest.approx(2.5e-3 * (0.85 + 0.15 * math.sqrt(r)))
    assert cold.delta2_magnetic_s == pytest.approx(0.5e-3 * (0.85 + 0.15 * math.sqrt(r)))
    assert cold.damper_area0_m2 == pytest.approx(4.0e-6 / (0.7 + 0.3 * math.sqrt(r)))
    assert cold.damper_area_min_m2 == pytest.approx(0.4e-6 / (0.7 + 0.3 * math.sqrt(r)))
    assert cold.oil_density_kg_m3 == pytest.approx(rho(0.0))


@pytest.mark.parametrize(("temp_c", "lift_mm"), [(0.0, 5.2), (20.0, 7.6), (40.0, 9.0), (80.0, 10.25)])
def test_lift_at_5ms_lag_against_oil_temperature(temp_c, lift_mm):
    assert sweep_point(1200, temp_c, 5e-3)["lift_mm"] == pytest.approx(lift_mm, abs=0.15)
