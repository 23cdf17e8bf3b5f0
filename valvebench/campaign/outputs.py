"""A campaign's folder: ``campaign.json`` (replaced atomically), ``summary.md``, ``spread-*.png``.

Each run's ``report.json`` is written under ``runs/`` as the run completes
(`valvebench.campaign.run_report`); these files are the aggregate's.
"""

from __future__ import annotations

import json
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from valvebench.campaign.plan import file_name

FIGURE_NAMES = {
    "zeta_o_cycles_to_90pct": "ζ̂_o cycles to 90 %",
    "zeta_c_cycles_to_90pct": "ζ̂_c cycles to 90 %",
    "zeta_o_final": "ζ̂_o final",
    "zeta_c_final": "ζ̂_c final",
    "deadline_misses": "deadline misses",
    "interlock_trips": "interlock trips",
    "cycles_to_within_0p5mm": "cycles to within 0.5 mm",
    "max_ss_abs_error_mm": "max steady-state error (mm)",
    "mean_mm": "lift mean (mm)",
    "sigma3_mm": "lift 3σ (mm)",
    "area_sigma3_pct": "lift-integral 3σ (%)",
    "valid_fraction": "share measured and controlled",
    "lowest_mean_mm": "lowest group mean (mm)",
    "highest_mean_mm": "highest group mean (mm)",
}
"""How the summary and the plots name each figure of `valvebench.campaign.aggregate`."""

PLOTTED_PANELS = {
    # figure: (panel title, the figure's place on the panel's axis, or None for its subject)
    "cycles_to_within_0p5mm": ("cycles to within 0.5 mm", None),
    "max_ss_abs_error_mm": ("max steady-state error (mm)", None),
    "mean_mm": ("lift mean (mm)", None),
    "sigma3_mm": ("lift 3σ (mm)", None),
    "area_sigma3_pct": ("lift-integral 3σ (%)", None),
    "zeta_o_cycles_to_90pct": ("ζ̂ cycles to 90 %", "ζ̂_o"),
    "zeta_c_cycles_to_90pct": ("ζ̂ cycles to 90 %", "ζ̂_c"),
    "zeta_o_final": ("ζ̂ final", "ζ̂_o"),
    "zeta_c_final": ("ζ̂ final", "ζ̂_c"),
    "lowest_mean_mm": ("group means (mm)", "lowest"),
    "highest_mean_mm": ("group means (mm)", "highest"),
}
"""The figures the spread plots show, grouped into panels (counts and shares are in the summary)."""


def write_outputs(out_dir: Path, summary: Mapping[str, Any], plots: bool = True) -> list[Path]:
    """Write the campaign's files into ``out_dir`` (created); returns the files written."""
    out_dir.mkdir(parents=True, exist_ok=True)
    text = json.dumps(summary, indent=2, sort_keys=True, allow_nan=False, ensure_ascii=False)
    tmp = out_dir / "campaign.json.tmp"
    tmp.write_text(text + "\n", encoding="utf-8")
    tmp.replace(out_dir / "campaign.json")
    (out_dir / "summary.md").write_text(summary_markdown(summary), encoding="utf-8")
    written = [out_dir / "campaign.json", out_dir / "summary.md"]
    if plots:
        written += write_spread_plots(summary, out_dir)
    return written


def number(value: Any) -> str:
    """A figure for the summary: whole numbers as such, others to 3 significant digits; — for None."""
    if value is None:
        return "—"
    if isinstance(value, list):
        return "–".join(number(item) for item in value)
    if float(value).is_integer() and abs(value) < 1e6:
        return str(int(value))
    return format(value, ".3g")


def seeds_text(seeds: list[int]) -> str:
    """``1–20``, ``1–96 step 5`` or a list."""
    if len(seeds) > 2:
        steps = {b - a for a, b in zip(seeds, seeds[1:])}
        if len(steps) == 1:
            step = steps.pop()
            return f"{seeds[0]}–{seeds[-1]}" + (f" step {step}" if step != 1 else "")
    return ", ".join(map(str, seeds))


