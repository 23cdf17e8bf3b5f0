"""The plant's lift-sensor faults (dropout, offset) and what the controllers make of them.

Oracles: the same plant without the fault (same seed: the fault must change only the
readings it touches, bit for bit), the truth (the valve does not care about its sensor),
binomial bounds on the share of samples lost, and in closed loop the physics of a biased
sensor (the loop holds the reading, so the valve runs off by the offset).
"""

from __future__ import annotations

import numba
import numpy as np
import pytest
from helpers import closed_loop_9mm, solenoid_schedule

from common.messages import Header, Injection
from common.scenario import parse_scenario
from common.timebase import TICK_S, cycle_period_s
from services.plant_bench.core import LIFT_QUANTUM_M, PlantConfig, PlantCore
from valvebench.runner import run_inproc

CYCLE_TICKS = int(round(cycle_period_s(1200.0) / TICK_S))  # 2500 at 1200 r/min
N_CYCLES = 3


def _every_cycle_schedule():
    """A 5 ms lag event in each of cycles 0, 1 and 2 (solenoid 1 on 25 % of the cycle)."""
    return [solenoid_schedule(10 + c * CYCLE_TICKS, 125, 10 + c * CYCLE_TICKS + CYCLE_TICKS // 4, cycle=c)
            for c in range(N_CYCLES)]


def _run(faults: dict[str, float] | None = None, frame_ticks: int = CYCLE_TICKS, noise: bool = True):
    """Three cycles; ``faults`` injected during cycle 0 (so from cycle 1 on) and cleared in cycle 1.

    Returns the lift readings by cycle and the truths.
    """
    plant = PlantCore(PlantConfig(seed=5, noise=noise))
    for schedule in _every_cycle_schedule():
        plant.apply_schedule(schedule)
    inject, clear, end = 100, CYCLE_TICKS + 100, N_CYCLES * CYCLE_TICKS
    lift, truths = [], []
    while plant.tick < end:
        for quantity, value in (faults or {}).items():
            if plant.tick in (inject, clear):
                plant.apply_injection(Injection(header=Header(sender="test"), quantity=quantity, value=value,
                                                clear=plant.tick == clear))
        stop = min([plant.tick + frame_ticks] + [t for t in (inject, clear, end) if t > plant.tick])
        frame, done = plant.step(stop - plant.tick)
        lift.append(frame.lift_m)
        truths += done
    readings = np.concatenate(lift)
    return [readings[c * CYCLE_TICKS:(c + 1) * CYCLE_TICKS] for c in range(N_CYCLES)], truths


def _truth_lifts(truths) -> list[float]:
    return [t.lift_m for t in sorted(truths, key=lambda t: t.cycle)]


@pytest.fixture(scope="module")
def clean():
    return _run()


def test_a_full_dropout_reads_zero_for_its_cycle_and_the_valve_moves_on(clean):
    lift, truths = _run({"lift_sensor_dropout": 1.0})
    clean_lift, clean_truths = clean
    assert np.array_equal(lift[0], clean_lift[0])  # injected during cycle 0: from the next cycle start
    assert clean_lift[1].max() > 8e-3 and np.all(lift[1] == 0.0)
    assert np.array_equal(lift[2], clean_lift[2])  # cleared: the readings are the clean ones again
    assert _truth_lifts(truths) == _truth_lifts(clean_truths) and len(truths) == N_CYCLES


@pytest.mark.parametrize("share", [0.05, 0.3, 0.7])
def test_a_partial_dropout_loses_its_share_of_samples_and_nothing_else(clean, share):
    lift, truths = _run({"lift_sensor_dropout": share})
    clean_lift, clean_truths = clean
    kept = lift[1] == clean_lift[1]
    assert np.all(lift[1][~kept] == 0.0)  # a sample is either the clean reading or lost
    open_ = clean_lift[1] > 1e-3  # where a lost sample shows (the seated valve reads 0 anyway)
    lost = ~kept[open_]
    n = int(open_.sum())
    assert n > 500
    sigma = np.sqrt(n * share * (1.0 - share))
    assert abs(int(lost.sum()) - share * n) < 5.0 * sigma, (int(lost.sum()), n)
    assert np.array_equal(lift[0], clean_lift[0]) and np.array_equal(lift[2], clean_lift[2])
    assert _truth_lifts(truths) == _truth_lifts(clean_truths)


def test_which_samples_drop_out_does_not_depend_on_the_frame_size():
    reference, _ = _run({"lift_sensor_dropout": 0.3})
    for frame_ticks in (1, 25, 333):
        other, _ = _run({"lift_sensor_dropout": 0.3}, frame_ticks=frame_ticks)
        assert all(a.tobytes() == b.tobytes() for a, b in zip(reference, other)), frame_ticks


@pytest.mark.parametrize("offset_mm", [1.0, -0.5])
def test_a_sensor_offset_shifts_the_readings_and_not_the_valve(offset_mm):
    lift, truths = _run({"lift_sensor_offset_m": offset_mm * 1e-3}, noise=False)
    clean_lift, clean_truths = _run(noise=False)
    # noise off: the reading is the physics quantised, so an offset moves it by the offset,
    # give or take the quantisation of each side (half a quantum each)
    assert np.max(np.abs(lift[1] - clean_lift[1] - offset_mm * 1e-3)) <= LIFT_QUANTUM_M + 1e-12
    assert np.array_equal(lift[0], clean_lift[0]) and np.array_equal(lift[2], clean_lift[2])
    assert _truth_lifts(truths) == _truth_lifts(clean_truths)


# -- in closed loop ---------------------------------------------------------------------


def _closed_loop(disturbances: str, cycles: int = 110):
    text = closed_loop_9mm("sensor-fault", cycles=cycles, extra=disturbances)
    return run_inproc(parse_scenario(text, "<sensor-fault>")).cycles


def test_in_closed_loop_a_sensor_dropout_is_reported_invalid_and_cpu1_holds_its_lag():
    cycles = _closed_loop("""
[[disturbance]]
quantity = "lift_sensor_dropout"
value = 1.0
at_cycle = 80
[[disturbance]]
quantity = "lift_sensor_dropout"
value = 0.0
at_cycle = 90
""")
    valid, lag, true_lift = cycles["valid"], cycles["lag_ms"], cycles["true_lift_mm"]
    assert not valid[80:90].any() and valid[70:80].all() and valid[90:].all()
    # nothing measured, nothing to correct: the command of the first blind event stands
    assert np.all(lag[81:91] == lag[81])
    assert cycles["closed_loop"][60:].all()
    assert np.all(np.abs(true_lift[70:] - 9.0) < 0.5)


def test_in_closed_loop_a_sensor_offset_moves_the_valve_by_the_offset():
    cycles = _closed_loop("""
[[disturbance]]
quantity = "lift_sensor_offset_mm"
value = 1.0
at_cycle = 80
""", cycles=200)
    measured, true_lift = cycles["lift_mm"], cycles["true_lift_mm"]
    assert cycles["valid"][60:].all()
    # every event: the reading is the valve's peak plus the offset (noise and quantum apart)
    assert np.all(np.abs(measured[60:80] - true_lift[60:80]) < 0.02)
    assert np.all(np.abs(measured[80:] - true_lift[80:] - 1.0) < 0.02)
    # the loop holds the reading at 9 mm (after re-identifying on the biased trace), so the
    # valve itself settles 1 mm short of it
    assert np.mean(true_lift[65:80]) == pytest.approx(9.0, abs=0.1)
    assert np.mean(measured[160:]) == pytest.approx(9.0, abs=0.1)
    assert np.mean(true_lift[160:]) == pytest.approx(8.0, abs=0.1)


@pytest.mark.skipif(numba.config.DISABLE_JIT, reason="the kernels run interpreted (NUMBA_DISABLE_JIT): nothing compiles")
def test_whole_number_fault_values_compile_no_plant_kernel_again(clean):
    """A quantity injected as a whole number (an ``int`` through the Python API) is taken as the
    float it stands for: a kernel compiled again mid-run for a new argument type would stall a
    realtime plant for a second."""
    from services.plant_bench import channels, physics

    kernels = (channels.fill_stretch, channels.read_sensors, physics.advance)
    before = [set(kernel.signatures) for kernel in kernels]
    offset, _ = _run({"lift_sensor_offset_m": 0})
    supply, _ = _run({"supply_pressure_pa": 600_000})
    idle = PlantCore(PlantConfig(seed=5))  # no event yet: the supply sensor reads the quantity itself
    idle.apply_injection(Injection(header=Header(sender="test"), quantity="supply_pressure_pa", value=600_000))
    idle.step(CYCLE_TICKS + 10)
    frame, _ = idle.step(CYCLE_TICKS)
    assert [set(kernel.signatures) for kernel in kernels] == before
    assert abs(float(np.mean(frame.supply_pa)) - 600_000) < 100  # 1 kPa noise, 2 500 samples
    reference, _ = clean
    assert all(np.array_equal(a, b) for a, b in zip(offset, reference))  # an offset of 0 changes nothing
    assert not all(np.array_equal(a, b) for a, b in zip(supply, reference))  # the injection did take effect
