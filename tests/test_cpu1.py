"""CPU1: the per-event laws (control.py), the COM's first-order pole, and the core's mode logic."""

from __future__ import annotations

import math
import time
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from common import com
from common.messages import EventCommand
from common.params import ActuatorParams, Interlocks
from common.timebase import CRANK_RESOLUTION_DEG, TICK_S
from services.cpu1_event import control
from services.cpu1_event.core import Cpu1Config, Cpu1Core, Reference
from services.cpu1_event.law import LoadedLaw
from services.cpu1_event.paper import PaperLaw
from services.cpu2_fast.mras import ZETA_START

from helpers import event_estimates as _estimates
from oracles import first_crossing, integrate

NOMINAL = ActuatorParams().nominal()
WN = NOMINAL.omega_n_rad_s
X_E0 = NOMINAL.x_e0_m
X_SS = NOMINAL.x_ss_m

finite = dict(allow_nan=False, allow_infinity=False)

# -- PI with conditional integration --------------------------------------------------


@settings(max_examples=300, deadline=None)
@given(ff=st.floats(-0.02, 0.02, **finite), error=st.floats(-2.0, 2.0, **finite),
       integral=st.floats(-0.01, 0.01, **finite), kp=st.floats(0.0, 1e-3, **finite),
       ki=st.floats(0.0, 1e-2, **finite), gain=st.floats(0.5, 2.0, **finite),
       lo=st.floats(0.0, 5e-3, **finite), width=st.floats(1e-4, 1e-2, **finite))
def test_pi_anti_windup(ff, error, integral, kp, ki, gain, lo, width):
    hi = lo + width
    out = control.pi_step(ff, error, integral, kp, ki, gain, lo, hi)
    assert lo <= out.command <= hi
    unclipped = ff + out.proportional + out.integral
    if out.saturated:
        assert out.integral == integral  # frozen while the command would leave its bounds
    else:
        assert lo <= unclipped <= hi and out.command == unclipped
    assert out.command == min(max(unclipped, lo), hi)
    # P and the integrator's step are linear in the error, and both act with its sign
    double = control.pi_step(ff, 2.0 * error, integral, kp, ki, gain, lo, hi)
    assert double.proportional == pytest.approx(2.0 * out.proportional, rel=1e-12, abs=1e-300)
    assert out.proportional * error >= 0.0 and (out.integral - integral) * error >= 0.0
    if not out.saturated and not double.saturated:
        # (to the rounding of adding a step to the integral: a few of its ulps)
        assert double.integral - integral == pytest.approx(2.0 * (out.integral - integral), rel=1e-9,
                                                           abs=4.0 * math.ulp(integral) + 1e-18)
    # no error: nothing moves
    still = control.pi_step(ff, 0.0, integral, kp, ki, gain, lo, hi)
    assert still.proportional == 0.0 and still.integral == integral
    assert still.command == min(max(ff + integral, lo), hi)


def test_pi_step_by_hand():
    """ff 5 ms, e = 1, Kp 0.06 ms, Ki 0.4 ms, g = 1, in [2.5, 8] ms: P 0.06 ms, I 0.4 ms, u 5.46 ms;
    with g = 2 twice the parts; from I = 2.9 ms the step would leave 8 ms: I stays, u = 7.96 ms."""
    out = control.pi_step(5e-3, 1.0, 0.0, 0.06e-3, 0.4e-3, 1.0, 2.5e-3, 8e-3)
    assert (out.proportional, out.integral, out.command) == pytest.approx((0.06e-3, 0.4e-3, 5.46e-3), rel=1e-12)
    assert not out.saturated
    out = control.pi_step(5e-3, 1.0, 0.0, 0.06e-3, 0.4e-3, 2.0, 2.5e-3, 8e-3)
    assert (out.proportional, out.integral, out.command) == pytest.approx((0.12e-3, 0.8e-3, 5.92e-3), rel=1e-12)
    out = control.pi_step(5e-3, 1.0, 2.9e-3, 0.06e-3, 0.4e-3, 1.0, 2.5e-3, 8e-3)
    assert out.saturated and out.integral == 2.9e-3 and out.command == pytest.approx(7.96e-3, rel=1e-12)
    out = control.pi_step(5e-3, 1.0, 3.0e-3, 0.06e-3, 0.4e-3, 1.0, 2.5e-3, 8e-3)
    assert out.saturated and out.command == 8e-3  # clipped at the bound


def test_pi_integrates_a_persistent_error_and_freezes_at_the_limit():
    integral, commands = 0.0, []
    for _ in range(200):
        out = control.pi_step(5e-3, 1.0, integral, 0.06e-3, 0.4e-3, 1.0, 2.5e-3, 8e-3)
        integral = out.integral
        commands.append(out.command)
    assert commands[0] < commands[1] < commands[2]
    assert commands[-1] == commands[-2] <= 8e-3
    # the integrator stopped where one more step would have crossed the limit
    assert 5e-3 + 0.06e-3 + integral <= 8e-3 < 5e-3 + 0.06e-3 + integral + 0.4e-3
    back = control.pi_step(5e-3, -1.0, integral, 0.06e-3, 0.4e-3, 1.0, 2.5e-3, 8e-3)
    assert back.command < 8e-3  # no wound-up integrator to unwind


