"""The operator's command line: ``valvebench run``, ``sweep`` and friends.

Exit codes: 0 success, 1 a scenario expectation failed, 2 bad input (a bad
argument, scenario file, endpoint or output folder; nothing was run), 3 the
bench or a service is not running, could not be reached or died during a run,
or an output could not be written (a partial report and whatever could be
written are kept).
"""

from __future__ import annotations

import json
import math
import re
import sys
import time
from pathlib import Path

import click

from common.scenario import ScenarioError, builtin_names, load_scenario
from common.timebase import frame_rule
from common.topics import CONTROL_PATH, PLACEMENTS


def _scenario_argument(sc) -> str:
    """How a child service names the scenario: the built-in's name, or the file's absolute path."""
    if sc.source.startswith("<builtin:"):
        return sc.source[len("<builtin:"):-1]
    return str(Path(sc.source).resolve())


def _fail_input(message: str) -> None:
    click.echo(f"error: {message}", err=True)
    sys.exit(2)


def _fail_bench(message: str) -> None:
    """The bench or a service is not running or could not be reached: exit 3."""
    click.echo(f"error: {message}", err=True)
    sys.exit(3)


def _endpoints(listen: bool = False):
    """A click callback that refuses a malformed Zenoh endpoint (usage error, exit 2)."""
    from common.zenoh_conf import check_endpoint

    def check(ctx, param, value):  # noqa: ARG001
        try:
            for endpoint in (value if isinstance(value, tuple) else (value,) if value else ()):
                check_endpoint(endpoint, listen=listen)
        except ValueError as exc:
            raise click.BadParameter(str(exc)) from None
        return value

    return check


RECORDING_MIN_FREE_BYTES = 1 << 20
"""A recording is not started on a disk with less free: it could not hold a second of it
(a compact one takes about 0.2 MB each, a full-rate one 4 MB), and Rerun 0.41 can hang opening
a file it cannot write from the start."""


def _room_for_a_recording(folder: Path) -> None:
    """Exit 2 if the disk under ``folder`` is (nearly) full: nothing to record on."""
    import shutil

    free = shutil.disk_usage(folder).free
    if free < RECORDING_MIN_FREE_BYTES:
        _fail_input(f"--out {folder}: only {free // 1024} kB free on its disk, too little for a recording "
                    "(about 0.2 MB per simulated second); free some space or add --no-rrd")


def _check_log_folder(log_path: Path | None) -> None:
    """Exit 2 if ``--log`` names a file in a folder that does not exist or cannot be written in (before
    anything is made)."""
    if log_path is None:
        return
    folder = log_path.resolve().parent
    if not folder.is_dir():
        _fail_input(f"--log {log_path}: folder {log_path.parent} does not exist")
    _write_test(folder, f"--log {log_path}")


def _writable_folder(folder: Path) -> None:
    """Exit 2 unless ``folder`` is (or can be made) a folder this process can write in."""
    if folder.exists() and not folder.is_dir():
        _fail_input(f"--out {folder}: is a file, not a folder")
    _write_test(folder, f"--out {folder}", make=True)


def _write_test(folder: Path, option: str, make: bool = False) -> None:
    """Exit 2, saying so for ``option``, unless a file can be made (and is removed) in ``folder`` (made first,
    with its parents, if ``make``)."""
    import tempfile

    try:
        if make:
            folder.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".valvebench-write-test-"):
            pass
    except OSError as exc:
        _fail_input(f"{option}: cannot write there ({exc.strerror or exc})")


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="valvebench")
def main() -> None:
    """valvebench: a software-in-the-loop bench for adaptive camless valve control."""
    from common.service_cli import dump_stacks_on_sigusr1

    dump_stacks_on_sigusr1()


@main.command()
@click.argument("scenario")
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Output folder (default runs/<scenario>-s<seed>).")
@click.option("--seed", type=click.IntRange(min=0), default=None, help="Override the scenario's seed.")
@click.option("--cycles", type=click.IntRange(min=1), default=None, help="Shorten the run to this many cycles per group.")
@click.option("--transport", type=click.Choice(["inproc", "zenoh"]), default="inproc", show_default=True,
              help="inproc: the three cores in this process; zenoh: three service processes in lockstep.")
@click.option("--frame-ticks", type=click.IntRange(1, 2500), default=None,
              help="Ticks per plant frame (default 2500, 100 ms; over Zenoh the scenario's frame_ticks if it "
                   "sets one; results do not depend on it).")
@click.option("--router", default=None, callback=_endpoints(),
              help="With --transport zenoh: join this router instead of peer-to-peer.")
@click.option("--connect-timeout", "connect_timeout_s", type=click.FloatRange(min=0.1, max=86400.0), default=None,
              help="With --router: give up (exit 3) if it does not answer within this many seconds [default: 10].")
@click.option("--rrd/--no-rrd", "record", default=True, show_default=True,
              help="Write recording.rrd in process: lift, solenoid and crank traces at every 40 µs "
                   "sample, coil currents and supply pressure as 2 ms min/max envelopes.")
@click.option("--rrd-full-rate", is_flag=True, help="recording.rrd keeps every 40 µs sample of every trace "
              "(about 4 MB per simulated second).")
@click.option("--log", "log_path", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Also write every message that crossed the bus to this MCAP file, for `valvebench replay` "
                   "(docs/replay.md).")
@click.option("--law", default=None,
              help="CPU1's control law instead of the scenario's [control] law: a built-in or a name registered in "
                   "the entry-point group valvebench.laws (`valvebench laws` lists them), or package.module:Class "
                   "(docs/laws.md).")
@click.option("--estimator", default=None,
              help="CPU2's estimator of zeta instead of the scenario's [identification] estimator: a built-in or a "
                   "name registered in the entry-point group valvebench.estimators (`valvebench estimators` lists "
                   "them), or package.module:Class (docs/estimators.md).")
@click.option("--plots/--no-plots", default=True, show_default=True,
              help="Draw the paper-style plots (PNG); without them the main job ends about 0.7 s sooner.")
