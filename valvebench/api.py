"""The Python API for notebooks and scripts: run a scenario, load a run folder, compare runs.

``valvebench.run`` is ``valvebench run`` (the same command, in a child process: the same
code path and report, and the caller's process keeps its signal handlers and loads no
simulation kernels); ``valvebench.load`` reads what a run wrote; ``valvebench.compare``
is ``valvebench compare`` as data. docs/api.md has a worked example.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import numpy as np
    import pandas as pd

REPORT_FILE = "report.json"
CYCLES_PARQUET = "cycles.parquet"
CYCLES_CSV = "cycles.csv"
RECORDING_FILE = "recording.rrd"
SUMMARY_FILE = "summary.md"


class RunFolderError(ValueError):
    """A folder that is not a readable run: the message says what is missing or wrong."""


class RunFailed(RuntimeError):
    """A run that ended early (a service died, the run was killed, the command crashed).

    Attributes
    ----------
    result : Result or None
        The partial result the run left, when it left a readable one.
    exit_code : int
        Exit status of ``valvebench run``.
    """

    def __init__(self, message: str, exit_code: int, result: Result | None = None) -> None:
        super().__init__(message)
        self.exit_code = exit_code
        self.result = result


@dataclass(frozen=True, eq=False)
class Result:
    """A run's output folder, read: its report, its per-cycle table and the paths of its files.

    Attributes
    ----------
    path : Path
        The run folder.
    report : dict
        ``report.json`` (docs/report.md lists every field).
    cycles : pandas.DataFrame
        The per-cycle table, one row per engine cycle (``cycles.parquet``, or
        ``cycles.csv`` for a folder written before Parquet was).
    plots : dict of str to Path
        The folder's PNG plots by name (``step_response``, ``lift_histograms``, …).
    recording : Path or None
        ``recording.rrd``, if the folder has one.
    summary : Path or None
        ``summary.md``, if the folder has one.
    """

    path: Path
    report: dict[str, Any]
    cycles: pd.DataFrame = field(repr=False)
    plots: dict[str, Path]
    recording: Path | None
    summary: Path | None

    @property
    def passed(self) -> bool:
        """Every expectation of the scenario passed."""
        return bool(self.report["passed"])

    @property
    def name(self) -> str:
        """The scenario's name."""
        return self.report["name"]

    @property
    def seed(self) -> int:
        """The seed of group 0."""
        return self.report["seed"]

    @cached_property
    def columns(self) -> dict[str, np.ndarray]:
        """The per-cycle table as numpy columns, as the report module takes them."""
        return {name: self.cycles[name].to_numpy() for name in self.cycles.columns}

    def __repr__(self) -> str:
        verdict = "passed" if self.passed else "FAILED"
        return (f"Result({self.name!r}, seed {self.seed}, {verdict}, {self.report['n_cycles']} cycles,"
                f" path={str(self.path)!r})")


