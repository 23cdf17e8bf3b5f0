"""The paper-style plots of a run (matplotlib, drawn off screen)."""

from __future__ import annotations

from collections.abc import Callable, Collection, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from valvebench.report.metrics import (
    CONVERGED_FRACTION,
    REF_TOLERANCE_MM,
    STEADY_STATE_FROM_INDEX,
    WITHIN_MM,
    group_view,
    measured,
    segments,
    sigma3,
    statistics_window,
    zeta_convergence,
)

HISTOGRAMS_PNG, STEP_RESPONSE_PNG, ZETA_PNG, OIL_PNG, TIMING_PNG = PLOT_FILES = (
    "lift_histograms.png", "step_response.png", "zeta_convergence.png", "oil_temperature.png", "timing.png")
"""The plots `write_plots` draws, in its order."""
PLOT_SHARES = ((HISTOGRAMS_PNG, ZETA_PNG), (STEP_RESPONSE_PNG, OIL_PNG, TIMING_PNG))
"""The plots split in two of about equal work, for two processes to draw at once."""
HISTOGRAM_SKIP_CYCLES = 20
"""Open-loop cycles of each group left out of the histograms while ζ̂ and the rig settle."""

ZETA_PLOT_CYCLES = 150
"""Cycles of group 0 shown in the ζ̂ convergence plot."""

OIL_VARIATION_C = 1.0
"""The oil-temperature plot is drawn when group 0's oil temperature spans more than this."""

MARGINS_IN = {"left": 0.85, "right": 0.15, "bottom": 0.6, "top": 0.47}
"""The plots' margins in inches, fixed: what matplotlib's ``tight_layout`` chose for their labels, with the
widest tick labels seen (5000 r/min) on the left. Working them out at every plot took a third of the plots'
time; a suptitle's further line and axes titles add `LINE_IN` each at the top."""
LINE_IN = 0.2
"""The height of a line of title text, inches."""


