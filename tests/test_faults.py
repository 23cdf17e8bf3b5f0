"""Process faults in realtime (issue: reliability): kill -9 one service, the others go on,
the plant's watchdog shuts the valve, and the restarted service brings the loop back to
closed-loop accuracy within a bounded number of cycles.
"""

from __future__ import annotations

import math
import signal
import time
from pathlib import Path

import pytest


from common.messages import EventCommand, EventEstimates, Header, SolenoidSchedule
from services.plant_bench.core import PlantConfig, PlantCore
from valvebench.operator import collect_events, deadline_misses, gather_status, open_operator
from valvebench.zenoh_run import start_bench

from helpers import wait_until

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
        # start-up, identification (60 cycles at 5000 r/min), closed loop: however long a loaded machine takes
        assert wait_until(lambda: any(_within(*e) for e in collect_events(bus, 1.0)), 90)
        before = collect_events(bus, 3.0)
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
        # the restarted process takes ~0.7 s to answer on a quiet machine, much longer on a loaded
        # one: listen until it has recovered (the bound is on events, not on time) or for a minute
        by_cycle: dict[int, tuple] = {}
        deadline = time.monotonic() + 60.0
        while True:
            for est, cmd in collect_events(bus, 4.0):
                by_cycle[est.cycle] = (est, cmd if cmd is not None else by_cycle.get(est.cycle, (None, None))[1])
            after = [by_cycle[c] for c in sorted(by_cycle)]
            recovered = cycles_to_recover(after)
            if recovered is not None or time.monotonic() > deadline:
                break
        if victim == "cpu2":
            # the new CPU2 identifies ζ̂ from scratch; CPU1 holds its last good estimates meanwhile
            # (degraded mode) and so never falls back to open loop
            assert any(not (est.zeta_open_converged and est.zeta_close_converged) for est, _ in after), \
                "the restarted CPU2 never reported an unconverged estimate"
            commands = [cmd for _, cmd in after if cmd is not None]
            assert commands and all(cmd.closed_loop for cmd in commands), \
                [(cmd.cycle, cmd.closed_loop) for cmd in commands if not cmd.closed_loop][:5]
        assert recovered is not None and recovered <= RECOVERY_BOUND_CYCLES, (recovered, len(after))
        print(f"\n{victim}: closed-loop accuracy back {recovered} cycles after the restart's first event")
    finally:
        bus.close()
        bench.stop()


def test_a_stall_of_the_whole_bench_is_slipped_and_a_stall_of_the_controllers_alone_is_missed(tmp_path: Path) -> None:
    """What the one shared core relies on: when the host stops the plant with the controllers,
    simulated time waits for them (an overrun, no miss); the controllers stopped alone while
    the plant runs on miss. Stalls made with SIGSTOP, 200 ms (eight cycles at 5000 r/min)."""
    bench = start_bench(["--scenario", "paper-cl-5000"], "stall", "realtime", 25, log_dir=str(tmp_path))
    bus = open_operator("stall", bench.endpoints)

    def stall(names: list[str], seconds: float = 0.2) -> None:
        for name in names:  # the plant first, so no simulated time passes without the controllers
            bench.processes[name].send_signal(signal.SIGSTOP)
        time.sleep(seconds)
        for name in reversed(names):
            bench.processes[name].send_signal(signal.SIGCONT)
        time.sleep(1.0)

    def figures() -> tuple[int, int, float]:
        status = gather_status(bus, 1.5)
        plant = status["stats"]["plant"]
        return sum(deadline_misses(status)), plant["counters"].get("overruns", 0), plant["values"].get("slipped_ms", 0.0)

    try:
        assert wait_until(lambda: bool(collect_events(bus, 1.0)), 90)  # up and scheduling
        misses0, overruns0, slipped0 = figures()
        stall(["plant", "cpu2", "cpu1"])
        misses1, overruns1, slipped1 = figures()
        assert misses1 == misses0
        assert overruns1 > overruns0 and slipped1 - slipped0 >= 150.0
        stall(["cpu2", "cpu1"])
        misses2, _, _ = figures()
        assert misses2 - misses1 >= 3  # the plant ran on (and slips a little after: CPU2's backlog comes first)
    finally:
        for process in bench.processes.values():
            if process.poll() is None:
                process.send_signal(signal.SIGCONT)
        bus.close()
        bench.stop()


