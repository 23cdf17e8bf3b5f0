"""Batch-run reports: ``report.json``, ``summary.md``, plots and ``cycles.csv`` (DESIGN.md "Reports").

A batch run yields per-cycle columns (``valvebench.runner.CYCLE_COLUMNS``: one row per
engine cycle, the groups of a statistics run concatenated, each counting its cycles from
0). This module turns them into the report users script against, with the figures of
Ma, Zhu, Schock (IEEE TCST 2011) that MODEL.md §5 sets as the bar:

- **levels**: each closed-loop reference level of group 0, i.e. each run of consecutive
  closed-loop cycles with the same ``ref_mm``: cycles until within 0.5 mm of the new
  reference, maximum steady-state absolute error, lift mean and 3σ, lift-integral 3σ;
- **groups**: in a statistics run, lift mean and 3σ and lift-integral 3σ over the last
  ``statistics.cycles`` cycles of each group (the paper's Tables II-IV, VI, VIII);
- **ζ̂ convergence**: cycles until the MRAS estimates stay within 10 % of their total
  change from their value at the end of identification (the paper's Fig. 14);
- **expectations**: each bound of the scenario, evaluated on the above.

Every number is a pure function of the columns, the scenario and ``run_info``; only
``wall_s`` and ``rtf`` come from the wall clock. Non-finite values are written as
``null``. ``docs/report.md`` documents every field and plot.
"""

from __future__ import annotations

import copy
import csv
import json
import math
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from common.scenario import RUN_METRICS, Expectation, Scenario

REPORT_VERSION = 1
"""Version of the ``report.json`` layout; raised when a field changes meaning or is removed."""

WITHIN_MM = 0.5
"""Tolerance of the step-response figure: |lift − ref| ≤ 0.5 mm (paper Sec. V-B)."""

WITHIN_HOLD_CYCLES = 5
"""A level counts as reached once this many consecutive cycles are within ``WITHIN_MM``."""

STEADY_STATE_FROM_INDEX = 9
"""Steady state of a level: its cycles from the 10th after the reference change on."""

CONVERGED_FRACTION = 0.1
"""ζ̂ has converged once it stays within this fraction of its total change (90 %)."""

REF_TOLERANCE_MM = 1e-6
"""Two references closer than this are the same level."""

HISTOGRAM_SKIP_CYCLES = 20
"""Open-loop cycles of each group left out of the histograms while ζ̂ and the rig settle."""

ZETA_PLOT_CYCLES = 150
"""Cycles of group 0 shown in the ζ̂ convergence plot."""

OIL_VARIATION_C = 1.0
"""The oil-temperature plot is drawn when group 0's oil temperature spans more than this."""

PAPER_RPM: tuple[int, ...] = (1200, 5000)
"""Engine speeds of the paper's results (r/min)."""

_PAPER_FIGURES: Mapping[int, dict[str, Any]] = {
    1200: {
        "rpm": 1200,
        "cycles_to_within_0p5mm": 1,
        "max_ss_abs_error_mm": [
            {"ref_low_mm": 9.5, "ref_high_mm": 10.5, "max_mm": 0.4},
            {"ref_low_mm": 8.5, "ref_high_mm": 9.5, "max_mm": 0.5},
            {"ref_low_mm": 5.5, "ref_high_mm": 7.5, "max_mm": 1.3},
        ],
        "sigma3_ref_mm": 9.0,
        "open_loop_sigma3_mm": 0.86,
        "closed_loop_sigma3_mm": 0.45,
        "open_loop_area_sigma3_pct": 10.87,
        "closed_loop_area_sigma3_pct": 5.45,
        "open_loop_mean_mm": [8.83, 9.69],
        "zeta_cycles_to_90pct": 25,
        "sources": "Tables II, V, VI; Figs. 12, 14-16",
    },
    5000: {
        "rpm": 5000,
        "cycles_to_within_0p5mm": 2,
        "max_ss_abs_error_mm": [
            {"ref_low_mm": 8.5, "ref_high_mm": 10.5, "max_mm": 0.8},
            {"ref_low_mm": 5.5, "ref_high_mm": 7.5, "max_mm": 1.1},
        ],
        "sigma3_ref_mm": 9.0,
        "open_loop_sigma3_mm": 0.63,
        "closed_loop_sigma3_mm": 0.45,
        "open_loop_area_sigma3_pct": 11.7,
        "closed_loop_area_sigma3_pct": 9.45,
        "open_loop_mean_mm": [8.59, 9.14],
        "zeta_cycles_to_90pct": None,
        "sources": "Tables III, VII, VIII; Fig. 13",
    },
}

_REQUIRED_COLUMNS = (
    "group", "cycle", "closed_loop", "ref_mm", "lift_mm", "area_mm_ms", "valid",
    "zeta_o_hat", "zeta_c_hat", "zeta_o_true", "zeta_c_true",
)
_RUN_INFO_KEYS = (
    "sim_s", "wall_s", "rtf", "transport", "deadline_misses", "interlock_trips", "rejected_messages",
    "partial", "cycles_done", "error",
)
_GROUP_METRICS = ("mean_mm", "sigma3_mm", "area_sigma3_pct")


# --- report -------------------------------------------------------------------------------