@settings(max_examples=100, deadline=None)
@given(a=st.floats(0.0, 10.0, **finite), b=st.floats(0.0, 10.0, **finite))
def test_error_gain_grows_with_the_error_between_its_bounds(a, b):
    lo, hi = sorted((a, b))
    assert 0.5 <= control.error_gain(lo) <= control.error_gain(hi) <= 2.0


def test_error_gain_points():
    """g(|e|) = min(2, 0.5 + |e_mm|/0.5) [P], at hand-worked points."""
    assert control.error_gain(0.0) == 0.5
    assert control.error_gain(0.25) == 1.0
    assert control.error_gain(0.5) == 1.5
    assert control.error_gain(0.75) == 2.0
    assert control.error_gain(5.0) == 2.0


# -- first-order pole of the COM ----------------------------------------------------------


def _com_roots(zeta: float) -> np.ndarray:
    """Roots of the COM's characteristic polynomial s² + 2ζω_n s + ω_n², by numpy."""
    return np.roots([1.0, 2.0 * zeta * WN, WN * WN])


@settings(max_examples=100, deadline=None)
@given(zeta=st.floats(1.0001, 5.0))
def test_dominant_pole_overdamped_is_the_slow_real_root(zeta):
    roots = _com_roots(zeta)
    assert np.all(roots.imag == 0.0)
    assert com.dominant_pole(zeta, WN) == pytest.approx(-roots.real.max(), rel=1e-6)
    assert 0.0 < com.dominant_pole(zeta, WN) < WN


@settings(max_examples=100, deadline=None)
@given(zeta=st.floats(0.05, 0.9999))
def test_dominant_pole_underdamped_is_the_decay_rate(zeta):
    roots = _com_roots(zeta)
    assert com.dominant_pole(zeta, WN) == pytest.approx(-roots.real[0], rel=1e-9)


def test_dominant_pole_is_continuous_at_critical_damping():
    assert com.dominant_pole(1.0, WN) == WN
    for eps in (1e-4, 1e-6, 1e-8, 1e-10):
        above, below = com.dominant_pole(1.0 + eps, WN), com.dominant_pole(1.0 - eps, WN)
        # the overdamped branch approaches ω_n like ω_n·(1 − √(2ε))
        assert abs(above - below) <= WN * (2.0 * math.sqrt(2.0 * eps) + 2.0 * eps)
    assert com.dominant_pole(1.0 + 1e-12, WN) == pytest.approx(WN, rel=1e-5)


# -- lift feedforward ---------------------------------------------------------------------


def _first_order_crossing_s(a: float, y0: float, y_inf: float, y_level: float) -> float:
    """When ẏ = a (y_inf − y) from y0 reaches y_level, by numerical integration (an independent oracle;
    steps of a two-thousandth of 1/a)."""
    return first_crossing(lambda t, y: (a * (y_inf - y[0]),), (y0,), 1.0, 1.0 / a / 2000.0,
                          lambda y: y[0] - y_level)[0]


@settings(max_examples=40, deadline=None)
@given(x_mm=st.floats(0.5, 11.5), zeta=st.floats(0.8, 2.0), diff_ms=st.floats(1.0, 3.5))
def test_first_order_feedforward_is_the_pulse_a_first_order_valve_needs(x_mm, zeta, diff_ms):
    """Δt_ff: how long the first-order model, ẋ = â_o (x_ss − x) from the seat, takes to reach x_d."""
    x, diff = x_mm * 1e-3, diff_ms * 1e-3
    a = -_com_roots(zeta).real.max()
    pulse = control.lift_feedforward_s("first", x, zeta, NOMINAL, X_SS, diff) - diff
    assert pulse == pytest.approx(_first_order_crossing_s(a, 0.0, X_SS, x), rel=1e-6)


@settings(max_examples=60, deadline=None)
@given(a_mm=st.floats(0.5, 11.5), b_mm=st.floats(0.5, 11.5), zeta=st.floats(0.8, 2.0))
def test_first_order_feedforward_increases_with_lift(a_mm, b_mm, zeta):
    assume(abs(a_mm - b_mm) > 1e-6)
    lo, hi = sorted((a_mm * 1e-3, b_mm * 1e-3))
    f = lambda x: control.lift_feedforward_s("first", x, zeta, NOMINAL, X_SS, 2.5e-3)  # noqa: E731
    assert f(lo) < f(hi)


@settings(max_examples=30, deadline=None)
@given(x_mm=st.floats(0.5, 11.5), zeta=st.floats(0.8, 2.0), diff_ms=st.floats(1.0, 3.5))
def test_exact_feedforward_gives_the_target_com_peak(x_mm, zeta, diff_ms):
    x, diff = x_mm * 1e-3, diff_ms * 1e-3
    lag = control.lift_feedforward_s("exact", x, zeta, NOMINAL, X_SS, diff)
    pulse = lag - diff
    assert 0.0 < pulse < 0.012
    peak = _com_pulse_peak_by_integration(zeta, -X_E0, X_SS - X_E0, pulse) + X_E0
    assert abs(peak - x) < 1e-6


