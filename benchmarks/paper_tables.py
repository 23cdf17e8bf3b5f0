"""Run every built-in scenario as a campaign and print its figures beside the paper's.

    python benchmarks/paper_tables.py [SCENARIO ...] [--seeds 1:20] [--out runs/paper]
                                      [--workers N | --dask-local N | --scheduler tcp://HOST:8786]

Without ``--seeds`` each scenario runs at its own seed (one run each) and a cell is that
run's figure; with seeds, a cell is the median over the seeds, and in brackets the 5th–95th
percentiles and the worst seed's figure. The paper's figures are those of ``valvebench/report/paper_figures.toml``. The
Markdown it prints is what README.md quotes; the campaign's folder (``campaign.json``,
``summary.md``, spread plots, each run's ``report.json``) is ``--out``.

Seed s of a statistics scenario runs its groups at seeds s, s + 1, …: for seeds whose groups
do not overlap, step them by the number of groups (``--seeds 1:96:5``).
"""

from __future__ import annotations

import argparse
import statistics
import sys
from collections.abc import Callable
from typing import Any

from common.scenario import builtin_names, load_scenario
from valvebench.campaign import DaskExecutor, LocalPool, parse_seeds, plan, run_campaign, write_campaign
from valvebench.campaign.outputs import headline, number
from valvebench.comparison import WORST_GROUP

Pick = tuple[str, Callable[[str], bool]]
"""A figure: its metric and which subject (``run``, ``groups``, ``level 9.3 mm from cycle 60``)."""


def level(ref_mm: float) -> Callable[[str], bool]:
    return lambda subject: subject.startswith(f"level {ref_mm:g} mm ")


def anywhere(subject: str) -> bool:
    return True


def worst_group(subject: str) -> bool:
    return subject == WORST_GROUP


def figure(variant: dict[str, Any], pick: Pick) -> dict[str, Any]:
    metric, subject = pick
    return next(f for f in variant["figures"] if f["metric"] == metric and subject(f["subject"]))


def cell(f: dict[str, Any], digits: int) -> str:
    """A figure's median, with its 5–95 % range and its worst when there are several seeds."""
    def fmt(value: Any) -> str:
        return "—" if value is None else number(value) if digits == 0 else f"{value:.{digits}f}"

    if f["n"] == 1:
        text = fmt(f["median"])
    else:
        worst = f", worst {fmt(f['worst'])}" if f["worst"] is not None else ""
        text = f"{fmt(f['median'])} [{fmt(f['p5'])}–{fmt(f['p95'])}{worst}]"
    if f["n_evaluated"] < f["n"]:
        text += f" ({f['n'] - f['n_evaluated']} of {f['n']} runs not evaluated)"
    return text


def row(label: str, variants: list[dict[str, Any]], picks: list[Pick], digits: int = 2, unit: str = "",
        joiner: str = " / ") -> str:
    """``| label | bench | paper | …`` for each variant: the picked figures joined, and the paper's."""
    cells = []
    for variant in variants:
        figures = [figure(variant, pick) for pick in picks]
        cells.append(joiner.join(cell(f, digits) for f in figures) + unit)
        papers = [f["paper"] for f in figures]
        cells.append(joiner.join(number(p) for p in papers) if any(p is not None for p in papers) else "")
    return f"| {label} | " + " | ".join(cells) + " |"


def table(title: str, variants: list[dict[str, Any]], rows: list[tuple]) -> list[str]:
    head = " | ".join(f"{v['rpm']:g} r/min: bench | paper" for v in variants)
    return [title, "", f"| | {head} |", "|---" * (1 + 2 * len(variants)) + "|",
            *(row(label, variants, *spec) for label, *spec in rows), ""]


def steps_table(by_name: dict[str, dict[str, Any]]) -> list[str]:
    variants = [by_name[name] for name in ("paper-steps-1200", "paper-steps-5000") if name in by_name]
    if not variants:
        return []
    return table("**Reference steps** (`paper-steps-*`; steady state from the 10th cycle of a level)", variants, [
        ("cycles to within 0.5 mm of a new reference (6, 10, 7, 9 mm)",
         [("cycles_to_within_0p5mm", level(r)) for r in (6, 10, 7, 9)], 0, "", ", "),
        ("max steady-state error at 10 / 9.3 / 9 mm (mm)", [("max_ss_abs_error_mm", level(r)) for r in (10, 9.3, 9)]),
        ("max steady-state error at 6 / 7 mm (mm)", [("max_ss_abs_error_mm", level(r)) for r in (6, 7)]),
        ("lift 3σ at 9 mm (steps run, mm)", [("sigma3_mm", level(9))]),
        ("ζ̂_o, ζ̂_c cycles to 90 % of converged",
         [("zeta_o_cycles_to_90pct", anywhere), ("zeta_c_cycles_to_90pct", anywhere)], 0, "", ", "),
        ("ζ̂_o, ζ̂_c converged", [("zeta_o_final", anywhere), ("zeta_c_final", anywhere)], 2, "", ", "),
    ])


