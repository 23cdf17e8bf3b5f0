"""Batch-run reports (valvebench/report.py) on synthetic cycle columns with known answers."""

from __future__ import annotations

import csv
import json
import math
import threading
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common.scenario import Scenario, parse_scenario
from valvebench.report import (
    compute_report,
    paper_figures,
    paper_max_ss_abs_error_mm,
    write_cycles_csv,
    write_cycles_parquet,
    write_outputs,
    write_plots,
    write_summary,
)
from valvebench.runner import CYCLE_COLUMNS

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"

RUN_INFO = {
    "sim_s": 10.0,
    "wall_s": 2.0,
    "rtf": 5.0,
    "seed": 1,
    "transport": "inproc",
    "deadline_misses": 0,
    "interlock_trips": 0,
    "rejected_messages": 0,
    "versions": {"valvebench": "0.1.0", "numpy": np.__version__},
}

# 20 identification cycles, 9.0 mm for 41 cycles (20-60), 6.0 mm for 39 cycles (61-99).
STEPS_TOML = """
name = "synthetic-steps"
description = "Two closed-loop levels with known figures."
rpm = 1200
cycles = 100

[identification]
cycles = 20

[[reference]]
cycle = 20
lift_mm = 9.0

[[reference]]
cycle = {second_step}
lift_mm = 6.0
{expect}
"""


def steps_scenario(expect: str = "", second_step: int = 61) -> Scenario:
    return parse_scenario(STEPS_TOML.format(expect=expect, second_step=second_step), source="<test>")


def expect(metric: str, ref_mm: float | None = None, max: float | None = None, min: float | None = None) -> str:
    """One ``[[expect]]`` table."""
    lines = ["", "[[expect]]", f'metric = "{metric}"']
    lines += [f"{key} = {value}" for key, value in (("ref_mm", ref_mm), ("max", max), ("min", min)) if value is not None]
    return "\n".join(lines) + "\n"


def blank_group(n_cycles: int, group: int = 0) -> dict[str, np.ndarray]:
    """All columns of ``valvebench.runner``, open loop, lift 9 mm, ζ̂ constant, 40 °C oil."""
    columns = {name: np.full(n_cycles, math.nan) for name in CYCLE_COLUMNS}
    columns.update(
        group=np.full(n_cycles, group),
        cycle=np.arange(n_cycles),
        closed_loop=np.zeros(n_cycles, dtype=bool),
        valid=np.ones(n_cycles, dtype=bool),
        lift_mm=np.full(n_cycles, 9.0),
        true_lift_mm=np.full(n_cycles, 9.0),
        area_mm_ms=np.full(n_cycles, 100.0),
        lag_ms=np.full(n_cycles, 5.0),
        zeta_o_hat=np.full(n_cycles, 1.0),
        zeta_c_hat=np.full(n_cycles, 1.2),
        zeta_o_converged=np.ones(n_cycles, dtype=bool),
        zeta_c_converged=np.ones(n_cycles, dtype=bool),
        zeta_o_true=np.full(n_cycles, 0.95),
        zeta_c_true=np.full(n_cycles, 1.0),
        oil_temp_c=np.full(n_cycles, 40.0),
        rpm=np.full(n_cycles, 1200.0),
    )
    return columns


def set_level(columns: dict[str, np.ndarray], first: int, stop: int, ref_mm: float, lift_mm: list[float]) -> None:
    """Close the loop on cycles ``first … stop − 1`` at ``ref_mm``; ``lift_mm`` starts the level."""
    columns["closed_loop"][first:stop] = True
    columns["ref_mm"][first:stop] = ref_mm
    columns["lift_mm"][first:stop] = ref_mm
    columns["lift_mm"][first : first + len(lift_mm)] = lift_mm


