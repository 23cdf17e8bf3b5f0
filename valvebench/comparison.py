"""``valvebench compare``: several runs' figures side by side, the paper's beside them, the differences.

Pure functions of the runs' reports (``report.json``, docs/report.md); the plots, which
need the per-cycle tables, are in :func:`write_comparison_plots`. The first run is the
baseline: every difference is a later run's value minus the baseline's, and a guard
(``--fail-if-worse METRIC=TOL``) fails when a later run is worse than the baseline by
more than TOL in the metric's unit. What "worse" means is written once, in `METRICS`.

A figure is compared where the runs have the same *subject*: the run itself, a
reference level (same reference, same first cycle: the same step of the schedule), a
statistics group (same number), or the worst of the statistics groups. Runs of
different scenarios are compared on the subjects they share; the rest is listed in
``not_compared`` with why, and so is every figure a run could not evaluate.
``docs/api.md`` describes the output.
"""

from __future__ import annotations

import difflib
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from common.scenario import LEVEL_METRICS, RUN_METRICS
from valvebench.report.metrics import GROUP_METRICS, REF_TOLERANCE_MM, WITHIN_MM, group_subjects, level_subjects
from valvebench.report.paper import paper_figures, paper_max_ss_abs_error_mm

COMPARISON_VERSION = 1
"""Layout version of the comparison (``--json``, ``comparison.json``); raised when a field changes meaning."""

LOWER, HIGHER, CLOSER, NEARER_ZERO = "lower", "higher", "closer", "nearer zero"
"""Which way a metric is better: a lower value, a higher one, closer to the subject's reference, or
nearer zero (a signed error: a bias)."""


@dataclass(frozen=True)
class Metric:
    """How a reported figure is read: its unit and which way is better (None: neither)."""

    unit: str
    better: str | None


METRICS: Mapping[str, Metric] = {
    "cycles_to_within_0p5mm": Metric("cycles", LOWER),
    "max_ss_abs_error_mm": Metric("mm", LOWER),
    "mean_mm": Metric("mm", CLOSER),
    "sigma3_mm": Metric("mm", LOWER),
    "area_sigma3_pct": Metric("%", LOWER),
    "valid_fraction": Metric("", HIGHER),
    "max_ss_open_error_deg": Metric("deg", LOWER),
    "mean_ss_open_error_deg": Metric("deg", NEARER_ZERO),
    "max_ss_close_error_deg": Metric("deg", LOWER),
    "mean_ss_close_error_deg": Metric("deg", NEARER_ZERO),
    "zeta_o_cycles_to_90pct": Metric("cycles", LOWER),
    "zeta_c_cycles_to_90pct": Metric("cycles", LOWER),
    "rtf": Metric("", HIGHER),
    "deadline_misses": Metric("count", LOWER),
    "interlock_trips": Metric("count", LOWER),
    "timing_saturated_cycles": Metric("count", LOWER),
    "law_errors": Metric("count", LOWER),
    "estimator_errors": Metric("count", LOWER),
    "zeta_o_final": Metric("", None),
    "zeta_c_final": Metric("", None),
}
"""Every metric a report holds (``LEVEL_METRICS`` and ``RUN_METRICS``), read for comparison.

ζ̂'s final values have no better or worse: they are the parameters of the model CPU2
fits, not a quality. ``rtf`` depends on the machine and its load."""

SAME_RELATIVE = 1e-9
"""Two figures that differ by less than this fraction of their size are the same: float64 rounding.

The lift sensor is quantised, so one error recurs computed from different lifts (9.3 − 9.06
and 9.54 − 9.3 differ in their last bits); such a difference is neither better nor worse."""

_BETTER_TEXT = {LOWER: "lower is better", HIGHER: "higher is better", CLOSER: "closer to the reference is better",
                NEARER_ZERO: "nearer zero is better",
                None: "neither better nor worse"}

WORST_GROUP = "worst group"
"""The subject that stands for all statistics groups: the largest 3σ, the smallest valid fraction."""

