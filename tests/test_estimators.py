"""Plug-in estimators (docs/estimators.md): a user's package, bad plug-ins, the default estimator unchanged.

The user's package is made in a temporary folder: the minimal estimator of docs/estimators.md
(that very text), estimators that fail in every way, and a ``.dist-info`` whose
``entry_points.txt`` registers them in ``valvebench.estimators``, so that ``importlib.metadata``
finds them as it finds an installed package's (the folder goes on ``PYTHONPATH``; no pip), as
tests/test_laws.py does for laws.
"""

from __future__ import annotations

import json
import subprocess
import time
import sys
from dataclasses import fields
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from common.scenario import parse_scenario
from helpers import (assert_same_columns, cli_with_user_site, closed_loop_9mm, env_with_path, report_in,
                     run_with_user_site, short_steps, user_package_fixtures)
from services.cpu2_fast.estimator import (BUILTIN_ESTIMATORS, EstimatorSetup, EstimatorWindow, ZetaEstimate,
                                          load_estimator)
from services.cpu2_fast.mras import ZETA_START
from services.cpu2_fast.paper import PaperEstimator
from valvebench.report import compute_report
from valvebench.runner import run_inproc

DOCS = Path(__file__).resolve().parent.parent / "docs" / "estimators.md"
PACKAGE = "valvebench_userest"

FAULTY = '''
import math

from services.cpu2_fast.estimator import Estimator, ZetaEstimate
from services.cpu2_fast.paper import PaperEstimator

FAIL = {5: ("opening", "raise"), 8: ("closing", "nan"), 11: ("opening", "bounds"), 14: ("closing", "type"),
        17: ("opening", "text"), 20: ("closing", "flag"), 23: ("opening", "inf"), 26: ("closing", "low")}


class Flaky(PaperEstimator):
    """The paper's estimator, but some windows go wrong, each in its own way."""

    def opening(self, window):
        return self._fail(window, "opening") or super().opening(window)

    def closing(self, window):
        return self._fail(window, "closing") or super().closing(window)

    def _fail(self, window, method):
        where, how = FAIL.get(window.cycle, (None, None))
        if where != method:
            return None
        if how == "raise":
            raise ZeroDivisionError("bad luck")
        return {"nan": ZetaEstimate(math.nan), "bounds": ZetaEstimate(7.5), "type": 1.2,
                "text": ZetaEstimate("1.2"), "flag": ZetaEstimate(1.2, converged="yes"),
                "inf": ZetaEstimate(math.inf), "low": ZetaEstimate(0.1)}[how]


class AlwaysRaises:
    def __init__(self, setup):
        pass

    def opening(self, window):
        raise RuntimeError("never works")

    def closing(self, window):
        raise RuntimeError("never works")


class NoClosing:
    def __init__(self, setup):
        pass

    def opening(self, window):
        return ZetaEstimate(1.0)


class OnlyTheBase(Estimator):
    """Derives from the base class and forgets to write its methods."""


class TwoArguments:
    def __init__(self, setup):
        pass

    def opening(self, window, extra):
        pass

    def closing(self, window):
        pass


class SetupFails:
    def __init__(self, setup):
        raise RuntimeError("no model file")

    def opening(self, window):
        pass

    def closing(self, window):
        pass


def a_function(setup):
    pass
'''

FAILED_CYCLES = {5: "zeta_o_hat", 8: "zeta_c_hat", 11: "zeta_o_hat", 14: "zeta_c_hat", 17: "zeta_o_hat",
                 20: "zeta_c_hat", 23: "zeta_o_hat", 26: "zeta_c_hat"}
"""The events Flaky fails, with the ζ̂ it fails there."""

ENTRY_POINTS = f"""[valvebench.estimators]
halfway = {PACKAGE}:HalfwayEstimator
flaky = {PACKAGE}.faulty:Flaky
broken-import = {PACKAGE}.broken:Estimator
"""


user_site, on_path = user_package_fixtures(PACKAGE, DOCS, "A minimal estimator", FAULTY, ENTRY_POINTS)


def _naming(text: str, estimator: str) -> str:
    """A scenario's text with ``[identification] estimator`` set (the table is there already)."""
    return text.replace("[identification]\n", f'[identification]\nestimator = "{estimator}"\n', 1)


