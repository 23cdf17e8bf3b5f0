"""The one adapter to Rerun: bench messages in, Rerun recordings and a live stream out.

Nothing else in the project imports ``rerun``; this module imports it only when a
`RerunTracer` is made, so `NullTracer` (the default of the batch runner) costs
neither the import nor any logging.

A tracer receives every message of the bench as it flows, as
``on_message(topic_name, msg)``: the very objects of ``common.messages`` (frames,
truths, schedules, estimates, commands, injections, acks) and the plain maps of
the ``stats`` topic. `RerunTracer` sends them to up to two streams of one recording
(same application and recording id):

- a **file** (``.rrd``), in the *file layout*: one entity per quantity, mirroring the
  topics (``plant/frame/lift``, ``cpu2/estimates/zeta_close_hat``, ``plant/truth/oil_temp``,
  ``cpu1/command/lag/integral``, ``stats/cpu2/latency/frame_exec``, …; docs/viewer.md
  lists them). Frames go in at every 40 µs sample (``rrd_full_rate``) or compact: the
  lift, the solenoid read-backs and the crank angle by the knots of their polyline
  (`polyline_knots`: the ends of every flat or straight stretch, which draw the very
  same line, and every sample in between), the coil currents and the supply pressure,
  sensor noise about a slow signal at 40 µs, by their envelope below;
- a **live viewer** (a gRPC address), in the *live layout* (`LIVE_PLOTS`): an entity per
  live view holding the series it shows (``plant/frame/valve``: lift and reference from the
  40 µs grid reduced to its envelope; ``event/lift``: measured and true lift and reference,
  one row per engine cycle; …), sent once a batch. The web viewer takes in messages for a
  fixed slice of each frame it draws, and on this project's machine it draws between 0.2
  and 1 frame a second (software WebGL): a message per quantity (about 300 a second) left
  it ever further behind; six a second it takes in. Its sends go through a bounded queue
  on a thread of their own (`_LiveSender`), so a viewer that is slow or gone loses frames
  of the picture and never holds up the file or the bridge.

The envelope (`envelope`): per bucket of samples (2 ms), the least and the greatest
sample of each series, in the order they came, as two rows at two of the bucket's own
ticks. Peaks survive exactly; the shape is kept to the bucket.

Timelines: ``sim_time`` (a duration, simulated seconds of the 40 µs tick grid),
``cycle`` (a sequence, the engine cycle) and, for frame samples, ``crank_third_deg``
(the absolute crank angle since the start in 1/3°, so that it never goes back; the angle
within the cycle is the series ``plant/frame/crank``).

Each stream carries a blueprint (`blueprint`): an overview tab (valve lift against the
reference, lift per event, closing damping, oil temperature, operator log) and tabs of
details, every plot with its own axis range; every series asks for min/max aggregation, so
that zoomed out it keeps its peaks; a file's views open on the whole run, the live views
on windows that follow the newest data.
"""

from __future__ import annotations

import collections
import logging
import math
import os
import re
import sys
import threading
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol
from urllib.parse import quote

import numba
import numpy as np

from common.messages import Ack, EventCommand, EventEstimates, Frame, GroundTruth, Injection, SolenoidSchedule
from common.quantities import shown
from common.timebase import TICK_NS, TICK_S
from common.topics import TOPICS

log = logging.getLogger(__name__)

APPLICATION_ID = "valvebench"
"""Rerun application id of every bench recording (the blueprint is kept per application)."""

SIM_TIME = "sim_time"
"""Timeline of simulated time (duration, seconds of the 40 µs grid)."""
CYCLE = "cycle"
"""Timeline of the engine cycle (sequence)."""
CRANK = "crank_third_deg"
"""Timeline of the frame samples in crank angle: absolute since the start, in 1/3° (CPU1's
output resolution), so that it only grows; crank angle in the cycle is the series
``plant/frame/crank``."""

FRAME_ROOT = TOPICS["frame"].suffix
TRUTH_ROOT = TOPICS["truth"].suffix
SCHEDULE_ROOT = TOPICS["schedule"].suffix
ESTIMATES_ROOT = TOPICS["estimates"].suffix
COMMAND_ROOT = TOPICS["command"].suffix
OPERATOR_ROOT = "operator"
STATS_ROOT = "stats"
EVENT_ROOT = "event"
"""Live layout: one row per engine cycle with its estimates, truth and command."""

REF_LIFT = f"{COMMAND_ROOT}/ref_lift"
"""File layout: the lift reference in force, stepped at every cycle start seen in the frames."""

ENVELOPE_BUCKET_TICKS = 50
"""Frame samples per envelope bucket: 2 ms of 40 µs ticks, so 500 buckets across the live view's
one-second window (about a point per pixel column), and half the data of 1 ms buckets."""
FILE_BATCH_S = 5.0
"""Simulated seconds of frames a file-only tracer buffers per send (about 6 MB of frame columns):
at 0.25 s the SDK's per-call cost, some 50 sends a batch, took two thirds of a recorded run."""
LIVE_BATCH_S = 1.0
"""Simulated seconds between two sends to a live viewer (two messages each). A viewer that draws a frame
every few seconds (software WebGL on a loaded machine) keeps up with larger, fewer messages: at 0.5 s it
fell ever further behind where at 2 s it held within a few seconds."""
LIVE_FAST_WINDOW_S = 5.0
"""Live layout: the 40 µs traces show the last 5 s. (Following the newest data at the one frame
a second software WebGL draws, the web viewer leaves out the oldest 1 to 3 s of a view's
window: a 1 s window showed nothing, 5 s shows the last 2 to 4 s, 20 to 40 events at 1200 r/min.)"""
LIVE_EVENT_WINDOW_S = 60.0
"""Live layout: the per-event plots show the last minute."""
LIVE_QUEUE_ITEMS = 48
"""Sends the live queue holds (about 3 s of the bench) before it drops the oldest frames."""
LIVE_STATS_EVERY = 10
"""The live viewer gets every 10th statistics map of a service (each service sends one a second)."""
SERVER_MEMORY_LIMIT = "512KiB"
"""History the live viewer's gRPC server keeps for a browser that connects late (about five seconds
of the live stream); a late viewer gets the newest first."""
VIEWER_MEMORY_LIMIT = "1GiB"
"""Memory limit of a spawned native viewer (it drops the oldest data beyond it; Rerun's web
viewer has its own fixed limit of about 2.3 GB)."""

_MAX_PENDING_ROWS = 4096
"""Per-event rows sent at once even when no frames arrive to push them out."""
_KEEP_CYCLES = 32
"""Cycles of references and cycle-start times kept for late commands and live sends."""

PALETTE: dict[str, tuple[int, int, int]] = {
    "blue": (31, 119, 180), "orange": (255, 127, 14), "green": (44, 160, 44), "red": (214, 39, 40),
    "purple": (148, 103, 189), "grey": (127, 127, 127), "brown": (140, 86, 75), "pink": (227, 119, 194),
}
"""Series colours by name; estimates in colour, the plant's truth in grey."""


@dataclass(frozen=True)
class Series:
    """One quantity of a recording.

    Parameters
    ----------
    entity : str
        Its entity in the file layout (``plant/frame/lift``).
    label : str
        Legend label, with the unit.
    color : str
        A name of `PALETTE`.
    step : bool
        Drawn as steps: the value holds until the next change.
    noisy : bool
        A 40 µs trace that is sensor noise about a slow signal: a compact file keeps its
        `envelope` (the others keep their `polyline_knots`).
    """

    entity: str
    label: str
    color: str
    step: bool = False
    noisy: bool = False


def _series(root: str, *specs: tuple[str, str, str]) -> tuple[Series, ...]:
    return tuple(Series(f"{root}/{name}", label, color) for name, label, color in specs)


SOLENOID_SERIES = (Series(f"{FRAME_ROOT}/sol1", "solenoid 1 command, read back (0/1)", "orange", step=True),
                   Series(f"{FRAME_ROOT}/sol2", "solenoid 2 command, read back (0/1)", "green", step=True))
"""The solenoid commands in force at each sample, as the plant reads them back in its frames."""
FRAME_SERIES = (Series(f"{FRAME_ROOT}/lift", "lift [mm]", "blue"),
                Series(f"{FRAME_ROOT}/coil1", "coil 1 [A]", "orange", noisy=True),
                Series(f"{FRAME_ROOT}/coil2", "coil 2 [A]", "green", noisy=True),
                Series(f"{FRAME_ROOT}/supply", "supply pressure [kPa]", "purple", noisy=True),
                Series(f"{FRAME_ROOT}/crank", "crank angle [deg]", "brown"), *SOLENOID_SERIES)
