"""CPU1 numerics: feedforward and PI laws, once per valve event (docs/control.md §3).

Lift feedforward (eqs. 22–24, 28), two readings of the paper:
- "first": the first-order approximation, peak assumed where the pulse ends,
  Δt_ff = −ln(1 − x_d/x_ss)/â_o with â_o the COM's dominant pole (eqs. 20–21);
- "exact": the pulse whose second-order COM peak is x_d, found numerically.
Then Δt_s,ff = Δt_ff + δ̂1 − δ̂2, with δ̂1 − δ̂2 filtered over events (see
``DelayFilter``).

Closing feedforward (eqs. 25, 30): t_r = ln((x_act − x_e0)/(x_h − x_e0))/â_c,
t5,ff = t_close,desired − t_r − δ̂1,off.

PI with error-dependent gains and conditional-integration anti-windup (eq. 29).
Pure functions; no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from common import com
from common.params import NominalModel


def lift_feedforward_s(reading: str, x_d_m: float, zeta_open: float, nominal: NominalModel, x_ss_m: float,
                       delay_diff_s: float) -> float:
    """Lag Δt_s,ff = Δt_ff + (δ̂1 − δ̂2) that gives lift ``x_d_m`` according to the COM (eqs. 22–24, 28)."""
    wn = nominal.omega_n_rad_s
    x_e0 = nominal.x_e0_m
    if reading == "first":
        a = com.dominant_pole(zeta_open, wn)
        ratio = min(x_d_m / x_ss_m, 0.999)
        pulse = -math.log(1.0 - ratio) / a
    elif reading == "exact":
        pulse = com.pulse_for_peak(zeta_open, wn, -x_e0, x_ss_m - x_e0, x_d_m - x_e0)
    else:
        raise ValueError(f"unknown feedforward reading {reading!r}: use 'first' or 'exact'")
    return pulse + delay_diff_s


def return_time_s(x_act_m: float, zeta_close: float, nominal: NominalModel) -> float:
    """First-order return time from lift ``x_act_m`` down to the damper height (eq. 25)."""
    x_e0 = nominal.x_e0_m
    a = com.dominant_pole(zeta_close, nominal.omega_n_rad_s)
    x = max(x_act_m, nominal.damper_height_m + 1e-6)
    return math.log((x - x_e0) / (nominal.damper_height_m - x_e0)) / a


def error_gain(error_abs_mm: float) -> float:
    """g(|e|) = min(2, 0.5 + |e_mm|/0.5): gains grow with the error [P]."""
    return min(2.0, 0.5 + error_abs_mm / 0.5)


@dataclass(frozen=True)
class PiOutput:
    """One PI evaluation: the command, its parts and the new integrator."""

    command: float
    proportional: float
    integral: float
    saturated: bool


def pi_step(feedforward: float, error: float, integral: float, kp: float, ki: float, gain: float,
            lo: float, hi: float) -> PiOutput:
    """u = ff + g·Kp·e + I, I ← I + w·g·Ki·e, w = 1 only if u stays inside [lo, hi].

    Conditional integration is the anti-windup of the paper: the integrator
    freezes while the composite command would leave its bounds.
    """
    p = gain * kp * error
    candidate = integral + gain * ki * error
    u = feedforward + p + candidate
    saturated = not (lo <= u <= hi)
    new_integral = integral if saturated else candidate
    u = min(max(feedforward + p + new_integral, lo), hi)
    return PiOutput(command=u, proportional=p, integral=new_integral, saturated=saturated)


@dataclass
class EventFilter:
    """Exponential filter over events of a detected delay, for the feedforwards.

    The delays drift slowly (τ ≈ 30 s) but each event also carries white
    jitter: δ2 up to σ ≈ 60 µs at short lags (near 6 mm), δ1,off σ ≈ 90 µs,
    a common-mode δ1, δ2 jitter of 50 µs. Fed raw into the next command, the
    previous event's jitter is added to it and the variance doubles; filtered,
    the drift is kept and the jitter averaged out.
    """

    alpha: float = 0.2
    value: float = math.nan

    def update(self, sample: float, period_s: float = math.nan) -> float:
        """Take one event's value (NaN: none); return the filtered value. ``period_s``, the
        time since the last event, is not used: the weight is per event."""
        if math.isfinite(sample):
            self.value = sample if not math.isfinite(self.value) else self.value + self.alpha * (sample - self.value)
        return self.value


@dataclass
class DriftFilter:
    """Scalar Kalman filter of a quantity that drifts in time, seen through per-event noise
    whose variance is not known and changes with the operating point.

    Model: the quantity is a random walk, ``drift_per_sqrt_s`` its spread after one second;
    each event's sample adds white noise. The noise variance R is learnt from the
    innovations ν (sample − estimate), whose variance is P + R: an exponential mean of ν²
    with weight ``innovation_weight`` per event, less P. The gain K = P/(P + R) is then small
    where the samples are noisy (δ̂2 at short lags: at 6 mm its jitter dominates) and large
    where they are clean and the drift shows (long lags, slow speeds: more time passes per
    event). An `EventFilter` uses one weight for both.
    """

    drift_per_sqrt_s: float
    innovation_weight: float = 0.02
    value: float = math.nan
    variance: float = 0.0
    """P: the estimate's variance."""
    innovation_variance: float = math.nan

    def update(self, sample: float, period_s: float) -> float:
        """Take one event's value (NaN: none), ``period_s`` after the last; return the estimate."""
        if not math.isfinite(sample):
            return self.value
        if not math.isfinite(self.value):
            self.value, self.variance = sample, 0.0
            return self.value
        self.variance += self.drift_per_sqrt_s ** 2 * max(period_s, 0.0) if math.isfinite(period_s) else 0.0
        nu = sample - self.value
        s = self.innovation_variance
        self.innovation_variance = nu * nu if not math.isfinite(s) else s + self.innovation_weight * (nu * nu - s)
        noise = max(self.innovation_variance - self.variance, 1e-3 * self.innovation_variance, 1e-30)
        gain = self.variance / (self.variance + noise)
        self.value += gain * nu
        self.variance *= 1.0 - gain
        return self.value


def next_event_rpm(now: float, before: float, earlier: float) -> float:
    """The engine speed one event on, from the speeds read at the last three events.

    A speed that changed the same way over the last two events is a ramp: it goes on by the
    smaller of the two changes. A change the event before did not share is a step (or a
    turn) and is not carried on: the speed stays ``now``. Carried on blindly, a step down
    from 5000 to 2500 r/min was predicted as 1250 r/min for the next event, whose solenoid-1
    off angle then fell short. The prediction is at least ½·``now`` (a fast deceleration is not
    carried on to a stop); it cannot exceed 2·``now``, the step being less than ``before``. NaN
    speeds (not read yet) carry nothing on.
    """
    change, change_before = now - before, before - earlier
    if not (math.isfinite(change) and math.isfinite(change_before)) or change * change_before <= 0.0:
        return now
    step = change if abs(change) <= abs(change_before) else change_before
    return max(now + step, 0.5 * now)


def finite_or(value: float, fallback: float) -> float:
    """``value``, or ``fallback`` where it is NaN or infinite (a filter with no sample yet)."""
    return value if math.isfinite(value) else fallback