def _scenario_file(tmp_path: Path, estimator: str | None = None) -> Path:
    path = tmp_path / "short.toml"
    if not path.exists() or estimator:
        path.write_text(short_steps() if estimator is None else _naming(short_steps(), estimator))
    return path


def _run(tmp_path: Path, user_site: Path, out: str, *args: str, scenario: Path | None = None,
         transport: str = "inproc") -> tuple[subprocess.CompletedProcess, Path]:
    return run_with_user_site(tmp_path, user_site, scenario or _scenario_file(tmp_path), out, *args,
                              transport=transport)


# -- a user's estimator, installed: by entry point and by module:Class, in process and over Zenoh ----------


def test_a_users_estimator_runs_by_entry_point_and_by_module_class_in_process_and_over_zenoh(tmp_path, user_site):
    reports = {}
    for transport in ("inproc", "zenoh"):
        for estimator in ("halfway", f"{PACKAGE}:HalfwayEstimator"):
            done, folder = _run(tmp_path, user_site, f"{transport}-{estimator.replace(':', '-')}",
                                "--estimator", estimator, transport=transport)
            assert done.returncode in (0, 1), done.stderr
            report = report_in(folder)
            assert report["estimator"] == report["scenario"]["identification"]["estimator"] == estimator
            assert report["estimator_target"] == f"{PACKAGE}:HalfwayEstimator"
            assert report["estimator_errors"] == 0
            assert f"`{estimator}`" in (folder / "summary.md").read_text()
            cycles = pd.read_parquet(folder / "cycles.parquet")
            assert not cycles["estimator_error"].any()
            # the user's estimator identified: half the Gauss-Newton way per event, converged after ten
            converged = cycles["zeta_o_converged"] & cycles["zeta_c_converged"]
            assert not converged[:9].any() and converged[9:].all()
            assert report["zeta_o_cycles_to_90pct"] <= 6 and report["zeta_c_cycles_to_90pct"] <= 12  # paper: 16-17
            report["estimator"] = report["scenario"]["identification"]["estimator"] = "-"  # checked above
            reports[transport, estimator] = report
    first = next(iter(reports.values()))
    assert all(report == first for report in reports.values())


def test_an_estimator_that_fails_windows_is_counted_and_zeta_kept_the_same_way_in_process_and_over_zenoh(
        tmp_path, user_site):
    reports, tables = [], []
    for transport in ("inproc", "zenoh"):
        done, folder = _run(tmp_path, user_site, transport, "--estimator", "flaky", transport=transport)
        assert done.returncode in (0, 1), done.stderr
        reports.append(report_in(folder))
        tables.append(pd.read_parquet(folder / "cycles.parquet"))
        if transport == "inproc":  # the first five are logged, by name and cycle, then counted only
            assert ("estimator 'flaky' failed for the event of cycle 5: opening() raised ZeroDivisionError: bad luck"
                    " (faulty.py") in done.stderr
            assert "failed for the event of cycle 8: closing() returned a ζ̂ that is not a finite number" in done.stderr
            assert "cycle 11: opening() returned ζ̂ = 7.5, outside [0.2, 5]" in done.stderr
            assert "cycle 14: closing() returned float, not a ZetaEstimate" in done.stderr
            assert "cycle 17: opening() returned a ζ̂ that is not a finite number ('1.2')" in done.stderr
            assert "cycle 20" not in done.stderr and "further failures are counted, not logged" in done.stderr
            assert f"{len(FAILED_CYCLES)} events the estimator failed" in done.stdout
    assert_same_columns(*({name: np.asarray(table[name]) for name in table} for table in tables))
    assert reports[0] == reports[1]
    table = tables[0]
    assert reports[0]["estimator_errors"] == len(FAILED_CYCLES)
    assert list(table.index[table["estimator_error"]]) == list(FAILED_CYCLES)
    for cycle, column in FAILED_CYCLES.items():  # the failed ζ̂ kept from the event before; the other moved on
        assert table.at[cycle, column] == table.at[cycle - 1, column], (cycle, column)
        other = "zeta_c_hat" if column == "zeta_o_hat" else "zeta_o_hat"
        assert table.at[cycle, other] != table.at[cycle - 1, other], (cycle, other)
    assert table["valid"].all() and reports[0]["n_cycles"] == 90
    assert table["closed_loop"][60:].all()  # the bench went on and closed its loop


