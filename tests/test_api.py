"""The Python API (valvebench.run, load, compare) on real runs, and the worked example of docs/api.md."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import valvebench

ROOT = Path(__file__).resolve().parent.parent
EXAMPLE = ROOT / "docs" / "examples" / "compare_seeds.py"
EXAMPLE_CYCLES = 600
WALL_CLOCK = ("wall_s", "rtf")


def without_wall_clock(report: dict) -> dict:
    return {key: value for key, value in report.items() if key not in WALL_CLOCK}


@pytest.fixture(scope="module")
def example(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    """The worked example, run as a user runs it: two real runs of paper-steps-1200 and their comparison."""
    out = tmp_path_factory.mktemp("example")
    result = subprocess.run([sys.executable, str(EXAMPLE), str(out), "--cycles", str(EXAMPLE_CYCLES)],
                            capture_output=True, text=True, check=False, timeout=600, cwd=tmp_path_factory.getbasetemp())
    assert result.returncode == 0, result.stdout + result.stderr
    return out, result.stdout


def test_the_docs_show_the_example_as_it_is() -> None:
    text = (ROOT / "docs" / "api.md").read_text(encoding="utf-8")
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.DOTALL)
    assert EXAMPLE.read_text(encoding="utf-8") in blocks


def test_the_example_runs_reads_and_compares(example: tuple[Path, str]) -> None:
    out, printed = example
    assert "Result('paper-steps-1200', seed 1, passed, 600 cycles" in printed
    assert "## level 6 mm from cycle 560" in printed and "✓ `cycles_to_within_0p5mm`" in printed
    assert sorted(path.name for path in (out / "comparison").iterdir()) == [
        "comparison.json", "comparison.md", "lift_histograms.png", "step_response.png", "timing.png",
        "zeta_convergence.png"]
    for seed in (1, 2):
        assert (out / f"seed-{seed}" / "cycles.parquet").is_file()


def test_run_returns_the_report_the_table_and_the_paths(example: tuple[Path, str], tmp_path: Path) -> None:
    result = valvebench.run("paper-steps-1200", seed=1, cycles=EXAMPLE_CYCLES, out=tmp_path / "again")
    assert isinstance(result, valvebench.Result) and result.passed and (result.name, result.seed) == (
        "paper-steps-1200", 1)
    assert result.path == tmp_path / "again"
    assert result.report == json.loads((tmp_path / "again" / "report.json").read_text())
    assert result.report["n_cycles"] == EXAMPLE_CYCLES == len(result.cycles)
    # the same scenario and seed as the example's first run: the same report and table
    earlier = valvebench.load(example[0] / "seed-1")
    assert without_wall_clock(result.report) == without_wall_clock(earlier.report)
    pd.testing.assert_frame_equal(result.cycles, earlier.cycles, check_exact=True)
    assert result.cycles["closed_loop"].dtype == bool and result.cycles["valid"].dtype == bool
    assert result.cycles["cycle"].dtype == np.int64 and result.cycles["lift_mm"].dtype == np.float64
    assert sorted(result.plots) == ["lift_histograms", "step_response", "timing", "zeta_convergence"]
    assert all(path.is_file() and path.parent == result.path for path in result.plots.values())
    assert result.recording is None and result.summary == result.path / "summary.md"
    # the table is the run's: the report's first level from it
    level = result.report["levels"][0]
    steady = result.cycles[(result.cycles["cycle"] >= level["first_cycle"] + 9)
                           & (result.cycles["cycle"] < level["first_cycle"] + level["n_cycles"])]
    assert steady["lift_mm"].mean() == pytest.approx(level["mean_mm"], rel=1e-12)
    assert result.columns["lift_mm"].tolist() == result.cycles["lift_mm"].tolist()


def test_a_folder_with_only_csv_loads_the_same_table(example: tuple[Path, str], tmp_path: Path) -> None:
    folder = tmp_path / "csv-only"
    shutil.copytree(example[0] / "seed-2", folder)
    (folder / "cycles.parquet").unlink()
    pd.testing.assert_frame_equal(valvebench.load(folder).cycles, valvebench.load(example[0] / "seed-2").cycles,
                                  check_exact=True)


def test_compare_is_the_command_as_data(example: tuple[Path, str]) -> None:
    out = example[0]
    runs = [str(out / "seed-1"), str(out / "seed-2")]
    printed = subprocess.run([sys.executable, "-m", "valvebench.cli", "compare", *runs, "--json"],
                             capture_output=True, text=True, check=False, timeout=120)
    assert printed.returncode == 0, printed.stderr
    comparison = valvebench.compare(*runs)
    assert json.loads(printed.stdout) == comparison.data
    assert comparison.passed and comparison.failures == []
    table = comparison.table
    assert len(table) == 2 * len(comparison.data["rows"]) and set(table["run"]) == {"A", "B"}


def test_a_guard_on_real_runs_fails_just_inside_the_worsening_and_passes_just_outside(
        example: tuple[Path, str]) -> None:
    runs = [example[0] / "seed-1", example[0] / "seed-2"]
    comparison = valvebench.compare(*runs)
    worse = [row for row in comparison.data["rows"] if row["change"]["B"] == "worse" and row["better"] == "lower"]
    assert worse, "seed 2 is worse than seed 1 somewhere"
    metric = worse[0]["metric"]
    most = max(row["worse_by"]["B"] for row in comparison.data["rows"]
               if row["metric"] == metric and row["worse_by"]["B"] is not None)
    failed = valvebench.compare(*runs, fail_if_worse={metric: most * 0.99})
    assert not failed.passed and {failure["metric"] for failure in failed.failures} == {metric}
    assert valvebench.compare(*runs, fail_if_worse={metric: most * 1.01}).passed
    cli = subprocess.run([sys.executable, "-m", "valvebench.cli", "compare", *map(str, runs),
                          "--fail-if-worse", f"{metric}={most * 0.99!r}"], capture_output=True, text=True,
                         check=False, timeout=120)
    assert cli.returncode == 1 and f"regression: {metric}: " in cli.stderr


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"scenario": "no-such-scenario"}, "no-such-scenario"),
    ({"scenario": "paper-steps-1200", "cycles": 0}, "--cycles"),
    ({"scenario": "paper-steps-1200", "transport": "carrier-pigeon"}, "carrier-pigeon"),
    ({"scenario": "paper-steps-1200", "log": "no/such/folder/run.mcap"}, "folder no/such/folder does not exist"),
])
def test_bad_input_raises_value_error_and_runs_nothing(tmp_path: Path, kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=re.escape(message)) as caught:
        valvebench.run(out=tmp_path / "never", **kwargs)
    assert "Traceback" not in str(caught.value)
    assert not (tmp_path / "never").exists()


def test_a_scenario_object_is_refused_with_what_to_give() -> None:
    from common.scenario import load_scenario

    with pytest.raises(TypeError, match="a built-in scenario's name or a scenario file"):
        valvebench.run(load_scenario("warmup"))


def test_run_records_when_asked(tmp_path: Path) -> None:
    result = valvebench.run("paper-steps-5000", cycles=70, out=tmp_path / "rec", record=True, plots=False)
    assert result.recording == tmp_path / "rec" / "recording.rrd" and result.recording.stat().st_size > 0


def test_run_writes_a_message_log_when_asked_and_it_replays_bit_for_bit(tmp_path: Path) -> None:
    from valvebench.message_log import read_info
    from valvebench.replay import replay

    log = tmp_path / "run.mcap"
    result = valvebench.run("paper-steps-5000", cycles=70, seed=3, out=tmp_path / "logged", log=log,
                            plots=False)
    info = read_info(log)
    assert info.scenario.name == "paper-steps-5000" and info.scenario.seed == 3 and info.scenario.cycles == 70
    replayed = replay(log, "cpu1")
    assert replayed.identical and replayed.topics["command"].compared == result.report["n_cycles"] == 70


def test_load_refuses_what_is_not_a_run(tmp_path: Path) -> None:
    with pytest.raises(valvebench.RunFolderError, match="no such folder"):
        valvebench.load(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="has no report.json"):
        valvebench.load(tmp_path / "empty")


def test_compare_needs_two_runs_and_valid_guards(example: tuple[Path, str]) -> None:
    with pytest.raises(ValueError, match="at least two runs"):
        valvebench.compare(example[0] / "seed-1")
    with pytest.raises(ValueError, match="unknown metric 'lift'"):
        valvebench.compare(example[0] / "seed-1", example[0] / "seed-2", fail_if_worse={"lift": 1})


def test_importing_the_package_loads_nothing_heavy() -> None:
    heavy = ("numpy", "pandas", "pyarrow", "matplotlib", "numba", "zenoh", "rerun", "valvebench.runner")
    code = (f"import sys, valvebench\nheavy = {heavy!r}\n"
            "print(sorted(m for m in heavy if m in sys.modules))\n"
            "valvebench.load, valvebench.run, valvebench.compare, valvebench.Result\n"
            "print(sorted(m for m in heavy if m in sys.modules))\n")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False, timeout=60)
    assert result.returncode == 0, result.stderr
    assert result.stdout.splitlines() == ["[]", "[]"]
