"""Solenoid coil currents (services/plant_bench/coils.py) against the circuit they model.

Oracles: the driver's design values (4 A steady at 40 °C, threshold 60 % of it, second peak
3.2 A + 0.25 A, 1 A hold, 0.2 ms off decay, 0.3 ms hold decay), copper's resistance law,
and the electrical delay of services/plant_bench/oil.py: the RL rise the coil draws must
reach the armature's threshold exactly when oil.py says the armature starts to move.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.plant_bench.coils import CoilActivation, coil_current
from services.plant_bench.oil import electrical_delay_s

DT = 1e-6
"""A fine grid, so that times can be read to the microsecond."""


def _trace(temp_c: float = 40.0, t_off_s: float = math.inf, delta_m_s: float = 2.5e-3, n: int = 12000):
    delta_e = electrical_delay_s(1.0e-3, temp_c)
    act = CoilActivation(t_on_s=1e-3, t_off_s=t_off_s, delta_e_s=delta_e, delta_m_s=delta_m_s, delta_e40_s=1.0e-3,
                         temp_c=temp_c)
    return coil_current(0, DT, n, act), delta_e


def _at(trace: np.ndarray, t_s: float) -> float:
    return float(trace[int(round(t_s / DT))])


@pytest.mark.parametrize("temp_c", [0.0, 40.0, 100.0])
def test_the_rl_rise_reaches_the_threshold_when_the_electrical_delay_ends(temp_c):
    trace, delta_e = _trace(temp_c)
    ratio = 1.0 + 0.00393 * (temp_c - 40.0)
    assert np.all(trace[:1000] == 0.0)  # nothing before the command (at 1 ms)
    # 2.4 A (60 % of 4 A at 40 °C) reached as the armature starts, whatever the copper's temperature
    assert _at(trace, 1e-3 + delta_e) == pytest.approx(2.4, abs=2e-3)
    assert _at(trace, 1e-3 + delta_e - 20e-6) < 2.4
    # an RL rise towards V/R (4 A at 40 °C, less in hot copper): i = (4/r)(1 − e^(−t/τ)), and
    # i(δ_e) = 2.4 A gives e^(−δ_e/τ) = 1 − 0.6 r, so half-way i = (4/r)(1 − √(1 − 0.6 r))
    assert _at(trace, 1e-3 + delta_e / 2) == pytest.approx((4.0 / ratio) * (1.0 - math.sqrt(1.0 - 0.6 * ratio)),
                                                           abs=2e-3)


@pytest.mark.parametrize("temp_c", [0.0, 40.0, 100.0])
def test_the_armature_travel_ends_at_the_second_peak_then_the_driver_holds(temp_c):
    trace, delta_e = _trace(temp_c)
    ratio = 1.0 + 0.00393 * (temp_c - 40.0)
    t_end = 1e-3 + delta_e + 2.5e-3
    second_peak = 3.2 / ratio + 0.25
    k_end = int(round(t_end / DT))
    assert trace[k_end - 20:k_end + 20].max() == pytest.approx(second_peak, abs=5e-3)
    # the back-EMF dip: half-way through the travel the current is 1 A below the straight line
    mid = 1e-3 + delta_e + 1.25e-3
    assert _at(trace, mid) == pytest.approx(0.5 * (2.4 + second_peak) - 1.0, abs=2e-3)
    # then it decays to the 1 A hold with τ = 0.3 ms
    assert _at(trace, t_end + 0.3e-3) == pytest.approx(1.0 + (second_peak - 1.0) / math.e, abs=2e-3)
    assert _at(trace, t_end + 5e-3) == pytest.approx(1.0, abs=1e-3)


def test_after_the_off_command_the_current_decays_with_0_2_ms():
    trace, delta_e = _trace(t_off_s=8e-3)
    before = _at(trace, 8e-3 - DT)
    assert _at(trace, 8e-3) == pytest.approx(before, abs=1e-3)  # no jump at the command
    assert _at(trace, 8e-3 + 0.2e-3) == pytest.approx(before / math.e, rel=1e-2)
    assert _at(trace, 8e-3 + 2e-3) < 1e-4


def test_an_off_command_during_the_rise_decays_from_where_the_current_was():
    trace, delta_e = _trace(t_off_s=1e-3 + 0.5e-3)
    assert delta_e > 0.5e-3
    peak = trace.max()
    assert peak < 2.4 and _at(trace, 1.5e-3 + 0.2e-3) == pytest.approx(peak / math.e, rel=2e-2)


def test_no_activation_no_current_and_the_grid_is_the_plant_tick():
    assert np.array_equal(coil_current(0, 40e-6, 50, None), np.zeros(50))
    fine, _ = _trace()
    act = CoilActivation(1e-3, math.inf, electrical_delay_s(1.0e-3, 40.0), 2.5e-3, 1.0e-3, 40.0)
    coarse = coil_current(7, 40e-6, 100, act)  # ticks 7 … 106 of 40 µs
    assert np.allclose(coarse, fine[[(7 + k) * 40 for k in range(100)]], atol=1e-12)