def finish(columns: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    columns["error_mm"] = columns["ref_mm"] - columns["lift_mm"]
    return columns


def steps_cycles() -> dict[str, np.ndarray]:
    """The known-answer run of STEPS_TOML.

    9.0 mm level (cycles 20-60): +0.6 mm for 2 cycles, exact, then from its 10th cycle
    (steady state, 32 cycles) the lift alternates 9.1 / 8.9 mm and the lift integral
    102 / 98 mm·ms. 6.0 mm level (61-99): within 0.5 mm except its 5th cycle (+0.8 mm).
    ζ̂_o: 2.0, 1.6, 1.3, 1.05, 0.95, 1.15, then 1.0 to the end of identification, 3.0 after.
    """
    columns = blank_group(100)
    set_level(columns, 20, 61, 9.0, [9.6, 9.6])
    columns["lift_mm"][29:61] = 9.0 + 0.1 * (-1.0) ** np.arange(32)
    columns["area_mm_ms"][29:61] = 100.0 + 2.0 * (-1.0) ** np.arange(32)
    set_level(columns, 61, 100, 6.0, [6.0, 6.2, 5.7, 6.4, 6.8])
    columns["zeta_o_hat"][:] = 1.0
    columns["zeta_o_hat"][:6] = [2.0, 1.6, 1.3, 1.05, 0.95, 1.15]
    columns["zeta_o_hat"][20:] = 3.0
    return finish(columns)


@pytest.fixture
def steps_report() -> dict:
    return compute_report(steps_cycles(), steps_scenario(), RUN_INFO)


# --- levels ---------------------------------------------------------------------------------


def test_levels_are_the_closed_loop_reference_segments(steps_report: dict) -> None:
    levels = steps_report["levels"]
    assert [(level["ref_mm"], level["first_cycle"], level["n_cycles"]) for level in levels] == [
        (9.0, 20, 41),
        (6.0, 61, 39),
    ]
    assert [level["entered_from_open_loop"] for level in levels] == [True, False]
    assert [level["n_ss_cycles"] for level in levels] == [32, 30]
    assert [level["n_invalid_cycles"] for level in levels] == [0, 0]


def test_cycles_to_within_needs_five_cycles_in_a_row(steps_report: dict) -> None:
    nine, six = steps_report["levels"]
    assert nine["cycles_to_within_0p5mm"] == 3  # two cycles 0.6 mm off
    assert six["cycles_to_within_0p5mm"] == 6  # its first four are within, the fifth is not


def test_steady_state_statistics_of_a_level(steps_report: dict) -> None:
    nine = steps_report["levels"][0]
    sample_std = 0.1 * math.sqrt(32 / 31)  # ±0.1 mm around the mean, 32 values, ddof = 1
    assert nine["max_ss_abs_error_mm"] == pytest.approx(0.1)
    assert nine["mean_mm"] == pytest.approx(9.0)
    assert nine["sigma3_mm"] == pytest.approx(3 * sample_std)
    assert nine["area_sigma3_pct"] == pytest.approx(100 * 3 * 2.0 * math.sqrt(32 / 31) / 100.0)
    six = steps_report["levels"][1]
    assert six["max_ss_abs_error_mm"] == pytest.approx(0.0)  # the +0.8 mm cycle is before steady state
    assert six["sigma3_mm"] == pytest.approx(0.0)
    assert six["area_sigma3_pct"] == pytest.approx(0.0)


def test_a_level_never_reached_or_too_short_reports_none_with_the_reason() -> None:
    columns = blank_group(100)
    set_level(columns, 20, 95, 9.0, [10.0] * 75)  # 1 mm off throughout
    set_level(columns, 95, 100, 6.0, [])  # 5 cycles: no steady state
    report = compute_report(finish(columns), steps_scenario(second_step=95), RUN_INFO)
    off, short = report["levels"]
    assert off["cycles_to_within_0p5mm"] is None
    assert "never within 0.5 mm" in off["unevaluated"]["cycles_to_within_0p5mm"]
    assert off["max_ss_abs_error_mm"] == pytest.approx(1.0)
    assert short["cycles_to_within_0p5mm"] == 1
    assert short["n_ss_cycles"] == 0
    assert [short[key] for key in ("max_ss_abs_error_mm", "mean_mm", "sigma3_mm", "area_sigma3_pct")] == [None] * 4
    assert "the level has 5 cycles" in short["unevaluated"]["max_ss_abs_error_mm"]


def test_an_unmeasured_cycle_is_an_error_of_the_whole_reference_and_leaves_the_statistics() -> None:
    columns = blank_group(100)
    set_level(columns, 20, 61, 9.0, [])
    set_level(columns, 61, 100, 6.0, [])
    columns["valid"][21] = False  # second cycle of the 9 mm level: not within
    columns["lift_mm"][40] = math.nan  # steady state: the valve did not open
    columns["valid"][41] = False
    columns["lift_mm"][41] = 20.0  # an invalid event's lift is not used
    report = compute_report(finish(columns), steps_scenario(), RUN_INFO)
    nine, six = report["levels"]
    assert nine["n_invalid_cycles"] == 3
    assert nine["valid_fraction"] == pytest.approx(38 / 41)
    assert nine["cycles_to_within_0p5mm"] == 3
    assert nine["max_ss_abs_error_mm"] == 9.0  # not a missing sample: the full reference
    assert nine["mean_mm"] == 9.0  # the statistics are over what was measured
    assert six["valid_fraction"] == 1.0
    implied = report["expectations"][-1]
    assert implied["metric"] == "valid_fraction" and implied["implied"] is True
    assert implied["values"] == pytest.approx([38 / 41, 1.0]) and implied["passed"] is False
    assert report["passed"] is False


def test_a_level_the_controller_never_ran_in_closed_loop_fails() -> None:
    columns = blank_group(100)  # open loop throughout, lift 9 mm: what a 9 mm reference asks, by chance
    report = compute_report(finish(columns), steps_scenario(expect("max_ss_abs_error_mm", ref_mm=9, max=0.5)),
                            RUN_INFO)
    nine, six = report["levels"]
    assert (nine["n_open_loop_cycles"], nine["valid_fraction"]) == (41, 0.0)
    assert nine["max_ss_abs_error_mm"] == 0.0 and six["max_ss_abs_error_mm"] == 3.0
    assert [result["passed"] for result in report["expectations"]] == [True, False]
    assert report["passed"] is False


def test_levels_are_the_schedule_of_group_zero_and_count_open_loop_cycles() -> None:
    first = blank_group(100)
    set_level(first, 20, 50, 9.0, [])
    set_level(first, 51, 61, 9.0, [])  # cycle 50 fell back to open loop
    set_level(first, 61, 100, 6.0, [])
    other = blank_group(100, group=1)
    set_level(other, 20, 100, 7.0, [])
    cycles = {name: np.concatenate([other[name], first[name]]) for name in CYCLE_COLUMNS}
    report = compute_report(finish(cycles), steps_scenario(), RUN_INFO)
    assert [(level["ref_mm"], level["first_cycle"], level["n_cycles"], level["n_open_loop_cycles"])
            for level in report["levels"]] == [(9.0, 20, 41, 1), (6.0, 61, 39, 0)]
    assert report["levels"][0]["valid_fraction"] == pytest.approx(40 / 41)
    assert report["groups"] == []


# --- statistics groups ----------------------------------------------------------------------

STATISTICS_TOML = """
name = "synthetic-statistics"
rpm = 5000
cycles = 40

[identification]
cycles = 20

[control]
mode = "{mode}"

{reference}

[statistics]
groups = 2
cycles = 10
settle_cycles = 5
{expect}
"""


def statistics_scenario(mode: str = "open", expect: str = "") -> Scenario:
    reference = "[[reference]]\ncycle = 20\nlift_mm = 9.0" if mode == "closed" else ""
    return parse_scenario(STATISTICS_TOML.format(mode=mode, reference=reference, expect=expect))


def statistics_cycles(closed: bool) -> dict[str, np.ndarray]:
    """Two groups of 40 cycles; in the last 10, group g's lift alternates 9 ± 0.1 (g + 1) mm."""
    groups = []
    for group in (0, 1):
        columns = blank_group(40, group)
        if closed:
            set_level(columns, 20, 40, 9.0, [])
        columns["lift_mm"][25:30] = 50.0  # settling: outside the window
        columns["lift_mm"][30:] = 9.0 + 0.1 * (group + 1) * (-1.0) ** np.arange(10)
        columns["area_mm_ms"][30:] = 100.0 + (group + 1) * (-1.0) ** np.arange(10)
        groups.append(finish(columns))
    return {name: np.concatenate([columns[name] for columns in groups]) for name in CYCLE_COLUMNS}


@pytest.mark.parametrize("closed", [False, True])
def test_groups_take_the_last_statistics_cycles(closed: bool) -> None:
    scenario = statistics_scenario("closed" if closed else "open")
    report = compute_report(statistics_cycles(closed), scenario, RUN_INFO)
    assert [(g["group"], g["first_cycle"], g["n_cycles"], g["closed_loop"]) for g in report["groups"]] == [
        (0, 30, 10, closed),
        (1, 30, 10, closed),
    ]
    assert [g["ref_mm"] for g in report["groups"]] == ([9.0, 9.0] if closed else [None, None])
    for g in report["groups"]:
        amplitude_mm = 0.1 * (g["group"] + 1)
        assert g["mean_mm"] == pytest.approx(9.0)
        assert g["sigma3_mm"] == pytest.approx(3 * amplitude_mm * math.sqrt(10 / 9))
        assert g["area_sigma3_pct"] == pytest.approx(3 * (g["group"] + 1) * math.sqrt(10 / 9))


# --- ζ̂ convergence --------------------------------------------------------------------------


def test_zeta_convergence_counts_events_until_it_stays_in_the_band(steps_report: dict) -> None:
    # band: |ζ̂ − 1.0| ≤ 0.1 × |2.0 − 1.0|; cycles 3 and 4 are inside, 5 leaves, 6 on stay
    assert steps_report["zeta_o_cycles_to_90pct"] == 7
    assert steps_report["zeta_o_final"] == 1.0  # at the end of identification, not of the run (3.0)
    assert steps_report["zeta_c_cycles_to_90pct"] == 1  # constant: converged from the first event
    assert steps_report["zeta_c_final"] == 1.2
    assert steps_report["zeta_o_true"] == pytest.approx(0.95)
    assert steps_report["zeta_c_true"] == pytest.approx(1.0)


def test_zeta_final_is_the_last_cycle_of_a_run_shorter_than_identification() -> None:
    columns = blank_group(15)
    columns["zeta_o_hat"][:] = np.linspace(2.0, 1.0, 15)
    report = compute_report(finish(columns), steps_scenario(), RUN_INFO)
    assert report["zeta_o_final"] == 1.0
    assert report["zeta_o_cycles_to_90pct"] == 14  # ζ̂ = 2 − c/14 is within 0.1 of 1.0 from c = 13 on
    assert report["levels"] == []


def test_zeta_without_estimate_is_none() -> None:
    columns = blank_group(30)
    columns["zeta_c_hat"][0] = math.nan
    report = compute_report(finish(columns), steps_scenario(), RUN_INFO)
    assert report["zeta_c_cycles_to_90pct"] is None
    assert report["zeta_c_final"] is None


# --- run information and expectations -----------------------------------------------------


def test_run_info_and_scenario_pass_through(steps_report: dict) -> None:
    for key in ("sim_s", "wall_s", "rtf", "seed", "transport", "deadline_misses", "interlock_trips",
                "rejected_messages", "versions"):
        assert steps_report[key] == RUN_INFO[key]
    assert steps_report["name"] == "synthetic-steps"
    assert steps_report["scenario"] == steps_scenario().to_dict()
    assert steps_report["n_cycles"] == 100
    assert compute_report(steps_cycles(), steps_scenario().to_dict(), RUN_INFO) == steps_report


def test_missing_run_info_is_none_and_infinite_rtf_is_none() -> None:
    report = compute_report(steps_cycles(), steps_scenario(), {"wall_s": 0.0, "rtf": math.inf})
    assert report["rtf"] is None
    assert report["sim_s"] is None
    assert report["seed"] == steps_scenario().seed
    assert report["versions"] == {}
    json.dumps(report, allow_nan=False)


def test_expectations_pass_fail_and_apply_to_the_right_levels() -> None:
    expectations = (
        expect("cycles_to_within_0p5mm", ref_mm=9.0, max=3)  # 3: pass
        + expect("cycles_to_within_0p5mm", ref_mm=6.0, max=3)  # 6: fail
        + expect("max_ss_abs_error_mm", max=0.2)  # every level: 0.1 and 0.0
        + expect("mean_mm", ref_mm=9.0, min=9.05)  # 9.0: fail on min
        + expect("zeta_o_cycles_to_90pct", max=25)
        + expect("deadline_misses", max=0)
        + expect("rtf", min=1)
    )
    report = compute_report(steps_cycles(), steps_scenario(expectations), RUN_INFO)
    results = report["expectations"]
    assert [result["passed"] for result in results] == [True, False, True, False, True, True, True, True]
    assert results[0]["values"] == [3]
    assert results[0]["subjects"] == ["level 9 mm from cycle 20"]
    assert results[2]["values"] == pytest.approx([0.1, 0.0])
    assert results[4] == {"metric": "zeta_o_cycles_to_90pct", "ref_mm": None, "max": 25.0, "min": None,
                          "implied": False, "subjects": ["run"], "values": [7], "reasons": [None], "passed": True}
    assert results[7]["metric"] == "valid_fraction" and results[7]["implied"] is True
    assert report["passed"] is False


def test_a_none_value_fails() -> None:
    columns = steps_cycles()
    columns["lift_mm"][20:61] = 10.0  # the 9 mm level is never reached
    report = compute_report(finish(columns), steps_scenario(expect("cycles_to_within_0p5mm", ref_mm=9, max=2)),
                            {**RUN_INFO, "rtf": None})
    assert report["expectations"][0]["values"] == [None]
    assert report["expectations"][0]["passed"] is False
    report = compute_report(steps_cycles(), steps_scenario(expect("rtf", min=1)), {})
    assert report["expectations"][0]["values"] == [None]
    assert report["passed"] is False


def test_an_expectation_that_matches_nothing_fails() -> None:
    columns = blank_group(50)  # a partial run: the 6.0 mm level (from cycle 61) is not there
    set_level(columns, 20, 50, 9.0, [])
    scenario = steps_scenario(expect("max_ss_abs_error_mm", ref_mm=6.0, max=1) + expect("sigma3_mm", max=1))
    report = compute_report(finish(columns), scenario, RUN_INFO)
    assert report["expectations"][0]["values"] == []
    assert report["expectations"][0]["reasons"] == ["no level 6 mm in this run to apply it to"]
    assert report["expectations"][0]["passed"] is False
    assert report["expectations"][1]["passed"] is True
    assert report["passed"] is False


def test_lift_statistics_without_ref_apply_to_every_group_of_a_statistics_run() -> None:
    scenario = statistics_scenario("closed", expect("sigma3_mm", max=0.5) + expect("max_ss_abs_error_mm", max=100))
    report = compute_report(statistics_cycles(True), scenario, RUN_INFO)
    sigma3, max_error, implied = report["expectations"]
    assert implied["subjects"] == ["level 9 mm from cycle 20", "group 0", "group 1"]
    assert sigma3["subjects"] == ["group 0", "group 1"]
    assert sigma3["values"] == pytest.approx([0.3 * math.sqrt(10 / 9), 0.6 * math.sqrt(10 / 9)])
    assert sigma3["passed"] is False  # group 1: 0.63 mm
    assert max_error["subjects"] == ["level 9 mm from cycle 20"]  # the step metrics stay on levels
    assert max_error["passed"] is True


def test_without_expectations_only_the_implied_one_is_checked() -> None:
    report = compute_report(steps_cycles(), steps_scenario(), RUN_INFO)
    assert [(result["metric"], result["implied"], result["values"]) for result in report["expectations"]] == [
        ("valid_fraction", True, [1.0, 1.0])]
    assert report["passed"] is True
    own = compute_report(steps_cycles(), steps_scenario(expect("valid_fraction", min=0.5)), RUN_INFO)
    assert [result["implied"] for result in own["expectations"]] == [False]  # the scenario's replaces it


def test_bad_columns_are_rejected() -> None:
    columns = steps_cycles()
    del columns["lift_mm"]
    with pytest.raises(ValueError, match="lift_mm"):
        compute_report(columns, steps_scenario(), RUN_INFO)
    columns = steps_cycles()
    columns["lift_mm"] = columns["lift_mm"][:-1]
    with pytest.raises(ValueError, match="length"):
        compute_report(columns, steps_scenario(), RUN_INFO)


# --- JSON -----------------------------------------------------------------------------------


def read_report(folder: Path) -> dict:
    return json.loads((folder / "report.json").read_text(encoding="utf-8"))


def test_report_json_is_deterministic_apart_from_the_wall_clock(tmp_path: Path) -> None:
    write_outputs(tmp_path / "a", steps_cycles(), steps_scenario(), RUN_INFO, plots=False)
    write_outputs(tmp_path / "b", steps_cycles(), steps_scenario(), RUN_INFO, plots=False)
    assert (tmp_path / "a" / "report.json").read_bytes() == (tmp_path / "b" / "report.json").read_bytes()
    write_outputs(tmp_path / "c", steps_cycles(), steps_scenario(), {**RUN_INFO, "wall_s": 7.5, "rtf": 1.3},
                  plots=False)
    first, other = read_report(tmp_path / "a"), read_report(tmp_path / "c")
    assert {key for key in first if first[key] != other[key]} == {"wall_s", "rtf"}


def test_report_json_has_no_nan(tmp_path: Path) -> None:
    columns = steps_cycles()
    columns["lift_mm"][29:61] = math.nan
    columns["area_mm_ms"][:] = math.nan
    report = write_outputs(tmp_path, finish(columns), steps_scenario(), {**RUN_INFO, "rtf": math.inf}, plots=False)
    text = (tmp_path / "report.json").read_text(encoding="utf-8")
    assert "NaN" not in text and "Infinity" not in text
    assert read_report(tmp_path) == report
    assert report["levels"][0]["mean_mm"] is None
    assert text == json.dumps(report, indent=2, sort_keys=True, allow_nan=False, ensure_ascii=False) + "\n"


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.integers(0, 99), max_size=60), st.lists(st.integers(0, 99), max_size=30))
def test_any_missing_data_gives_valid_json(nan_cycles: list[int], invalid_cycles: list[int]) -> None:
    columns = steps_cycles()
    for name in ("lift_mm", "area_mm_ms", "zeta_o_hat", "zeta_c_true"):
        columns[name][nan_cycles] = math.nan
    columns["valid"][invalid_cycles] = False
    report = compute_report(finish(columns), steps_scenario(expect("mean_mm", max=100)), RUN_INFO)
    json.dumps(report, allow_nan=False)
    assert [level["n_cycles"] for level in report["levels"]] == [41, 39]