@click.option("--progress/--no-progress", default=True, show_default=True)
def run(scenario: str, out_dir: Path | None, seed: int | None, cycles: int | None, transport: str,
        frame_ticks: int | None, router: str | None, connect_timeout_s: float | None, record: bool,
        rrd_full_rate: bool, log_path: Path | None, law: str | None, estimator: str | None, plots: bool,
        progress: bool) -> None:
    """Run SCENARIO (a built-in name or a TOML file) and write its report."""
    import signal as signal_mod

    _interrupt_on_signals()  # at any stage: the recording is closed, the last checkpoint stays
    plotter = None
    if plots:  # a copy of this process imports matplotlib while the run goes on (0.4 s less after it), and with
        # Zenoh, after which this process may not fork, it is what draws the plots at all
        from common.processes import fork_ready
        from valvebench.report.files import preload_plots

        plotter = fork_ready(preload_plots)  # before the recorder: it holds no end of the recorder's pipe
    tracer = None
    if transport == "inproc" and record:  # its process loads Rerun while the scenario and kernels load
        from valvebench.tracer_process import TracerProcess

        tracer = TracerProcess()  # opened below; a run refused before that leaves no file
    if transport == "zenoh":  # it loads the services while this process loads the scenario and the report
        from valvebench.service_processes import start_fork_server

        start_fork_server()
    try:
        original = load_scenario(scenario)
        sc = original.with_overrides(seed=seed, cycles=cycles, law=law, estimator=estimator)
    except ScenarioError as exc:
        _fail_input(str(exc))
    except FileNotFoundError as exc:
        _fail_input(f"{exc}; built-in scenarios: {', '.join(builtin_names())}")
    _check_plugins(sc, law, estimator)
    if transport == "inproc" and router is not None:
        _fail_input("--router joins a Zenoh router: it needs --transport zenoh")
    if router is None and connect_timeout_s is not None:
        _fail_input("--connect-timeout is how long to wait for --router: give a router")
    from common.zenoh_conf import CONNECT_TIMEOUT_S
    from valvebench import report as report_mod
    from valvebench.runner import INPROC_FRAME_TICKS, run_inproc, software_versions, warm_up

    out = out_dir or Path("runs") / f"{sc.name}-s{sc.seed}"
    _check_log_folder(log_path)  # before the output folder is made
    _writable_folder(out)  # before anything runs, not after
    if transport == "inproc" and record:
        _room_for_a_recording(out)
    # the frames the run's plant publishes: over Zenoh the scenario's if it sets them (the services read it too)
    frame_ticks = frame_ticks or (sc.frame_ticks if transport == "zenoh" else None) or INPROC_FRAME_TICKS
    message_log = None if log_path is None else _open_message_log(
        log_path, sc, {"transport": transport, "frame_ticks": frame_ticks})
    if tracer is not None:
        from valvebench.rerun_adapter import RerunSinks

        tracer.open(sc.name, RerunSinks(rrd_path=out / "recording.rrd", rrd_full_rate=rrd_full_rate))
    t0 = time.perf_counter()
    if transport == "inproc":
        warm_up()
    startup_s = time.perf_counter() - t0

    def partial_info(sim_s: float, cycles_done: int, error: str | None = None) -> dict:
        return {"sim_s": sim_s, "wall_s": time.perf_counter() - t0, "rtf": None, "seed": sc.seed,
                "transport": transport, "partial": True, "cycles_done": cycles_done, "error": error,
                "versions": software_versions()}

    checkpoint_failed: list[OSError] = []

    def checkpoint(columns, sim_s: float) -> None:
        """A report of what is done so far, replaced atomically: a killed run leaves it."""
        try:
            report_mod.write_report_json(out, columns, sc, partial_info(sim_s, int(len(columns["cycle"]))))
        except OSError as exc:  # the run goes on; the outputs at its end say what could be written
            if not checkpoint_failed:
                click.echo(f"warning: could not write the checkpoint report.json in {out} "
                           f"({exc.strerror or exc}); the run goes on", err=True)
            checkpoint_failed.append(exc)

    from valvebench.rerun_adapter import NULL_TRACER

    def execute(on_cycle=None):
        if transport == "inproc":
            from valvebench.rerun_adapter import FanOut

            tracers = [t for t in (tracer, message_log) if t is not None]
            return run_inproc(sc, on_cycle=on_cycle, frame_ticks=frame_ticks, checkpoint=checkpoint,
                              tracer=FanOut(*tracers) if tracers else NULL_TRACER)
        from valvebench.zenoh_run import BenchFailure, run_zenoh

        source = _scenario_argument(sc)
        try:
            return run_zenoh(sc, ["--scenario", source], frame_ticks=frame_ticks, router=router,
                             log_dir=str(out), on_cycle=on_cycle, checkpoint=checkpoint,
                             connect_timeout_s=connect_timeout_s or CONNECT_TIMEOUT_S, tracer=message_log)
        except BenchFailure as exc:
            n = exc.cycles_done
            failures = {}
            if n:
                _, failures = _write_outputs(report_mod, out, exc.columns, sc, partial_info(exc.sim_s, n, str(exc)),
                                             plotter, plots)
            click.echo(f"error: {exc}; " + (f"partial report of {n} cycles in {out}" if n else "no cycle was run"),
                       err=True)
            _echo_failures(failures, out)
            sys.exit(3)

    try:
        result = _with_progress(sc.name, execute) if progress else execute(None)
    except KeyboardInterrupt:
        signal_mod.signal(signal_mod.SIGINT, signal_mod.SIG_IGN)  # the recording is closed whatever comes
        signal_mod.signal(signal_mod.SIGTERM, signal_mod.SIG_IGN)
        recording_failure = {**_close_recording(tracer), **_close_message_log(message_log)}
        kept = [name for name in ("report.json", "recording.rrd") if (out / name).exists()]
        kept += [str(log_path)] if message_log is not None else []
        click.echo("interrupted; " + (f"{' and '.join(kept)} (what was done so far) in {out}" if kept
                                      else "no report was written yet"), err=True)
        _echo_failures(recording_failure, out)
        sys.exit(130)
    except BaseException:
        _close_recording(tracer)
        _close_message_log(message_log)
        raise
    run_info = {
        **result.run_info(),
        "startup_s": startup_s,
        "seed": sc.seed,
        "transport": transport,
        "versions": software_versions(),
        **_shortening(original, sc),
    }
    # the report before the recording is finished: a recording that cannot be written loses only itself
    rep, failures = _write_outputs(report_mod, out, result.cycles, sc, run_info, plotter, plots)
    failures.update(_close_recording(tracer))
    failures.update(_close_message_log(message_log))
    _print_outcome(rep, out, "report.json" not in failures)
    if message_log is not None and str(log_path) not in failures:
        click.echo(f"  message log: {log_path} ({message_log.messages} messages, "
                   f"{log_path.stat().st_size / 1e6:.1f} MB)")
    _echo_failures(failures, out)
    sys.exit(3 if failures else 0 if rep["passed"] else 1)


def _interrupt_on_signals() -> None:
    """SIGINT and SIGTERM raise KeyboardInterrupt, so a batch command ends the same way on both.
    SIGINT explicitly too: started with it ignored (a background job of a script), Python would not
    turn it into KeyboardInterrupt, and Ctrl-C or `kill -INT` would not stop the command."""
    import signal

    def interrupt(signum, frame) -> None:  # noqa: ARG001
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, interrupt)
    signal.signal(signal.SIGINT, interrupt)


def _check_plugins(sc, law: str | None = None, estimator: str | None = None) -> None:
    """Load and build the scenario's control law and estimator once, before anything runs: one that
    cannot be used is bad input (exit 2), named by where it was given (``law``, ``estimator``: the
    command line's options, None where the scenario named it)."""
    from common.params import ActuatorParams
    from common.plugins import PluginError
    from services.cpu1_event.configure import cpu1_from_scenario
    from services.cpu2_fast.configure import cpu2_from_scenario

    for build, option, key in ((cpu1_from_scenario, "--law" if law is not None else None, "[control] law"),
                               (cpu2_from_scenario, "--estimator" if estimator is not None else None,
                                "[identification] estimator")):
        try:
            build(sc, ActuatorParams().nominal())
        except PluginError as exc:
            _fail_input(f"{option or f'{sc.source}: {key}'}: {exc}")


