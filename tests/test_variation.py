"""Cycle-to-cycle variation (services/plant_bench/variation.py) against its statistics.

Oracles: the variances and correlations the model's table gives (δ1 − δ2 drift σ 120 µs,
supply drift 2 %, white jitter 6 µs, common-mode 50 µs, δ1,off 90 µs, supply ripple 0.2 %,
friction 20 %, an Ornstein–Uhlenbeck drift with τ = 30 s), estimated over thousands of
independently seeded models and held to five standard errors; hand-worked points of the
short-lag jitter law.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.plant_bench import variation
from services.plant_bench.variation import NO_VARIATION, VariationModel, short_lag_sigma_s

N = 4000
"""Independent models (seeds) per statistic: a standard deviation to ~1.1 % (one standard error)."""


def _draws(times_s: tuple[float, ...], seeds=range(N)) -> list[list[variation.EventVariation]]:
    """For each seed, the draws of one model at ``times_s``."""
    out = []
    for seed in seeds:
        model = VariationModel(seed)
        out.append([model.draw(t) for t in times_s])
    return out


def _std_within(samples: np.ndarray, sigma: float) -> None:
    """The sample standard deviation agrees with ``sigma`` within five standard errors."""
    n = samples.shape[0]
    assert abs(np.std(samples) - sigma) < 5.0 * sigma / math.sqrt(2.0 * n), (np.std(samples), sigma)


@pytest.fixture(scope="module")
def at_start():
    return [d[0] for d in _draws((0.0,))]


def test_the_first_event_draws_the_drifts_from_their_stationary_law_and_the_white_terms(at_start):
    d1 = np.array([v.delta1_offset_s for v in at_start])
    d2 = np.array([v.delta2_offset_s for v in at_start])
    # δ1 − δ2: the drift (σ 120 µs) and two independent 6 µs jitters; the common mode cancels
    _std_within(d1 - d2, math.hypot(120e-6, math.sqrt(2.0) * 6e-6))
    # δ1 + δ2: twice the 50 µs common mode and the two jitters; the drift cancels
    _std_within(d1 + d2, math.hypot(2.0 * 50e-6, math.sqrt(2.0) * 6e-6))
    # each: half the drift, the common mode, its own jitter
    _std_within(d1, math.sqrt(60e-6**2 + 50e-6**2 + 6e-6**2))
    _std_within(np.array([v.delta1_off_offset_s for v in at_start]), 90e-6)
    _std_within(np.array([v.supply_factor for v in at_start]), math.hypot(0.02, 0.002))
    _std_within(np.array([v.short_lag_normal for v in at_start]), 1.0)
    for values in (d1, d2, np.array([v.supply_factor for v in at_start]) - 1.0):
        assert abs(np.mean(values)) < 5.0 * np.std(values) / math.sqrt(N)


def test_the_terms_of_an_event_are_independent_but_for_the_shared_delay_terms():
    """δ1 and δ2 share the common mode (+50²) and the drift with opposite halves (−60²):
    correlation (2500 − 3600) µs² / (78.3 µs)²; every other pair is uncorrelated, at the first
    event and at one 300 s later (the drifts then mostly new draws)."""
    names = ("delta1_offset_s", "delta2_offset_s", "delta1_off_offset_s", "supply_factor", "friction_factor",
             "short_lag_normal")
    expected = np.eye(len(names))
    sigma = math.sqrt(60e-6**2 + 50e-6**2 + 6e-6**2)
    expected[0, 1] = expected[1, 0] = (50e-6**2 - 60e-6**2) / sigma**2
    draws = _draws((0.0, 300.0))
    for k in (0, 1):
        corr = np.corrcoef(np.array([[getattr(d[k], name) for name in names] for d in draws]).T)
        assert np.max(np.abs(corr - expected)) < 5.0 / math.sqrt(N), (k, np.round(corr - expected, 3))


def test_friction_varies_by_20_percent_and_is_never_negative(at_start):
    friction = np.array([v.friction_factor for v in at_start])
    assert friction.min() >= 0.0
    assert abs(np.mean(friction) - 1.0) < 5.0 * 0.2 / math.sqrt(N)
    _std_within(friction, 0.2)  # a 5σ draw below zero is clipped: too rare to show here


def test_the_drifts_are_ornstein_uhlenbeck_with_a_30_s_time_constant():
    """Stationary: the same spread at every time; correlated e^(−Δt/τ) over Δt."""
    draws = _draws((0.0, 0.1, 30.0, 300.0))
    diff = np.array([[v.delta1_offset_s - v.delta2_offset_s for v in d] for d in draws])
    supply = np.array([[v.supply_factor for v in d] for d in draws])
    sigma_diff = math.hypot(120e-6, math.sqrt(2.0) * 6e-6)
    for k in range(4):
        _std_within(diff[:, k], sigma_diff)
        _std_within(supply[:, k], math.hypot(0.02, 0.002))
    # correlation of the drift part: e^(−Δt/30 s) scaled by the drift's share of the variance
    share_diff = 120e-6**2 / sigma_diff**2
    share_supply = 0.02**2 / (0.02**2 + 0.002**2)
    standard_error = 1.0 / math.sqrt(N)
    for (a, b), dt in (((0, 1), 0.1), ((1, 2), 29.9), ((2, 3), 270.0)):
        expected = math.exp(-dt / 30.0)
        assert abs(np.corrcoef(diff[:, a], diff[:, b])[0, 1] - share_diff * expected) < 5.0 * standard_error, dt
        assert abs(np.corrcoef(supply[:, a], supply[:, b])[0, 1] - share_supply * expected) < 5.0 * standard_error


def test_the_white_terms_are_new_every_event():
    draws = _draws((0.0, 0.1))
    for name in ("delta1_off_offset_s", "friction_factor", "short_lag_normal"):
        first = np.array([getattr(d[0], name) for d in draws])
        second = np.array([getattr(d[1], name) for d in draws])
        assert abs(np.corrcoef(first, second)[0, 1]) < 5.0 / math.sqrt(N), name


def test_a_seed_gives_the_same_draws_and_another_seed_others():
    a, b, c = (_draws((0.0, 0.1, 5.0), seeds=[seed]) for seed in (7, 7, 8))
    assert a == b and a != c


def test_without_noise_nothing_varies_yet_the_drifts_go_on():
    """A model switched off draws nothing visible, but its drifts keep their own course, so the
    seeded sequence of an enabled model with the same seed is not shifted by it."""
    quiet, loud = VariationModel(3, enabled=False), VariationModel(3)
    for t in (0.0, 0.1, 0.2, 40.0):
        assert quiet.draw(t) == NO_VARIATION
        loud.draw(t)
    assert (quiet._delay_diff_s, quiet._supply_drift) == (loud._delay_diff_s, loud._supply_drift)
    assert NO_VARIATION == variation.EventVariation(0.0, 0.0, 0.0, 1.0, 1.0, 0.0)


def test_the_short_lag_jitter_law_at_hand_worked_points():
    """σ = 0.17 ms while the lag is within δ1, then e-folding every 0.4 ms of lag past it."""
    assert short_lag_sigma_s(3.0e-3, 3.5e-3) == pytest.approx(0.17e-3, rel=1e-12)
    assert short_lag_sigma_s(3.5e-3, 3.5e-3) == pytest.approx(0.17e-3, rel=1e-12)
    assert short_lag_sigma_s(3.9e-3, 3.5e-3) == pytest.approx(0.17e-3 / math.e, rel=1e-12)
    assert short_lag_sigma_s(5.0e-3, 3.5e-3) == pytest.approx(0.17e-3 * math.exp(-3.75), rel=1e-12)