# --- paper figures and summary ------------------------------------------------------------


@pytest.mark.parametrize(("rpm", "paper_rpm"), [(600, 1200), (1200, 1200), (3000, 1200), (3200, 5000), (7000, 5000)])
def test_paper_figures_at_the_nearer_speed(rpm: float, paper_rpm: int) -> None:
    assert paper_figures(rpm)["rpm"] == paper_rpm


def test_paper_figures_are_those_of_model_md() -> None:
    low, high = paper_figures(1200), paper_figures(5000)
    assert (low["cycles_to_within_0p5mm"], high["cycles_to_within_0p5mm"]) == (1, 2)
    assert (low["open_loop_sigma3_mm"], low["closed_loop_sigma3_mm"]) == (0.86, 0.45)
    assert (high["open_loop_sigma3_mm"], high["closed_loop_sigma3_mm"]) == (0.63, 0.45)
    assert (low["open_loop_area_sigma3_pct"], low["closed_loop_area_sigma3_pct"]) == (10.87, 5.45)
    assert (high["open_loop_area_sigma3_pct"], high["closed_loop_area_sigma3_pct"]) == (11.7, 9.45)
    assert low["zeta_cycles_to_90pct"] == 25
    assert [paper_max_ss_abs_error_mm(low, ref) for ref in (10.0, 9.3, 9.0, 7.0, 6.0, 3.0)] == [
        0.4, 0.5, 0.5, 1.3, 1.3, None,
    ]
    assert [paper_max_ss_abs_error_mm(high, ref) for ref in (10.0, 9.0, 7.0, 6.0)] == [0.8, 0.8, 1.1, 1.1]
    low["open_loop_sigma3_mm"] = 0.0
    assert paper_figures(1200)["open_loop_sigma3_mm"] == 0.86  # a copy each time


