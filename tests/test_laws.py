"""Plug-in control laws (docs/laws.md): a user's package, bad plug-ins, the default law unchanged.

The user's package is made in a temporary folder: the minimal law of docs/laws.md (that
very text), laws that fail in every way, and a ``.dist-info`` whose ``entry_points.txt``
registers them in ``valvebench.laws``, so that ``importlib.metadata`` finds them as it
finds an installed package's (the folder goes on ``PYTHONPATH``; no pip).
"""

from __future__ import annotations

import math
import subprocess
import sys
from dataclasses import fields
from pathlib import Path

import pandas as pd
import pytest

from common.scenario import parse_scenario
from helpers import (assert_same_columns, cli_with_user_site, env_with_path, report_in, run_with_user_site,
                     short_steps, user_package_fixtures)
from services.cpu1_event.law import BUILTIN_LAWS, LawCommand, LawEvent, LawSetup, load_law
from valvebench.report import compute_report
from valvebench.runner import run_inproc

DOCS = Path(__file__).resolve().parent.parent / "docs" / "laws.md"
PACKAGE = "valvebench_userlaw"

FAULTY = '''
import math

from services.cpu1_event.law import Law, LawCommand
from services.cpu1_event.paper import PaperLaw

FAIL_CYCLES = {63: "raise", 67: "nan", 71: "window", 73: "on_time", 77: "lag", 81: "type", 83: "text", 85: "inf",
               87: "diagnostics"}


class Flaky(PaperLaw):
    """The paper's law, but some events go wrong, each in its own way."""

    def command(self, event):
        out = super().command(event)
        how = FAIL_CYCLES.get(event.cycle)
        if how == "raise":
            raise ZeroDivisionError("bad luck")
        if how == "nan":
            return LawCommand(math.nan, out.lag_s, out.sol1_off_deg)
        if how == "window":
            return LawCommand(400.0, out.lag_s, 500.0)
        if how == "on_time":
            return LawCommand(out.sol1_on_deg, out.lag_s, out.sol1_on_deg + event.max_on_deg + 5.0)
        if how == "lag":
            return LawCommand(out.sol1_on_deg, 0.05, out.sol1_off_deg)
        if how == "type":
            return {"sol1_on_deg": out.sol1_on_deg}
        if how == "text":
            return LawCommand("10", out.lag_s, out.sol1_off_deg)
        if how == "inf":  # an infinite diagnostic is recorded as none: the command itself is fine
            return LawCommand(out.sol1_on_deg, out.lag_s, out.sol1_off_deg, lag_ff_s=math.inf, lag_i_s=out.lag_i_s)
        if how == "diagnostics":
            return LawCommand(out.sol1_on_deg, out.lag_s, out.sol1_off_deg, lag_ff_s="5 ms")
        return out


class AlwaysRaises:
    def __init__(self, setup):
        pass

    def command(self, event):
        raise RuntimeError("never works")


class ObserveRaises(PaperLaw):
    def observe(self, estimates):
        if estimates.cycle == 70:
            raise KeyError("no such delay")
        super().observe(estimates)


class Vandal(PaperLaw):
    """The paper's law, which then scribbles over what it was given."""

    def observe(self, estimates):
        super().observe(estimates)
        estimates.valid, estimates.lift_m, estimates.zeta_open_converged = False, 0.0, False

    def command(self, event):
        out = super().command(event)
        event.estimates.lift_m = math.nan
        event.last.lag_s, event.last.ref_lift_m, event.last.closed_loop = 0.0, 1.0, False
        return out


class NoCommand:
    def __init__(self, setup):
        pass


class OnlyTheBase(Law):
    """Derives from the base class and forgets to write command()."""


class TwoArguments:
    def __init__(self, setup):
        pass

    def command(self, event, extra):
        pass


class SetupFails:
    def __init__(self, setup):
        raise RuntimeError("no gains file")

    def command(self, event):
        pass


def a_function(setup):
    pass
'''

