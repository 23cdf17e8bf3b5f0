"""The CPU2 service's shell: frames in, estimates out; commands in, edges out.

Frames and commands are handled the moment the bus receives them, on its
receiving thread (``on_arrival`` in ``common.topics.NODES``), under the shell's
lock: the estimates of an event leave within the handling of the frame that
ends its closing window, with no thread hand-off in between. The loop itself
answers injections and publishes the statistics once a second.

Frames are checked by sequence number (frames lost on the way are counted;
frames that came after newer ones are dropped by the core and counted late);
every estimate carries, as its latency stamp, the wall time its
closing-window frame reached this process, so CPU1 can measure CPU2's compute
plus the link against the paper's 1 ms budget.
"""

from __future__ import annotations

import logging
import queue
import threading

from common.clock import MonotonicClock
from common.link_faults import answer_link_injection
from common.messages import EventCommand, Frame, Injection
from common.stats import LoopStats
from common.timebase import TICK_NS
from services.cpu2_fast.core import Cpu2Core

log = logging.getLogger("cpu2")
FRAME_BUDGET_S = 2e-3
"""Wall time CPU2 may take over one frame, the estimator's calls included (the frames that end an
event's windows call it): with CPU1's 2 ms (`services.cpu1_event.shell`), within the least time to
spare a realtime bench left at 5000 r/min (6.4 ms). A frame over it is counted (``slow_frames``)
and the first one logged with the estimator's name."""


class _Handlers:
    """What CPU2 does with a frame or a command; called on the bus's receiving threads."""

    def __init__(self, bus, clock: MonotonicClock, core: Cpu2Core, stats: LoopStats,
                 wait_for: tuple[str, ...] = ()) -> None:
        self.bus, self.clock, self.core, self.stats = bus, clock, core, stats
        self.wait_for = frozenset(wait_for)
        self.lock = threading.Lock()
        self.last_seq: int | None = None
        self.scheduled: set[int] = set()

    def on_frame(self, msg: Frame) -> None:
        bus, clock, core, stats = self.bus, self.clock, self.core, self.stats
        with self.lock:
            arrived = stats.link("frame_transport", msg.header, clock.wall_ns())
            t0 = clock.now_ns()
            restarts, late = core.restarts, core.late_frames
            estimates = core.on_frame(msg)
            if core.restarts != restarts:  # the plant restarted: its cycles and frames count from 0 again
                self.scheduled.clear()
                self.last_seq = None
                stats.count("plant_restarts")
            if core.late_frames != late:  # after newer ones: dropped (counted lost when they were missed)
                stats.count("frames_late")
            else:
                if self.last_seq is not None and msg.header.seq > self.last_seq + 1:
                    stats.count("frames_lost", msg.header.seq - self.last_seq - 1)
                self.last_seq = msg.header.seq
            took_s = (clock.now_ns() - t0) * 1e-9
            if estimates:
                stats.latency("estimate_core", took_s)
            if stats.over_budget("slow_frames", took_s, FRAME_BUDGET_S):
                log.warning("a frame of cycle %d took %.1f ms, over CPU2's budget of %.1f ms: the estimator %r "
                            "(%s) is too slow for a realtime bench, or the machine held CPU2 up; later ones are "
                            "counted in slow_frames", msg.cycle0, took_s * 1e3, FRAME_BUDGET_S * 1e3,
                            core.estimator.name, core.estimator.target)
            for est in estimates:
                est.header.wall_ns = arrived
                bus.publish("estimates", est)
                stats.latency("estimate_compute", (clock.wall_ns() - arrived) * 1e-9)
                stats.count("estimates")
                stats.count("estimator_errors", 1 if est.estimator_error else 0)
                if not est.valid:  # logged once published: nothing here delays the estimates
                    log.info("cycle %d reported without measurements: %s", est.cycle, core.invalid_reasons[est.cycle])
            stats.latency("frame_exec", (clock.now_ns() - t0) * 1e-9)
            stats.count("frames")

    def on_command(self, msg: EventCommand) -> None:
        with self.lock:
            self.stats.link("command_transport", msg.header, self.clock.wall_ns())
            if msg.cycle in self.scheduled:  # CPU1 repeats its first command until it is heard
                self.stats.count("duplicate_commands")
                return
            if self.wait_for and not self.wait_for <= self.bus.alive():  # answered when CPU1 repeats it
                self.stats.count("commands_before_start")
                return
            self.scheduled.add(msg.cycle)
            self.scheduled.discard(msg.cycle - 64)
            late = self.core.late_commands
            schedule = self.core.on_command(msg)
            schedule.header.wall_ns = self.clock.wall_ns()  # the plant measures the link from here
            self.bus.publish("schedule", schedule)
            self.stats.count("schedules")
            if schedule.active:  # how long before its first edge the command came (CPU2's view)
                self.stats.latency("command_margin", max(self.core.time_to_angle_s(schedule.sol1_on_deg), 0.0))
            if self.core.late_commands != late:
                self.stats.count("late_commands")
                log.warning("deadline miss: the command of cycle %d came too late to apply", msg.cycle)


def run(bus, clock: MonotonicClock, core: Cpu2Core, stop: threading.Event, stats_period_s: float = 1.0,
        wait_for: tuple[str, ...] = ()) -> None:
    """The CPU2 loop; joins the bus (``common.topics.NODES``) and returns when ``stop`` is set.
    A command is answered only once the participants ``wait_for`` are seen (`_Handlers.on_command`)."""
    stats = LoopStats("cpu2")
    handlers = _Handlers(bus, clock, core, stats, wait_for)
    bus.join_as_node(handlers)
    next_stats = clock.now_ns() + int(stats_period_s * 1e9)
    while not stop.is_set():
        try:
            _, msg = bus.inbox.get(timeout=0.05)
        except queue.Empty:
            msg = None
        if isinstance(msg, Injection):
            with handlers.lock:
                ack = answer_link_injection(bus, msg, max(core.last_tick, 0) * TICK_NS)
            if ack is not None:
                bus.publish("ack", ack)
        now = clock.now_ns()
        if now >= next_stats:
            next_stats = now + int(stats_period_s * 1e9)
            with handlers.lock:
                stats.values.update({"zeta_open_hat": core.zeta_open.zeta, "zeta_close_hat": core.zeta_close.zeta,
                                     "converged": core.zeta_open.converged and core.zeta_close.converged,
                                     "rejected_commands": core.rejected_commands})
                bus.publish_stats(stats)