def test_summary_puts_the_papers_figures_beside_the_runs(tmp_path: Path) -> None:
    scenario = steps_scenario(expect("cycles_to_within_0p5mm", ref_mm=6.0, max=1) + expect("mean_mm", max=100))
    report = compute_report(steps_cycles(), scenario, RUN_INFO)
    write_summary(report, tmp_path / "summary.md")
    text = (tmp_path / "summary.md").read_text(encoding="utf-8")
    assert text.startswith("# valvebench report: synthetic-steps\n")
    assert "Two closed-loop levels with known figures." in text
    assert "| max steady-state abs. error (mm) | 0.100 | 0.50 |" in text  # 9 mm beside the paper's
    assert "| max steady-state abs. error (mm) | 0.000 | 1.30 |" in text  # 6 mm
    assert "| cycles to within 0.5 mm | 6 | 1 |" in text
    assert "| lift 3σ (mm) | 0.305 | 0.45 (worst closed-loop group at 9 mm) |" in text
    assert "| ζ̂_o (opening) | 7 | ≤ 25 | 1.0000 | 0.9500 |" in text
    assert "- ✗ `cycles_to_within_0p5mm` @ 6 mm (max 1): level 6 mm from cycle 61: 6" in text
    assert "- ✓ `mean_mm` (max 100): level 9 mm from cycle 20: 9" in text
    assert "✗ 1 of 3 expectations failed" in text
    assert "the COM" not in text and "is not that model" in text  # why ζ̂ is not ζ
    assert "| real-time factor | 5.00 |" in text
    assert f"| numpy | {np.__version__} |" in text