ENTRY_POINTS = f"""[valvebench.laws]
integral = {PACKAGE}:IntegralLaw
flaky = {PACKAGE}.faulty:Flaky
broken-import = {PACKAGE}.broken:Law
"""


user_site, on_path = user_package_fixtures(PACKAGE, DOCS, "A minimal law", FAULTY, ENTRY_POINTS)


def _scenario_file(tmp_path: Path, extra: str = "") -> Path:
    path = tmp_path / "short.toml"
    if not path.exists() or extra:
        path.write_text(short_steps(extra=extra))
    return path


def _run(tmp_path: Path, user_site: Path, out: str, *args: str, scenario: Path | None = None,
         transport: str = "inproc") -> tuple[subprocess.CompletedProcess, Path]:
    return run_with_user_site(tmp_path, user_site, scenario or _scenario_file(tmp_path), out, *args,
                              transport=transport)


# -- a user's law, installed: by entry point and by module:Class, in process and over Zenoh ------


def test_a_users_law_runs_by_entry_point_and_by_module_class_in_process_and_over_zenoh(tmp_path, user_site):
    reports = {}
    for transport in ("inproc", "zenoh"):
        for law in ("integral", f"{PACKAGE}:IntegralLaw"):
            done, folder = _run(tmp_path, user_site, f"{transport}-{law.replace(':', '-')}", "--law", law,
                                transport=transport)
            assert done.returncode in (0, 1), done.stderr
            report = report_in(folder)
            assert report["law"] == report["scenario"]["control"]["law"] == law
            assert report["law_target"] == f"{PACKAGE}:IntegralLaw"
            assert report["law_errors"] == 0
            assert f"`{law}`" in (folder / "summary.md").read_text()
            cycles = pd.read_parquet(folder / "cycles.parquet")
            closed = cycles[cycles["closed_loop"]]
            assert len(closed) == 30 and not closed["law_error"].any()
            # the user's law decided: no feedforward, and the timing held where open loop had it
            assert closed["lag_ff_ms"].isna().all() and (closed["sol1_on_deg"] == 10.0).all()
            report["law"] = report["scenario"]["control"]["law"] = "-"  # the one difference, checked above
            reports[transport, law] = report
    first = next(iter(reports.values()))
    assert all(report == first for report in reports.values())


def test_a_law_that_fails_events_is_counted_and_stood_in_for_the_same_way_in_process_and_over_zenoh(
        tmp_path, user_site):
    reports, tables = [], []
    for transport in ("inproc", "zenoh"):
        done, folder = _run(tmp_path, user_site, transport, "--law", "flaky", transport=transport)
        assert done.returncode in (0, 1), done.stderr
        reports.append(report_in(folder))
        tables.append(pd.read_parquet(folder / "cycles.parquet"))
    assert reports[0] == reports[1]
    failed = [63, 67, 71, 73, 77, 81, 83, 87]
    assert reports[0]["law_errors"] == len(failed)
    table = tables[0]
    assert list(table.index[table["law_error"]]) == failed
    for cycle in failed:  # the last good command again (the one before it, never a failed one)
        for column in ("lag_ms", "sol1_on_deg", "sol1_off_deg"):
            assert table.at[cycle, column] == table.at[cycle - 1, column], (cycle, column)
        assert table.at[cycle, "closed_loop"] and math.isnan(table.at[cycle, "lag_ff_ms"])
    assert not table.at[85, "law_error"] and math.isnan(table.at[85, "lag_ff_ms"]) and table.at[85, "closed_loop"]
    assert table["valid"].all() and reports[0]["n_cycles"] == 90


def test_the_law_errors_of_an_in_process_run_are_logged_by_name_and_cycle(tmp_path, user_site):
    done, _ = _run(tmp_path, user_site, "logged", "--law", "flaky")
    assert "law 'flaky' failed for the command of cycle 63: command() raised ZeroDivisionError: bad luck (faulty.py" in done.stderr
    assert "law 'flaky' failed for the command of cycle 67: returned a timing that is not a finite number" in done.stderr
    assert "8 events the control law failed" in done.stdout


