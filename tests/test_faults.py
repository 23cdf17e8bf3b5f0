"""Process faults in realtime (issue: reliability): kill -9 one service, the others go on,
the plant's watchdog shuts the valve, and the restarted service brings the loop back to
closed-loop accuracy within a bounded number of cycles.
"""

from __future__ import annotations

import math
import signal
from pathlib import Path

import pytest

import numpy as np

from common.messages import EventCommand, EventEstimates, Header, SolenoidSchedule
from services.plant_bench.core import PlantConfig, PlantCore
from valvebench.operator import collect_events, gather_status, open_operator
from valvebench.zenoh_run import start_bench

RECOVERY_BOUND_CYCLES = 30
"""Cycles from the restarted service's first event to five in a row within 0.5 mm."""


def _within(est: EventEstimates, cmd: EventCommand | None) -> bool:
    return (est.valid and cmd is not None and cmd.closed_loop and math.isfinite(cmd.ref_lift_m)
            and abs(est.lift_m - cmd.ref_lift_m) <= 0.5e-3)


def cycles_to_recover(events) -> int | None:
    """Events from the restarted service's first answer (the first event the bench
    scheduled again) until five in a row within 0.5 mm."""
    first = next((k for k, (_, cmd) in enumerate(events) if cmd is not None), None)
    if first is None:
        return None
    for k in range(first, len(events) - 4):
        if all(_within(*events[k + j]) for j in range(5)):
            return k - first + 1
    return None


@pytest.mark.parametrize("victim", ["cpu2", "cpu1", "plant"])
def test_kill_9_one_service_the_others_survive_and_the_restart_recovers(victim: str, tmp_path: Path) -> None:
    bench = start_bench(["--scenario", "paper-cl-5000"], f"kill{victim}", "realtime", 25, log_dir=str(tmp_path))
    bus = open_operator(f"kill{victim}", bench.endpoints)
    try:
        before = collect_events(bus, 9.0)  # start-up, identification (60 cycles at 5000 r/min), closed loop
        assert sum(_within(*e) for e in before[-20:]) >= 18, [(e.cycle, e.valid, e.lift_m, c and c.closed_loop) for e, c in before[-5:]]
        bench.processes[victim].send_signal(signal.SIGKILL)
        bench.processes[victim].wait(timeout=10)
        bus.subscribe("frame")
        lifts: list[float] = []
        during = collect_events(bus, 1.5, lifts)
        others = [n for n in bench.processes if n != victim]
        assert not [n for n in others if bench.processes[n].poll() is not None], "a survivor died"
        status = gather_status(bus, 1.5)
        assert victim not in status["alive"] and set(others) <= set(status["alive"])
        if victim in ("cpu2", "cpu1"):
            # no new edges: after at most the event already scheduled the valve stays shut
            assert len(lifts) > 500 and max(lifts[-500:]) < 0.1e-3
        if victim == "cpu1":
            # CPU2 goes on reporting every cycle (as incomplete: nothing was scheduled)
            assert during and not during[-1][0].valid
        bench.restart(victim)
        after = collect_events(bus, 8.0)
        recovered = cycles_to_recover(after)
        assert recovered is not None and recovered <= RECOVERY_BOUND_CYCLES, (recovered, len(after))
        print(f"\n{victim}: closed-loop accuracy back {recovered} cycles after the restart's first event")
    finally:
        bus.close()
        bench.stop()


def test_the_plant_watchdog_switches_off_a_solenoid_left_on_and_the_valve_closes() -> None:
    plant = PlantCore(PlantConfig(noise=False))
    # solenoid 1 on, solenoid 2 never: the air stays on and the valve stays open
    plant.apply_schedule(SolenoidSchedule(header=Header(), cycle=0, edge_tick=np.array([10], dtype=np.int64),
                                          channel=np.array([1], dtype=np.int8), level=np.array([1], dtype=np.int8),
                                          horizon_tick=2500))
    frame, _ = plant.step(500)
    assert frame.lift_m.max() > 5e-3
    assert plant.watchdog_off() is True
    assert plant.watchdog_trips == 1
    frame, truths = plant.step(1500)
    assert frame.lift_m[-1] == 0.0 and truths and truths[0].seat_s < 0.1
    assert plant.watchdog_off() is False  # nothing left to switch off: not counted again
    assert plant.watchdog_trips == 1
