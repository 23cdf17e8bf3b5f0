"""CPU2: delay detection, MRAS identification and solenoid-edge construction.

Oracles: coil traces from the plant's own coil model with known delays, COM data
with a known ζ, a synthetic free fall; then the core driven by a noise-free
PlantCore through an in-test lockstep loop, checked against the plant's truth.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common import com
from common.messages import EventCommand, Header
from common.params import ActuatorParams, Interlocks
from common.timebase import DEG_PER_CYCLE, TICK_NS, TICK_S, quantise_deg
from services.cpu2_fast import mras
from services.cpu2_fast.core import COIL1_WINDOW_S, Cpu2Config, Cpu2Core
from services.cpu2_fast.windows import release_time
from services.cpu2_fast.delays import detect_delays
from services.plant_bench.coils import CoilActivation, coil_current
from services.plant_bench.core import CURRENT_NOISE_A, PlantConfig, PlantCore
from services.plant_bench.oil import electrical_delay_s

NOMINAL = ActuatorParams().nominal()
WN = NOMINAL.omega_n_rad_s
X_E0 = NOMINAL.x_e0_m
X_SS = NOMINAL.x_ss_m
DT = TICK_S
N_COIL = int(COIL1_WINDOW_S / DT)

# -- delay detection ------------------------------------------------------------------


def _coil_trace(delta_e40_s: float, delta_m_s: float, temp_c: float, noise_seed: int | None = None):
    """A coil trace starting at the command, from the plant's coil model; returns (trace, δ_e, δ_m)."""
    delta_e = electrical_delay_s(delta_e40_s, temp_c)  # the plant's electrical delay at temp_c
    trace = coil_current(0, DT, N_COIL, CoilActivation(0.0, math.inf, delta_e, delta_m_s, delta_e40_s, temp_c))
    if noise_seed is not None:
        trace = trace + CURRENT_NOISE_A * np.random.default_rng(noise_seed).standard_normal(trace.shape[0])
    return trace, delta_e, delta_m_s


DELAYS = dict(delta_e40_ms=st.floats(0.3, 1.5), delta_m_ms=st.floats(0.3, 3.0), temp_c=st.floats(0.0, 100.0))


def _delay_grid():
    """Both coils' nominal delays, the second peak moved across one sample, cold, warm and hot oil."""
    for delta_e40_s, delta_m0_s in ((1.0e-3, 2.5e-3), (0.5e-3, 0.5e-3)):
        for temp_c in (0.0, 40.0, 100.0):
            for fraction in np.linspace(0.0, 1.0, 20, endpoint=False):
                yield delta_e40_s, delta_m0_s + fraction * DT, temp_c


# The kinks are located by straight lines through curved segments (the armature's
# travel, the driver's hold decay): without noise that leaves up to 0.2 of a
# 40 µs sample, the size of the delays' own per-event jitter (6 µs, docs/model.md §8).
KINK_BIAS_S = 8e-6


def test_detects_the_electrical_delay_within_a_fifth_of_a_sample_without_noise():
    errors = []
    for delta_e40_s, delta_m_s, temp_c in _delay_grid():
        trace, delta_e, _ = _coil_trace(delta_e40_s, delta_m_s, temp_c)
        errors.append(abs(detect_delays(trace, DT)[0] - delta_e))
    assert max(errors) < KINK_BIAS_S  # NaN fails too


def test_detects_the_whole_delay_within_a_fifth_of_a_sample_without_noise():
    errors = []
    for delta_e40_s, delta_m_s, temp_c in _delay_grid():
        trace, delta_e, delta_m = _coil_trace(delta_e40_s, delta_m_s, temp_c)
        errors.append(abs(detect_delays(trace, DT)[1] - (delta_e + delta_m)))
    assert max(errors) < KINK_BIAS_S


def test_detects_the_whole_delay_within_20us_with_plant_noise():
    errors = []
    for delta_e40_s, delta_m_s, temp_c in _delay_grid():
        for seed in range(5):
            trace, delta_e, delta_m = _coil_trace(delta_e40_s, delta_m_s, temp_c, noise_seed=seed)
            errors.append(abs(detect_delays(trace, DT)[1] - (delta_e + delta_m)))
    assert max(errors) < 20e-6


def test_detects_the_electrical_delay_within_20us_with_plant_noise():
    """Noise must not fake the first peak: it is where the next three samples all lie lower."""
    errors = []
    for delta_e40_s, delta_m_s, temp_c in _delay_grid():
        for seed in range(5):
            trace, delta_e, _ = _coil_trace(delta_e40_s, delta_m_s, temp_c, noise_seed=seed)
            errors.append(abs(detect_delays(trace, DT)[0] - delta_e))
    assert max(errors) < 20e-6


def test_a_trace_with_one_peak_gives_the_whole_delay_and_no_electrical_delay():
    """An armature that does not move leaves no dip: a plain RL rise to 3 ms, then the hold."""
    t = np.arange(N_COIL) * DT
    rise = 3.0 * (1.0 - np.exp(-t / 1e-3))
    trace = np.where(t < 3e-3, rise, 1.0 + (3.0 * (1.0 - math.exp(-3.0)) - 1.0) * np.exp(-(t - 3e-3) / 0.3e-3))
    found_e, found = detect_delays(trace, DT)
    assert math.isnan(found_e)
    assert found == pytest.approx(3e-3, abs=DT)