def write_plots(
    cycles: Mapping[str, np.ndarray], report: Mapping[str, Any], out_dir: str | Path,
    attempt: Callable[[str, Callable[[], None]], None] | None = None, names: Collection[str] | None = None,
) -> list[Path]:
    """Draw the paper-style plots of a run as PNG files.

    ``lift_histograms.png`` (Figs. 12-13), ``step_response.png`` (Figs. 15-16, when
    group 0 has closed-loop cycles), ``zeta_convergence.png`` (Fig. 14) and
    ``oil_temperature.png`` (when group 0's oil temperature spans more than 1 °C),
    ``timing.png`` (when group 0 has timing references);
    a plot without data is skipped.

    Parameters
    ----------
    cycles : Mapping of str to numpy.ndarray
        The per-cycle columns the report was computed from.
    report : Mapping
        As returned by :func:`compute_report`.
    out_dir : str or Path
        Existing folder the files are written to.
    attempt : callable or None
        ``attempt(name, write)`` writes each file (`write_outputs` goes on past a file
        that cannot be written); by default each is written directly.
    names : collection of str or None
        Draw only these of `PLOT_FILES`; None: every one.

    Returns
    -------
    list of Path
        The files written, in the order above.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    group0 = group_view(cycles, 0)
    identification_cycles = report["scenario"]["identification"]["cycles"]
    window_cycles = report["scenario"].get("statistics", {}).get("cycles")
    drawers = (
        (HISTOGRAMS_PNG, lambda: _plot_histograms(plt, cycles, window_cycles)),
        (STEP_RESPONSE_PNG, lambda: _plot_step_response(plt, group0)),
        (ZETA_PNG, lambda: _plot_zeta(plt, group0, identification_cycles)),
        (OIL_PNG, lambda: _plot_oil(plt, group0)),
        (TIMING_PNG, lambda: _plot_timing(plt, group0)),
    )
    written = []
    for name, draw in drawers:
        if names is not None and name not in names:
            continue
        figure = draw()
        if figure is None:
            continue
        try:
            if attempt is None:
                figure.savefig(out_dir / name, dpi=100)
            else:
                attempt(name, lambda: figure.savefig(out_dir / name, dpi=100))
        finally:
            plt.close(figure)
        if (out_dir / name).exists():
            written.append(out_dir / name)
    return written


def _histogram_samples(
    cycles: Mapping[str, np.ndarray], window_cycles: int | None
) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """The paper's histogram samples: (label, lift (mm), lift integral / its mean) per side.

    Open loop: the open-loop cycles from ``HISTOGRAM_SKIP_CYCLES`` on. Closed loop: the
    steady-state cycles of the levels at 9 mm, or else at the reference with the most
    such cycles. In a statistics run (``window_cycles`` set) a group's statistics window
    is its sample on the side of its loop mode, as in the groups table. As in the
    paper, each side shows the group with the largest lift 3σ (the groups' means
    differ, so pooling them would overstate the spread). A side without a measured
    lift is left out.
    """
    open_sides, closed_sides = [], []
    for group in np.unique(np.asarray(cycles["group"])):
        view = group_view(cycles, int(group))
        closed = np.asarray(view["closed_loop"], dtype=bool)
        open_rows = ~closed & (view["cycle"] >= HISTOGRAM_SKIP_CYCLES)
        steady_rows = np.zeros(len(closed), dtype=bool)
        for start, stop in segments(view):
            steady_rows[start + STEADY_STATE_FROM_INDEX : stop] = True
        if window_cycles is not None:
            window_rows = np.zeros(len(closed), dtype=bool)
            window_rows[statistics_window(len(closed), window_cycles)] = True
            if not closed[window_rows].any():
                open_rows = window_rows
            elif closed[window_rows].all():
                steady_rows = window_rows & np.isfinite(view["ref_mm"])
        open_sides.append((int(group), view, open_rows & measured(view, "lift_mm")))
        closed_sides.append((int(group), view, steady_rows & measured(view, "lift_mm")))
    samples = [_worst_group("open loop", open_sides)]
    closed_refs_mm = np.concatenate([view["ref_mm"][rows] for _, view, rows in closed_sides])
    if len(closed_refs_mm):
        refs_mm, counts = np.unique(np.round(closed_refs_mm, 6), return_counts=True)
        ref_mm = 9.0 if 9.0 in refs_mm else float(refs_mm[np.argmax(counts)])
        at_ref = [
            (group, view, rows & (np.abs(view["ref_mm"] - ref_mm) < REF_TOLERANCE_MM))
            for group, view, rows in closed_sides
        ]
        samples.append(_worst_group(f"closed loop at {ref_mm:g} mm", at_ref))
    return [sample for sample in samples if sample is not None]


def _worst_group(
    label: str, sides: list[tuple[int, Mapping[str, np.ndarray], np.ndarray]]
) -> tuple[str, np.ndarray, np.ndarray] | None:
    """The measured lift and normalised lift integral of the group whose lift 3σ is largest."""
    candidates = [(group, view, rows) for group, view, rows in sides if rows.any()]
    if not candidates:
        return None
    group, view, rows = max(candidates, key=lambda side: sigma3(side[1]["lift_mm"][side[2]]) or 0.0)
    area_mm_ms = view["area_mm_ms"][rows & measured(view, "area_mm_ms")]
    taken = view["cycle"][rows]
    label = f"{label}, cycles {int(taken.min())}–{int(taken.max())}"
    if len(sides) > 1:
        label = f"{label} of group {group} (largest 3σ of {len(sides)})"
    return label, view["lift_mm"][rows], area_mm_ms / np.mean(area_mm_ms) if len(area_mm_ms) else area_mm_ms


def _plot_histograms(plt: Any, cycles: Mapping[str, np.ndarray], window_cycles: int | None) -> Any:
    samples = _histogram_samples(cycles, window_cycles)
    if not samples:
        return None
    figure, (lift_axes, area_axes) = plt.subplots(1, 2, figsize=(11, 4.5))
    panels = (
        (lift_axes, 1, "mm", 1.0, "peak lift (mm)", "Lift"),
        (area_axes, 2, "%", 100.0, "lift integral over the open period / its mean (–)", "Lift integral"),
    )
    for axes, column, unit, scale, x_label, title in panels:
        data_sets = [(sample[0], sample[column]) for sample in samples if len(sample[column])]
        if data_sets:
            bins = np.histogram_bin_edges(np.concatenate([data for _, data in data_sets]), bins=30)
            for label, data in data_sets:
                spread = sigma3(data)
                sigma_text = f"3σ = {spread * scale:.2f} {unit}" if spread is not None else "3σ: n < 2"
                # densities: the two samples may differ in size (40 identification cycles against
                # hundreds of closed-loop ones), and raw counts would make the larger look wider
                axes.hist(data, bins=bins, alpha=0.55, density=True, histtype="stepfilled",
                          label=f"{label}\n(n = {len(data)}, {sigma_text})")
            axes.legend(fontsize=7)
        axes.set_xlabel(x_label)
        axes.set_ylabel("share of the sample's cycles (density)")
        axes.set_title(title)
    sizes = [len(sample[1]) for sample in samples]
    like_for_like = max(sizes) <= 2 * min(sizes)
    figure.suptitle("Lift histograms of the samples named in the legends (cf. paper Figs. 12–13)"
                    + ("" if like_for_like else f"\nnot like for like: {' against '.join(map(str, sizes))} cycles,"
                       " over different lengths of time (slow drift widens the longer one)"), fontsize=10)
    _lay_out(figure, title_lines=1 if like_for_like else 2, axes_titles=True)
    return figure


def _plot_step_response(plt: Any, view: Mapping[str, np.ndarray]) -> Any:
    if not np.any(view["closed_loop"]):
        return None
    cycle = view["cycle"]
    figure, (lift_axes, error_axes, lag_axes) = plt.subplots(3, 1, figsize=(12, 8), sharex=True)
    lift_axes.plot(cycle, view["lift_mm"], lw=0.8, label="measured lift")
    lift_axes.step(cycle, view["ref_mm"], where="post", color="k", ls="--", lw=1.0, label="reference")
    lift_axes.set_ylabel("lift (mm)")
    lift_axes.legend(fontsize=8)
    error_axes.plot(cycle, view["error_mm"], lw=0.8)
    for bound_mm in (-WITHIN_MM, WITHIN_MM):
        error_axes.axhline(bound_mm, color="grey", ls=":", lw=0.8)
    error_axes.set_ylabel("ref − lift (mm)")
    lags = (("lag_ms", "lag command Δt_s"), ("lag_ff_ms", "feedforward"), ("lag_i_ms", "integral"))
    for name, label in lags:
        lag_axes.plot(cycle, view[name], lw=0.8, label=label)
    lag_axes.set_ylabel("solenoid lag (ms)")
    lag_axes.set_xlabel("engine cycle")
    lag_axes.legend(fontsize=8)
    figure.suptitle("Step responses, group 0 (cf. paper Figs. 15–16)")
    _lay_out(figure)
    return figure


def _plot_zeta(plt: Any, view: Mapping[str, np.ndarray], identification_cycles: int) -> Any:
    shown = slice(0, ZETA_PLOT_CYCLES)
    cycle = view["cycle"][shown]
    if not len(cycle):
        return None
    figure, all_axes = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    for axes, key, name in zip(all_axes, ("zeta_o", "zeta_c"), ("ζ_o (opening)", "ζ_c (closing)")):
        estimate = view[f"{key}_hat"]
        axes.plot(cycle, estimate[shown], label="estimate ζ̂")
        axes.plot(cycle, view[f"{key}_true"][shown], ls="--", color="k", lw=1.0, label="truth")
        convergence = zeta_convergence(estimate, view[f"{key}_converged"], identification_cycles, name)
        count, final = convergence.cycles, convergence.final
        if count is not None:
            half_width = CONVERGED_FRACTION * abs(estimate[0] - final)
            phase = cycle[cycle < identification_cycles]
            axes.fill_between(phase, final - half_width, final + half_width, color="tab:green", alpha=0.2,
                              label="90 % band")
            axes.axvline(count - 1, color="tab:green", ls=":", lw=1.0, label=f"converged: {count} cycles")
        axes.axvline(identification_cycles - 0.5, color="grey", lw=0.8)
        axes.set_ylabel(f"{name} (–)")
        axes.legend(fontsize=8)
    all_axes[-1].set_xlabel("engine cycle (identification ends at the grey line)")
    figure.suptitle("Damping-ratio identification, group 0 (cf. paper Fig. 14)")
    _lay_out(figure)
    return figure


def _plot_timing(plt: Any, view: Mapping[str, np.ndarray]) -> Any:
    """Opening and closing angle against their references, the engine speed beneath."""
    if not np.any(np.isfinite(view["ref_open_deg"])):
        return None
    cycle = view["cycle"]
    saturated = np.asarray(view["timing_saturated"], dtype=bool)
    figure, (open_axes, close_axes, speed_axes) = plt.subplots(3, 1, figsize=(12, 8), sharex=True)
    for axes, edge, name in ((open_axes, "open", "opening"), (close_axes, "close", "closing")):
        axes.plot(cycle, view[f"{edge}_deg"], lw=0.8, label=f"measured {name} angle")
        axes.step(cycle, view[f"ref_{edge}_deg"], where="post", color="k", ls="--", lw=1.0, label="reference")
        if saturated.any():
            axes.plot(cycle[saturated], view[f"{edge}_deg"][saturated], "x", color="tab:red", ms=4,
                      label="a timing loop at its limit")
        axes.set_ylabel(f"{name} (crank °)")
        axes.legend(fontsize=8, loc="upper right")
    speed_axes.plot(cycle, view["rpm"], color="tab:brown")
    speed_axes.set_ylabel("engine speed (r/min)")
    speed_axes.set_xlabel("engine cycle")
    figure.suptitle("Valve timing against its references, group 0 (the paper shows no timing results)")
    _lay_out(figure)
    return figure


def _plot_oil(plt: Any, view: Mapping[str, np.ndarray]) -> Any:
    oil_c = view["oil_temp_c"]
    finite = oil_c[np.isfinite(oil_c)]
    if not len(finite) or np.ptp(finite) <= OIL_VARIATION_C:
        return None
    cycle = view["cycle"]
    figure, (oil_axes, lift_axes, zeta_axes) = plt.subplots(3, 1, figsize=(11, 7.5), sharex=True)
    oil_axes.plot(cycle, oil_c, color="tab:red")
    oil_axes.set_ylabel("oil temperature (°C)")
    lift_axes.plot(cycle, view["lift_mm"], lw=0.8, label="measured lift")
    lift_axes.step(cycle, view["ref_mm"], where="post", color="k", ls="--", lw=1.0, label="reference")
    lift_axes.set_ylabel("lift (mm)")
    lift_axes.legend(fontsize=8)
    zeta_axes.plot(cycle, view["zeta_c_hat"], label="estimate ζ̂_c")
    zeta_axes.plot(cycle, view["zeta_c_true"], ls="--", color="k", lw=1.0, label="truth")
    zeta_axes.set_ylabel("ζ_c (–)")
    zeta_axes.set_xlabel("engine cycle")
    zeta_axes.legend(fontsize=8)
    figure.suptitle("Oil temperature, lift and closing damping, group 0 (no counterpart in the paper)")
    _lay_out(figure)
    return figure


def _lay_out(figure: Any, title_lines: int = 1, axes_titles: bool = False) -> None:
    """Place the axes within `MARGINS_IN`, with room for ``title_lines`` of suptitle (and axes titles)."""
    width, height = figure.get_size_inches()
    top = MARGINS_IN["top"] + LINE_IN * (title_lines - 1 + axes_titles)
    figure.subplots_adjust(left=MARGINS_IN["left"] / width, right=1 - MARGINS_IN["right"] / width,
                           bottom=MARGINS_IN["bottom"] / height, top=1 - top / height, wspace=0.17, hspace=0.12)
