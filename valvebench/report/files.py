"""A run's output folder: ``report.json`` (replaced atomically), ``summary.md``, plots, ``cycles.csv``
and ``cycles.parquet``."""

from __future__ import annotations

import csv
import functools
import json
import math
from collections.abc import Callable, Collection, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from common.processes import Forked, Ready, fork_call
from common.scenario import Scenario
from valvebench.report.markdown import write_summary
from valvebench.report.metrics import compute_report
from valvebench.report.plots import PLOT_FILES, PLOT_SHARES, write_plots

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


def write_cycles_parquet(cycles: Mapping[str, np.ndarray], path: str | Path) -> None:
    """Write every column, one row per cycle, as Parquet: the same table as ``cycles.csv``, typed.

    Floats stay float64 (NaN as NaN), booleans bool, counts int64, in the columns' order.

    Parameters
    ----------
    cycles : Mapping of str to numpy.ndarray
        The per-cycle columns.
    path : str or Path
        The file to write (``cycles.parquet``).
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    names = list(cycles)
    pq.write_table(pa.Table.from_arrays([_arrow_array(pa, np.asarray(cycles[name])) for name in names], names),
                   str(path))


def _arrow_array(pa: Any, column: np.ndarray) -> Any:
    """``pa.array(column)`` for the table's kinds (float64, int64, bool) built from the column's buffers:
    ``pa.array`` imports pandas to look for a pandas type, 0.3 s of a five-second main job."""
    column = np.ascontiguousarray(column)
    kind = {np.dtype(np.float64): pa.float64(), np.dtype(np.int64): pa.int64()}.get(column.dtype)
    if kind is not None:
        return pa.Array.from_buffers(kind, len(column), [None, pa.py_buffer(column)])
    if column.dtype == np.bool_:
        bits = np.packbits(column, bitorder="little")
        return pa.Array.from_buffers(pa.bool_(), len(column), [None, pa.py_buffer(bits)])
    return pa.array(column)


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


def _plot_failures(cycles: Mapping[str, np.ndarray], report: Mapping[str, Any], out_dir: Path,
                   names: Collection[str]) -> dict[str, str]:
    """Draw the plots ``names`` into ``out_dir``; the ones that could not be written, with why (none is left
    half written)."""
    failures: dict[str, str] = {}
    write_plots(cycles, report, out_dir, functools.partial(_attempt, failures, out_dir), names)
    return failures


def preload_plots() -> None:
    """What drawing the plots imports (matplotlib: 0.4 s), for a process made ready to draw them (`fork_ready`)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot  # noqa: F401


def draw_plots(cycles: Mapping[str, np.ndarray], report: Mapping[str, Any], out_dir: Path) -> dict[str, str]:
    """Draw every plot into ``out_dir``, the shares after the first (`PLOT_SHARES`) in forked copies of this
    process at once (here where forking is not safe); the ones that could not be written, with why.
    Matplotlib is imported before the forks, so that the copies share its import."""
    preload_plots()
    others = [(names, fork_call(lambda names=names: _plot_failures(cycles, report, out_dir, names)))
              for names in PLOT_SHARES[1:]]
    failures = _plot_failures(cycles, report, out_dir, PLOT_SHARES[0])
    for names, forked in others:
        failures.update(_drawn(forked, lambda names=names: _plot_failures(cycles, report, out_dir, names)))
    return failures


def _drawn(forked: Forked | None, here: Callable[[], dict[str, str]]) -> dict[str, str]:
    """What a forked drawing reported; ``here()`` where there was none or it died (its message is on stderr)."""
    try:
        if forked is not None:
            return forked.result()
    except ChildProcessError:
        pass
    return here()


def _remove_plots(out_dir: Path, failures: dict[str, str]) -> None:
    """Remove the plot files an earlier run left in ``out_dir``; one that cannot be removed is a failure."""
    for name in PLOT_FILES:
        try:
            (out_dir / name).unlink(missing_ok=True)
        except OSError as exc:
            failures[name] = f"an earlier run's file could not be removed ({exc.strerror or exc})"


def _attempt(failures: dict[str, str], out_dir: Path, name: str, write: Callable[[], None]) -> None:
    """``write()`` the file ``name``; if it fails (OSError), note why in ``failures`` and leave no half of it."""
    try:
        write()
    except OSError as exc:
        failures[name] = exc.strerror or str(exc)
        if name != "report.json":  # the last checkpoint, if any, stays
            (out_dir / name).unlink(missing_ok=True)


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
    plotter: Ready | None = None,
    plots: bool = True,
) -> dict[str, Any]:
    """Write a run's output folder: ``report.json``, ``summary.md``, plots, ``cycles.csv``, ``cycles.parquet``.

    Each file is attempted whatever became of the others, the report first; a file
    that could not be written (``OSError``: a full disk, a file size limit) is not left
    half written (``report.json`` keeps its last checkpoint) and raises
    `OutputsNotWritten` once the rest are written. The plots are drawn by two forked copies of
    this process, half each, while it writes the files (matplotlib took 1.7 s of a six-second
    main job in one process), or here where forking is not safe; or by ``plotter``, and a copy
    of it.

    Parameters
    ----------
    out_dir : str or Path
        The folder, created with its parents if missing; files in it are overwritten.
    cycles, scenario, run_info
        As for :func:`compute_report`.
    plotter : Ready or None
        A process made ready to draw the plots (``fork_ready(preload_plots)``, before this
        process loaded Zenoh, after which it may not fork); by default a forked copy of this
        process, or this process itself.
    plots : bool
        Draw the plots; without them (and for a plot without data) a plot file an earlier run
        left in the folder is removed, so that every file in it is this run's.

    Returns
    -------
    dict
        The report.
    """
    out_dir = Path(out_dir)
    report = compute_report(cycles, scenario, run_info)
    failures: dict[str, str] = {}
    attempt = functools.partial(_attempt, failures, out_dir)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputsNotWritten(report, {str(out_dir): exc.strerror or str(exc)}) from None
    _remove_plots(out_dir, failures)  # this run's, if any, are drawn anew
    drawing = None
    if plots:  # drawn alongside the files below: by the process made ready for it, else by a forked copy of this one
        drawing = (plotter.call(draw_plots, cycles, report, out_dir) if plotter is not None
                   else fork_call(lambda: draw_plots(cycles, report, out_dir)))
    attempt("report.json", lambda: _replace_report_json(report, out_dir))
    attempt("summary.md", lambda: write_summary(report, out_dir / "summary.md"))
    attempt("cycles.csv", lambda: write_cycles_csv(cycles, out_dir / "cycles.csv"))
    attempt("cycles.parquet", lambda: write_cycles_parquet(cycles, out_dir / "cycles.parquet"))
    if plots:
        failures.update(_drawn(drawing, lambda: draw_plots(cycles, report, out_dir)))
    if failures:
        raise OutputsNotWritten(report, failures)
    return report
