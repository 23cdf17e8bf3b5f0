"""The in-process bench (valvebench/runner.py): determinism, frame-size independence,
closed-loop steps, and the lockstep rule with fakes that fail on purpose."""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys
from pathlib import Path

import numba
import numpy as np
import pytest

from common.scenario import load_scenario, parse_scenario
from valvebench.runner import CYCLE_COLUMNS, CycleLog, LockstepError, build_cores, run_cores, run_inproc

STEPS_TOML = """
name = "steps-short"
seed = 1
rpm = 1200
oil_temp_c = 40
cycles = 200

[identification]
cycles = 60
lag_ms = 5.0

[control]
mode = "closed"

[[reference]]
cycle = 60
lift_mm = 9.0

[[reference]]
cycle = 120
lift_mm = 7.0
"""

SCENARIO = parse_scenario(STEPS_TOML, "<test_runner>")


@pytest.fixture(scope="module")
def runs():
    """The scenario run four ways: twice alike, with small frames, with another seed."""
    return {
        "a": run_inproc(SCENARIO, frame_ticks=2500),
        "b": run_inproc(SCENARIO, frame_ticks=2500),
        "small_frames": run_inproc(SCENARIO, frame_ticks=25),
        "seed2": run_inproc(SCENARIO.with_overrides(seed=2), frame_ticks=2500),
    }


def _assert_identical(x: dict[str, np.ndarray], y: dict[str, np.ndarray]) -> None:
    """Every column equal bit for bit (NaN equal to NaN of the same bits)."""
    assert set(x) == set(y) == set(CYCLE_COLUMNS)
    for name in CYCLE_COLUMNS:
        assert x[name].dtype == y[name].dtype, name
        assert x[name].tobytes() == y[name].tobytes(), name


def test_columns_cover_every_cycle(runs):
    cycles = runs["a"].cycles
    assert cycles["cycle"].tolist() == list(range(200))
    assert np.all(cycles["valid"])
    assert np.all(np.isfinite(cycles["lift_mm"])) and np.all(np.isfinite(cycles["true_lift_mm"]))
    assert runs["a"].deadline_misses == 0 and runs["a"].interlock_trips == 0 and runs["a"].rejected == 0
    assert runs["a"].sim_s == pytest.approx(200 * 0.1, rel=0.02)


def test_same_seed_same_columns(runs):
    _assert_identical(runs["a"].cycles, runs["b"].cycles)


def test_frame_size_does_not_change_the_results(runs):
    _assert_identical(runs["a"].cycles, runs["small_frames"].cycles)


def test_another_seed_gives_other_lifts(runs):
    a, c = runs["a"].cycles, runs["seed2"].cycles
    assert not np.array_equal(a["lift_mm"], c["lift_mm"])
    assert not np.array_equal(a["true_lift_mm"], c["true_lift_mm"])
    assert not np.array_equal(a["delta1_true_ms"], c["delta1_true_ms"])


def test_mode_switch_after_identification(runs):
    cycles = runs["a"].cycles
    closed = cycles["closed_loop"]
    assert not closed[:60].any()
    assert closed[60:].all()
    np.testing.assert_allclose(cycles["lag_ms"][:60], 5.0, atol=1e-9)
    assert cycles["zeta_o_hat"][59] < 1.25 and cycles["zeta_c_hat"][59] < 1.45


def test_closed_loop_follows_the_reference_steps(runs):
    cycles = runs["a"].cycles
    lift, ref = cycles["lift_mm"], cycles["ref_mm"]
    np.testing.assert_allclose(ref[60:120], 9.0, rtol=1e-12)
    np.testing.assert_allclose(ref[120:], 7.0, rtol=1e-12)
    # 9.0 mm is entered from open loop at 5 ms; 7.0 mm is a step down
    assert np.any(np.abs(lift[120:122] - 7.0) < 0.5)
    assert np.max(np.abs(lift[122:] - 7.0)) < 1.3
    assert np.max(np.abs(lift[62:120] - 9.0)) < 0.5
    # the true lift (not just the sensor) follows as well
    assert np.max(np.abs(cycles["true_lift_mm"][122:] - 7.0)) < 1.3


