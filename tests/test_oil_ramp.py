"""Adaptive control through an oil-temperature ramp (issue: operator's bench).

25 → 90 °C over 60 s at 1200 r/min: the closed loop holds 9 mm within 0.5 mm in
steady state while a fixed-lag open loop drifts by more than 1 mm.
"""

from __future__ import annotations

import numpy as np

from common.scenario import load_scenario
from valvebench.runner import run_inproc


def test_closed_loop_holds_the_lift_through_the_oil_ramp_while_open_loop_drifts() -> None:
    closed = run_inproc(load_scenario("oil-ramp")).cycles
    opened = run_inproc(load_scenario("oil-ramp-open")).cycles
    # the plant really saw the ramp
    assert closed["oil_temp_c"][99] == 25.0 and closed["oil_temp_c"][-1] == 90.0
    assert closed["zeta_o_true"][-1] < 0.8 * closed["zeta_o_true"][99]
    steady = slice(70, None)  # from the 10th closed-loop cycle on
    error = np.abs(closed["lift_mm"][steady] - 9.0)
    assert closed["closed_loop"][steady].all()
    assert error.max() <= 0.5
    cold = np.mean(opened["lift_mm"][60:100])
    hot = np.mean(opened["lift_mm"][-100:])
    assert abs(hot - cold) > 1.0
    assert not opened["closed_loop"].any()
    # the MRAS followed the thinner oil: ζ̂_c settled lower when hot
    assert closed["zeta_c_hat"][-1] < closed["zeta_c_hat"][99] - 0.05
