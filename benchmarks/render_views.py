"""Render the Rerun viewer's views of a bench recording to PNG files, with matplotlib.

    python benchmarks/render_views.py RRD OUT_DIR [--views valve,events,identification,oil]
                                      [--event-cycle N] [--dpi 100]

A screenshot of the Rerun viewer needs a graphics adapter; these pictures show the same
data instead, read back from the ``.rrd`` file with Rerun's own reader
(``rerun.chunk.RrdReader``), nothing simulated again. Series names and colours are the
ones the recording carries (the static ``SeriesLines`` of `valvebench.rerun_adapter`),
so a legend here reads like the viewer's. Files written, one per group of blueprint tabs:

- ``viewer-valve.png``: the top view (lift and reference, ``sim_time``) with the
  **coils** tab below it, over the three engine cycles around a reference step, and a
  zoom on the event of the step cycle from t1 to the seat;
- ``viewer-events.png``: the **per event** tab (``cycle``), the whole run and a zoom
  around the step;
- ``viewer-identification.png``: the **identification** and **delays** tabs;
- ``viewer-oil.png``: the **oil & supply** tab's oil temperature with the damping and
  lift views through an oil-temperature ramp (only for a recording where the oil
  temperature changes).

By default every view that applies to the recording is written: ``valve`` needs a step
between two closed-loop references, ``oil`` an oil temperature that changes.
docs/viewer.md shows the pictures of ``paper-steps-1200 --cycles 700`` and
``oil-ramp --cycles 800``.
"""

from __future__ import annotations

import argparse
import io
import sys
from collections import defaultdict
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pyarrow as pa  # noqa: E402
from PIL import Image  # noqa: E402
from rerun.chunk import RrdReader  # noqa: E402

VIEWS = ("valve", "events", "identification", "oil")
SCALARS = "Scalars:scalars"

FRAME, SCHEDULE, EST, TRU, CMD = "plant/frame", "cpu2/schedule", "cpu2/estimates", "plant/truth", "cpu1/command"
REF_LIFT = f"{CMD}/ref_lift"

SEATED_MM = 0.02
"""Lift at or below which the valve counts as seated (the sensor's step is 0.015 mm)."""
OPEN_LOOP_SHADE = dict(color="0.93", zorder=0)
RAMP_SHADE = dict(color="#fde8d8", zorder=0)


class Recording:
    """The scalar series of one ``.rrd`` file, read with `rerun.chunk.RrdReader`.

    Parameters
    ----------
    path : path-like
        The recording.

    Attributes
    ----------
    name : str
        The recording's name (``RecordingInfo:name``), or the file name.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.name = self.path.name
        self._batches: dict[str, list[pa.RecordBatch]] = defaultdict(list)
        self._styles: dict[str, tuple[list[str], list[str]]] = {}
        for chunk in RrdReader(self.path).stream().to_chunks():
            entity = chunk.entity_path.lstrip("/")
            batch = chunk.to_record_batch()
            names = batch.schema.names
            if chunk.is_static:
                if "SeriesLines:names" in names:
                    labels = batch.column("SeriesLines:names")[0].as_py() or []
                    colors = [_rgba_hex(c) for c in (batch.column("SeriesLines:colors")[0].as_py() or [])]
                    self._styles[entity] = (labels, colors)
                if "RecordingInfo:name" in names:
                    self.name = batch.column("RecordingInfo:name")[0].as_py()[0]
            elif SCALARS in names:
                self._batches[entity].append(batch)

    def has(self, entity: str) -> bool:
        """Whether the recording holds scalars of ``entity``."""
        return entity in self._batches

    def series(self, entity: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(sim_time in s, cycle, value) of a one-series scalar entity, in time order."""
        batches = self._batches[entity]
        if not batches:
            raise KeyError(f"{self.path} holds no scalars of {entity}")
        t_ns = pa.concat_arrays([b.column("sim_time").cast(pa.int64()) for b in batches]).to_numpy()
        cycle = pa.concat_arrays([b.column("cycle") for b in batches]).to_numpy()
        value = pa.concat_arrays([b.column(SCALARS) for b in batches]).flatten().to_numpy(zero_copy_only=False)
        order = np.argsort(t_ns, kind="stable")
        return t_ns[order] * 1e-9, cycle[order], value[order]

    def per_cycle(self, entity: str) -> tuple[np.ndarray, np.ndarray]:
        """(cycle, value) of a per-event entity, one value per cycle."""
        _, cycle, value = self.series(entity)
        order = np.argsort(cycle, kind="stable")
        return cycle[order], value[order]

    def label(self, entity: str) -> str:
        """The legend label the recording gives ``entity``."""
        return (self._styles.get(entity, ([entity], []))[0] or [entity])[0]

    def color(self, entity: str) -> str | None:
        """The colour the recording gives ``entity`` (None: matplotlib's next)."""
        colors = self._styles.get(entity, ([], []))[1]
        return colors[0] if colors else None