def headline(summary: Mapping[str, Any]) -> str:
    """One sentence: runs, verdicts, executor and throughput."""
    ex = summary["execution"]
    n_passed = sum(v["runs_passed"] for v in summary["variants"])
    n_incomplete = sum(len(v["incomplete"]) for v in summary["variants"])
    text = (f"{summary['runs']} runs of {len(summary['variants'])} scenario variant"
            f"{'s' if len(summary['variants']) != 1 else ''}: {n_passed} met every expectation")
    if n_incomplete:
        text += f", {n_incomplete} did not complete"
    if summary["interrupted"]:
        text += " (the campaign was interrupted)"
    runs_per_min = f"{ex['runs_per_min']:.1f}" if ex.get("runs_per_min") is not None else "—"
    return (f"{text}. {ex['executor'][0].upper()}{ex['executor'][1:]}: {ex['wall_s']:.1f} s wall"
            f" ({runs_per_min} runs/min, {ex['startup_s']:.1f} s of it to start),"
            f" {ex['sim_s']:.0f} s simulated.")


def console_lines(summary: Mapping[str, Any], out_dir: Path) -> list[str]:
    """What ``valvebench campaign`` prints: the headline, a line a variant, where the summary is."""
    lines = [headline(summary)]
    for variant in summary["variants"]:
        line = f"  {variant['name']}: {variant['runs_passed']}/{variant['runs']} runs met every expectation"
        if variant["failed_seeds"]:
            line += f"; failed seeds {', '.join(map(str, variant['failed_seeds']))}"
        if variant["incomplete"]:
            line += f"; {len(variant['incomplete'])} did not complete"
        lines.append(line)
    return [*lines, f"summary in {out_dir / 'summary.md'}"]


def error_lines(campaign: Any, out_dir: Path, most: int = 5) -> list[str]:
    """Why runs did not complete, ``most`` of them (none when the campaign was interrupted)."""
    if campaign.interrupted:
        return []
    errors = sorted(campaign.errors.items())
    lines = [f"{campaign.entries[run].folder}: {error}" for run, error in errors[:most]]
    if len(errors) > most:
        lines.append(f"… and {len(errors) - most} more runs did not complete (see {out_dir / 'summary.md'})")
    return lines


def summary_markdown(summary: Mapping[str, Any]) -> str:
    """``summary.md``: per variant the spread of every figure beside the paper's, then the pass rates."""
    lines = ["# valvebench campaign", "", headline(summary), ""]
    ex = summary["execution"]
    if ex.get("retried"):
        lines += ["Tasks run again after their worker died: " + ", ".join(
            f"{r['run']} group {r['group']} ({r['attempts']} tries)" for r in ex["retried"]) + ".", ""]
    if ex.get("workers_with_other_versions"):
        lines += ["**Workers with other software versions than this machine's** (their results may differ): "
                  + ", ".join(sorted(ex["workers_with_other_versions"])) + ".", ""]
    lines += ["Per figure over the seeds: the median, the 5th–95th percentiles, the worst (and its seed, to"
              " rerun it with `valvebench run NAME --seed S`), the range; n is the runs that evaluated it.", ""]
    for variant in summary["variants"]:
        lines += _variant_section(variant)
    return "\n".join(lines).rstrip() + "\n"


def _variant_section(variant: Mapping[str, Any]) -> list[str]:
    lines = [f"## {variant['name']}", ""]
    facts = [f"seeds {seeds_text(variant['seeds'])}", f"{variant['runs_passed']} of {variant['runs']} runs met"
             " every expectation"]
    if "rpm" in variant:
        facts.append(f"{variant['rpm']:g} r/min, the paper's figures at {variant['paper_rpm']} r/min")
    lines += ["; ".join(facts) + ".", ""]
    for run in variant["incomplete"]:
        lines += [f"- seed {run['seed']} did not complete: {run['error']}"]
    if variant["incomplete"]:
        lines += [""]
    if variant["figures"]:
        lines += ["| subject | figure | paper | median | 5–95 % | worst (seed) | range | n |",
                  "|---|---|---|---|---|---|---|---|"]
        for f in variant["figures"]:
            if f["better"] is not None:
                worst = (f"not evaluated (s{f['worst_seed']})" if f["worst"] is None and f["worst_seed"] is not None
                         else f"{number(f['worst'])} (s{f['worst_seed']})" if f["worst"] is not None else "—")
            else:
                worst = "—"
            lines.append(f"| {f['subject']} | {FIGURE_NAMES.get(f['metric'], f['metric'])} | {number(f['paper'])} |"
                         f" {number(f['median'])} | {number(f['p5'])}–{number(f['p95'])} | {worst} |"
                         f" {number(f['min'])}–{number(f['max'])} | {f['n_evaluated']}/{f['n']} |")
        lines.append("")
        reasons = [(f, u) for f in variant["figures"] for u in f["unevaluated"]]
        if reasons:
            lines += ["Not evaluated:", "", *(f"- {f['subject']}, {FIGURE_NAMES.get(f['metric'], f['metric'])},"
                                              f" seed {u['seed']}: {u['reason']}" for f, u in reasons), ""]
    if variant["expectations"]:
        lines += ["| expectation | passed | failed seeds |", "|---|---|---|"]
        for e in variant["expectations"]:
            bounds = ", ".join(f"{key} {e[key]:g}" for key in ("min", "max") if e[key] is not None)
            where = f" @ {e['ref_mm']:g} mm" if e["ref_mm"] is not None else ""
            implied = ", implied" if e["implied"] else ""
            failed = ", ".join(map(str, e["failed_seeds"])) or "—"
            lines.append(f"| `{e['metric']}`{where} ({bounds}{implied}) | {e['passed']}/{e['runs']} | {failed} |")
        lines.append("")
    return lines