"""The 40 µs traces of `Frame`, in the order of `_frame_columns`."""
CRANK_COLUMN = 4
"""Where the crank angle (within its cycle) sits in `FRAME_SERIES`."""
REF_HELD = Series(REF_LIFT, "lift reference [mm]", "red", step=True)
"""The reference in force at each sample (live: a column of the frame grid)."""
SCHEDULE_SERIES = _series(SCHEDULE_ROOT, ("sol1_on", "scheduled solenoid 1 on [deg]", "orange"),
                          ("sol1_off", "scheduled solenoid 1 off [deg]", "green"))
"""The solenoid-1 angles of each `SolenoidSchedule`, relative to its cycle (file only)."""
ESTIMATE_SERIES = _series(
    ESTIMATES_ROOT, ("lift", "measured lift [mm]", "blue"), ("area", "measured lift integral [mm·ms]", "blue"),
    ("open", "measured opening [ms]", "blue"), ("close", "measured closing [ms]", "blue"),
    ("zeta_open_hat", "ζ̂_o", "blue"), ("zeta_close_hat", "ζ̂_c", "blue"),
    ("zeta_open_converged", "ζ̂_o converged (0/1)", "orange"), ("zeta_close_converged", "ζ̂_c converged (0/1)", "green"),
    ("delta1_hat", "δ̂1 [ms]", "blue"), ("delta2_hat", "δ̂2 [ms]", "blue"), ("delta1_off_hat", "δ̂1,off [ms]", "blue"),
    ("supply", "measured supply, opening window [kPa]", "orange"), ("valid", "event valid (0/1)", "grey"),
    ("open_deg", "measured opening angle [deg]", "blue"), ("close_deg", "measured closing angle [deg]", "blue"),
    ("estimator_error", "estimator failed, ζ̂ kept (0/1)", "purple"))
"""Per-event values of `EventEstimates`, in the order of `_estimate_values`."""
TRUTH_SERIES = _series(
    TRUTH_ROOT, ("lift", "true lift [mm]", "grey"), ("area", "true lift integral [mm·ms]", "grey"),
    ("open", "true opening [ms]", "grey"), ("close", "true closing [ms]", "grey"),
    ("seat_speed", "seating speed [m/s]", "red"), ("zeta_open", "true ζ_o", "grey"), ("zeta_close", "true ζ_c", "grey"),
    ("delta1", "true δ1 [ms]", "grey"), ("delta2", "true δ2 [ms]", "grey"), ("delta1_off", "true δ1,off [ms]", "grey"),
    ("oil_temp", "oil temperature [°C]", "red"), ("supply", "true supply [kPa]", "grey"),
    ("rpm", "engine speed [r/min]", "brown"), ("interlock_trips", "interlock trips", "red"))
"""Per-event values of `GroundTruth`, in the order of `_truth_values`."""
COMMAND_SERIES = _series(
    COMMAND_ROOT, ("lift_error", "lift error, reference − measured [mm]", "red"), ("lag/total", "lag Δt_s [ms]", "blue"),
    ("lag/feedforward", "feedforward [ms]", "orange"), ("lag/proportional", "P part [ms]", "green"),
    ("lag/integral", "I part [ms]", "purple"), ("closed_loop", "closed loop (0/1)", "grey"),
    ("sol1_on", "solenoid 1 on [deg]", "orange"), ("sol1_off", "solenoid 1 off [deg]", "green"),
    ("timing_saturated", "timing loop at a limit (0/1)", "red"), ("ref_open", "opening reference [deg]", "red"),
    ("ref_close", "closing reference [deg]", "red"), ("law_error", "control law failed, stand-in sent (0/1)", "purple"))
"""Per-event values of `EventCommand`, in the order of `_command_values`."""
REF_EVENT = Series(REF_LIFT, "lift reference [mm]", "red", step=True)
"""The reference of each command (live: a series of the command row; file: `REF_LIFT`)."""

FRAME_COLUMNS = (*FRAME_SERIES, REF_HELD)
"""The frame grid the tracer reduces: the 40 µs traces (solenoid commands read back included) and the reference."""
EVENT_COLUMNS = (*ESTIMATE_SERIES, *TRUTH_SERIES, *COMMAND_SERIES, REF_EVENT)
"""One cycle's values, as the tracer gathers them: its estimates, truth, command and reference."""
_EVENT_PARTS = {ESTIMATES_ROOT: (0, len(ESTIMATE_SERIES)),
                TRUTH_ROOT: (len(ESTIMATE_SERIES), len(ESTIMATE_SERIES) + len(TRUTH_SERIES)),
                COMMAND_ROOT: (len(ESTIMATE_SERIES) + len(TRUTH_SERIES), len(EVENT_COLUMNS))}
"""Where each message's values sit in a cycle's row."""
_EVENT_TABLES = {ESTIMATES_ROOT: ESTIMATE_SERIES, TRUTH_ROOT: TRUTH_SERIES, COMMAND_ROOT: COMMAND_SERIES}
_EVENT_WAIT_CYCLES = 2
"""An event row is sent once its three parts have come, or two cycles later with what has."""

_STATS_GROUPS = ("latency", "counters", "values")
_LATENCY_NAMES = ("p50 [ms]", "p99 [ms]", "max [ms]")
_LATENCY_KEYS = ("p50_ms", "p99_ms", "max_ms")
_LATENCY_COLORS = ("blue", "orange", "red")
_PATH_UNSAFE = re.compile(r"[^A-Za-z0-9_-]")


class Tracer(Protocol):
    """What the runner and the viewer bridge feed with the bench's messages."""

    def on_message(self, topic_name: str, msg: object) -> None:
        """Take one message of topic ``topic_name`` (a name in ``common.topics.TOPICS``)."""

    def begin_run(self, label: str) -> None:
        """The plant starts again at tick 0 and cycle 0 (a new group of a batch run)."""

    def close(self) -> None:
        """Send what is buffered and finish the sinks; idempotent."""


class NullTracer:
    """A tracer that does nothing: the default of runs without a recording, and for tests."""

    def on_message(self, topic_name: str, msg: object) -> None:
        """Ignore ``msg``."""

    def begin_run(self, label: str) -> None:
        """Ignore the new run."""

    def close(self) -> None:
        """Nothing to finish."""


NULL_TRACER = NullTracer()
"""The shared `NullTracer`."""


class FanOut:
    """A tracer that hands every message to several (a Rerun recording and a message log at once)."""

    def __init__(self, *tracers: Tracer) -> None:
        self.tracers = tracers

    def on_message(self, topic_name: str, msg: object) -> None:
        for tracer in self.tracers:
            tracer.on_message(topic_name, msg)

    def begin_run(self, label: str) -> None:
        for tracer in self.tracers:
            tracer.begin_run(label)

    def close(self) -> None:
        """Close every tracer, even when one fails; then raise the first failure."""
        failure = None
        for tracer in self.tracers:
            try:
                tracer.close()
            except Exception as exc:  # noqa: BLE001 - the others still get closed
                failure = failure or exc
        if failure is not None:
            raise failure


@dataclass(frozen=True)
class RerunSinks:
    """Where a `RerunTracer` sends its recording.

    Parameters
    ----------
    rrd_path : str, path-like or None
        Write a ``.rrd`` file here (overwritten), in the file layout.
    rrd_full_rate : bool
        The file keeps every 40 µs sample of every trace (about 3.9 MB per simulated
        second); otherwise it is compact (see the module's notes: the lift, solenoid and
        crank traces drawn exactly, the noisy ones as their envelope).
    live_url : str or None
        Stream the live layout to the Rerun gRPC server at this address
        (``rerun+http://127.0.0.1:9876/proxy``: a web viewer's server or a native viewer).
    bench_stats : bool
        The recording will carry the services' statistics (a live bench): its
        blueprint gets the stats tab.
    """

    rrd_path: str | os.PathLike[str] | None = None
    rrd_full_rate: bool = False
    live_url: str | None = None
    bench_stats: bool = False

    def __post_init__(self) -> None:
        if self.rrd_path is None and self.live_url is None:
            raise ValueError("no Rerun sink: give an .rrd path or a live viewer address")
        if self.live_url is not None and not re.fullmatch(r"rerun(\+https?)?://[^/]+/proxy", self.live_url):
            raise ValueError(f"live viewer address {self.live_url!r} is not rerun+http://HOST:PORT/proxy")