def _rgba_hex(packed: int) -> str:
    """A matplotlib colour from Rerun's packed 0xRRGGBBAA."""
    return f"#{(packed >> 24) & 0xFF:02x}{(packed >> 16) & 0xFF:02x}{(packed >> 8) & 0xFF:02x}"


# -- drawing helpers -----------------------------------------------------------------


def _plot_cycle(ax, rec: Recording, entity: str, *, step: bool = False, **kw) -> None:
    """One per-event series on the cycle axis, in the recording's colour and label."""
    cycle, value = rec.per_cycle(entity)
    kw = {"color": rec.color(entity), "label": rec.label(entity), "lw": 1.2, **kw}
    if step:
        ax.step(cycle, value, where="post", **kw)
    else:
        ax.plot(cycle, value, **kw)


def _truth_style(**kw) -> dict:
    """The plant's truth: a broad grey line under the estimate, as in the viewer."""
    return {"lw": 3.0, "alpha": 0.55, "zorder": 1, **kw}


def _finish(ax, ylabel: str, title: str, *, legend: bool = True, loc: str = "best", ncol: int = 1) -> None:
    ax.set_ylabel(ylabel)
    ax.set_title(title, loc="left", fontsize=10, fontweight="bold")
    ax.grid(True, color="0.85", lw=0.6)
    if legend:
        ax.legend(loc=loc, fontsize=8, ncol=ncol, framealpha=0.85)


def _suptitle(fig, rec: Recording, views: tuple[str, ...], detail: str) -> None:
    """The title every picture carries: which file, which views of the blueprint, what is shown."""
    quoted = [f"“{v}”" for v in views]
    names = quoted[0] if len(quoted) == 1 else f"{', '.join(quoted[:-1])} and {quoted[-1]}"
    fig.suptitle(f"rendered from {rec.path.name} (same data as the Rerun view{'s' if len(views) > 1 else ''} "
                 f"{names})\nrecording “{rec.name}”: {detail}", fontsize=11)


def _save(fig, path: Path, dpi: int) -> Path:
    """Write ``fig`` as a 256-colour PNG."""
    buffer = io.BytesIO()
    fig.savefig(buffer, dpi=dpi)
    plt.close(fig)
    return write_png(Image.open(buffer), path)


def write_png(image: Image.Image, path: Path) -> Path:
    """Write ``image`` as a 256-colour PNG (line plots lose nothing visible; the file shrinks about 3×)."""
    image.convert("RGB").quantize(colors=256, method=Image.Quantize.MEDIANCUT).save(path, optimize=True)
    return path


def _shade_open_loop(axes, rec: Recording) -> None:
    """Grey band over the open-loop identification cycles (closed_loop = 0)."""
    cycle, closed = rec.per_cycle(f"{CMD}/closed_loop")
    open_cycles = cycle[closed < 0.5]
    if open_cycles.size:
        for ax in axes:
            ax.axvspan(open_cycles.min(), open_cycles.max() + 1, **OPEN_LOOP_SHADE)