@settings(max_examples=80, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), **DELAYS)
def test_detects_any_whole_delay_within_20us_with_plant_noise(seed, delta_e40_ms, delta_m_ms, temp_c):
    trace, delta_e, delta_m = _coil_trace(delta_e40_ms * 1e-3, delta_m_ms * 1e-3, temp_c, noise_seed=seed)
    _, found = detect_delays(trace, DT)
    assert abs(found - (delta_e + delta_m)) < 20e-6


@pytest.mark.parametrize("trace", [np.zeros(N_COIL), np.zeros(5), np.full(N_COIL, np.nan), np.full(N_COIL, 0.3),
                                   _coil_trace(1.0e-3, 2.5e-3, 40.0)[0][:11]])
def test_no_signature_gives_nan(trace):
    """No current, no trace, a flat one, or 11 samples (0.44 ms) of a rise: too short for two peaks."""
    found_e, found = detect_delays(trace, DT)
    assert math.isnan(found_e) and math.isnan(found)


# -- MRAS -----------------------------------------------------------------------------


def _com_window(zeta: float, kind: str):
    """COM data with a known ζ: (measured y, y0, u_height, pulse_s) of an opening or closing window."""
    if kind == "open":
        y0, u, pulse, n = -X_E0, X_SS - X_E0, 2.5e-3, 80
    else:
        y0, u, pulse, n = 9e-3 - X_E0, 0.0, 0.0, 120
    y, s = np.empty(n), np.empty(n)
    com.simulate(zeta, WN, y0, 0.0, u, pulse, 0.0, DT, n, 4, y, s)
    return y, y0, u, pulse


def _step(zeta_hat: float, window) -> float:
    y, y0, u, pulse = window
    return mras.window_step(zeta_hat, WN, y, y0, 0.0, u, pulse, 0.0, DT)


@pytest.mark.parametrize("kind", ["open", "close"])
@pytest.mark.parametrize("zeta", [0.8, 1.08, 1.33, 2.0])
def test_normalised_step_is_a_gauss_newton_step(kind, zeta):
    """e ≈ −s·(ζ̂ − ζ) near the truth, so ∫e·s/∫s² ≈ ζ − ζ̂; exactly 0 at the truth."""
    window = _com_window(zeta, kind)
    assert abs(_step(zeta, window)) < 1e-9
    for offset in (-0.02, 0.02):
        assert _step(zeta + offset, window) == pytest.approx(-offset, rel=0.1)


@pytest.mark.parametrize("kind", ["open", "close"])
@pytest.mark.parametrize("zeta", [0.8, 1.08, 1.33, 2.5])
def test_mras_converges_to_the_true_zeta_from_the_start_value(kind, zeta):
    window = _com_window(zeta, kind)
    state = mras.MrasState()
    assert state.zeta == mras.ZETA_START == 1.8
    errors = []
    for _ in range(200):
        state = mras.update(state, _step(state.zeta, window))
        errors.append(abs(state.zeta - zeta))
    assert all(b <= a + 1e-12 for a, b in zip(errors, errors[1:]))  # never moves away
    # 60 updates leave 0.009-0.015: the gain drops to 0.03 once |Δζ̂| < 0.01, i.e. about 0.08 from ζ
    assert errors[59] < 0.015
    assert errors[-1] < 1e-3
    assert state.converged and state.events == 200


def test_gain_drops_to_low_after_five_small_steps():
    """γ_n = 0.12 until five events in a row move ζ̂ by less than 0.01, then 0.03 [P]."""
    state = mras.MrasState()
    big = mras.update(state, 1.0)
    assert big.zeta == pytest.approx(1.8 + 0.12, rel=1e-12)
    assert big.small_steps == 0 and not big.converged
    for k in range(1, 6):
        assert not state.converged
        state = mras.update(state, 0.05)  # |Δζ̂| = 0.006 < 0.01
        assert state.small_steps == k
    assert state.converged
    after = mras.update(state, 1.0)
    assert after.zeta == pytest.approx(state.zeta + 0.03, rel=1e-12)
    assert after.converged  # a large step does not undo convergence


def test_a_large_step_restarts_the_count_of_small_ones():
    state = mras.MrasState()
    for _ in range(4):
        state = mras.update(state, 0.05)
    state = mras.update(state, 0.5)
    assert state.small_steps == 0 and not state.converged


def test_estimate_stays_inside_its_bounds():
    """ζ̂ is held within [0.2, 5]: a damping ratio outside it is no valve's."""
    state = mras.update(mras.MrasState(), -100.0)
    assert state.zeta == 0.2
    state = mras.update(mras.MrasState(), 100.0)
    assert state.zeta == 5.0
    assert mras.update(replace(mras.MrasState(), zeta=4.9), 0.5).zeta == pytest.approx(4.96, rel=1e-12)


