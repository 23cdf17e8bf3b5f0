"""EPVA truth model (services/plant_bench/physics.py) and the plant core around it.

Layers: golden tables (docs/model.md §11), the same model two ways
(the numba integrator against the interpreted fine-step reference), invariants
with Hypothesis, and the plant core's bookkeeping (frame-size independence,
seeding, quantisation, interlock, late edges, injections).
"""

from __future__ import annotations

import math
from dataclasses import fields

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.messages import Header, Injection, SolenoidSchedule
from common.params import ActuatorParams
from common.timebase import TICK_S, cycle_period_s
from services.plant_bench import physics
from services.plant_bench.core import (
    CURRENT_NOISE_A,
    LIFT_NOISE_M,
    LIFT_QUANTUM_M,
    SUPPLY_NOISE_PA,
    PlantConfig,
    PlantCore,
)
from services.plant_bench.oil import at_temperature
from valvebench.sweep import sweep_point

from helpers import solenoid_schedule as _schedule

ACTUATOR = ActuatorParams()
STOP_M = ACTUATOR.stroke_stop_m

# -- golden table (docs/model.md §11, noise off, 40 °C) ---------------------------

# rpm, lag_ms, lift_mm, opens_ms, peak_ms, dwell_ms, seat_ms, seat_speed_m_s
TIMING_TABLE = [
    (1200, 3.4, 2.94, 3.81, 5.26, 21.5, 29.3, 0.37),
    (1200, 5.0, 8.99, 3.81, 6.62, 20.2, 31.4, 0.38),
    (5000, 5.0, 8.99, 3.81, 6.62, 1.2, 12.4, 0.38),
]

LIFT_VS_LAG = [(3.0, 1.30), (3.4, 2.94), (3.8, 4.59), (4.2, 6.16), (4.6, 7.64), (5.0, 8.99), (5.4, 10.21),
               (5.8, 11.29)]


@pytest.mark.parametrize(("rpm", "lag_ms", "lift_mm", "open_ms", "peak_ms", "dwell_ms", "seat_ms", "speed"),
                         TIMING_TABLE)
def test_timing_table_of_model_md(rpm, lag_ms, lift_mm, open_ms, peak_ms, dwell_ms, seat_ms, speed):
    p = sweep_point(rpm, 40.0, lag_ms * 1e-3)
    assert p["lift_mm"] == pytest.approx(lift_mm, abs=0.15)
    assert p["open_ms"] == pytest.approx(open_ms, abs=0.1)
    assert p["peak_ms"] == pytest.approx(peak_ms, abs=0.1)
    # the dwell is t6 − t_p (docs/model.md §2)
    assert p["dwell_ms"] == pytest.approx(dwell_ms, abs=0.1)
    assert p["seat_ms"] == pytest.approx(seat_ms, abs=0.1)
    assert p["seat_speed_m_s"] == pytest.approx(speed, abs=0.02)


@pytest.mark.parametrize(("lag_ms", "lift_mm"), LIFT_VS_LAG)
def test_lift_against_lag_row_of_model_md(lag_ms, lift_mm):
    assert sweep_point(1200, 40.0, lag_ms * 1e-3)["lift_mm"] == pytest.approx(lift_mm, abs=0.15)


def test_dwell_exists_at_1200_and_is_short_at_5000():
    slow, fast = sweep_point(1200, 40.0, 5e-3), sweep_point(5000, 40.0, 5e-3)
    assert slow["dwell_ms"] > 15.0
    assert 0.0 < fast["dwell_ms"] < 3.0


# -- the same model two ways --------------------------------------------------------

PRM_40 = physics.param_vector(at_temperature(ACTUATOR, 40.0).params)
T1_S = 10 * TICK_S
DELTA1_S = ACTUATOR.delta1_electrical_s + ACTUATOR.delta1_magnetic_s
DELTA2_S = ACTUATOR.delta2_electrical_s + ACTUATOR.delta2_magnetic_s


def _one_event(kernel, rpm: float, lag_s: float, n_sub: int, n_ticks: int = 875, prm: np.ndarray = PRM_40):
    """One valve event (solenoid 1 on for 25 % of the cycle) integrated by ``kernel``."""
    state, events, record = physics.new_state(), physics.new_events(), physics.new_record()
    events[physics.E_AIR_ON] = T1_S + DELTA1_S
    events[physics.E_AIR_OFF] = max(T1_S + lag_s + DELTA2_S, events[physics.E_AIR_ON])
    events[physics.E_RELEASE] = T1_S + 0.25 * cycle_period_s(rpm) + ACTUATOR.delta1_off_s
    x = np.empty(n_ticks)
    kernel(state, prm, events, record, 0, n_ticks, TICK_S, n_sub, x)
    return x, record, state