def _reference_step(rec: Recording, event_cycle: int | None) -> tuple[int, float, float]:
    """(cycle, reference before, after) of the step to draw: the first change between two closed-loop references."""
    cycle, ref = rec.per_cycle(REF_LIFT)
    if event_cycle is not None:
        i = int(np.searchsorted(cycle, event_cycle))
        if i == 0 or i >= cycle.size or cycle[i] != event_cycle:
            raise SystemExit(f"cycle {event_cycle} is not in the recording (cycles {cycle.min()}–{cycle.max()})")
        if not (np.isfinite(ref[i - 1]) and np.isfinite(ref[i])):
            raise SystemExit(f"cycle {event_cycle}: the loop is open on one side (no reference); "
                             "pick a step between two closed-loop references")
        return event_cycle, float(ref[i - 1]), float(ref[i])
    for i in range(1, cycle.size):
        if np.isfinite(ref[i - 1]) and np.isfinite(ref[i]) and ref[i] != ref[i - 1]:
            return int(cycle[i]), float(ref[i - 1]), float(ref[i])
    raise LookupError("no step between two closed-loop references")


# -- views -------------------------------------------------------------------------------


def render_valve(rec: Recording, out: Path, event_cycle: int | None, dpi: int) -> Path:
    """Top view and coils tab over three cycles around a reference step, and a zoom on one event."""
    step_cycle, ref_before, ref_after = _reference_step(rec, event_cycle)
    t_lift, c_lift, lift = rec.series(f"{FRAME}/lift")
    in_window = (c_lift >= step_cycle - 1) & (c_lift <= step_cycle + 1)
    t0, t_end = t_lift[in_window][[0, -1]]

    def window(entity: str) -> tuple[np.ndarray, np.ndarray]:
        t, _, v = rec.series(entity)
        keep = (t >= t0) & (t <= t_end)
        return t[keep], v[keep]

    def held(entity: str) -> tuple[np.ndarray, np.ndarray]:
        """A step series from the last change before the window to its end, drawn with steps-post."""
        t, _, v = rec.series(entity)
        first = max(int(np.searchsorted(t, t0, side="right")) - 1, 0)
        last = int(np.searchsorted(t, t_end, side="right"))
        t, v = t[first:last], v[first:last]
        return np.append(t, t_end), np.append(v, v[-1])

    fig = plt.figure(figsize=(15, 9.4))
    grid = fig.add_gridspec(4, 2, width_ratios=[3, 2], height_ratios=[3, 1.3, 2.2, 1.1],
                            hspace=0.38, wspace=0.18, left=0.06, right=0.985, top=0.89, bottom=0.065)
    ax_lift = fig.add_subplot(grid[0, 0])
    ax_sol = fig.add_subplot(grid[1, 0], sharex=ax_lift)
    ax_coil = fig.add_subplot(grid[2, 0], sharex=ax_lift)
    ax_crank = fig.add_subplot(grid[3, 0], sharex=ax_lift)

    # top view: lift and reference
    t, v = window(f"{FRAME}/lift")
    ax_lift.plot(t, v, color=rec.color(f"{FRAME}/lift"), lw=1.2, label=rec.label(f"{FRAME}/lift"))
    t, v = held(REF_LIFT)
    ax_lift.step(t, v, where="post", color=rec.color(REF_LIFT), lw=1.4, label=rec.label(REF_LIFT))
    starts = [t_lift[np.searchsorted(c_lift, k)] for k in (step_cycle - 1, step_cycle, step_cycle + 1)]
    for k, t_start in zip((step_cycle - 1, step_cycle, step_cycle + 1), starts):
        for ax in (ax_lift, ax_sol, ax_coil, ax_crank):
            ax.axvline(t_start, color="0.6", lw=0.8, ls=":")
        ax_lift.text(t_start + 0.002, 0.93, f"cycle {k}", transform=ax_lift.get_xaxis_transform(),
                     fontsize=8, color="0.35")
    ax_lift.annotate(f"reference {ref_before:.1f} → {ref_after:.1f} mm", xy=(starts[1], ref_after),
                     xytext=(starts[1] + 0.035, (ref_before + ref_after) / 2 + 1.2), fontsize=9,
                     arrowprops=dict(arrowstyle="->", color="0.3"), color="0.2")
    ax_lift.set_ylim(-0.5, max(ref_before, ref_after) + 1.8)
    _finish(ax_lift, "lift [mm]", "valve: lift and reference")
    ax_lift.legend(loc="lower right", bbox_to_anchor=(0.995, 0.63), fontsize=8, framealpha=0.85)

    # coils tab: solenoid edges (two lanes, so the short solenoid-2 pulse is not hidden under solenoid 1)
    for lane, channel in enumerate((1, 2)):
        entity = f"{SCHEDULE}/sol{channel}"
        t, v = held(entity)
        offset = -1.4 * lane
        ax_sol.step(t, v + offset, where="post", color=rec.color(entity), lw=1.4, label=rec.label(entity))
    ax_sol.set_yticks([0, 1, -1.4, -0.4], ["sol 1 off", "sol 1 on", "sol 2 off", "sol 2 on"], fontsize=8)
    ax_sol.set_ylim(-1.65, 1.35)
    # no legend: it would hide the edges; the tick labels name the lanes
    _finish(ax_sol, "command", "coils › solenoid edges: solenoid 1 and 2 commands (0/1, drawn in two lanes)",
            legend=False)

    for entity in (f"{FRAME}/coil1", f"{FRAME}/coil2"):
        t, v = window(entity)
        ax_coil.plot(t, v, color=rec.color(entity), lw=1.0, label=rec.label(entity))
    _finish(ax_coil, "current [A]", "coils › coil currents", loc="upper right", ncol=2)

    t, v = window(f"{FRAME}/crank")
    ax_crank.plot(t, v, color=rec.color(f"{FRAME}/crank"), lw=1.0, label=rec.label(f"{FRAME}/crank"))
    ax_crank.set_yticks([0, 360, 720])
    _finish(ax_crank, "crank [deg]", "coils › crank angle", legend=False)
    ax_crank.set_xlabel("sim_time [s]")
    ax_crank.set_xlim(t0, t_end)
    for ax in (ax_lift, ax_sol, ax_coil):
        ax.tick_params(labelbottom=False)

    zoom_lo, zoom_hi = _render_event_zoom(rec, fig, grid, step_cycle)
    for ax in (ax_lift, ax_sol, ax_coil, ax_crank):
        ax.axvspan(zoom_lo, zoom_hi, color="#fff3c4", zorder=0)
    ax_lift.text(zoom_hi + 0.001, 0.5, "← zoomed on the right", transform=ax_lift.get_xaxis_transform(),
                 fontsize=8, color="0.35")
    _suptitle(fig, rec, ("valve", "coils"),
              f"cycles {step_cycle - 1}–{step_cycle + 1} around the reference step at cycle {step_cycle}; "
              f"right: the event of cycle {step_cycle}, t1 to the seat")
    path = out / "viewer-valve.png"
    return _save(fig, path, dpi)


