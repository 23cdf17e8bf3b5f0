"""`valvebench compare` (valvebench/comparison.py): known answers on synthetic runs, the CLI's
output, guards and bad input. Real runs are compared in tests/test_api.py."""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_report import RUN_INFO, statistics_cycles, statistics_scenario, steps_cycles, steps_scenario

from common.scenario import LEVEL_METRICS, RUN_METRICS
from valvebench.comparison import (
    METRICS,
    WORST_GROUP,
    check_guards,
    compare_reports,
    parse_guard,
    run_labels,
    to_markdown,
)
from valvebench.report import compute_report, write_outputs

LEVEL_9 = "level 9 mm from cycle 20"
LEVEL_6 = "level 6 mm from cycle 61"


def steps_report(change=None, second_step: int = 61) -> dict:
    """The known-answer run of test_report (9 mm from cycle 20, 6 mm from 61), changed by ``change(columns)``."""
    columns = steps_cycles() if second_step == 61 else _steps_cycles_stepping_at(second_step)
    if change is not None:
        change(columns)
    columns["error_mm"] = columns["ref_mm"] - columns["lift_mm"]
    return compute_report(columns, steps_scenario(second_step=second_step), RUN_INFO)


def _steps_cycles_stepping_at(second_step: int) -> dict:
    columns = steps_cycles()
    columns["ref_mm"][61:second_step] = 9.0
    columns["lift_mm"][61:second_step] = 9.0
    return columns


def row(comparison: dict, subject: str, metric: str) -> dict:
    [found] = [r for r in comparison["rows"] if r["subject"] == subject and r["metric"] == metric]
    return found


def worse_steady_state(columns: dict) -> None:
    columns["lift_mm"][80] = 6.3  # the 6 mm level's steady state: 0 → 0.3 mm error


# --- the comparison, pure ------------------------------------------------------------------------


def test_every_metric_of_a_report_has_a_reading() -> None:
    assert set(METRICS) == set(LEVEL_METRICS) | set(RUN_METRICS)


def test_rows_hold_each_runs_value_and_the_difference_from_the_first() -> None:
    comparison = compare_reports([("a", steps_report()), ("b", steps_report(worse_steady_state))])
    assert [run["label"] for run in comparison["runs"]] == ["A", "B"] and comparison["baseline"] == "A"
    error = row(comparison, LEVEL_6, "max_ss_abs_error_mm")
    assert error["values"] == {"A": 0.0, "B": pytest.approx(0.3)}
    assert error["differences"]["B"] == pytest.approx(0.3)
    assert error["change"]["B"] == "worse" and error["unit"] == "mm" and error["better"] == "lower"
    assert error["relative"]["B"] is None  # of nothing
    mean = row(comparison, LEVEL_6, "mean_mm")  # 30 steady-state cycles, one 0.3 mm higher
    assert mean["relative"]["B"] == pytest.approx(0.3 / 30 / 6.0)
    sigma = row(comparison, LEVEL_6, "sigma3_mm")
    assert sigma["change"]["B"] == "worse" and sigma["values"]["A"] == 0.0
    unchanged = row(comparison, LEVEL_9, "max_ss_abs_error_mm")
    assert unchanged["differences"]["B"] == 0.0 and unchanged["change"]["B"] == "same"
    assert comparison["passed"] is True and comparison["guards"] == []
    assert [r["subject"] for r in comparison["rows"]][:len(RUN_METRICS)] == ["run"] * len(RUN_METRICS)


def test_valid_fraction_is_better_higher() -> None:
    def lose_a_cycle(columns: dict) -> None:
        columns["valid"][90] = False

    comparison = compare_reports([("a", steps_report()), ("b", steps_report(lose_a_cycle))])
    fraction = row(comparison, LEVEL_6, "valid_fraction")
    assert fraction["differences"]["B"] == pytest.approx(-1 / 39)
    assert fraction["worse_by"]["B"] == pytest.approx(1 / 39) and fraction["change"]["B"] == "worse"


def test_a_mean_is_better_closer_to_the_reference() -> None:
    def below(columns: dict) -> None:
        columns["lift_mm"][29:61] -= 0.05  # mean 9.00 → 8.95 mm at 9 mm: lower, and worse

    comparison = compare_reports([("a", steps_report()), ("b", steps_report(below))])
    mean = row(comparison, LEVEL_9, "mean_mm")
    assert mean["differences"]["B"] == pytest.approx(-0.05)
    assert mean["worse_by"]["B"] == pytest.approx(0.05) and mean["change"]["B"] == "worse"
    reverse = row(compare_reports([("b", steps_report(below)), ("a", steps_report())]), LEVEL_9, "mean_mm")
    assert reverse["change"]["B"] == "better"


