"""In-process transport: the three service cores wired in one process.

The cores exchange the very message objects that the Zenoh services carry;
only the middleware is missing. The loop is the lockstep rule of the bench:
the plant never simulates a tick whose crank angle is at or past the horizon CPU2
has granted (the earliest angle at which the next event may begin), so each engine
cycle costs one round trip plant → CPU2 → CPU1 → CPU2 → plant, whatever the frame
size and however the engine speed changes.
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from common.messages import EventCommand, EventEstimates, GroundTruth, SolenoidSchedule
from common.params import ActuatorParams
from common.scenario import Scenario
from services.cpu1_event.configure import cpu1_from_scenario
from services.cpu1_event.core import Cpu1Core
from services.cpu2_fast.configure import cpu2_from_scenario
from services.cpu2_fast.core import Cpu2Core
from services.plant_bench.configure import plant_from_scenario
from services.plant_bench.core import PlantCore
from valvebench.rerun_adapter import NULL_TRACER, Tracer, load_kernels

INPROC_FRAME_TICKS = 2500
"""Default frame size in process: 100 ms, one or two frames per engine cycle."""

CYCLE_COLUMNS = (
    "group", "cycle", "closed_loop", "ref_mm", "lift_mm", "true_lift_mm", "area_mm_ms", "true_area_mm_ms",
    "lag_ms", "lag_ff_ms", "lag_p_ms", "lag_i_ms", "error_mm", "zeta_o_hat", "zeta_c_hat", "zeta_o_converged",
    "zeta_c_converged", "zeta_o_true", "zeta_c_true", "delta1_hat_ms", "delta2_hat_ms", "delta1_true_ms",
    "delta2_true_ms", "delta1_off_hat_ms", "delta1_off_true_ms", "oil_temp_c", "supply_kpa", "open_deg",
    "close_deg", "ref_open_deg", "ref_close_deg", "timing_saturated", "sol1_on_deg", "sol1_off_deg", "valid",
    "seat_speed_m_s", "rpm", "law_error", "estimator_error",
)
"""Per-cycle columns a run produces (units in the names)."""


@dataclass
class BenchCores:
    """The three cores of one bench, configured from a scenario."""

    plant: PlantCore
    cpu2: Cpu2Core
    cpu1: Cpu1Core


def build_cores(scenario: Scenario, seed: int) -> BenchCores:
    """Configure plant, CPU2 and CPU1 from ``scenario`` with ``seed``."""
    nominal = ActuatorParams().nominal()
    return BenchCores(plant_from_scenario(scenario, seed), cpu2_from_scenario(scenario, nominal),
                      cpu1_from_scenario(scenario, nominal))


@dataclass
class CycleLog:
    """Collects commands, estimates and truth by cycle and joins them into columns."""

    group: int = 0
    commands: dict[int, EventCommand] = field(default_factory=dict)
    estimates: dict[int, EventEstimates] = field(default_factory=dict)
    truths: dict[int, GroundTruth] = field(default_factory=dict)
    schedules: dict[int, SolenoidSchedule] = field(default_factory=dict)

    def counts(self) -> tuple[int, int, int]:
        """(deadline misses, interlock trips, refused commands) of the run, from its messages alone,
        so that every transport counts them the same way: commands CPU2 refused as late plus
        schedules the plant dropped as late; the plant's trips; commands CPU2 refused as senseless."""
        last = self.truths[max(self.truths)] if self.truths else None
        late = sum(schedule.late for schedule in self.schedules.values())
        refused = sum(not schedule.active and not schedule.late for schedule in self.schedules.values())
        return (late + (last.late_edges if last else 0), last.interlock_trips if last else 0, refused)

    def upto(self, n_cycles: int) -> "CycleLog":
        """Cycles 0 … ``n_cycles`` − 1 of this log: over Zenoh the runner can hear of the cycle after
        the run's last (its estimates, truth or schedule) before the bench stops, which is not the run's."""

        def kept(by_cycle: dict) -> dict:
            return {c: m for c, m in by_cycle.items() if c < n_cycles}

        return CycleLog(self.group, kept(self.commands), kept(self.estimates), kept(self.truths), kept(self.schedules))

    def sim_s(self) -> float:
        """Simulated time at which the last event was reported (transport-independent)."""
        if not self.estimates:
            return 0.0
        return self.estimates[max(self.estimates)].header.sample_t_ns * 1e-9

    def columns(self, n_cycles: int) -> dict[str, np.ndarray]:
        """Per-cycle columns for cycles 0 … n_cycles − 1 (NaN where nothing was seen)."""
        rows = [self._row(c) for c in range(n_cycles)]
        return {name: np.array([r[name] for r in rows]) for name in CYCLE_COLUMNS}

    def _row(self, c: int) -> dict[str, float]:
        nan = math.nan
        cmd, est, tru = self.commands.get(c), self.estimates.get(c), self.truths.get(c)
        return {
            "group": self.group,
            "cycle": c,
            "closed_loop": bool(cmd.closed_loop) if cmd else False,
            "ref_mm": cmd.ref_lift_m * 1e3 if cmd else nan,
            "lift_mm": est.lift_m * 1e3 if est else nan,
            "true_lift_mm": tru.lift_m * 1e3 if tru else nan,
            "area_mm_ms": est.area_m_s * 1e6 if est else nan,
            "true_area_mm_ms": tru.area_m_s * 1e6 if tru else nan,
            "lag_ms": cmd.lag_s * 1e3 if cmd else nan,
            "lag_ff_ms": cmd.lag_ff_s * 1e3 if cmd else nan,
            "lag_p_ms": cmd.lag_p_s * 1e3 if cmd else nan,
            "lag_i_ms": cmd.lag_i_s * 1e3 if cmd else nan,
            "error_mm": (cmd.ref_lift_m - est.lift_m) * 1e3 if cmd and est else nan,
            "zeta_o_hat": est.zeta_open_hat if est else nan,
            "zeta_c_hat": est.zeta_close_hat if est else nan,
            "zeta_o_converged": bool(est.zeta_open_converged) if est else False,
            "zeta_c_converged": bool(est.zeta_close_converged) if est else False,
            "zeta_o_true": tru.zeta_open if tru else nan,
            "zeta_c_true": tru.zeta_close if tru else nan,
            "delta1_hat_ms": est.delta1_hat_s * 1e3 if est else nan,
            "delta2_hat_ms": est.delta2_hat_s * 1e3 if est else nan,
            "delta1_true_ms": tru.delta1_s * 1e3 if tru else nan,
            "delta2_true_ms": tru.delta2_s * 1e3 if tru else nan,
            "delta1_off_hat_ms": est.delta1_off_hat_s * 1e3 if est else nan,
            "delta1_off_true_ms": tru.delta1_off_s * 1e3 if tru else nan,
            "oil_temp_c": tru.oil_temp_c if tru else nan,
            "supply_kpa": tru.supply_pa / 1e3 if tru else nan,
            "open_deg": est.open_deg if est else nan,
            "close_deg": est.close_deg if est else nan,
            "ref_open_deg": cmd.ref_open_deg if cmd else nan,
            "ref_close_deg": cmd.ref_close_deg if cmd else nan,
            "timing_saturated": bool(cmd.timing_saturated) if cmd else False,
            "sol1_on_deg": cmd.sol1_on_deg if cmd else nan,
            "sol1_off_deg": cmd.sol1_off_deg if cmd else nan,
            "valid": bool(est.valid) if est else False,
            "seat_speed_m_s": tru.seat_speed_m_s if tru else nan,
            "rpm": tru.rpm if tru else nan,
            "law_error": bool(cmd.law_error) if cmd else False,
            "estimator_error": bool(est.estimator_error) if est else False,
        }