@pytest.mark.parametrize(("law", "expected"), [
    ("AlwaysRaises", 30),  # every closed-loop event, from the first
    ("ObserveRaises", 1),  # cycle 70's estimates, taken in closed loop
])
def test_every_failure_costs_only_its_event(on_path, law, expected):
    guard = '[[expect]]\nmetric = "law_errors"\nmax = 0\n'
    scenario = parse_scenario(short_steps(extra=f'{guard}[control]\nlaw = "{PACKAGE}.faulty:{law}"\n'), "<short>")
    result = run_inproc(scenario)
    report = compute_report(result.cycles, scenario, result.run_info())
    assert report["law_errors"] == expected and report["n_cycles"] == 90
    verdict = next(result for result in report["expectations"] if result["metric"] == "law_errors")
    assert not verdict["passed"] and not report["passed"]
    errors = result.cycles["law_error"]
    assert errors.sum() == expected
    if law == "AlwaysRaises":  # no good command ever: the open-loop one stands in
        assert not result.cycles["closed_loop"][60:].any() and (result.cycles["lag_ms"][60:] == 5.0).all()
    else:  # the command after cycle 70's estimates is held
        assert errors[71] and result.cycles["lag_ms"][71] == result.cycles["lag_ms"][70]


def test_a_law_that_changes_its_inputs_changes_nothing_else(on_path):
    """It is handed copies: CPU1 and the run's record keep the estimates and commands as they were."""
    runs = [run_inproc(parse_scenario(short_steps(extra=f'[control]\nlaw = "{law}"\n'), "<short>")).cycles
            for law in ("paper", f"{PACKAGE}.faulty:Vandal")]
    assert_same_columns(*runs)


# -- bad plug-ins: exit 2 before anything runs, a message naming the plug-in, no traceback ------------------


@pytest.mark.parametrize(("law", "message"), [
    ("no_such_package_xyz:Law", "cannot import module 'no_such_package_xyz': ModuleNotFoundError"),
    (f"{PACKAGE}.broken:Law", ("cannot import module 'valvebench_userlaw.broken': ZeroDivisionError: division by"
                               " zero (broken.py, line 3)")),
    ("broken-import", "(entry point 'valvebench_userlaw.broken:Law' of package 'valvebench-userlaw'): cannot import"),
    (f"{PACKAGE}:NoSuchLaw", "module 'valvebench_userlaw' has no 'NoSuchLaw'"),
    (f"{PACKAGE}.faulty:a_function", "'a_function' is a function, not a class"),
    (f"{PACKAGE}.faulty:NoCommand", "is not a control law: it has no command(self, ...) method"),
    (f"{PACKAGE}.faulty:OnlyTheBase", "is not a control law: it has no command(self, ...) method"),
    (f"{PACKAGE}.faulty:TwoArguments", "command(self, event, extra) does not take one argument besides self"),
    (f"{PACKAGE}.faulty:SetupFails", "SetupFails(setup) failed: RuntimeError: no gains file (faulty.py, line"),
    ("pid", (f"unknown law 'pid': not a built-in ({', '.join(BUILTIN_LAWS)}), no installed package registers it in the"
             " entry-point group 'valvebench.laws' (registered: broken-import, flaky, integral)")),
])
def test_a_bad_plug_in_is_refused_before_anything_runs(tmp_path, user_site, law, message):
    done, folder = _run(tmp_path, user_site, "refused", "--law", law)
    assert done.returncode == 2
    assert done.stderr.startswith("error: --law: ") and f"law {law!r}" in done.stderr, done.stderr
    assert message in done.stderr and done.stderr.count("\n") == 1, done.stderr
    assert not folder.exists()