@pytest.mark.parametrize(("closed", "paper_text"), [(False, "0.63 → 0.45"), (True, "9.45")])
def test_summary_of_a_statistics_run_compares_the_worst_group(tmp_path: Path, closed: bool, paper_text: str) -> None:
    report = compute_report(statistics_cycles(closed), statistics_scenario("closed" if closed else "open"), RUN_INFO)
    write_summary(report, tmp_path / "summary.md")
    text = (tmp_path / "summary.md").read_text(encoding="utf-8")
    assert "## Statistics groups" in text
    assert f"| worst lift 3σ (mm) | {0.6 * math.sqrt(10 / 9):.3f} | 0.63 → 0.45 |" in text
    assert "| worst lift-integral 3σ (%) | 6.32 | 11.70 → 9.45 |" in text
    assert paper_text in text
    assert "— (Fig. 14 is at 1200 r/min)" in text


# --- plots and files --------------------------------------------------------------------------


def assert_png(path: Path) -> None:
    data = path.read_bytes()
    assert len(data) > 1000
    assert data.startswith(PNG_SIGNATURE)


def test_plots_of_a_closed_loop_run(tmp_path: Path) -> None:
    cycles = steps_cycles()
    written = write_plots(cycles, compute_report(cycles, steps_scenario(), RUN_INFO), tmp_path)
    assert [path.name for path in written] == ["lift_histograms.png", "step_response.png", "zeta_convergence.png"]
    for path in written:
        assert_png(path)