@dataclass
class RunResult:
    """What a batch run produced."""

    cycles: dict[str, np.ndarray]
    sim_s: float
    wall_s: float
    deadline_misses: int = 0
    interlock_trips: int = 0
    rejected: int = 0

    @property
    def rtf(self) -> float:
        """Real-time factor: simulated seconds per wall second."""
        return self.sim_s / self.wall_s if self.wall_s > 0 else math.inf

    def run_info(self) -> dict[str, float | int]:
        """What the run measured, in the report's terms (``valvebench.report.compute_report``)."""
        return {"sim_s": self.sim_s, "wall_s": self.wall_s, "rtf": self.rtf, "deadline_misses": self.deadline_misses,
                "interlock_trips": self.interlock_trips, "rejected_messages": self.rejected}


class LockstepError(RuntimeError):
    """The plant reached its horizon and no controller moved it."""


def group_count(scenario: Scenario) -> int:
    """Groups of a run of ``scenario``: ``statistics.groups``, or 1."""
    return scenario.statistics.groups if scenario.statistics is not None else 1


@dataclass
class GroupResult:
    """What one group of a batch run produced (`run_group`)."""

    cycles: dict[str, np.ndarray]
    sim_s: float
    deadline_misses: int
    interlock_trips: int
    rejected: int


