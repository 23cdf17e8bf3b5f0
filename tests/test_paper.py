"""The paper's protocols, run in full in process: every built-in scenario meets its
expectations (the paper's bars, docs/control.md §4), and closed loop beats open loop."""

from __future__ import annotations

from dataclasses import replace
from functools import lru_cache

import pytest

from common.scenario import builtin_names, load_scenario
from valvebench.report import compute_report
from valvebench.runner import run_inproc


@lru_cache(maxsize=None)
def report_of(name: str, law: str = "paper") -> dict:
    scenario = load_scenario(name)
    scenario = replace(scenario, control=replace(scenario.control, law=law))
    result = run_inproc(scenario)
    return compute_report(result.cycles, scenario, {**result.run_info(), "seed": scenario.seed})


def assert_meets_its_expectations(name: str, law: str) -> None:
    report = report_of(name, law)
    assert report["law"] == law
    failed = [e for e in report["expectations"] if not e["passed"]]
    assert report["expectations"] and not failed, failed


@pytest.mark.parametrize("name", builtin_names())
def test_every_built_in_scenario_meets_its_expectations(name: str) -> None:
    assert_meets_its_expectations(name, "paper")


@pytest.mark.parametrize("rpm", [1200, 5000])
def test_closed_loop_lift_3sigma_at_9mm_is_at_most_0p45_and_30pct_below_open_loop(rpm: int) -> None:
    open_loop = max(g["sigma3_mm"] for g in report_of(f"paper-ol-{rpm}")["groups"])
    closed_loop = max(g["sigma3_mm"] for g in report_of(f"paper-cl-{rpm}")["groups"])
    assert closed_loop <= 0.45
    assert closed_loop <= 0.7 * open_loop, (closed_loop, open_loop)
