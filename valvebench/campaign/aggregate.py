"""A campaign's aggregate: per figure its spread over the seeds, and the expectations' pass rates.

Pure functions of the runs' reports (`valvebench.report.compute_report`), in seed order:
the same reports give the same aggregate, whatever ran them and in what order.

A run's figures are those ``valvebench compare`` sets side by side (`valvebench.comparison`:
the same subjects, the same paper's figure beside each, the same sense of better), on the
subjects that stand for the whole run: the run itself, each reference level, and the
worst of the statistics groups (each group's own figures are in the run's report). Two
more for a statistics run: the lowest and the highest group mean, beside the paper's
range of open-loop means where its open-loop figures apply. ``rtf`` is left out: it is
the wall clock's, not the run's.

A figure's spread: every run's value (in seed order), the number of runs, how many could
evaluate it, the median, the 5th and 95th percentiles (linear interpolation between the
sorted values, numpy's default), the minimum and maximum, and for a figure with a better
side the worst value and the seed that gave it (the first, if several did). A run that
could not evaluate a figure is its worst: ``worst`` is then None, ``worst_seed`` that
run's seed, and ``unevaluated`` says why.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from valvebench.comparison import CLOSER, HIGHER, LOWER, METRICS, SUBJECT_METRICS, paper_value, report_subjects
from valvebench.report import json_clean, paper_figures

CAMPAIGN_VERSION = 1
"""Version of the ``campaign.json`` layout; raised when a field changes meaning or is removed."""

SUBJECT_KINDS = ("run", "level", "worst")
"""The kinds of subject a campaign aggregates (`valvebench.comparison.report_subjects`)."""

WALL_CLOCK_METRICS = ("rtf",)
"""Report metrics that depend on the machine, not on the run: not part of the aggregate."""

MEAN_RANGE = {"lowest_mean_mm": 0, "highest_mean_mm": 1}
"""The worst group's extra figures: the ends of the range of the group means."""

PERCENTILES = (5.0, 50.0, 95.0)