def run_group(scenario: Scenario, group: int, frame_ticks: int | None = None,
              progress: Callable[[int], None] | None = None, tracer: Tracer = NULL_TRACER,
              log: CycleLog | None = None) -> GroupResult:
    """Run group ``group`` of ``scenario`` alone: the cores seeded ``scenario.seed + group``.

    A group depends on nothing but the scenario and its index, so groups may run in any
    order, in any process; `merge_groups` joins them into the run `run_inproc` makes.
    ``progress(done)`` is called with the cycles reported so far; ``log``, if given,
    is the `CycleLog` the group fills (a caller that reads it midway passes its own).
    """
    seed = scenario.seed + group
    cores = build_cores(scenario, seed)
    log = log if log is not None else CycleLog(group=group)
    tracer.begin_run(f"group {group}, seed {seed}")
    run_cores(cores, log, scenario.cycles, frame_ticks or INPROC_FRAME_TICKS, progress, tracer)
    ran = log.upto(scenario.cycles)
    return GroupResult(ran.columns(scenario.cycles), ran.sim_s(), *ran.counts())


def merge_groups(groups: list[GroupResult], wall_s: float) -> RunResult:
    """The run of groups 0, 1, … (in that order): columns concatenated, times and counts summed."""
    merged = merge_columns([g.cycles for g in groups])
    sim_s = 0.0
    for g in groups:
        sim_s += g.sim_s
    return RunResult(merged, sim_s, wall_s, sum(g.deadline_misses for g in groups),
                     sum(g.interlock_trips for g in groups), sum(g.rejected for g in groups))