def compute_report(
    cycles: Mapping[str, np.ndarray], scenario: Scenario | Mapping[str, Any], run_info: Mapping[str, Any]
) -> dict[str, Any]:
    """Compute the report of a batch run.

    Parameters
    ----------
    cycles : Mapping of str to numpy.ndarray
        Per-cycle columns of equal length (``valvebench.runner.CYCLE_COLUMNS``), the
        groups concatenated.
    scenario : Scenario or Mapping
        The scenario that was run, or its ``Scenario.to_dict()``.
    run_info : Mapping
        What the runner measured: ``sim_s``, ``wall_s``, ``rtf``, ``seed``, ``transport``,
        ``deadline_misses``, ``interlock_trips``, ``rejected_messages`` and ``versions``
        (a dict of package versions). Missing entries are reported as ``None``
        (``seed``: the scenario's; ``versions``: empty).

    Returns
    -------
    dict
        JSON-able, without NaN or infinity (``None`` instead); ``docs/report.md`` lists
        the fields.

    Raises
    ------
    ValueError
        If a required column is missing or the columns differ in length.
    """
    if not isinstance(scenario, Scenario):
        scenario = Scenario.from_dict(scenario)
    _check_columns(cycles)
    group0 = _group_view(cycles, 0)
    identification_cycles = scenario.identification.cycles
    zeta_o_cycles, zeta_o_final = _zeta_convergence(group0["zeta_o_hat"], identification_cycles)
    zeta_c_cycles, zeta_c_final = _zeta_convergence(group0["zeta_c_hat"], identification_cycles)
    report: dict[str, Any] = {
        "report_version": REPORT_VERSION,
        "name": scenario.name,
        "scenario": scenario.to_dict(),
        "seed": run_info.get("seed", scenario.seed),
        "versions": dict(run_info.get("versions", {})),
        **{key: run_info.get(key) for key in _RUN_INFO_KEYS},
        "n_cycles": len(cycles["cycle"]),
        "levels": _levels(group0),
        "groups": _groups(cycles, scenario.statistics.cycles) if scenario.statistics is not None else [],
        "zeta_o_cycles_to_90pct": zeta_o_cycles,
        "zeta_c_cycles_to_90pct": zeta_c_cycles,
        "zeta_o_final": zeta_o_final,
        "zeta_c_final": zeta_c_final,
        "zeta_o_true": _mean(group0["zeta_o_true"][:identification_cycles]),
        "zeta_c_true": _mean(group0["zeta_c_true"][:identification_cycles]),
    }
    report = _json_clean(report)
    report["expectations"] = [_evaluate(expectation, report) for expectation in scenario.expectations]
    report["passed"] = all(result["passed"] for result in report["expectations"])
    return report


def _check_columns(cycles: Mapping[str, np.ndarray]) -> None:
    """Raise ``ValueError`` unless the report's columns are present and of one length."""
    missing = [name for name in _REQUIRED_COLUMNS if name not in cycles]
    if missing:
        raise ValueError(f"cycle columns missing: {', '.join(missing)}")
    lengths = {name: len(column) for name, column in cycles.items()}
    if len(set(lengths.values())) > 1:
        raise ValueError(f"cycle columns differ in length: {lengths}")


def _group_view(cycles: Mapping[str, np.ndarray], group: int) -> dict[str, np.ndarray]:
    """The rows of one group, ordered by cycle."""
    rows = np.flatnonzero(np.asarray(cycles["group"]) == group)
    rows = rows[np.argsort(np.asarray(cycles["cycle"])[rows], kind="stable")]
    return {name: np.asarray(column)[rows] for name, column in cycles.items()}


def _segments(view: Mapping[str, np.ndarray]) -> list[tuple[int, int]]:
    """Index ranges ``[start, stop)`` of consecutive closed-loop rows with one finite reference."""
    ref_mm = view["ref_mm"]
    closed = np.asarray(view["closed_loop"], dtype=bool) & np.isfinite(ref_mm)
    continues = np.zeros(len(ref_mm), dtype=bool)
    continues[1:] = closed[1:] & closed[:-1] & (np.abs(np.diff(ref_mm)) < REF_TOLERANCE_MM)
    breaks = np.append(np.flatnonzero(~continues), len(ref_mm))
    starts = np.flatnonzero(closed & ~continues)
    stops = breaks[np.searchsorted(breaks, starts, side="right")]
    return [(int(start), int(stop)) for start, stop in zip(starts, stops)]


def _measured(view: Mapping[str, np.ndarray], name: str) -> np.ndarray:
    """Mask of the rows whose event was valid and whose column ``name`` is finite."""
    return np.asarray(view["valid"], dtype=bool) & np.isfinite(view[name])


def _levels(view: Mapping[str, np.ndarray]) -> list[dict[str, Any]]:
    """One entry per closed-loop reference level of a group's ordered rows."""
    closed = np.asarray(view["closed_loop"], dtype=bool)
    measured = _measured(view, "lift_mm")
    levels = []
    for start, stop in _segments(view):
        ref_mm = float(view["ref_mm"][start])
        lift_ok = measured[start:stop]
        abs_error_mm = np.where(lift_ok, np.abs(view["lift_mm"][start:stop] - ref_mm), np.inf)
        steady_error_mm = abs_error_mm[STEADY_STATE_FROM_INDEX:]
        levels.append({
            "ref_mm": round(ref_mm, 6),
            "first_cycle": int(view["cycle"][start]),
            "n_cycles": stop - start,
            "n_ss_cycles": max(stop - start - STEADY_STATE_FROM_INDEX, 0),
            "n_invalid_cycles": int(np.count_nonzero(~lift_ok)),
            "entered_from_open_loop": start == 0 or not closed[start - 1],
            "cycles_to_within_0p5mm": _cycles_to_within(abs_error_mm),
            "max_ss_abs_error_mm": _max(steady_error_mm[np.isfinite(steady_error_mm)]),
            **_lift_statistics(view, slice(start + STEADY_STATE_FROM_INDEX, stop)),
        })
    return levels