def statistics_table(by_name: dict[str, dict[str, Any]]) -> list[str]:
    lines = []
    for loop in ("ol", "cl"):
        variants = [by_name[f"paper-{loop}-{rpm}"] for rpm in (1200, 5000) if f"paper-{loop}-{rpm}" in by_name]
        if variants:
            lines += table(f"**Lift statistics, {'open' if loop == 'ol' else 'closed'} loop at 9 mm, five groups**"
                           f" (`paper-{loop}-*`)", variants, [
                               ("lowest – highest group mean (mm)",
                                [("lowest_mean_mm", anywhere), ("highest_mean_mm", anywhere)], 2, "", " – "),
                               ("worst group's lift 3σ (mm)", [("sigma3_mm", worst_group)]),
                               ("worst group's lift-integral 3σ (%)", [("area_sigma3_pct", worst_group)], 1),
                           ])
    if "paper-ol-3mm" in by_name:
        lines += table("**Open loop at 3.4 ms lag** (`paper-ol-3mm`)", [by_name["paper-ol-3mm"]], [
            ("lowest – highest group mean (mm)", [("lowest_mean_mm", anywhere), ("highest_mean_mm", anywhere)], 2, "",
             " – "),
            ("worst group's lift 3σ (mm)", [("sigma3_mm", worst_group)]),
        ])
    return lines


def oil_lines(by_name: dict[str, dict[str, Any]]) -> list[str]:
    lines = []
    for name in ("warmup", "oil-ramp"):
        if name in by_name:
            levels = [f for f in by_name[name]["figures"] if f["metric"] == "max_ss_abs_error_mm"]
            lines.append(f"- {name}: max steady-state error " + "; ".join(
                f"{f['subject'].split(' from ')[0].removeprefix('level ')}: {cell(f, 2)} mm" for f in levels))
    if "oil-ramp-open" in by_name:
        lines.append(f"- oil-ramp-open: lift mean over its statistics window"
                     f" {cell(figure(by_name['oil-ramp-open'], ('lowest_mean_mm', anywhere)), 2)} mm")
    return [*lines, ""] if lines else []


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("scenarios", nargs="*", default=builtin_names(), help="Default: every built-in scenario.")
    parser.add_argument("--seeds", default=None, help="As for valvebench campaign (default: each scenario's own).")
    parser.add_argument("--out", default="runs/paper")
    where = parser.add_mutually_exclusive_group()
    where.add_argument("--workers", type=int, default=None, help="Local worker processes (default: one per core).")
    where.add_argument("--dask-local", type=int, default=None, help="A Dask LocalCluster of this many workers.")
    where.add_argument("--scheduler", default=None, help="A Dask scheduler's address, tcp://HOST:8786.")
    args = parser.parse_args()
    try:
        entries = plan([load_scenario(name) for name in args.scenarios],
                       parse_seeds(args.seeds) if args.seeds is not None else None)
    except ValueError as exc:
        parser.error(str(exc))
    executor = (DaskExecutor(args.scheduler, args.dask_local) if args.scheduler or args.dask_local
                else LocalPool(args.workers))
    campaign = run_campaign(entries, executor, out_dir=args.out)
    summary = write_campaign(args.out, campaign)
    by_name = {v["name"]: v for v in summary["variants"]}
    print(headline(summary), "\n")
    print("| scenario | runs passed | simulated s (a run) | RTF (median of the runs) |")
    print("|---|---|---|---|")
    for v in summary["variants"]:
        reports = [r for run, r in campaign.reports.items() if campaign.entries[run].variant == v["name"]]
        sim_s = f"{reports[0]['sim_s']:.0f}" if reports else "—"
        rtf = f"{statistics.median(r['rtf'] for r in reports):.0f}" if reports else "—"
        print(f"| {v['name']} | {v['runs_passed']}/{v['runs']} | {sim_s} | {rtf} |")
    print()
    print("\n".join(steps_table(by_name) + statistics_table(by_name) + oil_lines(by_name)))
    return 0 if summary["passed"] else 1


if __name__ == "__main__":
    sys.exit(main())