def test_what_is_heard_of_the_cycle_after_the_last_is_not_the_runs(runs):
    """Over Zenoh the runner may hear the next cycle's estimates, truth and a late schedule before
    the bench stops (a lockstep run once reported 0.1 s more than in process); `CycleLog.upto`
    keeps the run's own cycles, so the simulated time and the counts are those of the run."""
    import copy

    log = CycleLog()
    run_cores(build_cores(SCENARIO, SCENARIO.seed), log, SCENARIO.cycles, 2500)
    n = SCENARIO.cycles
    assert max(log.estimates) == n - 1
    heard = copy.deepcopy(log)
    last = heard.estimates[n - 1]
    heard.estimates[n] = dataclasses.replace(last, cycle=n, header=dataclasses.replace(
        last.header, sample_t_ns=last.header.sample_t_ns + 100_000_000))
    heard.schedules[n] = dataclasses.replace(heard.schedules[n - 1], cycle=n, late=True)
    heard.truths[n] = dataclasses.replace(heard.truths[n - 1], cycle=n, late_edges=3, interlock_trips=2)
    assert heard.sim_s() > log.sim_s() and heard.counts() != log.counts()  # what the log alone would say
    ran = heard.upto(n)
    assert ran.sim_s() == log.sim_s() == runs["a"].sim_s
    assert ran.counts() == log.counts()
    _assert_identical(ran.columns(n), log.columns(n))


def test_builtin_steps_scenario_shortened_runs_and_closes_the_loop():
    scenario = load_scenario("paper-steps-1200").with_overrides(cycles=90)
    result = run_inproc(scenario)
    cycles = result.cycles
    assert len(cycles["cycle"]) == 90
    assert cycles["closed_loop"][60:].all()
    assert np.max(np.abs(cycles["lift_mm"][62:] - 9.3)) < 0.5


# -- fakes that fail on purpose ---------------------------------------------------------------


def _fresh_cores():
    return build_cores(SCENARIO, seed=1)


def test_lockstep_error_when_cpu2_never_grants_a_horizon():
    cores = _fresh_cores()
    real = cores.cpu2.on_command

    def no_horizon(cmd):
        return dataclasses.replace(real(cmd), horizon_deg=0.0)

    cores.cpu2.on_command = no_horizon
    with pytest.raises(LockstepError):
        run_cores(cores, CycleLog(), 5, 2500)
    assert cores.plant.tick == 0  # the plant never ran past the horizon


def test_lockstep_error_when_cpu2_never_reports():
    cores = _fresh_cores()
    cores.cpu2.on_frame = lambda frame: []  # swallows every frame
    with pytest.raises(LockstepError):
        run_cores(cores, CycleLog(), 5, 300)
    # the plant stopped exactly at the horizon granted for cycle 0: 120° before cycle 1's 0°,
    # the first tick at or past 600° at 1200 r/min (0.288° a tick)
    assert cores.plant.tick == math.ceil(600.0 / (1200 * 6 * 40e-6))


def test_lockstep_holds_the_plant_at_the_horizon_with_any_frame_size():
    for frame_ticks in (7, 2500, 10**6):
        cores = _fresh_cores()
        log = CycleLog()
        run_cores(cores, log, 3, frame_ticks)
        assert sorted(log.estimates) == [0, 1, 2]
        assert sorted(log.commands) == [0, 1, 2]
        assert cores.plant.late_edges == 0


WARM_UP_CHECK = """
import sys
import numba
from numba.core.registry import CPUDispatcher
import valvebench.service_preload  # noqa: F401 - the three services' warm-ups, as their fork server runs them
from common.scenario import parse_scenario
from valvebench.runner import run_inproc

def kernels():
    return {f"{name}.{attr}": len(value.signatures) for name, module in list(sys.modules.items())
            if name.split(".")[0] in ("services", "common") and module is not None
            for attr, value in list(vars(module).items()) if isinstance(value, CPUDispatcher)}

before = kernels()
scenario = parse_scenario('name = "w"\\nrpm = 5000\\ncycles = 12\\n[identification]\\ncycles = 4\\n'
                          '[[reference]]\\ncycle = 4\\nlift_mm = 8.0\\n', "<w>")
run_inproc(scenario, frame_ticks=30)
after = kernels()
print(sorted(name for name, n in after.items() if n != before.get(name, 0)))
"""


@pytest.mark.skipif(numba.config.DISABLE_JIT, reason="the kernels run interpreted (NUMBA_DISABLE_JIT): nothing loads")
def test_the_services_warm_ups_load_every_kernel_their_events_call():
    # a kernel first loaded at a bench's first event takes milliseconds there (6-7 ms for CPU2's delay
    # detection, over its 2 ms frame budget): each service's warm-up must load every one its loop calls.
    # A fresh process, where no other test has called them.
    done = subprocess.run([sys.executable, "-c", WARM_UP_CHECK], capture_output=True, text=True, timeout=300,
                          cwd=Path(__file__).resolve().parents[1])
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[]", f"loaded only at the first events: {done.stdout.strip()}"