def test_a_difference_of_rounding_is_none() -> None:
    def next_float(columns: dict) -> None:  # the same error, 0.3 mm, but for its last bits
        columns["lift_mm"][80] = np.nextafter(6.3, 7.0)

    comparison = compare_reports([("a", steps_report(worse_steady_state)), ("b", steps_report(next_float))])
    error = row(comparison, LEVEL_6, "max_ss_abs_error_mm")
    assert 0 < error["values"]["B"] - error["values"]["A"] < 1e-14
    assert error["differences"]["B"] == 0.0 and error["change"]["B"] == "same"
    assert compare_reports([("a", steps_report(worse_steady_state)), ("b", steps_report(next_float))],
                           {"max_ss_abs_error_mm": 0.0})["passed"]


def test_the_papers_column_is_its_figure_for_the_subject() -> None:
    comparison = compare_reports([("a", steps_report()), ("b", steps_report())])
    assert comparison["paper_rpms"] == [1200]
    paper = {(r["subject"], r["metric"]): r["paper"]["A"] for r in comparison["rows"]}
    assert all(r["paper"]["A"] == r["paper"]["B"] for r in comparison["rows"])
    assert paper[(LEVEL_9, "max_ss_abs_error_mm")] == 0.5
    assert paper[(LEVEL_6, "max_ss_abs_error_mm")] == 1.3
    assert paper[(LEVEL_9, "cycles_to_within_0p5mm")] is None  # entered from open loop
    assert paper[(LEVEL_6, "cycles_to_within_0p5mm")] == 1
    assert paper[(LEVEL_9, "sigma3_mm")] == 0.45 and paper[(LEVEL_6, "sigma3_mm")] is None
    assert paper[("run", "zeta_o_cycles_to_90pct")] == 25
    assert paper[(LEVEL_9, "mean_mm")] is None
    late = compare_reports([("a", steps_report()), ("b", steps_report(second_step=70))])
    assert row(late, LEVEL_6, "max_ss_abs_error_mm")["paper"] == {"A": 1.3, "B": None}  # B has no such level


def test_a_run_at_the_other_speed_gets_its_own_paper_column() -> None:
    fast = steps_report()
    fast["scenario"]["rpm"] = 5000
    comparison = compare_reports([("a", steps_report()), ("b", fast)])
    assert comparison["paper_rpms"] == [1200, 5000]
    error = row(comparison, LEVEL_9, "max_ss_abs_error_mm")
    assert error["paper"] == {"A": 0.5, "B": 0.8}
    assert "| `max_ss_abs_error_mm` (mm) | 0.5 | 0.8 |" in to_markdown(comparison)
    assert any("different engine speeds" in note for note in comparison["notes"])


def test_groups_and_the_worst_group() -> None:
    closed = compute_report(statistics_cycles(True), statistics_scenario("closed"), RUN_INFO)
    opened = compute_report(statistics_cycles(False), statistics_scenario("open"), RUN_INFO)
    comparison = compare_reports([("open", opened), ("closed", closed)])
    worst = row(comparison, WORST_GROUP, "sigma3_mm")
    assert worst["values"]["A"] == pytest.approx(3 * 0.2 * math.sqrt(10 / 9))  # group 1, the wider
    assert worst["values"]["B"] == worst["values"]["A"]
    assert row(comparison, "group 0", "sigma3_mm")["values"]["A"] == pytest.approx(3 * 0.1 * math.sqrt(10 / 9))
    # the paper's worst group: its open loop beside open-loop groups near its open-loop lift
    # the paper's worst group of the same loop, at 5000 r/min (the synthetic groups' speed)
    assert worst["paper"] == {"A": 0.63, "B": 0.45}
    assert row(comparison, WORST_GROUP, "area_sigma3_pct")["paper"] == {"A": 11.7, "B": 9.45}
    assert "| `sigma3_mm` (mm) | 0.63 (A), 0.45 (B) |" in to_markdown(comparison)
    assert row(comparison, WORST_GROUP, "valid_fraction")["values"] == {"A": 1.0, "B": 1.0}
    area = row(comparison, WORST_GROUP, "area_sigma3_pct")  # the same spread: 0 % of reduction
    assert area["relative"]["B"] == 0.0 and "| 0 |" in to_markdown(comparison).split("## worst group")[1]