SUBJECT_METRICS = {
    "run": RUN_METRICS,
    "level": LEVEL_METRICS,
    "group": (*GROUP_METRICS, "valid_fraction"),
    "worst": ("sigma3_mm", "area_sigma3_pct", "valid_fraction"),
}
"""The metrics of each kind of subject (`report_subjects`), in the order they are shown."""
_WORST_OF = {"sigma3_mm": max, "area_sigma3_pct": max, "valid_fraction": min}


def run_labels(n: int) -> list[str]:
    """Labels of ``n`` runs in order: A, B, …, Z, AA, AB, …"""
    labels = []
    for index in range(n):
        label = ""
        index += 1
        while index:
            index, rest = divmod(index - 1, 26)
            label = chr(ord("A") + rest) + label
        labels.append(label)
    return labels


def parse_guard(text: str) -> tuple[str, float]:
    """Read one ``--fail-if-worse`` argument, ``METRIC=TOL``.

    The metric and the tolerance's bounds are checked by :func:`check_guards`.

    Raises
    ------
    ValueError
        With a message for the user: no ``=``, no tolerance, or one that is not a finite number.
    """
    metric, sep, tolerance = text.partition("=")
    if not sep:
        raise ValueError(f"--fail-if-worse takes METRIC=TOL (e.g. max_ss_abs_error_mm=0.05), got {text!r}")
    metric = metric.strip()
    try:
        value = float(tolerance)
    except ValueError:
        value = math.nan
        if not tolerance.strip():
            raise ValueError(f"--fail-if-worse {text!r}: no tolerance after '='") from None
    if not math.isfinite(value):
        raise ValueError(f"--fail-if-worse {text!r}: the tolerance {tolerance.strip()!r} is not a number"
                         f" (a finite amount in the metric's unit, e.g. {metric or 'sigma3_mm'}=0.02)")
    return metric, value


def check_guards(guards: Mapping[str, float]) -> dict[str, float]:
    """Validate guards ``{metric: tolerance}``: known metrics with a direction, tolerances finite and ≥ 0.

    Raises
    ------
    ValueError
        Naming the offending metric or tolerance (with the known metrics, or the closest one).
    """
    checked = {}
    for metric, tolerance in guards.items():
        if metric not in METRICS:
            close = difflib.get_close_matches(str(metric), list(METRICS), n=1)
            hint = f"; did you mean {close[0]!r}?" if close else f"; metrics: {', '.join(METRICS)}"
            raise ValueError(f"--fail-if-worse: unknown metric {metric!r}{hint}")
        if METRICS[metric].better is None:
            raise ValueError(f"--fail-if-worse: {metric} is {_BETTER_TEXT[None]} (it is the parameter CPU2 fits,"
                             " not a quality): it cannot regress")
        if isinstance(tolerance, bool) or not isinstance(tolerance, (int, float)) or not math.isfinite(tolerance):
            raise ValueError(f"--fail-if-worse: the tolerance of {metric} must be a finite number, got {tolerance!r}")
        if tolerance < 0:
            raise ValueError(f"--fail-if-worse: the tolerance of {metric} is {tolerance:g}; it must be ≥ 0 (how much"
                             f" worse than the first run, in {METRICS[metric].unit or 'its unit'}, is still accepted)")
        checked[metric] = float(tolerance)
    return checked


def _worst_group(report: Mapping[str, Any]) -> dict[str, Any] | None:
    """The worst of a statistics run's groups, metric by metric; None without groups.

    A metric one group could not evaluate is not evaluated for the worst group either:
    the worst of the others would understate it.
    """
    groups = report["groups"]
    if not groups:
        return None
    loops = {bool(group["closed_loop"]) for group in groups}
    refs = {group["ref_mm"] for group in groups}
    means = [group["mean_mm"] for group in groups if group["mean_mm"] is not None]
    entry: dict[str, Any] = {
        "closed_loop": loops.pop() if len(loops) == 1 else None,
        "ref_mm": refs.pop() if len(refs) == 1 else None,
        "mean_range_mm": [min(means), max(means)] if len(means) == len(groups) else None,
        "unevaluated": {},
    }
    for metric, pick in _WORST_OF.items():
        missing = [group for group in groups if group.get(metric) is None]
        if missing:
            entry[metric] = None
            first = missing[0]
            why = first.get("unevaluated", {}).get(metric, "not evaluated")
            entry["unevaluated"][metric] = (f"not evaluated in {len(missing)} of {len(groups)} groups"
                                            f" (group {first['group']}: {why})")
        else:
            entry[metric] = pick(group[metric] for group in groups)
    return entry