@pytest.mark.parametrize("step", [math.nan, math.inf, -math.inf])
def test_non_finite_step_changes_nothing(step):
    state = replace(mras.MrasState(), zeta=1.3, small_steps=3, events=7)
    assert mras.update(state, step) == state


def test_short_window_gives_no_step():
    """Fewer than three samples carry no slope to fit: no step; three do."""
    y, y0, u, pulse = _com_window(1.33, "close")
    assert mras.window_step(1.5, WN, y[:2], y0, 0.0, u, pulse, 0.0, DT) == 0.0
    assert mras.window_step(1.5, WN, y[:3], y0, 0.0, u, pulse, 0.0, DT) < 0.0  # ζ̂ too high: a step down


def test_a_window_without_sensitivity_gives_no_step():
    """A COM at rest on its equilibrium with no input does not depend on ζ: s ≡ 0, nothing to learn."""
    assert mras.window_step(1.5, WN, np.full(50, 1e-4), 0.0, 0.0, 0.0, 0.0, 0.0, DT) == 0.0


# -- the core, driven by a noise-free plant ---------------------------------------------


def _command(cycle: int, lag_s: float = 5e-3, on_deg: float = 10.0, off_deg: float = 190.0) -> EventCommand:
    nan = math.nan
    return EventCommand(header=Header(sender="test"), cycle=cycle, sol1_on_deg=on_deg, lag_s=lag_s,
                        sol1_off_deg=off_deg, closed_loop=False, ref_lift_m=nan, lift_error_m=nan, lag_ff_s=nan,
                        lag_p_s=nan, lag_i_s=nan, ref_open_deg=nan, ref_close_deg=nan, timing_saturated=False)


def _lockstep(n_events: int, rpm: float = 1200.0, lag_s: float = 5e-3, frame_ticks: int = 500):
    """Plant and CPU2 in lockstep, a fixed open-loop command each event (CPU1 left out)."""
    plant = PlantCore(PlantConfig(rpm=rpm, noise=False))
    cpu2 = Cpu2Core(Cpu2Config(nominal=NOMINAL, rpm=rpm))
    estimates, truths, _ = _drive(plant, cpu2, n_events, lag_s, frame_ticks, first_command=0)
    return estimates, truths, plant


def _drive(plant: PlantCore, cpu2: Cpu2Core, n_events: int, lag_s: float = 5e-3, frame_ticks: int = 500,
           first_command: int | None = None, cuts: tuple[int, ...] = (), lost: tuple[int, ...] = ()):
    """Step ``plant`` and feed ``cpu2`` until it reported ``n_events`` more events, commanding
    the next cycle after each (and ``first_command`` before the first frame, if given).

    Frames also start at the ticks in ``cuts``; the frames that start at a tick in ``lost``
    never reach CPU2 (a link that dropped them). Then the plant runs to the horizon, for the
    last event's truth. Returns (estimates, truths by cycle, why each invalid event was).
    """
    off_deg = 10.0 + 0.25 * DEG_PER_CYCLE
    estimates, truths, reasons = [], {}, {}
    horizon = math.inf  # no command yet: nothing to wait for, the plant runs frame by frame
    if first_command is not None:
        schedule = cpu2.on_command(_command(first_command, lag_s, off_deg=off_deg))
        plant.apply_schedule(schedule)
        horizon = schedule.horizon_deg
    while len(estimates) < n_events:
        limit = min([frame_ticks] + [c - plant.tick for c in cuts if c > plant.tick])
        n = limit if horizon == math.inf else plant.ticks_before(horizon, limit)
        assert n > 0, "CPU2 stopped granting the plant a horizon"
        tick0 = plant.tick
        frame, done = plant.step(n)
        truths.update((t.cycle, t) for t in done)
        if tick0 in lost:
            continue
        for est in cpu2.on_frame(frame):
            estimates.append(est)
            schedule = cpu2.on_command(_command(est.cycle + 1, lag_s, off_deg=off_deg))
            plant.apply_schedule(schedule)
            horizon = max(horizon, schedule.horizon_deg) if horizon != math.inf else schedule.horizon_deg
        reasons.update(cpu2.invalid_reasons)
    last = frame_ticks if horizon == math.inf else max(plant.ticks_before(horizon, frame_ticks), 1)
    truths.update((t.cycle, t) for t in plant.step(last)[1])  # the last truth
    return estimates, truths, reasons


@pytest.fixture(scope="module")
def loop_1200():
    return _lockstep(60)


def test_every_event_is_reported_in_order_and_valid(loop_1200):
    estimates, truths, plant = loop_1200
    assert [e.cycle for e in estimates] == list(range(60))
    assert all(e.valid for e in estimates)
    assert plant.late_edges == 0 and plant.interlock_trips == 0


def test_zeta_estimates_converge_where_model_md_says(loop_1200):
    estimates, _, _ = loop_1200
    zo = np.array([e.zeta_open_hat for e in estimates])
    zc = np.array([e.zeta_close_hat for e in estimates])
    assert 1.08 <= zo[-1] <= 1.2
    assert 1.3 <= zc[-1] <= 1.4
    assert estimates[-1].zeta_open_converged and estimates[-1].zeta_close_converged
    for z in (zo, zc):
        ninety = mras.ZETA_START + 0.9 * (z[-1] - mras.ZETA_START)
        first = int(np.argmax(z <= ninety))
        assert z[first] <= ninety and first < 25
        assert np.all(np.diff(z[:first + 1]) < 0)  # a steady approach from 1.8