def _com_pulse_peak_by_integration(zeta: float, y0: float, u: float, pulse_s: float) -> float:
    """Peak of ÿ + 2ζω_n ẏ + ω_n² y = ω_n² u(t), u a pulse of width ``pulse_s``, from rest at y0:
    integrated numerically through the pulse (every ẏ = 0 within it is a candidate), then on until
    ẏ = 0 (an independent oracle; steps of a thousandth of 1/ω_n)."""
    def com_ode(height):
        return lambda t, z: (z[1], WN * WN * (height - z[0]) - 2.0 * zeta * WN * z[1])

    h = 1.0 / WN / 1000.0
    candidates = [y0]

    def stationary(t, z) -> bool:
        candidates.append(z[0])
        return False  # not the end: the pulse goes on

    _, (y, v) = integrate(com_ode(u), (y0, 0.0), pulse_s, h, lambda z: z[1], stationary)
    candidates.append(y)
    if v > 0.0:
        candidates.append(first_crossing(com_ode(0.0), (y, v), 0.05, h, lambda z: z[1])[1][0])
    return max(candidates)


@settings(max_examples=40, deadline=None)
@given(zeta=st.floats(0.5, 2.5), pulse_ms=st.floats(0.2, 8.0))
def test_the_com_pulse_peak_is_the_peak_of_the_second_order_model(zeta, pulse_ms):
    peak = com.pulse_peak(zeta, WN, -X_E0, X_SS - X_E0, pulse_ms * 1e-3)
    # the peak is taken on the 10 µs steps, so it may lie below the true one by ½·ÿ·(5 µs)²:
    # up to 0.3 µm here (the sensor's quantum is 15 µm)
    expected = _com_pulse_peak_by_integration(zeta, -X_E0, X_SS - X_E0, pulse_ms * 1e-3)
    assert expected - 3e-7 <= peak <= expected + 1e-9


@pytest.mark.parametrize("zeta", [0.8, 1.14, 1.8])
@pytest.mark.parametrize(("y0", "u", "pulse_s"), [(-X_E0, X_SS - X_E0, 2.5e-3), (9e-3 - X_E0, 0.0, 0.0)])
def test_the_com_sensitivity_is_the_derivative_in_zeta(zeta, y0, u, pulse_s):
    """s = ∂y/∂ζ, against a central difference of two simulations at ζ ± 1e-5."""
    n, eps = 150, 1e-5
    outputs = {}
    for z in (zeta - eps, zeta, zeta + eps):
        y, sens = np.empty(n), np.empty(n)
        com.simulate(z, WN, y0, 0.0, u, pulse_s, 0.0, TICK_S, n, 4, y, sens)
        outputs[z] = (y, sens)
    difference = (outputs[zeta + eps][0] - outputs[zeta - eps][0]) / (2.0 * eps)
    sens = outputs[zeta][1]
    assert np.max(np.abs(sens - difference)) < 1e-6 * np.max(np.abs(sens))
    assert np.max(np.abs(sens)) > 1e-4  # a real sensitivity, not two zeros agreeing


def test_a_lift_beyond_the_static_lift_asks_for_the_longest_first_order_pulse():
    """x_d ≥ x_ss is never reached by the first-order model: the pulse for 99.9 % of x_ss is used."""
    longest = control.lift_feedforward_s("first", 0.999 * X_SS, 1.14, NOMINAL, X_SS, 2.5e-3)
    for beyond in (X_SS, 1.2 * X_SS):
        assert control.lift_feedforward_s("first", beyond, 1.14, NOMINAL, X_SS, 2.5e-3) == longest
    assert math.isfinite(longest) and longest > control.lift_feedforward_s("first", 0.9 * X_SS, 1.14, NOMINAL,
                                                                          X_SS, 2.5e-3)


def test_unknown_feedforward_reading_is_refused():
    with pytest.raises(ValueError, match="reading"):
        control.lift_feedforward_s("second", 9e-3, 1.1, NOMINAL, X_SS, 2.5e-3)


def test_return_time_is_how_long_the_first_order_return_takes_to_the_damper():
    """t_r: the first-order return ẏ = −â_c y, y = x − x_e0, from 9 mm down to x_h."""
    a = -_com_roots(1.33).real.max()
    x_h = NOMINAL.damper_height_m
    expected = _first_order_crossing_s(a, 9e-3 - X_E0, 0.0, x_h - X_E0)
    assert control.return_time_s(9e-3, 1.33, NOMINAL) == pytest.approx(expected, rel=1e-6)
    # from at or below the damper there is (almost) no return left: 1 µm above it is used
    assert control.return_time_s(0.5e-3, 1.33, NOMINAL) == pytest.approx(0.0, abs=1e-5)
    assert control.return_time_s(x_h, 1.33, NOMINAL) == control.return_time_s(0.5e-3, 1.33, NOMINAL) > 0.0


