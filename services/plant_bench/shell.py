"""The plant service's shell: receive edges and injections, step the core, publish frames.

Lockstep: the plant never simulates a tick at or past the horizon CPU2 has
granted; while it waits it watches the controllers' liveliness, and a lost
participant ends the run with ``ParticipantLost``. Realtime: frames are paced
by the wall clock; an edge that arrives after its tick is a deadline miss.
A plant that falls more than ``max_catch_up_s`` behind the wall clock (the
machine stalled it) does not burst frames to catch up, which would squeeze
simulated time under the controllers and blame them for its own stall: it
slips its epoch, counting an ``overrun`` and the slipped time, as a real-time
simulator reports an overrun rather than compressing physics.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
from dataclasses import dataclass

from common.clock import MonotonicClock
from common.link_faults import answer_link_injection
from common.messages import SETPOINT_QUANTITIES, Ack, Frame, Header, Injection, SolenoidSchedule
from common.stats import LoopStats
from common.timebase import TICK_NS, cycle_period_s, frame_ticks_at
from common.topics import CONTROLLERS
from services.plant_bench.core import PlantCore

log = logging.getLogger("plant")


class ParticipantLost(RuntimeError):
    """A controller disappeared while the lockstep plant waited for it."""


@dataclass(frozen=True)
class PlantShellSettings:
    mode: str = "realtime"
    frame_ticks: int | None = None
    """Ticks per frame; None: frames of `common.timebase.FRAME_CRANK_DEG` at the engine's speed
    (`frame_ticks_at`: 5 ms at 1200 r/min, 1.2 ms at 5000), each frame sized at its start."""
    participants: tuple[str, ...] = CONTROLLERS
    lost_after_s: float = 3.0
    """Lockstep: how long a participant may be missing while the plant waits."""
    start_timeout_s: float = 30.0
    stats_period_s: float = 1.0
    watchdog_cycles: float = 1.5
    """Realtime: with no schedule for this many engine cycles (simulated) the solenoids are switched off."""
    max_catch_up_s: float = 1e-3
    """Realtime: lateness the plant makes up by running frames back to back; beyond it, it slips.
    One default frame: lateness past it means the machine was taken away (p99 0.13 ms
    otherwise), and catching up would spend the controllers' margin on the plant's stall."""
    max_cycles: int | None = None
    """Stop after this many engine cycles (None: run until stopped)."""


def run(bus, clock: MonotonicClock, core: PlantCore, settings: PlantShellSettings, stop: threading.Event) -> None:
    """The plant loop; returns when ``stop`` is set or ``max_cycles`` are done."""
    bus.join_as_node()
    stats = LoopStats("plant")
    horizon = -math.inf  # lockstep: no tick may be simulated before the first schedule
    t_start = clock.now_ns()
    epoch_wall = clock.wall_ns()
    next_stats = t_start + int(settings.stats_period_s * 1e9)
    missing_since: int | None = None
    last_schedule_tick = 0

    def handle(topic: str, msg) -> None:
        nonlocal horizon
        nonlocal last_schedule_tick
        if topic == "schedule" and isinstance(msg, SolenoidSchedule):
            last_schedule_tick = core.tick
            now_wall = clock.wall_ns()
            # CPU2's publication → this process, and → taken from the inbox (between frames)
            arrived = stats.link("schedule_transport", msg.header, now_wall)
            stats.latency("schedule_wait", max(now_wall - arrived, 0) * 1e-9)
            if msg.active:
                # simulated time to spare before the schedule's first edge (negative: a miss)
                margin_ms = core.time_to_angle_s(msg.sol1_on_deg) * 1e3
                stats.latency("schedule_margin", max(margin_ms, 0.0) * 1e-3)
                low = stats.values.get("schedule_margin_min_ms")
                stats.values["schedule_margin_min_ms"] = margin_ms if low is None else min(low, margin_ms)
            before = core.late_edges
            core.apply_schedule(msg)
            if core.late_edges != before:
                stats.count("late_edges", core.late_edges - before)
                log.warning("deadline miss: the schedule of cycle %d came %.2f ms (simulated) after its first edge "
                            "(it left CPU2 %.2f ms ago, reached this process %.2f ms ago)", msg.cycle, -margin_ms,
                            (now_wall - msg.header.wall_ns) * 1e-6 if msg.header.wall_ns else float("nan"),
                            (now_wall - arrived) * 1e-6)
            horizon = max(horizon, msg.horizon_deg)
        elif topic == "injection" and isinstance(msg, Injection) and msg.quantity.startswith("link_"):
            ack = answer_link_injection(bus, msg, core.tick * TICK_NS)
            if ack is not None:
                bus.publish("ack", ack)
        elif topic == "injection" and isinstance(msg, Injection) and msg.quantity not in SETPOINT_QUANTITIES:
            try:
                detail, accepted = core.apply_injection(msg), True
                stats.count("injections")
            except ValueError as exc:
                detail, accepted = str(exc), False
                stats.count("injections_refused")
            log.info("injection %s: %s", "applied" if accepted else "refused", detail)
            bus.publish("ack", Ack.answering(msg, Header(t_ns=core.tick * TICK_NS, sender="plant"), accepted, detail))

    def drain(block_s: float = 0.0) -> bool:
        got = False
        try:
            item = bus.inbox.get(timeout=block_s) if block_s > 0 else bus.inbox.get_nowait()
            handle(*item)
            got = True
            while True:
                handle(*bus.inbox.get_nowait())
        except queue.Empty:
            return got

    log.info("%s plant up; waiting for %s", settings.mode, ", ".join(settings.participants))
    if settings.mode == "lockstep":
        # the run starts when the controllers are up and the first edges are in
        _wait_for(bus, settings.participants, settings.start_timeout_s, stop)
        while horizon == -math.inf and not stop.is_set():
            drain(block_s=0.05)
    else:
        # realtime: give the controllers a moment to come up, then run whatever happens
        try:
            _wait_for(bus, settings.participants, settings.start_timeout_s, stop)
        except ParticipantLost as exc:
            log.warning("%s; running without them", exc)
    t_start = clock.now_ns()
    last_schedule_tick = core.tick
    epoch_wall = clock.wall_ns()
    slipped_ns = 0
    overruns_unlogged: list[int] = []
    while not stop.is_set():
        drain()
        if settings.max_cycles is not None and core.cycle >= settings.max_cycles:
            break
        frame_ticks = _frame_ticks(settings, core)
        if settings.mode == "lockstep":
            n = core.ticks_before(horizon, frame_ticks)
            if n <= 0:
                core.draw_ahead(frame_ticks)  # the next frame's noise, while the controllers work
                waited = clock.now_ns()
                got = drain(block_s=0.05)
                stats.latency("horizon_wait", (clock.now_ns() - waited) * 1e-9)
                if not got:
                    missing = [p for p in settings.participants if p not in bus.alive()]
                    now = clock.now_ns()
                    if missing:
                        missing_since = missing_since or now
                        if now - missing_since > settings.lost_after_s * 1e9:
                            raise ParticipantLost(f"lockstep plant at tick {core.tick} (cycle {core.cycle}) lost "
                                                  f"{', '.join(missing)}")
                    else:
                        missing_since = None
                    stats.count("horizon_waits")
                continue
        else:
            n = frame_ticks
            if (core.tick - last_schedule_tick) * TICK_NS > settings.watchdog_cycles * cycle_period_s(core.rpm) * 1e9:
                if core.watchdog_off():  # CPU2 went quiet: shut the valve, forget stale edges
                    stats.count("watchdog_trips")
                    log.warning("watchdog: no solenoid schedule for %.1f cycles; solenoids off",
                                settings.watchdog_cycles)
            due = t_start + slipped_ns + (core.tick + n) * TICK_NS
            core.draw_ahead(n)  # before the sleep, so that the frame goes out sooner after it
            clock.sleep_until(due)
            late = clock.now_ns() - due
            stats.latency("frame_lateness", max(late, 0) * 1e-9)
            if late > settings.max_catch_up_s * 1e9:
                slipped_ns += late
                stats.count("overruns")
                stats.values["slipped_ms"] = slipped_ns * 1e-6
                overruns_unlogged.append(late)  # logged once per statistics period, not once per stall
        t0 = clock.now_ns()
        frame, truths = core.step(n)
        frame.header.wall_ns = clock.wall_ns()
        bus.publish("frame", frame)
        for t in truths:
            bus.publish("truth", t)
        stats.latency("step_exec", (clock.now_ns() - t0) * 1e-9)
        stats.count("frames")
        now = clock.now_ns()
        if now >= next_stats:
            next_stats = now + int(settings.stats_period_s * 1e9)
            _publish_stats(bus, stats, core, now - t_start, epoch_wall, settings)
            _log_overruns(overruns_unlogged, slipped_ns)
    _publish_stats(bus, stats, core, clock.now_ns() - t_start, epoch_wall, settings)
    _log_overruns(overruns_unlogged, slipped_ns)
    log.info("stopped at tick %d (cycle %d): %s", core.tick, core.cycle,
             "stop requested" if stop.is_set() else "max cycles reached")


def _log_overruns(stalls_ns: list[int], slipped_ns: int) -> None:
    """One warning for the overruns since the last (a stalling host would fill the log with one per stall)."""
    if stalls_ns:
        log.warning("overrun: the plant was stalled %d time(s) since the last report, the longest %.1f ms; "
                    "it slips rather than catch up (%.1f ms in all)", len(stalls_ns), max(stalls_ns) * 1e-6,
                    slipped_ns * 1e-6)
        stalls_ns.clear()


def _frame_ticks(settings: PlantShellSettings, core: PlantCore) -> int:
    """The next frame's size: the one set, else `frame_ticks_at` the engine's speed (a lockstep frame also stops
    at the horizon)."""
    return settings.frame_ticks or frame_ticks_at(core.rpm)


def _publish_stats(bus, stats: LoopStats, core: PlantCore, wall_ns: int, epoch_wall: int,
                   settings: PlantShellSettings) -> None:
    mode = settings.mode
    if mode == "realtime":  # the size of the frames it runs at (a lockstep frame stops at the horizon)
        stats.values["frame_ms"] = _frame_ticks(settings, core) * TICK_NS * 1e-6
    sim_s = core.tick * TICK_NS * 1e-9
    stats.values.update({
        "mode": mode, "tick": core.tick, "cycle": core.cycle, "sim_s": sim_s,
        "rtf": sim_s / (wall_ns * 1e-9) if wall_ns > 0 else None, "epoch_wall_ns": epoch_wall,
        "oil_temp_c": core.values["oil_temp_c"], "rpm": core.rpm, "interlock_trips": core.interlock_trips, "watchdog_trips": core.watchdog_trips,
        "late_edges": core.late_edges, "rejected": bus.rejects.total, "injections": core.active_injections(),
    })
    bus.publish_stats(stats)


def _wait_for(bus, services: tuple[str, ...], timeout_s: float, stop: threading.Event) -> None:
    """Block until every service in ``services`` shows its liveliness token."""
    import time

    deadline = time.monotonic() + timeout_s
    while not stop.is_set():
        missing = [s for s in services if s not in bus.alive()]
        if not missing:
            return
        if time.monotonic() > deadline:
            raise ParticipantLost(f"lockstep plant: {', '.join(missing)} never came up")
        time.sleep(0.02)


__all__ = ["Frame", "ParticipantLost", "PlantShellSettings", "run"]