def test_detected_delays_match_the_truth(loop_1200):
    estimates, truths, _ = loop_1200
    for est in estimates:
        truth = truths[est.cycle]
        assert abs(est.delta1_hat_s - truth.delta1_s) < 20e-6
        assert abs(est.delta2_hat_s - truth.delta2_s) < 20e-6
        assert abs(est.delta1_off_hat_s - truth.delta1_off_s) < DT
        assert abs(est.lift_m - truth.lift_m) <= 7.5e-6 + 1e-12  # half a sensor quantum
        assert est.lag_s == pytest.approx(5e-3, abs=1e-12)


def test_delays_and_lift_at_5000_rpm():
    estimates, truths, _ = _lockstep(12, rpm=5000.0, lag_s=4.2e-3, frame_ticks=50)
    assert all(e.valid for e in estimates)
    for est in estimates:
        truth = truths[est.cycle]
        assert abs(est.delta1_hat_s - truth.delta1_s) < 20e-6
        assert abs(est.delta2_hat_s - truth.delta2_s) < 20e-6
        assert abs(est.lift_m - truth.lift_m) <= 7.5e-6 + 1e-12


# -- commands to edges ------------------------------------------------------------------


def _cpu2_with_crank(rpm: float):
    """A CPU2 that has read the crank from a plant frame of cycle 0, and that frame's plant."""
    plant = PlantCore(PlantConfig(rpm=rpm, noise=False))
    cpu2 = Cpu2Core(Cpu2Config(nominal=NOMINAL, rpm=rpm))
    cpu2.on_frame(plant.step(100)[0])
    return cpu2, plant


@pytest.mark.parametrize("bad", [dict(on_deg=200.0, off_deg=150.0), dict(on_deg=720.0, off_deg=800.0),
                                 dict(on_deg=-121.0, off_deg=190.0), dict(lag_s=0.2e-3), dict(lag_s=13e-3),
                                 dict(on_deg=10.0, off_deg=731.0)])
def test_senseless_command_is_refused_but_the_horizon_is_granted(bad):
    cpu2, _ = _cpu2_with_crank(1200.0)
    good = cpu2.on_command(_command(1))
    refused = cpu2.on_command(_command(2, **bad))
    assert cpu2.rejected_commands == 1 and cpu2.late_commands == 0
    assert good.active and not refused.active
    # no edge before 120° ahead of the next cycle: the interlock's window opens there
    assert (good.horizon_deg, refused.horizon_deg) == (2 * 720.0 - 120.0, 3 * 720.0 - 120.0)


@settings(max_examples=40, deadline=None)
@given(rpm=st.sampled_from([1200.0, 5000.0]), on_steps=st.integers(-360, 1079), lag_ticks=st.integers(63, 200),
       duty_steps=st.integers(30, 700))
def test_a_command_becomes_its_angles_in_the_crank_domain_and_its_lag_in_ticks(rpm, on_steps, lag_ticks,
                                                                              duty_steps):
    on_deg = quantise_deg(on_steps / 3.0)
    off_deg = quantise_deg(on_deg + duty_steps / 3.0)
    lag_s = lag_ticks * TICK_S
    cpu2, _ = _cpu2_with_crank(rpm)
    sched = cpu2.on_command(_command(1, lag_s, on_deg, off_deg))
    assert sched.active and sched.cycle == 1
    assert sched.sol1_on_deg == pytest.approx(720.0 + on_deg, abs=1e-9)  # absolute: cycle 1 begins at 720°
    assert sched.sol1_off_deg == pytest.approx(720.0 + off_deg, abs=1e-9)
    assert sched.lag_ticks == lag_ticks and sched.hold_ticks == 100  # solenoid 2 held 4 ms
    assert sched.horizon_deg == 1440.0 - 120.0


@pytest.mark.parametrize("rpm", [1200.0, 5000.0, 7000.0])
def test_the_plant_publishes_its_absolute_crank_with_each_cycle_starting_at_its_0_degrees(rpm):
    plant = PlantCore(PlantConfig(rpm=rpm, noise=False))
    frame, _ = plant.step(2 * int(120.0 / rpm / TICK_S) + 5)
    crank = frame.crank_abs_deg
    start = int(np.argmax(crank >= 720.0))  # the first tick at or past 720°
    assert crank[start] == 720.0 and crank[start - 1] < 720.0
    steps = np.diff(crank)
    into_a_cycle_start = crank[1:] % 720.0 == 0.0  # the start is its cycle's 0°, not where the crank was
    assert np.all(steps > 0) and np.allclose(steps[~into_a_cycle_start], rpm * 6.0 * TICK_S)


# -- latch release ----------------------------------------------------------------------