def test_an_estimator_that_always_fails_costs_only_its_windows(on_path):
    guard = '[[expect]]\nmetric = "estimator_errors"\nmax = 0\n'
    scenario = parse_scenario(_naming(short_steps(extra=guard), f"{PACKAGE}.faulty:AlwaysRaises"), "<short>")
    result = run_inproc(scenario)
    report = compute_report(result.cycles, scenario, result.run_info())
    cycles = result.cycles
    assert report["n_cycles"] == 90 and cycles["valid"].all()
    assert report["estimator_errors"] == 90 and cycles["estimator_error"].all()
    verdict = next(result for result in report["expectations"] if result["metric"] == "estimator_errors")
    assert not verdict["passed"] and not report["passed"]
    # ζ̂ never leaves its start, never converges: CPU1 stays in open loop, the plant runs on
    assert (cycles["zeta_o_hat"] == ZETA_START).all() and (cycles["zeta_c_hat"] == ZETA_START).all()
    assert not cycles["zeta_o_converged"].any() and not cycles["closed_loop"].any()


# -- bad plug-ins: exit 2 before anything runs, a message naming the plug-in, no traceback ------------------


@pytest.mark.parametrize(("estimator", "message"), [
    ("no_such_package_xyz:Estimator", "cannot import module 'no_such_package_xyz': ModuleNotFoundError"),
    (f"{PACKAGE}.broken:Estimator", ("cannot import module 'valvebench_userest.broken': ZeroDivisionError: division"
                                     " by zero (broken.py, line 3)")),
    ("broken-import", ("(entry point 'valvebench_userest.broken:Estimator' of package 'valvebench-userest'): cannot"
                       " import")),
    (f"{PACKAGE}:NoSuchEstimator", "module 'valvebench_userest' has no 'NoSuchEstimator'"),
    (f"{PACKAGE}.faulty:a_function", "'a_function' is a function, not a class"),
    (f"{PACKAGE}.faulty:NoClosing", "is not an estimator: it has no closing(self, window) method"),
    (f"{PACKAGE}.faulty:OnlyTheBase", ("is not an estimator: it has no opening(self, window) method; it has no"
                                       " closing(self, window) method")),
    (f"{PACKAGE}.faulty:TwoArguments", "opening(self, window, extra) does not take one argument besides self"),
    (f"{PACKAGE}.faulty:SetupFails", "SetupFails(setup) failed: RuntimeError: no model file (faulty.py, line"),
    ("rls", ("unknown estimator 'rls': not a built-in (paper, fast), no installed package registers it in the"
             " entry-point group 'valvebench.estimators' (registered: broken-import, flaky, halfway)")),
])
def test_a_bad_plug_in_is_refused_before_anything_runs(tmp_path, user_site, estimator, message):
    done, folder = _run(tmp_path, user_site, "refused", "--estimator", estimator)
    assert done.returncode == 2
    assert done.stderr.startswith("error: --estimator: ") and f"estimator {estimator!r}" in done.stderr, done.stderr
    assert message in done.stderr and done.stderr.count("\n") == 1, done.stderr
    assert not folder.exists()


def test_a_bad_estimator_in_a_scenario_is_refused_with_the_file_named_over_zenoh_too(tmp_path, user_site):
    scenario = _scenario_file(tmp_path, "rls")
    done, folder = _run(tmp_path, user_site, "refused", scenario=scenario, transport="zenoh")
    assert done.returncode == 2 and not folder.exists()
    assert done.stderr.startswith(f"error: {scenario}: [identification] estimator: unknown estimator 'rls'"), \
        done.stderr


def test_the_cpu2_service_refuses_a_bad_estimator_before_it_connects(tmp_path, user_site):
    done = subprocess.run([sys.executable, "-m", "services.cpu2_fast", "--mode", "lockstep", "--scenario",
                           str(_scenario_file(tmp_path)), "--estimator", f"{PACKAGE}.faulty:NoClosing"],
                          capture_output=True, text=True, timeout=120, env=env_with_path(user_site))
    assert done.returncode == 2
    assert "Traceback" not in done.stderr and "is not an estimator" in done.stderr
    assert "session" not in done.stderr  # it never opened its Zenoh session