# -- event filter ---------------------------------------------------------------------------


def test_event_filter_converges_to_a_constant_and_ignores_nan():
    f = control.EventFilter(alpha=0.2)
    assert math.isnan(f.value)
    assert math.isnan(f.update(math.nan))
    assert f.update(1.0) == 1.0  # the first sample is taken as is
    for _ in range(100):
        f.update(2.0)
    assert f.value == pytest.approx(2.0, abs=1e-9)
    before = f.value
    assert f.update(math.nan) == before
    assert f.update(math.inf) == before
    assert f.update(3.0) == pytest.approx(before + 0.2 * (3.0 - before))


def _tracking_error(make_filter, noise: float, period_s: float, drift_per_sqrt_s: float = 15e-6,
                    seed: int = 3) -> tuple[float, float]:
    """RMS error of a filter and of the raw samples on a random walk seen through white noise."""
    rng = np.random.default_rng(seed)
    f = make_filter()
    level, errors, raw = 0.0, [], []
    for k in range(3000):
        level += drift_per_sqrt_s * math.sqrt(period_s) * rng.standard_normal()
        sample = level + noise * rng.standard_normal()
        f.update(sample, period_s)
        if k >= 500:
            errors.append(f.value - level)
            raw.append(sample - level)
    return float(np.sqrt(np.mean(np.square(errors)))), float(np.sqrt(np.mean(np.square(raw))))


def test_drift_filter_weighs_events_by_the_noise_it_sees_and_the_time_between_them():
    def drift():
        return control.DriftFilter(drift_per_sqrt_s=15e-6)

    # noisy samples, little time between them: the filter averages many events
    filtered, raw = _tracking_error(drift, 80e-6, 0.024)
    assert filtered < 0.3 * raw
    # clean samples far apart: it follows them (an average over many events would lag the drift)
    filtered, raw = _tracking_error(drift, 2e-6, 0.1)
    assert filtered < 1.2 * raw
    # better than an event filter of one fixed weight in both regimes
    for noise, period in ((80e-6, 0.024), (2e-6, 0.1)):
        fixed, _ = _tracking_error(lambda: control.EventFilter(0.2), noise, period)
        assert _tracking_error(drift, noise, period)[0] < fixed


def test_drift_filter_takes_its_first_sample_and_ignores_nan():
    f = control.DriftFilter(drift_per_sqrt_s=1e-5)
    assert math.isnan(f.update(math.nan, 0.1))
    assert f.update(2e-3, 0.1) == 2e-3
    assert f.update(math.nan, 0.1) == f.update(math.inf, 0.1) == 2e-3
    assert f.update(2e-3, math.nan) == 2e-3  # no time known: no drift assumed
    moved = f.update(3e-3, 0.1)
    assert 2e-3 < moved < 3e-3


def test_the_next_events_speed_carries_a_ramp_on_and_a_step_not():
    nan = math.nan
    assert control.next_event_rpm(3000.0, 2800.0, 2600.0) == 3200.0  # a ramp goes on
    assert control.next_event_rpm(3000.0, 2800.0, 2700.0) == 3100.0  # by the smaller of the two changes
    assert control.next_event_rpm(2500.0, 5000.0, 5000.0) == 2500.0  # a step is not carried on
    assert control.next_event_rpm(2500.0, 5000.0, 4000.0) == 2500.0  # nor a turn
    assert control.next_event_rpm(5000.0, 5000.0, 5000.0) == 5000.0
    assert control.next_event_rpm(1200.0, nan, nan) == control.next_event_rpm(1200.0, 1000.0, nan) == 1200.0
    assert control.next_event_rpm(1000.0, 3000.0, 5000.0) == 500.0  # at least half the speed now
    assert control.next_event_rpm(3000.0, 1000.0, 500.0) == 3500.0  # by the smaller change (500), not 2000
    assert control.next_event_rpm(1000.5, 1000.0, 999.5) == 1001.0  # a ramp of half a r/min an event too
    assert control.next_event_rpm(1000.5, 1000.0, 1000.5) == 1000.5  # and a turn of half a r/min

# -- the core --------------------------------------------------------------------------------


def _core(**changes) -> Cpu1Core:
    config = dict(nominal=NOMINAL, identification_cycles=60, identification_lag_s=5e-3, open_loop_lag_s=4.2e-3,
                  references=(Reference(60, 9e-3), Reference(120, 7e-3)))
    config.update(changes)
    return Cpu1Core(Cpu1Config(**config))


def test_open_loop_during_identification_even_when_converged():
    core = _core()
    first = core.start()
    assert first.cycle == 0 and not first.closed_loop and first.lag_s == pytest.approx(5e-3)
    for c in range(59):
        cmd = core.on_estimates(_estimates(c, converged=True))
        assert cmd.cycle == c + 1
        assert not cmd.closed_loop and cmd.lag_s == pytest.approx(5e-3)
        assert math.isnan(cmd.ref_lift_m)
    assert not core.closed_loop