def _render_event_zoom(rec: Recording, fig, grid, cycle: int) -> tuple[float, float]:
    """Lift and coil currents of one event, t1 (solenoid 1 on) to the seat, with the event's instants.

    Returns the zoomed interval of sim_time, in s.
    """
    edges = {}
    for channel in (1, 2):
        t, c, level = rec.series(f"{SCHEDULE}/sol{channel}")
        mine = c == cycle
        edges[channel] = (t[mine & (level > 0.5)][0], t[mine & (level < 0.5)][0])
    (t1, t5), (t3, _) = edges[1], edges[2]
    detected = {}
    for name in ("delta1_hat", "delta2_hat", "delta1_off_hat"):
        c, v = rec.per_cycle(f"{EST}/{name}")
        detected[name] = float(v[c == cycle][0]) * 1e-3
    t_lift, _, lift = rec.series(f"{FRAME}/lift")
    after = (t_lift > t5) & (lift <= SEATED_MM)
    t_seat = t_lift[after][0]
    lo, hi = t1 - 1.5e-3, t_seat + 2.5e-3

    def window(entity: str) -> tuple[np.ndarray, np.ndarray]:
        t, _, v = rec.series(entity)
        keep = (t >= lo) & (t <= hi)
        return (t[keep] - t1) * 1e3, v[keep]

    ax_zl = fig.add_subplot(grid[0:2, 1])
    ax_zc = fig.add_subplot(grid[2:4, 1], sharex=ax_zl)
    x, v = window(f"{FRAME}/lift")
    ax_zl.plot(x, v, color=rec.color(f"{FRAME}/lift"), lw=1.4, label=rec.label(f"{FRAME}/lift"))
    c, ref = rec.per_cycle(REF_LIFT)
    ax_zl.axhline(float(ref[c == cycle][0]), color=rec.color(REF_LIFT), lw=1.2, label=rec.label(REF_LIFT))
    for entity in (f"{FRAME}/coil1", f"{FRAME}/coil2"):
        x, v = window(entity)
        ax_zc.plot(x, v, color=rec.color(entity), lw=1.2, label=rec.label(entity), marker=".", ms=2.5)

    instants = [("t1", t1, "sol 1 on"), ("t2", t1 + detected["delta1_hat"], "t1 + δ̂1"),
                ("t3", t3, "sol 2 on"), ("t4", t3 + detected["delta2_hat"], "t3 + δ̂2"),
                ("t5", t5, "sol 1 off"), ("t6", t5 + detected["delta1_off_hat"], "t5 + δ̂1,off"),
                ("seat", t_seat, f"lift ≤ {SEATED_MM} mm")]
    for i, (name, t, what) in enumerate(instants):
        x = (t - t1) * 1e3
        for ax in (ax_zl, ax_zc):
            ax.axvline(x, color="0.45", lw=0.8, ls="--")
        ax_zl.text(x, 0.965 - 0.045 * (i % 2), name, transform=ax_zl.get_xaxis_transform(), ha="center",
                   va="top", fontsize=8, color="0.2", bbox=dict(facecolor="white", edgecolor="none", pad=0.5))
    ax_zl.text(0.62, 0.06, "\n".join(f"{n} = {w}" for n, _, w in instants), transform=ax_zl.transAxes,
               ha="right", va="bottom", fontsize=7.5, color="0.3",
               bbox=dict(facecolor="white", edgecolor="0.8", alpha=0.9))

    # the two peaks of each coil: armature starts (end of δ_e), armature arrives (end of δ)
    # label offsets in points (peak 1, peak 2), kept clear of the other coil's labels and the frame
    for entity, t_on, delay, offsets in ((f"{FRAME}/coil1", t1, detected["delta1_hat"], ((0, 9), (-8, -3))),
                                         (f"{FRAME}/coil2", t3, detected["delta2_hat"], ((8, 2), (8, -3)))):
        x, v = window(entity)
        rising = (x >= (t_on - t1) * 1e3) & (x <= (t_on + delay - t1) * 1e3 + 0.2)
        xs, vs = x[rising], v[rising]
        first = next((k for k in range(1, xs.size - 3) if vs[k] >= vs[k - 1] and np.all(vs[k + 1:k + 4] < vs[k])),
                     None)
        second = int(np.argmin(np.abs(xs - (t_on + delay - t1) * 1e3)))
        for k, label, (dx, dy) in ((first, "peak 1", offsets[0]), (second, "peak 2", offsets[1])):
            if k is not None:
                ax_zc.plot(xs[k], vs[k], "o", mfc="none", mec="black", ms=7)
                ax_zc.annotate(label, (xs[k], vs[k]), xytext=(dx, dy), textcoords="offset points", fontsize=7.5,
                               ha="center" if dx == 0 else ("left" if dx > 0 else "right"), va="center")
    ax_zc.text(0.99, 0.97, "two-peak signature: peak 1 = armature starts to move,\n"
               "peak 2 = armature arrives (δ̂ = time from the command)",
               transform=ax_zc.transAxes, ha="right", va="top", fontsize=7.5, color="0.3",
               bbox=dict(facecolor="white", edgecolor="0.8", alpha=0.9))
    ax_zl.set_ylim(-0.3, max(float(np.max(lift[(t_lift >= lo) & (t_lift <= hi)])), ref[c == cycle][0]) * 1.22)
    _finish(ax_zl, "lift [mm]", f"zoom: event of cycle {cycle}", loc="center")
    ax_zl.tick_params(labelbottom=False)
    _finish(ax_zc, "current [A]", "zoom: coil currents (40 µs samples)", loc="center right")
    ax_zc.set_xlabel(f"sim_time − t1 [ms]   (t1 = {t1:.4f} s)")
    ax_zc.set_xlim((lo - t1) * 1e3, (hi - t1) * 1e3)
    return lo, hi


