"""The CPU1 service's core: one control decision per valve event (docs/control.md §3).

After CPU2 reports event k (the valve has closed), CPU1 commands event k + 1. The core
does what every control law shares: the references and set-points, the mode logic (open
loop at a fixed lag while ζ̂ is identified, then closed loop), degraded mode, the limits
the interlocks set, the output grid (lag to 40 µs, angles to 1/3°) and the messages. In
closed loop the decision itself, solenoid-1 on angle, lag and solenoid-1 off angle, is
the control law's, a plug-in (``law.py``; the paper's, ``paper.py``, by default). A law
that fails an event is counted and replaced, for that event, by a safe command.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

from common.messages import SETPOINT_QUANTITIES, EventCommand, EventEstimates, Header
from common.params import NominalModel
from common.plugins import describe_exception
from common.params import Interlocks
from common.quantities import QUANTITIES
from common.timebase import CRANK_RESOLUTION_DEG, DEG_PER_CYCLE, deg_per_s, quantise_deg, quantise_s_to_tick
from services.cpu1_event import control
from services.cpu1_event.law import DEFAULT_LAW, LawCommand, LawEvent, LawSetup, LoadedLaw, command_problem, load_law

log = logging.getLogger("cpu1")

ON_TIME_SHARE = 11.0 / 12.0
"""CPU1 keeps solenoid 1 on for at most this share of the interlock's longest on time
(at 1200 r/min 55 of 60 ms), so that its own commands never trip the interlock."""
NOMINAL_DELTA1_S = 3.5e-3
"""δ1 by design (1.0 ms electrical + 2.5 ms magnetic), until an event has shown the real one."""
NOMINAL_DELTA1_OFF_S = 1.8e-3
"""δ1,off by design, until an event has shown the real one."""
REACH_DELAY_ALPHA = 0.2
"""The core's own filter of δ̂1 and δ̂1,off, for the reach of a set-point (not for control)."""
LEARN_EVENTS = 10
"""Identification events averaged to hold the timing where open loop had it."""
LAW_ERRORS_LOGGED = 5
"""A law's failures are logged one by one up to this many per run; all are counted."""


@dataclass(frozen=True)
class Reference:
    """A reference change that takes effect from engine cycle ``cycle`` on."""

    cycle: int
    lift_m: float
    open_deg: float | None = None
    close_deg: float | None = None


@dataclass(frozen=True)
class Cpu1Config:
    """CPU1 configuration; SI units, angles in crank degrees after cycle start."""

    nominal: NominalModel
    rpm: float = 1200.0
    closed_loop: bool = True
    feedforward: str = "first"
    identification_cycles: int = 60
    identification_lag_s: float = 5.0e-3
    open_loop_lag_s: float = 5.0e-3
    timing_control: bool = True
    open_deg: float | None = None
    close_deg: float | None = None
    references: tuple[Reference, ...] = ()
    sol1_on_deg: float = 10.0
    sol1_duty_deg: float = 180.0
    """Open loop: solenoid 1 on for 25 % of the cycle [P] (shorter where the interlock's
    on-time limit is shorter, below about 550 r/min)."""
    interlocks: Interlocks = field(default_factory=Interlocks)
    """The actuator's limits on solenoid 1, which CPU1's commands stay within."""
    law: LoadedLaw | None = None
    """The control law of closed loop (None: the default, the paper's)."""


@dataclass
class _Learned:
    open_deg: list[float] = field(default_factory=list)
    close_deg: list[float] = field(default_factory=list)


