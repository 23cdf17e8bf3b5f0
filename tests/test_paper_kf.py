"""`paper-kf`, the bench's better law: every built-in scenario in which a law commands meets
its expectations with it, and it beats the default law where the bench is weakest
(docs/laws.md)."""

from __future__ import annotations

import pytest
from test_paper import assert_meets_its_expectations, report_of

from common.scenario import builtin_names, load_scenario

CLOSED_LOOP = [name for name in builtin_names() if load_scenario(name).control.mode != "open"]
"""The built-in scenarios in which a law commands (in the others it is never asked)."""


@pytest.mark.parametrize("name", CLOSED_LOOP)
def test_every_closed_loop_built_in_scenario_meets_its_expectations_with_paper_kf(name: str) -> None:
    assert_meets_its_expectations(name, "paper-kf")


def _level(report: dict, ref_mm: float) -> dict:
    (level,) = [lv for lv in report["levels"] if lv["ref_mm"] == ref_mm]
    return level


@pytest.mark.parametrize("rpm", [1200, 5000])
def test_paper_kf_beats_the_default_law_at_6mm_and_in_lift_integral_3sigma(rpm: int) -> None:
    """Where the bench is weakest: the 6 mm level (short lags, where δ̂2's jitter is largest)
    and the lift integral's spread at 9 mm. Every step stays one-cycle."""
    paper, kf = (report_of(f"paper-steps-{rpm}", law) for law in ("paper", "paper-kf"))
    for metric in ("max_ss_abs_error_mm", "sigma3_mm"):
        assert _level(kf, 6.0)[metric] < _level(paper, 6.0)[metric], metric
    assert all(level["cycles_to_within_0p5mm"] in (None, 1) for level in kf["levels"])
    paper, kf = (report_of(f"paper-cl-{rpm}", law) for law in ("paper", "paper-kf"))
    for metric in ("area_sigma3_pct", "sigma3_mm"):
        assert max(g[metric] for g in kf["groups"]) < max(g[metric] for g in paper["groups"]), metric