def _write_outputs(report_mod, out: Path, cycles, sc, run_info, plotter=None, plots: bool = True
                   ) -> tuple[dict, dict[str, str]]:
    """Write the run's outputs; the report and the files that could not be written, with why."""
    try:
        return report_mod.write_outputs(out, cycles, sc, run_info, plotter, plots), {}
    except report_mod.OutputsNotWritten as exc:
        return exc.report, exc.failures


def _close_recording(tracer) -> dict[str, str]:
    """Finish the recording (if any); {"recording.rrd": why} if it could not be written to the end."""
    if tracer is None:
        return {}
    from valvebench.tracer_process import RecordingIncomplete

    try:
        tracer.close()
    except RecordingIncomplete as exc:
        return {"recording.rrd": f"incomplete: {exc}"}
    except (RuntimeError, OSError) as exc:
        return {"recording.rrd": f"written only in part (the recorder: {exc}; its own message above says why); "
                                 "Rerun reads it up to where it stops"}
    return {}


def _open_message_log(path: Path, sc, options: dict):
    """The `McapTracer` writing ``path`` for a run of ``sc``, or exit 2 if it cannot be created."""
    from valvebench.message_log import McapTracer

    if path.is_dir():
        _fail_input(f"--log {path}: is a folder; give a file name (run.mcap)")
    try:
        return McapTracer(path, {"scenario": sc.to_dict(), "scenario_name": sc.name, "seed": str(sc.seed),
                                 "cycles": str(sc.cycles), "options": options})
    except OSError as exc:
        _fail_input(f"--log {path}: cannot write there ({exc.strerror or exc})")


def _close_message_log(message_log) -> dict[str, str]:
    """Finish the message log (if any); {path: why} if it could not be written to the end."""
    if message_log is None:
        return {}
    try:
        message_log.close()
    except OSError as exc:
        return {message_log.path: f"written only in part ({exc.strerror or exc})"}
    return {}


def _echo_failures(failures: dict[str, str], out: Path) -> None:
    for name, why in failures.items():
        click.echo(f"error: could not write {name} in {out}: {why}", err=True)


def _shortening(original, shortened) -> dict:
    """What a ``--cycles`` override changed, for the report: the scenario's length and the checks left out."""
    from common.scenario import expectations_not_checked

    if shortened.cycles == original.cycles:
        return {}
    return {"scenario_cycles": original.cycles, "not_checked": expectations_not_checked(original, shortened)}


def _with_progress(label: str, work):
    """Run ``work(on_step)`` with a progress bar on a terminal (``on_step(done, total)``), quietly otherwise."""
    if not sys.stderr.isatty():
        return work(None)
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeRemainingColumn

    with Progress("[bold]{task.description}", BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                  transient=True) as bar:
        task = bar.add_task(label, total=None)
        return work(lambda done, total: bar.update(task, completed=done, total=total))


def _print_outcome(rep: dict, out: Path, report_written: bool = True) -> None:
    from valvebench.report import expectation_lines, run_warnings

    where = f"report in {out}" if report_written else "report.json could not be written"
    click.echo(f"{rep['name']}: {rep['sim_s']:.1f} s simulated in {rep['wall_s']:.2f} s "
               f"({rep['rtf']:.0f}x real time); {where}")
    for line in expectation_lines(rep):
        click.echo(f"  {line}")
    for warning in run_warnings(rep):
        click.echo(f"  warning: {warning}")


@main.command()
@click.argument("scenarios", nargs=-1, required=True)
@click.option("--seeds", default=None,
              help="Seeds of every scenario: 7, 1:20 (20 included), 1:96:5 (step 5) or a comma list of those "
                   "(default: each scenario's own seed).")
@click.option("--cycles", type=click.IntRange(min=1), default=None, help="Shorten every run to this many cycles per group.")
@click.option("--law", "laws", multiple=True, metavar="NAME",
              help="CPU1's control law (as `run --law`); given several times, every run is made with each.")
@click.option("--estimator", "estimators", multiple=True, metavar="NAME",
              help="CPU2's estimator (as `run --estimator`); given several times, every run is made with each.")
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path), default=Path("runs/campaign"),
              show_default=True, help="Output folder: campaign.json, summary.md, spread plots, runs/*/report.json.")
@click.option("--workers", type=click.IntRange(1, 1024), default=None,
              help="Worker processes on this machine (default: one per core).")
@click.option("--scheduler", default=None, help="Run on the Dask cluster of this scheduler (tcp://HOST:8786).")
@click.option("--dask-local", "dask_local", type=click.IntRange(1, 1024), default=None,
              help="Run on a Dask LocalCluster of this many worker processes started here.")
@click.option("--retries", type=click.IntRange(0, 10), default=None,
              help="Times a task whose worker died is run again (default 2; a scheduler's own setting applies).")
@click.option("--plots/--no-plots", default=True, show_default=True, help="Draw spread-*.png.")
@click.option("--json", "as_json", is_flag=True, help="Print campaign.json instead of the summary's headline.")
@click.option("--progress/--no-progress", default=True, show_default=True)
def campaign(scenarios: tuple[str, ...], seeds: str | None, cycles: int | None, laws: tuple[str, ...],
             estimators: tuple[str, ...], out_dir: Path, workers: int | None, scheduler: str | None,
             dask_local: int | None, retries: int | None, plots: bool, as_json: bool, progress: bool) -> None:
    """Run SCENARIOS (built-in names or TOML files) at many seeds, in process on every core or on a
    Dask cluster, and aggregate: per figure its spread over the seeds, the expectations' pass rates.

    Exit codes: 0 every run met every expectation, 1 one did not, 2 bad input (nothing run),
    3 a run could not complete (the aggregate of the others is written), 130 interrupted.
    """
    from valvebench import campaign as campaign_mod

    if scheduler is not None and dask_local is not None:
        _fail_input("--scheduler and --dask-local are two clusters: give one")
    if workers is not None and (scheduler is not None or dask_local is not None):
        _fail_input("--workers sizes the local pool; a Dask cluster has its own workers")
    if retries is not None and scheduler is not None:
        _fail_input("--retries does not apply to --scheduler: the scheduler's distributed.scheduler.allowed-failures"
                    " does")
    retries = campaign_mod.DEFAULT_RETRIES if retries is None else retries
    try:
        seed_list = campaign_mod.parse_seeds(seeds) if seeds is not None else None
    except ValueError as exc:
        _fail_input(f"--seeds {exc}")
    try:
        loaded = [load_scenario(name) for name in scenarios]
        entries = campaign_mod.plan(loaded, seed_list, {"cycles": cycles, "law": laws, "estimator": estimators})
    except ValueError as exc:  # a ScenarioError too
        _fail_input(str(exc))
    checked = set()
    for entry in entries:  # each scenario with each law and estimator, once
        key = (entry.original.source, entry.options)
        if key not in checked:
            checked.add(key)
            chosen = dict(entry.options)
            _check_plugins(entry.scenario, chosen.get("law"), chosen.get("estimator"))
    created = [folder for folder in (out_dir, *out_dir.parents) if not folder.exists()]
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        probe = out_dir / ".campaign-write-test"
        probe.write_text("")
        probe.unlink()
    except OSError as exc:
        _fail_input(f"cannot write to {out_dir}: {exc.strerror or exc}")
    if scheduler is not None or dask_local is not None:
        executor = campaign_mod.DaskExecutor(scheduler, dask_local, retries)
    else:
        executor = campaign_mod.LocalPool(workers, retries)
    _interrupt_on_signals()  # the runs done so far are aggregated
    n_tasks = len(campaign_mod.tasks_of(entries))
    label = f"campaign, {len(entries)} runs" + (f" ({n_tasks} groups)" if n_tasks != len(entries) else "")
    try:
        if progress:
            result = _with_progress(label, lambda on_step: campaign_mod.run_campaign(entries, executor, on_step, out_dir))
        else:
            result = campaign_mod.run_campaign(entries, executor, None, out_dir)
    except campaign_mod.ExecutorError as exc:
        for folder in created:  # nothing ran: leave nothing behind
            folder.rmdir()
        _fail_input(str(exc))
    summary = campaign_mod.write_campaign(out_dir, result, plots)
    from valvebench.campaign.outputs import console_lines, error_lines

    if as_json:
        click.echo(json.dumps(summary, indent=2, sort_keys=True, allow_nan=False, ensure_ascii=False))
    else:
        click.echo("\n".join(console_lines(summary, out_dir)))
    for line in error_lines(result, out_dir):
        click.echo(f"error: {line}", err=True)
    if result.interrupted:
        click.echo(f"interrupted; the aggregate of the {len(result.reports)} runs done is in {out_dir}", err=True)
        sys.exit(130)
    sys.exit(0 if result.passed else 3 if not result.complete else 1)