def test_estimators_lists_the_built_ins_and_the_installed_ones_with_what_is_wrong_with_a_broken_one(
        tmp_path, user_site):
    done = cli_with_user_site(tmp_path, user_site, "estimators")
    assert done.returncode == 0, done.stderr
    lines = {line.split()[0]: line for line in done.stdout.splitlines()}
    assert list(lines) == ["paper", "fast", "broken-import", "flaky", "halfway"]
    assert "services.cpu2_fast.paper:FastEstimator: The paper's MIT rule with a high gain of 0.3" in lines["fast"]
    assert f"{PACKAGE}:HalfwayEstimator: Half the way" in lines["halfway"]
    assert "cannot be used: " in lines["broken-import"] and "ZeroDivisionError" in lines["broken-import"]


def test_the_python_api_takes_an_estimator_and_refuses_a_bad_one(tmp_path, user_site, monkeypatch):
    import valvebench

    monkeypatch.setenv("PYTHONPATH", env_with_path(user_site)["PYTHONPATH"])
    with pytest.raises(ValueError, match="unknown estimator 'rls'"):
        valvebench.run(_scenario_file(tmp_path), estimator="rls", out=tmp_path / "api-refused")
    assert not (tmp_path / "api-refused" / "report.json").exists()


# -- replay: CPU2 with another estimator than the logged run's ------------------------------------------


def test_replay_of_cpu2_takes_another_estimator_and_reports_its_differences(tmp_path, user_site):
    log = tmp_path / "run.mcap"
    done, _ = _run(tmp_path, user_site, "logged", "--log", str(log))
    assert done.returncode == 0, done.stderr
    same = cli_with_user_site(tmp_path, user_site, "replay", str(log), "--service", "cpu2", "--estimator", "paper")
    assert same.returncode == 0, same.stdout + same.stderr  # the logged run's own estimator, named
    changed = cli_with_user_site(tmp_path, user_site, "replay", str(log), "--service", "cpu2", "--estimator", "fast",
                                 "--json")
    assert changed.returncode == 1, changed.stdout + changed.stderr
    fields_ = json.loads(changed.stdout)["outputs"]["estimates"]["fields"]
    assert fields_["zeta_open_hat"]["events"] > 0 and fields_["zeta_close_hat"]["events"] > 0
    refused = cli_with_user_site(tmp_path, user_site, "replay", str(log), "--service", "cpu1", "--estimator", "fast")
    assert refused.returncode == 2 and "cpu2" in refused.stderr
    unknown = cli_with_user_site(tmp_path, user_site, "replay", str(log), "--service", "cpu2", "--estimator", "rls")
    assert unknown.returncode == 2 and "unknown estimator 'rls'" in unknown.stderr


# -- the shipped estimators ------------------------------------------------------------------------------


def test_the_default_estimator_is_paper_and_naming_it_changes_nothing(tmp_path, user_site):
    (tmp_path / "named").mkdir()
    named = _scenario_file(tmp_path / "named", "paper")
    reports = []
    for out, args, scenario in (("default", (), None), ("option", ("--estimator", "paper"), None),
                                ("scenario", (), named)):
        done, folder = _run(tmp_path, user_site, out, *args, scenario=scenario)
        assert done.returncode == 0, done.stderr
        report = report_in(folder)
        report["scenario"].pop("source")
        reports.append(report)
    assert reports[0] == reports[1] == reports[2]
    assert reports[0]["estimator"] == "paper" and reports[0]["estimator_target"] == BUILTIN_ESTIMATORS["paper"]
    assert reports[0]["estimator_errors"] == 0


@pytest.mark.parametrize("rpm", [1200, 5000])
def test_fast_identifies_zeta_within_twelve_events_where_paper_takes_more(rpm):
    reports, runs = {}, {}
    for estimator in ("paper", "fast"):
        sc = parse_scenario(_naming(closed_loop_9mm(estimator, rpm, cycles=120), estimator), "<est>")
        assert sc.identification.estimator == estimator
        result = run_inproc(sc)
        runs[estimator] = result.cycles
        reports[estimator] = compute_report(result.cycles, sc, result.run_info())
    for name in ("zeta_o", "zeta_c"):
        assert reports["paper"][f"{name}_cycles_to_90pct"] > 12, reports["paper"][f"{name}_cycles_to_90pct"]
        assert reports["fast"][f"{name}_cycles_to_90pct"] <= 12, reports["fast"][f"{name}_cycles_to_90pct"]
        assert reports["fast"][f"{name}_final"] == pytest.approx(reports["paper"][f"{name}_final"], abs=0.03)
    assert reports["fast"]["estimator_errors"] == 0 and reports["fast"]["estimator_target"] == BUILTIN_ESTIMATORS["fast"]
    if rpm == 1200:  # "fast" is the paper's rule at a gain of 0.3, what [identification] mras_gain = 0.3 gives
        text = closed_loop_9mm("gain", rpm, cycles=120).replace("[identification]\n", "[identification]\nmras_gain = 0.3\n")
        sc = parse_scenario(text, "<gain>")
        assert_same_columns(runs["fast"], run_inproc(sc).cycles)