def test_a_group_without_a_figure_leaves_the_worst_group_without_it() -> None:
    columns = statistics_cycles(False)
    columns["valid"][(columns["group"] == 1) & (columns["cycle"] >= 31)] = False
    report = compute_report(columns, statistics_scenario("open"), RUN_INFO)
    comparison = compare_reports([("a", report), ("b", report)])
    worst = row(comparison, WORST_GROUP, "sigma3_mm")
    assert worst["values"] == {"A": None, "B": None}
    assert "group 1" in worst["reasons"]["A"] and "fewer than 2" in worst["reasons"]["A"]
    assert {"subject": WORST_GROUP, "metric": "sigma3_mm", "runs": ["B"], "reason": worst["reasons"]["B"]} in \
        comparison["not_compared"]


def test_runs_of_different_scenarios_are_compared_where_they_match() -> None:
    late_step = steps_report(second_step=70)
    comparison = compare_reports([("a", steps_report()), ("b", late_step)])
    subjects = list(dict.fromkeys(r["subject"] for r in comparison["rows"]))
    assert subjects == ["run", LEVEL_9, LEVEL_6, "level 6 mm from cycle 70"]
    missing = {item["subject"]: item for item in comparison["not_compared"] if item["metric"] is None}
    assert missing[LEVEL_6]["runs"] == ["B"] and missing[LEVEL_6]["reason"] == "only in A"
    assert missing["level 6 mm from cycle 70"]["runs"] == ["A"]
    assert row(comparison, LEVEL_6, "max_ss_abs_error_mm")["reasons"]["B"] == f"no {LEVEL_6} in this run"


def test_a_guard_fails_beyond_its_tolerance_only() -> None:
    runs = [("a", steps_report()), ("b", steps_report(worse_steady_state))]
    failed = compare_reports(runs, {"max_ss_abs_error_mm": 0.25})
    [guard] = failed["guards"]
    assert not guard["passed"] and not failed["passed"] and guard["judged"] == 2
    [failure] = guard["failures"]
    assert (failure["subject"], failure["run"], failure["baseline"]) == (LEVEL_6, "B", 0.0)
    assert failure["worse_by"] == pytest.approx(0.3)
    passed = compare_reports(runs, {"max_ss_abs_error_mm": 0.35})
    assert passed["passed"] and passed["guards"][0]["failures"] == []
    assert compare_reports(runs[::-1], {"max_ss_abs_error_mm": 0.0})["passed"]  # better is never a regression


def test_a_guard_fails_where_a_later_run_has_no_value() -> None:
    comparison = compare_reports([("a", steps_report()), ("b", steps_report(second_step=70))],
                                 {"max_ss_abs_error_mm": 10.0})
    [failure] = comparison["guards"][0]["failures"]
    assert failure["subject"] == LEVEL_6 and failure["value"] is None and "no level 6 mm" in failure["reason"]


def test_a_guard_that_judges_nothing_fails() -> None:
    opened = compute_report(statistics_cycles(False), statistics_scenario("open"), RUN_INFO)
    comparison = compare_reports([("a", opened), ("b", opened)], {"cycles_to_within_0p5mm": 1})
    [failure] = comparison["guards"][0]["failures"]
    assert "nothing to judge" in failure["reason"] and not comparison["passed"]


def test_a_baseline_without_a_value_is_not_judged() -> None:
    def never_within(columns: dict) -> None:
        columns["lift_mm"][61:100] = 7.0  # the 6 mm level is never within 0.5 mm

    comparison = compare_reports([("a", steps_report(never_within)), ("b", steps_report())],
                                 {"cycles_to_within_0p5mm": 0})
    assert comparison["passed"] and comparison["guards"][0]["judged"] == 1  # the 9 mm level only
    assert {"subject": LEVEL_6, "metric": "cycles_to_within_0p5mm", "runs": ["A"],
            "reason": "never within 0.5 mm for 5 measured cycles in a row"} in comparison["not_compared"]


def test_markdown_shows_runs_tables_not_compared_and_guards() -> None:
    comparison = compare_reports([("runs/a", steps_report()), ("runs/b", steps_report(second_step=70))],
                                 {"max_ss_abs_error_mm": 0.01})
    text = to_markdown(comparison)
    assert "| A (baseline) | `runs/a` | synthetic-steps |" in text
    assert f"## {LEVEL_6}\n\n| metric | paper 1200 | A | B | B − A |" in text
    assert "| `max_ss_abs_error_mm` (mm) | 0.5 | 0.1 | 0.1 | 0 |" in text
    assert f"- {LEVEL_6}: B: only in A" in text
    assert f"- {LEVEL_6}: B has no value: no {LEVEL_6} in this run" in text.replace("  - ", "- ")
    assert "**a guard failed**" in text