@main.command()
@click.option("--rpm", default="1200", show_default=True, help="Engine speed(s): 1200, 1200,5000 or START:STOP:STEP.")
@click.option("--oil-temp", default="40", show_default=True, help="Oil temperature(s) in °C, same forms.")
@click.option("--lag-ms", default="3.0:5.8:0.4", show_default=True, help="Solenoid lag(s) in ms, same forms.")
@click.option("--json", "as_json", is_flag=True, help="Print a JSON list of objects instead of a table.")
def sweep(rpm: str, oil_temp: str, lag_ms: str, as_json: bool) -> None:
    """The actuator's open-loop map, noise off: lift and timings against lag, speed, oil temperature."""
    from common.quantities import BY_FILE_KEY, LAG_COMMAND_MS
    from valvebench.sweep import MAX_POINTS, parse_range, sweep as run_sweep

    axes = (("--rpm", rpm, BY_FILE_KEY["rpm"].bounds), ("--oil-temp", oil_temp, BY_FILE_KEY["oil_temp_c"].bounds),
            ("--lag-ms", lag_ms, LAG_COMMAND_MS))
    values = []
    for name, text, bounds in axes:
        try:
            axis = parse_range(text)
        except ValueError as exc:
            _fail_input(f"{name} {exc}")
        bad = [v for v in axis if not bounds.contains(v)]
        if bad:
            _fail_input(f"{name} {bad[0]:g} is outside {bounds.text()}")
        values.append(axis)
    rpms, temps, lags = values
    n_points = len(rpms) * len(temps) * len(lags)
    if n_points > MAX_POINTS:
        _fail_input(f"the sweep has {n_points} points ({len(rpms)} × {len(temps)} × {len(lags)}); at most"
                    f" {MAX_POINTS} (each one simulates a valve event): coarsen a step or split the sweep")
    rows = _with_progress(f"sweep, {n_points} points", lambda on_point: run_sweep(rpms, temps, lags, on_point))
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


@main.command()
@click.option("--mode", type=click.Choice(["realtime", "lockstep"]), default="realtime", show_default=True)
@click.option("--scenario", default="paper-steps-1200", show_default=True,
              help="Scenario that configures the cores (references, oil temperature, speed).")
@click.option("--bench-id", default="bench", show_default=True)
@click.option("--frame-ticks", type=click.IntRange(1, 2500), default=None,
              help=f"40 µs ticks per plant frame [default: the scenario's frame_ticks, else {frame_rule()}].")
@click.option("--logs", "log_dir", type=click.Path(file_okay=False, path_type=Path), default=Path("runs/up"),
              show_default=True, help="Folder for the services' logs.")
@click.option("--port-base", type=click.IntRange(1024, 65000), default=7447, show_default=True,
              help="Plant, CPU2 and CPU1 listen on loopback at this port and the next two.")
@click.option("--viewer/--no-viewer", default=True, show_default=True,
              help="Start the Rerun viewer bridge: the native viewer with a display, else the web viewer.")