def _free_fall(level_m: float, t6_s: float, sag_m: float = 0.0, quantised: bool = False) -> np.ndarray:
    """A latched plateau left at t6 by a fall from rest at the COM's acceleration.

    The latch engages at sample 0 and sags by ``sag_m`` as the trapped oil compresses;
    the latch is stiff, so the sag settles within a fraction of a millisecond.
    """
    accel = WN * WN * (level_m - X_E0)
    t = np.arange(600) * DT
    lift = level_m - sag_m * (1.0 - np.exp(-t / 0.25e-3))
    lift = np.clip(np.where(t > t6_s, lift - 0.5 * accel * (t - t6_s) ** 2, lift), 0.0, None)
    return np.round(lift / 15e-6) * 15e-6 if quantised else lift


@settings(max_examples=60, deadline=None)
@given(level_mm=st.floats(1.0, 11.5), k6=st.integers(40, 300), frac=st.floats(0.0, 0.999),
       sag_um=st.floats(0.0, 100.0), quantised=st.booleans())
def test_release_time_dates_a_free_fall_within_one_sample(level_mm, k6, frac, sag_um, quantised):
    level, t6 = level_mm * 1e-3, (k6 + frac) * DT
    lift = _free_fall(level, t6, sag_um * 1e-6, quantised)
    assert abs(release_time(lift, 10, WN * WN * (level - X_E0), DT) - t6) < DT


def test_a_slide_slower_than_a_free_fall_is_not_the_release():
    """Dropping 50 % of what a fall from rest covers over the detection span (148 µm from 9 mm),
    above the 90 µm floor: a slide, not the release; the fall that follows is."""
    level = 9e-3
    accel = WN * WN * (level - X_E0)
    span_fall = 0.5 * accel * (8 * DT) ** 2
    k = np.arange(600)
    slide = np.clip(k - 50, 0, 30) * 0.5 * span_fall / 8  # 30 samples at half the pace, then level again
    lift = level - slide
    assert 90e-6 < 0.5 * span_fall < 0.6 * span_fall
    assert math.isnan(release_time(lift, 10, accel, DT))
    t6 = 300.4 * DT
    t = k * DT
    lift = np.where(t > t6, lift - 0.5 * accel * (t - t6) ** 2, lift).clip(0.0, None)
    assert abs(release_time(lift, 10, accel, DT) - t6) < DT


def test_release_time_is_nan_without_a_fall():
    plateau = np.full(400, 9e-3) - np.linspace(0.0, 100e-6, 400)  # sag only
    assert math.isnan(release_time(plateau, 0, WN * WN * (9e-3 - X_E0), DT))
    assert math.isnan(release_time(plateau[:5], 0, 1.0, DT))


# -- compiled window numerics ---------------------------------------------------------------


def _lift_event(n: int, peak_k: int, peak_m: float) -> np.ndarray:
    """A rise to ``peak_m`` at sample ``peak_k`` and a fall back to the seat (quantised)."""
    k = np.arange(n)
    x = np.where(k <= peak_k, peak_m * np.sin(0.5 * np.pi * k / peak_k), peak_m * np.cos(0.5 * np.pi * (k - peak_k) / (n - peak_k)))
    return np.round(np.clip(x, 0.0, None) / 15e-6) * 15e-6


@settings(max_examples=60, deadline=None)
@given(peak_k=st.integers(20, 200), peak_mm=st.floats(0.2, 10.0), t5=st.integers(0, 300),
       start=st.integers(0, (1 << 10) - 1), cuts=st.lists(st.integers(1, 400), max_size=12))
def test_window_end_scanned_frame_by_frame_is_found_at_the_same_tick_as_in_one_scan(peak_k, peak_mm, t5, start, cuts):
    """The incremental search (one call per frame, across the ring's wrap) equals a scan from t1."""
    from services.cpu2_fast.windows import ring_write, scan_window_end

    lift = _lift_event(400, peak_k, peak_mm * 1e-3)
    ring = np.zeros(1 << 10)
    ring_write(ring, start, lift)
    running = np.maximum.accumulate(lift)
    hit = np.nonzero((np.arange(400) >= t5) & (running >= 0.3e-3) & (lift < np.minimum(NOMINAL.damper_height_m, 0.5 * running)))[0]
    expected = start + int(hit[0]) if hit.shape[0] else -1
    found, first, run_max = -1, start, -math.inf
    for last in sorted({*(start + c - 1 for c in cuts if c < 400), start + 399}):
        found, run_max = scan_window_end(ring, first, last, start + t5, run_max, NOMINAL.damper_height_m, 0.3e-3)
        if found >= 0:
            break
        first = last + 1
    assert found == expected


def test_ring_window_reads_back_what_ring_write_stored_across_the_wrap():
    from services.cpu2_fast.windows import ring_window, ring_write

    ring = np.zeros(16)
    values = np.arange(10.0)
    ring_write(ring, 12, values)  # ticks 12 … 21 land at 12…15, 0…5
    assert np.array_equal(ring_window(ring, 12, 21), values)
    assert np.array_equal(ring_window(ring, 14, 17), values[2:6])
    assert np.array_equal(ring[:6], values[4:])
    # far along the timeline, a window that does not wrap is the ring's own slice
    ring_write(ring, 16 * 1000 + 3, values[:7])
    assert np.array_equal(ring_window(ring, 16 * 1000 + 3, 16 * 1000 + 9), values[:7])