def render_events(rec: Recording, out: Path, event_cycle: int | None, dpi: int) -> Path:
    """The per event tab, the whole run and a zoom around the reference step."""
    try:
        step_cycle, ref_before, ref_after = _reference_step(rec, event_cycle)
        zoom = (step_cycle - 12, step_cycle + 40)
    except LookupError:
        step_cycle, zoom = None, None
    columns = 2 if zoom else 1
    fig, axes = plt.subplots(3, columns, figsize=(15 if zoom else 10, 9.4), squeeze=False, sharex="col",
                             gridspec_kw=dict(height_ratios=[2, 1.3, 2], width_ratios=[3, 2][:columns]))
    fig.subplots_adjust(left=0.06, right=0.985, top=0.89, bottom=0.065, hspace=0.25, wspace=0.16)
    for col in range(columns):
        ax_lift, ax_err, ax_lag = axes[:, col]
        _plot_cycle(ax_lift, rec, f"{TRU}/lift", **_truth_style())
        _plot_cycle(ax_lift, rec, f"{EST}/lift", lw=1.0)
        _plot_cycle(ax_lift, rec, REF_LIFT, step=True, lw=1.3)
        _plot_cycle(ax_err, rec, f"{CMD}/lift_error", lw=1.0)
        ax_err.axhline(0, color="0.5", lw=0.8)
        for name in ("total", "feedforward", "proportional", "integral"):
            _plot_cycle(ax_lag, rec, f"{CMD}/lag/{name}", lw=1.6 if name == "total" else 1.1)
        _plot_cycle(ax_lag, rec, f"{CMD}/closed_loop", step=True, lw=1.0, ls="--")
        _shade_open_loop(axes[:, col], rec)
        where = "whole run" if col == 0 else f"zoom on cycles {zoom[0]}–{zoom[1]}"
        _finish(ax_lift, "lift [mm]", f"per event › lift per event ({where})", loc="lower right", ncol=3)
        _finish(ax_err, "error [mm]", "per event › lift error (reference − measured)", loc="lower right")
        _finish(ax_lag, "lag [ms]", "per event › lag command Δt_s and its parts", loc="center right", ncol=2)
        ax_lag.set_xlabel("cycle")
        if col == 1:
            for ax in axes[:, col]:
                ax.set_xlim(*zoom)
            for ax in (ax_lift, ax_err, ax_lag):  # the whole-run column carries the legends
                ax.get_legend().remove()
            for entity, ax in ((f"{EST}/lift", ax_lift), (f"{CMD}/lift_error", ax_err),
                               (f"{CMD}/lag/total", ax_lag)):
                cycle, value = rec.per_cycle(entity)
                keep = (cycle >= zoom[0]) & (cycle <= zoom[1])
                ax.plot(cycle[keep], value[keep], ".", color=rec.color(entity), ms=4)
            err_c, err = rec.per_cycle(f"{CMD}/lift_error")
            keep = (err_c >= zoom[0]) & (err_c <= zoom[1]) & np.isfinite(err)
            ax_err.set_ylim(np.min(err[keep]) - 0.2, np.max(err[keep]) + 0.2)
            ax_lift.annotate(f"reference {ref_before:.1f} → {ref_after:.1f} mm at cycle {step_cycle}",
                             xy=(step_cycle, ref_after), xytext=(step_cycle + 6, (ref_before + ref_after) / 2),
                             fontsize=9, arrowprops=dict(arrowstyle="->", color="0.3"))
        else:
            _, err = rec.per_cycle(f"{CMD}/lift_error")
            finite = err[np.isfinite(err)]
            ax_err.set_ylim(finite.min() - 0.35, finite.max() + 0.15)
    detail = f"reference step at cycle {step_cycle}" if step_cycle is not None else "no reference step"
    _suptitle(fig, rec, ("per event",), f"one value per engine cycle (cycle timeline); {detail}; "
              "grey band: open-loop identification cycles")
    path = out / "viewer-events.png"
    return _save(fig, path, dpi)