@pytest.mark.parametrize(("rpm", "lag_s"), [(1200, 3.4e-3), (1200, 5.0e-3), (1200, 5.8e-3), (5000, 4.2e-3),
                                            (5000, 5.0e-3)])
def test_fast_integrator_matches_fine_step_reference(rpm, lag_s):
    n_sub = PlantConfig().substeps
    x_fast, rec_fast, _ = _one_event(physics.advance, rpm, lag_s, n_sub)
    x_ref, rec_ref, _ = _one_event(physics.advance_reference, rpm, lag_s, 40)  # 1 µs steps
    assert rec_ref[physics.R_OPENED] == 1.0 and math.isfinite(rec_ref[physics.R_SEAT_T])
    assert np.max(np.abs(x_fast - x_ref)) < 5e-6
    assert abs(rec_fast[physics.R_SEAT_T] - rec_ref[physics.R_SEAT_T]) < 5e-6
    assert abs(rec_fast[physics.R_PEAK_X] - rec_ref[physics.R_PEAK_X]) < 2e-6


def test_compiled_kernel_is_the_interpreted_source():
    """At the same step the numba kernel and the interpreted one differ only by rounding."""
    x_fast, rec_fast, _ = _one_event(physics.advance, 5000, 5e-3, 2, n_ticks=400)
    x_ref, rec_ref, _ = _one_event(physics.advance_reference, 5000, 5e-3, 2, n_ticks=400)
    assert np.max(np.abs(x_fast - x_ref)) < 1e-12
    np.testing.assert_allclose(rec_fast, rec_ref, rtol=1e-9, atol=1e-12)


# -- invariants -----------------------------------------------------------------------


@settings(max_examples=40, deadline=None)
@given(lag_ms=st.floats(0.5, 9.0), rpm=st.sampled_from([1200.0, 5000.0]), temp_c=st.floats(0.0, 100.0))
def test_displacement_stays_between_seat_and_stop(lag_ms, rpm, temp_c):
    prm = physics.param_vector(at_temperature(ACTUATOR, temp_c).params)
    x, _, state = _one_event(physics.advance, rpm, lag_ms * 1e-3, 2, prm=prm)
    assert np.all(np.isfinite(x))
    assert x.min() >= 0.0
    assert x.max() <= STOP_M
    assert 0.0 <= state[physics.S_X] <= STOP_M


@settings(max_examples=40, deadline=None)
@given(a_ms=st.floats(3.0, 6.0), b_ms=st.floats(3.0, 6.0))
def test_lift_is_monotone_in_lag(a_ms, b_ms):
    lo, hi = sorted((a_ms, b_ms))
    lift_lo = sweep_point(1200, 40.0, lo * 1e-3)["lift_mm"]
    lift_hi = sweep_point(1200, 40.0, hi * 1e-3)["lift_mm"]
    assert lift_lo <= lift_hi