def write_spread_plots(summary: Mapping[str, Any], out_dir: Path) -> list[Path]:
    """``spread-<variant>.png``: each figure's values over the seeds beside the paper's figure.

    One panel per kind of figure, its subjects (levels, ζ̂_o and ζ̂_c, …) along the axis;
    each seed a dot, the 5–95 % range a bar, the median a black line, the paper's figure
    a red diamond. A variant with nothing to plot has no file.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    for variant in summary["variants"]:
        panels: dict[str, list[tuple[str, Mapping[str, Any]]]] = {}
        for figure in variant["figures"]:
            if figure["metric"] in PLOTTED_PANELS and figure["n_evaluated"]:
                title, place = PLOTTED_PANELS[figure["metric"]]
                label = place or re.sub(r"^level (\S+) mm from cycle (\d+)$", r"\1 mm\n@\2", figure["subject"])
                panels.setdefault(title, []).append((label, figure))
        if not panels:
            continue
        n_cols = 2 if len(panels) > 1 else 1
        n_rows = (len(panels) + n_cols - 1) // n_cols
        fig, axes_grid = plt.subplots(n_rows, n_cols, figsize=(6.0 * n_cols, 3.0 * n_rows), squeeze=False)
        for axes, (title, entries) in zip(axes_grid.flat, panels.items()):
            for x, (label, figure) in enumerate(entries):
                ys = [value for value in figure["values"] if value is not None]
                offsets = [((k * 0.618) % 1.0 - 0.5) * 0.4 for k in range(len(ys))]  # a fixed spread of the dots
                axes.scatter([x + o for o in offsets], ys, s=12, alpha=0.6, color="tab:blue",
                             label="runs" if x == 0 else None)
                axes.plot([x, x], [figure["p5"], figure["p95"]], color="tab:blue", linewidth=6, alpha=0.25,
                          label="5–95 %" if x == 0 else None)
                axes.plot([x - 0.25, x + 0.25], [figure["median"]] * 2, color="black", linewidth=1.5,
                          label="median" if x == 0 else None)
                if figure["paper"] is not None:
                    axes.scatter([x + 0.3], [figure["paper"]], marker="D", color="tab:red", s=30, zorder=3,
                                 label="paper")
            axes.set_xticks(range(len(entries)), [label for label, _ in entries], fontsize=8)
            axes.set_xlim(-0.6, len(entries) - 0.4)
            axes.set_title(title, fontsize=10)
            axes.grid(axis="y", alpha=0.3)
        for axes in list(axes_grid.flat)[len(panels):]:
            axes.set_visible(False)
        legend: dict[str, Any] = {}
        for axes in axes_grid.flat:
            for handle, label in zip(*axes.get_legend_handles_labels()):
                legend.setdefault(label, handle)
        fig.legend(list(legend.values()), list(legend), loc="upper right", fontsize=8)
        fig.suptitle(f"{variant['name']}: {variant['runs']} runs, seeds {seeds_text(variant['seeds'])}", fontsize=11)
        fig.tight_layout(rect=(0, 0, 0.92, 0.97))
        path = out_dir / f"spread-{file_name(variant['name'])}.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        written.append(path)
    return written
