"""Cycle-to-cycle variation of the actuator (docs/model.md §8).

Every draw comes from generators seeded by the plant's seed. Slow drifts are
Ornstein–Uhlenbeck processes in simulated time, x ← x e^{−Δt/τ} + σ√(1 − e^{−2Δt/τ}) N,
started from their stationary law; white terms are drawn once per event.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

OU_TAU_S = 30.0
DELAY_DIFF_SIGMA_S = 120e-6
SUPPLY_DRIFT_SIGMA = 0.02
DELAY_JITTER_S = 6e-6
SUPPLY_RIPPLE = 0.002
FRICTION_SIGMA = 0.20
COMMON_DELAY_JITTER_S = 50e-6
DELTA1_OFF_JITTER_S = 90e-6
SHORT_LAG_JITTER_S = 0.17e-3
SHORT_LAG_SCALE_S = 0.4e-3

N_EVENT_DRAWS = 7


@dataclass(frozen=True)
class EventVariation:
    """What varies in one event, as offsets and factors."""

    delta1_offset_s: float
    delta2_offset_s: float
    delta1_off_offset_s: float
    supply_factor: float
    friction_factor: float
    short_lag_normal: float
    """Standard normal scaled at the solenoid-2 edge by ``short_lag_sigma_s``."""


NO_VARIATION = EventVariation(0.0, 0.0, 0.0, 1.0, 1.0, 0.0)


def short_lag_sigma_s(lag_s: float, delta1_s: float) -> float:
    """σ of the δ2 interplay jitter: 0.17 ms · exp(−max(Δt_s − δ1, 0)/0.4 ms)."""
    return SHORT_LAG_JITTER_S * math.exp(-max(lag_s - delta1_s, 0.0) / SHORT_LAG_SCALE_S)


class VariationModel:
    """Seeded source of per-event variation: slow OU drifts and white jitter."""

    def __init__(self, seed: int, enabled: bool = True) -> None:
        self.enabled = enabled
        self._rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence([seed, 1])))
        start = self._rng.standard_normal(2)
        self._delay_diff_s = DELAY_DIFF_SIGMA_S * float(start[0])
        self._supply_drift = SUPPLY_DRIFT_SIGMA * float(start[1])
        self._last_t_s: float | None = None

    def draw(self, t_s: float) -> EventVariation:
        """Advance the drifts to ``t_s`` and draw this event's white terms."""
        z = self._rng.standard_normal(N_EVENT_DRAWS + 2)
        if self._last_t_s is not None:
            decay = math.exp(-(t_s - self._last_t_s) / OU_TAU_S)
            spread = math.sqrt(max(1.0 - decay * decay, 0.0))
            self._delay_diff_s = self._delay_diff_s * decay + DELAY_DIFF_SIGMA_S * spread * float(z[0])
            self._supply_drift = self._supply_drift * decay + SUPPLY_DRIFT_SIGMA * spread * float(z[1])
        self._last_t_s = t_s
        if not self.enabled:
            return NO_VARIATION
        w = z[2:]
        common = COMMON_DELAY_JITTER_S * float(w[0])
        return EventVariation(
            delta1_offset_s=0.5 * self._delay_diff_s + common + DELAY_JITTER_S * float(w[1]),
            delta2_offset_s=-0.5 * self._delay_diff_s + common + DELAY_JITTER_S * float(w[2]),
            delta1_off_offset_s=DELTA1_OFF_JITTER_S * float(w[3]),
            supply_factor=1.0 + self._supply_drift + SUPPLY_RIPPLE * float(w[4]),
            friction_factor=max(1.0 + FRICTION_SIGMA * float(w[5]), 0.0),
            short_lag_normal=float(w[6]),
        )