def _cycles_to_within(abs_error_mm: np.ndarray) -> int | None:
    """Smallest n ≥ 1 with cycles n − 1 … n + 3 of the level all within ``WITHIN_MM``."""
    within = abs_error_mm <= WITHIN_MM
    for index in range(len(within) - WITHIN_HOLD_CYCLES + 1):
        if within[index : index + WITHIN_HOLD_CYCLES].all():
            return index + 1
    return None


def _lift_statistics(view: Mapping[str, np.ndarray], rows: slice) -> dict[str, float | None]:
    """Lift mean and 3σ (mm) and lift-integral 3σ (% of its mean) over the measured ``rows``."""
    lift_mm = view["lift_mm"][rows][_measured(view, "lift_mm")[rows]]
    area_mm_ms = view["area_mm_ms"][rows][_measured(view, "area_mm_ms")[rows]]
    area_mean = _mean(area_mm_ms)
    area_sigma3 = _sigma3(area_mm_ms)
    return {
        "mean_mm": _mean(lift_mm),
        "sigma3_mm": _sigma3(lift_mm),
        "area_sigma3_pct": (
            100.0 * area_sigma3 / area_mean if area_sigma3 is not None and area_mean else None
        ),
    }


def _groups(cycles: Mapping[str, np.ndarray], window_cycles: int) -> list[dict[str, Any]]:
    """Statistics over the last ``window_cycles`` cycles of every group."""
    entries = []
    for group in np.unique(np.asarray(cycles["group"])):
        view = _group_view(cycles, int(group))
        window = _statistics_window(len(view["cycle"]), window_cycles)
        closed = bool(np.all(view["closed_loop"][window]))
        ref_mm = view["ref_mm"][window]
        single_ref = closed and np.all(np.abs(ref_mm - ref_mm[0]) < REF_TOLERANCE_MM)
        entries.append({
            "group": int(group),
            "first_cycle": int(view["cycle"][window][0]),
            "n_cycles": len(view["cycle"][window]),
            "closed_loop": closed,
            "ref_mm": round(float(ref_mm[0]), 6) if single_ref else None,
            **_lift_statistics(view, window),
        })
    return entries


def _statistics_window(n_rows: int, window_cycles: int) -> slice:
    """The last ``window_cycles`` rows of a group (all of them, if it is shorter)."""
    return slice(max(n_rows - window_cycles, 0), n_rows)


def _zeta_convergence(zeta_hat: np.ndarray, identification_cycles: int) -> tuple[int | None, float | None]:
    """Cycles until ζ̂ stays within 10 % of its change over identification, and its final value.

    The final value z_f is ζ̂ at the last identification cycle (or the last cycle, if
    the run is shorter). The count is c + 1 for the first cycle c from which
    |ζ̂ − z_f| ≤ 0.1 |ζ̂_0 − z_f| holds to the end of identification.
    """
    phase = zeta_hat[: min(identification_cycles, len(zeta_hat))]
    if len(phase) == 0 or not (math.isfinite(phase[0]) and math.isfinite(phase[-1])):
        return None, None
    final = float(phase[-1])
    outside = np.flatnonzero(~(np.abs(phase - final) <= CONVERGED_FRACTION * abs(phase[0] - final)))
    first_converged = int(outside[-1]) + 1 if len(outside) else 0
    return first_converged + 1, final


def _mean(values: np.ndarray) -> float | None:
    """Mean of the finite values, None if there are none."""
    finite = values[np.isfinite(values)]
    return float(np.mean(finite)) if len(finite) else None


def _max(values: np.ndarray) -> float | None:
    """Maximum of the values, None if there are none."""
    return float(np.max(values)) if len(values) else None


def _sigma3(values: np.ndarray) -> float | None:
    """Three sample standard deviations (ddof = 1), None below two values."""
    return 3.0 * float(np.std(values, ddof=1)) if len(values) >= 2 else None


