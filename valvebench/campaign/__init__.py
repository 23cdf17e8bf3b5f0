"""Campaigns: many runs of (scenario, seed, options) in process, on every core or a Dask cluster.

A campaign runs each entry (`plan.Entry`: a scenario, a seed and options) as
``valvebench run`` does in process, and aggregates the reports over the seeds. The work
is split by statistics group (`valvebench.runner.run_group`), so a five-group scenario
spreads over five workers; each run's groups are merged in group order, so its report is
the one ``valvebench run`` writes for that scenario and seed (but for the wall clock).
One concern a module: `plan` (entries, seeds, tasks), `execute` (local worker processes,
a Dask cluster), `aggregate` (pure: the spread of every figure, the pass rates),
`outputs` (``campaign.json``, ``summary.md``, plots). ``docs/campaigns.md`` has the rest.

```python
from valvebench.campaign import LocalPool, DaskExecutor, plan, run_campaign, write_campaign
from common.scenario import load_scenario

entries = plan([load_scenario("paper-steps-1200")], seeds=range(1, 21))
campaign = run_campaign(entries, LocalPool())          # or DaskExecutor(local_workers=2)
summary = write_campaign("runs/campaign", campaign)    # the campaign.json dict
```
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from valvebench.campaign.aggregate import CAMPAIGN_VERSION, aggregate
from valvebench.campaign.execute import (
    DEFAULT_RETRIES,
    DaskExecutor,
    ExecutorError,
    LocalPool,
    TaskOutcome,
    default_workers,
    run_task,
)
from valvebench.campaign.plan import ENTRY_OPTIONS, MAX_RUNS, Entry, Task, parse_seeds, plan, tasks_of
from valvebench.report import compute_report, write_report_json
from valvebench.runner import merge_groups, software_versions

__all__ = [
    "CAMPAIGN_VERSION", "DEFAULT_RETRIES", "ENTRY_OPTIONS", "MAX_RUNS", "Campaign", "DaskExecutor", "Entry",
    "ExecutorError", "LocalPool", "Task", "TaskOutcome", "default_workers", "parse_seeds", "plan", "run_campaign",
    "run_report", "run_task", "summary_of", "tasks_of", "write_campaign",
]


@dataclass
class Campaign:
    """What a campaign did: a report for every run that completed, the reason for every other."""

    entries: list[Entry]
    reports: dict[int, dict[str, Any]] = field(default_factory=dict)
    errors: dict[int, str] = field(default_factory=dict)
    execution: dict[str, Any] = field(default_factory=dict)
    interrupted: bool = False

    @property
    def complete(self) -> bool:
        """Every run completed."""
        return len(self.reports) == len(self.entries)

    @property
    def passed(self) -> bool:
        """Every run completed and met every expectation."""
        return self.complete and all(report["passed"] for report in self.reports.values())


def run_report(entry: Entry, outcomes: Sequence[TaskOutcome], out_dir: str | Path | None = None) -> dict[str, Any]:
    """The report of one run from its groups' outcomes (in group order), as ``valvebench run`` computes it.

    ``wall_s`` is the sum of the groups' wall times (they may have run side by side).
    With ``out_dir`` the report is also written to ``out_dir/runs/<variant>-s<seed>/report.json``.
    """
    result = merge_groups([outcome.group for outcome in outcomes], sum(outcome.wall_s for outcome in outcomes))
    run_info = {
        "sim_s": result.sim_s, "wall_s": result.wall_s, "rtf": result.rtf, "seed": entry.seed,
        "transport": "inproc", "deadline_misses": result.deadline_misses, "interlock_trips": result.interlock_trips,
        "rejected_messages": result.rejected, "versions": outcomes[0].versions, **entry.run_info(),
    }
    if out_dir is None:
        return compute_report(result.cycles, entry.scenario, run_info)
    return write_report_json(Path(out_dir) / "runs" / entry.folder, result.cycles, entry.scenario, run_info)


def run_campaign(entries: Sequence[Entry], executor: LocalPool | DaskExecutor,
                 on_progress: Callable[[int, int], None] | None = None,
                 out_dir: str | Path | None = None) -> Campaign:
    """Run every entry on ``executor`` (entered here) and collect the reports.

    ``on_progress(tasks_done, tasks)`` follows the tasks (groups). With ``out_dir`` each
    run's ``report.json`` is written as the run completes (a campaign cut short keeps
    them). Ctrl-C ends the campaign early: ``interrupted`` is set and the workers stop.

    Raises
    ------
    ExecutorError
        If the executor cannot start (nothing was run).
    """
    entries = list(entries)
    tasks = tasks_of(entries)
    n_groups = Counter(task.run for task in tasks)
    pieces: dict[int, dict[int, TaskOutcome]] = {}
    campaign = Campaign(entries)
    workers_seen: set[str] = set()
    foreign: dict[str, dict[str, str]] = {}
    here = software_versions()
    done = 0

    def on_result(index: int, outcome: TaskOutcome) -> None:
        nonlocal done
        done += 1
        task = tasks[index]
        if outcome.worker:
            workers_seen.add(outcome.worker)
            if outcome.versions and outcome.versions != here:
                foreign[outcome.worker] = outcome.versions
        if outcome.error is not None:
            campaign.errors.setdefault(task.run, f"group {task.group}: {outcome.error}")
        pieces.setdefault(task.run, {})[task.group] = outcome
        if len(pieces[task.run]) == n_groups[task.run]:
            groups = pieces.pop(task.run)
            if task.run not in campaign.errors:
                campaign.reports[task.run] = run_report(entries[task.run], [groups[g] for g in sorted(groups)],
                                                        out_dir)
        if on_progress is not None:
            on_progress(done, len(tasks))

    t0 = time.perf_counter()
    with executor:
        description = executor.description
        try:
            executor.execute(tasks, on_result)
        except KeyboardInterrupt:
            campaign.interrupted = True
    wall_s = time.perf_counter() - t0
    for run in range(len(entries)):
        if run not in campaign.reports and run not in campaign.errors:
            campaign.errors[run] = "not run: the campaign was interrupted"
    attempts = getattr(executor, "attempts", {})
    campaign.execution = {
        "executor": description,
        "runs": len(entries),
        "tasks": len(tasks),
        "runs_complete": len(campaign.reports),
        "startup_s": executor.startup_s,
        "wall_s": wall_s,
        "runs_per_min": 60.0 * len(campaign.reports) / wall_s if wall_s > 0 else None,
        "sim_s": sum(report["sim_s"] for report in campaign.reports.values()),
        "run_wall_s": sum(report["wall_s"] for report in campaign.reports.values()),
        "retried": [{"run": entries[tasks[i].run].folder, "group": tasks[i].group, "attempts": n}
                    for i, n in sorted(attempts.items()) if n > 1],
        "workers_seen": len(workers_seen),
        "versions": here,
        "workers_with_other_versions": foreign,
    }
    return campaign


def summary_of(campaign: Campaign) -> dict[str, Any]:
    """The ``campaign.json`` dict: the aggregate of every variant, and how the campaign ran.

    ``variants`` depend only on the runs' reports (the same campaign on another executor
    gives the same); ``execution`` is the wall clock's and the executor's.
    """
    order: list[tuple[Any, ...]] = []
    runs: dict[tuple[Any, ...], list[int]] = {}
    for run, entry in enumerate(campaign.entries):
        if entry.variant_key not in runs:
            order.append(entry.variant_key)
            runs[entry.variant_key] = []
        runs[entry.variant_key].append(run)
    variants = []
    for key in order:
        indices = sorted(runs[key], key=lambda run: campaign.entries[run].seed)
        first = campaign.entries[indices[0]]
        variants.append((first.variant, [campaign.entries[run].seed for run in indices],
                         [campaign.reports.get(run) for run in indices], [campaign.errors.get(run) for run in indices],
                         dict(first.options)))
    return {
        "campaign_version": CAMPAIGN_VERSION,
        "complete": campaign.complete,
        "passed": campaign.passed,
        "interrupted": campaign.interrupted,
        "runs": len(campaign.entries),
        "variants": aggregate(variants),
        "execution": campaign.execution,
    }


def write_campaign(out_dir: str | Path, campaign: Campaign, plots: bool = True) -> dict[str, Any]:
    """Write ``campaign.json``, ``summary.md`` and (with ``plots``) the spread plots; returns the summary."""
    from valvebench.campaign.outputs import write_outputs

    summary = summary_of(campaign)
    write_outputs(Path(out_dir), summary, plots)
    return summary