def load(run_dir: str | os.PathLike[str]) -> Result:
    """Read a run folder written by ``valvebench run`` (or :func:`run`).

    Parameters
    ----------
    run_dir : str or PathLike
        The folder.

    Returns
    -------
    Result

    Raises
    ------
    RunFolderError
        If the folder does not exist, has no readable ``report.json`` of this report
        layout, or no per-cycle table of the same run.
    """
    from valvebench.report.metrics import REPORT_VERSION

    path = Path(run_dir)
    if not path.exists():
        raise RunFolderError(f"{path}: no such folder")
    if not path.is_dir():
        hint = f" (give its folder, {path.parent})" if path.name == REPORT_FILE else ""
        raise RunFolderError(f"{path} is a file, not a run folder{hint}")
    report_path = path / REPORT_FILE
    if not report_path.is_file():
        raise RunFolderError(f"{path} is not a run folder: it has no {REPORT_FILE} (a run folder is what"
                             " `valvebench run --out FOLDER` writes)")
    try:
        report = json.loads(report_path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as exc:
        raise RunFolderError(f"cannot read {report_path}: {exc}") from None
    except json.JSONDecodeError as exc:
        raise RunFolderError(f"{report_path} is not valid JSON: line {exc.lineno}: {exc.msg}") from None
    missing = [key for key in ("report_version", "name", "scenario", "n_cycles", "levels", "groups", "passed")
               if not isinstance(report, dict) or key not in report]
    if missing:
        raise RunFolderError(f"{report_path} is not a valvebench report: no {', '.join(map(repr, missing))}")
    if report["report_version"] != REPORT_VERSION:
        raise RunFolderError(f"{report_path} has report layout version {report['report_version']!r}; this"
                             f" valvebench reads version {REPORT_VERSION}")
    cycles = _read_cycles(path, report)
    plots = {png.stem: png for png in sorted(path.glob("*.png"))}
    recording, summary = path / RECORDING_FILE, path / SUMMARY_FILE
    return Result(path, report, cycles, plots, recording if recording.is_file() else None,
                  summary if summary.is_file() else None)


def _read_cycles(path: Path, report: Mapping[str, Any]) -> pd.DataFrame:
    """The folder's per-cycle table: Parquet if there is one, else CSV; checked against the report."""
    import pandas as pd

    parquet, csv = path / CYCLES_PARQUET, path / CYCLES_CSV
    try:
        if parquet.is_file():
            source = parquet
            cycles = pd.read_parquet(parquet)
        elif csv.is_file():
            source = csv
            # empty fields are NaN, true/false booleans; floats read back exactly (pandas 3 does by
            # default and deprecates the option; pandas 2 needs it)
            exact = {} if int(pd.__version__.split(".")[0]) >= 3 else {"float_precision": "round_trip"}
            cycles = pd.read_csv(csv, keep_default_na=False, na_values=[""], true_values=["true"],
                                 false_values=["false"], **exact)
        else:
            stopped = (f": its report is the checkpoint of a run stopped after {report.get('cycles_done')} cycles"
                       if report.get("partial") else "")
            raise RunFolderError(f"{path} has {REPORT_FILE} but no {CYCLES_PARQUET} or {CYCLES_CSV}{stopped}")
    except RunFolderError:
        raise
    except Exception as exc:  # noqa: BLE001 - pyarrow and pandas raise many kinds for a damaged file
        raise RunFolderError(f"cannot read {source}: {exc}") from None
    missing = [name for name in ("group", "cycle") if name not in cycles.columns]
    if missing:
        raise RunFolderError(f"{source} is not a per-cycle table of a run: no column {', '.join(missing)}")
    if len(cycles) != report["n_cycles"]:
        raise RunFolderError(f"{source} has {len(cycles)} rows but {path / REPORT_FILE} counts"
                             f" {report['n_cycles']} cycles: they are not of the same run")
    return cycles


def run(scenario: str | os.PathLike[str], seed: int | None = None, cycles: int | None = None,
        out: str | os.PathLike[str] | None = None, record: bool = False, transport: str = "inproc",
        frame_ticks: int | None = None, router: str | None = None, law: str | None = None,
        estimator: str | None = None, log: str | os.PathLike[str] | None = None, plots: bool = True) -> Result:
    """Run a scenario as ``valvebench run`` does and return its result.

    Parameters
    ----------
    scenario : str or PathLike
        A built-in scenario's name or a scenario file (docs/scenarios.md).
    seed, cycles, transport, frame_ticks, router, law, estimator
        As ``--seed``, ``--cycles``, ``--transport`` (``inproc`` or ``zenoh``),
        ``--frame-ticks``, ``--router``, ``--law`` (docs/laws.md) and ``--estimator``
        (docs/estimators.md) of ``valvebench run``.
    out : str or PathLike, optional
        The run folder; by default a new folder under the system's temporary directory
        (kept: ``result.path``).
    record : bool
        Write ``recording.rrd`` (compact, about 0.2 MB per simulated second); off by default.
    log : str or PathLike, optional
        Also write the message log of the run to this MCAP file, as ``--log`` does, for
        ``valvebench replay`` (docs/replay.md).
    plots : bool
        Draw the paper-style plots (``--no-plots`` when False: the main job ends about 0.7 s sooner).

    Returns
    -------
    Result
        Also when an expectation failed (``result.passed`` is False).

    Raises
    ------
    ValueError
        Bad input (an unknown scenario, an invalid file or option): the command's
        message; nothing was run.
    RunFailed
        The run ended early; ``exc.result`` is the partial result when there is one.
    KeyboardInterrupt
        Interrupted: the run is stopped and leaves its last checkpoint report.
    """
    if not isinstance(scenario, (str, os.PathLike)):
        raise TypeError(f"scenario is a built-in scenario's name or a scenario file, got {type(scenario).__name__}")
    out = Path(out) if out is not None else Path(tempfile.mkdtemp(prefix="valvebench-"))
    # each option is the flag of the same name of `valvebench run`, passed on when set
    options = {"--seed": seed, "--cycles": cycles, "--transport": transport, "--frame-ticks": frame_ticks,
               "--router": router, "--law": law, "--estimator": estimator,
               "--log": None if log is None else os.fspath(log)}
    args = [os.fspath(scenario), "--out", str(out), "--no-progress", "--rrd" if record else "--no-rrd",
            "--plots" if plots else "--no-plots",
            *(token for flag, value in options.items() if value is not None for token in (flag, str(value)))]
    code, stderr = _run_command(["run", *args])
    if code == 2:
        raise ValueError(_command_error(stderr))
    if code in (0, 1) and "Traceback (most recent call last)" not in stderr:
        result = load(out)
        if not result.report.get("partial"):
            return result
    partial = None
    try:
        partial = load(out)
    except RunFolderError:
        pass
    raise RunFailed(f"valvebench run {' '.join(args)} exited with status {code}: {_command_error(stderr)}",
                    code, partial)


def _run_command(args: list[str]) -> tuple[int, str]:
    """Run ``valvebench ARGS`` with this interpreter; its exit status and what it wrote on stderr.

    An interrupt stops it as Ctrl-C would (it closes its recording and keeps its last
    checkpoint) before it is raised here.
    """
    process = subprocess.Popen([sys.executable, "-m", "valvebench.cli", *args], stdout=subprocess.DEVNULL,
                               stderr=subprocess.PIPE, text=True)
    try:
        _, stderr = process.communicate()
    except KeyboardInterrupt:
        process.send_signal(signal.SIGTERM)
        process.communicate()
        raise
    return process.returncode, stderr


def _command_error(stderr: str) -> str:
    """The command's error message without its ``error:`` prefix; a crash's last line; else all it wrote."""
    lines = [line.split(":", 1)[1].strip() for line in stderr.splitlines()
             if line.lower().startswith("error:")]
    if lines:
        return "; ".join(lines)
    if "Traceback (most recent call last)" in stderr:
        return f"it crashed: {stderr.strip().splitlines()[-1]}"
    return stderr.strip() or "no message"


@dataclass(frozen=True, eq=False)
class Comparison:
    """What ``valvebench compare`` shows, as data.

    Attributes
    ----------
    data : dict
        The comparison, as ``valvebench compare --json`` prints it (docs/api.md).
    results : list of Result
        The runs compared, the baseline first.
    plots : dict of str to Path
        The overlaid plots written (empty without ``out``).
    """

    data: dict[str, Any]
    results: list[Result] = field(repr=False)
    plots: dict[str, Path]

    @property
    def passed(self) -> bool:
        """No guard failed (True without guards)."""
        return bool(self.data["passed"])

    @property
    def failures(self) -> list[dict[str, Any]]:
        """Every failure of every guard, each with its ``metric``."""
        return [{"metric": guard["metric"], **failure} for guard in self.data["guards"] for failure in
                guard["failures"]]

    def markdown(self) -> str:
        """The comparison as Markdown, as ``valvebench compare`` prints it."""
        from valvebench.comparison import to_markdown

        return to_markdown(self.data)

    @cached_property
    def table(self) -> pd.DataFrame:
        """One row per subject, metric and run: ``value``, ``paper``, ``difference`` and ``change`` (vs the baseline)."""
        import pandas as pd

        records = []
        for row in self.data["rows"]:
            for run in self.data["runs"]:
                label = run["label"]
                records.append({
                    "subject": row["subject"], "metric": row["metric"], "unit": row["unit"], "run": label,
                    "value": row["values"][label], "paper": row["paper"][label],
                    "difference": row["differences"].get(label), "change": row["change"].get(label),
                    "reason": row["reasons"].get(label),
                })
        return pd.DataFrame.from_records(records)

    def __repr__(self) -> str:
        runs = ", ".join(f"{run['label']}: {run['name']} s{run['seed']}" for run in self.data["runs"])
        guards = "" if not self.data["guards"] else f", guards {'passed' if self.passed else 'FAILED'}"
        return f"Comparison({runs}{guards})"


def compare(*runs: Result | str | os.PathLike[str], fail_if_worse: Mapping[str, float] | None = None,
            out: str | os.PathLike[str] | None = None) -> Comparison:
    """Compare runs as ``valvebench compare`` does, the first as the baseline.

    Parameters
    ----------
    *runs : Result, str or PathLike
        At least two: results, or run folders (read with :func:`load`).
    fail_if_worse : Mapping of str to float, optional
        Guards ``{metric: tolerance}``, as ``--fail-if-worse METRIC=TOL``: the
        comparison fails (``passed`` False) if a later run is worse than the first by
        more than the tolerance, in the metric's unit.
    out : str or PathLike, optional
        Write the overlaid plots, ``comparison.md`` and ``comparison.json`` to this folder.

    Returns
    -------
    Comparison

    Raises
    ------
    RunFolderError
        A folder that is not a readable run, or ``out`` is a run folder.
    ValueError
        Fewer than two runs, an unknown metric, a bad tolerance.
    """
    from valvebench.comparison import check_guards, compare_reports

    if len(runs) < 2:
        raise ValueError(f"compare needs at least two runs (the first is the baseline), got {len(runs)}")
    guards = check_guards(dict(fail_if_worse or {}))
    results = [item if isinstance(item, Result) else load(item) for item in runs]
    if out is not None:
        check_output_folder(out)
    data = compare_reports([(str(result.path), result.report) for result in results], guards)
    plots = write_comparison(data, results, out) if out is not None else {}
    return Comparison(data, results, plots)


def check_output_folder(out: str | os.PathLike[str]) -> None:
    """Refuse a comparison's output folder that is a run folder: its own plots would be overwritten."""
    folder = Path(out)
    if (folder / REPORT_FILE).exists():
        raise RunFolderError(f"{folder} is a run folder; writing the comparison there would overwrite the run's"
                             " own plots: give another folder")
    if folder.exists() and not folder.is_dir():
        raise RunFolderError(f"{folder} is a file; the comparison's output is a folder")


def write_comparison(data: Mapping[str, Any], results: Iterable[Result],
                     out: str | os.PathLike[str]) -> dict[str, Path]:
    """Write the overlaid plots, ``comparison.md`` and ``comparison.json`` to ``out``; the plots written."""
    from valvebench.comparison import to_markdown, write_comparison_plots

    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    labels = [run["label"] for run in data["runs"]]
    plots = write_comparison_plots([(label, result.report, result.columns)
                                    for label, result in zip(labels, results)], folder)
    (folder / "comparison.md").write_text(to_markdown(data), encoding="utf-8")
    (folder / "comparison.json").write_text(json.dumps(data, indent=2, ensure_ascii=False, allow_nan=False) + "\n",
                                            encoding="utf-8")
    return plots