def _json_clean(value: Any) -> Any:
    """Recursively turn numpy scalars into Python ones and non-finite floats into None."""
    if isinstance(value, Mapping):
        return {str(key): _json_clean(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_clean(item) for item in value]
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    return value


def _evaluate(expectation: Expectation, report: Mapping[str, Any]) -> dict[str, Any]:
    """Check one scenario expectation against the report (without its expectations).

    A run metric is read from the report. With ``ref_mm`` a level metric applies to every
    level at that reference; without, the lift statistics apply to every group of a
    statistics run, and otherwise (and the step metrics always) to every level. A None
    value fails, and so does an expectation that matches nothing.
    """
    metric = expectation.metric
    if metric in RUN_METRICS:
        subjects, values = ["run"], [report[metric]]
    else:
        if expectation.ref_mm is None and metric in _GROUP_METRICS and report["groups"]:
            matched = [(f"group {entry['group']}", entry) for entry in report["groups"]]
        else:
            matched = [
                (f"level {entry['ref_mm']:g} mm from cycle {entry['first_cycle']}", entry)
                for entry in report["levels"]
                if expectation.ref_mm is None or abs(entry["ref_mm"] - expectation.ref_mm) < REF_TOLERANCE_MM
            ]
        subjects = [subject for subject, _ in matched]
        values = [entry[metric] for _, entry in matched]
    passed = bool(values) and all(
        value is not None
        and (expectation.min is None or value >= expectation.min)
        and (expectation.max is None or value <= expectation.max)
        for value in values
    )
    return {
        "metric": metric,
        "ref_mm": expectation.ref_mm,
        "max": expectation.max,
        "min": expectation.min,
        "subjects": subjects,
        "values": values,
        "passed": passed,
    }


# --- the paper's figures --------------------------------------------------------------------


def paper_figures(rpm: float) -> dict[str, Any]:
    """The paper's results (MODEL.md §5) at the nearer of its two engine speeds.

    Parameters
    ----------
    rpm : float
        Engine speed of the run (r/min).

    Returns
    -------
    dict
        A fresh copy with keys ``rpm`` (1200 or 5000), ``cycles_to_within_0p5mm``,
        ``max_ss_abs_error_mm`` (bands ``{ref_low_mm, ref_high_mm, max_mm}``, low bound
        included), ``sigma3_ref_mm`` (the reference of the closed-loop statistics),
        ``open_loop_sigma3_mm`` / ``closed_loop_sigma3_mm`` (worst group's lift 3σ),
        ``open_loop_area_sigma3_pct`` / ``closed_loop_area_sigma3_pct`` (worst group's
        lift-integral 3σ), ``open_loop_mean_mm`` (range of the open-loop group means),
        ``zeta_cycles_to_90pct`` (None where the paper gives none) and ``sources``.
    """
    nearest = min(PAPER_RPM, key=lambda paper_rpm: abs(paper_rpm - rpm))
    return copy.deepcopy(_PAPER_FIGURES[nearest])


def paper_max_ss_abs_error_mm(figures: Mapping[str, Any], ref_mm: float) -> float | None:
    """The paper's maximum steady-state error at ``ref_mm``, None outside its bands.

    Parameters
    ----------
    figures : Mapping
        As returned by :func:`paper_figures`.
    ref_mm : float
        Reference lift (mm).

    Returns
    -------
    float or None
        The bound (mm) of the band holding ``ref_mm``.
    """
    for band in figures["max_ss_abs_error_mm"]:
        if band["ref_low_mm"] <= ref_mm < band["ref_high_mm"]:
            return band["max_mm"]
    return None


# --- summary.md -----------------------------------------------------------------------------


def write_summary(report: Mapping[str, Any], path: str | Path) -> None:
    """Write a readable Markdown summary of ``report``, the paper's figures beside the run's.

    Parameters
    ----------
    report : Mapping
        As returned by :func:`compute_report`.
    path : str or Path
        The file to write (``summary.md``).
    """
    paper = paper_figures(report["scenario"]["rpm"])
    lines = [f"# valvebench report: {report['name']}", ""]
    if report["scenario"].get("description"):
        lines += [report["scenario"]["description"].strip(), ""]
    lines += _run_table(report, paper)
    lines += _levels_section(report["levels"], paper)
    lines += _groups_section(report["groups"], paper)
    lines += _zeta_section(report, paper)
    lines += _expectations_section(report["expectations"])
    lines += _versions_section(report["versions"])
    Path(path).write_text("\n".join(lines).rstrip() + "\n", encoding="utf-8")


def _fmt(value: Any, spec: str = ".3f") -> str:
    """A number for the summary; an em dash for None."""
    if value is None:
        return "—"
    if isinstance(value, (bool, str)):
        return str(value)
    return format(value, spec)


def _run_table(report: Mapping[str, Any], paper: Mapping[str, Any]) -> list[str]:
    n_expectations = len(report["expectations"])
    n_failed = sum(not result["passed"] for result in report["expectations"])
    verdict = (
        f"✓ all {n_expectations} expectations passed" if n_failed == 0
        else f"✗ {n_failed} of {n_expectations} expectations failed"
    )
    rows = [
        ("result", verdict),
        ("scenario source", f"`{report['scenario']['source']}`"),
        ("seed", _fmt(report["seed"], "d")),
        ("transport", _fmt(report["transport"])),
        ("engine speed", f"{report['scenario']['rpm']:g} r/min (paper figures at {paper['rpm']} r/min)"),
        ("engine cycles", _fmt(report["n_cycles"], "d")),
        ("simulated time", f"{_fmt(report['sim_s'], '.2f')} s"),
        ("wall-clock time", f"{_fmt(report['wall_s'], '.2f')} s"),
        ("real-time factor", _fmt(report["rtf"], ".2f")),
        ("deadline misses", _fmt(report["deadline_misses"], "d")),
        ("interlock trips", _fmt(report["interlock_trips"], "d")),
        ("rejected messages", _fmt(report["rejected_messages"], "d")),
    ]
    return ["| run | |", "|---|---|", *(f"| {key} | {value} |" for key, value in rows), ""]


def _levels_section(levels: list[Mapping[str, Any]], paper: Mapping[str, Any]) -> list[str]:
    if not levels:
        return []
    lines = [
        "## Reference levels (group 0)",
        "",
        f"Steady state: from the {STEADY_STATE_FROM_INDEX + 1}th cycle of a level on. Paper: Ma, Zhu,"
        f" Schock (2011) at {paper['rpm']} r/min ({paper['sources']}).",
        "",
    ]
    for level in levels:
        last_cycle = level["first_cycle"] + level["n_cycles"] - 1
        entry = " (entered from open loop)" if level["entered_from_open_loop"] else ""
        paper_within = (
            "— (paper's figure is for steps between closed-loop levels)" if level["entered_from_open_loop"]
            else f"{paper['cycles_to_within_0p5mm']}"
        )
        at_sigma_ref = abs(level["ref_mm"] - paper["sigma3_ref_mm"]) < REF_TOLERANCE_MM
        sigma_note = f" (worst closed-loop group at {paper['sigma3_ref_mm']:g} mm)"
        rows = [
            ("cycles to within 0.5 mm", _fmt(level["cycles_to_within_0p5mm"], "d"), paper_within),
            ("max steady-state abs. error (mm)", _fmt(level["max_ss_abs_error_mm"]),
             _fmt(paper_max_ss_abs_error_mm(paper, level["ref_mm"]), ".2f")),
            ("lift mean (mm)", _fmt(level["mean_mm"]), "—"),
            ("lift 3σ (mm)", _fmt(level["sigma3_mm"]),
             f"{paper['closed_loop_sigma3_mm']:.2f}{sigma_note}" if at_sigma_ref else "—"),
            ("lift-integral 3σ (%)", _fmt(level["area_sigma3_pct"], ".2f"),
             f"{paper['closed_loop_area_sigma3_pct']:.2f}{sigma_note}" if at_sigma_ref else "—"),
        ]
        lines += [
            f"### {level['ref_mm']:g} mm, cycles {level['first_cycle']}–{last_cycle}{entry}",
            "",
            "| figure | run | paper |",
            "|---|---|---|",
            *(f"| {name} | {run} | {paper_value} |" for name, run, paper_value in rows),
            "",
        ]
        if level["n_invalid_cycles"]:
            lines += [f"{level['n_invalid_cycles']} cycles of this level had no valid measurement.", ""]
    return lines


def _groups_section(groups: list[Mapping[str, Any]], paper: Mapping[str, Any]) -> list[str]:
    if not groups:
        return []
    lines = [
        "## Statistics groups",
        "",
        "Each group is a separately seeded run; statistics over its last cycles.",
        "",
        "| group | cycles | loop | ref (mm) | lift mean (mm) | lift 3σ (mm) | lift-integral 3σ (%) |",
        "|---|---|---|---|---|---|---|",
    ]
    for group in groups:
        last_cycle = group["first_cycle"] + group["n_cycles"] - 1
        lines.append(
            f"| {group['group']} | {group['first_cycle']}–{last_cycle} | "
            f"{'closed' if group['closed_loop'] else 'open'} | {_fmt(group['ref_mm'], 'g')} | "
            f"{_fmt(group['mean_mm'])} | {_fmt(group['sigma3_mm'])} |"
            f" {_fmt(group['area_sigma3_pct'], '.2f')} |"
        )
    n_closed = sum(group["closed_loop"] for group in groups)
    loop = "closed" if n_closed == len(groups) else "open" if n_closed == 0 else "open and closed"
    worst_sigma3 = max((g["sigma3_mm"] for g in groups if g["sigma3_mm"] is not None), default=None)
    worst_area = max((g["area_sigma3_pct"] for g in groups if g["area_sigma3_pct"] is not None), default=None)
    means = [g["mean_mm"] for g in groups if g["mean_mm"] is not None]
    low_mm, high_mm = paper["open_loop_mean_mm"]
    return [
        *lines,
        "",
        f"| {loop} loop | run | paper, open → closed loop"
        f" ({paper['sigma3_ref_mm']:g} mm, worst of 5 groups) |",
        "|---|---|---|",
        f"| worst lift 3σ (mm) | {_fmt(worst_sigma3)} | {paper['open_loop_sigma3_mm']:.2f} →"
        f" {paper['closed_loop_sigma3_mm']:.2f} |",
        f"| worst lift-integral 3σ (%) | {_fmt(worst_area, '.2f')} |"
        f" {paper['open_loop_area_sigma3_pct']:.2f} → {paper['closed_loop_area_sigma3_pct']:.2f} |",
        f"| range of lift means (mm) | {f'{min(means):.2f}–{max(means):.2f}' if means else '—'} |"
        f" {low_mm:.2f}–{high_mm:.2f} (open loop) |",
        "",
    ]


def _zeta_section(report: Mapping[str, Any], paper: Mapping[str, Any]) -> list[str]:
    paper_cycles = paper["zeta_cycles_to_90pct"]
    paper_text = f"≤ {paper_cycles}" if paper_cycles is not None else "— (Fig. 14 is at 1200 r/min)"
    lines = [
        "## ζ̂ convergence (group 0, identification phase)",
        "",
        "| estimate | cycles to 90 % | paper | final ζ̂ | mean true ζ |",
        "|---|---|---|---|---|",
    ]
    for key, name in (("zeta_o", "ζ̂_o (opening)"), ("zeta_c", "ζ̂_c (closing)")):
        lines.append(
            f"| {name} | {_fmt(report[f'{key}_cycles_to_90pct'], 'd')} | {paper_text} |"
            f" {_fmt(report[f'{key}_final'], '.4f')} | {_fmt(report[f'{key}_true'], '.4f')} |"
        )
    return [*lines, ""]


def _expectations_section(expectations: list[Mapping[str, Any]]) -> list[str]:
    if not expectations:
        return ["## Expectations", "", "The scenario sets none.", ""]
    lines = ["## Expectations", ""]
    for result in expectations:
        bounds = " and ".join(
            text for text in (
                f"≥ {result['min']:g}" if result["min"] is not None else "",
                f"≤ {result['max']:g}" if result["max"] is not None else "",
            ) if text
        )
        where = f" at {result['ref_mm']:g} mm" if result["ref_mm"] is not None else ""
        found = ", ".join(
            f"{subject}: {_fmt(value, '.4g')}" for subject, value in zip(result["subjects"], result["values"])
        ) or "nothing matched"
        mark = "✓" if result["passed"] else "✗"
        lines.append(f"- {mark} `{result['metric']}`{where} {bounds}: {found}")
    return [*lines, ""]


def _versions_section(versions: Mapping[str, Any]) -> list[str]:
    if not versions:
        return []
    return [
        "## Versions",
        "",
        "| software | version |",
        "|---|---|",
        *(f"| {name} | {versions[name]} |" for name in sorted(versions)),
        "",
    ]


# --- plots ----------------------------------------------------------------------------------


def write_plots(
    cycles: Mapping[str, np.ndarray], report: Mapping[str, Any], out_dir: str | Path,
    attempt: Callable[[str, Callable[[], None]], None] | None = None,
) -> list[Path]:
    """Draw the paper-style plots of a run as PNG files.

    ``lift_histograms.png`` (Figs. 12-13), ``step_response.png`` (Figs. 15-16, when
    group 0 has closed-loop cycles), ``zeta_convergence.png`` (Fig. 14) and
    ``oil_temperature.png`` (when group 0's oil temperature spans more than 1 °C);
    a plot without data is skipped.

    Parameters
    ----------
    cycles : Mapping of str to numpy.ndarray
        The per-cycle columns the report was computed from.
    report : Mapping
        As returned by :func:`compute_report`.
    out_dir : str or Path
        Existing folder the files are written to.
    attempt : callable or None
        ``attempt(name, write)`` writes each file (`write_outputs` goes on past a file
        that cannot be written); by default each is written directly.

    Returns
    -------
    list of Path
        The files written, in the order above.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    group0 = _group_view(cycles, 0)
    identification_cycles = report["scenario"]["identification"]["cycles"]
    window_cycles = report["scenario"].get("statistics", {}).get("cycles")
    drawers = (
        ("lift_histograms.png", lambda: _plot_histograms(plt, cycles, window_cycles)),
        ("step_response.png", lambda: _plot_step_response(plt, group0)),
        ("zeta_convergence.png", lambda: _plot_zeta(plt, group0, identification_cycles)),
        ("oil_temperature.png", lambda: _plot_oil(plt, group0)),
    )
    written = []
    for name, draw in drawers:
        figure = draw()
        if figure is None:
            continue
        try:
            if attempt is None:
                figure.savefig(out_dir / name, dpi=100)
            else:
                attempt(name, lambda: figure.savefig(out_dir / name, dpi=100))
        finally:
            plt.close(figure)
        if (out_dir / name).exists():
            written.append(out_dir / name)
    return written


def _histogram_samples(
    cycles: Mapping[str, np.ndarray], window_cycles: int | None
) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """The paper's histogram samples: (label, lift (mm), lift integral / its mean) per side.

    Open loop: the open-loop cycles from ``HISTOGRAM_SKIP_CYCLES`` on. Closed loop: the
    steady-state cycles of the levels at 9 mm, or else at the reference with the most
    such cycles. In a statistics run (``window_cycles`` set) a group's statistics window
    is its sample on the side of its loop mode, as in the groups table. As in the
    paper, each side shows the group with the largest lift 3σ (the groups' means
    differ, so pooling them would overstate the spread). A side without a measured
    lift is left out.
    """
    open_sides, closed_sides = [], []
    for group in np.unique(np.asarray(cycles["group"])):
        view = _group_view(cycles, int(group))
        closed = np.asarray(view["closed_loop"], dtype=bool)
        open_rows = ~closed & (view["cycle"] >= HISTOGRAM_SKIP_CYCLES)
        steady_rows = np.zeros(len(closed), dtype=bool)
        for start, stop in _segments(view):
            steady_rows[start + STEADY_STATE_FROM_INDEX : stop] = True
        if window_cycles is not None:
            window_rows = np.zeros(len(closed), dtype=bool)
            window_rows[_statistics_window(len(closed), window_cycles)] = True
            if not closed[window_rows].any():
                open_rows = window_rows
            elif closed[window_rows].all():
                steady_rows = window_rows & np.isfinite(view["ref_mm"])
        open_sides.append((int(group), view, open_rows & _measured(view, "lift_mm")))
        closed_sides.append((int(group), view, steady_rows & _measured(view, "lift_mm")))
    samples = [_worst_group("open loop", open_sides)]
    closed_refs_mm = np.concatenate([view["ref_mm"][rows] for _, view, rows in closed_sides])
    if len(closed_refs_mm):
        refs_mm, counts = np.unique(np.round(closed_refs_mm, 6), return_counts=True)
        ref_mm = 9.0 if 9.0 in refs_mm else float(refs_mm[np.argmax(counts)])
        at_ref = [
            (group, view, rows & (np.abs(view["ref_mm"] - ref_mm) < REF_TOLERANCE_MM))
            for group, view, rows in closed_sides
        ]
        samples.append(_worst_group(f"closed loop at {ref_mm:g} mm", at_ref))
    return [sample for sample in samples if sample is not None]


def _worst_group(
    label: str, sides: list[tuple[int, Mapping[str, np.ndarray], np.ndarray]]
) -> tuple[str, np.ndarray, np.ndarray] | None:
    """The measured lift and normalised lift integral of the group whose lift 3σ is largest."""
    candidates = [(group, view, rows) for group, view, rows in sides if rows.any()]
    if not candidates:
        return None
    group, view, rows = max(candidates, key=lambda side: _sigma3(side[1]["lift_mm"][side[2]]) or 0.0)
    area_mm_ms = view["area_mm_ms"][rows & _measured(view, "area_mm_ms")]
    if len(sides) > 1:
        label = f"{label}, group {group} (largest 3σ of {len(sides)})"
    return label, view["lift_mm"][rows], area_mm_ms / np.mean(area_mm_ms) if len(area_mm_ms) else area_mm_ms


def _plot_histograms(plt: Any, cycles: Mapping[str, np.ndarray], window_cycles: int | None) -> Any:
    samples = _histogram_samples(cycles, window_cycles)
    if not samples:
        return None
    figure, (lift_axes, area_axes) = plt.subplots(1, 2, figsize=(11, 4.5))
    panels = (
        (lift_axes, 1, "mm", 1.0, "peak lift (mm)", "Lift"),
        (area_axes, 2, "%", 100.0, "lift integral over the open period / its mean (–)", "Lift integral"),
    )
    for axes, column, unit, scale, x_label, title in panels:
        data_sets = [(sample[0], sample[column]) for sample in samples if len(sample[column])]
        if data_sets:
            bins = np.histogram_bin_edges(np.concatenate([data for _, data in data_sets]), bins=30)
            for label, data in data_sets:
                sigma3 = _sigma3(data)
                sigma_text = f"3σ = {sigma3 * scale:.2f} {unit}" if sigma3 is not None else "3σ: n < 2"
                axes.hist(data, bins=bins, alpha=0.55, label=f"{label} (n = {len(data)}, {sigma_text})")
            axes.legend(fontsize=8)
        axes.set_xlabel(x_label)
        axes.set_ylabel("cycles")
        axes.set_title(title)
    figure.suptitle("Lift histograms, open vs closed loop (cf. paper Figs. 12–13)")
    figure.tight_layout()
    return figure


def _plot_step_response(plt: Any, view: Mapping[str, np.ndarray]) -> Any:
    if not np.any(view["closed_loop"]):
        return None
    cycle = view["cycle"]
    figure, (lift_axes, error_axes, lag_axes) = plt.subplots(3, 1, figsize=(12, 8), sharex=True)
    lift_axes.plot(cycle, view["lift_mm"], lw=0.8, label="measured lift")
    lift_axes.step(cycle, view["ref_mm"], where="post", color="k", ls="--", lw=1.0, label="reference")
    lift_axes.set_ylabel("lift (mm)")
    lift_axes.legend(fontsize=8)
    error_axes.plot(cycle, view["error_mm"], lw=0.8)
    for bound_mm in (-WITHIN_MM, WITHIN_MM):
        error_axes.axhline(bound_mm, color="grey", ls=":", lw=0.8)
    error_axes.set_ylabel("ref − lift (mm)")
    lags = (("lag_ms", "lag command Δt_s"), ("lag_ff_ms", "feedforward"), ("lag_i_ms", "integral"))
    for name, label in lags:
        lag_axes.plot(cycle, view[name], lw=0.8, label=label)
    lag_axes.set_ylabel("solenoid lag (ms)")
    lag_axes.set_xlabel("engine cycle")
    lag_axes.legend(fontsize=8)
    figure.suptitle("Step responses, group 0 (cf. paper Figs. 15–16)")
    figure.tight_layout()
    return figure


def _plot_zeta(plt: Any, view: Mapping[str, np.ndarray], identification_cycles: int) -> Any:
    shown = slice(0, ZETA_PLOT_CYCLES)
    cycle = view["cycle"][shown]
    if not len(cycle):
        return None
    figure, all_axes = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    for axes, key, name in zip(all_axes, ("zeta_o", "zeta_c"), ("ζ_o (opening)", "ζ_c (closing)")):
        estimate = view[f"{key}_hat"]
        axes.plot(cycle, estimate[shown], label="estimate ζ̂")
        axes.plot(cycle, view[f"{key}_true"][shown], ls="--", color="k", lw=1.0, label="truth")
        count, final = _zeta_convergence(estimate, identification_cycles)
        if count is not None:
            half_width = CONVERGED_FRACTION * abs(estimate[0] - final)
            phase = cycle[cycle < identification_cycles]
            axes.fill_between(phase, final - half_width, final + half_width, color="tab:green", alpha=0.2,
                              label="90 % band")
            axes.axvline(count - 1, color="tab:green", ls=":", lw=1.0, label=f"converged: {count} cycles")
        axes.axvline(identification_cycles - 0.5, color="grey", lw=0.8)
        axes.set_ylabel(f"{name} (–)")
        axes.legend(fontsize=8)
    all_axes[-1].set_xlabel("engine cycle (identification ends at the grey line)")
    figure.suptitle("Damping-ratio identification, group 0 (cf. paper Fig. 14)")
    figure.tight_layout()
    return figure


def _plot_oil(plt: Any, view: Mapping[str, np.ndarray]) -> Any:
    oil_c = view["oil_temp_c"]
    finite = oil_c[np.isfinite(oil_c)]
    if not len(finite) or np.ptp(finite) <= OIL_VARIATION_C:
        return None
    cycle = view["cycle"]
    figure, (oil_axes, lift_axes, zeta_axes) = plt.subplots(3, 1, figsize=(11, 7.5), sharex=True)
    oil_axes.plot(cycle, oil_c, color="tab:red")
    oil_axes.set_ylabel("oil temperature (°C)")
    lift_axes.plot(cycle, view["lift_mm"], lw=0.8, label="measured lift")
    lift_axes.step(cycle, view["ref_mm"], where="post", color="k", ls="--", lw=1.0, label="reference")
    lift_axes.set_ylabel("lift (mm)")
    lift_axes.legend(fontsize=8)
    zeta_axes.plot(cycle, view["zeta_c_hat"], label="estimate ζ̂_c")
    zeta_axes.plot(cycle, view["zeta_c_true"], ls="--", color="k", lw=1.0, label="truth")
    zeta_axes.set_ylabel("ζ_c (–)")
    zeta_axes.set_xlabel("engine cycle")
    zeta_axes.legend(fontsize=8)
    figure.suptitle("Oil temperature, lift and closing damping, group 0 (no counterpart in the paper)")
    figure.tight_layout()
    return figure


# --- outputs --------------------------------------------------------------------------------


def write_cycles_csv(cycles: Mapping[str, np.ndarray], path: str | Path) -> None:
    """Write every column, one row per cycle: NaN as an empty field, booleans as true/false.

    Parameters
    ----------
    cycles : Mapping of str to numpy.ndarray
        The per-cycle columns, written in their order.
    path : str or Path
        The file to write (``cycles.csv``).
    """
    names = list(cycles)
    columns = [np.asarray(cycles[name]) for name in names]
    with Path(path).open("w", newline="", encoding="utf-8") as stream:
        writer = csv.writer(stream, lineterminator="\n")
        writer.writerow(names)
        for row in zip(*(column.tolist() for column in columns)):
            writer.writerow([_csv_field(value) for value in row])


def _csv_field(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value) if math.isfinite(value) else ""
    return str(value)


def write_report_json(
    out_dir: str | Path,
    cycles: Mapping[str, np.ndarray],
    scenario: Scenario | Mapping[str, Any],
    run_info: Mapping[str, Any],
) -> dict[str, Any]:
    """Compute the report and replace ``report.json`` atomically (a reader never sees half a file).

    Batch runs call this every hundred cycles with ``run_info["partial"]`` set, so
    that a run killed midway leaves a readable report of what it did. A write that
    fails (``OSError``) leaves the previous ``report.json`` and no temporary file.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    report = compute_report(cycles, scenario, run_info)
    _replace_report_json(report, out_dir)
    return report


def _replace_report_json(report: Mapping[str, Any], out_dir: Path) -> None:
    text = json.dumps(report, indent=2, sort_keys=True, allow_nan=False, ensure_ascii=False)
    tmp = out_dir / "report.json.tmp"
    try:
        tmp.write_text(text + "\n", encoding="utf-8")
        tmp.replace(out_dir / "report.json")
    except OSError:
        tmp.unlink(missing_ok=True)
        raise


class OutputsNotWritten(RuntimeError):
    """Some outputs of a run could not be written; every other one was.

    ``report`` is the report; ``failures`` maps each file that is missing to why.
    """

    def __init__(self, report: dict[str, Any], failures: dict[str, str]) -> None:
        super().__init__("; ".join(f"{name}: {why}" for name, why in failures.items()))
        self.report = report
        self.failures = failures


def write_outputs(
    out_dir: str | Path,
    cycles: Mapping[str, np.ndarray],
    scenario: Scenario | Mapping[str, Any],
    run_info: Mapping[str, Any],
) -> dict[str, Any]:
    """Write a run's output folder: ``report.json``, ``summary.md``, plots, ``cycles.csv``.

    Each file is attempted whatever became of the others, the report first; a file
    that could not be written (``OSError``: a full disk, a file size limit) is not left
    half written (``report.json`` keeps its last checkpoint) and raises
    `OutputsNotWritten` once the rest are written.

    Parameters
    ----------
    out_dir : str or Path
        The folder, created with its parents if missing; files in it are overwritten.
    cycles, scenario, run_info
        As for :func:`compute_report`.

    Returns
    -------
    dict
        The report.
    """
    out_dir = Path(out_dir)
    report = compute_report(cycles, scenario, run_info)
    failures: dict[str, str] = {}

    def attempt(name: str, write) -> None:
        try:
            write()
        except OSError as exc:
            failures[name] = exc.strerror or str(exc)
            if name != "report.json":  # the last checkpoint, if any, stays
                (out_dir / name).unlink(missing_ok=True)

    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputsNotWritten(report, {str(out_dir): exc.strerror or str(exc)}) from None
    attempt("report.json", lambda: _replace_report_json(report, out_dir))
    attempt("summary.md", lambda: write_summary(report, out_dir / "summary.md"))
    write_plots(cycles, report, out_dir, attempt)
    attempt("cycles.csv", lambda: write_cycles_csv(cycles, out_dir / "cycles.csv"))
    if failures:
        raise OutputsNotWritten(report, failures)
    return report
