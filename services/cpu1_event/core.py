"""The CPU1 service's core: one control decision per valve event (docs/control.md §3).

After CPU2 reports event k (the valve has closed), CPU1 computes the command
for event k + 1: lift lag from feedforward + PI, solenoid-1 on angle from the
opening-timing feedforward + PI, solenoid-1 off angle from the closing-time
feedforward + PI. Mode logic: open loop at a fixed lag while ζ̂ is identified,
then closed loop, switched bumplessly (the integrators start where the open
loop left the command). Outputs are quantised: lag to 40 µs, angles to 1/3°.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from common.messages import SETPOINT_QUANTITIES, EventCommand, EventEstimates, Header
from common.params import NominalModel
from common.scenario import Scenario
from common.params import Interlocks
from common.quantities import BY_FILE_KEY
from common.timebase import CRANK_RESOLUTION_DEG, DEG_PER_CYCLE, deg_per_s, quantise_deg, quantise_s_to_tick
from services.cpu1_event import control

ON_TIME_SHARE = 11.0 / 12.0
"""CPU1 keeps solenoid 1 on for at most this share of the interlock's longest on time
(at 1200 r/min 55 of 60 ms), so that its own commands never trip the interlock."""
NOMINAL_DELTA1_S = 3.5e-3
"""δ1 by design (1.0 ms electrical + 2.5 ms magnetic), until an event has shown the real one."""
NOMINAL_DELTA1_OFF_S = 1.8e-3
"""δ1,off by design, until an event has shown the real one."""
NOMINAL_DELAY_DIFF_S = 2.5e-3
"""δ1 − δ2 by design (3.5 − 1.0 ms), until an event has shown the real one."""
LEARN_EVENTS = 10
"""Identification events averaged to hold the timing where open loop had it."""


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
    kp_lift_s: float = 0.06e-3
    ki_lift_s: float = 0.4e-3
    """PI gains on the relative lift error (e in units of x_ref, output in s) [P]."""
    lag_min_s: float = 2.5e-3
    lag_max_s: float = 8.0e-3
    delay_filter_alpha: float = 0.2
    """Weight of the newest event in the filtered delays (1 = raw, as the paper)."""
    kp_timing: float = 0.05
    ki_timing: float = 0.2
    """Timing PI gains, crank degree per crank degree of error."""


@dataclass
class _Loop:
    integral: float = 0.0
    active: bool = False


@dataclass
class _Learned:
    open_deg: list[float] = field(default_factory=list)
    close_deg: list[float] = field(default_factory=list)


class Cpu1Core:
    """Feedforward + PI for lift, opening and closing timing; open/closed-loop mode logic."""

    sender = "cpu1"

    def __init__(self, config: Cpu1Config) -> None:
        self.config = config
        self.reset()

    def reset(self) -> None:
        """Open loop, integrators empty, references from the configuration; idempotent."""
        self._lift = _Loop()
        self._open = _Loop()
        self._close = _Loop()
        self._learned = _Learned()
        alpha = self.config.delay_filter_alpha
        self._delay_diff = control.EventFilter(alpha)
        self._delta1 = control.EventFilter(alpha)
        self._delta1_off = control.EventFilter(alpha)
        self._last: EventCommand | None = None
        self._refs = sorted(self.config.references, key=lambda r: r.cycle)
        self._overrides: dict[str, float] = {}
        self._seq = 0
        self._stamp = Header()
        self._rpm = self.config.rpm
        """Engine speed of the last estimates."""
        self._started = False
        self._slowest_dps = deg_per_s(self.config.rpm)
        self._zeta_close = math.nan
        self._open_offset_deg = math.nan
        """Measured opening angle minus the solenoid-1 angle of the last valid event."""
        self._held: tuple[float, float] | None = None
        self._timing_saturated = False
        self.closed_loop = False
        self.degraded = False
        """True while CPU1 runs on held estimates because CPU2's are not (or no longer) converged."""

    # -- references -----------------------------------------------------------

    def set_reference(self, quantity: str, value: float) -> None:
        """Operator set-point: 'lift_mm', 'open_deg' or 'close_deg'.

        Raises ValueError, changing nothing, for a value out of bounds or one the valve
        cannot reach now (an angle outside what solenoid 1's window and delays allow).
        """
        if quantity not in SETPOINT_QUANTITIES:
            raise ValueError(f"unknown reference {quantity!r}; known: {', '.join(SETPOINT_QUANTITIES)}")
        BY_FILE_KEY[quantity].bounds.check(quantity, value)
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
        if "lift_mm" in self._overrides:
            lift = self._overrides["lift_mm"] * 1e-3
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
        """Command for the event after ``est.cycle``."""
        cfg = self.config
        self._stamp = est.header
        self._timing_saturated = False
        cycle = est.cycle + 1
        measured = est.rpm if math.isfinite(est.rpm) and est.rpm > 0 else cfg.rpm
        # the next event runs a cycle later: if the engine is changing speed, it will have gone on
        rpm = min(max(2.0 * measured - self._rpm, 0.5 * measured), 2.0 * measured) if self._started else measured
        self._started = True
        dps = deg_per_s(rpm)
        # the on-time limit is a time: at the slower of the two speeds an angle lasts longer
        self._slowest_dps = deg_per_s(min(rpm, measured))
        open_meas = est.open_deg if est.valid else math.nan
        close_meas = est.close_deg if est.valid else math.nan
        self._rpm = measured
        if math.isfinite(open_meas):
            self._open_offset_deg = open_meas - est.sol1_on_deg
        if not self.closed_loop and est.valid and est.cycle < cfg.identification_cycles:
            _remember(self._learned.open_deg, open_meas)
            _remember(self._learned.close_deg, close_meas)
        if est.valid:
            self._delay_diff.update(est.delta1_hat_s - est.delta2_hat_s)
            self._delta1.update(est.delta1_hat_s)
            self._delta1_off.update(est.delta1_off_hat_s)
        delay_diff = _or(self._delay_diff.value, est.delta1_hat_s - est.delta2_hat_s if est.valid else
                         NOMINAL_DELAY_DIFF_S)
        converged = est.zeta_open_converged and est.zeta_close_converged
        zeta_open, zeta_close = est.zeta_open_hat, est.zeta_close_hat
        self._zeta_close = zeta_close
        if converged:
            self._held = (zeta_open, zeta_close)
            self.degraded = False
        elif self._held is not None:
            # CPU2 lost its identification (restarted): go on with the last good estimates
            zeta_open, zeta_close = self._held
            converged, self.degraded = True, True
        lift_ref, open_ref, close_ref = self.reference(cycle)
        if self.closed_loop and not math.isfinite(lift_ref) and self._last is not None:
            # the plant restarted and counts its cycles from 0 again: the loop is
            # identified already, so hold the last reference instead of starting over
            lift_ref = self._last.ref_lift_m
        identified = cycle >= cfg.identification_cycles or self.closed_loop
        want_closed = cfg.closed_loop and identified and converged and math.isfinite(lift_ref)
        if not want_closed:
            lag = cfg.identification_lag_s if cycle < cfg.identification_cycles else cfg.open_loop_lag_s
            return self._open_loop_command(cycle, lag)
        nominal = cfg.nominal
        supply = est.supply_pa if math.isfinite(est.supply_pa) else nominal.supply_pressure_pa
        x_ss = (nominal.piston_area_m2 * supply + nominal.cap_area_m2 * nominal.oil_pressure_pa
                - nominal.spring_preload_n) / nominal.spring_rate_n_m
        ff = control.lift_feedforward_s(cfg.feedforward, lift_ref, zeta_open, nominal, x_ss, delay_diff)
        last = self._last
        prev_ref = last.ref_lift_m if last is not None and last.closed_loop else math.nan
        if not self._lift.active:
            # bumpless: the integrator takes up what open loop showed of the model's error
            self._lift.active = True
            if est.valid and math.isfinite(est.lag_s):
                ff_seen = control.lift_feedforward_s(cfg.feedforward, est.lift_m, zeta_open, nominal, x_ss,
                                                     delay_diff)
                self._lift.integral = est.lag_s - ff_seen
        error_rel = 0.0
        error_m = math.nan
        if est.valid and math.isfinite(prev_ref):
            error_m = prev_ref - est.lift_m
            error_rel = error_m / prev_ref
        gain = control.error_gain(abs(error_m) * 1e3 if math.isfinite(error_m) else 0.0)
        pi = control.pi_step(ff, error_rel, self._lift.integral, cfg.kp_lift_s, cfg.ki_lift_s, gain,
                             cfg.lag_min_s, cfg.lag_max_s)
        self._lift.integral = pi.integral
        lag = quantise_s_to_tick(pi.command)
        sol1_on = self._opening_angle(est, open_ref, open_meas, dps)
        sol1_off = self._closing_angle(est, zeta_close, close_ref, close_meas, lift_ref, sol1_on, lag, dps)
        self.closed_loop = True
        return self._command(cycle, sol1_on, lag, sol1_off, True, lift_ref, error_m, ff, pi.proportional, pi.integral,
                             open_ref if cfg.timing_control else None, close_ref if cfg.timing_control else None,
                             self._timing_saturated)

    def _opening_angle(self, est: EventEstimates, ref: float | None, meas: float, dps: float) -> float:
        """t1 = t_open,desired − δ̂1 (feedforward) + PI on the measured opening angle."""
        cfg = self.config
        if not cfg.timing_control or ref is None:
            return cfg.sol1_on_deg
        ff = ref - _or(self._delta1.value, est.delta1_hat_s) * dps
        loop = self._open
        if not loop.active:
            loop.active = True
            loop.integral = cfg.sol1_on_deg - ff
        lo, hi = self._sol1_on_range()
        return self._timing_pi(loop, ff, ref - meas if math.isfinite(meas) else 0.0, lo, hi)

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
                offset = _or(self._delta1.value, NOMINAL_DELTA1_S) * dps
            lo, hi = self._sol1_on_range()
            return lo + offset, hi + offset
        if quantity == "close_deg" and self._last is not None and math.isfinite(self._zeta_close):
            last = self._last
            lift_m = last.ref_lift_m if math.isfinite(last.ref_lift_m) else self.config.nominal.damper_height_m
            offset = (control.return_time_s(lift_m, self._zeta_close, self.config.nominal)
                      + _or(self._delta1_off.value, NOMINAL_DELTA1_OFF_S)) * dps
            lo = last.sol1_on_deg + (last.lag_s + 1.0e-3) * dps
            return lo + offset, last.sol1_on_deg + self._max_on_deg(dps) + offset
        return None

    def _closing_angle(self, est: EventEstimates, zeta_close: float, ref: float | None, meas: float,
                       lift_ref: float, sol1_on: float, lag_s: float, dps: float) -> float:
        """t5 = t_close,desired − t_r − δ̂1,off (feedforward) + PI on the measured closing angle."""
        cfg = self.config
        lo = sol1_on + (lag_s + 1.0e-3) * dps
        hi = sol1_on + self._max_on_deg(self._slowest_dps)
        if not cfg.timing_control or ref is None:
            return quantise_deg(min(max(sol1_on + cfg.sol1_duty_deg, lo), hi))
        t_r = control.return_time_s(lift_ref, zeta_close, cfg.nominal)
        ff = ref - (t_r + _or(self._delta1_off.value, est.delta1_off_hat_s)) * dps
        loop = self._close
        if not loop.active:
            loop.active = True
            last = self._last
            loop.integral = (last.sol1_off_deg if last is not None else sol1_on + cfg.sol1_duty_deg) - ff
        return self._timing_pi(loop, ff, ref - meas if math.isfinite(meas) else 0.0, lo, hi)

    def _timing_pi(self, loop: _Loop, ff: float, error_deg: float, lo: float, hi: float) -> float:
        """Timing PI on a crank-angle error, with the lift loop's anti-windup; a command held at
        a limit marks the event's timing saturated (its reference is out of reach)."""
        cfg = self.config
        out = control.pi_step(ff, error_deg, loop.integral, cfg.kp_timing, cfg.ki_timing, 1.0, lo, hi)
        loop.integral = out.integral
        self._timing_saturated |= out.saturated
        return quantise_deg(out.command)

    def _open_loop_command(self, cycle: int, lag_s: float) -> EventCommand:
        cfg = self.config
        lag = quantise_s_to_tick(lag_s)
        duty_deg = min(cfg.sol1_duty_deg, self._max_on_deg(self._slowest_dps))
        return self._command(cycle, cfg.sol1_on_deg, lag, cfg.sol1_on_deg + duty_deg, False, math.nan,
                             math.nan, math.nan, math.nan, math.nan)

    def _command(self, cycle: int, sol1_on: float, lag: float, sol1_off: float, closed: bool, ref: float,
                 error: float, ff: float, p: float, i: float, ref_open: float | None = None,
                 ref_close: float | None = None, saturated: bool = False) -> EventCommand:
        self._seq += 1
        cmd = EventCommand(
            header=Header(seq=self._seq, t_ns=self._stamp.t_ns, sample_t_ns=self._stamp.sample_t_ns, sender=self.sender),
            cycle=cycle,
            sol1_on_deg=quantise_deg(sol1_on),
            lag_s=lag,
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
        )
        self._last = cmd
        return cmd