def report_subjects(report: Mapping[str, Any]) -> dict[str, tuple[str, Mapping[str, Any]]]:
    """A report's subjects in order: name → (kind, entry holding the metrics)."""
    subjects: dict[str, tuple[str, Mapping[str, Any]]] = {"run": ("run", report)}
    subjects.update((name, ("level", entry)) for name, entry in level_subjects(report))
    subjects.update((name, ("group", entry)) for name, entry in group_subjects(report))
    worst = _worst_group(report)
    if worst is not None:
        subjects[WORST_GROUP] = ("worst", worst)
    return subjects


def paper_value(kind: str, entry: Mapping[str, Any], metric: str, figures: Mapping[str, Any]) -> Any:
    """The paper's figure for this subject and metric (a number, or None where the paper gives none).

    Cycles to within 0.5 mm: for steps between closed-loop levels; the maximum
    steady-state error: the bound of the reference's band; a level's 3σ: the paper's
    worst closed-loop group, at its reference (9 mm) only; the worst group's 3σ: the
    paper's worst group of the same loop, closed at 9 mm, or open loop with the group
    means overlapping the paper's open-loop range; ζ̂: within its cycles (Fig. 14, 1200 r/min).
    """
    if kind == "run":
        return figures["zeta_cycles_to_90pct"] if metric in ("zeta_o_cycles_to_90pct", "zeta_c_cycles_to_90pct") \
            else None
    at_paper_ref = entry.get("ref_mm") is not None and abs(entry["ref_mm"] - figures["sigma3_ref_mm"]) < REF_TOLERANCE_MM
    if kind == "level":
        if metric == "cycles_to_within_0p5mm":
            return None if entry["entered_from_open_loop"] else figures["cycles_to_within_0p5mm"]
        if metric == "max_ss_abs_error_mm":
            return paper_max_ss_abs_error_mm(figures, entry["ref_mm"])
        if metric in ("sigma3_mm", "area_sigma3_pct") and at_paper_ref:
            return figures[f"closed_loop_{metric}"]
        return None
    if kind == "worst" and metric in ("sigma3_mm", "area_sigma3_pct"):
        if entry["closed_loop"] is True and at_paper_ref:
            return figures[f"closed_loop_{metric}"]
        low_mm, high_mm = figures["open_loop_mean_mm"]
        means = entry["mean_range_mm"]
        if entry["closed_loop"] is False and means is not None and means[0] <= high_mm and means[1] >= low_mm:
            return figures[f"open_loop_{metric}"]
    return None


def _worse_by(better: str | None, base: float, value: float, base_ref: float | None,
              ref: float | None) -> float | None:
    """How much worse ``value`` is than ``base`` (negative: better), in the metric's unit; None if undefined."""
    if better == LOWER:
        return value - base
    if better == HIGHER:
        return base - value
    if better == CLOSER and base_ref is not None and ref is not None:
        return abs(value - ref) - abs(base - base_ref)
    if better == NEARER_ZERO:
        return abs(value) - abs(base)
    return None


def _snap(difference: float, base: float, value: float) -> float:
    """``difference``, or 0.0 when it is only rounding (`SAME_RELATIVE`)."""
    return 0.0 if abs(difference) <= SAME_RELATIVE * max(abs(base), abs(value)) else difference


