"""Campaigns (issue: campaigns on every core and on a cluster): the same results whatever runs
them, a killed worker costs only its own task, and bad input runs nothing."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from common.scenario import load_scenario, parse_scenario
from tests.helpers import assert_same_columns, short_steps
from valvebench.campaign import (
    DaskExecutor,
    LocalPool,
    parse_seeds,
    plan,
    run_campaign,
    summary_of,
    tasks_of,
)
from valvebench.campaign.aggregate import run_figures, spread
from valvebench.comparison import CLOSER, HIGHER, LOWER
from valvebench.runner import merge_groups, run_inproc
from valvebench.zenoh_run import free_ports

STRICT = '[[expect]]\nmetric = "max_ss_abs_error_mm"\nref_mm = 9.0\nmax = {bound}\n'


def cli(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "valvebench.cli", *args], capture_output=True, text=True,
                          timeout=timeout)


def entries_of_two_scenarios():
    """A short closed-loop steps scenario and a 5-group statistics scenario, seeds 1, 6, 11.

    Seed s's group g runs at seed s + g: seeds 5 apart share no group.
    """
    steps = parse_scenario(short_steps(1200, 90, 75), "<short-steps>")
    statistics = load_scenario("paper-cl-5000")
    return plan([steps, statistics], [1, 6, 11], {"cycles": 110})


@pytest.fixture(scope="module")
def local_campaign():
    return run_campaign(entries_of_two_scenarios(), LocalPool(2))


def figure(variant: dict, subject: str, metric: str) -> dict:
    return next(f for f in variant["figures"] if (f["subject"], f["metric"]) == (subject, metric))


def wall_clock_free(report: dict) -> dict:
    return {key: value for key, value in report.items() if key not in ("wall_s", "rtf")}


# --- what runs -------------------------------------------------------------------------------------


@pytest.mark.parametrize(("text", "seeds"), [("7", [7]), ("1:4", [1, 2, 3, 4]), ("0:20:10", [0, 10, 20]),
                                             ("1:2,9,20:21", [1, 2, 9, 20, 21])])
def test_seeds_ranges_include_their_stop(text: str, seeds: list[int]) -> None:
    assert parse_seeds(text) == seeds


@pytest.mark.parametrize(("text", "why"), [("5:1", "empty"), ("-3", "at least 0"), ("1:9:0", "step"),
                                           ("one", "not a seed"), ("1:3,2", "twice"), ("0:99999", "more than"),
                                           ("1:2:3:4", "at most")])
def test_bad_seeds_say_why(text: str, why: str) -> None:
    with pytest.raises(ValueError, match=why):
        parse_seeds(text)


def test_a_statistics_run_splits_into_one_task_a_group() -> None:
    entries = entries_of_two_scenarios()
    tasks = tasks_of(entries)
    assert [(t.run, t.group) for t in tasks if t.run == 3] == [(3, g) for g in range(5)]
    assert len(tasks) == 3 * 1 + 3 * 5
    assert {t.scenario.seed for t in tasks if t.run == 4} == {6}  # the run's seed; the group adds its index


# --- the same results, whoever runs them ----------------------------------------------------------


def test_a_split_statistics_run_reports_what_valvebench_run_reports(tmp_path: Path) -> None:
    """Five groups on two workers, merged in group order: the report of `valvebench run`, bit for bit."""
    campaign_out, run_out = tmp_path / "campaign", tmp_path / "run"
    result = cli("campaign", "paper-cl-5000", "--seeds", "4", "--cycles", "110", "--workers", "2", "--out",
                 str(campaign_out), "--no-progress", "--no-plots")
    assert result.returncode == 0, result.stdout + result.stderr
    assert cli("run", "paper-cl-5000", "--seed", "4", "--cycles", "110", "--out", str(run_out), "--no-progress",
               "--no-rrd").returncode == 0
    summary = json.loads((campaign_out / "campaign.json").read_text())
    assert summary["execution"]["tasks"] == 5 and summary["execution"]["workers_seen"] == 2
    from_campaign = json.loads((campaign_out / "runs" / "paper-cl-5000_cycles=110-s4" / "report.json").read_text())
    from_run = json.loads((run_out / "report.json").read_text())
    assert len({group["sigma3_mm"] for group in from_run["groups"]}) == 5  # five seeds, five runs
    assert wall_clock_free(from_campaign) == wall_clock_free(from_run)


def test_each_law_and_estimator_is_an_axis_and_each_run_is_what_valvebench_run_makes(tmp_path: Path) -> None:
    """Two laws × two estimators × two seeds: eight runs, four variants, each run the report of
    `valvebench run --law L --estimator E --seed S`."""
    out = tmp_path / "campaign"
    result = cli("campaign", "paper-cl-5000", "--seeds", "1:2", "--cycles", "110", "--law", "paper", "--law",
                 "paper-raw", "--estimator", "paper", "--estimator", "fast", "--out", str(out), "--no-progress",
                 "--no-plots")
    assert result.returncode in (0, 1), result.stdout + result.stderr
    summary = json.loads((out / "campaign.json").read_text())
    variants = sorted(variant["name"] for variant in summary["variants"])
    assert variants == [f"paper-cl-5000 cycles=110 estimator={e} law={law}" for e in ("fast", "paper")
                        for law in ("paper", "paper-raw")]
    runs = sorted(folder.name for folder in (out / "runs").iterdir())
    assert len(runs) == 8
    alone = tmp_path / "alone"
    assert cli("run", "paper-cl-5000", "--seed", "2", "--cycles", "110", "--law", "paper-raw", "--estimator", "fast",
               "--out", str(alone), "--no-progress", "--no-rrd").returncode in (0, 1)
    folder = out / "runs" / "paper-cl-5000_cycles=110_estimator=fast_law=paper-raw-s2"
    assert wall_clock_free(json.loads((folder / "report.json").read_text())) == \
        wall_clock_free(json.loads((alone / "report.json").read_text()))
    # the axes differ: the raw delays and the fast estimator are not the paper's runs
    reports = {name: json.loads((out / "runs" / name / "report.json").read_text()) for name in runs}
    assert len({json.dumps(r["groups"], sort_keys=True) for r in reports.values()}) == 8


def test_an_axis_value_given_twice_or_a_law_that_does_not_load_is_bad_input(tmp_path: Path) -> None:
    for args, message in ((["--law", "paper", "--law", "paper"], "law 'paper' is given twice"),
                          (["--law", "no_such_module_xyz:Law"], "--law: law 'no_such_module_xyz:Law': cannot import module")):
        out = tmp_path / "never"
        result = cli("campaign", "paper-cl-5000", *args, "--out", str(out), "--no-progress")
        assert result.returncode == 2, result.stdout + result.stderr
        assert message in result.stderr and "Traceback" not in result.stderr
        assert not out.exists()


def test_groups_run_apart_and_merged_in_order_are_the_run_in_process_bit_for_bit() -> None:
    scenario = load_scenario("paper-ol-5000").with_overrides(seed=3, cycles=80)
    entries = plan([scenario], [3])
    outcomes: dict = {}
    tasks = tasks_of(entries)
    LocalPool(2).execute(tasks, lambda index, outcome: outcomes.__setitem__(tasks[index].group, outcome))
    assert sorted(outcomes) == list(range(5)) and not any(o.error for o in outcomes.values())
    merged = merge_groups([outcomes[g].group for g in range(5)], 0.0)
    alone = run_inproc(entries[0].scenario)
    assert_same_columns(merged.cycles, alone.cycles)
    assert (merged.sim_s, merged.deadline_misses, merged.rejected) == (alone.sim_s, alone.deadline_misses,
                                                                       alone.rejected)


def test_the_local_pool_and_a_local_dask_cluster_give_identical_aggregates(local_campaign) -> None:
    on_dask = run_campaign(entries_of_two_scenarios(), DaskExecutor(local_workers=2))
    assert local_campaign.complete and on_dask.complete
    local, dask = summary_of(local_campaign), summary_of(on_dask)
    assert local["variants"] == dask["variants"]
    assert dask["execution"]["workers_seen"] == 2
    # the aggregate is not trivially equal: the seeds differ, and so do their figures
    sigma3 = figure(local["variants"][1], "worst group", "sigma3_mm")
    assert sigma3["n_evaluated"] == 3 and len(set(sigma3["values"])) == 3 and sigma3["paper"] == 0.45
    for run, report in local_campaign.reports.items():
        assert wall_clock_free(report) == wall_clock_free(on_dask.reports[run])


# --- a killed worker costs only its own task ------------------------------------------------------


def test_a_local_worker_killed_mid_task_costs_only_that_task_which_is_retried(local_campaign) -> None:
    killed: dict[str, int] = {}

    def kill_the_third_start(task: int, pid: int) -> None:
        killed["starts"] = killed.get("starts", 0) + 1
        if killed["starts"] == 3:
            os.kill(pid, signal.SIGKILL)
            killed.update(task=task, pid=pid)

    pool = LocalPool(2, on_start=kill_the_third_start)
    campaign = run_campaign(entries_of_two_scenarios(), pool)
    assert "pid" in killed
    with pytest.raises(ProcessLookupError):
        os.kill(killed["pid"], 0)  # the worker really is gone
    assert campaign.complete and not campaign.errors
    assert pool.attempts[killed["task"]] == 2
    assert all(n == 1 for task, n in pool.attempts.items() if task != killed["task"])
    assert summary_of(campaign)["variants"] == summary_of(local_campaign)["variants"]
    assert summary_of(campaign)["execution"]["retried"][0]["attempts"] == 2


def test_a_task_whose_worker_dies_every_time_fails_alone_with_the_reason() -> None:
    entries = entries_of_two_scenarios()[:2]  # two one-group runs

    def kill_task_0(task: int, pid: int) -> None:
        if task == 0:
            os.kill(pid, signal.SIGKILL)

    campaign = run_campaign(entries, LocalPool(2, retries=1, on_start=kill_task_0))
    assert not campaign.complete and set(campaign.reports) == {1}
    assert "died 2 times" in campaign.errors[0]
    summary = summary_of(campaign)
    assert summary["variants"][0]["incomplete"] == [{"seed": 1, "error": campaign.errors[0]}]
    assert summary["variants"][0]["runs_complete"] == 1


def test_a_dask_worker_killed_mid_task_costs_only_its_tasks(local_campaign) -> None:
    """The scheduler reschedules what the killed worker held; the nanny starts a new worker."""
    executor = DaskExecutor(local_workers=2)
    seen: dict = {}

    def kill_a_busy_worker(done: int, total: int) -> None:
        client = executor.client
        if "pid" not in seen:
            busy = {address: keys for address, keys in client.processing().items() if keys}
            address, keys = sorted(busy.items())[0]
            seen.update(pid=client.run(os.getpid)[address], keys=list(keys))
            os.kill(seen["pid"], signal.SIGKILL)
        elif done == total:  # the futures are still held: the scheduler still knows the tasks
            seen["suspicious"] = client.run_on_scheduler(
                lambda dask_scheduler, keys=seen["keys"]: [dask_scheduler.tasks[k].suspicious for k in keys])
            seen["pids"] = set(client.run(os.getpid).values())

    campaign = run_campaign(entries_of_two_scenarios(), executor, on_progress=kill_a_busy_worker)
    assert campaign.complete and not campaign.errors
    assert max(seen["suspicious"]) == 1  # the task it was running was lost once, and rerun
    assert seen["pid"] not in seen["pids"] and len(seen["pids"]) == 2
    assert summary_of(campaign)["variants"] == summary_of(local_campaign)["variants"]


# --- the aggregate ---------------------------------------------------------------------------------


def test_a_spread_names_the_worst_seed_and_an_unevaluated_run_is_the_worst() -> None:
    s = spread([1, 2, 3, 4], [0.2, 0.5, 0.1, 0.3], [None] * 4, LOWER)
    assert (s["median"], s["worst"], s["worst_seed"], s["min"], s["max"]) == (0.25, 0.5, 2, 0.1, 0.5)
    assert s["p5"] == pytest.approx(0.115) and s["p95"] == pytest.approx(0.47)
    s = spread([1, 2, 3], [0.2, None, 0.1], [None, "never within", None], LOWER)
    assert s["worst"] is None and s["worst_seed"] == 2 and s["n_evaluated"] == 2
    assert s["unevaluated"] == [{"seed": 2, "reason": "never within"}]
    assert spread([1, 2], [1.0, 0.9], [None, None], HIGHER)["worst_seed"] == 2
    assert spread([1, 2, 3], [9.1, 8.8, 9.15], [None] * 3, CLOSER, ref_mm=9.0)["worst_seed"] == 2
    assert spread([1, 2], [1.14, 1.13], [None, None])["worst_seed"] is None  # ζ̂ has no better side


def test_each_figure_stands_beside_the_papers(local_campaign) -> None:
    steps, statistics = summary_of(local_campaign)["variants"]
    assert figure(steps, "level 9 mm from cycle 60", "max_ss_abs_error_mm")["paper"] == 0.5  # 1200 r/min
    assert figure(steps, "level 7 mm from cycle 75", "max_ss_abs_error_mm")["paper"] == 1.3
    assert figure(steps, "level 9 mm from cycle 60", "cycles_to_within_0p5mm")["paper"] is None  # from open loop
    assert figure(steps, "run", "zeta_o_cycles_to_90pct")["paper"] == 25
    assert figure(statistics, "worst group", "area_sigma3_pct")["paper"] == 9.45  # closed loop, 5000 r/min
    assert figure(statistics, "worst group", "lowest_mean_mm")["paper"] is None  # a range of open-loop means
    assert not any(f["metric"] == "rtf" for f in steps["figures"])  # the wall clock's, not the run's


def test_pass_rates_count_the_seeds_that_failed(tmp_path: Path) -> None:
    strict = tmp_path / "strict.toml"
    strict.write_text(short_steps(1200, 90, 75, STRICT.format(bound=0.2)))
    out = tmp_path / "c"
    result = cli("campaign", str(strict), "--seeds", "1:4", "--out", str(out), "--no-progress", "--workers", "2")
    summary = json.loads((out / "campaign.json").read_text())
    variant = summary["variants"][0]
    errors = figure(variant, "level 9 mm from cycle 60", "max_ss_abs_error_mm")
    failed = [seed for seed, value in zip(variant["seeds"], errors["values"]) if value > 0.2]
    assert failed and len(failed) < 4, errors["values"]  # the bound splits the seeds: the test can tell
    expectation = next(e for e in variant["expectations"] if e["metric"] == "max_ss_abs_error_mm")
    assert expectation["failed_seeds"] == failed and expectation["passed"] == 4 - len(failed)
    assert variant["failed_seeds"] == failed
    assert result.returncode == 1, result.stderr
    for name in ("summary.md", "spread-short-steps.png"):
        assert (out / name).stat().st_size > 0
    assert f"{4 - len(failed)}/4" in (out / "summary.md").read_text()


def test_every_figure_of_a_run_is_aggregated(local_campaign) -> None:
    variant = summary_of(local_campaign)["variants"][0]
    assert [(f["subject"], f["metric"]) for f in variant["figures"]] == [
        (f["subject"], f["metric"]) for f in run_figures(local_campaign.reports[0])]
    assert {f["subject"] for f in variant["figures"]} == {"run", "level 9 mm from cycle 60", "level 7 mm from cycle 75"}
    statistics = summary_of(local_campaign)["variants"][1]
    assert {f["subject"] for f in statistics["figures"]} == {"run", "level 9 mm from cycle 60", "worst group"}


# --- bad input -------------------------------------------------------------------------------------


@pytest.mark.parametrize(("args", "message"), [
    (["no-such-scenario"], "unknown built-in scenario 'no-such-scenario'"),
    (["paper-steps-5000", "--seeds", "9:3"], "--seeds '9:3' is empty"),
    (["paper-steps-5000", "--seeds", "1:x"], "--seeds '1:x' is not a seed"),
    (["paper-cl-1200", "--cycles", "5"], "leaves no statistics cycles"),
    (["paper-steps-5000", "paper-steps-5000"], "given twice"),
    (["paper-steps-5000", "--scheduler", "nowhere"], "not a scheduler address"),
    (["paper-steps-5000", "--scheduler", "tcp://127.0.0.1:8786", "--dask-local", "2"], "give one"),
    (["paper-steps-5000", "--scheduler", "tcp://127.0.0.1:{port}"], "cannot reach the Dask scheduler"),
])
def test_bad_input_exits_2_with_a_message_and_runs_nothing(tmp_path: Path, args: list[str], message: str) -> None:
    out = tmp_path / "never"
    args = [arg.format(port=free_ports(1)[0]) for arg in args]
    result = cli("campaign", *args, "--out", str(out), "--no-progress")
    assert result.returncode == 2, result.stdout + result.stderr
    assert message in result.stderr and "Traceback" not in result.stderr
    assert not out.exists()


def test_an_output_folder_that_cannot_be_written_is_bad_input(tmp_path: Path) -> None:
    (tmp_path / "a-file").write_text("")
    result = cli("campaign", "paper-steps-5000", "--out", str(tmp_path / "a-file" / "out"), "--no-progress")
    assert result.returncode == 2 and "cannot write to" in result.stderr and "Traceback" not in result.stderr