def test_a_bad_law_in_a_scenario_is_refused_with_the_file_named_over_zenoh_too(tmp_path, user_site):
    scenario = _scenario_file(tmp_path, '[control]\nlaw = "pid"\n')
    done, folder = _run(tmp_path, user_site, "refused", scenario=scenario, transport="zenoh")
    assert done.returncode == 2 and not folder.exists()
    assert done.stderr.startswith(f"error: {scenario}: [control] law: unknown law 'pid'"), done.stderr


def test_the_cpu1_service_refuses_a_bad_law_before_it_connects(tmp_path, user_site):
    done = subprocess.run([sys.executable, "-m", "services.cpu1_event", "--mode", "lockstep", "--scenario",
                           str(_scenario_file(tmp_path)), "--law", f"{PACKAGE}.faulty:NoCommand"],
                          capture_output=True, text=True, timeout=120, env=env_with_path(user_site))
    assert done.returncode == 2
    assert "Traceback" not in done.stderr and "is not a control law" in done.stderr
    assert "session" not in done.stderr  # it never opened its Zenoh session


def test_laws_lists_the_built_ins_and_the_installed_ones_with_what_is_wrong_with_a_broken_one(tmp_path, user_site):
    done = cli_with_user_site(tmp_path, user_site, "laws")
    assert done.returncode == 0, done.stderr
    lines = {line.split()[0]: line for line in done.stdout.splitlines()}
    assert list(lines) == [*BUILTIN_LAWS, "broken-import", "flaky", "integral"]
    assert "services.cpu1_event.paper:PaperRawLaw: The paper's law as published" in lines["paper-raw"]
    assert f"{PACKAGE}:IntegralLaw: The lag integrates the relative lift error" in lines["integral"]
    assert "cannot be used: " in lines["broken-import"] and "ZeroDivisionError" in lines["broken-import"]


def test_the_python_api_takes_a_law_and_refuses_a_bad_one(tmp_path, user_site, monkeypatch):
    import valvebench

    monkeypatch.setenv("PYTHONPATH", env_with_path(user_site)["PYTHONPATH"])
    result = valvebench.run(_scenario_file(tmp_path), law="integral", out=tmp_path / "api", plots=False)
    assert result.report["law"] == "integral" and result.report["law_target"] == f"{PACKAGE}:IntegralLaw"
    with pytest.raises(ValueError, match="unknown law 'pid'"):
        valvebench.run(_scenario_file(tmp_path), law="pid", out=tmp_path / "api-refused")


# -- the default law: the paper's, unchanged --------------------------------------------------------

# The commands of cycles 60-89 (closed loop) of `short_steps` at 5000 r/min with timing references, seed 1,
# as the bench made them before the law became a plug-in (commit 572606e): lags in 40 µs ticks, solenoid-1
# angles in thirds of a degree (the timing loops at work: solenoid 1 moves into the previous cycle), and the
# lift PI's integrator and proportional part in µs. The paper's law must keep them; a deliberate change of
# it updates these with its reason.
GOLDEN_SCENARIO = short_steps(5000, extra="[control]\nopen_deg = 40.0\nclose_deg = 250.0\n")
PAPER_LAG_TICKS = [124, 124, 124, 124, 125, 125, 125, 124, 124, 124, 124, 124, 124, 124, 125, 111, 111, 112, 112, 112,
                   111, 111, 111, 111, 111, 111, 111, 112, 111, 111]
PAPER_ON_THIRDS = [-35, -69, -101, -119, -142, -156, -169, -181, -188, -196, -204, -210, -213, -216, -217, -219, -222,
                   -224, -228, -228, -226, -228, -226, -229, -227, -227, -229, -230, -227, -225]
PAPER_OFF_THIRDS = [556, 499, 460, 425, 400, 405, 374, 360, 362, 341, 339, 327, 323, 320, 323, 365, 364, 356, 351,
                    350, 348, 342, 345, 340, 343, 333, 332, 335, 334, 328]