class Cpu1Core:
    """References, mode logic, limits and messages around the control law that decides closed loop."""

    sender = "cpu1"

    def __init__(self, config: Cpu1Config) -> None:
        self.config = config
        self.law = config.law if config.law is not None else load_law(DEFAULT_LAW)
        """The control law in use (its name, class and where it lives)."""
        self.reset()

    def reset(self) -> None:
        """Open loop, a new instance of the law, references from the configuration; idempotent.

        Raises `common.plugins.PluginError` if the law cannot be built."""
        cfg = self.config
        self._law = self.law.build(LawSetup(nominal=cfg.nominal, feedforward=cfg.feedforward,
                                            sol1_on_deg=cfg.sol1_on_deg, sol1_duty_deg=cfg.sol1_duty_deg))
        self._observe = getattr(self._law, "observe", None)
        self._learned = _Learned()
        self._delta1 = control.EventFilter(REACH_DELAY_ALPHA)
        self._delta1_off = control.EventFilter(REACH_DELAY_ALPHA)
        self.law_errors = 0
        """Events the law failed (raised, or returned a command that could not be sent)."""
        self._last: EventCommand | None = None
        self._last_good: EventCommand | None = None
        """The last command the law decided (not a stand-in for a failed one)."""
        self._refs = sorted(self.config.references, key=lambda r: r.cycle)
        self._overrides: dict[str, float] = {}
        self._seq = 0
        self._stamp = Header()
        self._rpm = self.config.rpm
        """Engine speed of the last estimates."""
        self._speeds = (math.nan, math.nan)
        """Engine speeds of the last two estimates, the newer first (NaN: none yet)."""
        self._slowest_dps = deg_per_s(self.config.rpm)
        self._zeta_close = math.nan
        self._open_offset_deg = math.nan
        """Measured opening angle minus the solenoid-1 angle of the last valid event."""
        self._held: tuple[float, float] | None = None
        self.closed_loop = False
        self.degraded = False
        """True while CPU1 runs on held estimates because CPU2's are not (or no longer) converged."""

    # -- references -----------------------------------------------------------

    def set_reference(self, quantity: str, value: float) -> None:
        """Operator set-point, in SI: 'lift_m', 'open_deg' or 'close_deg'.

        Raises ValueError, changing nothing, for a value out of bounds or one the valve
        cannot reach now (an angle outside what solenoid 1's window and delays allow).
        """
        if quantity not in SETPOINT_QUANTITIES:
            raise ValueError(f"unknown reference {quantity!r}; known: {', '.join(SETPOINT_QUANTITIES)}")
        QUANTITIES[quantity].check_si(value)
        reach = self.reachable(quantity)
        if reach is not None and not reach[0] <= value <= reach[1]:
            window_lo, window_hi = self.config.interlocks.on_window_deg
            raise ValueError(f"{quantity} = {value:g} is out of reach now: the valve can {quantity[:-4]} between"
                             f" {reach[0]:.1f}° and {reach[1]:.1f}° of the cycle at {self._rpm:g} r/min"
                             f" (solenoid 1 may switch on only in [{window_lo:g}, {window_hi:g})° and acts after"
                             " its delay; its on time is limited)")
        self._overrides[quantity] = value

    def clear_reference(self, quantity: str) -> None:
        """Drop an operator set-point: the scenario's schedule applies again."""
        self._overrides.pop(quantity, None)

    @property
    def setpoints(self) -> dict[str, float]:
        """Operator set-points now overriding the scenario's references."""
        return dict(self._overrides)

    @property
    def last_cycle(self) -> int:
        """Cycle of the last command issued (−1 before the first)."""
        return self._last.cycle if self._last is not None else -1

    def reference(self, cycle: int) -> tuple[float, float | None, float | None]:
        """(lift_m, open_deg, close_deg) in force for ``cycle``."""
        lift, open_deg, close_deg = math.nan, self.config.open_deg, self.config.close_deg
        for ref in self._refs:
            if ref.cycle > cycle:
                break
            lift = ref.lift_m
            open_deg = ref.open_deg if ref.open_deg is not None else open_deg
            close_deg = ref.close_deg if ref.close_deg is not None else close_deg
        if "lift_m" in self._overrides:
            lift = self._overrides["lift_m"]
        open_deg = self._overrides.get("open_deg", open_deg)
        close_deg = self._overrides.get("close_deg", close_deg)
        if open_deg is None and len(self._learned.open_deg) >= 1:
            open_deg = _mean(self._learned.open_deg)
        if close_deg is None and len(self._learned.close_deg) >= 1:
            close_deg = _mean(self._learned.close_deg)
        return lift, open_deg, close_deg

    # -- the per-event law ------------------------------------------------------

    def start(self) -> EventCommand:
        """The command for cycle 0: open loop at the identification lag."""
        self._stamp = Header()
        return self._open_loop_command(0, self.config.identification_lag_s)

    def on_estimates(self, est: EventEstimates) -> EventCommand:
        """Command for the event after ``est.cycle``: track the speed, learn from the measured
        event, take the identification (or hold the last good one), find the references, then
        decide, open loop or by the law."""
        self._stamp = est.header
        cycle = est.cycle + 1
        dps = self._track_speed(est)
        self._learn(est)
        # the law sees copies: what it does to them changes neither CPU1 nor what the run records
        law_failed = self._observe is not None and not self._call_law(self._observe, _copy(est), cycle)[0]
        converged, zeta_open, zeta_close = self._identification(est)
        lift_ref, open_ref, close_ref = self._references(cycle)
        cfg = self.config
        identified = cycle >= cfg.identification_cycles or self.closed_loop
        if not (cfg.closed_loop and identified and converged and math.isfinite(lift_ref)):
            lag = cfg.identification_lag_s if cycle < cfg.identification_cycles else cfg.open_loop_lag_s
            return self._open_loop_command(cycle, lag, law_error=law_failed)
        if not cfg.timing_control:
            open_ref = close_ref = None
        self.closed_loop = True
        event = LawEvent(cycle=cycle, estimates=_copy(est), zeta_open=zeta_open, zeta_close=zeta_close,
                         degraded=self.degraded, lift_ref_m=lift_ref, open_ref_deg=open_ref, close_ref_deg=close_ref,
                         last=_copy(self._last), deg_per_s=dps, sol1_on_range_deg=self._sol1_on_range(),
                         max_on_deg=self._max_on_deg(self._slowest_dps))
        return self._decide(event, law_failed)

    def _track_speed(self, est: EventEstimates) -> float:
        """The crank speed (°/s) expected at the next event; keeps the slower of it and the measured one."""
        measured = est.rpm if math.isfinite(est.rpm) and est.rpm > 0 else self.config.rpm
        # the next event runs a cycle later: if the engine is on a speed ramp, it will have gone on
        rpm = control.next_event_rpm(measured, *self._speeds)
        self._speeds = (measured, self._speeds[0])
        # the on-time limit is a time: at the slower of the two speeds an angle lasts longer
        self._slowest_dps = deg_per_s(min(rpm, measured))
        self._rpm = measured
        return deg_per_s(rpm)

    def _learn(self, est: EventEstimates) -> None:
        """What a measured event teaches: the opening's offset from its command, the angles of
        the identification phase (for references without their own), the filtered delays."""
        open_meas = est.open_deg if est.valid else math.nan
        if math.isfinite(open_meas):
            self._open_offset_deg = open_meas - est.sol1_on_deg
        if not self.closed_loop and est.valid and est.cycle < self.config.identification_cycles:
            _remember(self._learned.open_deg, open_meas)
            _remember(self._learned.close_deg, est.close_deg)
        if est.valid:
            self._delta1.update(est.delta1_hat_s)
            self._delta1_off.update(est.delta1_off_hat_s)

    def _identification(self, est: EventEstimates) -> tuple[bool, float, float]:
        """(converged, ζ̂_o, ζ̂_c) to act on: CPU2's, or the last good ones held (degraded mode)
        when CPU2 lost its identification (restarted)."""
        converged = est.zeta_open_converged and est.zeta_close_converged
        zeta_open, zeta_close = est.zeta_open_hat, est.zeta_close_hat
        self._zeta_close = zeta_close
        if converged:
            self._held = (zeta_open, zeta_close)
            self.degraded = False
        elif self._held is not None:
            zeta_open, zeta_close = self._held
            converged, self.degraded = True, True
        return converged, zeta_open, zeta_close

    def _references(self, cycle: int) -> tuple[float, float | None, float | None]:
        """`reference` for ``cycle``; a closed loop whose plant restarted (counting its cycles
        from 0 again) is identified already and holds its last lift reference instead of starting over."""
        lift_ref, open_ref, close_ref = self.reference(cycle)
        if self.closed_loop and not math.isfinite(lift_ref) and self._last is not None:
            lift_ref = self._last.ref_lift_m
        return lift_ref, open_ref, close_ref

    def _decide(self, event: LawEvent, law_failed: bool) -> EventCommand:
        """The law's command for ``event``, or the stand-in if the law failed (now or at `observe`)."""
        ok, decided = (False, None) if law_failed else self._call_law(self._law.command, event, event.cycle)
        cmd = self._law_command(event, decided) if ok else None
        if cmd is None:
            return self._stand_in(event)
        self._last_good = cmd
        return cmd

    def _call_law(self, method, argument, cycle: int) -> tuple[bool, object]:
        """(True, ``method(argument)``), or (False, None), the failure counted and logged, if it raises."""
        try:
            return True, method(argument)
        except Exception as exc:  # noqa: BLE001 - a plug-in's failure costs its event, not the bench
            self._law_failed(cycle, f"{method.__name__}() raised {describe_exception(exc)}")
            return False, None

    def _law_failed(self, cycle: int, why: str) -> None:
        self.law_errors += 1
        if self.law_errors <= LAW_ERRORS_LOGGED:
            more = "; further failures are counted, not logged" if self.law_errors == LAW_ERRORS_LOGGED else ""
            log.warning("law %r failed for the command of cycle %d: %s; a safe command was sent instead%s",
                        self.law.name, cycle, why, more)

    def _law_command(self, event: LawEvent, out: object) -> EventCommand | None:
        """The law's decision as the command to send; None, the failure counted, if it cannot be sent."""
        problem = command_problem(out, event)
        if problem is not None:
            self._law_failed(event.cycle, problem)
            return None
        return self._command(event.cycle, out.sol1_on_deg, out.lag_s, out.sol1_off_deg, True, event.lift_ref_m,
                             _recorded(out.lift_error_m), _recorded(out.lag_ff_s), _recorded(out.lag_p_s),
                             _recorded(out.lag_i_s), event.open_ref_deg, event.close_ref_deg,
                             bool(out.timing_saturated))

    def _stand_in(self, event: LawEvent) -> EventCommand:
        """The safe command for an event the law failed: its last good command again, if that
        still fits this event's limits, else the open-loop one."""
        good = self._last_good
        if good is not None:
            held = LawCommand(good.sol1_on_deg, good.lag_s, good.sol1_off_deg)
            if command_problem(held, event) is None:
                return self._command(event.cycle, held.sol1_on_deg, held.lag_s, held.sol1_off_deg, True,
                                     event.lift_ref_m, math.nan, math.nan, math.nan, math.nan, event.open_ref_deg,
                                     event.close_ref_deg, law_error=True)
        return self._open_loop_command(event.cycle, self.config.open_loop_lag_s, law_error=True)

    def _sol1_on_range(self) -> tuple[float, float]:
        """Solenoid-1 on angles the interlock allows: its window, less one output step at the top."""
        lo, hi = self.config.interlocks.on_window_deg
        return lo, hi - CRANK_RESOLUTION_DEG

    def _max_on_deg(self, dps: float) -> float:
        """Longest solenoid-1 on time CPU1 commands, in crank degrees at ``dps``."""
        return ON_TIME_SHARE * self.config.interlocks.max_on_time_s(DEG_PER_CYCLE / dps) * dps

    @property
    def now_ns(self) -> int:
        """Simulated time of the last estimates CPU1 acted on (0 before any)."""
        return self._stamp.t_ns

    def reachable(self, quantity: str) -> tuple[float, float] | None:
        """The set-point range the valve can follow now, or None where CPU1 cannot tell (yet).

        ``open_deg``: solenoid 1's switch-on window shifted by the measured delay from its
        command to the valve opening. ``close_deg``: the closing angles the solenoid-1 off
        command can give within the on-time limit, after the last command's opening and lag.
        """
        dps = deg_per_s(self._rpm)
        if quantity == "open_deg":
            offset = self._open_offset_deg
            if not math.isfinite(offset):
                offset = control.finite_or(self._delta1.value, NOMINAL_DELTA1_S) * dps
            lo, hi = self._sol1_on_range()
            return lo + offset, hi + offset
        if quantity == "close_deg" and self._last is not None and math.isfinite(self._zeta_close):
            last = self._last
            lift_m = last.ref_lift_m if math.isfinite(last.ref_lift_m) else self.config.nominal.damper_height_m
            offset = (control.return_time_s(lift_m, self._zeta_close, self.config.nominal)
                      + control.finite_or(self._delta1_off.value, NOMINAL_DELTA1_OFF_S)) * dps
            lo = last.sol1_on_deg + (last.lag_s + 1.0e-3) * dps
            return lo + offset, last.sol1_on_deg + self._max_on_deg(dps) + offset
        return None

    def _open_loop_command(self, cycle: int, lag_s: float, law_error: bool = False) -> EventCommand:
        cfg = self.config
        duty_deg = min(cfg.sol1_duty_deg, self._max_on_deg(self._slowest_dps))
        return self._command(cycle, cfg.sol1_on_deg, lag_s, cfg.sol1_on_deg + duty_deg, False, math.nan,
                             math.nan, math.nan, math.nan, math.nan, law_error=law_error)

    def _command(self, cycle: int, sol1_on: float, lag: float, sol1_off: float, closed: bool, ref: float,
                 error: float, ff: float, p: float, i: float, ref_open: float | None = None,
                 ref_close: float | None = None, saturated: bool = False, law_error: bool = False) -> EventCommand:
        """The command, its timing on the output grid [P]: the lag to 40 µs, the angles to 1/3°."""
        self._seq += 1
        cmd = EventCommand(
            header=Header(seq=self._seq, t_ns=self._stamp.t_ns, sample_t_ns=self._stamp.sample_t_ns, sender=self.sender),
            cycle=cycle,
            sol1_on_deg=quantise_deg(sol1_on),
            lag_s=quantise_s_to_tick(lag),
            sol1_off_deg=quantise_deg(sol1_off),
            closed_loop=closed,
            ref_lift_m=ref,
            lift_error_m=error,
            lag_ff_s=ff,
            lag_p_s=p,
            lag_i_s=i,
            ref_open_deg=math.nan if ref_open is None else ref_open,
            ref_close_deg=math.nan if ref_close is None else ref_close,
            timing_saturated=saturated,
            law_error=law_error,
        )
        self._last = cmd
        return cmd


def _copy(message):
    """A shallow copy of a message (a dataclass), or None: what `copy.copy` does, in a fifth of the time."""
    if message is None:
        return None
    duplicate = object.__new__(type(message))
    duplicate.__dict__.update(message.__dict__)
    return duplicate


def _recorded(value: float) -> float:
    """A law's diagnostic value as the command records it: a finite float, or NaN."""
    value = float(value)
    return value if math.isfinite(value) else math.nan


def _remember(values: list[float], value: float) -> None:
    if math.isfinite(value):
        values.append(value)
        del values[:-LEARN_EVENTS]


def _mean(values: list[float]) -> float:
    return sum(values) / len(values)


def warm_up() -> None:
    """Load the compiled COM kernels before the loop must keep up."""
    from common import com

    com.pulse_for_peak(1.1, 651.0, 0.005, 0.02, 0.01)