def test_oil_plot_when_the_oil_temperature_varies(tmp_path: Path) -> None:
    cycles = steps_cycles()
    cycles["oil_temp_c"] = np.linspace(25.0, 75.0, 100)
    written = write_plots(cycles, compute_report(cycles, steps_scenario(), RUN_INFO), tmp_path)
    assert written[-1] == tmp_path / "oil_temperature.png"
    assert_png(written[-1])


def test_plots_without_data_are_skipped(tmp_path: Path) -> None:
    columns = blank_group(100)  # open loop throughout: no step response
    written = write_plots(columns, compute_report(columns, steps_scenario(), RUN_INFO), tmp_path)
    assert [path.name for path in written] == ["lift_histograms.png", "zeta_convergence.png"]
    columns["lift_mm"][:] = math.nan  # and no measured lift: no histograms
    (tmp_path / "none").mkdir()
    written = write_plots(columns, compute_report(columns, steps_scenario(), RUN_INFO), tmp_path / "none")
    assert [path.name for path in written] == ["zeta_convergence.png"]


def test_histograms_of_a_statistics_run(tmp_path: Path) -> None:
    cycles = statistics_cycles(True)
    report = compute_report(cycles, statistics_scenario("closed"), RUN_INFO)
    written = write_plots(cycles, report, tmp_path)
    assert tmp_path / "lift_histograms.png" in written
    assert_png(tmp_path / "lift_histograms.png")