def web_viewer_address(bind: str, web_port: int, grpc_port: int) -> str:
    """The address that opens Rerun's web viewer on the live bench (not on its welcome screen).

    Parameters
    ----------
    bind : str
        The address both servers listen on; a browser reaches every interface
        (``0.0.0.0``, ``::``) as ``localhost``, any other address as itself.
    web_port, grpc_port : int
        Ports of the web viewer's HTTP server and of the gRPC server it reads from.
    """
    host = "localhost" if bind in ("0.0.0.0", "::", "") else bind
    host = f"[{host}]" if ":" in host else host
    return f"http://{host}:{web_port}/?url={quote(f'rerun+http://{host}:{grpc_port}/proxy', safe='')}"


# -- blueprint ---------------------------------------------------------------------------


@dataclass(frozen=True)
class _Plot:
    """One time-series view: its series, its own y range, its time window."""

    name: str
    series: tuple[Series, ...]
    y: tuple[float, float] | None = None
    fast: bool = False
    """A view of 40 µs traces (its live window is `LIVE_FAST_WINDOW_S`, else `LIVE_EVENT_WINDOW_S`)."""
    legend: str = "RightTop"


def _find(table: tuple[Series, ...], entity: str) -> Series:
    return next(s for s in table if s.entity == entity)


def _est(name: str) -> Series:
    return _find(ESTIMATE_SERIES, f"{ESTIMATES_ROOT}/{name}")


def _tru(name: str) -> Series:
    return _find(TRUTH_SERIES, f"{TRUTH_ROOT}/{name}")


def _cmd(name: str) -> Series:
    return _find(COMMAND_SERIES, f"{COMMAND_ROOT}/{name}")


def _frame(name: str) -> Series:
    return _find(FRAME_SERIES, f"{FRAME_ROOT}/{name}")


LIFT_RANGE_MM = (-0.5, 13.0)
"""Lift axis: the seat to above the highest reference (11.5 mm), room for the legend."""
PLOTS = {
    "valve": _Plot("valve: lift and reference", (_frame("lift"), REF_HELD), LIFT_RANGE_MM, fast=True),
    "crank": _Plot("crank angle", (_frame("crank"),), (-40.0, 820.0), fast=True, legend="LeftTop"),
    "lift": _Plot("lift per event", (_est("lift"), _tru("lift"), REF_EVENT), LIFT_RANGE_MM, legend="RightBottom"),
    "error": _Plot("lift error", (_cmd("lift_error"),), (-2.0, 2.0)),
    "lag": _Plot("lag command", tuple(_cmd(n) for n in ("lag/total", "lag/feedforward", "lag/proportional",
                                                       "lag/integral", "closed_loop")), (-1.0, 8.0)),
    "zeta_o": _Plot("opening damping ζ_o", (_est("zeta_open_hat"), _tru("zeta_open")), (0.3, 2.1)),
    "zeta_c": _Plot("closing damping ζ_c", (_est("zeta_close_hat"), _tru("zeta_close")), (0.3, 2.1)),
    "converged": _Plot("converged; estimator failed", (_est("zeta_open_converged"), _est("zeta_close_converged"),
                                                        _est("estimator_error")), (-0.1, 1.5)),
    "delta1": _Plot("δ1: solenoid 1 on delay", (_est("delta1_hat"), _tru("delta1")), (2.0, 5.0)),
    "delta2": _Plot("δ2: solenoid 2 delay", (_est("delta2_hat"), _tru("delta2")), (0.0, 2.5)),
    "delta1_off": _Plot("δ1,off: solenoid 1 off delay", (_est("delta1_off_hat"), _tru("delta1_off")), (0.0, 3.5)),
    "open": _Plot("opening time from solenoid 1 on", (_est("open"), _tru("open")), (2.0, 6.0)),
    "close": _Plot("closing time from solenoid 1 on", (_est("close"), _tru("close")), (26.0, 35.0)),
    "angles": _Plot("solenoid 1 angles", (_cmd("sol1_on"), _cmd("sol1_off")), (-130.0, 460.0)),
    "open_angle": _Plot("opening angle against its reference", (_est("open_deg"), _cmd("ref_open")), None),
    "close_angle": _Plot("closing angle against its reference", (_est("close_deg"), _cmd("ref_close")), None),
    "saturated": _Plot("timing loop at a limit; control law failed", (_cmd("timing_saturated"), _cmd("law_error")),
                       (-0.1, 1.5)),
    "seat": _Plot("seating speed", (_tru("seat_speed"),), (0.0, 1.2)),
    "oil": _Plot("oil temperature", (_tru("oil_temp"),), (0.0, 120.0), legend="LeftTop"),
    "supply": _Plot("supply pressure (per event)", (_est("supply"), _tru("supply")), None),
    "rpm": _Plot("engine speed", (_tru("rpm"),), None),
    "coil_commands": _Plot("coil currents and solenoid commands", (_frame("coil1"), _frame("coil2"), *SOLENOID_SERIES),
                           (-0.2, 4.8), fast=True),
}
"""Every time-series view of the blueprint, with its own y range (None: fitted to the data)."""
LIVE_PLOTS: dict[str, _Plot] = {
    f"{FRAME_ROOT}/valve": PLOTS["valve"],
    f"{FRAME_ROOT}/coils": PLOTS["coil_commands"],
    f"{EVENT_ROOT}/lift": PLOTS["lift"],
    f"{EVENT_ROOT}/damping": PLOTS["zeta_c"],
    f"{EVENT_ROOT}/oil": PLOTS["oil"],
    f"{EVENT_ROOT}/lag": PLOTS["lag"],
}
"""Live layout: an entity per live view, holding exactly the series the view shows: a view needs no
``visible_series`` overrides, its legend names its own series, and the stream carries only what some view draws."""
LIVE_ENTITIES: dict[str, tuple[Series, ...]] = {entity: plot.series for entity, plot in LIVE_PLOTS.items()}
"""Live layout: each entity and its series, in the column order of its rows."""


def _columns_of(table: tuple[Series, ...], series: tuple[Series, ...]) -> list[int]:
    """Where each of ``series`` sits in ``table`` (by identity: the two references are alike)."""
    return [next(i for i, t in enumerate(table) if t is s) for s in series]


_LIVE_FRAME_COLUMNS = {e: _columns_of(FRAME_COLUMNS, t) for e, t in LIVE_ENTITIES.items() if e.startswith(FRAME_ROOT)}
_NOISY_COLUMNS = [i for i, s in enumerate(FRAME_SERIES) if s.noisy]
"""Where the traces a compact file keeps as envelopes sit in `FRAME_COLUMNS`."""
_LIVE_EVENT_COLUMNS = {e: _columns_of(EVENT_COLUMNS, t) for e, t in LIVE_ENTITIES.items() if e.startswith(EVENT_ROOT)}
STAT_SERVICES = ("plant", "cpu2", "cpu1", "viewer")