def compare_reports(runs: Sequence[tuple[str, Mapping[str, Any]]],
                    guards: Mapping[str, float] | None = None) -> dict[str, Any]:
    """Compare reports: every shared figure side by side, the paper's beside them, the differences.

    Parameters
    ----------
    runs : sequence of (str, Mapping)
        ``(where, report)`` per run, the baseline first; ``where`` names it (its folder).
    guards : Mapping of str to float, optional
        ``{metric: tolerance}``: the comparison fails if, on any subject the baseline
        evaluated, a later run is worse than the baseline by more than the tolerance (in
        the metric's unit) or has no value. Validated by :func:`check_guards`.

    Returns
    -------
    dict
        JSON-able: ``runs``, ``baseline``, ``paper_rpms``, ``rows``, ``not_compared``,
        ``notes``, ``guards`` and ``passed`` (docs/api.md).

    Raises
    ------
    ValueError
        Fewer than two runs, or an invalid guard.
    """
    if len(runs) < 2:
        raise ValueError(f"compare needs at least two runs (the first is the baseline), got {len(runs)}")
    guards = check_guards(guards or {})
    labels = run_labels(len(runs))
    reports = [report for _, report in runs]
    figures = [paper_figures(report["scenario"]["rpm"]) for report in reports]
    subjects = [report_subjects(report) for report in reports]
    baseline = labels[0]
    run_entries = [
        {"label": label, "path": where, "name": report["name"], "seed": report["seed"],
         "rpm": report["scenario"]["rpm"], "paper_rpm": figure["rpm"], "transport": report["transport"],
         "law": report.get("law"), "estimator": report.get("estimator"),
         "n_cycles": report["n_cycles"], "passed": report["passed"], "partial": bool(report.get("partial")),
         "error": report.get("error")}
        for label, (where, report), figure in zip(labels, runs, figures)
    ]
    paper_rpms = list(dict.fromkeys(figure["rpm"] for figure in figures))
    names = list(dict.fromkeys(name for run_subjects in subjects for name in run_subjects))
    rows, not_compared = [], []
    for name in names:
        present = [label for label, run_subjects in zip(labels, subjects) if name in run_subjects]
        if len(present) < len(labels):
            missing = [label for label in labels if label not in present]
            not_compared.append({"subject": name, "metric": None, "runs": missing,
                                 "reason": f"only in {', '.join(present)}"})
        kind = next(run_subjects[name][0] for run_subjects in subjects if name in run_subjects)
        for metric in SUBJECT_METRICS[kind]:
            row = _row(name, metric, labels, subjects, figures)
            rows.append(row)
            not_compared += [{"subject": name, "metric": metric, "runs": [label], "reason": reason}
                             for label, reason in row["reasons"].items() if label in present]
    guard_results = [_judge(metric, tolerance, rows, labels) for metric, tolerance in guards.items()]
    return {
        "comparison_version": COMPARISON_VERSION,
        "runs": run_entries,
        "baseline": baseline,
        "paper_rpms": paper_rpms,
        "rows": rows,
        "not_compared": not_compared,
        "notes": _notes(run_entries),
        "guards": guard_results,
        "passed": all(result["passed"] for result in guard_results),
    }