def merge_columns(columns: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """The per-cycle columns of several groups, one after the other."""
    return {k: np.concatenate([c[k] for c in columns]) for k in CYCLE_COLUMNS}


CHECKPOINT_EVERY_S = 1.0
"""Wall seconds between two checkpoints of a run. (Every 100 cycles, the main job spent a tenth
of its run building and writing 25 checkpoint reports; a run killed midway still leaves one
at most a second old.)"""
FIRST_CHECKPOINT_CYCLES = 100
"""The first checkpoint comes at this many cycles of a group at the latest, however fast the run."""


class Checkpoints:
    """Hands ``write(columns, sim_s)`` everything a run has done so far: at the latest after
    `FIRST_CHECKPOINT_CYCLES`, then every ``every_s`` seconds of wall time, so that a run killed
    midway leaves a report (both transports use it).

    Call `cycle_done` as cycles are reported and `group_done` at the end of each group.
    """

    def __init__(self, write: Callable[[dict[str, np.ndarray], float], None] | None,
                 every_s: float = CHECKPOINT_EVERY_S) -> None:
        self.write = write
        self.every_s = every_s
        self.columns: list[dict[str, np.ndarray]] = []
        self.sim_s = 0.0
        self._due = time.monotonic() + every_s
        self._written = False

    def cycle_done(self, log: CycleLog, done: int, n_cycles: int) -> None:
        """``done`` cycles of the group ``log`` collects (``n_cycles`` in all) are reported."""
        if self.write is None or done >= n_cycles:
            return
        first = not self._written and done >= FIRST_CHECKPOINT_CYCLES
        if first or time.monotonic() >= self._due:
            self.write(merge_columns([*self.columns, log.columns(done)]), self.sim_s + log.upto(done).sim_s())
            self._written = True
            self._due = time.monotonic() + self.every_s

    def group_done(self, columns: dict[str, np.ndarray], sim_s: float) -> None:
        self.columns.append(columns)
        self.sim_s += sim_s


def run_inproc(scenario: Scenario, on_cycle: Callable[[int, int], None] | None = None,
               frame_ticks: int | None = None, tracer: Tracer = NULL_TRACER,
               checkpoint: Callable[[dict[str, np.ndarray], float], None] | None = None,
               checkpoint_every_s: float = CHECKPOINT_EVERY_S) -> RunResult:
    """Run ``scenario`` (every group, one after another) with the cores in this process.

    ``frame_ticks``: plant frame size, by default ``INPROC_FRAME_TICKS`` (100 ms);
    results do not depend on it (a test checks), so in process large frames
    save the per-frame overhead. The scenario's ``frame_ticks`` is for Zenoh.
    ``tracer`` receives every message as it flows (``valvebench.rerun_adapter``),
    each group announced by ``tracer.begin_run``; it never changes the results,
    and the default `NULL_TRACER` does nothing. The caller closes it.
    ``checkpoint(columns, sim_s)`` is called with everything so far every
    ``checkpoint_every_s`` seconds of wall time, so that a run killed midway leaves a report.
    """
    groups = group_count(scenario)
    total = groups * scenario.cycles
    done = Checkpoints(checkpoint, checkpoint_every_s)
    done_groups: list[GroupResult] = []
    t_wall = time.perf_counter()
    for g in range(groups):
        log = CycleLog(group=g)
        done_before = g * scenario.cycles

        def progress(n_done: int, log: CycleLog = log) -> None:
            if on_cycle is not None:
                on_cycle(done_before + n_done, total)
            done.cycle_done(log, n_done, scenario.cycles)

        group = run_group(scenario, g, frame_ticks, progress, tracer, log)
        done_groups.append(group)
        done.group_done(group.cycles, group.sim_s)
    return merge_groups(done_groups, time.perf_counter() - t_wall)


def run_cores(cores: BenchCores, log: CycleLog, n_cycles: int, frame_ticks: int,
              progress: Callable[[int], None] | None = None, tracer: Tracer = NULL_TRACER) -> None:
    """Drive the cores until CPU2 has reported cycle ``n_cycles − 1``; ``tracer`` sees every message."""
    plant, cpu2, cpu1 = cores.plant, cores.cpu2, cores.cpu1
    trace = tracer.on_message
    cmd = cpu1.start()
    trace("command", cmd)
    log.commands[cmd.cycle] = cmd
    sched = cpu2.on_command(cmd)
    trace("schedule", sched)
    log.schedules[sched.cycle] = sched
    plant.apply_schedule(sched)
    horizon_deg = sched.horizon_deg
    reported = 0
    while reported < n_cycles:
        n = plant.ticks_before(horizon_deg, frame_ticks)
        if n <= 0:
            raise LockstepError(f"plant at tick {plant.tick} reached its horizon at {horizon_deg:.1f}° with no answer")
        frame, truths = plant.step(n)
        trace("frame", frame)
        for t in truths:
            trace("truth", t)
            log.truths[t.cycle] = t
        for est in cpu2.on_frame(frame):
            trace("estimates", est)
            log.estimates[est.cycle] = est
            reported = est.cycle + 1
            if progress is not None:
                progress(reported)
            if reported >= n_cycles:
                break
            cmd = cpu1.on_estimates(est)
            trace("command", cmd)
            log.commands[cmd.cycle] = cmd
            sched = cpu2.on_command(cmd)
            trace("schedule", sched)
            log.schedules[sched.cycle] = sched
            plant.apply_schedule(sched)
            horizon_deg = max(horizon_deg, sched.horizon_deg)
    # let the last event's truth arrive
    frame, truths = plant.step(max(plant.ticks_before(horizon_deg, frame_ticks), 1))
    trace("frame", frame)
    for t in truths:
        trace("truth", t)
        log.truths[t.cycle] = t


def warm_up() -> None:
    """Load (or compile) the numeric kernels once, so that run timings measure the bench."""
    from common.scenario import parse_scenario

    warm = parse_scenario('name = "warm-up"\nrpm = 5000\ncycles = 3\n[identification]\ncycles = 1\n'
                          '[[reference]]\ncycle = 1\nlift_mm = 8.0\n', "<warm-up>")
    run_inproc(warm)
    load_kernels()  # the recording's (its SDK is the recorder's to load)


def software_versions() -> dict[str, str]:
    """Versions of the bench and the libraries that shape its results."""
    return dict(_software_versions())


@functools.cache
def _software_versions() -> dict[str, str]:
    """`software_versions`, read once a process (each read of the installed packages' metadata took some
    5 ms, and a run's checkpoints, like a campaign's runs, ask for them again and again)."""
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for name in ("valvebench", "numpy", "numba", "msgpack", "eclipse-zenoh", "rerun-sdk"):
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = "not installed"
    import platform

    out["python"] = platform.python_version()
    return out