def blueprint(live: bool = False, stats: bool = False):
    """The layout of a bench recording: an overview tab, then tabs of details.

    Parameters
    ----------
    live : bool
        The live layout (an entity per view, windows that follow the newest data) rather
        than the file layout (entities per quantity, every view on the whole run).
    stats : bool
        Add the stats tab (only a live bench has statistics).

    Returns
    -------
    rerun.blueprint.Blueprint
        Tabs: overview (valve lift and reference; lift per event; closing damping; oil
        temperature; operator log); in a file coils, per event, identification, delays,
        timing, oil & supply, operator log; live coils (valve, coil currents and solenoid
        commands) and control (lift per event, lag command) only, each view one entity of
        `LIVE_PLOTS` (a viewer takes in the whole blueprint before it shows any data); with
        ``stats`` the services' statistics.
    """
    import rerun.blueprint as rrb

    def view(key: str):
        plot = PLOTS[key]
        kwargs = {}
        if plot.y is not None:
            kwargs["axis_y"] = rrb.ScalarAxis(range=plot.y, zoom_lock=False)
        if not live:  # the whole run, in every view alike (linking them to the global range would open on a
            #           minute around the cursor, hiding the run)
            kwargs["axis_x"] = rrb.TimeAxis(view_range=rrb.TimeRange(start=rrb.TimeRangeBoundary.infinite(),
                                                                     end=rrb.TimeRangeBoundary.infinite()))
            return rrb.TimeSeriesView(name=plot.name, origin="/", contents=[s.entity for s in plot.series],
                                      plot_legend=rrb.PlotLegend(plot.legend), **kwargs)
        window = LIVE_FAST_WINDOW_S if plot.fast else LIVE_EVENT_WINDOW_S
        kwargs["time_ranges"] = [rrb.VisibleTimeRange(SIM_TIME, start=rrb.TimeRangeBoundary.cursor_relative(
            seconds=-window), end=rrb.TimeRangeBoundary.cursor_relative(seconds=0.0))]
        entity = next(e for e, p in LIVE_PLOTS.items() if p is plot)
        return rrb.TimeSeriesView(name=plot.name, origin="/", contents=[entity],
                                  plot_legend=rrb.PlotLegend(plot.legend), **kwargs)

    overview = rrb.Vertical(view("valve"),
                            rrb.Horizontal(view("lift"), view("zeta_c"), column_shares=[3, 2]),
                            rrb.Horizontal(view("oil"), rrb.TextLogView(name="operator log", origin=OPERATOR_ROOT),
                                           column_shares=[2, 3]),
                            row_shares=[3, 2, 2], name="overview")
    if live:
        # every view is six or seven blueprint messages, all taken in before the first frame of data is
        # shown: the detail tabs of a file (147 messages) kept a slow viewer on its welcome screen for a minute
        tabs = [overview,
                rrb.Vertical(view("valve"), view("coil_commands"), name="coils"),
                rrb.Vertical(view("lift"), view("lag"), name="control")]
    else:
        tabs = [overview,
                rrb.Vertical(view("valve"), view("coil_commands"), view("crank"), row_shares=[3, 3, 2], name="coils"),
                rrb.Vertical(view("lift"), view("error"), view("lag"), name="per event"),
                rrb.Vertical(view("zeta_o"), view("zeta_c"), view("converged"), row_shares=[2, 2, 1],
                             name="identification"),
                rrb.Vertical(view("delta1"), view("delta2"), view("delta1_off"), name="delays"),
                rrb.Grid(view("open"), view("close"), view("open_angle"), view("close_angle"), view("angles"),
                         view("saturated"), view("seat"), grid_columns=2, name="timing"),
                rrb.Vertical(view("oil"), view("supply"), view("rpm"), name="oil & supply"),
                rrb.TextLogView(name="operator log", origin=OPERATOR_ROOT)]
    if stats:
        tabs.append(rrb.Horizontal(rrb.TimeSeriesView(name="latency of the services", origin=STATS_ROOT,
                                                      contents=[f"{STATS_ROOT}/{s}/latency/**" for s in STAT_SERVICES
                                                                if s != "viewer"]),
                                   rrb.TimeSeriesView(name="viewer bridge: data rate and backlog",
                                                      origin=f"{STATS_ROOT}/viewer/values"), name="stats"))
    panel = rrb.TimePanel(timeline=SIM_TIME, state="collapsed", play_state="following" if live else None)
    return rrb.Blueprint(rrb.Tabs(*tabs, name="valvebench"), panel, collapse_panels=True)