def _row(name: str, metric: str, labels: Sequence[str], subjects: Sequence[Mapping[str, Any]],
         figures: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """One subject's metric across the runs: values, why some are missing, the paper's, the differences.

    The paper's figure is each run's own (at its speed, for its subject: an open-loop and a
    closed-loop group face different figures of the paper)."""
    sense = METRICS[metric]
    values: dict[str, Any] = {}
    reasons: dict[str, str] = {}
    refs: dict[str, float | None] = {}
    paper: dict[str, Any] = {}
    for label, run_subjects, figure in zip(labels, subjects, figures):
        if name not in run_subjects:
            values[label] = paper[label] = None
            reasons[label] = f"no {name} in this run"
            continue
        kind, entry = run_subjects[name]
        values[label] = entry.get(metric)
        refs[label] = entry.get("ref_mm") if kind != "run" else None
        if values[label] is None:
            reasons[label] = entry.get("unevaluated", {}).get(metric, "not evaluated")
        paper[label] = paper_value(kind, entry, metric, figure)
    base = values[labels[0]]
    differences, relative, worse_by, change = {}, {}, {}, {}
    for label in labels[1:]:
        value = values[label]
        if base is None or value is None:
            differences[label] = relative[label] = worse_by[label] = change[label] = None
            continue
        differences[label] = _snap(value - base, base, value)
        relative[label] = differences[label] / abs(base) if base else None
        amount = _worse_by(sense.better, base, value, refs.get(labels[0]), refs.get(label))
        amount = None if amount is None else _snap(amount, base, value)
        worse_by[label] = amount
        change[label] = None if amount is None else "worse" if amount > 0 else "better" if amount < 0 else "same"
    return {"subject": name, "metric": metric, "unit": sense.unit, "better": sense.better, "values": values,
            "reasons": reasons, "paper": paper, "differences": differences, "relative": relative, "worse_by": worse_by,
            "change": change}


def _judge(metric: str, tolerance: float, rows: Sequence[Mapping[str, Any]], labels: Sequence[str]) -> dict[str, Any]:
    """One guard over every row of its metric: each later run against the baseline.

    A subject the baseline evaluated fails if a later run is worse by more than the
    tolerance, or has no value for it (with the reason). A guard that judged nothing
    fails too: it would guard nothing.
    """
    baseline = labels[0]
    failures, judged = [], 0
    for row in rows:
        if row["metric"] != metric or row["values"][baseline] is None:
            continue
        for label in labels[1:]:
            value, amount = row["values"][label], row["worse_by"][label]
            if value is None:
                failures.append({"subject": row["subject"], "run": label, "baseline": row["values"][baseline],
                                 "value": None, "worse_by": None,
                                 "reason": f"{label} has no value: {row['reasons'][label]}"})
            elif amount is None:  # closer to a reference the subject does not have
                continue
            else:
                judged += 1
                if amount > tolerance:
                    unit = f" {row['unit']}" if row["unit"] else ""
                    failures.append({"subject": row["subject"], "run": label, "baseline": row["values"][baseline],
                                     "value": value, "worse_by": amount,
                                     "reason": f"{_num(amount)}{unit} worse, more than the tolerance {tolerance:g}"})
    if not judged and not failures:
        failures.append({"subject": None, "run": None, "baseline": None, "value": None, "worse_by": None,
                         "reason": f"nothing to judge: {baseline} has no subject with a value of {metric}"})
    sense = METRICS[metric]
    return {"metric": metric, "tolerance": tolerance, "unit": sense.unit, "better": sense.better, "judged": judged,
            "failures": failures, "passed": not failures}


def _notes(run_entries: Sequence[Mapping[str, Any]]) -> list[str]:
    """What a reader of the comparison must know about the runs themselves."""
    notes = []
    names = {entry["name"] for entry in run_entries}
    if len(names) > 1:
        notes.append("the runs are of different scenarios (" + ", ".join(f"{entry['label']}: {entry['name']}"
                                                                          for entry in run_entries)
                     + "): only the subjects they share are compared")
    for entry in run_entries:
        if entry["partial"] or entry["error"]:
            why = f": {entry['error']}" if entry["error"] else ""
            notes.append(f"{entry['label']} is a partial run of {entry['n_cycles']} cycles{why}")
    speeds = {entry["paper_rpm"] for entry in run_entries}
    if len(speeds) > 1:
        notes.append("the runs are at different engine speeds: one paper column per speed")
    return notes


# --- Markdown ----------------------------------------------------------------------------------------


def _num(value: Any, sign: bool = False) -> str:
    """A figure for the table: integers as they are, floats to 4 significant digits, None as a dash."""
    if value is None:
        return "—"
    if isinstance(value, list):
        return "–".join(_num(item) for item in value)
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, int):
        return f"{value:+d}" if sign and value else str(value)
    text = format(value, "+.4g" if sign else ".4g")
    return "0" if sign and float(text) == 0 else text


