"""MIT-rule MRAS identification of ζ_o and ζ_c (docs/control.md §2.6, eqs. 8–19).

With J = ½e², e = x − x_m, the MIT rule is dζ̂/dt = γ e s with s = ∂x_m/∂ζ̂.
Run at the sample rate over a window with ζ̂ frozen, it becomes one update per
valve event, normalised: Δζ̂ = γ_n ∫e·s dt / ∫s² dt. The gain is high (0.12)
until five events in a row move ζ̂ by less than 0.01, then low (0.03) [P]. The high
gain may be set (``[identification] mras_gain``): the normalised step is a Gauss–Newton
step, so a gain of 1 would jump to the window's least-squares ζ̂ at once; 0.12 takes
16–17 events to 90 % of the way, 0.3 seven or eight.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from common import com

HIGH_GAIN = 0.12
LOW_GAIN = 0.03
CONVERGED_STEP = 0.01
CONVERGED_EVENTS = 5
ZETA_START = 1.8
ZETA_BOUNDS = (0.2, 5.0)


@dataclass(frozen=True)
class MrasState:
    """One identified damping ratio and its convergence bookkeeping."""

    zeta: float = ZETA_START
    small_steps: int = 0
    converged: bool = False
    events: int = 0


def window_step(zeta: float, omega_n: float, measured_y: np.ndarray, y0: float, v0: float,
                u_height: float, pulse_s: float, t_first_s: float, dt_s: float) -> float:
    """The normalised MIT step ∫e·s / ∫s² over one window (before the gain).

    The COM starts at rest state (y0, v0) at the window start; ``measured_y``
    are samples of y = x − x_e0 taken at t_first_s + k·dt_s after it.
    """
    n = measured_y.shape[0]
    if n < 3:
        return 0.0
    y_m = np.empty(n)
    s = np.empty(n)
    com.simulate(zeta, omega_n, y0, v0, u_height, pulse_s, t_first_s, dt_s, n, 4, y_m, s)
    e = measured_y - y_m
    ss = float(np.dot(s, s))
    if ss <= 0.0 or not math.isfinite(ss):
        return 0.0
    return float(np.dot(e, s)) / ss


def update(state: MrasState, step: float, high_gain: float = HIGH_GAIN) -> MrasState:
    """Apply one event's normalised step with the gain schedule (``high_gain`` until
    converged, then `LOW_GAIN`); returns the new state."""
    if not math.isfinite(step):
        return state
    gain = LOW_GAIN if state.converged else high_gain
    delta = gain * step
    zeta = min(max(state.zeta + delta, ZETA_BOUNDS[0]), ZETA_BOUNDS[1])
    small = state.small_steps + 1 if abs(delta) < CONVERGED_STEP else 0
    return MrasState(zeta=zeta, small_steps=small, converged=state.converged or small >= CONVERGED_EVENTS,
                     events=state.events + 1)