def test_the_plant_watchdog_switches_off_a_solenoid_left_on_and_the_valve_closes() -> None:
    plant = PlantCore(PlantConfig(noise=False))
    # solenoid 1 on, solenoid 2 never: the air stays on and the valve stays open
    plant.apply_schedule(SolenoidSchedule(header=Header(), cycle=0, active=True, sol1_on_deg=10 * 0.288,
                                          lag_ticks=2500, sol1_off_deg=1e9, hold_ticks=100, horizon_deg=600.0))
    frame, _ = plant.step(500)
    assert frame.lift_m.max() > 5e-3
    assert plant.watchdog_off() is True
    assert plant.watchdog_trips == 1
    frame, truths = plant.step(1500)
    assert frame.lift_m[-1] == 0.0 and truths and truths[0].seat_s < 0.1
    assert plant.watchdog_off() is False  # nothing left to switch off: not counted again
    assert plant.watchdog_trips == 1


class _StallingClock:
    """Simulated wall time: sleeping jumps to the due time; one frame is stalled ``stall_ns``."""

    def __init__(self, stall_at_call: int, stall_ns: int) -> None:
        self.t = 10**9
        self.calls = 0
        self.stall_at_call, self.stall_ns = stall_at_call, stall_ns

    def now_ns(self) -> int:
        return self.t

    def wall_ns(self) -> int:
        return self.t

    def sleep_until(self, t_ns: int) -> None:
        self.calls += 1
        self.t = max(self.t, t_ns) + (self.stall_ns if self.calls == self.stall_at_call else 0)


@pytest.mark.parametrize(("rpm", "frame_ticks", "expected_ticks"), [
    (1200.0, None, 125),  # 36° of crank: 5 ms
    (5000.0, None, 30),  # 1.2 ms
    (600.0, None, 125),  # 10 ms of crank, held to 5 ms
    (7000.0, None, 25),  # 0.86 ms, held to 1 ms
    (1200.0, 25, 25),  # a frame size given wins
])
def test_a_realtime_plant_publishes_frames_of_a_crank_angle(rpm: float, frame_ticks: int | None,
                                                            expected_ticks: int) -> None:
    """A realtime frame spans 36° of crank at the engine's speed (within 1-5 ms) unless a size is given."""
    import threading

    from common.bus import LocalNetwork
    from services.plant_bench import shell

    network = LocalNetwork()
    bus, listener = network.bus("t", "plant"), network.bus("t", "cpu2")
    listener.subscribe("frame")
    listener.subscribe("stats")
    settings = shell.PlantShellSettings(mode="realtime", frame_ticks=frame_ticks, participants=(), max_cycles=2)
    shell.run(bus, _StallingClock(stall_at_call=-1, stall_ns=0), PlantCore(PlantConfig(rpm=rpm)), settings,
              threading.Event())
    frames, stats = [], []
    while not listener.inbox.empty():
        topic, msg = listener.inbox.get_nowait()
        (frames if topic == "frame" else stats).append(msg)
    assert len(frames) > 10 and {f.n_ticks for f in frames} == {expected_ticks}
    assert stats[-1]["values"]["frame_ms"] == pytest.approx(expected_ticks * 0.04)


@pytest.mark.parametrize("stall_ms", [0.6, 2, 50])
def test_a_stalled_realtime_plant_slips_rather_than_bursting_frames(stall_ms: float, caplog) -> None:
    """Up to max_catch_up_s the plant catches up; a longer stall is an overrun and time slips."""
    import threading

    from common.bus import LocalNetwork
    from services.plant_bench import shell

    network = LocalNetwork()
    bus, listener = network.bus("t", "plant"), network.bus("t", "operator")
    listener.subscribe("stats")
    clock = _StallingClock(stall_at_call=30, stall_ns=int(stall_ms * 10**6))
    settings = shell.PlantShellSettings(mode="realtime", participants=(), max_cycles=3, stats_period_s=3600.0)
    plant = PlantCore(PlantConfig(rpm=5000.0))
    shell.run(bus, clock, plant, settings, threading.Event())
    last = None
    while not listener.inbox.empty():
        last = listener.inbox.get_nowait()[1]
    wall_s = (clock.t - 10**9) * 1e-9
    sim_s = plant.tick * 40e-6
    if stall_ms < settings.max_catch_up_s * 1e3:
        assert "overruns" not in last["counters"] and wall_s == pytest.approx(sim_s, abs=1e-3)
    else:
        assert last["counters"]["overruns"] == 1
        assert last["values"]["slipped_ms"] == pytest.approx(stall_ms, abs=1.0)
        overruns = [r.getMessage() for r in caplog.records if r.getMessage().startswith("overrun")]
        assert len(overruns) == 1 and "stalled 1 time(s)" in overruns[0] and f"longest {stall_ms:.1f} ms" in overruns[0]
        assert wall_s == pytest.approx(sim_s + stall_ms * 1e-3, abs=1e-3)
    assert last["latency"]["frame_lateness"]["max_ms"] == pytest.approx(stall_ms, abs=1.0)
