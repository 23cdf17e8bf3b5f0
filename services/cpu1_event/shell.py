"""The CPU1 service's shell: estimates in, one command per event out.

Estimates are handled the moment the bus receives them, on its receiving
thread and under the shell's lock, so the command leaves with no thread
hand-off in between; the loop answers set-points and publishes statistics.

In lockstep CPU1 opens the run: once the participants it waits for are seen, it
repeats its command for cycle 0 until the first estimates arrive (a publication
before CPU2's subscription is routed would be lost, and CPU2 answers none before
it sees the participants it waits for; CPU2 drops the repeats). In realtime the plant runs on its own
and CPU2 reports every cycle, complete or not, so CPU1 simply answers the
estimates it gets: a CPU1 that (re)joins a running bench takes over at the
next cycle. Operator set-points arrive as injections of
``lift_mm``, ``open_deg`` or ``close_deg``.
"""

from __future__ import annotations

import logging
import queue
import threading

from common.clock import MonotonicClock
from common.link_faults import answer_link_injection
from common.messages import SETPOINT_QUANTITIES, Ack, EventEstimates, Header, Injection
from common.quantities import QUANTITIES
from common.stats import LoopStats
from common.topics import CONTROL_PATH
from services.cpu1_event.core import Cpu1Core

log = logging.getLogger("cpu1")
START_REPEAT_S = 0.25
DECISION_BUDGET_S = 2e-3
"""Wall time CPU1 may take from an event's estimates to its command (the control law's call
included): a third of the least time to spare a realtime bench left at 5000 r/min (6.4 ms). A
decision that takes longer is counted (``slow_decisions``) and the first one logged with the law's
name: on a realtime bench a law that is too slow for it makes deadline misses."""


def apply_setpoint(core: Cpu1Core, msg: Injection) -> tuple[bool, str]:
    """Apply an operator set-point (an injection of one of ``SETPOINT_QUANTITIES``) to ``core``:
    (accepted, what was applied or why it was refused). The service and ``valvebench replay`` use it."""
    try:
        if msg.clear:
            core.clear_reference(msg.quantity)
            return True, f"{msg.quantity} back to the scenario's schedule"
        core.set_reference(msg.quantity, msg.value)
        shown = QUANTITIES[msg.quantity].shown(msg.value)
        return True, f"{msg.quantity} = {shown} from the next event (after cycle {core.last_cycle})"
    except ValueError as exc:
        return False, str(exc)


class _Handlers:
    """What CPU1 does with the estimates of an event; called on the bus's receiving thread."""

    def __init__(self, bus, clock: MonotonicClock, core: Cpu1Core, stats: LoopStats, started: bool) -> None:
        self.bus, self.clock, self.core, self.stats = bus, clock, core, stats
        self.lock = threading.Lock()
        self.started = started

    def on_estimates(self, msg: EventEstimates) -> None:
        clock, core, stats = self.clock, self.core, self.stats
        with self.lock:
            if self.started:
                # from the closing-window frame reaching CPU2 to these estimates reaching CPU1
                stats.link("estimate_latency", msg.header, clock.wall_ns())
            self.started = True
            t0 = clock.now_ns()
            cmd = core.on_estimates(msg)
            cmd.header.wall_ns = clock.wall_ns()  # CPU2 measures the link from here
            self.bus.publish("command", cmd)
            took_s = (clock.now_ns() - t0) * 1e-9
            stats.latency("event_exec", took_s)
            if stats.over_budget("slow_decisions", took_s, DECISION_BUDGET_S):
                log.warning("the command for cycle %d took %.1f ms, over CPU1's budget of %.1f ms: the control "
                            "law %r (%s) is too slow for a realtime bench, or the machine held CPU1 up; later "
                            "ones are counted in slow_decisions", cmd.cycle, took_s * 1e3, DECISION_BUDGET_S * 1e3,
                            core.law.name, core.law.target)
            stats.count("events")
            stats.count("invalid_events", 0 if msg.valid else 1)
            stats.count("timing_saturated", 1 if cmd.timing_saturated else 0)
            stats.count("law_errors", 1 if cmd.law_error else 0)
            stats.values.update({"degraded": core.degraded, "cycle": msg.cycle, "lift_mm": msg.lift_m * 1e3,
                                 "ref_mm": cmd.ref_lift_m * 1e3, "closed_loop": cmd.closed_loop,
                                 "zeta_open_hat": msg.zeta_open_hat, "zeta_close_hat": msg.zeta_close_hat,
                                 "lag_ms": cmd.lag_s * 1e3})


def run(bus, clock: MonotonicClock, core: Cpu1Core, stop: threading.Event, stats_period_s: float = 1.0,
        also_wait_for: tuple[str, ...] = (), open_the_run: bool = True) -> None:
    """The CPU1 loop; joins the bus and returns when ``stop`` is set. ``open_the_run``: lockstep start-up,
    once CPU2, the plant and ``also_wait_for`` are seen."""
    wait_for = (*(name for name in CONTROL_PATH if name != "cpu1"), *also_wait_for)
    stats = LoopStats("cpu1")
    handlers = _Handlers(bus, clock, core, stats, started=not open_the_run)
    bus.join_as_node(handlers)
    next_start = clock.now_ns()
    next_stats = clock.now_ns() + int(stats_period_s * 1e9)
    while not stop.is_set():
        now = clock.now_ns()
        if now >= next_start and all(s in bus.alive() for s in wait_for):
            with handlers.lock:
                start = None if handlers.started else core.start()
            if start is not None:
                bus.publish("command", start)
            next_start = now + int(START_REPEAT_S * 1e9)
        try:
            _, msg = bus.inbox.get(timeout=0.02)
        except queue.Empty:
            msg = None
        if isinstance(msg, Injection) and msg.quantity.startswith("link_"):
            ack = answer_link_injection(bus, msg)
            if ack is not None:
                bus.publish("ack", ack)
        elif isinstance(msg, Injection) and msg.quantity in SETPOINT_QUANTITIES:
            with handlers.lock:  # the stamp too: estimates handled just after would move it on
                accepted, detail = apply_setpoint(core, msg)
                applied_ns = core.now_ns
                stats.count("setpoints" if accepted else "setpoints_refused")
            log.info("set-point %s: %s", "applied" if accepted else "refused", detail)
            bus.publish("ack", Ack.answering(msg, Header(t_ns=applied_ns, sender="cpu1"), accepted, detail))
        if now >= next_stats:
            next_stats = now + int(stats_period_s * 1e9)
            with handlers.lock:
                stats.values["setpoints"] = core.setpoints
                bus.publish_stats(stats)