def test_open_loop_until_both_estimates_have_converged():
    core = _core()
    core.start()
    for c in range(59):
        core.on_estimates(_estimates(c, converged=False))
    for c in range(59, 70):
        est = _estimates(c, converged=False)
        if c >= 65:
            est = _estimates(c, converged=True)
            est.zeta_close_converged = c >= 68
        cmd = core.on_estimates(est)
        if c < 68:
            assert not cmd.closed_loop
            assert cmd.lag_s == pytest.approx(4.2e-3)  # the configured open-loop lag after identification
        else:
            assert cmd.closed_loop
            assert cmd.ref_lift_m == 9e-3
    assert core.closed_loop


def test_open_mode_never_closes_the_loop():
    core = _core(closed_loop=False)
    core.start()
    for c in range(100):
        assert not core.on_estimates(_estimates(c)).closed_loop


def _is_multiple(value: float, step: float) -> bool:
    k = value / step
    return abs(k - round(k)) < 1e-6


@settings(max_examples=80, deadline=None)
@given(lift_mm=st.floats(0.5, 11.5), ref_mm=st.sampled_from([6.0, 7.0, 9.0, 9.3, 10.0]),
       zeta_open=st.floats(0.9, 1.6), zeta_close=st.floats(1.0, 1.6), delta1_ms=st.floats(3.0, 4.0),
       delta2_ms=st.floats(0.7, 1.3), open_deg=st.one_of(st.none(), st.floats(20.0, 60.0)),
       close_deg=st.one_of(st.none(), st.floats(200.0, 260.0)), rpm=st.sampled_from([1200.0, 5000.0]),
       feedforward=st.sampled_from(["first", "exact"]))
def test_commands_are_quantised(lift_mm, ref_mm, zeta_open, zeta_close, delta1_ms, delta2_ms, open_deg, close_deg,
                                rpm, feedforward):
    core = _core(references=(Reference(2, ref_mm * 1e-3),), identification_cycles=2, open_deg=open_deg,
                 close_deg=close_deg, rpm=rpm, feedforward=feedforward)
    commands = [core.start()]
    for c in range(6):
        est = _estimates(c, lift_m=lift_mm * 1e-3 if c >= 2 else 9e-3, lag_s=commands[-1].lag_s,
                         zeta_open=zeta_open, zeta_close=zeta_close, delta1_s=delta1_ms * 1e-3,
                         delta2_s=delta2_ms * 1e-3, rpm=rpm)
        commands.append(core.on_estimates(est))
    assert commands[-1].closed_loop
    for cmd in commands:
        assert _is_multiple(cmd.lag_s, TICK_S), cmd.lag_s
        assert _is_multiple(cmd.sol1_on_deg, CRANK_RESOLUTION_DEG), cmd.sol1_on_deg
        assert _is_multiple(cmd.sol1_off_deg, CRANK_RESOLUTION_DEG), cmd.sol1_off_deg
        # one 40 µs step of rounding at most outside the anti-windup limits
        assert 2.5e-3 - TICK_S <= cmd.lag_s <= 8e-3 + TICK_S
        assert cmd.sol1_on_deg < cmd.sol1_off_deg


@pytest.mark.parametrize(("quantity", "value"), [("lift", 9e-3), ("lift_mm", 9.0), ("lift_m", 0.4e-3),
                                                 ("lift_m", 11.6e-3), ("lift_m", math.nan), ("open_deg", -1.0),
                                                 ("close_deg", 721.0), ("close_deg", math.inf)])
def test_set_reference_refuses_unknown_names_and_out_of_range_values(quantity, value):
    core = _core()
    before = core.reference(100)
    with pytest.raises(ValueError):
        core.set_reference(quantity, value)
    assert core.reference(100) == before


def test_set_reference_overrides_the_schedule():
    core = _core()
    assert core.reference(100)[0] == 9e-3 and core.reference(130)[0] == 7e-3
    assert math.isnan(core.reference(10)[0])
    core.set_reference("lift_m", 8e-3)
    core.set_reference("open_deg", 40.0)
    lift, open_deg, _ = core.reference(130)
    assert lift == pytest.approx(8e-3) and open_deg == 40.0


def test_switch_to_closed_loop_is_bumpless():
    """Reference = the lift open loop showed: the first closed-loop lag is the open-loop one."""
    core = _core(references=(Reference(60, 8.955e-3),))
    last_open = core.start()
    for c in range(59):
        last_open = core.on_estimates(_estimates(c, converged=c >= 30, lift_m=8.955e-3, lag_s=last_open.lag_s))
    assert not last_open.closed_loop
    first_closed = core.on_estimates(_estimates(59, lift_m=8.955e-3, lag_s=last_open.lag_s))
    assert first_closed.closed_loop and first_closed.cycle == 60
    assert abs(first_closed.lag_s - last_open.lag_s) <= TICK_S + 1e-12
    # and it stays there while the lift keeps matching the reference
    nxt = core.on_estimates(_estimates(60, lift_m=8.955e-3, lag_s=first_closed.lag_s))
    assert abs(nxt.lag_s - last_open.lag_s) <= TICK_S + 1e-12