def render_identification(rec: Recording, out: Path, dpi: int) -> Path:
    """The identification tab (ζ̂ against ζ, convergence) beside the delays tab (δ̂ against δ)."""
    fig, axes = plt.subplots(3, 2, figsize=(15, 9.4), sharex=True,
                             gridspec_kw=dict(height_ratios=[2, 2, 1]))
    fig.subplots_adjust(left=0.06, right=0.985, top=0.89, bottom=0.065, hspace=0.25, wspace=0.14)
    for ax, side in ((axes[0, 0], "open"), (axes[1, 0], "close")):
        _plot_cycle(ax, rec, f"{TRU}/zeta_{side}", **_truth_style())
        _plot_cycle(ax, rec, f"{EST}/zeta_{side}_hat", lw=1.3)
        symbol = "o" if side == "open" else "c"
        _finish(ax, f"ζ_{symbol} [–]", f"identification › {'opening' if side == 'open' else 'closing'} "
                f"damping ζ_{symbol}", loc="upper right")
    ax = axes[2, 0]
    _plot_cycle(ax, rec, f"{EST}/zeta_open_converged", step=True, lw=1.6)
    _plot_cycle(ax, rec, f"{EST}/zeta_close_converged", step=True, lw=1.2, ls="--")
    ax.set_ylim(-0.15, 1.3)
    ax.set_yticks([0, 1])
    _finish(ax, "flag (0/1)", "identification › converged", loc="center right")
    for ax, (name, what) in zip(axes[:, 1], (("delta1", "δ1: solenoid 1 on delay"),
                                               ("delta2", "δ2: solenoid 2 delay"),
                                               ("delta1_off", "δ1,off: solenoid 1 off delay"))):
        _plot_cycle(ax, rec, f"{TRU}/{name}", **_truth_style())
        _plot_cycle(ax, rec, f"{EST}/{name}_hat", lw=0.9)
        _, truth = rec.per_cycle(f"{TRU}/{name}")
        _, hat = rec.per_cycle(f"{EST}/{name}_hat")
        error_us = np.abs(hat - truth) * 1e3
        both = np.concatenate([truth, hat])
        low, high = np.nanmin(both), np.nanmax(both)
        ax.set_ylim(low - 0.22 * (high - low), high + 0.22 * (high - low))  # room for the legend and the note
        ax.text(0.01, 0.05, f"|detected − true|: median {np.nanmedian(error_us):.0f} µs, "
                f"max {np.nanmax(error_us):.0f} µs", transform=ax.transAxes, fontsize=8, color="0.25",
                bbox=dict(facecolor="white", edgecolor="0.8", alpha=0.9))
        _finish(ax, "delay [ms]", f"delays › {what}", loc="upper right", ncol=2)
    for ax in axes.flat:
        _shade_open_loop([ax], rec)
    for ax in axes[-1]:
        ax.set_xlabel("cycle")
    _suptitle(fig, rec, ("identification", "delays"),
              "per engine cycle; estimates in colour, the plant's truth in grey, open-loop cycles shaded")
    path = out / "viewer-identification.png"
    return _save(fig, path, dpi)