def test_every_plot_keeps_all_it_draws_inside_its_figure(tmp_path: Path, monkeypatch) -> None:
    # the margins are fixed (MARGINS_IN), not worked out per plot: wide labels (five-digit speeds, long
    # lifts), a two-line title and every plot must still fit, nothing cut at an edge
    from matplotlib.figure import Figure

    cycles = steps_cycles()
    cycles["oil_temp_c"] = np.linspace(25.0, 75.0, 100)
    cycles["rpm"] = np.linspace(9_000.0, 10_000.0, 100)
    cycles["lift_mm"] = cycles["lift_mm"] * 1000.0
    for edge, angle in (("open", 120.0), ("close", 355.0)):
        cycles[f"ref_{edge}_deg"] = np.full(100, angle)
        cycles[f"{edge}_deg"] = np.full(100, angle + 1.0)
    cycles["timing_saturated"] = np.zeros(100, dtype=bool)
    unlike = blank_group(300)  # 40 open-loop cycles against 230 steady closed-loop ones: a two-line title
    set_level(unlike, 60, 300, 9.0, [])
    unlike["lift_mm"][::2] += 0.1
    checked = []
    save = Figure.savefig

    def savefig(figure, *args, **kwargs):
        renderer = figure.canvas.get_renderer()
        inside = figure.get_tightbbox(renderer)
        width, height = figure.get_size_inches()
        assert 0 <= inside.x0 and inside.x1 <= width and 0 <= inside.y0 and inside.y1 <= height, (
            figure.get_suptitle(), inside, (width, height))
        title = next(text for text in figure.texts if text.get_text() == figure.get_suptitle())
        assert not any(title.get_window_extent(renderer).overlaps(axes.get_tightbbox(renderer))
                       for axes in figure.axes), figure.get_suptitle()  # nor does the title cover a plot
        checked.append(figure.get_suptitle())
        return save(figure, *args, **kwargs)

    monkeypatch.setattr(Figure, "savefig", savefig)
    written = write_plots(cycles, compute_report(cycles, steps_scenario(), RUN_INFO), tmp_path)
    (tmp_path / "unlike").mkdir()
    written += write_plots(finish(unlike), compute_report(unlike, steps_scenario(), RUN_INFO), tmp_path / "unlike",
                           names=["lift_histograms.png"])
    assert len(written) == len(checked) == 6 and "\nnot like for like" in checked[-1]