def test_closed_loop_corrects_in_the_right_direction():
    core = _core(references=(Reference(60, 9e-3),))
    cmd = core.start()
    for c in range(60):
        cmd = core.on_estimates(_estimates(c, lift_m=9e-3, lag_s=cmd.lag_s))
    base = cmd.lag_s
    low = core.on_estimates(_estimates(60, lift_m=8e-3, lag_s=base))  # lift short: lengthen the lag
    assert low.lag_s > base
    assert low.lift_error_m == pytest.approx(1e-3)


def test_reset_is_idempotent_and_returns_to_open_loop():
    core = _core()
    cmd = core.start()
    for c in range(65):
        cmd = core.on_estimates(_estimates(c, lag_s=cmd.lag_s))
    assert core.closed_loop
    core.reset()
    core.reset()
    assert not core.closed_loop
    assert not core.on_estimates(_estimates(0)).closed_loop


# -- degraded mode: CPU2 restarted and lost its identification ---------------------------------


def _closed_at_9mm(**changes) -> tuple[Cpu1Core, EventCommand]:
    """A core in closed loop at 9 mm on converged estimates (ζ̂ = 1.14, 1.34), and its last command."""
    core = _core(references=(Reference(60, 9e-3),), open_deg=30.0, close_deg=230.0, **changes)
    cmd = core.start()
    for c in range(62):
        cmd = core.on_estimates(_estimates(c, lift_m=9e-3, lag_s=cmd.lag_s))
    assert cmd.closed_loop and not core.degraded
    return core, cmd


def test_cpu1_runs_on_the_last_good_estimates_while_cpu2_re_identifies():
    """A restarted CPU2 reports ζ̂ from its start value, unconverged: CPU1 stays in closed loop
    and commands exactly what the held, converged estimates give (a twin fed those agrees)."""
    held, held_cmd = _closed_at_9mm()
    twin, twin_cmd = _closed_at_9mm()
    assert held_cmd == twin_cmd
    for c in range(62, 80):
        lift = 9e-3 + (0.4e-3 if c % 3 else -0.3e-3)  # errors to act on
        restarted = _estimates(c, converged=False, lift_m=lift, lag_s=held_cmd.lag_s, zeta_open=ZETA_START,
                               zeta_close=ZETA_START)
        held_cmd = held.on_estimates(restarted)
        twin_cmd = twin.on_estimates(_estimates(c, lift_m=lift, lag_s=twin_cmd.lag_s))
        assert held.degraded and not twin.degraded
        assert held_cmd.closed_loop
        assert (held_cmd.lag_s, held_cmd.sol1_on_deg, held_cmd.sol1_off_deg, held_cmd.lag_ff_s) == (
            twin_cmd.lag_s, twin_cmd.sol1_on_deg, twin_cmd.sol1_off_deg, twin_cmd.lag_ff_s), c
    # CPU2 converged again, on other values: they are used from then on
    back = held.on_estimates(_estimates(80, lift_m=9e-3, lag_s=held_cmd.lag_s, zeta_open=1.25, zeta_close=1.45))
    stale = twin.on_estimates(_estimates(80, lift_m=9e-3, lag_s=twin_cmd.lag_s))
    assert not held.degraded and back.closed_loop
    assert back.lag_ff_s > stale.lag_ff_s  # more damping opens slower: a longer lag for the same lift
    again = held.on_estimates(_estimates(81, converged=False, lift_m=9e-3, lag_s=back.lag_s, zeta_open=ZETA_START,
                                         zeta_close=ZETA_START))
    assert held.degraded and again.lag_ff_s == pytest.approx(back.lag_ff_s, rel=1e-3)  # now holds the new ones


def test_without_good_estimates_ever_seen_cpu1_stays_in_open_loop():
    """Degraded mode needs estimates to hold: before CPU2 ever converged there are none."""
    core = _core()
    cmd = core.start()
    for c in range(90):
        cmd = core.on_estimates(_estimates(c, converged=False, lag_s=cmd.lag_s))
        assert not cmd.closed_loop and not core.degraded


# -- the per-event law, from the core's side -------------------------------------------------