def _oil_changes(rec: Recording) -> bool:
    if not rec.has(f"{TRU}/oil_temp"):
        return False
    _, oil = rec.per_cycle(f"{TRU}/oil_temp")
    return bool(np.nanmax(oil) - np.nanmin(oil) > 1.0)


def render_oil(rec: Recording, out: Path, dpi: int) -> Path:
    """Oil temperature, true and estimated damping, lift against the reference and the lag, per cycle."""
    fig, axes = plt.subplots(4, 1, figsize=(13, 10.5), sharex=True,
                             gridspec_kw=dict(height_ratios=[1.2, 2, 2, 1.6]))
    fig.subplots_adjust(left=0.07, right=0.98, top=0.9, bottom=0.055, hspace=0.22)
    ax_oil, ax_zeta, ax_lift, ax_lag = axes
    cycle, oil = rec.per_cycle(f"{TRU}/oil_temp")
    changing = np.flatnonzero(np.abs(np.diff(oil)) > 1e-6)
    ramp = (cycle[changing[0]], cycle[changing[-1] + 1]) if changing.size else None

    _plot_cycle(ax_oil, rec, f"{TRU}/oil_temp", lw=1.6)
    _finish(ax_oil, "oil [°C]", "oil & supply › oil temperature", loc="lower right")

    for side, symbol, shade in (("open", "o", "#9ecae1"), ("close", "c", None)):
        _plot_cycle(ax_zeta, rec, f"{TRU}/zeta_{side}", **_truth_style(ls="-" if side == "close" else (0, (4, 2))))
        kw = {"lw": 1.3}
        if shade:
            kw["color"] = shade
        _plot_cycle(ax_zeta, rec, f"{EST}/zeta_{side}_hat", **kw)
    _finish(ax_zeta, "ζ [–]", "identification › damping: ζ̂_c (blue) and ζ̂_o (light blue) against the true "
            "ζ_c (grey) and ζ_o (grey, dashed)", loc="upper right", ncol=2)

    _plot_cycle(ax_lift, rec, f"{TRU}/lift", **_truth_style())
    _plot_cycle(ax_lift, rec, f"{EST}/lift", lw=0.9)
    _plot_cycle(ax_lift, rec, REF_LIFT, step=True, lw=1.4)
    c_ref, ref = rec.per_cycle(REF_LIFT)
    closed_ref = ref[np.isfinite(ref)]
    if closed_ref.size:
        level = float(np.median(closed_ref))
        ax_lift.axhspan(level - 0.5, level + 0.5, color="#fbd5d5", alpha=0.6, zorder=0.5, label="reference ± 0.5 mm")
        ax_lift.set_ylim(level - 1.6, level + 1.0)
    _finish(ax_lift, "lift [mm]", "per event › lift per event", loc="lower right", ncol=4)

    for name in ("total", "feedforward", "integral"):
        _plot_cycle(ax_lag, rec, f"{CMD}/lag/{name}", lw=1.5 if name == "total" else 1.1)
    _finish(ax_lag, "lag [ms]", "per event › lag command Δt_s, feedforward and I part", loc="upper right", ncol=3)
    _, lag = rec.per_cycle(f"{CMD}/lag/total")
    ax_lag.set_ylim(0, np.nanmax(lag) * 1.3)
    ax_lag.set_xlabel("cycle")

    _shade_open_loop(axes, rec)
    if ramp:
        ax_oil.axvspan(*ramp, **RAMP_SHADE)
        for ax in axes:
            for edge in ramp:
                ax.axvline(edge, color="#e6550d", lw=0.9, ls="--")
        ax_oil.text((ramp[0] + ramp[1]) / 2, 0.82, f"oil ramp, cycles {ramp[0]}–{ramp[1]}",
                    transform=ax_oil.get_xaxis_transform(), ha="center", fontsize=9, color="0.3")
    _suptitle(fig, rec, ("oil & supply", "identification", "per event"),
              "per engine cycle through the oil-temperature ramp; open-loop cycles grey, the ramp between "
              "the dashed lines")
    path = out / "viewer-oil.png"
    return _save(fig, path, dpi)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("rrd", type=Path, help="the recording (recording.rrd of valvebench run)")
    parser.add_argument("out_dir", type=Path, help="folder for the PNG files")
    parser.add_argument("--views", default=None,
                        help=f"comma-separated subset of {','.join(VIEWS)} (default: every view that applies)")
    parser.add_argument("--event-cycle", type=int, default=None,
                        help="cycle of the reference step to show (default: the first closed-loop step)")
    parser.add_argument("--dpi", type=int, default=100)
    args = parser.parse_args(argv)
    views = VIEWS if args.views is None else tuple(v.strip() for v in args.views.split(","))
    unknown = set(views) - set(VIEWS)
    if unknown:
        parser.error(f"unknown views {sorted(unknown)}; choose from {', '.join(VIEWS)}")
    rec = Recording(args.rrd)
    args.out_dir.mkdir(parents=True, exist_ok=True)
    explicit = args.views is not None
    for view in views:
        if view == "valve":
            try:
                path = render_valve(rec, args.out_dir, args.event_cycle, args.dpi)
            except LookupError as exc:
                if explicit:
                    raise SystemExit(f"valve: {exc}") from exc
                print(f"skipped valve: {exc}")
                continue
        elif view == "events":
            path = render_events(rec, args.out_dir, args.event_cycle, args.dpi)
        elif view == "identification":
            path = render_identification(rec, args.out_dir, args.dpi)
        else:
            if not _oil_changes(rec):
                if explicit:
                    raise SystemExit("oil: the oil temperature does not change in this recording")
                print("skipped oil: the oil temperature does not change")
                continue
            path = render_oil(rec, args.out_dir, args.dpi)
        print(f"{path} ({path.stat().st_size / 1024:.0f} KB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