@click.option("--web", is_flag=True, help="Serve the web viewer even with a display, and open it in the browser.")
@click.option("--rrd", "rrd_path", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Also record the bench to this .rrd file (compact: lift, solenoid and crank traces exactly, "
                   "coil currents and supply as 2 ms min/max envelopes, about 0.3 MB a second; --rrd-full-rate "
                   "keeps every sample, 4 MB a second).")
@click.option("--rrd-full-rate", is_flag=True, help="The --rrd file keeps every 40 µs sample.")
@click.option("--log", "log_path", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="The viewer bridge also writes every message of the bench to this MCAP file, for "
                   "`valvebench replay` (docs/replay.md).")
@click.option("--bind", default="127.0.0.1", show_default=True,
              help="Address the viewer's ports listen on (0.0.0.0: every interface).")
@click.option("--web-port", type=click.IntRange(1, 65534), default=9090, show_default=True)
@click.option("--grpc-port", type=click.IntRange(1, 65534), default=9876, show_default=True,
              help="Port the viewer reads the live stream from.")
@click.option("--viewer-batch", "viewer_batch_s", type=click.FloatRange(0.01, 5.0), default=None,
              help="Simulated seconds of data the viewer bridge sends the viewer at once [default: the bridge's, "
                   "`python -m valvebench.viewer --help`]. Shorter batches follow the bench more closely in a "
                   "viewer that draws many frames a second; one that draws about one (software rendering) "
                   "takes longer to catch up with them when its page opens (docs/viewer.md).")
@click.option("--poll-idle/--no-poll-idle", default=True, show_default=True,
              help="Realtime: while the bench runs, idle cores poll instead of halting (PM QoS; needs root). "
                   "On a VM this keeps the host from waking the bench's core late; it costs the cores' "
                   "idle time.")
@click.option("--placement", type=click.Choice(PLACEMENTS), default=PLACEMENTS[0], show_default=True,
              help="Realtime: all three services on one core (a host stall of it stops the plant too, which "
                   "slips), or the plant on one core and CPU2 + CPU1 on another (lower frame lateness).")
@click.option("--law", default=None, help="CPU1's control law instead of the scenario's (as `valvebench run --law`).")
@click.option("--estimator", default=None,
              help="CPU2's estimator instead of the scenario's (as `valvebench run --estimator`).")
def up(mode: str, scenario: str, bench_id: str, frame_ticks: int | None, log_dir: Path, port_base: int, viewer: bool,
       web: bool, rrd_path: Path | None, rrd_full_rate: bool, log_path: Path | None, bind: str, web_port: int,
       grpc_port: int, viewer_batch_s: float | None, poll_idle: bool, placement: str, law: str | None,
       estimator: str | None) -> None:
    """Start plant, CPU2 and CPU1 on loopback Zenoh with a live status line; Ctrl-C stops all."""
    import signal as signal_mod

    from valvebench.operator import carry_status, gather_status, open_operator
    from valvebench.rerun_adapter import has_display
    from valvebench.zenoh_run import start_bench

    try:
        sc = load_scenario(scenario).with_overrides(law=law, estimator=estimator)
    except (ScenarioError, FileNotFoundError) as exc:
        _fail_input(str(exc))
    _check_plugins(sc, law, estimator)
    source = _scenario_argument(sc)
    if log_path is not None and not viewer:
        _fail_input("--log is written by the viewer bridge: drop --no-viewer")
    _check_log_folder(log_path)
    ports = [port_base + i for i in range(3)]
    logs_lock = _claim_ports_and_logs(bench_id, ports, log_dir)  # noqa: F841 - held while the bench runs
    stopping = {"now": False}

    def on_term(signum, frame) -> None:  # noqa: ARG001
        stopping["now"] = True

    # Ctrl-C too only asks the loop to stop: a KeyboardInterrupt raised wherever the main thread
    # happens to be (inside the bus's receiving code) could leave a lock held that the Zenoh
    # callbacks need, and closing the session then waits for them for ever
    signal_mod.signal(signal_mod.SIGTERM, on_term)
    signal_mod.signal(signal_mod.SIGINT, on_term)
    # with --log the services wait for the viewer bridge before they take part: the log holds the run from its
    # first frame, command and schedule (CPU1 opens a lockstep run; without the wait the bridge missed cycle 0's)
    wait = ["--wait-for", "viewer"] if log_path is not None else []
    bench = start_bench(["--scenario", source], bench_id, mode, frame_ticks, log_dir=str(log_dir), ports=ports,
                        poll_idle=poll_idle, placement=placement,
                        extra={"cpu1": ["--law", sc.control.law, *wait],
                               "cpu2": ["--estimator", sc.identification.estimator, *wait], "plant": wait})
    pinned = f" (core {', '.join(map(str, sorted(bench.control_cpus)))})" if bench.control_cpus else ""
    click.echo(f"bench {bench_id!r} up ({mode}); plant, cpu2, cpu1{pinned} on {', '.join(bench.endpoints)}; "
               f"logs in {log_dir}; Ctrl-C stops", err=True)
    address = None
    if viewer:
        message_log = () if log_path is None else ("--log", str(log_path.resolve()), "--scenario", source,
                                                   "--mode", mode, "--law", sc.control.law,
                                                   "--estimator", sc.identification.estimator)
        batch = () if viewer_batch_s is None else ("--batch", repr(viewer_batch_s))
        address = _start_viewer_bridge(bench, bench_id, log_dir, web, rrd_path, rrd_full_rate, bind, web_port,
                                       grpc_port, (*message_log, *batch))
    bus = open_operator(bench_id, bench.endpoints)
    code = 0
    shown = None
    viewer_told = None
    status_out = True  # until writing the status line fails (stderr closed: `up 2>&1 | head`)
    # on a terminal one line rewritten in place; into a file or a pipe a whole line now and then
    live = sys.stderr.isatty()
    end_line = "\n" if live else ""
    next_line = time.monotonic() + STATUS_LINE_PERIOD_S
    try:
        while not stopping["now"]:
            dead = bench.dead()
            if [name for name in dead if name != "viewer"]:
                why = "; ".join(f"{name}: {_last_words(log_dir / f'{name}.log')}" for name in dead)
                _echo_quietly(f"{end_line}error: {', '.join(dead)} exited ({why}); see {log_dir}")
                code, end_line = 3, ""
                break
            shown = carry_status(shown, gather_status(bus, 0.5))
            news = _viewer_news(bench, shown, log_dir, address)
            if news and news != viewer_told:  # told once: the address when it serves, a viewer that fails or is
                viewer_told = news            # closed (the bench goes on)
                _echo_quietly(f"{end_line}{news}")
                if news.startswith("Rerun web viewer: ") and has_display():
                    _open_browser(address)
            if status_out and live:  # the bench runs on without it; `valvebench status` still shows it
                status_out = _echo_quietly("\r" + _status_line(shown) + "   ", nl=False)
            elif status_out and time.monotonic() >= next_line:
                status_out = _echo_quietly(_status_line(shown))
                next_line = time.monotonic() + STATUS_LINE_PERIOD_S
    except KeyboardInterrupt:
        pass
    finally:
        signal_mod.signal(signal_mod.SIGINT, signal_mod.SIG_IGN)  # a second Ctrl-C does not cut the stop short
        bus.close()
        bench.stop()
        _echo_quietly(f"{end_line}stopped")
    sys.exit(code)


STATUS_LINE_PERIOD_S = 5.0
"""`up` with its stderr in a file or a pipe writes a status line this often."""


def _claim_ports_and_logs(bench_id: str, ports: list[int], log_dir: Path):
    """Exit 2, touching nothing, if the ports or the log folder belong to a running bench;
    else the lock that makes the log folder this bench's (keep it while the bench runs)."""
    from common.zenoh_conf import loopback_endpoint
    from valvebench.operator import benches_at
    from valvebench.zenoh_run import LogsInUse, claim_log_dir, ports_in_use

    taken = ports_in_use(ports)
    if taken:
        benches = benches_at(tuple(loopback_endpoint(p) for p in taken))
        owner = "; ".join(f"bench {b!r} runs there ({', '.join(services)} alive)" for b, services in benches.items())
        ports_text = ", ".join(f"port {p}" for p in taken)
        _fail_input(f"{ports_text} {'is' if len(taken) == 1 else 'are'} in use: "
                    f"{owner or 'not by a valvebench bench'}; stop it first, or choose other ports (--port-base)")
    try:
        return claim_log_dir(str(log_dir), f"bench {bench_id!r}, valvebench up")
    except LogsInUse as exc:
        _fail_input(f"{exc}: its logs would be overwritten; stop it first, or give another --logs folder")
    except OSError as exc:
        _fail_input(f"--logs {log_dir}: cannot write there ({exc.strerror or exc})")


def _last_words(log: Path) -> str:
    """The last line a service logged (why it exited), or a placeholder."""
    try:
        lines = [line.strip() for line in log.read_text(errors="replace").splitlines() if line.strip()]
    except OSError:
        return "no log"
    return lines[-1][-200:] if lines else "nothing logged"
def _start_viewer_bridge(bench, bench_id: str, log_dir: Path, web: bool, rrd_path: Path | None, rrd_full_rate: bool,
                         bind: str, web_port: int, grpc_port: int, extra: tuple[str, ...] = ()) -> str | None:
    """Start the viewer bridge; return the address that will show the live bench in a browser (web viewer)."""
    from valvebench.rerun_adapter import has_display, web_viewer_address
    from valvebench.zenoh_run import start_viewer

    serve_web = web or not has_display()
    sink = ["--serve-web", "--web-port", str(web_port)] if serve_web else ["--spawn"]
    sink += ["--bind", bind, "--grpc-port", str(grpc_port)]
    if rrd_path is not None:
        sink += ["--rrd", str(rrd_path)] + (["--rrd-full-rate"] if rrd_full_rate else [])
    start_viewer(bench, bench_id, [*sink, *extra], str(log_dir))
    if not serve_web:
        click.echo("Rerun viewer: the native viewer opens in a window (--web serves the web viewer instead)", err=True)
        return None
    return web_viewer_address(bind, web_port, grpc_port)


def _open_browser(address: str) -> bool:
    """Open ``address`` in a graphical browser if there is one; never raises, never waits for it."""
    import threading
    import webbrowser

    try:
        browser = webbrowser.get()
    except Exception:  # noqa: BLE001 - no browser: the address is printed anyway
        return False
    if getattr(browser, "name", "") in ("www-browser", "lynx", "w3m", "links", "elinks"):
        return False  # a text browser would take over the terminal of the status line
    threading.Thread(target=lambda: _quietly(browser.open, address), daemon=True).start()
    return True


def _quietly(call, *args) -> None:
    try:
        call(*args)
    except Exception:  # noqa: BLE001
        pass


def _viewer_news(bench, status: dict, log_dir: Path, address: str | None) -> str | None:
    """What to tell the user about the viewer: its address once it serves, or that it failed or went away."""
    process = bench.processes.get("viewer")
    if process is not None and process.poll() is not None:
        return f"viewer bridge exited (code {process.returncode}); the bench runs on; see {log_dir / 'viewer.log'}"
    state = status.get("stats", {}).get("viewer", {}).get("values", {}).get("live_viewer")
    if isinstance(state, str) and state.startswith(("failed", "exited")):
        return f"Rerun viewer {state}; the bench runs on; see {log_dir / 'viewer.log'}"
    if state == "web" and address is not None:
        return f"Rerun web viewer: {address}"
    return None


def _echo_quietly(text: str, nl: bool = True) -> bool:
    """Write ``text`` to stderr; False, and nothing raised, if stderr is gone."""
    try:
        click.echo(text, nl=nl, err=True)
        return True
    except OSError:
        return False


def _status_line(st: dict) -> str:
    ev, cmd = st.get("last_event", {}), st.get("last_command", {})
    plant = st.get("stats", {}).get("plant", {}).get("values", {})
    cpu1_counters = st.get("stats", {}).get("cpu1", {}).get("counters", {})
    cpu2_counters = st.get("stats", {}).get("cpu2", {}).get("counters", {})
    from valvebench.operator import deadline_misses

    misses = sum(deadline_misses(st))

    def f(v, spec):
        return "–" if v is None else format(v, spec)

    return (f"cycle {ev.get('cycle', '–')}  {'closed' if cmd.get('closed_loop') else 'open'}  "
            f"ref {f(cmd.get('ref_mm'), '.2f')} mm  lift {f(ev.get('lift_mm'), '.2f')} mm  "
            f"ζ̂o {f(ev.get('zeta_open_hat'), '.3f')} ζ̂c {f(ev.get('zeta_close_hat'), '.3f')}  "
            f"oil {f(plant.get('oil_temp_c'), '.1f')} °C  {f(plant.get('rpm'), '.0f')} r/min  misses {misses}  "
            f"timing saturated {cpu1_counters.get('timing_saturated', 0)}  "
            + (f"law errors {cpu1_counters['law_errors']}  " if cpu1_counters.get("law_errors") else "")
            + (f"estimator errors {cpu2_counters['estimator_errors']}  " if cpu2_counters.get("estimator_errors")
               else "")
            + f"alive {','.join(st['alive'])}")


def _open_operator(bench_id: str, connect: tuple[str, ...]):
    """The operator's session on the bench, or exit (2: an endpoint that cannot be used)."""
    from common.bus import ZenohOpenError
    from valvebench.operator import open_operator

    try:
        return open_operator(bench_id, connect)
    except ValueError as exc:  # a bench id that cannot be one
        _fail_input(str(exc))
    except ZenohOpenError as exc:
        (_fail_bench if exc.unreachable else _fail_input)(str(exc))


def _not_running(bench_id: str, services: list[str], connect: tuple[str, ...]) -> str:
    from valvebench.operator import DEFAULT_CONNECT

    return (f"{', '.join(services)} {'is' if len(services) == 1 else 'are'} not running on bench {bench_id!r} "
            f"(not seen through {', '.join(connect or DEFAULT_CONNECT)}; `valvebench up` starts a bench)")


@main.command()
@click.option("--bench-id", default="bench", show_default=True)
@click.option("--connect", multiple=True, callback=_endpoints(),
              help="Zenoh endpoint(s) of the bench (default: valvebench up's ports).")
@click.option("--json", "as_json", is_flag=True)
@click.option("--wait", "wait_s", type=click.FloatRange(0.2, 30), default=1.5, show_default=True)
def status(bench_id: str, connect: tuple[str, ...], as_json: bool, wait_s: float) -> None:
    """List the live services of a bench with their loop statistics (exit 3 if one is not running)."""
    from valvebench.operator import gather_status

    bus = _open_operator(bench_id, connect)
    try:
        st = gather_status(bus, wait_s)
    finally:
        bus.close()
    missing = [s for s in CONTROL_PATH if s not in st["alive"]]
    if as_json:
        from valvebench.report import json_clean

        click.echo(json.dumps(json_clean(st), indent=2, default=str, allow_nan=False))
        if missing:
            _fail_bench(_not_running(bench_id, missing, connect))
        return
    click.echo(f"bench {bench_id}: alive {', '.join(st['alive']) or 'none'}")
    for service, snap in sorted(st["stats"].items()):
        lat = "; ".join(f"{k} p50 {v['p50_ms']:.3f} p99 {v['p99_ms']:.3f} max {v['max_ms']:.3f} ms"
                        for k, v in snap.get("latency", {}).items() if v.get("p50_ms") is not None)
        counters = ", ".join(f"{k} {v}" for k, v in sorted(snap.get("counters", {}).items()))
        click.echo(f"  {service}: {counters}" + (f"\n    {lat}" if lat else ""))
        for line in _changes_in_force(snap.get("values", {})):
            click.echo(f"    {line}")
    if "last_event" in st:
        click.echo("  " + _status_line(st))
    viewer = st["stats"].get("viewer", {}).get("values", {})
    if viewer:
        where = f" at {viewer['web_address']}" if viewer.get("web_address") else ""
        rate = (f"; live {viewer.get('live_kB_s', 0):g} kB/s in {viewer.get('live_msgs_s', 0):g} messages/s, "
                f"{viewer.get('live_queue_s', 0):g} s queued"
                if "live_kB_s" in viewer and viewer.get("live_viewer") in ("web", "native") else "")
        click.echo(f"  Rerun viewer: {viewer.get('live_viewer', '?')}{where}{rate}")
    if missing:
        _fail_bench(_not_running(bench_id, missing, connect))


def _shown(name: str, value: object) -> str:
    """A reported value of quantity ``name`` (SI) in its unit; a value that is no number as it is."""
    from common.quantities import shown

    return shown(name, value) if isinstance(value, (int, float)) and not isinstance(value, bool) else f"{value}"


def _changes_in_force(values: dict) -> list[str]:
    """Injections, set-points and link faults a service reports as in force, one line each."""
    lines = []
    for name, state in sorted((values.get("injections") or {}).items()):
        if isinstance(state, dict):
            shown = ", ".join(f"{key} {_shown(name, value) if key != 'state' else value}"
                              for key, value in state.items())
            lines.append(f"injection {name}: {shown}")
    for name, value in sorted((values.get("setpoints") or {}).items()):
        lines.append(f"set-point {name} = {_shown(name, value)}")
    for topic, faults in sorted((values.get("link_faults") or {}).items()):
        if isinstance(faults, dict):
            lines.append(f"link faults on {topic}: "
                         + ", ".join(f"{k} {_shown(k, v)}" for k, v in sorted(faults.items())))
    return lines


def _request(bench_id: str, connect: tuple[str, ...], name: str, value: float | None, ramp: str | None,
             clear: bool, topic: str | None = None) -> None:
    """Send the operator's request for ``name`` (any name the CLI takes) at ``value`` (in its unit)."""
    from valvebench.operator import answering_service, parse_duration_s, resolve_request, send_request

    try:
        quantity, value_si = resolve_request(name, value, clear, topic)
        if quantity.startswith("link_") and ramp is not None:
            raise ValueError(f"--ramp does not apply to a link fault ({name}): it is set at once")
        ramp_s = parse_duration_s(ramp) if ramp else 0.0
    except ValueError as exc:
        _fail_input(str(exc))
    bus = _open_operator(bench_id, connect)
    try:
        acks = send_request(bus, quantity, value_si, ramp_s, clear)
        alive = bus.alive()
    finally:
        bus.close()
    if not acks:
        wanted = answering_service(quantity)
        if wanted not in alive:
            _fail_bench(_not_running(bench_id, [wanted], connect) + f"; {name} was not applied")
        _fail_bench(f"{wanted} on bench {bench_id!r} did not acknowledge {name} in time; "
                    "it may or may not have been applied (`valvebench status` shows it)")
    for ack in acks:
        state = "applied" if ack.accepted else "REFUSED"
        click.echo(f"{ack.header.sender}: {state} at t={ack.header.t_ns * 1e-9:.3f} s (simulated): {ack.detail}")
    if not all(a.accepted for a in acks):
        sys.exit(2)


# a negative value (inject delay1 -0.5, set open -10) is a value, not an option
@main.command(context_settings={"ignore_unknown_options": True})
@click.argument("quantity")
@click.argument("value", type=float, required=False)
@click.option("--ramp", default=None, help="Ramp to VALUE over this long (30s, 2m); a step without it.")
@click.option("--clear", is_flag=True, help="Remove the injection: back to the scenario's value.")
@click.option("--topic", default=None, help="For link faults (link-delay, link-jitter, link-drop): the topic.")
@click.option("--bench-id", default="bench", show_default=True)
@click.option("--connect", multiple=True, callback=_endpoints())
def inject(quantity: str, value: float | None, ramp: str | None, clear: bool, topic: str | None, bench_id: str,
           connect: tuple[str, ...]) -> None:
    """Inject a quantity on a running bench: oil temperature, supply pressure, engine speed, solenoid
    delay and sensor faults on the plant, and link faults on a topic.

    Short names work: oil-temp, supply-pressure, engine-speed, delay1, delay2, lift-sensor-offset,
    lift-sensor-dropout, link-delay (ms), link-jitter (ms), link-drop (0..1) with --topic.
    """
    _request(bench_id, connect, quantity, value, ramp, clear, topic)


@main.command("set", context_settings={"ignore_unknown_options": True})
@click.argument("reference", type=click.Choice(["lift", "open", "close"]))
@click.argument("value", type=float, required=False)
@click.option("--clear", is_flag=True, help="Back to the scenario's reference schedule.")
@click.option("--bench-id", default="bench", show_default=True)
@click.option("--connect", multiple=True, callback=_endpoints())
def set_cmd(reference: str, value: float | None, clear: bool, bench_id: str, connect: tuple[str, ...]) -> None:
    """Set a reference on a running bench: lift (mm), open or close (crank degrees)."""
    _request(bench_id, connect, reference, value, None, clear)


@main.command()
@click.option("--listen", multiple=True, default=("tcp/0.0.0.0:7447",), show_default=True,
              callback=_endpoints(listen=True))
@click.option("--users", "users_file", type=click.Path(exists=True, dir_okay=False), default=None,
              envvar="VALVEBENCH_USERS_FILE",
              help="Require authentication against this user:password file and enforce the bench's access policy.")
@click.option("--bench-id", default="bench", show_default=True, help="With --users: the bench the policy is for.")
def router(listen: tuple[str, ...], users_file: str | None, bench_id: str) -> None:
    """Run a Zenoh router (no separate binary needed for compose or several hosts).

    With --users only known services may connect, each may publish and subscribe
    only what the bench's wiring gives it (common/security.py).
    """
    from common.bus import ZenohOpenError, open_session
    from common.service_cli import stop_on_signals
    from common.zenoh_conf import ZenohOptions

    stop = stop_on_signals()
    opts = ZenohOptions(mode="router", listen=listen)
    if users_file is not None:
        from common.security import access_policy, read_users

        try:
            read_users(users_file)
            topics_bench = access_policy(bench_id)
        except ValueError as exc:
            _fail_input(str(exc))
        opts = ZenohOptions(mode="router", listen=listen, users_file=str(Path(users_file).resolve()),
                            access_control=topics_bench)
    try:
        session = open_session(opts)
    except ZenohOpenError as exc:
        _fail_input(str(exc))
    click.echo(f"zenoh router listening on {', '.join(listen)}"
               + (f", authenticated, access control for bench {bench_id!r}" if users_file else ""), err=True)
    stop.wait()
    session.close()


@main.command()
@click.argument("path", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--force", is_flag=True, help="Replace an existing file.")
def credentials(path: Path, force: bool) -> None:
    """Write a user:password file with a random password for every service (for router --users)."""
    from common.security import write_users

    if path.exists() and not force:
        _fail_input(f"{path} exists; its passwords may be in use (--force replaces it)")
    if not path.parent.is_dir():
        _fail_input(f"cannot write {path}: folder {path.parent} does not exist")
    try:
        users = write_users(path)
    except OSError as exc:
        _fail_input(f"cannot write {path}: {exc.strerror or exc}")
    click.echo(f"wrote {path} for {', '.join(users)}; give each service VALVEBENCH_USER and VALVEBENCH_PASSWORD")


@main.command("scenarios")
def scenarios_cmd() -> None:
    """List the built-in scenarios, each with the first sentence of its description."""
    import textwrap

    for name in builtin_names():
        description = " ".join(load_scenario(name).description.split())
        first = re.split(r"(?<=[.!?])\s+(?=[A-Z])", description, maxsplit=1)[0]  # "Fig. 12" goes on
        lines = textwrap.wrap(first, 100 - 22) or [""]
        click.echo(f"{name:20s}  {lines[0]}")
        for line in lines[1:]:
            click.echo(" " * 22 + line)


@main.command("laws")
def laws_cmd() -> None:
    """List the control laws --law may name: the built-ins and those installed packages register
    (entry-point group valvebench.laws), each with its class and the first line of its docstring."""
    from services.cpu1_event.law import BUILTIN_LAWS, ENTRY_POINT_GROUP, load_law

    _list_plugins(ENTRY_POINT_GROUP, BUILTIN_LAWS, load_law)


@main.command("estimators")
def estimators_cmd() -> None:
    """List the estimators --estimator may name: the built-ins and those installed packages register
    (entry-point group valvebench.estimators), each with its class and the first line of its docstring."""
    from services.cpu2_fast.estimator import BUILTIN_ESTIMATORS, ENTRY_POINT_GROUP, load_estimator

    _list_plugins(ENTRY_POINT_GROUP, BUILTIN_ESTIMATORS, load_estimator)


def _list_plugins(group: str, builtins, load) -> None:
    from common.plugins import PluginError, available

    for name in available(group, builtins):
        try:
            loaded = load(name)
        except PluginError as exc:  # listed with what is wrong, the others still
            click.echo(f"{name:20s}  cannot be used: {exc}")
            continue
        doc = (loaded.cls.__doc__ or "").strip().splitlines()
        click.echo(f"{name:20s}  {loaded.target}" + (f": {doc[0]}" if doc else ""))


@main.command("compare")
@click.argument("run_dirs", nargs=-1, metavar="RUN_DIR RUN_DIR...", type=click.Path(path_type=Path))
@click.option("--json", "as_json", is_flag=True, help="Print the comparison as JSON instead of Markdown.")
@click.option("--out", "out_dir", type=click.Path(path_type=Path), default=None, metavar="DIR",
              help="Write the overlaid plots, comparison.md and comparison.json to this folder.")
@click.option("--fail-if-worse", "guards", multiple=True, metavar="METRIC=TOL",
              help="Exit 1 if a later run is worse than the first by more than TOL (in the metric's unit) on"
                   " any level, group or run figure of METRIC, or lacks it. Repeatable.")
def compare_cmd(run_dirs: tuple[Path, ...], as_json: bool, out_dir: Path | None, guards: tuple[str, ...]) -> None:
    """Compare runs: their figures side by side, the paper's beside them, the differences from the first.

    Each RUN_DIR is a folder written by `valvebench run`; the first is the baseline.
    Lower is better for errors, 3σ and cycle counts, higher for valid_fraction and rtf,
    closer to the reference for mean_mm (docs/api.md).
    """
    from valvebench.api import RunFolderError, compare
    from valvebench.comparison import check_guards, failure_line, parse_guard

    if len(run_dirs) < 2:
        _fail_input(f"compare needs at least two run folders (the first is the baseline), got {len(run_dirs)}")
    parsed: dict[str, float] = {}
    for text in guards:
        try:
            metric, tolerance = parse_guard(text)
            check_guards({metric: tolerance})
        except ValueError as exc:
            _fail_input(str(exc))
        if metric in parsed:
            _fail_input(f"--fail-if-worse {metric} is given twice")
        parsed[metric] = tolerance
    try:
        comparison = compare(*run_dirs, fail_if_worse=parsed, out=out_dir)
    except RunFolderError as exc:
        _fail_input(str(exc))
    except OSError as exc:
        _fail_input(f"cannot write the comparison to {out_dir}: {exc.strerror or exc}")
    if as_json:
        click.echo(json.dumps(comparison.data, indent=2, ensure_ascii=False, allow_nan=False))
    else:
        click.echo(comparison.markdown(), nl=False)
    if out_dir is not None:
        click.echo(f"plots in {out_dir}: {', '.join(path.name for path in comparison.plots.values()) or 'none'}"
                   " (and comparison.md, comparison.json)", err=True)
    if not comparison.passed:
        for failure in comparison.failures:
            click.echo(f"regression: {failure['metric']}: {failure_line(failure, comparison.data['baseline'])}",
                       err=True)
        sys.exit(1)


@main.command("replay")
@click.argument("log", type=click.Path(path_type=Path))
@click.option("--service", type=click.Choice(["cpu2", "cpu1"]), required=True,
              help="The service fed the recorded inputs: cpu2 (frames, commands) or cpu1 (estimates, set-points).")
@click.option("--set", "settings", multiple=True, metavar="SERVICE.FIELD=VALUE",
              help="Change the replayed core's configuration, e.g. cpu2.nominal.mass_kg=0.25 or "
                   "cpu2.mras_gain=0.3 (repeatable; docs/replay.md).")
@click.option("--law", default=None, help="With --service cpu1: replay another control law than the logged "
              "run's (a name or package.module:Class, as `valvebench run --law`).")
@click.option("--estimator", default=None, help="With --service cpu2: replay another estimator than the logged "
              "run's (a name or package.module:Class, as `valvebench run --estimator`).")
@click.option("--json", "as_json", is_flag=True, help="Print the comparison as JSON instead of Markdown.")
@click.option("--plot", "plot_dir", type=click.Path(file_okay=False, path_type=Path), default=None, metavar="DIR",
              help="Write replay-<service>.png, the per-event differences, to this folder.")
def replay_cmd(log: Path, service: str, settings: tuple[str, ...], law: str | None, estimator: str | None,
               as_json: bool, plot_dir: Path | None) -> None:
    """Feed one service the recorded inputs of LOG (written by `run --log`) and compare its outputs with
    the recorded ones. Exit 0 when identical bit for bit, 1 when they differ, 2 on bad input."""
    from valvebench.message_log import LogError
    from valvebench.replay import ReplayFailed, replay, write_plot

    try:
        result = replay(log, service, settings, law, estimator)
    except (LogError, ValueError) as exc:
        _fail_input(str(exc))
    except ReplayFailed as exc:
        click.echo(f"error: {exc}; its outputs differ from the recorded ones", err=True)
        sys.exit(1)
    if as_json:
        click.echo(json.dumps(result.as_dict(), indent=2, ensure_ascii=False, allow_nan=False))
    else:
        click.echo(result.markdown(), nl=False)
    if plot_dir is not None:
        try:
            click.echo(f"plot: {write_plot(result, plot_dir)}", err=True)
        except OSError as exc:
            _fail_input(f"--plot {plot_dir}: cannot write there ({exc.strerror or exc})")
    sys.exit(0 if result.identical else 1)


def entry() -> None:
    """The ``valvebench`` command: `main`, then `common.processes.exit_now` (no interpreter teardown)."""
    from common.processes import exit_now

    try:
        main()  # click ends every command with SystemExit
    except SystemExit as exc:
        exit_now(exc.code)


if __name__ == "__main__":
    entry()