def test_write_outputs_writes_every_file(tmp_path: Path) -> None:
    folder = tmp_path / "out" / "run"
    report = write_outputs(folder, steps_cycles(), steps_scenario(), RUN_INFO)
    assert sorted(path.name for path in folder.iterdir()) == [
        "cycles.csv", "cycles.parquet", "lift_histograms.png", "report.json", "step_response.png", "summary.md",
        "zeta_convergence.png",
    ]
    assert read_report(folder) == report
    # with another thread running the plots are drawn in this process, not a forked one: the same files
    release = threading.Event()
    thread = threading.Thread(target=release.wait)
    thread.start()
    try:
        write_outputs(tmp_path / "here", steps_cycles(), steps_scenario(), RUN_INFO)
    finally:
        release.set()
        thread.join()
    for path in folder.iterdir():
        assert (tmp_path / "here" / path.name).read_bytes() == path.read_bytes(), path.name


def test_cycles_csv_holds_every_column(tmp_path: Path) -> None:
    cycles = steps_cycles()
    write_cycles_csv(cycles, tmp_path / "cycles.csv")
    with (tmp_path / "cycles.csv").open(encoding="utf-8", newline="") as stream:
        rows = list(csv.reader(stream))
    assert rows[0] == list(CYCLE_COLUMNS)
    assert len(rows) == 1 + 100
    first = dict(zip(rows[0], rows[1]))
    assert (first["group"], first["cycle"], first["closed_loop"], first["ref_mm"]) == ("0", "0", "false", "")
    level = dict(zip(rows[0], rows[21]))
    assert (level["closed_loop"], float(level["ref_mm"]), float(level["lift_mm"])) == ("true", 9.0, 9.6)
    assert [float(row[rows[0].index("lift_mm")]) for row in rows[1:]] == cycles["lift_mm"].tolist()


def test_cycles_parquet_holds_every_column_typed_and_exact(tmp_path: Path) -> None:
    import pyarrow.parquet as pq

    cycles = steps_cycles()
    cycles["lift_mm"][[3, 40]] = math.nan
    cycles["valid"][[3, 40]] = False
    write_cycles_parquet(cycles, tmp_path / "cycles.parquet")
    table = pq.read_table(tmp_path / "cycles.parquet")
    assert table.column_names == list(CYCLE_COLUMNS)
    assert str(table.schema.field("closed_loop").type) == "bool"
    assert str(table.schema.field("cycle").type) == "int64"
    for name in CYCLE_COLUMNS:
        read = table.column(name).to_numpy()
        assert read.dtype == cycles[name].dtype, name
        assert np.array_equal(read, cycles[name], equal_nan=read.dtype.kind == "f"), name
