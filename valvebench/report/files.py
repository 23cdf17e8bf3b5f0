"""A run's output folder: ``report.json`` (replaced atomically), ``summary.md``, plots, ``cycles.csv``
and ``cycles.parquet``."""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from common.scenario import Scenario
from valvebench.report.markdown import write_summary
from valvebench.report.metrics import compute_report
from valvebench.report.plots import write_plots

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

    pq.write_table(pa.table({name: np.asarray(column) for name, column in cycles.items()}), str(path))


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
    that a run killed midway leaves a readable report of what it did.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    report = compute_report(cycles, scenario, run_info)
    text = json.dumps(report, indent=2, sort_keys=True, allow_nan=False, ensure_ascii=False)
    tmp = out_dir / "report.json.tmp"
    tmp.write_text(text + "\n", encoding="utf-8")
    tmp.replace(out_dir / "report.json")
    return report


def write_outputs(
    out_dir: str | Path,
    cycles: Mapping[str, np.ndarray],
    scenario: Scenario | Mapping[str, Any],
    run_info: Mapping[str, Any],
) -> dict[str, Any]:
    """Write a run's output folder: ``report.json``, ``summary.md``, plots, ``cycles.csv``, ``cycles.parquet``.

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
    report = write_report_json(out_dir, cycles, scenario, run_info)
    write_summary(report, out_dir / "summary.md")
    write_plots(cycles, report, out_dir)
    write_cycles_csv(cycles, out_dir / "cycles.csv")
    write_cycles_parquet(cycles, out_dir / "cycles.parquet")
    return report