def has_display() -> bool:
    """Whether a native viewer window can open here (Linux needs X11 or Wayland)."""
    if sys.platform in ("win32", "darwin"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


# -- the envelope ----------------------------------------------------------------------------


def load_kernels() -> None:
    """Load (or compile into numba's cache) the recording's kernels: `envelope`'s and `polyline_knots`'."""
    envelope(np.arange(4), np.zeros((4, 1)), 2)
    polyline_knots(np.arange(3), np.zeros(3))


class _NoPandas:
    """A finder that answers "not installed" for pandas (first on `sys.meta_path`)."""

    @staticmethod
    def find_spec(name: str, path=None, target=None):
        if name.partition(".")[0] == "pandas":
            raise ModuleNotFoundError(f"No module named {name!r} in this process", name=name)
        return None


def recorder_process() -> None:
    """Set up a process that only records (the recorder's, the viewer bridge's); before anything imports pandas.

    - **pandas kept out**: pyarrow's first `pa.array` of a numpy array imports pandas, when it is
      installed, to look for a pandas type: 0.3-0.5 s of CPU and some 40 MB of memory, in a process
      whose SDK converts only numpy arrays and lists. (``sys.modules["pandas"] = None`` does not do:
      pyarrow takes the None for the module and fails on it.)
    - **the SDK strict**: a value it cannot convert raises, where by default it logs a warning and
      drops the value; the recorder counts what it could not record and reports the recording
      incomplete (`valvebench.tracer_process`), the bridge counts ``trace_errors``.
    """
    if "pandas" not in sys.modules and _NoPandas not in sys.meta_path:
        sys.meta_path.insert(0, _NoPandas)
    import rerun as rr

    rr.set_strict_mode(True)


def warm_up() -> None:
    """Import the SDK and load the kernels, so that a recorder's first frames find them ready."""
    import rerun  # noqa: F401

    load_kernels()


def envelope(ticks: np.ndarray, values: np.ndarray, bucket_ticks: int) -> tuple[np.ndarray, np.ndarray]:
    """Reduce samples to two rows per bucket: each column's least and greatest sample, in the order they came.

    Parameters
    ----------
    ticks : ndarray of int64, shape (n,)
        Increasing sample ticks (gaps allowed); buckets are ``tick // bucket_ticks``.
    values : ndarray of float, shape (n, k)
        The samples; NaN is ignored (a bucket of NaN only gives NaN).
    bucket_ticks : int
        Samples per bucket; 1 returns the input.

    Returns
    -------
    rows : ndarray of int64, shape (2m,)
        Indices into ``ticks`` of the two samples that carry each bucket's rows: a
        quarter and three quarters through the bucket (its first and last sample in a
        bucket of one or two), so the rows sit at real ticks, in order.
    out : ndarray of float, shape (2m, k)
        Per bucket and column, the earlier of (least, greatest) in the first row and
        the later one in the second.
    """
    if bucket_ticks <= 1 or len(ticks) == 0:
        return np.arange(len(ticks)), values
    rows = np.empty(2 * len(ticks), dtype=np.int64)
    out = np.empty((2 * len(ticks), values.shape[1]))
    m = _envelope_kernel(np.ascontiguousarray(ticks, dtype=np.int64), np.ascontiguousarray(values, dtype=np.float64),
                         int(bucket_ticks), rows, out)
    return rows[:2 * m], out[:2 * m]


@numba.njit(cache=True, nogil=True)
def _envelope_kernel(ticks, values, bucket_ticks, rows, out):  # pragma: no cover - compiled
    """`envelope` in one pass; fills ``rows`` and ``out`` and returns the number of buckets."""
    n, k = values.shape
    m = 0
    i = 0
    while i < n:
        bucket = ticks[i] // bucket_ticks
        j = i + 1
        while j < n and ticks[j] // bucket_ticks == bucket:
            j += 1
        length = j - i
        for c in range(k):
            low, high = math.inf, -math.inf
            at_low, at_high = i, i  # the first of the least and of the greatest (NaN is never either)
            for r in range(i, j):
                v = values[r, c]
                if v < low:
                    low, at_low = v, r
                if v > high:
                    high, at_high = v, r
            if low == math.inf:
                low = math.nan
            if high == -math.inf:
                high = math.nan
            first, second = (low, high) if at_low <= at_high else (high, low)
            out[2 * m, c] = first
            out[2 * m + 1, c] = second
        rows[2 * m] = i + length // 4
        rows[2 * m + 1] = i + (3 * length) // 4
        m += 1
        i = j
    return m


KNOT_TOLERANCE = 1e-9
"""Relative to a stretch's largest magnitude (at least 1): how close to the straight line through
its two neighbours a sample must lie to be left out of `polyline_knots`."""


def polyline_knots(ticks: np.ndarray, values: np.ndarray) -> np.ndarray:
    """The samples that carry a series' polyline: the ends, and every sample not on the
    straight line through its two neighbours (a bend, a NaN or a NaN's neighbour).

    Linear interpolation between the knots gives back every sample (to `KNOT_TOLERANCE`),
    and so does holding the last knot on a flat stretch, so the viewer draws the very same
    line, steps and peaks: a quantised lift at rest, a 0/1 solenoid level and a crank angle
    at steady speed need only a few knots a cycle.

    Parameters
    ----------
    ticks : ndarray of int64, shape (n,)
        Increasing sample ticks.
    values : ndarray of float, shape (n,)

    Returns
    -------
    ndarray of int64
        Increasing indices into ``ticks``, the first and the last included.
    """
    n = len(ticks)
    if n <= 2:
        return np.arange(n)
    knots = np.empty(n, dtype=np.int64)
    m = _knots_kernel(np.ascontiguousarray(ticks, dtype=np.int64), np.ascontiguousarray(values, dtype=np.float64),
                      KNOT_TOLERANCE, knots)
    return knots[:m]


@numba.njit(cache=True, nogil=True)
def _knots_kernel(ticks, values, tolerance, knots):  # pragma: no cover - compiled
    """`polyline_knots` in one pass: the knots' indices written into ``knots``; returns how many."""
    n = ticks.shape[0]
    largest = 1.0
    for k in range(n):
        v = abs(values[k])
        if v > largest and math.isfinite(v):  # NaN compares False; an infinity is no magnitude
            largest = v
    bound = tolerance * largest
    knots[0] = 0
    m = 1
    for k in range(1, n - 1):
        t0, t1, t2 = float(ticks[k - 1]), float(ticks[k]), float(ticks[k + 1])
        before, after = values[k - 1], values[k + 1]
        line = before + (after - before) * ((t1 - t0) / (t2 - t0))
        if not abs(values[k] - line) <= bound:  # a NaN about is never on the line
            knots[m] = k
            m += 1
    knots[m] = n - 1
    return m + 1


# -- the live stream ---------------------------------------------------------------------------


class _LiveSender:
    """Sends to a live viewer from a thread of its own, through a bounded queue.

    The SDK blocks the caller once a viewer stops reading (after buffering some 100 MB);
    here only this thread waits. A full queue drops its oldest frame batch (or, with none
    left, its oldest item): the viewer loses frames of the picture, the bench loses nothing.
    """

    def __init__(self, connect, max_items: int = LIVE_QUEUE_ITEMS) -> None:
        self._connect = connect
        self.rec = None
        """The live recording stream, made by ``connect()`` on the sender's thread (the SDK's
        ``set_sinks`` waits for a gRPC server that does not answer)."""
        self.max_items = max_items
        self._items: collections.deque = collections.deque()
        self._cond = threading.Condition()
        self._closing = False
        self.sent_messages = 0
        self.sent_bytes = 0
        self.dropped = {"frames": 0, "other": 0}
        self.failures = 0
        self.newest_sent_s = 0.0
        self._thread = threading.Thread(target=self._run, name="rerun-live", daemon=True)
        self._thread.start()

    def put(self, kind: str, send, nbytes: int, end_s: float) -> None:
        """Queue ``send()`` (one call into the SDK); ``kind`` "frames" is dropped first; ``end_s``: its newest sim time."""
        with self._cond:
            if self._closing:
                return
            while len(self._items) >= self.max_items:
                victim = next((i for i, item in enumerate(self._items) if item[0] == "frames"), 0)
                dropped = self._items[victim]
                del self._items[victim]
                self.dropped["frames" if dropped[0] == "frames" else "other"] += 1
            self._items.append((kind, send, nbytes, end_s))
            self._cond.notify()

    def backlog(self) -> tuple[int, float]:
        """(items queued, simulated seconds between the newest queued and the newest sent)."""
        with self._cond:
            newest = max((item[3] for item in self._items), default=self.newest_sent_s)
            return len(self._items), max(newest - self.newest_sent_s, 0.0)

    def _run(self) -> None:
        try:
            self.rec = self._connect()
        except Exception:  # noqa: BLE001 - no live viewer; the bridge goes on
            log.exception("live viewer: could not connect")
            self.abandon()
            return
        while True:
            with self._cond:
                while not self._items and not self._closing:
                    self._cond.wait()
                if not self._items:
                    return
                kind, send, nbytes, end_s = self._items.popleft()
            try:
                send()
            except Exception:  # noqa: BLE001 - a live viewer's trouble must not stop the bridge
                if not self.failures:
                    log.exception("live viewer: could not send %s (later failures are only counted)", kind)
                self.failures += 1
                continue
            self.sent_messages += 1
            self.sent_bytes += nbytes
            self.newest_sent_s = max(self.newest_sent_s, end_s)

    def close(self, timeout_s: float = 3.0) -> bool:
        """Send what is queued within ``timeout_s``, then disconnect; False if the viewer held it up."""
        with self._cond:
            self._closing = True
            self._cond.notify()
        self._thread.join(timeout_s)
        if self._thread.is_alive() or self.rec is None:
            return self.rec is not None  # stuck in the SDK on a viewer that stopped reading: dies with the process
        try:
            self.rec.flush(timeout_sec=timeout_s)
            self.rec.disconnect()
        except Exception:  # noqa: BLE001
            log.exception("live viewer: could not finish the stream")
        return True

    def abandon(self) -> None:
        """The viewer is gone: drop what is queued and take nothing more."""
        with self._cond:
            self._closing = True
            self.dropped["other"] += len(self._items)
            self._items.clear()
            self._cond.notify()


class RerunTracer:
    """Logs the bench's messages to Rerun: a file, a live viewer, or both.

    Parameters
    ----------
    recording_name : str
        Name shown in the viewer's recording list.
    sinks : RerunSinks, str or path-like
        Where to send the recording; a path alone means a compact ``.rrd`` file only.
    recording_id : str or None
        Rerun recording id; a fresh UUID when None.
    batch_s : float
        Simulated seconds of frames buffered before they are sent; per-event values
        are sent with them. Each send costs the SDK a fixed ~0.1 ms per entity, so a
        file alone takes large batches (`FILE_BATCH_S`); a live viewer wants them short.
    bucket_ticks : int
        Samples per envelope bucket (the live stream, and the noisy traces of a compact file).
    """

    def __init__(self, recording_name: str, sinks: RerunSinks | str | os.PathLike[str], *,
                 recording_id: str | None = None, batch_s: float = FILE_BATCH_S,
                 bucket_ticks: int = ENVELOPE_BUCKET_TICKS) -> None:
        import rerun as rr

        if not isinstance(sinks, RerunSinks):
            sinks = RerunSinks(rrd_path=sinks)
        if not batch_s > 0:
            raise ValueError(f"batch_s must be > 0, got {batch_s}")
        if bucket_ticks < 1:
            raise ValueError(f"bucket_ticks must be >= 1, got {bucket_ticks}")
        self.sinks = sinks
        self._batch_ticks = max(int(round(batch_s / TICK_S)), 1)
        self._bucket = bucket_ticks
        recording_id = recording_id or uuid.uuid4().hex
        self._file = None
        self._file_compact = not sinks.rrd_full_rate
        # the `FRAME_COLUMNS` that `_send_envelope` gets, in order: all of them for a live viewer
        self._envelope_layout = (tuple(range(len(FRAME_COLUMNS))) if sinks.live_url is not None
                                 else (*_NOISY_COLUMNS, CRANK_COLUMN))
        if sinks.rrd_path is not None:
            self._file = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id)
            self._file.set_sinks(rr.FileSink(Path(sinks.rrd_path)),
                                 default_blueprint=blueprint(live=False, stats=sinks.bench_stats))
            self._file.send_recording_name(recording_name)
            self._file_styles(self._file)
        self._live: _LiveSender | None = None
        if sinks.live_url is not None:
            live_blueprint = blueprint(live=True, stats=sinks.bench_stats)

            def connect():
                rec = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id)
                rec.set_sinks(rr.GrpcSink(sinks.live_url), default_blueprint=live_blueprint)
                rec.send_recording_name(recording_name)
                self._live_styles(rec)
                return rec

            self._live = _LiveSender(connect)
        self._closed = False
        # where the current run sits on the recorded timelines (begin_run shifts it)
        self._tick_offset = 0
        self._cycle_offset = 0
        self._end_tick = 0
        self._end_cycle = 0
        self._now_tick = 0
        self._sent_tick: int | None = None
        self._now_cycle = 0
        self._runs = 0
        # frame columns waiting to be sent; samples of an unfinished envelope bucket held over
        self._frames: list[Frame] = []
        self._pending_ticks = 0
        self._carry: tuple[np.ndarray, ...] | None = None
        self._last_frame_cycle: int | None = None
        # file layout: per-event rows waiting, entity → (cycles, times in ns, values)
        self._rows: dict[str, tuple[list[int], list[int], list[float]]] = {}
        self._pending_rows = 0
        # live layout: event rows being filled, cycle → (time in ns, values, parts come)
        self._live_events: dict[int, tuple[int, np.ndarray, set[str]]] = {}
        # lift references by cycle, and cycle start times, for the held reference
        self._refs: dict[int, float] = {}
        self._cycle_start_ns: dict[int, int] = {}
        self._styled_stats: set[str] = set()
        self._live_stats: dict[tuple[str, str], list[str]] = {}
        self._stats_seen: dict[str, int] = {}
        # operator log: injections logged (sender, seq) → tick, acks waiting for their injection
        self._injections: dict[tuple[str, int], int] = {}
        self._held_acks: list[tuple[Ack, int]] = []

    # -- styles (static) ----------------------------------------------------------------

    @staticmethod
    def _file_styles(rec) -> None:
        import rerun as rr

        for series in (*FRAME_SERIES, REF_HELD, *SCHEDULE_SERIES, *ESTIMATE_SERIES, *TRUTH_SERIES, *COMMAND_SERIES):
            rec.log(series.entity, _series_lines(rr, (series,), step=series.step), static=True)

    @staticmethod
    def _live_styles(rec) -> None:
        import rerun as rr

        for entity, table in LIVE_ENTITIES.items():
            rec.log(entity, _series_lines(rr, table), static=True)

    # -- Tracer -------------------------------------------------------------------

    def on_message(self, topic_name: str, msg: object) -> None:
        """Log one message; messages of an unknown type are ignored.

        Parameters
        ----------
        topic_name : str
            The topic it came on (``stats`` carries plain maps).
        msg : object
            A ``common.messages`` dataclass, or a dict on ``stats``.
        """
        if self._closed:
            return
        if isinstance(msg, Frame):
            self._on_frame(msg)
        elif isinstance(msg, EventEstimates):
            self._on_estimates(msg)
        elif isinstance(msg, EventCommand):
            self._on_command(msg)
        elif isinstance(msg, GroundTruth):
            self._on_truth(msg)
        elif isinstance(msg, SolenoidSchedule):
            self._on_schedule(msg)
        elif isinstance(msg, Injection):
            self._on_injection(msg)
        elif isinstance(msg, Ack):
            self._on_ack(msg)
        elif topic_name == "stats" and isinstance(msg, dict):
            self._on_stats(msg)
        else:
            log.debug("not traced: %s %s", topic_name, type(msg).__name__)
        if self._pending_ticks >= self._batch_ticks or self._pending_rows >= _MAX_PENDING_ROWS:
            self._flush()

    def begin_run(self, label: str) -> None:
        """Start a new run after everything recorded so far, and mark it in the operator log.

        The recorded ``sim_time`` and ``cycle`` of later messages are shifted so
        that the new run follows the previous one instead of overwriting it.

        Parameters
        ----------
        label : str
            What the run is (``"group 2, seed 3"``); shown in ``operator/run``.
        """
        if self._closed:
            return
        self._flush(final=True)
        if self._end_tick or self._end_cycle:  # something is recorded: start after it
            self._tick_offset, self._cycle_offset = self._end_tick, self._end_cycle
            self._refs.clear()
            self._cycle_start_ns.clear()
            self._last_frame_cycle = None
        self._runs += 1
        self._now_tick, self._now_cycle = self._tick_offset, self._cycle_offset
        self._sent_tick = None
        self._text(f"{OPERATOR_ROOT}/run", f"run {self._runs}: {label}", "INFO", self._now_tick)

    def close(self) -> None:
        """Send what is buffered, then finish the file (its footer) and the live stream."""
        if self._closed:
            return
        self._closed = True
        try:
            self._flush(final=True)
            for ack, _ in self._held_acks:  # acks whose injection never came by
                self._log_ack(ack, self._marker_tick())
        finally:  # the file is finished even when the SDK could not take the last of it
            self._held_acks.clear()
            if self._file is not None:
                self._file.flush()
                self._file.disconnect()
                _check_complete(self.sinks.rrd_path)
            if self._live is not None and not self._live.close():
                log.warning("live viewer: it stopped reading; what was still queued for it is lost")

    def __enter__(self) -> RerunTracer:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    # -- the live viewer ------------------------------------------------------------

    def drop_live(self) -> None:
        """The live viewer is gone: stop feeding it (the file goes on)."""
        if self._live is not None:
            self._live.abandon()

    def live_stats(self) -> dict[str, float]:
        """What went to the live viewer: messages and bytes sent, batches dropped, the queue's backlog, and the
        simulated seconds a batch holds."""
        if self._live is None:
            return {}
        items, behind_s = self._live.backlog()
        return {"live_batch_s": self._batch_ticks * TICK_S,
                "live_messages": self._live.sent_messages, "live_bytes": self._live.sent_bytes,
                "live_dropped_frames": self._live.dropped["frames"], "live_dropped_other": self._live.dropped["other"],
                "live_queue_items": items, "live_queue_s": behind_s}

    # -- timelines ------------------------------------------------------------------

    def _see(self, tick: int, cycle: int) -> None:
        """Advance the latest recorded time, and the end of the current run."""
        self._now_tick = max(self._now_tick, tick)
        self._now_cycle = max(self._now_cycle, cycle)
        self._extend(tick, cycle)

    def _extend(self, tick: int, cycle: int) -> None:
        """Make the current run end after (tick, cycle), which may lie in the future (edges)."""
        self._end_tick = max(self._end_tick, tick + 1)
        self._end_cycle = max(self._end_cycle, cycle + 1)

    def _event_time(self, t_ns: int, cycle: int) -> tuple[int, int]:
        """Recorded (time in ns, cycle) of a per-event message."""
        tick = int(t_ns) // TICK_NS + self._tick_offset
        cycle = int(cycle) + self._cycle_offset
        self._see(tick, cycle)
        return tick * TICK_NS, cycle

    # -- messages -------------------------------------------------------------------

    def _on_frame(self, frame: Frame) -> None:
        """Keep the frame for the next batch (messages are never changed once sent)."""
        n = frame.n_ticks
        if n == 0:
            return
        self._frames.append(frame)
        self._pending_ticks += n
        self._see(frame.tick0 + self._tick_offset + n - 1, frame.cycle0 + self._cycle_offset)

    def _frame_columns(self) -> tuple[np.ndarray, ...]:
        """Recorded ticks and cycles, and the value columns in `FRAME_SERIES` order, of the buffered frames.

        A sample's cycle is ``floor(crank_abs_deg / 720)``; the crank series is the angle
        within it; the solenoid levels are the read-back bits.
        """
        frames = self._frames
        lengths = np.array([f.n_ticks for f in frames])
        starts = np.cumsum(lengths) - lengths
        first_tick = np.repeat(np.array([f.tick0 for f in frames], dtype=np.int64) + self._tick_offset, lengths)
        ticks = first_tick + np.arange(lengths.sum(), dtype=np.int64) - np.repeat(starts, lengths)
        crank_abs = np.concatenate([f.crank_abs_deg for f in frames])
        run_cycles = np.floor(crank_abs / 720.0).astype(np.int64)
        solenoids = np.concatenate([f.solenoids for f in frames])
        return (ticks, run_cycles + self._cycle_offset, np.concatenate([f.lift_m for f in frames]) * 1e3,
                np.concatenate([f.coil1_a for f in frames]), np.concatenate([f.coil2_a for f in frames]),
                np.concatenate([f.supply_pa for f in frames]) * 1e-3, crank_abs - 720.0 * run_cycles,
                (solenoids & 1).astype(np.float64), ((solenoids >> 1) & 1).astype(np.float64))

    def _cycle_starts(self, ticks: np.ndarray, cycles: np.ndarray) -> None:
        """Step the held lift reference at each cycle's first sample in this batch."""
        previous = cycles[0] - 1 if self._last_frame_cycle is None else self._last_frame_cycle
        for j in np.flatnonzero(np.diff(cycles, prepend=previous)):
            self._cycle_started(int(cycles[j]), int(ticks[j]) * TICK_NS)
        self._last_frame_cycle = int(cycles[-1])
        self._see(int(ticks[-1]), int(cycles[-1]))

    def _cycle_started(self, cycle: int, t_ns: int) -> None:
        """Step the held reference at the first sample of ``cycle`` (recorded cycle)."""
        self._cycle_start_ns[cycle] = t_ns
        known = [c for c in self._refs if c <= cycle]
        if known and self._file is not None:
            self._row(REF_LIFT, cycle, t_ns, self._refs[max(known)])
        for old in [c for c in self._cycle_start_ns if c < cycle - _KEEP_CYCLES]:
            del self._cycle_start_ns[old]
        for old in [c for c in self._refs if c < cycle - _KEEP_CYCLES]:
            del self._refs[old]

    def _on_command(self, cmd: EventCommand) -> None:
        t_ns, cycle = self._event_time(cmd.header.sample_t_ns, cmd.cycle)
        self._refs[cycle] = cmd.ref_lift_m * 1e3
        if self._file is not None and cycle in self._cycle_start_ns:  # came after its cycle had started
            self._row(REF_LIFT, cycle, self._cycle_start_ns[cycle], cmd.ref_lift_m * 1e3)
        values = (cmd.lift_error_m * 1e3, cmd.lag_s * 1e3, cmd.lag_ff_s * 1e3, cmd.lag_p_s * 1e3, cmd.lag_i_s * 1e3,
                  float(cmd.closed_loop), cmd.sol1_on_deg, cmd.sol1_off_deg, float(cmd.timing_saturated),
                  cmd.ref_open_deg, cmd.ref_close_deg, float(cmd.law_error))
        self._event_rows(COMMAND_ROOT, cycle, t_ns, values, (*values, cmd.ref_lift_m * 1e3))

    def _on_estimates(self, est: EventEstimates) -> None:
        t_ns, cycle = self._event_time(est.header.sample_t_ns, est.cycle)
        values = (est.lift_m * 1e3, est.area_m_s * 1e6, est.open_s * 1e3, est.close_s * 1e3, est.zeta_open_hat,
                  est.zeta_close_hat, float(est.zeta_open_converged), float(est.zeta_close_converged),
                  est.delta1_hat_s * 1e3, est.delta2_hat_s * 1e3, est.delta1_off_hat_s * 1e3, est.supply_pa * 1e-3,
                  float(est.valid), est.open_deg, est.close_deg, float(est.estimator_error))
        self._event_rows(ESTIMATES_ROOT, cycle, t_ns, values)

    def _on_truth(self, tru: GroundTruth) -> None:
        t_ns, cycle = self._event_time(tru.header.sample_t_ns, tru.cycle)
        values = (tru.lift_m * 1e3, tru.area_m_s * 1e6, tru.open_s * 1e3, tru.close_s * 1e3, tru.seat_speed_m_s,
                  tru.zeta_open, tru.zeta_close, tru.delta1_s * 1e3, tru.delta2_s * 1e3, tru.delta1_off_s * 1e3,
                  tru.oil_temp_c, tru.supply_pa * 1e-3, tru.rpm, float(tru.interlock_trips))
        self._event_rows(TRUTH_ROOT, cycle, t_ns, values)

    def _event_rows(self, root: str, cycle: int, t_ns: int, values: tuple[float, ...],
                    live_values: tuple[float, ...] | None = None) -> None:
        """One message's values (``root``: its topic): a row per quantity for the file, its part of the
        cycle's row for the live viewer."""
        if self._file is not None:
            for series, value in zip(_EVENT_TABLES[root], values):
                self._row(series.entity, cycle, t_ns, value)
        if self._live is not None:
            first, last = _EVENT_PARTS[root]
            when, row, parts = self._live_events.get(cycle) or (t_ns, np.full(len(EVENT_COLUMNS), np.nan), set())
            row[first:last] = live_values or values
            parts.add(root)
            self._live_events[cycle] = (t_ns if root == ESTIMATES_ROOT else when, row, parts)
            self._pending_rows += 1

    def _on_schedule(self, sched: SolenoidSchedule) -> None:
        """The scheduled solenoid-1 angles, relative to their cycle (the edges as they fired are
        the frames' read-back)."""
        t_ns, cycle = self._event_time(sched.header.t_ns, sched.cycle)
        if sched.active and self._file is not None:
            start = 720.0 * sched.cycle
            for series, angle in zip(SCHEDULE_SERIES, (sched.sol1_on_deg, sched.sol1_off_deg)):
                self._row(series.entity, cycle, t_ns, angle - start)

    def _on_injection(self, inj: Injection) -> None:
        who = f"{inj.header.sender or '?'} #{inj.header.seq}"
        if inj.clear:
            text = f"clear {inj.quantity} ({who})"
        else:
            ramp = f" over {inj.ramp_s:g} s" if inj.ramp_s > 0 else " (step)"
            text = f"set {inj.quantity} = {shown(inj.quantity, inj.value)}{ramp} ({who})"
        key = (inj.header.sender or "?", int(inj.header.seq))
        tick = self._marker_tick()
        self._injections[key] = tick
        while len(self._injections) > 256:
            del self._injections[next(iter(self._injections))]
        self._text(f"{OPERATOR_ROOT}/injection", text, "INFO", tick)
        waiting = [(ack, seen) for ack, seen in self._held_acks if (ack.request_sender, ack.request_seq) == key]
        self._held_acks = [item for item in self._held_acks if item not in waiting]
        for ack, _ in waiting:
            self._log_ack(ack, tick + 1)

    def _on_ack(self, ack: Ack) -> None:
        """Log an ack a tick after the injection it answers (the text log view lists rows of one time by
        entity path, acks first); one that comes first waits for it. Its own detail says from when it applies."""
        asked = self._injections.get((ack.request_sender or "?", int(ack.request_seq)))
        if asked is not None:
            self._log_ack(ack, asked + 1)
            return
        self._held_acks.append((ack, self._now_tick))
        # one whose injection this bridge never saw (it started later) waits a simulated second at most
        limit = self._now_tick - int(1.0 / TICK_S)
        for item in [item for item in self._held_acks if item[1] < limit]:
            self._held_acks.remove(item)
            self._log_ack(item[0], self._marker_tick())

    def _marker_tick(self) -> int:
        """Where a marker or a statistic goes on the timeline: the newest frame sample sent, so that a live
        viewer's cursor, which follows the newest data, stays where the traces are (the frames buffered
        for the next send lie up to a batch ahead)."""
        return self._sent_tick if self._sent_tick is not None else self._now_tick

    def _log_ack(self, ack: Ack, tick: int) -> None:
        verdict = "accepted" if ack.accepted else "refused"
        text = (f"{ack.header.sender or '?'} {verdict} {ack.quantity} "
                f"({ack.request_sender or '?'} #{ack.request_seq}): {ack.detail}")
        self._text(f"{OPERATOR_ROOT}/ack", text, "INFO" if ack.accepted else "WARN", tick)

    def _on_stats(self, snapshot: dict) -> None:
        """Latency p50/p99/max, counters and numeric values of one service's statistics map."""
        import rerun as rr

        service = snapshot.get("service")
        if not isinstance(service, str) or not service:
            return
        service = _path_part(service)
        groups: dict[str, list[tuple[str, float]]] = {group: [] for group in _STATS_GROUPS}
        latency = snapshot.get("latency")
        for name, summary in (latency.items() if isinstance(latency, dict) else ()):
            if isinstance(summary, dict):
                values = [_number(summary.get(k)) for k in _LATENCY_KEYS]
                if any(math.isfinite(v) for v in values):
                    groups["latency"] += [(f"{_path_part(name)} {n}", v) for n, v in zip(_LATENCY_NAMES, values)]
        for group in ("counters", "values"):
            table = snapshot.get(group)
            for name, value in (table.items() if isinstance(table, dict) else ()):
                number = _number(value)
                if math.isfinite(number):
                    groups[group].append((_path_part(name), number))
        tick_ns = self._marker_tick() * TICK_NS
        if self._file is not None:
            indexes = self._indexes([self._now_cycle], [tick_ns])
            for group, pairs in groups.items():
                size = 3 if group == "latency" else 1
                for i in range(0, len(pairs), size):
                    name = pairs[i][0].split(" ")[0]
                    entity = f"{STATS_ROOT}/{service}/{group}/{name}"
                    if entity not in self._styled_stats and group == "latency":
                        self._file.log(entity, rr.SeriesLines(names=list(_LATENCY_NAMES),
                                                              colors=[PALETTE[c] for c in _LATENCY_COLORS]), static=True)
                        self._styled_stats.add(entity)
                    row = np.array([[v for _, v in pairs[i:i + size]]])
                    self._file.send_columns(entity, indexes=indexes, columns=rr.Scalars.columns(scalars=row))
        seen = self._stats_seen.get(service, 0)
        self._stats_seen[service] = seen + 1
        if self._live is None or seen % LIVE_STATS_EVERY:
            return
        for group, pairs in groups.items():
            if not pairs or group != ("values" if service == "viewer" else "latency"):
                continue  # live: what the stats tab shows (counters and the rest: valvebench status)
            entity = f"{STATS_ROOT}/{service}/{group}"
            names = self._live_stats.setdefault((service, group), [])
            values = dict(pairs)
            if any(name not in names for name in values):
                names += [name for name in values if name not in names]
                style = rr.SeriesLines(names=list(names))
                self._live.put("style", lambda e=entity, st=style: self._live.rec.log(e, st, static=True), 0, 0.0)
            row = np.array([[values.get(name, math.nan) for name in names]])
            self._live_put("stats", entity, [self._now_cycle], [tick_ns], row)

    # -- sending --------------------------------------------------------------------

    def _row(self, entity: str, cycle: int, t_ns: int, value: float) -> None:
        cycles, times, values = self._rows.setdefault(entity, ([], [], []))
        cycles.append(cycle)
        times.append(t_ns)
        values.append(float(value))
        self._pending_rows += 1

    @staticmethod
    def _indexes(cycles, times_ns, crank=None) -> list:
        import rerun as rr

        indexes = [rr.TimeColumn(SIM_TIME, duration=np.asarray(times_ns, dtype=np.int64).astype("timedelta64[ns]")),
                   rr.TimeColumn(CYCLE, sequence=np.asarray(cycles, dtype=np.int64))]
        if crank is not None:
            indexes.append(rr.TimeColumn(CRANK, sequence=crank))
        return indexes

    def _live_put(self, kind: str, entity: str, cycles, times_ns, rows: np.ndarray, crank=None) -> None:
        import rerun as rr

        indexes, columns = self._indexes(cycles, times_ns, crank), rr.Scalars.columns(scalars=rows)
        self._live.put(kind, lambda: self._live.rec.send_columns(entity, indexes=indexes, columns=columns),
                       rows.nbytes + len(times_ns) * (24 if crank is not None else 16), float(np.max(times_ns)) * 1e-9)

    def _text(self, entity: str, text: str, level: str, tick: int) -> None:
        import rerun as rr

        cycles, times = [self._now_cycle], [tick * TICK_NS]
        if self._file is not None:
            self._file.send_columns(entity, indexes=self._indexes(cycles, times),
                                    columns=rr.TextLog.columns(text=[text], level=[level]))
        if self._live is not None:
            indexes, columns = self._indexes(cycles, times), rr.TextLog.columns(text=[text], level=[level])
            self._live.put("text", lambda: self._live.rec.send_columns(entity, indexes=indexes, columns=columns),
                           len(text), tick * TICK_S)

    def _flush(self, final: bool = False) -> None:
        """Send the buffered frame samples and per-event rows in columns."""
        import rerun as rr

        if self._frames:
            ticks, cycles, *values = self._frame_columns()
            self._frames.clear()
            self._sent_tick = int(ticks[-1])
            self._pending_ticks = 0
            live_extra = self._live_frame_extras(cycles) if self._live is not None else None
            self._cycle_starts(ticks, cycles)
            if self._file is not None:
                crank_abs = _crank_timeline(cycles, values[CRANK_COLUMN])
                for series, column in zip(FRAME_SERIES, values):
                    if self._file_compact and series.noisy:
                        continue  # sent as its envelope
                    rows = polyline_knots(ticks, column) if self._file_compact else slice(None)
                    indexes = self._indexes(cycles[rows], ticks[rows] * TICK_NS, crank_abs[rows])
                    self._file.send_columns(series.entity, indexes=indexes,
                                            columns=rr.Scalars.columns(scalars=column[rows]))
            if self._live is not None:
                self._send_envelope(ticks, cycles, np.column_stack((*values, *live_extra)), final)
            elif self._file_compact and self._file is not None:  # only what the file's envelopes need
                self._send_envelope(ticks, cycles, np.column_stack([values[i] for i in self._envelope_layout]),
                                    final)
        elif final and self._carry is not None:
            self._send_envelope(*self._carry, final=True)
        if self._rows:
            for entity, (cycles, times, values) in self._rows.items():
                self._file.send_columns(entity, indexes=self._indexes(cycles, times),
                                        columns=rr.Scalars.columns(scalars=np.asarray(values)))
            self._rows.clear()
        if self._live_events:
            newest = max(self._live_events)
            ready = sorted(c for c, (_, _, parts) in self._live_events.items()
                           if final or len(parts) == len(_EVENT_PARTS) or c <= newest - _EVENT_WAIT_CYCLES)
            if ready:
                rows = [self._live_events.pop(c) for c in ready]
                times, table = [t for t, _, _ in rows], np.stack([r for _, r, _ in rows])
                for entity, picks in _LIVE_EVENT_COLUMNS.items():
                    self._live_put("events", entity, ready, times, table[:, picks])
        self._pending_rows = 0

    def _live_frame_extras(self, cycles: np.ndarray) -> tuple[np.ndarray, ...]:
        """The reference in force at each sample, for the live frame row."""
        unique = np.unique(cycles)
        known = sorted(self._refs)
        ref_of = {}
        for c in unique.tolist():
            before = [k for k in known if k <= c]
            ref_of[c] = self._refs[before[-1]] if before else math.nan
        return (np.array([ref_of[c] for c in unique.tolist()])[np.searchsorted(unique, cycles)],)

    def _send_envelope(self, ticks, cycles, columns, final: bool) -> None:
        """Reduce frame columns to their envelope and send it (file, live); hold back an unfinished bucket."""
        import rerun as rr

        if self._carry is not None:
            held, self._carry = self._carry, None
            ticks, cycles, columns = (np.concatenate([a, b]) for a, b in zip(held, (ticks, cycles, columns)))
        bucket = self._bucket
        if not final and bucket > 1 and (int(ticks[-1]) + 1) % bucket:
            # the unfinished last bucket, a suffix (ticks increase), waits for the next batch
            cut = int(np.searchsorted(ticks, (int(ticks[-1]) // bucket) * bucket))
            if cut > 0:
                self._carry = (ticks[cut:], cycles[cut:], columns[cut:])
                ticks, cycles, columns = ticks[:cut], cycles[:cut], columns[:cut]
        rows, out = envelope(ticks, columns, bucket)
        row_ticks, row_cycles = ticks[rows], cycles[rows]
        at = {column: j for j, column in enumerate(self._envelope_layout)}
        if self._file_compact and self._file is not None:
            crank_abs = _crank_timeline(row_cycles, columns[rows, at[CRANK_COLUMN]])
            indexes = self._indexes(row_cycles, row_ticks * TICK_NS, crank_abs)
            for i in _NOISY_COLUMNS:
                self._file.send_columns(FRAME_SERIES[i].entity, indexes=indexes,
                                        columns=rr.Scalars.columns(scalars=out[:, at[i]]))
        if self._live is not None:  # the live viewer follows sim_time: no crank timeline, fewer bytes
            for entity, picks in _LIVE_FRAME_COLUMNS.items():
                self._live_put("frames", entity, row_cycles, row_ticks * TICK_NS, out[:, picks])


def _check_complete(path: str | os.PathLike[str]) -> None:
    """Raise OSError if the closed ``.rrd`` file at ``path`` lacks its footer: a write failed
    (a full disk, a file-size limit) and the SDK only logged it. A file cut short in its last
    batch has no other sign: the writer thread dies, and the flush fails, only on a failure
    before the end."""
    import warnings

    from rerun.chunk import RrdReader

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            RrdReader(path)  # reads the footer only
        except (RuntimeError, OSError, ValueError) as exc:
            raise OSError(f"it cannot be read back: {exc}") from None
    if any("footer" in str(w.message) for w in caught):
        raise OSError("its end (the footer) was not written")


def _crank_timeline(cycles: np.ndarray, crank_deg: np.ndarray) -> np.ndarray:
    """The absolute crank angle in 1/3° (the ``crank_third_deg`` timeline)."""
    return np.rint((np.asarray(cycles) * 720.0 + crank_deg) * 3.0).astype(np.int64)


def _series_lines(rr, table: tuple[Series, ...], step: bool = False):
    """Static style of an entity's series: names, colours, min/max aggregation when zoomed out."""
    kwargs = {"interpolation_mode": "StepAfter"} if step else {}
    return rr.SeriesLines(names=[s.label for s in table], colors=[PALETTE[s.color] for s in table],
                          aggregation_policy="MinMax", **kwargs)


def _path_part(name: object) -> str:
    """One entity-path part from a name off the wire: safe characters only, bounded length."""
    return _PATH_UNSAFE.sub("_", str(name))[:64] or "_"


def _number(value: object) -> float:
    """A float from a statistics value (a bool counts 0/1); NaN for anything that is not a number."""
    return float(value) if isinstance(value, (bool, int, float)) else math.nan


__all__ = ["APPLICATION_ID", "CYCLE", "ENVELOPE_BUCKET_TICKS", "EVENT_ROOT", "LIVE_ENTITIES", "LIVE_PLOTS", "NULL_TRACER",
           "NullTracer", "PLOTS", "RerunSinks", "RerunTracer", "SIM_TIME", "Series", "Tracer", "blueprint", "envelope",
           "has_display", "polyline_knots", "web_viewer_address"]