PAPER_LAG_I_US = [565.67, 566.85, 568.03, 570.2, 573.51, 571.86, 573.04, 570.87, 571.22, 572.4, 575.72, 579.03,
                  579.38, 581.04, 584.35, 582.18, 582.04, 585.29, 580.77, 577.75, 563.89, 562.17, 559.83, 556.09,
                  555.94, 553.6, 558.4, 559.73, 549.44, 549.74]
PAPER_LAG_P_US = [0.0, 0.177, 0.177, 0.325, 0.497, -0.248, 0.177, -0.325, 0.053, 0.177, 0.497, 0.497, 0.053, 0.248,
                  0.497, -0.325, -0.022, 0.488, -0.679, -0.453, -2.079, -0.257, -0.351, -0.562, -0.022, -0.351, 0.72,
                  0.199, -1.543, 0.045]


def test_the_paper_law_commands_what_the_bench_did_before_laws_were_plug_ins():
    cycles = run_inproc(parse_scenario(GOLDEN_SCENARIO, "<short>")).cycles
    assert [round(x / 0.04) for x in cycles["lag_ms"][60:90]] == PAPER_LAG_TICKS
    assert [round(x * 3) for x in cycles["sol1_on_deg"][60:90]] == PAPER_ON_THIRDS
    assert [round(x * 3) for x in cycles["sol1_off_deg"][60:90]] == PAPER_OFF_THIRDS
    assert list(cycles["lag_i_ms"][60:90] * 1e3) == pytest.approx(PAPER_LAG_I_US, abs=0.006)
    assert list(cycles["lag_p_ms"][60:90] * 1e3) == pytest.approx(PAPER_LAG_P_US, abs=0.0006)
    assert cycles["closed_loop"][60:].all() and not cycles["law_error"].any()


def test_the_default_law_is_paper_and_naming_it_changes_nothing(tmp_path, user_site):
    (tmp_path / "named").mkdir()
    named = _scenario_file(tmp_path / "named", '[control]\nlaw = "paper"\n')
    reports = []
    for out, args, scenario in (("default", (), None), ("option", ("--law", "paper"), None),
                                ("scenario", (), named)):
        done, folder = _run(tmp_path, user_site, out, *args, scenario=scenario)
        assert done.returncode == 0, done.stderr
        report = report_in(folder)
        report["scenario"].pop("source")
        reports.append(report)
    assert reports[0] == reports[1] == reports[2]
    assert reports[0]["law"] == "paper" and reports[0]["law_target"] == BUILTIN_LAWS["paper"]
    assert reports[0]["law_errors"] == 0


def test_paper_raw_is_the_paper_law_on_raw_delays():
    paper, raw = (load_law(name).cls for name in ("paper", "paper-raw"))
    assert issubclass(raw, paper) and raw.delay_filter_alpha == 1.0 and paper.delay_filter_alpha == 0.2
    changed = {name for name, value in vars(raw).items() if not name.startswith("__")}
    assert changed == {"delay_filter_alpha"}
    runs = [run_inproc(parse_scenario(short_steps(extra=f'[control]\nlaw = "{law}"\n'), "<short>")).cycles
            for law in ("paper", "paper-raw")]
    assert (runs[0]["lag_ms"][:60] == runs[1]["lag_ms"][:60]).all()  # open loop: no law
    assert (runs[0]["lag_ms"][60:] != runs[1]["lag_ms"][60:]).any()


def test_the_interface_is_documented():
    text = DOCS.read_text(encoding="utf-8")
    for record in (LawSetup, LawEvent, LawCommand):
        assert f"`{record.__name__}" in text
        missing = [f.name for f in fields(record) if f"`{f.name}`" not in text and f"{f.name}=" not in text
                   and f"{f.name}," not in text and f"{f.name})" not in text]
        assert not missing, (record.__name__, missing)
    for name in BUILTIN_LAWS:
        assert f"### `{name}`" in text