def test_the_lift_pi_integrates_the_relative_error_with_the_error_dependent_gain():
    """Eq. 29 with the paper's gains, by hand: a lift 1 mm short of 9 mm is e = 1/9, g(1 mm) = 2,
    so P = 2·0.06 ms/9 and each event adds 2·0.4 ms/9 to I; 0.2 mm short: g = 0.9."""
    core, cmd = _closed_at_9mm()
    integrals = [cmd.lag_i_s]
    for c in range(62, 65):
        cmd = core.on_estimates(_estimates(c, lift_m=8e-3, lag_s=cmd.lag_s))
        assert cmd.lift_error_m == pytest.approx(1e-3, abs=1e-15)
        assert cmd.lag_p_s == pytest.approx(2.0 * 0.06e-3 / 9.0, rel=1e-9)
        integrals.append(cmd.lag_i_s)
    assert np.diff(integrals) == pytest.approx([2.0 * 0.4e-3 / 9.0] * 3, rel=1e-9)
    cmd = core.on_estimates(_estimates(65, lift_m=8.8e-3, lag_s=cmd.lag_s))
    assert cmd.lag_p_s == pytest.approx(0.9 * 0.06e-3 * 0.2 / 9.0, rel=1e-6)
    assert cmd.lag_i_s - integrals[-1] == pytest.approx(0.9 * 0.4e-3 * 0.2 / 9.0, rel=1e-6)
    # the lag is feedforward + P + I on the 40 µs grid
    assert abs(cmd.lag_s - (cmd.lag_ff_s + cmd.lag_p_s + cmd.lag_i_s)) <= 0.5 * TICK_S + 1e-12


def test_the_lift_feedforward_is_fed_the_nominal_static_lift_and_the_filtered_delays():
    """At nominal supply the feedforward is the law at the nominal model's x_ss (its own property)."""
    core, cmd = _closed_at_9mm()
    cmd = core.on_estimates(_estimates(62, lag_s=cmd.lag_s))
    expected = control.lift_feedforward_s("first", 9e-3, 1.14, NOMINAL, NOMINAL.x_ss_m, 3.5e-3 - 1.0e-3)
    assert cmd.lag_ff_s == pytest.approx(expected, rel=1e-12)
    higher = core.on_estimates(replace(_estimates(63, lag_s=cmd.lag_s), supply_pa=1.1 * NOMINAL.supply_pressure_pa))
    assert higher.lag_ff_s < cmd.lag_ff_s  # more air force: a shorter pulse for the same lift


def test_an_invalid_event_acts_as_one_measured_on_target():
    """Nothing was measured (a blind sensor, lost samples): its delays, lift and timing are not
    data. The command is that of a twin whose event was measured exactly on its references
    with the delays already learned: no error, nothing new."""
    dps = 7200.0  # 1200 r/min
    for wild in (dict(delta1_s=6e-3, delta2_s=0.2e-3), dict(lift_m=math.nan, lag_s=math.nan)):
        core, cmd = _closed_at_9mm()
        twin, twin_cmd = _closed_at_9mm()
        est = replace(_estimates(62, valid=False, **wild), delta1_off_hat_s=4e-3, open_s=math.nan, close_s=9e-3,
                      open_deg=math.nan, close_deg=10.0 + 9e-3 * dps)
        on_target = replace(_estimates(62, lift_m=9e-3, lag_s=twin_cmd.lag_s), open_s=(30.0 - 10.0) / dps,
                            close_s=(230.0 - 10.0) / dps, open_deg=30.0, close_deg=230.0)
        got, want = core.on_estimates(est), twin.on_estimates(on_target)
        assert got.closed_loop and got.cycle == 63
        assert got == replace(want, header=got.header, lift_error_m=got.lift_error_m)
        assert math.isnan(got.lift_error_m) and want.lift_error_m == 0.0
        assert (got.lag_s, got.lag_i_s) == (cmd.lag_s, cmd.lag_i_s)  # the lift was on target before too


@pytest.mark.parametrize("rpm", [math.nan, 0.0, -5.0, math.inf])
def test_estimates_without_a_usable_engine_speed_are_read_at_the_configured_one(rpm):
    core, cmd = _closed_at_9mm()
    twin, twin_cmd = _closed_at_9mm()
    got = core.on_estimates(_estimates(62, lift_m=8.7e-3, lag_s=cmd.lag_s, rpm=rpm))
    want = twin.on_estimates(_estimates(62, lift_m=8.7e-3, lag_s=twin_cmd.lag_s, rpm=1200.0))
    assert got == replace(want, header=got.header)


def test_open_loop_learns_where_the_valve_opened_and_closed_from_the_last_identification_events():
    """The angles CPU2 read from the crank (at 1200 r/min, 7200°/s: 10° + 3.91 ms is 38.152°,
    10° + 30.2 ms 227.44°), averaged over the last ten of the 60 identification events; the
    event after identification is not one of them."""
    core = _core(open_loop_lag_s=5e-3)
    cmd = core.start()
    for c in range(61):
        open_s = 3.81e-3 if c < 50 else 3.91e-3 if c < 60 else 5.0e-3
        cmd = core.on_estimates(replace(_estimates(c, converged=False, lag_s=cmd.lag_s), open_s=open_s,
                                        open_deg=10.0 + open_s * 7200.0))
        assert not cmd.closed_loop
    _, open_deg, close_deg = core.reference(100)
    assert open_deg == pytest.approx(38.152, abs=1e-9) and close_deg == pytest.approx(227.44, abs=1e-9)
    # the opening is 5 ms × 7200°/s = 36° after its command now: solenoid 1's window moves with it
    lo, hi = core.reachable("open_deg")
    window = Interlocks().on_window_deg
    assert lo == pytest.approx(window[0] + 36.0, abs=1e-9)
    assert hi == pytest.approx(window[1] - CRANK_RESOLUTION_DEG + 36.0, abs=1e-9)