def _or(value: float, fallback: float) -> float:
    return value if math.isfinite(value) else fallback


def _remember(values: list[float], value: float) -> None:
    if math.isfinite(value):
        values.append(value)
        del values[:-LEARN_EVENTS]


def _mean(values: list[float]) -> float:
    return sum(values) / len(values)


def cpu1_from_scenario(scenario: Scenario, nominal: NominalModel) -> Cpu1Core:
    """CPU1 configured by ``scenario``: mode, feedforward reading, references (SI)."""
    ctl = scenario.control
    return Cpu1Core(Cpu1Config(
        nominal=nominal,
        rpm=scenario.rpm,
        closed_loop=ctl.mode == "closed",
        feedforward=ctl.feedforward,
        identification_cycles=scenario.identification.cycles,
        identification_lag_s=scenario.identification.lag_ms * 1e-3,
        open_loop_lag_s=ctl.lag_ms * 1e-3,
        timing_control=ctl.timing_control,
        open_deg=ctl.open_deg,
        close_deg=ctl.close_deg,
        references=tuple(Reference(r.cycle, r.lift_mm * 1e-3, r.open_deg, r.close_deg) for r in scenario.references),
    ))


def warm_up() -> None:
    """Load the compiled COM kernels before the loop must keep up."""
    from common import com

    com.pulse_for_peak(1.1, 651.0, 0.005, 0.02, 0.01)
