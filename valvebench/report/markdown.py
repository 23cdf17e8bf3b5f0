"""``summary.md``: the report in Markdown, the paper's figures beside the run's, and the
verdict lines the command line prints too."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from valvebench.report.metrics import REF_TOLERANCE_MM, STEADY_STATE_FROM_INDEX, group_subjects, level_subjects
from valvebench.report.paper import paper_figures, paper_max_ss_abs_error_mm

ZETA_ABOVE_TRUTH = (
    "Why ζ̂ settles away from (mostly above) the true ζ: CPU2 fits the control-oriented model, a linear"
    " mass-spring system with one damping ratio driven by a rectangular air pulse, to the measured lift. The plant"
    " is not that model: its air pressure charges and exhausts over 0.15 ms, Coulomb friction opposes every"
    " motion, and on the way down the damper's orifice brakes the valve. The damping ratio that makes the model's"
    " response best match the lift absorbs those effects, so ζ̂ is the model's parameter, not the plant's; CPU1"
    " inverts the same model, which is why it is the right number for the feedforward."
)
"""The summary's note under the ζ̂ table."""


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
    if report["scenario_cycles"] is not None:
        lines += [f"**This run was shortened by `--cycles` to {report['scenario']['cycles']} of the scenario's"
                  f" {report['scenario_cycles']} cycles** (of each group): the description above is the whole"
                  f" scenario's; {len(report['not_checked'])} of its expectations are not checked (see Warnings).",
                  ""]
    lines += _run_table(report, paper)
    lines += _levels_section(report["levels"], paper)
    lines += _groups_section(report["groups"], paper)
    lines += _zeta_section(report, paper)
    lines += _expectations_section(report)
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
    if report["not_checked"]:
        verdict += f"; {len(report['not_checked'])} not checked (run shortened)"
    rows = [
        ("result", verdict),
        ("scenario source", f"`{report['scenario']['source']}`"),
        ("seed", _fmt(report["seed"], "d")),
        ("transport", _fmt(report["transport"])),
        ("control law", _plugin_text(report, "law")),
        ("estimator", _plugin_text(report, "estimator")),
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


def _plugin_text(report: Mapping[str, Any], kind: str) -> str:
    """The law or estimator (``kind``) by the name it was given, and the class that name found when it
    is another spelling."""
    name, target = report.get(kind), report.get(f"{kind}_target")
    if not name:
        return "—"
    return f"`{name}`" + (f" (`{target}`)" if target and target != name else "")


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
    reasons = [report["unevaluated"][f"{key}_cycles_to_90pct"] for key in ("zeta_o", "zeta_c")
               if f"{key}_cycles_to_90pct" in report["unevaluated"]]
    return [*lines, "", *(f"Not evaluated: {reason}." for reason in reasons), *([""] if reasons else []),
            ZETA_ABOVE_TRUTH, ""]


def _expectations_section(report: Mapping[str, Any]) -> list[str]:
    lines = ["## Expectations", ""]
    if not report["expectations"]:
        lines += ["The scenario sets none.", ""]
    marks = {True: "✓", False: "✗"}
    lines += [f"- {line}" for line in expectation_lines(report, marks, code="`")]
    warnings = run_warnings(report)
    if warnings:
        lines += ["", "## Warnings", "", *(f"- {warning}" for warning in warnings)]
    return [*lines, ""]


def expectation_lines(report: Mapping[str, Any], marks: Mapping[bool, str] | None = None,
                      code: str = "") -> list[str]:
    """One line per expectation: verdict, metric, where, bounds, each subject's value or why it has none.

    Parameters
    ----------
    report : Mapping
        As returned by :func:`compute_report`.
    marks : Mapping of bool to str, optional
        The verdict words, ``PASS`` and ``FAIL`` by default.
    code : str
        Put around the metric name (a backtick in Markdown).

    Returns
    -------
    list of str
    """
    marks = marks or {True: "PASS", False: "FAIL"}
    lines = []
    for result in report["expectations"]:
        bounds = ", ".join(f"{key} {result[key]:g}" for key in ("min", "max") if result[key] is not None)
        if result["implied"]:
            bounds += ", implied: every cycle of every level and group measured and controlled"
        where = f" @ {result['ref_mm']:g} mm" if result["ref_mm"] is not None else ""
        found = []
        for subject, value, reason in zip(result["subjects"], result["values"], result["reasons"]):
            shown = f"not evaluated ({reason})" if value is None else format(value, ".4g")
            found.append(shown if subject == "run" else f"{subject}: {shown}")
        if not result["subjects"]:
            found = result["reasons"] or ["nothing to apply it to"]
        lines.append(f"{marks[result['passed']]} {code}{result['metric']}{code}{where} ({bounds}): {'; '.join(found)}")
    return lines


def run_warnings(report: Mapping[str, Any]) -> list[str]:
    """What a reader of the verdict must know: faults counted, cycles not measured, checks left out."""
    warnings = []
    counted = (("deadline_misses", "deadline misses (a schedule or command came after its first edge)"),
               ("interlock_trips", "interlock trips (the plant forced solenoid 1 off: it was on too long)"),
               ("rejected_messages", "commands rejected by CPU2 or the plant"),
               ("law_errors", "events the control law failed (it raised, or its command could not be sent):"
                              " CPU1 sent its last good command again, or the open-loop one"),
               ("estimator_errors", "events the estimator failed (it raised, or gave a ζ̂ that could not be"
                                    " taken): CPU2 kept ζ̂ as it was"))
    for key, text in counted:
        if report.get(key):
            warnings.append(f"{report[key]} {text}")
    for subject, entry in (*level_subjects(report), *group_subjects(report)):
        if entry["n_invalid_cycles"]:
            warnings.append(f"{subject}: {entry['n_invalid_cycles']} of {entry['n_cycles']} cycles not measured"
                            " (the valve did not open, or the event was incomplete)")
        if entry.get("n_open_loop_cycles"):
            warnings.append(f"{subject}: {entry['n_open_loop_cycles']} of {entry['n_cycles']} cycles not in closed"
                            " loop (ζ̂ not converged, or CPU1 fell back to open loop)")
    if report["not_checked"]:
        names = ", ".join(f"{item['metric']}" + (f" @ {item['ref_mm']:g} mm" if item.get("ref_mm") is not None
                                                  else "") for item in report["not_checked"])
        warnings.append(f"--cycles shortened the run to {report['scenario']['cycles']} cycles (the scenario has"
                        f" {report['scenario_cycles']}): {len(report['not_checked'])} of its expectations are"
                        f" not checked, their levels lie past the end: {names}")
    return warnings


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
