"""The paper's control law, the bench's default (docs/control.md §3.3–3.7), and it as published.

``PaperLaw`` ("paper"): lift lag from the COM feedforward + PI with the error-dependent
gain and conditional-integration anti-windup (eqs. 22–24, 28, 29); solenoid-1 on angle
from the opening-timing feedforward t1 = t_open,desired − δ̂1 + PI; solenoid-1 off angle
from the closing feedforward t5 = t_close,desired − t_r − δ̂1,off + PI (eqs. 25, 30).
Bumpless transfer: each integrator starts where open loop left its command. The detected
delays are filtered over events before the feedforwards use them (α = 0.2, §3.3): the
bench's addition, which took the 6 mm error at 5000 r/min under the paper's bar (§5.1).

``PaperRawLaw`` ("paper-raw"): the same law with each event's delays used as detected
(α = 1), as the paper describes it.

``PaperKfLaw`` ("paper-kf"): the same law with the delays and the supply pressure tracked by
Kalman filters (``control.DriftFilter``) that drift in time and learn each event's noise from
what they see: heavy filtering where a delay's jitter is large (short lags), light where it
is small and more time passes per event (low speeds).

The numerics are in ``control.py``; the references, the mode logic and the limits are the
core's (``law.py`` says who does what).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from common.messages import EventEstimates
from common.quantities import LAG_CONTROL_MS
from common.timebase import cycle_period_s, quantise_deg, quantise_s_to_tick
from services.cpu1_event import control
from services.cpu1_event.law import Law, LawCommand, LawEvent, LawSetup

NOMINAL_DELAY_DIFF_S = 2.5e-3
"""δ1 − δ2 by design (3.5 − 1.0 ms), until an event has shown the real one."""


@dataclass
class _Loop:
    integral: float = 0.0
    active: bool = False


class PaperLaw(Law):
    """Feedforward + PI on lift, opening and closing timing, on filtered delays [P, §3.3 B]."""

    kp_lift_s = 0.06e-3
    ki_lift_s = 0.4e-3
    """PI gains on the relative lift error (e in units of x_ref, output in s) [P]."""
    lag_min_s = LAG_CONTROL_MS.low * 1e-3
    lag_max_s = LAG_CONTROL_MS.high * 1e-3
    """The lift PI's anti-windup limits: the lags CPU1 may command (2.5 and 8 ms, exactly)."""
    delay_filter_alpha = 0.2
    """Weight of the newest event in the filtered delays (1 = raw, as the paper)."""
    kp_timing = 0.05
    ki_timing = 0.2
    """Timing PI gains, crank degree per crank degree of error."""

    def __init__(self, setup: LawSetup) -> None:
        super().__init__(setup)
        self._lift = _Loop()
        self._open = _Loop()
        self._close = _Loop()
        self._delay_diff, self._delta1, self._delta1_off = (self._new_filter("delay") for _ in range(3))
        self._supply = self._new_filter("supply")
        self._timing_saturated = False

    def _new_filter(self, quantity: str) -> control.EventFilter | control.DriftFilter | None:
        """The filter over events of a detected delay (``"delay"``) or of the supply pressure
        (``"supply"``); None: the event's own value is used."""
        return control.EventFilter(self.delay_filter_alpha) if quantity == "delay" else None

    def observe(self, estimates: EventEstimates) -> None:
        """Filter the delays (and the supply pressure, where filtered) of every measured event, open loop too."""
        if estimates.valid:
            period_s = cycle_period_s(estimates.rpm) if estimates.rpm > 0.0 else math.nan
            self._delay_diff.update(estimates.delta1_hat_s - estimates.delta2_hat_s, period_s)
            self._delta1.update(estimates.delta1_hat_s, period_s)
            self._delta1_off.update(estimates.delta1_off_hat_s, period_s)
            if self._supply is not None:
                self._supply.update(estimates.supply_pa, period_s)

    def command(self, event: LawEvent) -> LawCommand:
        setup, est = self.setup, event.estimates
        nominal = setup.nominal
        self._timing_saturated = False
        delay_diff = control.finite_or(self._delay_diff.value, est.delta1_hat_s - est.delta2_hat_s if est.valid else
                         NOMINAL_DELAY_DIFF_S)
        supply = self._supply.value if self._supply is not None else est.supply_pa
        supply = supply if math.isfinite(supply) else nominal.supply_pressure_pa
        x_ss = (nominal.piston_area_m2 * supply + nominal.cap_area_m2 * nominal.oil_pressure_pa
                - nominal.spring_preload_n) / nominal.spring_rate_n_m
        ff = control.lift_feedforward_s(setup.feedforward, event.lift_ref_m, event.zeta_open, nominal, x_ss,
                                        delay_diff)
        last = event.last
        prev_ref = last.ref_lift_m if last is not None and last.closed_loop else math.nan
        if not self._lift.active:
            # bumpless: the integrator takes up what open loop showed of the model's error
            self._lift.active = True
            if est.valid and math.isfinite(est.lag_s):
                ff_seen = control.lift_feedforward_s(setup.feedforward, est.lift_m, event.zeta_open, nominal, x_ss,
                                                     delay_diff)
                self._lift.integral = est.lag_s - ff_seen
        error_rel = 0.0
        error_m = math.nan
        if est.valid and math.isfinite(prev_ref):
            error_m = prev_ref - est.lift_m
            error_rel = error_m / prev_ref
        gain = control.error_gain(abs(error_m) * 1e3 if math.isfinite(error_m) else 0.0)
        pi = control.pi_step(ff, error_rel, self._lift.integral, self.kp_lift_s, self.ki_lift_s, gain,
                             self.lag_min_s, self.lag_max_s)
        self._lift.integral = pi.integral
        lag = quantise_s_to_tick(pi.command)
        sol1_on = self._opening_angle(event, est.open_deg if est.valid else math.nan)
        sol1_off = self._closing_angle(event, est.close_deg if est.valid else math.nan, sol1_on, lag)
        return LawCommand(sol1_on, lag, sol1_off, self._timing_saturated, error_m, ff, pi.proportional, pi.integral)

    def _opening_angle(self, event: LawEvent, meas: float) -> float:
        """t1 = t_open,desired − δ̂1 (feedforward) + PI on the measured opening angle."""
        ref = event.open_ref_deg
        if ref is None:
            return self.setup.sol1_on_deg
        ff = ref - control.finite_or(self._delta1.value, event.estimates.delta1_hat_s) * event.deg_per_s
        loop = self._open
        if not loop.active:
            loop.active = True
            loop.integral = self.setup.sol1_on_deg - ff
        lo, hi = event.sol1_on_range_deg
        return self._timing_pi(loop, ff, ref - meas if math.isfinite(meas) else 0.0, lo, hi)

    def _closing_angle(self, event: LawEvent, meas: float, sol1_on: float, lag_s: float) -> float:
        """t5 = t_close,desired − t_r − δ̂1,off (feedforward) + PI on the measured closing angle."""
        dps = event.deg_per_s
        lo = sol1_on + (lag_s + 1.0e-3) * dps
        hi = sol1_on + event.max_on_deg
        ref = event.close_ref_deg
        if ref is None:
            return quantise_deg(min(max(sol1_on + self.setup.sol1_duty_deg, lo), hi))
        t_r = control.return_time_s(event.lift_ref_m, event.zeta_close, self.setup.nominal)
        ff = ref - (t_r + control.finite_or(self._delta1_off.value, event.estimates.delta1_off_hat_s)) * dps
        loop = self._close
        if not loop.active:
            loop.active = True
            last = event.last
            loop.integral = (last.sol1_off_deg if last is not None else sol1_on + self.setup.sol1_duty_deg) - ff
        return self._timing_pi(loop, ff, ref - meas if math.isfinite(meas) else 0.0, lo, hi)

    def _timing_pi(self, loop: _Loop, ff: float, error_deg: float, lo: float, hi: float) -> float:
        """Timing PI on a crank-angle error, with the lift loop's anti-windup; a command held at
        a limit marks the event's timing saturated (its reference is out of reach)."""
        out = control.pi_step(ff, error_deg, loop.integral, self.kp_timing, self.ki_timing, 1.0, lo, hi)
        loop.integral = out.integral
        self._timing_saturated |= out.saturated
        return quantise_deg(out.command)


class PaperRawLaw(PaperLaw):
    """The paper's law as published: each event's detected delays used as they come (α = 1)."""

    delay_filter_alpha = 1.0


class PaperKfLaw(PaperLaw):
    """The paper's law on delays and supply pressure tracked by Kalman filters that learn their noise."""

    delay_drift_per_sqrt_s = 15e-6
    """How far the actuator's delays wander in one second (random-walk spread, s/√s)."""
    supply_drift_per_sqrt_s = 0.0025
    """How far the supply pressure wanders in one second, relative to its nominal value (1/√s)."""

    def _new_filter(self, quantity: str) -> control.DriftFilter:
        if quantity == "delay":
            return control.DriftFilter(self.delay_drift_per_sqrt_s)
        return control.DriftFilter(self.supply_drift_per_sqrt_s * self.setup.nominal.supply_pressure_pa)