@pytest.mark.parametrize("rising", [True, False])
def test_crossing_time_interpolates_between_the_samples_that_straddle_the_level(rising):
    from services.cpu2_fast.windows import crossing_time

    x = np.linspace(0.0, 1.0, 11) if rising else np.linspace(1.0, 0.0, 11)
    k_cross = 3.5 if rising else 6.5  # 0.35 lies half-way between samples 3 and 4 (6 and 7 falling)
    assert crossing_time(x, 0.35, rising, 0, DT) == pytest.approx(k_cross * DT)
    assert math.isnan(crossing_time(x, 2.0 if rising else -1.0, rising, 0, DT))  # never crosses
    assert math.isnan(crossing_time(x, 0.35, rising, int(k_cross) + 1, DT))  # already past it at the start


def test_positive_area_and_interpolate_agree_with_numpy():
    from services.cpu2_fast.windows import interpolate, positive_area

    x = np.sin(np.linspace(-1.0, 4.0, 57))
    assert positive_area(x, DT) == pytest.approx(float(np.sum(np.clip(x, 0.0, None))) * DT, rel=1e-14)
    for k in (0.0, 3.25, 55.9, 56.0):
        assert interpolate(x, k) == pytest.approx(float(np.interp(k, np.arange(57), x)), rel=1e-14, abs=1e-15)


