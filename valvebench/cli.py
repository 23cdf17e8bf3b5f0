"""The operator's command line: ``valvebench run``, ``sweep`` and friends.

Exit codes: 0 success, 1 a scenario expectation failed, 2 bad input (a bad
argument or scenario file; nothing was run).
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

import click

from common.scenario import ScenarioError, builtin_names, load_scenario


def _fail_input(message: str) -> None:
    click.echo(f"error: {message}", err=True)
    sys.exit(2)


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="valvebench")
def main() -> None:
    """valvebench: a software-in-the-loop bench for adaptive camless valve control."""


@main.command()
@click.argument("scenario")
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Output folder (default runs/<scenario>-s<seed>).")
@click.option("--seed", type=click.IntRange(min=0), default=None, help="Override the scenario's seed.")
@click.option("--cycles", type=click.IntRange(min=1), default=None, help="Shorten the run to this many cycles per group.")
@click.option("--transport", type=click.Choice(["inproc"]), default="inproc", show_default=True,
              help="inproc: the three cores in this process.")
@click.option("--frame-ticks", type=click.IntRange(1, 25000), default=2500, show_default=True,
              help="Ticks per plant frame in process (results do not depend on it).")
@click.option("--progress/--no-progress", default=True, show_default=True)
def run(scenario: str, out_dir: Path | None, seed: int | None, cycles: int | None, transport: str,
        frame_ticks: int, progress: bool) -> None:
    """Run SCENARIO (a built-in name or a TOML file) and write its report."""
    try:
        sc = load_scenario(scenario).with_overrides(seed=seed, cycles=cycles)
    except ScenarioError as exc:
        _fail_input(str(exc))
    except FileNotFoundError as exc:
        _fail_input(f"{exc}; built-in scenarios: {', '.join(builtin_names())}")
    from valvebench import report as report_mod
    from valvebench.runner import run_inproc, warm_up, software_versions

    t0 = time.perf_counter()
    warm_up()
    startup_s = time.perf_counter() - t0
    out = out_dir or Path("runs") / f"{sc.name}-s{sc.seed}"
    if progress and sys.stderr.isatty():
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeRemainingColumn

        with Progress("[bold]{task.description}", BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                      transient=True) as bar:
            task = bar.add_task(sc.name, total=None)
            result = run_inproc(sc, on_cycle=lambda done, total: bar.update(task, completed=done, total=total),
                                frame_ticks=frame_ticks)
    else:
        result = run_inproc(sc, frame_ticks=frame_ticks)
    run_info = {
        "sim_s": result.sim_s,
        "wall_s": result.wall_s,
        "rtf": result.rtf,
        "startup_s": startup_s,
        "seed": sc.seed,
        "transport": transport,
        "deadline_misses": result.deadline_misses,
        "interlock_trips": result.interlock_trips,
        "rejected_messages": result.rejected,
        "versions": software_versions(),
    }
    rep = report_mod.write_outputs(out, result.cycles, sc, run_info)
    _print_outcome(rep, out)
    sys.exit(0 if rep["passed"] else 1)


def _print_outcome(rep: dict, out: Path) -> None:
    click.echo(f"{rep['name']}: {rep['sim_s']:.1f} s simulated in {rep['wall_s']:.2f} s "
               f"({rep['rtf']:.0f}x real time); report in {out}")
    for e in rep["expectations"]:
        mark = "PASS" if e["passed"] else "FAIL"
        where = f" @ {e['ref_mm']} mm" if e.get("ref_mm") is not None else ""
        bound = " ".join(f"{k} {e[k]}" for k in ("min", "max") if e.get(k) is not None)
        values = ", ".join("None" if v is None else f"{v:.4g}" for v in e["values"])
        click.echo(f"  {mark} {e['metric']}{where} ({bound}): {values}")


@main.command()
@click.option("--rpm", default="1200", show_default=True, help="Engine speed(s): 1200, 1200,5000 or START:STOP:STEP.")
@click.option("--oil-temp", default="40", show_default=True, help="Oil temperature(s) in °C, same forms.")
@click.option("--lag-ms", default="3.0:5.8:0.4", show_default=True, help="Solenoid lag(s) in ms, same forms.")
@click.option("--json", "as_json", is_flag=True, help="Print a JSON list of objects instead of a table.")
def sweep(rpm: str, oil_temp: str, lag_ms: str, as_json: bool) -> None:
    """The actuator's open-loop map, noise off: lift and timings against lag, speed, oil temperature."""
    from valvebench.sweep import parse_range, sweep as run_sweep

    try:
        rpms, temps, lags = parse_range(rpm), parse_range(oil_temp), parse_range(lag_ms)
    except ValueError as exc:
        _fail_input(str(exc))
    for name, values, lo, hi in (("--rpm", rpms, 500, 7000), ("--oil-temp", temps, -30, 150), ("--lag-ms", lags, 0.5, 12)):
        bad = [v for v in values if not (lo <= v <= hi)]
        if bad:
            _fail_input(f"{name} {bad[0]:g} is outside [{lo}, {hi}]")
    rows = run_sweep(rpms, temps, lags)
    if as_json:
        clean = [{k: (None if isinstance(v, float) and not math.isfinite(v) else round(float(v), 6))
                  for k, v in r.items()} for r in rows]
        click.echo(json.dumps(clean, indent=2))
        return
    from rich.console import Console
    from rich.table import Table

    table = Table(title="open-loop map (noise off; times from the solenoid-1 command)")
    heads = [("r/min", "rpm", "{:.0f}"), ("oil °C", "oil_temp_c", "{:.0f}"), ("lag ms", "lag_ms", "{:.2f}"),
             ("lift mm", "lift_mm", "{:.2f}"), ("opens ms", "open_ms", "{:.2f}"), ("peak ms", "peak_ms", "{:.2f}"),
             ("dwell ms", "dwell_ms", "{:.1f}"), ("x_h ms", "close_ms", "{:.2f}"), ("seat ms", "seat_ms", "{:.1f}"),
             ("seat m/s", "seat_speed_m_s", "{:.2f}")]
    for head, _, _ in heads:
        table.add_column(head, justify="right")
    for r in rows:
        table.add_row(*("–" if not math.isfinite(r[k]) else fmt.format(r[k]) for _, k, fmt in heads))
    Console().print(table)


@main.command("scenarios")
def scenarios_cmd() -> None:
    """List the built-in scenarios."""
    for name in builtin_names():
        sc = load_scenario(name)
        click.echo(f"{name:20s} {sc.description.splitlines()[0] if sc.description else ''}")


if __name__ == "__main__":
    main()