def run_figures(report: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The figures of one report: ``{subject, metric, value, reason, paper, better, ref_mm}``, in a fixed order."""
    paper = paper_figures(report["scenario"]["rpm"])
    out = []
    for subject, (kind, entry) in report_subjects(report).items():
        if kind not in SUBJECT_KINDS:
            continue
        ref_mm = entry.get("ref_mm") if kind != "run" else None
        for metric in SUBJECT_METRICS[kind]:
            if metric in WALL_CLOCK_METRICS:
                continue
            value = entry.get(metric)
            out.append(_figure(subject, metric, value, entry.get("unevaluated", {}).get(metric),
                               paper_value(kind, entry, metric, paper), METRICS[metric].better, ref_mm))
        if kind == "worst":
            means = entry["mean_range_mm"]
            # the paper's open-loop range of means stands beside them where its open-loop figures do
            applies = entry["closed_loop"] is False and paper_value(kind, entry, "sigma3_mm", paper) is not None
            for metric, end in MEAN_RANGE.items():
                out.append(_figure(subject, metric, None if means is None else means[end],
                                   "a group's mean was not evaluated", paper["open_loop_mean_mm"][end] if applies
                                   else None, None, None))
    return out


def _figure(subject: str, metric: str, value: Any, reason: str | None, paper: Any, better: str | None,
            ref_mm: float | None) -> dict[str, Any]:
    return {"subject": subject, "metric": metric, "value": value,
            "reason": None if value is not None else (reason or "not evaluated"), "paper": paper,
            "better": better, "ref_mm": ref_mm}


def spread(seeds: Sequence[int], values: Sequence[float | None], reasons: Sequence[str | None],
           better: str | None = None, ref_mm: float | None = None) -> dict[str, Any]:
    """The spread of one figure over the runs of ``seeds`` (see the module's docstring).

    ``better`` is ``LOWER``, ``HIGHER`` or ``CLOSER`` (to ``ref_mm``) as in
    `valvebench.comparison.METRICS`, or None: no worst.
    """
    evaluated = [(seed, value) for seed, value in zip(seeds, values) if value is not None]
    unevaluated = [{"seed": seed, "reason": reason} for seed, value, reason in zip(seeds, values, reasons)
                   if value is None]
    data = np.array([value for _, value in evaluated], dtype=float)
    out: dict[str, Any] = {"n": len(seeds), "n_evaluated": len(evaluated), "median": None, "p5": None, "p95": None,
                           "min": None, "max": None, "worst": None, "worst_seed": None, "values": list(values),
                           "unevaluated": unevaluated}
    if len(data):
        p5, median, p95 = np.percentile(data, PERCENTILES)
        out.update(median=median, p5=p5, p95=p95, min=data.min(), max=data.max())
    badness = {LOWER: data, HIGHER: -data, CLOSER: np.abs(data - ref_mm) if ref_mm is not None else None}.get(better)
    if badness is None:
        return out
    if unevaluated:
        out["worst_seed"] = unevaluated[0]["seed"]
    elif len(data):
        at = int(np.argmax(badness))  # the first seed of the worst value
        out.update(worst=data[at], worst_seed=evaluated[at][0])
    return out


def aggregate_variant(seeds: Sequence[int], reports: Sequence[Mapping[str, Any] | None],
                      errors: Sequence[str | None]) -> dict[str, Any]:
    """The aggregate of one variant's runs, in seed order (a report None: the run did not complete)."""
    complete = [(seed, report) for seed, report in zip(seeds, reports) if report is not None]
    out: dict[str, Any] = {
        "seeds": list(seeds),
        "runs": len(seeds),
        "runs_complete": len(complete),
        "runs_passed": sum(bool(report["passed"]) for _, report in complete),
        "failed_seeds": [seed for seed, report in complete if not report["passed"]],
        "incomplete": [{"seed": seed, "error": error} for seed, report, error in zip(seeds, reports, errors)
                       if report is None],
        "figures": [],
        "expectations": [],
    }
    if not complete:
        return out
    first = complete[0][1]
    out["rpm"] = first["scenario"]["rpm"]
    out["paper_rpm"] = paper_figures(first["scenario"]["rpm"])["rpm"]
    position = {seed: index for index, seed in enumerate(seeds)}
    by_key: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for seed, report in complete:
        for figure in run_figures(report):
            by_key.setdefault((figure["subject"], figure["metric"]), []).append({"seed": seed, **figure})
    for (subject, metric), rows in by_key.items():
        # a figure some runs lack (a level a run did not reach) is not evaluated in those runs
        present = {row["seed"] for row in rows}
        rows += [{"seed": seed, "value": None, "reason": "not in this run's report"}
                 for seed, _ in complete if seed not in present]
        rows.sort(key=lambda row: position[row["seed"]])
        head = rows[0] if rows[0]["seed"] in present else next(row for row in rows if row["seed"] in present)
        out["figures"].append({
            "subject": subject, "metric": metric, "paper": head["paper"], "better": head["better"],
            **spread([r["seed"] for r in rows], [r["value"] for r in rows], [r["reason"] for r in rows],
                     head["better"], head["ref_mm"]),
        })
    for index, expectation in enumerate(first["expectations"]):
        results = [(seed, report["expectations"][index]) for seed, report in complete
                   if index < len(report["expectations"])]
        out["expectations"].append({
            **{key: expectation[key] for key in ("metric", "ref_mm", "min", "max", "implied")},
            "runs": len(results),
            "passed": sum(result["passed"] for _, result in results),
            "failed_seeds": [seed for seed, result in results if not result["passed"]],
        })
    return out


def aggregate(variants: Sequence[tuple[str, Sequence[int], Sequence[Mapping[str, Any] | None],
                                       Sequence[str | None], Mapping[str, Any]]]) -> list[dict[str, Any]]:
    """Aggregate every variant: ``(name, seeds, reports, errors, options)`` each, in campaign order."""
    return json_clean([{"name": name, "options": dict(options), **aggregate_variant(seeds, reports, errors)}
                       for name, seeds, reports, errors, options in variants])