def _idle_frame(tick0: int, n: int = 25, rpm: float = 5000.0, seq: int = 0):
    """A frame of a plant at ``rpm`` whose valve stays shut (a cycle is 600 ticks at 5000 r/min)."""
    from common.messages import Frame

    zeros = np.zeros(n)
    crank = np.arange(tick0, tick0 + n) * rpm * 6.0 * TICK_S
    return Frame(header=Header(seq=seq), tick0=tick0, rpm=rpm, cycle0=int(crank[0] // DEG_PER_CYCLE), lift_m=zeros,
                 coil1_a=zeros, coil2_a=zeros, supply_pa=zeros + 6e5, crank_abs_deg=crank,
                 solenoids=np.zeros(n, dtype=np.uint8))


def test_an_event_reported_without_measurements_says_why() -> None:
    """A cycle with nothing scheduled is reported at once, invalid, with its reason."""
    core = Cpu2Core(Cpu2Config(nominal=NOMINAL, rpm=5000.0))
    out = []
    for k in range(40):  # 1 ms frames over 40 ms: cycle 0 (24 ms at 5000 r/min) ends unscheduled
        out += core.on_frame(_idle_frame(k * 25, seq=k))
        if out:
            break
    assert [e.cycle for e in out] == [0] and not out[0].valid
    assert core.invalid_reasons == {0: "nothing scheduled"}


def test_a_scheduled_event_the_plant_did_not_fire_is_reported_at_its_angle() -> None:
    """The read-back shows solenoid 1 never switched on: CPU2 says so once the crank passes its angle."""
    core = Cpu2Core(Cpu2Config(nominal=NOMINAL, rpm=5000.0))
    assert core.on_command(_command(0, on_deg=30.0)).active  # due at 25 ticks (1.2° a tick)
    assert core.on_frame(_idle_frame(0, n=25)) == []  # the crank is at 28.8°
    reported = core.on_frame(_idle_frame(25, n=25, seq=1))
    assert [e.cycle for e in reported] == [0] and not reported[0].valid
    assert "did not switch solenoid 1 on" in core.invalid_reasons[0]


def test_a_command_for_a_cycle_already_reported_is_a_late_command() -> None:
    """Its cycle was reported unscheduled (no command by its start: none came before); the command is refused and counted late."""
    core = Cpu2Core(Cpu2Config(nominal=NOMINAL, rpm=5000.0))
    reported = core.on_frame(_idle_frame(0))
    assert [e.cycle for e in reported] == [0]
    refused = core.on_command(_command(0))
    assert not refused.active and core.late_commands == 1 and core.rejected_commands == 0
    assert core.on_command(_command(1)).active and core.late_commands == 1


def test_a_command_is_due_by_its_first_edge_not_by_the_start_of_its_cycle() -> None:
    """CPU2 waits for a cycle's command until its first edge would be due (at the last
    command's solenoid-1 angle); a command that comes after its cycle began but before
    its first edge still applies, one that comes after is a late command."""
    core = Cpu2Core(Cpu2Config(nominal=NOMINAL, rpm=5000.0))
    reported: dict[int, str] = {}
    last_tick = [-1]

    def run_to(tick: int) -> None:
        """1 ms frames (25 ticks) up to ``tick``; a cycle is 600 ticks (24 ms) at 5000 r/min."""
        while last_tick[0] < tick:
            tick0 = last_tick[0] + 1
            for est in core.on_frame(_idle_frame(tick0, seq=tick0 // 25)):
                reported[est.cycle] = core.invalid_reasons[est.cycle]
            last_tick[0] = tick0 + 24

    run_to(24)
    assert reported == {0: "nothing scheduled"}  # no command yet: due at the cycle's start
    assert core.on_command(_command(1, on_deg=180.0)).sol1_on_deg == 720.0 + 180.0
    run_to(1299)  # cycle 2 began at 1200; its first edge is due at 1350 (180°, as the last command)
    assert 2 not in reported
    schedule = core.on_command(_command(2, on_deg=180.0))
    assert schedule.active and schedule.sol1_on_deg == 1440.0 + 180.0 and core.late_commands == 0
    run_to(1949)  # cycle 3: due at 1950
    assert 3 not in reported
    run_to(1974)
    assert reported[3] == "nothing scheduled"
    assert not core.on_command(_command(3, on_deg=180.0)).active and core.late_commands == 1
    run_to(2449)  # cycle 4 began at 2400: a command whose own first edge (30°: 2425) has passed is late
    assert not core.on_command(_command(4, on_deg=30.0)).active and core.late_commands == 2
    assert core.rejected_commands == 0


# -- lost frames and a restarted plant ------------------------------------------------------

T1_CYCLE_2 = 2 * 2500 + 35
"""Solenoid 1 of cycle 2 at 1200 r/min: 10° is the 35th tick (0.288° each) of a 2500-tick cycle."""


@pytest.mark.parametrize(("lost_from", "lost_to", "valid"), [
    (T1_CYCLE_2 + 40, T1_CYCLE_2 + 99, False),    # while the valve opens: no opening measured
    (T1_CYCLE_2 + 600, T1_CYCLE_2 + 649, False),  # during the return: no closing measured
    (T1_CYCLE_2 - 60, T1_CYCLE_2, False),         # the gap's last sample is the event's first
    (T1_CYCLE_2 - 60, T1_CYCLE_2 - 1, True),      # before the event: nothing of it was lost
])
def test_a_lost_frame_voids_the_event_it_falls_in_and_no_other(lost_from, lost_to, valid):
    """The ring still holds the samples of 16 384 ticks ago where the frame was lost: CPU2 must
    not measure from them. The plant's truth says the event was a normal one."""
    plant = PlantCore(PlantConfig(noise=False))
    cpu2 = Cpu2Core(Cpu2Config(nominal=NOMINAL))
    estimates, truths, reasons = _drive(plant, cpu2, 5, first_command=0, cuts=(lost_from, lost_to + 1),
                                        lost=(lost_from,))
    assert [e.cycle for e in estimates] == [0, 1, 2, 3, 4]
    assert estimates[2].valid is valid
    assert all(e.valid for e in estimates if e.cycle != 2)
    assert truths[2].lift_m > 8e-3
    if not valid:
        assert math.isnan(estimates[2].lift_m) and reasons == {2: "samples lost"}
        # ζ̂_c is not identified from a voided event; ζ̂_o only from an opening whose samples all came
        assert estimates[2].zeta_close_hat == estimates[1].zeta_close_hat
        opening_lost = lost_to >= T1_CYCLE_2 and lost_from < T1_CYCLE_2 + 300
        assert (estimates[2].zeta_open_hat == estimates[1].zeta_open_hat) is opening_lost


def test_a_restarted_plant_resumes_reporting_from_its_first_cycle_and_keeps_the_identification():
    plant = PlantCore(PlantConfig(noise=False))
    cpu2 = Cpu2Core(Cpu2Config(nominal=NOMINAL))
    # a frame lost in cycle 2 before the restart: after it, cycle 2 comes again at the same ticks
    before, _, _ = _drive(plant, cpu2, 30, first_command=0, cuts=(T1_CYCLE_2 + 40, T1_CYCLE_2 + 100),
                       lost=(T1_CYCLE_2 + 40,))
    assert not before[2].valid and before[-1].valid
    zeta_open, zeta_close = before[-1].zeta_open_hat, before[-1].zeta_close_hat
    assert abs(zeta_open - mras.ZETA_START) > 0.3 and abs(zeta_close - mras.ZETA_START) > 0.3
    restarted = PlantCore(PlantConfig(noise=False))  # ticks and cycles from 0 again
    after, truths, reasons = _drive(restarted, cpu2, 6, frame_ticks=25, cuts=(1,))
    assert cpu2.restarts == 1
    # cycle 0 of the new timeline had no command by its first edge (the old plans are gone, and
    # with them the last command's angle: it was due at once, and is reported from the first tick)
    assert [e.cycle for e in after] == [0, 1, 2, 3, 4, 5]
    assert not after[0].valid and reasons == {0: "nothing scheduled"}
    assert after[0].header.t_ns == TICK_NS
    assert all(e.valid for e in after[1:]), [e.cycle for e in after if not e.valid]
    # what was identified stays: the first new step moves ζ̂ from where it was, by little
    assert abs(after[1].zeta_open_hat - zeta_open) < 0.05 and abs(after[1].zeta_close_hat - zeta_close) < 0.05
    for est in after[1:]:
        assert abs(est.lift_m - truths[est.cycle].lift_m) <= 7.5e-6 + 1e-12


def test_an_event_whose_window_never_ends_is_reported_at_590_degrees():
    """Solenoid 1 held to 700°: the valve is still latched open when the cycle reaches 590°
    (the 2049th tick of a cycle: 590/0.288 = 2048.6), where CPU2 gives up on the event, 10°
    before the earliest angle of the next (120° before its 0°). (The plant's on-time interlock,
    which would force solenoid 1 off at 60 % of the cycle, is lifted.)"""
    plant = PlantCore(PlantConfig(noise=False, interlocks=Interlocks(max_on_s=1.0, max_on_fraction=1.0)))
    cpu2 = Cpu2Core(Cpu2Config(nominal=NOMINAL))
    plant.apply_schedule(cpu2.on_command(_command(0, off_deg=700.0)))
    reported = []
    for stop in (2046, 2049, 2050):  # frames end just before 589°, 590° and on 590°
        reported += [(e, plant.tick - 1) for e in cpu2.on_frame(plant.step(stop - plant.tick)[0])]
        if stop < 2050:
            assert reported == [], stop
    (est, last_tick), = reported
    assert est.cycle == 0 and not est.valid and cpu2.invalid_reasons == {0: "no window end by the timeout"}
    assert last_tick == 2049


def _silent_frame(tick0: int, seq: int | None = None):
    """A 1 ms frame (25 ticks) at 5000 r/min (600 ticks a cycle) with the valve shut."""
    from common.messages import Frame

    zeros = np.zeros(25)
    crank = np.arange(tick0, tick0 + 25) * DEG_PER_CYCLE / 600.0
    return Frame(header=Header(seq=tick0 // 25 if seq is None else seq), tick0=tick0, rpm=5000.0, cycle0=tick0 // 600,
                 lift_m=zeros, coil1_a=zeros, coil2_a=zeros, supply_pa=zeros + 6e5, crank_abs_deg=crank,
                 solenoids=np.zeros(25, dtype=np.uint8))


def test_a_late_frame_is_dropped_and_only_a_new_plant_run_restarts_the_timeline() -> None:
    """Frames that come after newer ones (a link that reordered them) used to restart CPU2's
    timeline each time: with jitter on the frame link, ten thousand restarts a minute."""
    core = Cpu2Core(Cpu2Config(nominal=NOMINAL, rpm=5000.0))
    for k in range(40):  # up to tick 999, in cycle 1
        core.on_frame(_silent_frame(25 * k))
    assert core.on_frame(_silent_frame(500)) == [] and core.last_tick == 999
    assert (core.late_frames, core.restarts) == (1, 0)
    core.on_frame(_silent_frame(0))  # the first cycle's, one cycle late: late, not a new run
    assert (core.late_frames, core.restarts, core.last_tick) == (2, 0, 999)
    for k in range(40, 80):  # on into cycle 3
        core.on_frame(_silent_frame(25 * k))
    assert core.last_tick == 1999
    core.on_frame(_silent_frame(0))  # the tick back at 0, two cycles and more behind: the plant restarted
    assert (core.late_frames, core.restarts, core.last_tick) == (2, 1, 24)
    for k in range(1, 120):  # the new run goes on, to cycle 4
        core.on_frame(_silent_frame(25 * k))
    # a plant restarted again, its first cycle lost: frames from behind for a whole cycle are a new run
    late_before = core.late_frames
    for k in range(24):
        core.on_frame(_silent_frame(700 + 25 * k))
    assert core.restarts == 1 and core.late_frames == late_before + 24
    core.on_frame(_silent_frame(700 + 25 * 24))
    assert core.restarts == 2 and core.late_frames == late_before + 24 and core.last_tick == 700 + 25 * 25 - 1


# -- the MIT rule's gain, set by a scenario ----------------------------------------------------


@pytest.mark.parametrize("rpm", [1200, 5000])
def test_a_scenario_s_higher_mit_gain_identifies_zeta_within_twelve_events(rpm: int) -> None:
    """``[identification] mras_gain = 0.3``: 90 % of the way to the final ζ̂ in at most 12 events
    (the paper's 0.12 takes 16-17), to the same ζ̂, on the same plant."""
    from common.scenario import parse_scenario
    from valvebench.report import compute_report
    from valvebench.runner import run_inproc

    from helpers import closed_loop_9mm

    reports = {}
    for gain in (None, 0.3):
        text = closed_loop_9mm(f"gain-{gain}", rpm, cycles=120)
        if gain is not None:
            text = text.replace("[identification]\n", f"[identification]\nmras_gain = {gain}\n")
        sc = parse_scenario(text, "<gain>")
        assert sc.identification.mras_gain == gain
        result = run_inproc(sc)
        reports[gain] = compute_report(result.cycles, sc, {"sim_s": result.sim_s, "wall_s": result.wall_s})
    for name in ("zeta_o", "zeta_c"):
        assert reports[None][f"{name}_cycles_to_90pct"] > 12, reports[None][f"{name}_cycles_to_90pct"]
        assert reports[0.3][f"{name}_cycles_to_90pct"] <= 12, reports[0.3][f"{name}_cycles_to_90pct"]
        assert reports[0.3][f"{name}_final"] == pytest.approx(reports[None][f"{name}_final"], abs=0.03)