def test_a_reference_step_in_closed_loop_is_followed_and_a_plant_restart_keeps_the_last_one():
    core = _core()  # 9 mm from cycle 60, 7 mm from 120
    cmd = core.start()
    refs = {}
    for c in range(120):
        cmd = core.on_estimates(_estimates(c, lag_s=cmd.lag_s))
        refs[cmd.cycle] = cmd.ref_lift_m
    assert refs[60] == refs[119] == 9e-3 and refs[120] == 7e-3
    # the plant restarted: its cycles count from 0 again, where no reference is in force yet
    again = core.on_estimates(_estimates(0, lag_s=cmd.lag_s))
    assert again.cycle == 1 and again.closed_loop and again.ref_lift_m == 7e-3


def test_closing_the_loop_on_an_invalid_event_keeps_the_integrator_empty():
    core = _core(references=(Reference(60, 9e-3),))
    cmd = core.start()
    for c in range(59):
        cmd = core.on_estimates(_estimates(c, lag_s=cmd.lag_s))
    first = core.on_estimates(_estimates(59, valid=False, lift_m=math.nan, lag_s=cmd.lag_s))
    assert first.closed_loop and first.lag_i_s == 0.0
    assert first.lag_s == pytest.approx(first.lag_ff_s, abs=0.5 * TICK_S)


class _SlowLaw(PaperLaw):
    """The paper's law, 5 ms late with every command (a law too slow for a realtime bench)."""

    def command(self, event):
        time.sleep(5e-3)
        return super().command(event)


def test_a_decision_over_cpu1s_budget_is_counted_and_the_first_logged_with_the_laws_name(caplog, monkeypatch):
    """5 ms of sleep is over the 2 ms budget however loaded the machine; under a budget of 10 s
    (no wall-clock bound on the paper's law here) nothing is counted."""
    import logging

    from common.bus import LocalNetwork
    from common.clock import MonotonicClock
    from common.stats import LoopStats
    from services.cpu1_event import shell

    bus = LocalNetwork().bus("t", "cpu1")
    for budget_s, slow in ((shell.DECISION_BUDGET_S, 4), (10.0, 0)):
        monkeypatch.setattr(shell, "DECISION_BUDGET_S", budget_s)
        core = _core(law=LoadedLaw("slow", "tests.test_cpu1:_SlowLaw", _SlowLaw))
        stats = LoopStats("cpu1")
        handlers = shell._Handlers(bus, MonotonicClock(), core, stats, started=True)
        with caplog.at_level(logging.WARNING, logger="cpu1"):
            caplog.clear()
            for cycle in range(60, 64):
                handlers.on_estimates(_estimates(cycle))
        assert stats.counters.get("slow_decisions", 0) == slow
        warned = [r.getMessage() for r in caplog.records if "over CPU1's budget" in r.getMessage()]
        assert len(warned) == (1 if slow else 0)
        if slow:
            assert "'slow' (tests.test_cpu1:_SlowLaw)" in warned[0] and "cycle 61" in warned[0]


class _ObserveFailsOnce(PaperLaw):
    """The paper's law, whose observe() raises for cycle 65's estimates."""

    def observe(self, estimates):
        if estimates.cycle == 65:
            raise KeyError("no such delay")
        super().observe(estimates)


def test_a_law_that_fails_to_observe_costs_one_counted_failure_and_its_events_stand_in():
    core, cmd = _closed_at_9mm(law=LoadedLaw("once", "tests.test_cpu1:_ObserveFailsOnce", _ObserveFailsOnce))
    for c in range(62, 65):
        cmd = core.on_estimates(_estimates(c, lift_m=9e-3, lag_s=cmd.lag_s))
    good = cmd
    stood_in = core.on_estimates(_estimates(65, lift_m=9.4e-3, lag_s=cmd.lag_s))
    assert core.law_errors == 1, "one failure, counted once (the law's command() is not called for it)"
    assert stood_in.law_error and stood_in.closed_loop
    assert (stood_in.lag_s, stood_in.sol1_on_deg, stood_in.sol1_off_deg) == (good.lag_s, good.sol1_on_deg,
                                                                              good.sol1_off_deg)
    after = core.on_estimates(_estimates(66, lift_m=9.4e-3, lag_s=stood_in.lag_s))
    assert not after.law_error and core.law_errors == 1


@pytest.mark.parametrize("timing_control", [True, False])
def test_timing_references_reach_the_law_only_under_timing_control(timing_control):
    core, cmd = _closed_at_9mm(timing_control=timing_control)
    if timing_control:
        assert (cmd.ref_open_deg, cmd.ref_close_deg) == (30.0, 230.0)
    else:
        assert math.isnan(cmd.ref_open_deg) and math.isnan(cmd.ref_close_deg)
        assert cmd.sol1_on_deg == 10.0  # the open-loop switch-on angle is kept: nothing moves it