def test_run_labels() -> None:
    assert run_labels(3) == ["A", "B", "C"]
    assert run_labels(28)[25:] == ["Z", "AA", "AB"]


@pytest.mark.parametrize(("text", "message"), [
    ("sigma3_mm", "METRIC=TOL"), ("sigma3_mm=", "no tolerance"), ("sigma3_mm=abc", "not a number"),
    ("sigma3_mm=nan", "not a number"), ("sigma3_mm=inf", "not a number"),
])
def test_unparsable_guards_are_refused(text: str, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        parse_guard(text)


@pytest.mark.parametrize(("guards", "message"), [
    ({"sigma3": 0.1}, "unknown metric 'sigma3'; did you mean 'sigma3_mm'"),
    ({"warp": 0.1}, "metrics: cycles_to_within_0p5mm"),
    ({"zeta_o_final": 0.1}, "neither better nor worse"),
    ({"sigma3_mm": -0.1}, "must be ≥ 0"),
    ({"sigma3_mm": True}, "finite number"),
    ({"sigma3_mm": "0.1"}, "finite number"),
])
def test_invalid_guards_are_refused(guards: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        check_guards(guards)


def test_one_run_is_not_a_comparison() -> None:
    with pytest.raises(ValueError, match="at least two runs"):
        compare_reports([("a", steps_report())])


# --- the command ---------------------------------------------------------------------------------


def cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "valvebench.cli", "compare", *args], capture_output=True,
                          text=True, check=False, timeout=120)


def write_run(folder: Path, change=None, second_step: int = 61) -> Path:
    columns = steps_cycles() if second_step == 61 else _steps_cycles_stepping_at(second_step)
    if change is not None:
        change(columns)
    columns["error_mm"] = columns["ref_mm"] - columns["lift_mm"]
    columns["open_deg"] = 38.0 + 0.3 * np.sin(columns["cycle"])
    columns["close_deg"] = 227.0 + 0.5 * np.cos(columns["cycle"])
    write_outputs(folder, columns, steps_scenario(second_step=second_step), RUN_INFO, plots=False)
    return folder


