"""Batch-run reports: ``report.json``, ``summary.md``, plots and ``cycles.csv``.

One concern a module: `metrics` computes every figure (pure), `paper` holds the paper's
results as data, `markdown` writes the summary, `plots` draws the figures, `files` writes
the output folder. ``docs/report.md`` documents every field and plot.
"""

from valvebench.report.files import OutputsNotWritten, write_cycles_csv, write_cycles_parquet, write_outputs, write_report_json
from valvebench.report.markdown import expectation_lines, run_warnings, write_summary
from valvebench.report.metrics import REPORT_VERSION, compute_report, json_clean
from valvebench.report.paper import paper_figures, paper_max_ss_abs_error_mm
from valvebench.report.plots import write_plots

__all__ = [
    "OutputsNotWritten", "REPORT_VERSION", "compute_report", "expectation_lines", "json_clean", "paper_figures",
    "paper_max_ss_abs_error_mm", "run_warnings", "write_cycles_csv", "write_cycles_parquet", "write_outputs",
    "write_plots", "write_report_json", "write_summary",
]