def to_markdown(comparison: Mapping[str, Any]) -> str:
    """The comparison as Markdown: the runs, a table per subject, what was not compared, the guards."""
    runs = comparison["runs"]
    labels = [run["label"] for run in runs]
    baseline = comparison["baseline"]
    later = labels[1:]
    lines = ["# valvebench compare", "",
             "| run | folder | scenario | seed | r/min | transport | law | estimator | cycles | expectations |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for run in runs:
        verdict = "passed" if run["passed"] else "FAILED"
        if run["partial"]:
            verdict += " (partial run)"
        label = f"{run['label']} (baseline)" if run["label"] == baseline else run["label"]
        lines.append(f"| {label} | `{run['path']}` | {run['name']} | {run['seed']} | {run['rpm']:g} |"
                     f" {run['transport']} | {run['law'] or '—'} | {run['estimator'] or '—'} | {run['n_cycles']}"
                     f" | {verdict} |")
    lines += ["", (f"Differences are each run's value minus {baseline}'s. Lower is better for errors, 3σ, cycle"
                   " counts, deadline misses and interlock trips; higher for `valid_fraction` and `rtf`; closer to"
                   " the reference for `mean_mm`; ζ̂'s final values are neither. The paper's column (Ma, Zhu,"
                   " Schock 2011, at the nearer of its two speeds) holds its figure where one applies: for the"
                   " steady-state error the bound of the reference's band; cycles to within 0.5 mm for steps"
                   " between closed-loop levels; 3σ of its worst group, closed loop at its reference lift or open"
                   " loop at its open-loop lift; ζ̂'s cycles to 90 %, given at 1200 r/min only."), ""]
    for note in comparison["notes"]:
        lines.append(f"Note: {note}.")
    if comparison["notes"]:
        lines.append("")
    failed = {(failure["subject"], failure["run"], guard["metric"]) for guard in comparison["guards"]
              for failure in guard["failures"]}
    paper_heads = [f"paper {rpm}" for rpm in comparison["paper_rpms"]]
    heads = ["metric", *paper_heads, *labels, *(f"{label} − {baseline}" for label in later)]
    subject = None
    for row in comparison["rows"]:
        if row["subject"] != subject:
            subject = row["subject"]
            if lines[-1]:
                lines.append("")
            lines += [f"## {subject}", "", "| " + " | ".join(heads) + " |", "|" + "---|" * len(heads)]
        unit = f" ({row['unit']})" if row["unit"] else ""
        cells = [f"`{row['metric']}`{unit}", *(_paper_cell(row, runs, rpm) for rpm in comparison["paper_rpms"]),
                 *(_num(row["values"][label]) for label in labels)]
        for label in later:
            difference, relative = row["differences"][label], row["relative"][label]
            cell = _num(difference, sign=True)
            if difference and relative is not None:
                cell += f" ({relative:+.1%})".replace("%", " %")
            if row["change"][label] in ("worse", "better"):
                cell += f" {row['change'][label]}"
            if (subject, label, row["metric"]) in failed:
                cell += " ✗"
            cells.append(cell)
        lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    if comparison["not_compared"]:
        lines += ["## Not compared", ""]
        for item in comparison["not_compared"]:
            what = item["subject"] if item["metric"] is None else f"`{item['metric']}` of {item['subject']}"
            lines.append(f"- {what}: {', '.join(item['runs'])}: {item['reason']}")
        lines.append("")
    if comparison["guards"]:
        lines += ["## Guards (`--fail-if-worse`)", ""]
        for guard in comparison["guards"]:
            mark = "✓" if guard["passed"] else "✗"
            unit = f" {guard['unit']}" if guard["unit"] else ""
            judged = f"{guard['judged']} comparison" + ("s" if guard["judged"] != 1 else "")
            head = (f"- {mark} `{guard['metric']}`: at most {guard['tolerance']:g}{unit} worse than {baseline}"
                    f" ({_BETTER_TEXT[guard['better']]}), {judged}")
            lines.append(head + ("" if guard["passed"] else ": failed"))
            lines += [f"  - {failure_line(failure, baseline)}" for failure in guard["failures"]]
        verdict = "all guards passed" if comparison["passed"] else "a guard failed"
        lines += ["", f"**{verdict}**", ""]
    return "\n".join(lines).rstrip() + "\n"


def _paper_cell(row: Mapping[str, Any], runs: Sequence[Mapping[str, Any]], rpm: int) -> str:
    """The paper's figure for the runs at ``rpm``: one value, or each run's where they differ."""
    figures = {run["label"]: row["paper"][run["label"]] for run in runs
               if run["paper_rpm"] == rpm and row["paper"][run["label"]] is not None}
    distinct = list(dict.fromkeys(map(repr, figures.values())))
    if len(distinct) <= 1:
        return _num(next(iter(figures.values()), None))
    return ", ".join(f"{_num(value)} ({label})" for label, value in figures.items())


def failure_line(failure: Mapping[str, Any], baseline: str) -> str:
    """One line of a failed guard: where, the two values, by how much or why."""
    if failure["subject"] is None:
        return failure["reason"]
    if failure["value"] is None:
        return f"{failure['subject']}: {failure['reason']}"
    return (f"{failure['subject']}: {failure['run']} {_num(failure['value'])} against {baseline}"
            f" {_num(failure['baseline'])}, {failure['reason']}")


# --- plots -----------------------------------------------------------------------------------------


def write_comparison_plots(runs: Sequence[tuple[str, Mapping[str, Any], Mapping[str, Any]]],
                           out_dir: str | Path) -> dict[str, Path]:
    """Overlay the runs' plots: step responses, lift histograms, ζ̂ convergence, timing.

    Parameters
    ----------
    runs : sequence of (str, Mapping, Mapping)
        ``(label, report, columns)`` per run: its label, its report and its per-cycle
        columns (name → numpy array), the baseline first.
    out_dir : str or Path
        Folder for the PNG files, created if missing.

    Returns
    -------
    dict of str to Path
        The files written, by name (``step_response``, ``lift_histograms``,
        ``zeta_convergence``, ``timing``); a plot no run has data for is not written.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from valvebench.report.metrics import group_view

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    views = [(label, report, group_view(columns, 0), columns, f"C{index % 10}")
             for index, (label, report, columns) in enumerate(runs)]
    drawers = (
        ("step_response", lambda: _plot_steps(plt, views)),
        ("lift_histograms", lambda: _plot_histograms(plt, views)),
        ("zeta_convergence", lambda: _plot_zeta(plt, views)),
        ("timing", lambda: _plot_timing(plt, views)),
    )
    written = {}
    for name, draw in drawers:
        figure = draw()
        if figure is None:
            continue
        path = out_dir / f"{name}.png"
        figure.savefig(path, dpi=100)
        plt.close(figure)
        written[name] = path
    return written


def _legend(label: str, report: Mapping[str, Any]) -> str:
    return f"{label}: {report['name']}, seed {report['seed']}"


def _plot_steps(plt: Any, views: Sequence[tuple]) -> Any:
    import numpy as np

    shown = [view for view in views if np.any(np.asarray(view[2]["closed_loop"], dtype=bool))]
    if not shown:
        return None
    figure, (lift_axes, error_axes) = plt.subplots(2, 1, figsize=(12, 7), sharex=True)
    for label, report, view, _, colour in shown:
        lift_axes.plot(view["cycle"], view["lift_mm"], lw=0.8, color=colour, label=_legend(label, report))
        lift_axes.step(view["cycle"], view["ref_mm"], where="post", color=colour, ls="--", lw=0.8, alpha=0.7)
        error_axes.plot(view["cycle"], view["error_mm"], lw=0.8, color=colour, label=label)
    for bound_mm in (-WITHIN_MM, WITHIN_MM):
        error_axes.axhline(bound_mm, color="grey", ls=":", lw=0.8)
    lift_axes.set_ylabel("lift (mm); reference dashed")
    lift_axes.legend(fontsize=8)
    error_axes.set_ylabel("ref − lift (mm)")
    error_axes.set_xlabel("engine cycle")
    figure.suptitle("Step responses, group 0, overlaid (cf. paper Figs. 15–16)")
    figure.tight_layout()
    return figure


def _plot_histograms(plt: Any, views: Sequence[tuple]) -> Any:
    """Open loop (top) and closed loop (bottom) samples of each run, lift and normalised lift integral.

    Each run's samples are those of its own ``lift_histograms.png`` (the worst group of each loop).
    """
    import numpy as np

    from valvebench.report.metrics import sigma3
    from valvebench.report.plots import _histogram_samples

    sides: dict[str, list[tuple[str, str, np.ndarray, np.ndarray, str]]] = {"open": [], "closed": []}
    for label, report, _, columns, colour in views:
        window_cycles = report["scenario"].get("statistics", {}).get("cycles")
        for sample_label, lift_mm, area in _histogram_samples(columns, window_cycles):
            side = "open" if sample_label.startswith("open loop") else "closed"
            sides[side].append((f"{label}: {sample_label}", label, lift_mm, area, colour))
    rows = [(side, samples) for side, samples in sides.items() if samples]
    if not rows:
        return None
    figure, all_axes = plt.subplots(len(rows), 2, figsize=(12, 4.2 * len(rows)), squeeze=False)
    for (side, samples), axes_pair in zip(rows, all_axes):
        for axes, column, unit, scale, x_label in ((axes_pair[0], 2, "mm", 1.0, "peak lift (mm)"),
                                                   (axes_pair[1], 3, "%", 100.0,
                                                    "lift integral over the open period / its mean (–)")):
            data_sets = [(sample[0], sample[column], sample[4]) for sample in samples if len(sample[column])]
            if not data_sets:
                continue
            bins = np.histogram_bin_edges(np.concatenate([data for _, data, _ in data_sets]), bins=30)
            for legend, data, colour in data_sets:
                spread = sigma3(data)
                spread_text = f"3σ = {spread * scale:.2f} {unit}" if spread is not None else "3σ: n < 2"
                axes.hist(data, bins=bins, alpha=0.45, density=True, color=colour,
                          label=f"{legend}\n(n = {len(data)}, {spread_text})")
            axes.legend(fontsize=6)
            axes.set_xlabel(x_label)
            axes.set_ylabel("density")
            axes.set_title(f"{side} loop")
    figure.suptitle("Lift histograms, overlaid (cf. paper Figs. 12–13)", fontsize=10)
    figure.tight_layout()
    return figure


def _plot_zeta(plt: Any, views: Sequence[tuple]) -> Any:
    from valvebench.report.plots import ZETA_PLOT_CYCLES

    shown = [view for view in views if len(view[2]["cycle"])]
    if not shown:
        return None
    figure, all_axes = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    ends = set()
    for axes, key, name in zip(all_axes, ("zeta_o", "zeta_c"), ("ζ_o (opening)", "ζ_c (closing)")):
        for label, report, view, _, colour in shown:
            cycle = view["cycle"][:ZETA_PLOT_CYCLES]
            axes.plot(cycle, view[f"{key}_hat"][:ZETA_PLOT_CYCLES], color=colour, lw=1.0,
                      label=f"{_legend(label, report)}: ζ̂")
            axes.plot(cycle, view[f"{key}_true"][:ZETA_PLOT_CYCLES], color=colour, ls="--", lw=0.7)
            ends.add(report["scenario"]["identification"]["cycles"])
        for end in ends:
            axes.axvline(end - 0.5, color="grey", lw=0.8)
        axes.set_ylabel(f"{name} (–); truth dashed")
        axes.legend(fontsize=7)
    all_axes[-1].set_xlabel("engine cycle (identification ends at the grey line)")
    figure.suptitle("Damping-ratio identification, group 0, overlaid (cf. paper Fig. 14)")
    figure.tight_layout()
    return figure


def _plot_timing(plt: Any, views: Sequence[tuple]) -> Any:
    import numpy as np

    shown = [view for view in views
             if np.isfinite(view[2]["open_deg"]).any() or np.isfinite(view[2]["close_deg"]).any()]
    if not shown:
        return None
    figure, all_axes = plt.subplots(2, 1, figsize=(12, 6), sharex=True)
    for axes, key, name in zip(all_axes, ("open_deg", "close_deg"), ("opening", "closing")):
        for label, report, view, _, colour in shown:
            axes.plot(view["cycle"], view[key], lw=0.8, color=colour, label=_legend(label, report))
        axes.set_ylabel(f"valve {name} (crank °)")
        axes.legend(fontsize=8)
    all_axes[-1].set_xlabel("engine cycle")
    figure.suptitle("Valve timing, group 0, overlaid: opening and closing crank angles as measured")
    figure.tight_layout()
    return figure
