"""What a campaign runs: entries (scenario, seed, options) and the tasks they split into.

An entry is one run as ``valvebench run`` makes it in process. Its options are the
named choices beside the scenario and the seed that make a run differ (`ENTRY_OPTIONS`):
``cycles`` (``--cycles``: each group shortened), ``law`` and ``estimator`` (``--law``,
``--estimator``: CPU1's control law and CPU2's estimator by name, each an axis of the
campaign when several are given), applied to the scenario the runner gets.
A task is one group of an entry (`valvebench.runner.run_group`): a statistics
scenario's groups run on as many workers as there are.
"""

from __future__ import annotations

import itertools
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from common.scenario import Scenario, expectations_not_checked
from valvebench.runner import group_count

ENTRY_OPTIONS = ("cycles", "estimator", "law")
"""Options an entry may carry; a campaign's aggregate keeps runs of different options apart."""
AXES = ("estimator", "law")
"""Options that may be given several values: the campaign runs every combination."""

MAX_RUNS = 10_000
"""Runs (entries) a campaign may have."""


@dataclass(frozen=True)
class Entry:
    """One run of a campaign.

    ``original`` is the scenario as loaded; ``scenario`` is what runs: the entry's seed
    and options applied. ``options`` are ``(name, value)`` pairs, sorted by name.
    """

    original: Scenario
    scenario: Scenario
    options: tuple[tuple[str, Any], ...] = ()

    @property
    def seed(self) -> int:
        return self.scenario.seed

    @property
    def variant(self) -> str:
        """What the aggregate collects seeds under: the scenario's name and the options."""
        return " ".join([self.scenario.name, *(f"{name}={value}" for name, value in self.options)])

    @property
    def variant_key(self) -> tuple[str, tuple[tuple[str, Any], ...]]:
        """The scenario's source and the options: two files of one name stay apart."""
        return self.original.source, self.options

    @property
    def folder(self) -> str:
        """The run's folder name under the campaign's ``runs/``."""
        return f"{file_name(self.variant)}-s{self.seed}"

    def run_info(self) -> dict[str, Any]:
        """Run-info entries of the report that come from the entry (what ``--cycles`` left out)."""
        if self.scenario.cycles == self.original.cycles:
            return {}
        return {"scenario_cycles": self.original.cycles,
                "not_checked": expectations_not_checked(self.original, self.scenario)}


@dataclass(frozen=True)
class Task:
    """One group of one entry: ``run`` is the entry's index in the campaign."""

    run: int
    group: int
    scenario: Scenario

    @property
    def sim_s(self) -> float:
        """Simulated seconds of the group, roughly (to start long tasks first)."""
        return self.scenario.cycles * 120.0 / self.scenario.rpm


def file_name(text: str) -> str:
    """``text`` as a file name: runs of other characters than letters, digits and ``._=-`` as ``_``."""
    return re.sub(r"[^A-Za-z0-9._=-]+", "_", text)


def parse_seeds(text: str) -> list[int]:
    """Seeds from ``7``, ``1:20`` (20 included), ``1:96:5`` (step 5) or a comma list of those.

    Raises
    ------
    ValueError
        On a malformed part, a negative seed, an empty range, a seed given twice, or more
        than `MAX_RUNS` seeds.
    """
    seeds: list[int] = []
    for part in text.split(","):
        spelled = part.strip()
        try:
            numbers = [int(field) for field in spelled.split(":")]
        except ValueError:
            raise ValueError(f"{spelled!r} is not a seed, START:STOP or START:STOP:STEP"
                             " (whole numbers, STOP included)") from None
        if len(numbers) > 3:
            raise ValueError(f"{spelled!r}: at most START:STOP:STEP")
        # 7 → 7, 7, 1; 1:20 → 1, 20, 1; 1:96:5 as written
        start, stop, step = (numbers + numbers[-1:] * (2 - len(numbers)) + [1])[:3]
        if start < 0:
            raise ValueError(f"{spelled!r}: seeds are at least 0")
        if step < 1:
            raise ValueError(f"{spelled!r}: the step must be at least 1")
        if stop < start:
            raise ValueError(f"{spelled!r} is empty: STOP is below START")
        if len(seeds) + (stop - start) // step + 1 > MAX_RUNS:
            raise ValueError(f"more than {MAX_RUNS} seeds")
        seeds.extend(range(start, stop + 1, step))
    seen: set[int] = set()
    for seed in seeds:
        if seed in seen:
            raise ValueError(f"seed {seed} is given twice")
        seen.add(seed)
    return seeds


def plan(scenarios: Sequence[Scenario], seeds: Sequence[int] | None = None,
         options: Mapping[str, Any] | None = None) -> list[Entry]:
    """Every scenario at every seed (each at its own seed if ``seeds`` is None), with ``options``.

    An option of `AXES` may be a sequence of values: every scenario and seed then runs with
    each of them (every combination, where both axes have several).

    Raises
    ------
    ValueError
        On an unknown option, a scenario or an axis value given twice, or more than `MAX_RUNS` runs.
    ScenarioError
        If an option does not fit a scenario (``cycles`` too short for its statistics).
    """
    options = {name: value for name, value in (options or {}).items() if value not in (None, (), [])}
    unknown = sorted(set(options) - set(ENTRY_OPTIONS))
    if unknown:
        raise ValueError(f"unknown campaign option {unknown[0]!r} (known: {', '.join(ENTRY_OPTIONS)})")
    sources = [scenario.source for scenario in scenarios]
    twice = next((scenario for scenario in scenarios if sources.count(scenario.source) > 1), None)
    if twice is not None:
        named = twice.name if twice.source.startswith("<builtin:") else twice.source
        raise ValueError(f"scenario {named} is given twice")
    axes: dict[str, tuple[Any, ...]] = {}
    for name, value in options.items():
        values = tuple(value) if name in AXES and not isinstance(value, str) else (value,)
        again = next((v for v in values if values.count(v) > 1), None)
        if again is not None:
            raise ValueError(f"{name} {again!r} is given twice")
        axes[name] = values
    combinations = [dict(zip(axes, chosen)) for chosen in itertools.product(*axes.values())]
    n_runs = len(scenarios) * (len(seeds) if seeds is not None else 1) * len(combinations)
    if n_runs > MAX_RUNS:
        raise ValueError(f"the campaign has {n_runs} runs; at most {MAX_RUNS}")
    entries = []
    for scenario in scenarios:
        for chosen in combinations:
            pairs = tuple(sorted(chosen.items()))
            for seed in (seeds if seeds is not None else [scenario.seed]):
                entries.append(Entry(scenario, scenario.with_overrides(seed=seed, **chosen), pairs))
    return entries


def tasks_of(entries: Sequence[Entry]) -> list[Task]:
    """Every group of every entry, in entry and group order."""
    return [Task(run, group, entry.scenario) for run, entry in enumerate(entries)
            for group in range(group_count(entry.scenario))]