def test_fast_is_the_paper_estimator_with_a_higher_gain():
    paper, fast = (load_estimator(name).cls for name in ("paper", "fast"))
    assert issubclass(fast, paper) and fast.high_gain == 0.3 and paper.high_gain == 0.12
    assert {name for name in vars(fast) if not name.startswith("__")} == {"high_gain"}


def test_the_interface_is_documented():
    text = DOCS.read_text(encoding="utf-8")
    for record in (EstimatorSetup, EstimatorWindow, ZetaEstimate):
        assert f"`{record.__name__}" in text
        missing = [f.name for f in fields(record) if f"`{f.name}`" not in text]
        assert not missing, (record.__name__, missing)
    for name in BUILTIN_ESTIMATORS:
        assert f"### `{name}`" in text


class _SlowEstimator(PaperEstimator):
    """The paper's estimator, 5 ms late with every opening window (too slow for a realtime bench)."""

    def opening(self, window):
        time.sleep(5e-3)
        return super().opening(window)


def test_frames_over_cpu2s_budget_are_counted_and_the_first_logged_with_the_estimators_name(caplog):
    """CPU2's shell, fed a real plant's frames in lockstep with CPU1: with a 5 ms estimator the
    frame that ends each event's opening window is over the 2 ms budget, however loaded the machine."""
    import logging

    from common.bus import LocalNetwork
    from common.clock import MonotonicClock
    from common.params import ActuatorParams
    from common.stats import LoopStats
    from services.cpu1_event.configure import cpu1_from_scenario
    from services.cpu2_fast import shell
    from services.cpu2_fast.core import Cpu2Config, Cpu2Core
    from services.cpu2_fast.estimator import LoadedEstimator
    from services.plant_bench.configure import plant_from_scenario

    scenario = parse_scenario(short_steps(5000), "<short>")
    nominal = ActuatorParams().nominal()
    slow = LoadedEstimator("slow", "tests.test_estimators:_SlowEstimator", _SlowEstimator)
    plant, cpu1 = plant_from_scenario(scenario, 1), cpu1_from_scenario(scenario, nominal)
    cpu2 = Cpu2Core(Cpu2Config(nominal=nominal, rpm=scenario.rpm, estimator=slow))
    network = LocalNetwork()
    bus, listener = network.bus("t", "cpu2"), network.bus("t", "cpu1")
    estimates = []
    listener.subscribe("estimates", estimates.append)
    stats = LoopStats("cpu2")
    handlers = shell._Handlers(bus, MonotonicClock(), cpu2, stats)
    schedule = cpu2.on_command(cpu1.start())
    plant.apply_schedule(schedule)
    horizon, answered = schedule.horizon_deg, 0
    with caplog.at_level(logging.WARNING, logger="cpu2"):
        while len(estimates) < 8:
            frame, _ = plant.step(max(plant.ticks_before(horizon, 250), 1))
            handlers.on_frame(frame)  # the shell: the core, its timing, the estimates published
            for est in estimates[answered:]:
                schedule = cpu2.on_command(cpu1.on_estimates(est))
                plant.apply_schedule(schedule)
                horizon = max(horizon, schedule.horizon_deg)
            answered = len(estimates)
    measured = sum(1 for est in estimates if est.valid)
    assert measured >= 6 and stats.counters.get("slow_frames", 0) >= measured
    warned = [r.getMessage() for r in caplog.records if "over CPU2's budget" in r.getMessage()]
    assert len(warned) == 1 and "'slow' (tests.test_estimators:_SlowEstimator)" in warned[0]