def _single_event_frame(lag_s: float, rpm: float = 1200.0):
    """One noise-free event like ``sweep_point``'s; returns the plant, its frame of the cycle and the truths."""
    plant = PlantCore(PlantConfig(rpm=rpm, noise=False))
    period = int(round(cycle_period_s(rpm) / TICK_S))
    lag_ticks = int(round(lag_s / TICK_S))
    plant.apply_schedule(_schedule(10, lag_ticks, 10 + period // 4, rpm=rpm))
    frame, truths = plant.step(period)
    return plant, frame, truths


@pytest.mark.parametrize("lag_ms", [1.0, 2.0, 2.5])
def test_lag_too_short_for_the_air_force_gives_no_opening(lag_ms):
    # Δt = Δt_s + δ2 − δ1 ≤ 0: solenoid 2 cuts the air before it arrives
    plant, frame, _ = _single_event_frame(lag_ms * 1e-3)
    assert np.all(frame.lift_m == 0.0)
    assert plant._event.record[physics.R_OPENED] == 0.0


@pytest.mark.parametrize("lag_ms", [6.0, 6.5, 8.0])
def test_stroke_stop_caps_lift_for_long_lags(lag_ms):
    plant, frame, _ = _single_event_frame(lag_ms * 1e-3)
    assert frame.lift_m.max() == pytest.approx(STOP_M, abs=LIFT_QUANTUM_M)
    assert plant._event.record[physics.R_PEAK_X] == pytest.approx(STOP_M, abs=1e-12)


def test_long_lag_latches_at_the_stop_and_seats():
    """Resting on the stop when the air goes is the end of opening too: the latch must engage there."""
    unlatched = []
    for lag_ticks in range(150, 201):  # 6.0 … 8.0 ms on the 40 µs grid
        p = sweep_point(1200, 40.0, lag_ticks * TICK_S)
        if not (p["lift_mm"] == pytest.approx(STOP_M * 1e3, abs=1e-6) and p["dwell_ms"] > 15.0
                and math.isfinite(p["seat_ms"])):
            unlatched.append(round(lag_ticks * TICK_S * 1e3, 2))
    assert unlatched == []


def test_no_solenoid_2_runs_to_the_stop_and_interlock_ends_the_event():
    plant = PlantCore(PlantConfig(noise=False))
    plant.apply_schedule(_schedule(10, 2500, None))  # solenoid 1 on, never off; solenoid 2 only after the trip
    frame, truths = plant.step(2500)
    limit_ticks = 1500  # 60 ms: the interlock's max_on_s, shorter than 0.6 of the 100 ms cycle
    assert plant.interlock_trips == 1
    assert frame.lift_m.max() == pytest.approx(STOP_M, abs=LIFT_QUANTUM_M)
    # coil 1 carries its hold current until the trip, then decays
    assert frame.coil1_a[10 + limit_ticks - 1] > 0.9
    assert frame.coil1_a[10 + limit_ticks + 50] < 0.01
    assert len(truths) == 1 and truths[0].interlock_trips == 1
    assert math.isfinite(truths[0].seat_s)


# -- the plant core -------------------------------------------------------------------


def _two_cycle_schedule(rpm: float = 1200.0) -> list[SolenoidSchedule]:
    period = int(round(cycle_period_s(rpm) / TICK_S))
    return [_schedule(10 + c * period, lag, 10 + c * period + period // 4, cycle=c, rpm=rpm)
            for c, lag in ((0, 125), (1, 100))]


FRAME_FIELDS = ("lift_m", "coil1_a", "coil2_a", "supply_pa", "crank_abs_deg", "solenoids")


def _run_plant(frame_ticks: int, seed: int = 1, noise: bool = True, total: int = 5000, ahead=()):
    """The plant's frames, concatenated; before frame k it draws ``ahead[k]`` ticks' noise ahead."""
    plant = PlantCore(PlantConfig(seed=seed, noise=noise))
    for schedule in _two_cycle_schedule():
        plant.apply_schedule(schedule)
    chunks = {name: [] for name in FRAME_FIELDS}
    truths = []
    while plant.tick < total:
        if len(chunks["lift_m"]) < len(ahead):
            plant.draw_ahead(ahead[len(chunks["lift_m"])])
        frame, tr = plant.step(min(frame_ticks, total - plant.tick))
        for name in FRAME_FIELDS:
            chunks[name].append(getattr(frame, name))
        truths += tr
    return {name: np.concatenate(v) for name, v in chunks.items()}, truths


def _truth_fields(t) -> tuple:
    return tuple(getattr(t, f.name) for f in fields(t) if f.name != "header")


def test_plant_results_do_not_depend_on_frame_size():
    reference, truths_ref = _run_plant(2500)
    assert len(truths_ref) == 2
    for frame_ticks in (1, 25):
        other, truths = _run_plant(frame_ticks)
        for name in FRAME_FIELDS:
            assert reference[name].tobytes() == other[name].tobytes(), (frame_ticks, name)
        # the truth is not quantised, so this also checks the kernel's times are formed from whole ticks
        assert [_truth_fields(t) for t in truths] == [_truth_fields(t) for t in truths_ref]


def test_noise_drawn_ahead_gives_the_same_frames():
    """A shell draws the next frame's noise while it waits (more, fewer or as many ticks as
    the frame takes, or several times): the frames are those of a plant that never does."""
    reference, _ = _run_plant(250)
    other, _ = _run_plant(250, ahead=(250, 100, 600, 0, 250, 1, 0, 0, 3000))
    for name in FRAME_FIELDS:
        assert reference[name].tobytes() == other[name].tobytes(), name


def test_same_seed_same_frames_different_seed_different_frames():
    a, truths_a = _run_plant(2500, seed=7)
    b, truths_b = _run_plant(2500, seed=7)
    c, truths_c = _run_plant(2500, seed=8)
    for name in FRAME_FIELDS:
        assert a[name].tobytes() == b[name].tobytes()
    assert [_truth_fields(t) for t in truths_a] == [_truth_fields(t) for t in truths_b]
    for name in ("lift_m", "coil1_a", "coil2_a", "supply_pa"):
        assert not np.array_equal(a[name], c[name]), name
    assert truths_a[0].lift_m != truths_c[0].lift_m


def test_noise_off_lift_is_the_physics_quantised_to_15_um():
    frames, truths = _run_plant(2500, noise=False, total=2500)
    lift = frames["lift_m"]
    counts = lift / LIFT_QUANTUM_M
    assert np.max(np.abs(counts - np.round(counts))) < 1e-9
    assert len(np.unique(np.round(counts))) > 100
    # the truth peak, quantised, is the largest reading
    assert lift.max() == pytest.approx(round(truths[0].lift_m / LIFT_QUANTUM_M) * LIFT_QUANTUM_M, abs=1e-12)
    x, _, _ = _one_event(physics.advance, 1200, 125 * TICK_S, 2, n_ticks=2500)
    assert np.max(np.abs(lift - x)) <= 0.5 * LIFT_QUANTUM_M + 1e-12


def test_noise_on_lift_is_quantised_but_noisy():
    noisy, _ = _run_plant(2500, noise=True, total=2500)
    clean, _ = _run_plant(2500, noise=False, total=2500)
    counts = noisy["lift_m"] / LIFT_QUANTUM_M
    assert np.max(np.abs(counts - np.round(counts))) < 1e-9
    assert not np.array_equal(noisy["coil1_a"], clean["coil1_a"])


def _idle_readings(noise: bool, ticks: int = 10_000, frame_ticks: int = 2500) -> dict[str, np.ndarray]:
    """A plant with no event at all: the coils carry no current, the valve rests, the supply is steady."""
    plant = PlantCore(PlantConfig(seed=3, noise=noise))
    chunks = {name: [] for name in FRAME_FIELDS}
    while plant.tick < ticks:
        frame, _ = plant.step(min(frame_ticks, ticks - plant.tick))
        for name in FRAME_FIELDS:
            chunks[name].append(getattr(frame, name))
    return {name: np.concatenate(v) for name, v in chunks.items()}


def test_each_sensor_adds_noise_of_its_own_size_from_its_own_generator():
    quiet = _idle_readings(noise=False)
    supply = ACTUATOR.supply_pressure_pa
    assert not quiet["coil1_a"].any() and not quiet["coil2_a"].any() and not quiet["lift_m"].any()
    assert np.all(quiet["supply_pa"] == supply)
    noisy = _idle_readings(noise=True)
    noise = {"coil1_a": noisy["coil1_a"], "coil2_a": noisy["coil2_a"], "supply_pa": noisy["supply_pa"] - supply}
    n = len(noisy["coil1_a"])
    for name, sigma in (("coil1_a", CURRENT_NOISE_A), ("coil2_a", CURRENT_NOISE_A), ("supply_pa", SUPPLY_NOISE_PA)):
        # white Gaussian noise of that sigma: its sample sigma within 5 % (7 standard errors), mean within 5 of them
        assert np.std(noise[name]) == pytest.approx(sigma, rel=0.05), name
        assert abs(np.mean(noise[name])) < 5 * sigma / math.sqrt(n), name
    # one generator each: no two channels carry the same (or correlated) noise
    names = list(noise)
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            assert abs(np.corrcoef(noise[a], noise[b])[0, 1]) < 0.1, (a, b)
    # and each channel draws the very numbers it always drew (seed 3): one that took another's
    # generator, or its draws, would change every run made before
    golden = {"coil1_a": [0.0035139172683936342, -0.000578017274017101, -0.0006468454194486896],
              "coil2_a": [0.001736240518554657, 0.0028628044062673583, 0.0014600267469587944],
              "supply_pa": [-935.7750525504816, 131.86330479965545, -221.39192665973678]}
    for name, first in golden.items():
        assert noise[name][:3].tolist() == pytest.approx(first, rel=1e-9), name
    # the resting valve reads 0 but for 3 µm noise crossing half a 15 µm step: P(|z| > 2.5) = 1.2 %
    readings = noisy["lift_m"] / LIFT_QUANTUM_M
    assert set(np.round(readings).astype(int).tolist()) <= {-1, 0, 1}
    # and the lift's own draws, with their signs, where they crossed (a noise subtracted instead of
    # added is the same spread, other readings)
    steps = np.round(readings).astype(int)
    crossed = np.flatnonzero(steps)[:6]
    assert crossed.tolist() == [63, 102, 103, 126, 154, 305] and steps[crossed].tolist() == [-1, 1, 1, -1, 1, -1]
    crossing = 2 * 0.5 * math.erfc(0.5 * LIFT_QUANTUM_M / LIFT_NOISE_M / math.sqrt(2))
    assert np.mean(readings != 0) == pytest.approx(crossing, abs=5 * math.sqrt(crossing / n))


def test_sol1_interlock_trips_once_and_is_counted():
    plant = PlantCore(PlantConfig(noise=False))
    plant.apply_schedule(_schedule(10, 125, None))  # no solenoid-1 off edge
    plant.step(1000)
    assert plant.interlock_trips == 0
    frame, _ = plant.step(1500)
    assert plant.interlock_trips == 1
    trip = 10 + 1500 - frame.tick0  # 60 ms (1500 ticks) < 0.6 of the 100 ms cycle
    assert frame.coil1_a[trip - 1] > 0.9 and frame.coil1_a[trip + 50] < 0.01
    plant.step(2500)
    assert plant.interlock_trips == 1  # counted once


def test_a_schedule_that_arrives_after_its_first_edge_is_a_miss_and_is_dropped():
    plant = PlantCore(PlantConfig(noise=False))
    plant.step(100)
    plant.apply_schedule(_schedule(50, 125, 675))  # its solenoid-1 angle, 14.4°, is behind the crank
    assert plant.late_edges == 1
    frame, truths = plant.step(2400)
    assert not frame.coil1_a.any() and not frame.coil2_a.any()  # nothing fires, not even shifted
    assert frame.lift_m.max() == 0.0 and truths == []
    assert not frame.solenoids.any()
    plant.apply_schedule(_schedule(2510, 125, 3000, cycle=1))  # an in-time schedule still works
    frame, _ = plant.step(20)
    assert plant.late_edges == 1 and frame.coil1_a[-1] > 0.0
    assert list(frame.solenoids[:10]) == [0] * 10 and list(frame.solenoids[10:]) == [1] * 10  # on at tick 2510


def _injection(quantity: str, value: float, ramp_s: float = 0.0) -> Injection:
    return Injection(header=Header(sender="test"), quantity=quantity, value=value, ramp_s=ramp_s)


@pytest.mark.parametrize(("quantity", "value"), [("oil_temperature", 80.0), ("oil_temp_c", 151.0),
                                                 ("oil_temp_c", -31.0), ("rpm", math.nan), ("rpm", math.inf),
                                                 ("supply_pressure_pa", 50e3), ("supply_pressure_kpa", 480.0)])
def test_bad_injection_is_refused_and_changes_nothing(quantity, value):
    def run(inject: bool):
        plant = PlantCore(PlantConfig(seed=3))
        for schedule in _two_cycle_schedule():
            plant.apply_schedule(schedule)
        first, _ = plant.step(100)
        if inject:
            before = dict(plant.values)
            with pytest.raises(ValueError):
                plant.apply_injection(_injection(quantity, value))
            assert plant.values == before
        rest, truths = plant.step(4900)
        return np.concatenate([first.lift_m, rest.lift_m]), [_truth_fields(t) for t in truths], plant.values

    lift_a, truths_a, values_a = run(False)
    lift_b, truths_b, values_b = run(True)
    assert lift_a.tobytes() == lift_b.tobytes()
    assert truths_a == truths_b
    assert values_a == values_b


def test_oil_temperature_injection_takes_effect_at_the_next_cycle_start():
    plant = PlantCore(PlantConfig(noise=False))
    for schedule in _two_cycle_schedule():
        plant.apply_schedule(schedule)
    plant.step(100)
    ack = plant.apply_injection(_injection("oil_temp_c", 80.0))
    assert "oil_temp_c" in ack
    _, truths = plant.step(2300)  # cycle 0 ends at tick 2500
    assert plant.values["oil_temp_c"] == 40.0
    _, later = plant.step(2600)
    t0, t1 = truths[0], later[0]
    assert (t0.cycle, t1.cycle) == (0, 1)
    assert t0.oil_temp_c == 40.0 and t1.oil_temp_c == 80.0
    hot = at_temperature(ACTUATOR, 80.0).params
    assert t0.zeta_open == pytest.approx(ACTUATOR.zeta_open)
    assert t1.zeta_open == pytest.approx(hot.zeta_open)
    # thinner oil opens further at the same lag (4.0 ms: 6.16 mm at 40 °C)
    assert t1.lift_m > sweep_point(1200, 40.0, 4.0e-3)["lift_mm"] * 1e-3 + 0.5e-3


def _at_cycle_start(plant: PlantCore, cycle: int) -> None:
    """Step ``plant`` (1200 r/min: 2500 ticks a cycle) just past the start of ``cycle``."""
    plant.step(2500 * cycle + 1 - plant.tick)
    assert plant.cycle == cycle


def test_a_live_injection_holds_its_quantity_against_the_script_until_it_is_cleared():
    """The scenario ramps the oil from 40 to 90 °C over 1 s, then steps it to 30 °C at cycle 12. A live
    injection holds the oil where it says while the script goes on; cleared, the oil goes back to the script's
    value of the moment, mid-ramp on along the ramp; a script change that comes while it holds waits for the
    clear."""
    plant = PlantCore(PlantConfig(noise=False))
    plant.apply_injection(_injection("oil_temp_c", 90.0, ramp_s=1.0), at_s=0.0, scripted=True)
    plant.apply_injection(_injection("oil_temp_c", 30.0), at_cycle=12, scripted=True)
    live = {3: _injection("oil_temp_c", 60.0), 7: _injection("oil_temp_c", 0.0), 10: _injection("oil_temp_c", 50.0),
            14: _injection("oil_temp_c", 0.0)}  # sent during the cycle before, applied at this one's start
    live[7].clear = live[14].clear = True
    seen = []
    for cycle in range(2, 16):
        if cycle in live:
            plant.apply_injection(live[cycle])
        _at_cycle_start(plant, cycle)
        seen.append(plant.values["oil_temp_c"])
        assert ("held" in plant.active_injections().get("oil_temp_c", {})) == (3 <= cycle < 7 or 10 <= cycle < 14)
    assert seen == pytest.approx([50.0, 60.0, 60.0, 60.0, 60.0, 75.0, 80.0, 85.0, 50.0, 50.0, 50.0, 50.0, 30.0, 30.0])


def test_a_live_engine_speed_holds_against_the_speed_profile_until_it_is_cleared():
    """A [[speed]] profile (1200 → 2400 r/min over the first second; from 2 s to 3000 r/min over 2 s): a live
    1500 r/min holds past the profile's next point; cleared, the engine runs at the profile's speed of the
    moment and on along its ramp."""
    plant = PlantCore(PlantConfig(noise=False))
    plant.apply_injection(_injection("rpm", 2400.0, ramp_s=1.0), at_s=0.0, scripted=True)
    plant.apply_injection(_injection("rpm", 3000.0, ramp_s=2.0), at_s=2.0, scripted=True)
    plant.step(5000)  # 0.2 s: on the ramp (the profile's later point is its script, not an injection pending)
    assert 1200.0 < plant.rpm < 2400.0 and plant.active_injections()["rpm"]["state"] == "ramping"
    plant.apply_injection(_injection("rpm", 1500.0))
    plant.step(60_000 - plant.tick)  # to 2.4 s: past the profile's second point
    assert plant.rpm == 1500.0 and "held" in plant.active_injections()["rpm"]
    plant.apply_injection(Injection(header=Header(sender="operator"), quantity="rpm", value=0.0, clear=True))
    plant.step(75_000 - plant.tick)  # 3.0 s (a cycle start comes within 0.08 s at 1500 r/min)
    assert plant.rpm == pytest.approx(2700.0, abs=0.5)
    plant.step(105_000 - plant.tick)  # 4.2 s
    assert plant.rpm == 3000.0 and "held" not in plant.active_injections().get("rpm", {})


def test_truth_of_a_late_published_event_carries_its_own_conditions():
    plant = PlantCore(PlantConfig(noise=False))
    # cycle 0: a 2 ms lag never opens the valve; cycle 1: a normal event
    plant.apply_schedule(_schedule(10, 50, 635))
    plant.apply_schedule(_schedule(2510, 125, 3135, cycle=1))
    plant.step(100)
    plant.apply_injection(_injection("oil_temp_c", 80.0))
    _, early = plant.step(2400)
    _, late = plant.step(2500)
    assert early == []
    truth0 = next(t for t in late if t.cycle == 0)
    assert truth0.lift_m == 0.0 and truth0.zeta_open == pytest.approx(ACTUATOR.zeta_open)
    assert truth0.oil_temp_c == 40.0


def test_solenoid_1_outside_the_crank_window_is_refused_and_counted():
    plant = PlantCore(PlantConfig(noise=False))  # 1200 r/min: 0.288 deg per tick; window -120..360 deg
    outside = int(400 / 0.288)  # 400 deg into cycle 0
    plant.apply_schedule(_schedule(outside, 125, outside + 400))
    assert plant.interlock_trips == 1
    too_early = 2500 - int(130 / 0.288)  # 130 deg before cycle 1's 0 deg
    plant.apply_schedule(_schedule(too_early, 125, 2900, cycle=1))
    assert plant.interlock_trips == 2
    frame, truths = plant.step(2500)
    assert not frame.coil1_a.any() and frame.lift_m.max() == 0.0
    plant.apply_schedule(_schedule(2510, 125, 3135, cycle=1))  # 2.9 deg: inside
    frame, truths = plant.step(2500)
    assert plant.interlock_trips == 2 and frame.lift_m.max() > 8e-3


def test_at_speed_the_on_time_limit_is_the_share_of_the_cycle():
    """At 5000 r/min a cycle is 24 ms: 0.6 of it (14.4 ms, 360 ticks) is shorter than 60 ms."""
    plant = PlantCore(PlantConfig(rpm=5000.0, noise=False))
    plant.apply_schedule(_schedule(10, 125, None, rpm=5000.0))  # no solenoid-1 off edge
    frame, _ = plant.step(600)
    assert plant.interlock_trips == 1
    assert frame.coil1_a[10 + 360 - 1] > 0.9 and frame.coil1_a[10 + 360 + 50] < 0.01


def test_a_schedule_whose_first_edge_is_the_current_tick_is_in_time():
    """Edges act at the start of the tick they fall on: one at the plant's next tick has not passed."""
    plant = PlantCore(PlantConfig(noise=False))
    plant.step(100)
    plant.apply_schedule(_schedule(100, 125, 725))
    assert plant.late_edges == 0
    frame, truths = plant.step(2400)
    assert frame.coil1_a[1] > 0.0 and frame.lift_m.max() > 8e-3


def test_the_crank_window_holds_solenoid_1_switching_on_only():
    """Solenoid 1 on at 355° (inside [-120, 360)): its off edge and solenoid 2's edges fall past 360°
    and are accepted; the window guards the opening, not the rest of the event."""
    plant = PlantCore(PlantConfig(noise=False))  # 0.288° per tick at 1200 r/min
    t1 = int(355 / 0.288) + 1  # 355.1°
    plant.apply_schedule(_schedule(t1, 125, t1 + 625))
    assert plant.interlock_trips == 0
    frame, _ = plant.step(2500)
    assert frame.lift_m.max() > 8e-3 and plant.interlock_trips == 0


@pytest.mark.parametrize(("tick", "allowed"), [(2083, False), (2084, True), (3749, True), (3750, False)])
def test_the_crank_window_is_minus_120_to_360_degrees_half_open(tick, allowed):
    """For cycle 1 at 1200 r/min (0.288° a tick): tick 2083 is 120.1° before its 0° (outside), 2084
    119.8° (inside), 3749 is 359.7° into it and 3750 is 360° (outside)."""
    plant = PlantCore(PlantConfig(noise=False))
    plant.apply_schedule(_schedule(tick, 125, tick + 625, cycle=1))
    assert plant.interlock_trips == (0 if allowed else 1)


def _events_truths(lag_ticks: int, n: int, rpm: float = 5000.0, noise: bool = True):
    """``n`` events at one lag, solenoid 1 on at 10 ticks into each cycle for a quarter of it."""
    period = int(round(cycle_period_s(rpm) / TICK_S))
    plant = PlantCore(PlantConfig(rpm=rpm, noise=noise, seed=11))
    for c in range(n):
        t1 = 10 + c * period
        plant.apply_schedule(_schedule(t1, lag_ticks, t1 + period // 4, cycle=c, rpm=rpm))
    frames, truths = [], []
    for _ in range(n + 1):
        frame, done = plant.step(period)
        frames.append(frame)
        truths += done
    return frames, truths


def test_short_lags_make_solenoid_2_jitter():
    """δ2's interplay jitter: σ 0.17 ms for a lag within δ1 (3.4 ms), a few µs at 5 ms; the
    common-mode (50 µs) and own (6 µs) jitter are there at both."""
    short = np.std([t.delta2_s for t in _events_truths(85, 40)[1]])
    long = np.std([t.delta2_s for t in _events_truths(125, 40)[1]])
    assert 0.12e-3 < short < 0.25e-3
    assert 0.02e-3 < long < 0.09e-3


def test_the_coil_traces_carry_the_events_true_delays():
    """CPU2's detector, run on the plant's own coil traces, reads the delays the truth records."""
    from services.cpu2_fast.delays import detect_delays

    frames, truths = _events_truths(125, 3, noise=False)
    for c, truth in enumerate(truths):
        coil1 = frames[c].coil1_a[10:10 + 200]
        coil2 = frames[c].coil2_a[10 + 125:10 + 125 + 87]
        assert detect_delays(coil1, TICK_S)[1] == pytest.approx(truth.delta1_s, abs=8e-6)
        assert detect_delays(coil2, TICK_S)[1] == pytest.approx(truth.delta2_s, abs=8e-6)


@pytest.mark.parametrize(("rpm", "lag_s"), [(1200, 3.4e-3), (1200, 5.0e-3), (5000, 5.0e-3)])
def test_the_truth_record_agrees_with_the_trajectory_it_was_taken_from(rpm, lag_s):
    """The record's times lie between the two ticks the sampled trajectory crosses between, and
    its area is the trajectory's integral (the samples summed, within the rectangle rule's error)."""
    x, rec, _ = _one_event(physics.advance, rpm, lag_s, 2, n_ticks=1000 if rpm == 1200 else 500)
    t = np.arange(x.shape[0]) * TICK_S
    k_open = int(np.argmax(x > ACTUATOR.open_threshold_m))
    assert t[k_open - 1] <= rec[physics.R_OPEN_T] <= t[k_open]
    k_peak = int(np.argmax(x))
    after_peak = np.flatnonzero((np.arange(x.shape[0]) > k_peak) & (x < ACTUATOR.damper_height_m))
    k_damper = int(after_peak[0])
    assert t[k_damper - 1] <= rec[physics.R_DAMPER_T] <= t[k_damper]
    k_seat = int(np.flatnonzero((np.arange(x.shape[0]) > k_peak) & (x == 0.0))[0])
    assert t[k_seat - 1] <= rec[physics.R_SEAT_T] <= t[k_seat]
    assert rec[physics.R_PEAK_X] == pytest.approx(x.max(), abs=2e-6)
    assert rec[physics.R_AREA] == pytest.approx(float(np.sum(x)) * TICK_S, rel=2e-3)


def test_resting_on_the_stroke_stop_the_valve_does_not_move():
    """An 8 ms lag holds the air on past the stop: there the displacement is the stop and the
    velocity zero, not a velocity the stop merely hides."""
    x, _, state = _one_event(physics.advance, 1200, 8e-3, 2, n_ticks=220)  # 8.8 ms: air still on
    assert x[-1] == STOP_M and state[physics.S_X] == STOP_M
    assert state[physics.S_V] == 0.0


def test_a_schedule_whose_solenoid_1_off_is_not_after_its_on_is_refused_whole():
    plant = PlantCore(PlantConfig(noise=False))
    plant.apply_schedule(_schedule(300, 125, 200))
    assert plant.interlock_trips == 1
    frame, _ = plant.step(2500)
    assert not frame.solenoids.any() and frame.lift_m.max() == 0.0


def test_solenoid_1_may_switch_on_in_the_previous_cycle_within_the_window():
    plant = PlantCore(PlantConfig(noise=False))
    early = 2500 - int(100 / 0.288)  # 100 deg before cycle 1's 0 deg, still in cycle 0
    plant.apply_schedule(_schedule(early, 125, early + 625, cycle=1))
    assert plant.interlock_trips == 0
    frame, truths = plant.step(5000)
    assert frame.solenoids[early - 1] == 0 and frame.solenoids[early] == 1  # at its angle, in cycle 0
    assert len(truths) == 1 and truths[0].cycle == 1 and truths[0].lift_m > 8e-3  # the event is cycle 1's


def test_an_event_may_not_switch_on_before_the_previous_one_switched_off():
    plant = PlantCore(PlantConfig(noise=False))
    plant.apply_schedule(_schedule(10, 125, 2300))  # solenoid 1 on to 662 deg of cycle 0
    plant.apply_schedule(_schedule(2500 - int(100 / 0.288), 125, 2800, cycle=1))  # on at 620 deg: overlaps
    assert plant.interlock_trips == 1