@pytest.fixture(scope="module")
def folders(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("runs")
    statistics = root / "statistics"
    write_outputs(statistics, statistics_cycles(False), statistics_scenario("open"), RUN_INFO, plots=False)
    return {"a": write_run(root / "a"), "b": write_run(root / "b", worse_steady_state),
            "late": write_run(root / "late", second_step=70), "statistics": statistics}


def test_the_command_prints_markdown_or_json_and_writes_the_plots(folders: dict, tmp_path: Path) -> None:
    out = tmp_path / "cmp"
    result = cli(str(folders["a"]), str(folders["b"]), "--out", str(out))
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith("# valvebench compare") and f"## {LEVEL_6}" in result.stdout
    assert (out / "comparison.md").read_text() == result.stdout
    for name in ("step_response", "lift_histograms", "zeta_convergence", "timing"):
        assert (out / f"{name}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
    as_json = cli(str(folders["a"]), str(folders["b"]), "--json")
    assert as_json.returncode == 0, as_json.stderr
    data = json.loads(as_json.stdout)
    assert data == json.loads((out / "comparison.json").read_text())
    assert data == compare_reports([(str(folders[key]), json.loads((folders[key] / "report.json").read_text()))
                                    for key in ("a", "b")])


def test_a_guard_exits_1_on_a_regression_and_0_within_its_tolerance(folders: dict) -> None:
    regressed = cli(str(folders["a"]), str(folders["b"]), "--fail-if-worse", "max_ss_abs_error_mm=0.25",
                    "--fail-if-worse", "cycles_to_within_0p5mm=0")
    assert regressed.returncode == 1, regressed.stderr
    assert f"regression: max_ss_abs_error_mm: {LEVEL_6}: B 0.3 against A 0" in regressed.stderr
    assert "✗ `max_ss_abs_error_mm`" in regressed.stdout and "✓ `cycles_to_within_0p5mm`" in regressed.stdout
    within = cli(str(folders["a"]), str(folders["b"]), "--fail-if-worse", "max_ss_abs_error_mm=0.35")
    assert within.returncode == 0, within.stderr
    missing = cli(str(folders["a"]), str(folders["late"]), "--fail-if-worse", "max_ss_abs_error_mm=1")
    assert missing.returncode == 1 and f"no {LEVEL_6} in this run" in missing.stderr


def test_runs_of_different_scenarios_say_what_was_not_compared(folders: dict) -> None:
    result = cli(str(folders["a"]), str(folders["statistics"]))
    assert result.returncode == 0, result.stderr
    assert "the runs are of different scenarios (A: synthetic-steps, B: synthetic-statistics)" in result.stdout
    assert f"- {LEVEL_9}: B: only in A" in result.stdout and "- group 0: A: only in B" in result.stdout


def damaged(folders: dict, tmp_path: Path, how: str) -> Path:
    """A copy of run folder ``a`` damaged ``how``."""
    folder = tmp_path / f"damaged-{how}"
    shutil.copytree(folders["a"], folder)
    report = folder / "report.json"
    if how == "no-report":
        report.unlink()
    elif how == "bad-json":
        report.write_text('{"name": "x",\n  oops')
    elif how == "not-a-report":
        report.write_text(json.dumps({"hello": 1}))
    elif how == "version":
        data = json.loads(report.read_text())
        data["report_version"] = 99
        report.write_text(json.dumps(data))
    elif how == "no-cycles":
        (folder / "cycles.parquet").unlink()
        (folder / "cycles.csv").unlink()
    elif how == "other-cycles":
        shutil.copy(folders["statistics"] / "cycles.parquet", folder / "cycles.parquet")
    elif how == "bad-parquet":
        (folder / "cycles.parquet").write_bytes(b"PAR1 not really")
    return folder


@pytest.mark.parametrize(("how", "message"), [
    ("no-report", "is not a run folder: it has no report.json"),
    ("bad-json", "report.json is not valid JSON: line 2"),
    ("not-a-report", "report.json is not a valvebench report: no 'report_version'"),
    ("version", "has report layout version 99; this valvebench reads version 1"),
    ("no-cycles", "has report.json but no cycles.parquet or cycles.csv"),
    ("other-cycles", "cycles.parquet has 80 rows but"),
    ("bad-parquet", "cannot read"),
])
def test_a_folder_that_is_not_a_run_exits_2(folders: dict, tmp_path: Path, how: str, message: str) -> None:
    result = cli(str(folders["a"]), str(damaged(folders, tmp_path, how)))
    assert result.returncode == 2, result.stdout + result.stderr
    assert result.stderr.startswith("error: ") and message in result.stderr, result.stderr
    assert "Traceback" not in result.stderr and result.stdout == ""


@pytest.mark.parametrize(("args", "message"), [
    (["{a}"], "at least two run folders"),
    (["{a}", "{tmp}/nowhere"], "nowhere: no such folder"),
    (["{a}", "{a}/report.json"], "is a file, not a run folder (give its folder"),
    (["{a}", "{b}", "--fail-if-worse", "sigma3=0.1"], "did you mean 'sigma3_mm'"),
    (["{a}", "{b}", "--fail-if-worse", "sigma3_mm=lots"], "is not a number"),
    (["{a}", "{b}", "--fail-if-worse", "sigma3_mm"], "METRIC=TOL"),
    (["{a}", "{b}", "--fail-if-worse", "sigma3_mm=-1"], "must be ≥ 0"),
    (["{a}", "{b}", "--fail-if-worse", "zeta_c_final=0.1"], "cannot regress"),
    (["{a}", "{b}", "--fail-if-worse", "sigma3_mm=0.1", "--fail-if-worse", "sigma3_mm=0.2"], "given twice"),
    (["{a}", "{b}", "--out", "{b}"], "is a run folder; writing the comparison there would overwrite"),
    (["{a}", "{b}", "--out", "{a}/summary.md"], "is a file"),
])
def test_bad_arguments_exit_2_and_write_nothing(folders: dict, tmp_path: Path, args: list, message: str) -> None:
    before = sorted(path.name for path in folders["b"].iterdir())
    result = cli(*(arg.format(a=folders["a"], b=folders["b"], tmp=tmp_path) for arg in args))
    assert result.returncode == 2, result.stdout + result.stderr
    assert result.stderr.startswith("error: ") and message in result.stderr, result.stderr
    assert "Traceback" not in result.stderr and result.stdout == ""
    assert sorted(path.name for path in folders["b"].iterdir()) == before


def test_a_csv_only_folder_compares_like_its_parquet(folders: dict, tmp_path: Path) -> None:
    csv_only = tmp_path / "csv-only"
    shutil.copytree(folders["b"], csv_only)
    (csv_only / "cycles.parquet").unlink()
    from valvebench.api import load

    a, b = load(folders["b"]), load(csv_only)
    import pandas as pd

    pd.testing.assert_frame_equal(a.cycles, b.cycles, check_exact=True)
    for result in (a, b):
        assert result.cycles["closed_loop"].dtype == bool and result.cycles["cycle"].dtype == np.int64
