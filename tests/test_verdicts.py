"""Honest verdicts through the real CLI: a run passes only if what it claims was measured and held."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest
from helpers import closed_loop_9mm

DOCS = Path(__file__).resolve().parents[1] / "docs"


SUPPLY_DROP = """
[[disturbance]]
quantity = "supply_pressure_kpa"
value = 100
at_cycle = {at_cycle}
"""


def run(tmp_path: Path, text: str, *options: str) -> tuple[subprocess.CompletedProcess, dict | None]:
    """``valvebench run`` of scenario ``text`` in a file; the process and its report (None if none)."""
    path = tmp_path / "scenario.toml"
    path.write_text(text, encoding="utf-8")
    out = tmp_path / "out"
    done = subprocess.run([sys.executable, "-m", "valvebench.cli", "run", str(path), "--no-rrd", "--no-plots",
                           "--no-progress", "--out", str(out), *options], capture_output=True, text=True, timeout=300)
    report = out / "report.json"
    return done, json.loads(report.read_text()) if report.exists() else None


def scenario(name: str = "verdict", rpm: int = 1200, oil_temp_c: float = 40, cycles: int = 340,
             extra: str = "") -> str:
    return closed_loop_9mm(name, rpm, oil_temp_c, cycles, extra)


def test_a_valve_that_stops_opening_fails_the_levels_it_belongs_to(tmp_path: Path) -> None:
    expectation = '[[expect]]\nmetric = "max_ss_abs_error_mm"\nref_mm = 9.0\nmax = 0.5\n'
    done, report = run(tmp_path, scenario(extra=SUPPLY_DROP.format(at_cycle=150) + expectation))
    assert done.returncode == 1, done.stdout + done.stderr
    level = report["levels"][0]
    assert level["n_invalid_cycles"] > 150 and level["valid_fraction"] < 0.5
    assert level["max_ss_abs_error_mm"] == pytest.approx(9.0)  # an unopened valve misses the whole reference
    assert "FAIL max_ss_abs_error_mm @ 9 mm" in done.stdout
    assert "FAIL valid_fraction" in done.stdout and "cycles not measured" in done.stdout


def test_a_valve_that_never_opens_fails_without_any_expectation(tmp_path: Path) -> None:
    done, report = run(tmp_path, scenario(extra=SUPPLY_DROP.format(at_cycle=0)))
    assert done.returncode == 1, done.stdout + done.stderr
    assert report["levels"] and report["levels"][0]["valid_fraction"] == 0.0
    assert [result["metric"] for result in report["expectations"]] == ["valid_fraction"]
    assert report["passed"] is False


def test_an_estimate_that_never_moved_has_not_converged(tmp_path: Path) -> None:
    expectations = '[[expect]]\nmetric = "zeta_o_cycles_to_90pct"\nmax = 25\n'
    done, report = run(tmp_path, scenario(oil_temp_c=-30, cycles=150, extra=expectations))
    assert done.returncode == 1, done.stdout + done.stderr
    assert report["zeta_o_cycles_to_90pct"] is None
    assert "never moved from its initial value" in report["unevaluated"]["zeta_o_cycles_to_90pct"]
    assert re.search(r"FAIL zeta_o_cycles_to_90pct \(max 25\): not evaluated \(ζ̂_o never moved", done.stdout)


def test_a_shortened_run_says_what_it_no_longer_checks(tmp_path: Path) -> None:
    out = tmp_path / "short"
    done = subprocess.run([sys.executable, "-m", "valvebench.cli", "run", "paper-steps-1200", "--cycles", "300",
                           "--no-rrd", "--no-plots", "--no-progress", "--out", str(out)], capture_output=True,
                          text=True, timeout=300)
    assert done.returncode == 0, done.stdout + done.stderr
    report = json.loads((out / "report.json").read_text())
    assert report["scenario_cycles"] == 2560 and len(report["not_checked"]) == 8
    assert {item["ref_mm"] for item in report["not_checked"]} == {6.0, 10.0, 7.0, 9.0}
    assert "8 of its expectations are not checked" in done.stdout
    summary = (out / "summary.md").read_text()
    assert "shortened by `--cycles` to 300 of the scenario's 2560 cycles" in summary
    assert "8 not checked (run shortened)" in summary


def test_the_documented_example_scenario_passes(tmp_path: Path) -> None:
    text = re.search(r"```toml\n(.*?)```", (DOCS / "scenarios.md").read_text(), re.S)[1]
    done, report = run(tmp_path, text)
    assert done.returncode == 0, done.stdout + done.stderr
    assert report["passed"] and len(report["expectations"]) == 5


def test_the_bench_keeps_its_own_interlock_at_low_speed(tmp_path: Path) -> None:
    done, report = run(tmp_path, scenario(rpm=500, cycles=200))
    assert done.returncode == 0, done.stdout + done.stderr
    assert report["interlock_trips"] == 0
    assert "warning" not in done.stdout


@pytest.mark.parametrize(("text", "message"), [
    ('name = "../../etc/evil"\nrpm = 1200\n', "is not a plain name"),
    ('name = "/tmp/abs"\nrpm = 1200\n', "is not a plain name"),
    ('name = "big"\nrpm = 1200\ncycles = 9223372036854775807\n', "'cycles' = 9223372036854775807 is out of range"),
    ('name = "late"\nrpm = 1200\ncycles = 100\n[[disturbance]]\nquantity = "oil_temp_c"\nvalue = 60\nat_s = 10.0\n',
     "'at_s' = 10.0 is past the end of the run"),
])
def test_bad_scenarios_are_refused_before_anything_runs(tmp_path: Path, text: str, message: str) -> None:
    done, report = run(tmp_path, text)
    assert done.returncode == 2 and message in done.stderr, done.stderr
    assert "Traceback" not in done.stderr and report is None


def test_a_byte_order_mark_is_not_a_statement(tmp_path: Path) -> None:
    done, _ = run(tmp_path, "\ufeff" + scenario(cycles=70))
    assert done.returncode == 0, done.stdout + done.stderr


def test_a_sweep_too_large_to_finish_is_refused_at_once() -> None:
    done = subprocess.run([sys.executable, "-m", "valvebench.cli", "sweep", "--rpm", "500:7000:7", "--oil-temp",
                           "-30:150:0.2", "--lag-ms", "2.5:8:0.01"], capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and "the sweep has 461202979 points" in done.stderr


def test_scenarios_lists_whole_sentences() -> None:
    done = subprocess.run([sys.executable, "-m", "valvebench.cli", "scenarios"], capture_output=True, text=True,
                          timeout=60)
    entries = re.split(r"\n(?=\S)", done.stdout.strip())
    assert len(entries) >= 10
    for entry in entries:
        assert re.search(r"[.)]$", entry), entry  # a description ends where its sentence does
