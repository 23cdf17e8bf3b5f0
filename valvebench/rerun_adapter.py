"""The one adapter to Rerun: bench messages in, a Rerun recording out.

Nothing else in the project imports ``rerun``; this module imports it only when a
`RerunTracer` is made, so `NullTracer` (the default of the batch runner) costs
neither the import nor any logging.

A tracer receives every message of the bench as it flows, as
``on_message(topic_name, msg)``: the very objects of ``common.messages`` (frames,
truths, schedules, estimates, commands, injections, acks) and the plain maps of
the ``stats`` topic. `RerunTracer` turns them into

- entities that mirror the topics (``plant/frame/lift``, ``cpu2/estimates/zeta_close_hat``,
  ``plant/truth/oil_temp``, ``cpu1/command/lag/integral``, ``operator/injection``,
  ``stats/cpu2/latency/frame_exec``, …; docs/viewer.md lists them with their units);
- timelines: ``sim_time`` (a duration, simulated seconds of the 40 µs tick grid),
  ``cycle`` (a sequence, the engine cycle) and, for the 40 µs samples,
  ``crank_third_deg`` (the absolute crank angle since the start in 1/3°, so that it only
  never goes back; the angle within the cycle is the value series ``plant/frame/crank``);
- a blueprint (`blueprint`) and static series styles, sent once.

Frames (40 µs samples) and per-event values are buffered and sent in columns
(``send_columns``) every ``batch_s`` simulated seconds, because one ``log`` call per
sample would be slower than the bench. Statistics and operator markers are rare and
logged one by one, at the latest simulated time the tracer has seen (they carry no
simulated time of their own).

Live decimation: a file sink keeps every sample. When a live sink (spawned native
viewer or served web viewer) is asked for with ``live_every_n > 1``, the live sink
gets its own recording stream (same application and recording id) that receives
only frame samples whose tick is a multiple of ``live_every_n``; per-event values,
markers and statistics go to both streams in full.
"""

from __future__ import annotations

import logging
import math
import os
import re
import sys
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol
from urllib.parse import quote

import numpy as np

from common.messages import Ack, EventCommand, EventEstimates, Frame, GroundTruth, Injection, SolenoidSchedule
from common.timebase import TICK_NS, TICK_S
from common.topics import TOPICS

log = logging.getLogger(__name__)

APPLICATION_ID = "valvebench"
"""Rerun application id of every bench recording (the blueprint is kept per application)."""

SIM_TIME = "sim_time"
"""Timeline of simulated time (duration, seconds of the 40 µs grid)."""
CYCLE = "cycle"
CRANK = "crank_third_deg"
"""Timeline of the 40 µs samples in crank angle: absolute since the start, in 1/3° (CPU1's
output resolution), so that it only grows; crank angle in the cycle is the series
``plant/frame/crank``."""
"""Timeline of the engine cycle (sequence)."""

FRAME_ROOT = TOPICS["frame"].suffix
TRUTH_ROOT = TOPICS["truth"].suffix
SCHEDULE_ROOT = TOPICS["schedule"].suffix
ESTIMATES_ROOT = TOPICS["estimates"].suffix
COMMAND_ROOT = TOPICS["command"].suffix
OPERATOR_ROOT = "operator"
STATS_ROOT = "stats"

REF_LIFT = f"{COMMAND_ROOT}/ref_lift"
"""The lift reference in force, stepped at every cycle start seen in the frames."""

_MAX_PENDING_ROWS = 4096
"""Per-event rows sent at once even when no frames arrive to push them out."""
_KEEP_CYCLES = 16
"""Cycles of references and cycle-start times kept for late commands."""

_BLUE, _ORANGE, _GREEN, _RED, _PURPLE, _GREY, _BROWN = (
    (31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (127, 127, 127), (140, 86, 75))

# entity → (legend label with unit, colour); "hat" values in colour, the plant's truth in grey
_FRAME_SERIES: dict[str, tuple[str, tuple[int, int, int]]] = {
    f"{FRAME_ROOT}/lift": ("lift [mm]", _BLUE),
    f"{FRAME_ROOT}/coil1": ("coil 1 [A]", _ORANGE),
    f"{FRAME_ROOT}/coil2": ("coil 2 [A]", _GREEN),
    f"{FRAME_ROOT}/supply": ("supply pressure [kPa]", _PURPLE),
    f"{FRAME_ROOT}/crank": ("crank angle [deg]", _BROWN),
    f"{FRAME_ROOT}/sol1": ("solenoid 1 command, read back (0/1)", _ORANGE),
    f"{FRAME_ROOT}/sol2": ("solenoid 2 command, read back (0/1)", _GREEN),
}
_EVENT_SERIES: dict[str, tuple[str, tuple[int, int, int]]] = {
    f"{COMMAND_ROOT}/lift_error": ("lift error, reference − measured [mm]", _RED),
    f"{COMMAND_ROOT}/lag/total": ("lag Δt_s [ms]", _BLUE),
    f"{COMMAND_ROOT}/lag/feedforward": ("feedforward [ms]", _ORANGE),
    f"{COMMAND_ROOT}/lag/proportional": ("P part [ms]", _GREEN),
    f"{COMMAND_ROOT}/lag/integral": ("I part [ms]", _PURPLE),
    f"{COMMAND_ROOT}/closed_loop": ("closed loop (0/1)", _GREY),
    f"{COMMAND_ROOT}/sol1_on": ("solenoid 1 on [deg]", _ORANGE),
    f"{COMMAND_ROOT}/sol1_off": ("solenoid 1 off [deg]", _GREEN),
    f"{COMMAND_ROOT}/timing_saturated": ("timing loop at a limit (0/1)", _RED),
    f"{COMMAND_ROOT}/ref_open": ("opening reference [deg]", _RED),
    f"{COMMAND_ROOT}/ref_close": ("closing reference [deg]", _RED),
    f"{ESTIMATES_ROOT}/open_deg": ("measured opening angle [deg]", _BLUE),
    f"{ESTIMATES_ROOT}/close_deg": ("measured closing angle [deg]", _BLUE),
    f"{SCHEDULE_ROOT}/sol1_on": ("scheduled solenoid 1 on [deg]", _ORANGE),
    f"{SCHEDULE_ROOT}/sol1_off": ("scheduled solenoid 1 off [deg]", _GREEN),
    f"{ESTIMATES_ROOT}/lift": ("measured lift [mm]", _BLUE),
    f"{ESTIMATES_ROOT}/area": ("measured lift integral [mm·ms]", _BLUE),
    f"{ESTIMATES_ROOT}/open": ("measured opening [ms]", _BLUE),
    f"{ESTIMATES_ROOT}/close": ("measured closing [ms]", _BLUE),
    f"{ESTIMATES_ROOT}/zeta_open_hat": ("ζ̂_o", _BLUE),
    f"{ESTIMATES_ROOT}/zeta_close_hat": ("ζ̂_c", _BLUE),
    f"{ESTIMATES_ROOT}/zeta_open_converged": ("ζ̂_o converged (0/1)", _ORANGE),
    f"{ESTIMATES_ROOT}/zeta_close_converged": ("ζ̂_c converged (0/1)", _GREEN),
    f"{ESTIMATES_ROOT}/delta1_hat": ("δ̂1 [ms]", _BLUE),
    f"{ESTIMATES_ROOT}/delta2_hat": ("δ̂2 [ms]", _BLUE),
    f"{ESTIMATES_ROOT}/delta1_off_hat": ("δ̂1,off [ms]", _BLUE),
    f"{ESTIMATES_ROOT}/supply": ("measured supply, opening window [kPa]", _ORANGE),
    f"{ESTIMATES_ROOT}/valid": ("event valid (0/1)", _GREY),
    f"{TRUTH_ROOT}/lift": ("true lift [mm]", _GREY),
    f"{TRUTH_ROOT}/area": ("true lift integral [mm·ms]", _GREY),
    f"{TRUTH_ROOT}/open": ("true opening [ms]", _GREY),
    f"{TRUTH_ROOT}/close": ("true closing [ms]", _GREY),
    f"{TRUTH_ROOT}/seat_speed": ("seating speed [m/s]", _RED),
    f"{TRUTH_ROOT}/zeta_open": ("true ζ_o", _GREY),
    f"{TRUTH_ROOT}/zeta_close": ("true ζ_c", _GREY),
    f"{TRUTH_ROOT}/delta1": ("true δ1 [ms]", _GREY),
    f"{TRUTH_ROOT}/delta2": ("true δ2 [ms]", _GREY),
    f"{TRUTH_ROOT}/delta1_off": ("true δ1,off [ms]", _GREY),
    f"{TRUTH_ROOT}/oil_temp": ("oil temperature [°C]", _RED),
    f"{TRUTH_ROOT}/supply": ("true supply [kPa]", _GREY),
    f"{TRUTH_ROOT}/rpm": ("engine speed [r/min]", _BROWN),
    f"{TRUTH_ROOT}/interlock_trips": ("interlock trips", _RED),
}
_STEP_SERIES: dict[str, tuple[str, tuple[int, int, int]]] = {
    REF_LIFT: ("lift reference [mm]", _RED),
}
"""Series drawn as steps: the value holds until the next change."""

_LATENCY_NAMES = ("p50 [ms]", "p99 [ms]", "max [ms]")
_LATENCY_KEYS = ("p50_ms", "p99_ms", "max_ms")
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


@dataclass(frozen=True)
class RerunSinks:
    """Where a `RerunTracer` sends its recording.

    Parameters
    ----------
    rrd_path : str, path-like or None
        Write a ``.rrd`` file here (overwritten), at full rate.
    spawn : bool
        Start the native Rerun viewer and stream to it (needs a display).
    serve_web : bool
        Host a gRPC server on ``grpc_port`` and Rerun's web viewer on ``web_port``.
    web_port : int
        HTTP port of the web viewer.
    grpc_port : int
        Port of the gRPC server the web viewer reads from; a spawned viewer
        listens on it too, or on ``grpc_port + 1`` when both live sinks are on.
    live_every_n : int
        Live sinks get every Nth frame sample (those whose tick is a multiple of
        N); 1 sends every sample. The file always keeps every sample.
    """

    rrd_path: str | os.PathLike[str] | None = None
    spawn: bool = False
    serve_web: bool = False
    web_port: int = 9090
    grpc_port: int = 9876
    live_every_n: int = 5

    def __post_init__(self) -> None:
        if self.rrd_path is None and not (self.spawn or self.serve_web):
            raise ValueError("no Rerun sink: give an .rrd path, spawn or serve_web")
        if self.live_every_n < 1:
            raise ValueError(f"live_every_n must be >= 1, got {self.live_every_n}")
        for name in ("web_port", "grpc_port"):
            port = getattr(self, name)
            if not 0 < port < 65535:
                raise ValueError(f"{name} {port} is not a TCP port")

    @property
    def live(self) -> bool:
        """True when a viewer is fed while the bench runs."""
        return self.spawn or self.serve_web


def blueprint():
    """The layout of a bench recording: the valve lift on top, tabs of details below.

    Returns
    -------
    rerun.blueprint.Blueprint
        Top: lift against the reference (``sim_time``). Tabs: coils, per event,
        identification, delays, timing, oil & supply, operator log, stats. The time
        panel starts on ``sim_time``; per-event views read best on ``cycle``.
    """
    import rerun.blueprint as rrb

    def series(name: str, *entities: str):
        return rrb.TimeSeriesView(name=name, origin="/", contents=list(entities))

    est, tru, cmd = ESTIMATES_ROOT, TRUTH_ROOT, COMMAND_ROOT
    tabs = rrb.Tabs(
        rrb.Vertical(series("coil currents", f"{FRAME_ROOT}/coil1", f"{FRAME_ROOT}/coil2"),
                     series("solenoid commands", f"{FRAME_ROOT}/sol1", f"{FRAME_ROOT}/sol2"),
                     series("crank angle", f"{FRAME_ROOT}/crank"), name="coils"),
        rrb.Vertical(series("lift per event", f"{est}/lift", f"{tru}/lift", REF_LIFT),
                     series("lift error", f"{cmd}/lift_error"),
                     series("lag command", f"{cmd}/lag/**", f"{cmd}/closed_loop"), name="per event"),
        rrb.Vertical(series("opening damping ζ_o", f"{est}/zeta_open_hat", f"{tru}/zeta_open"),
                     series("closing damping ζ_c", f"{est}/zeta_close_hat", f"{tru}/zeta_close"),
                     series("converged", f"{est}/zeta_open_converged", f"{est}/zeta_close_converged"),
                     row_shares=[2, 2, 1], name="identification"),
        rrb.Vertical(series("δ1: solenoid 1 on delay", f"{est}/delta1_hat", f"{tru}/delta1"),
                     series("δ2: solenoid 2 delay", f"{est}/delta2_hat", f"{tru}/delta2"),
                     series("δ1,off: solenoid 1 off delay", f"{est}/delta1_off_hat", f"{tru}/delta1_off"),
                     name="delays"),
        rrb.Vertical(series("opening time from solenoid 1 on", f"{est}/open", f"{tru}/open"),
                     series("closing time from solenoid 1 on", f"{est}/close", f"{tru}/close"),
                     series("opening angle against its reference", f"{est}/open_deg", f"{cmd}/ref_open"),
                     series("closing angle against its reference", f"{est}/close_deg", f"{cmd}/ref_close"),
                     series("solenoid 1 angles", f"{cmd}/sol1_on", f"{cmd}/sol1_off", f"{cmd}/timing_saturated"),
                     series("seating speed", f"{tru}/seat_speed"), name="timing"),
        rrb.Vertical(series("oil temperature", f"{tru}/oil_temp"),
                     series("supply pressure", f"{FRAME_ROOT}/supply", f"{est}/supply", f"{tru}/supply"),
                     series("engine speed", f"{tru}/rpm"), name="oil & supply"),
        rrb.TextLogView(name="operator log", origin=OPERATOR_ROOT),
        rrb.Grid(*(rrb.TimeSeriesView(name=f"{service} statistics", origin=f"{STATS_ROOT}/{service}")
                   for service in ("plant", "cpu2", "cpu1", "viewer")), name="stats"),
        name="details",
    )
    valve = series("valve: lift and reference", f"{FRAME_ROOT}/lift", REF_LIFT)
    return rrb.Blueprint(rrb.Vertical(valve, tabs, row_shares=[1, 2]), rrb.TimePanel(timeline=SIM_TIME),
                         collapse_panels=False)


def has_display() -> bool:
    """Whether a native viewer window can open here (Linux needs X11 or Wayland)."""
    if sys.platform in ("win32", "darwin"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


@dataclass
class _Stream:
    """One Rerun recording stream and the frame decimation it gets."""

    rec: object
    every_n: int


class RerunTracer:
    """Logs the bench's messages to Rerun (file, native viewer, web viewer).

    Parameters
    ----------
    recording_name : str
        Name shown in the viewer's recording list.
    sinks : RerunSinks, str or path-like
        Where to send the recording; a path alone means a ``.rrd`` file only.
    recording_id : str or None
        Rerun recording id; a fresh UUID when None. Processes that log with the
        same application and recording id share one recording.
    batch_s : float
        Simulated seconds of frames buffered before they are sent in columns;
        per-event values are sent with them.

    Attributes
    ----------
    web_address : str or None
        Address of the served web viewer, when ``serve_web``.
    frame_samples : int
        Frame samples taken so far (each one goes to the file).
    """

    def __init__(self, recording_name: str, sinks: RerunSinks | str | os.PathLike[str], *,
                 recording_id: str | None = None, batch_s: float = 0.25) -> None:
        import rerun as rr

        if not isinstance(sinks, RerunSinks):
            sinks = RerunSinks(rrd_path=sinks)
        if not batch_s > 0:
            raise ValueError(f"batch_s must be > 0, got {batch_s}")
        self.sinks = sinks
        self.web_address: str | None = None
        self.frame_samples = 0
        self._batch_ticks = max(int(round(batch_s / TICK_S)), 1)
        recording_id = recording_id or uuid.uuid4().hex
        bp = blueprint()
        self._streams: list[_Stream] = []
        # one stream can feed file and viewer only when both get every sample
        shared = sinks.rrd_path is not None and sinks.live and sinks.live_every_n == 1
        if sinks.rrd_path is not None:
            rec = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id)
            rec.set_sinks(rr.FileSink(Path(sinks.rrd_path)), *(self._live_sinks(rec) if shared else ()),
                          default_blueprint=bp)
            self._streams.append(_Stream(rec, 1))
        if sinks.live and not shared:
            rec = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id)
            rec.set_sinks(*self._live_sinks(rec), default_blueprint=bp)
            self._streams.append(_Stream(rec, sinks.live_every_n))
        if self.web_address is not None:
            rr.serve_web_viewer(web_port=sinks.web_port, open_browser=False,
                                connect_to=f"rerun+http://localhost:{sinks.grpc_port}/proxy")
        for stream in self._streams:
            stream.rec.send_recording_name(recording_name)
            self._log_styles(stream.rec)
        self._closed = False
        # where the current run sits on the recorded timelines (begin_run shifts it)
        self._tick_offset = 0
        self._cycle_offset = 0
        self._end_tick = 0
        self._end_cycle = 0
        self._now_tick = 0
        self._now_cycle = 0
        self._runs = 0
        # frame columns waiting to be sent
        self._frames: list[Frame] = []
        self._pending_ticks = 0
        self._last_frame_cycle: int | None = None
        # per-event rows waiting to be sent: entity → (cycles, times in ns, values)
        self._rows: dict[str, tuple[list[int], list[int], list[float]]] = {}
        self._pending_rows = 0
        # lift references by cycle, and cycle start times, for the held reference
        self._refs: dict[int, float] = {}
        self._cycle_start_ns: dict[int, int] = {}
        self._styled_stats: set[str] = set()

    def _live_sinks(self, rec) -> list:
        """The gRPC sinks of the live viewers (spawning the native one)."""
        import rerun as rr

        sinks, out = self.sinks, []
        if sinks.serve_web:
            out.append(rr.GrpcServerSink(port=sinks.grpc_port))
            viewer_url = quote(f"rerun+http://localhost:{sinks.grpc_port}/proxy", safe="")
            self.web_address = f"http://localhost:{sinks.web_port}/?url={viewer_url}"
        if sinks.spawn:
            port = sinks.grpc_port + 1 if sinks.serve_web else sinks.grpc_port
            rec.spawn(port=port, connect=False)
            out.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{port}/proxy"))
        return out

    @staticmethod
    def _log_styles(rec) -> None:
        import rerun as rr

        for entity, (name, color) in {**_FRAME_SERIES, **_EVENT_SERIES}.items():
            rec.log(entity, rr.SeriesLines(names=name, colors=[color]), static=True)
        for entity, (name, color) in _STEP_SERIES.items():
            rec.log(entity, rr.SeriesLines(names=name, colors=[color], interpolation_mode="StepAfter"),
                    static=True)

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
        self._flush()
        if self._end_tick or self._end_cycle:  # something is recorded: start after it
            self._tick_offset, self._cycle_offset = self._end_tick, self._end_cycle
            self._refs.clear()
            self._cycle_start_ns.clear()
            self._last_frame_cycle = None
        self._runs += 1
        self._now_tick, self._now_cycle = self._tick_offset, self._cycle_offset
        self._text(f"{OPERATOR_ROOT}/run", f"run {self._runs}: {label}", "INFO")

    def close(self) -> None:
        """Send the buffered columns, flush and finish every sink (the file gets its footer)."""
        if self._closed:
            return
        self._flush()
        self._closed = True
        for stream in self._streams:
            stream.rec.flush()
            stream.rec.disconnect()

    def __enter__(self) -> RerunTracer:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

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
        self.frame_samples += n
        self._see(frame.tick0 + self._tick_offset + n - 1, frame.cycle0 + self._cycle_offset)

    def _frame_columns(self) -> tuple[np.ndarray, ...]:
        """Recorded ticks and cycles, and the value columns in `_FRAME_SERIES` order, of the buffered frames.

        A sample's cycle is ``floor(crank_abs_deg / 720)``; the crank series is the angle
        within it.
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
        if known:
            self._row(REF_LIFT, cycle, t_ns, self._refs[max(known)])
        for old in [c for c in self._cycle_start_ns if c < cycle - _KEEP_CYCLES]:
            del self._cycle_start_ns[old]
        for old in [c for c in self._refs if c < cycle - _KEEP_CYCLES]:
            del self._refs[old]

    def _on_command(self, cmd: EventCommand) -> None:
        t_ns, cycle = self._event_time(cmd.header.sample_t_ns, cmd.cycle)
        self._refs[cycle] = cmd.ref_lift_m * 1e3
        if cycle in self._cycle_start_ns:  # came after its cycle had started
            self._row(REF_LIFT, cycle, self._cycle_start_ns[cycle], cmd.ref_lift_m * 1e3)
        root = COMMAND_ROOT
        self._rows_at(cycle, t_ns, (
            (f"{root}/lift_error", cmd.lift_error_m * 1e3),
            (f"{root}/lag/total", cmd.lag_s * 1e3),
            (f"{root}/lag/feedforward", cmd.lag_ff_s * 1e3),
            (f"{root}/lag/proportional", cmd.lag_p_s * 1e3),
            (f"{root}/lag/integral", cmd.lag_i_s * 1e3),
            (f"{root}/closed_loop", float(cmd.closed_loop)),
            (f"{root}/sol1_on", cmd.sol1_on_deg),
            (f"{root}/sol1_off", cmd.sol1_off_deg),
            (f"{root}/timing_saturated", float(cmd.timing_saturated)),
            (f"{root}/ref_open", cmd.ref_open_deg),
            (f"{root}/ref_close", cmd.ref_close_deg),
        ))

    def _on_estimates(self, est: EventEstimates) -> None:
        t_ns, cycle = self._event_time(est.header.sample_t_ns, est.cycle)
        root = ESTIMATES_ROOT
        self._rows_at(cycle, t_ns, (
            (f"{root}/lift", est.lift_m * 1e3),
            (f"{root}/area", est.area_m_s * 1e6),
            (f"{root}/open", est.open_s * 1e3),
            (f"{root}/close", est.close_s * 1e3),
            (f"{root}/open_deg", est.open_deg),
            (f"{root}/close_deg", est.close_deg),
            (f"{root}/zeta_open_hat", est.zeta_open_hat),
            (f"{root}/zeta_close_hat", est.zeta_close_hat),
            (f"{root}/zeta_open_converged", float(est.zeta_open_converged)),
            (f"{root}/zeta_close_converged", float(est.zeta_close_converged)),
            (f"{root}/delta1_hat", est.delta1_hat_s * 1e3),
            (f"{root}/delta2_hat", est.delta2_hat_s * 1e3),
            (f"{root}/delta1_off_hat", est.delta1_off_hat_s * 1e3),
            (f"{root}/supply", est.supply_pa * 1e-3),
            (f"{root}/valid", float(est.valid)),
        ))

    def _on_truth(self, tru: GroundTruth) -> None:
        t_ns, cycle = self._event_time(tru.header.sample_t_ns, tru.cycle)
        root = TRUTH_ROOT
        self._rows_at(cycle, t_ns, (
            (f"{root}/lift", tru.lift_m * 1e3),
            (f"{root}/area", tru.area_m_s * 1e6),
            (f"{root}/open", tru.open_s * 1e3),
            (f"{root}/close", tru.close_s * 1e3),
            (f"{root}/seat_speed", tru.seat_speed_m_s),
            (f"{root}/zeta_open", tru.zeta_open),
            (f"{root}/zeta_close", tru.zeta_close),
            (f"{root}/delta1", tru.delta1_s * 1e3),
            (f"{root}/delta2", tru.delta2_s * 1e3),
            (f"{root}/delta1_off", tru.delta1_off_s * 1e3),
            (f"{root}/oil_temp", tru.oil_temp_c),
            (f"{root}/supply", tru.supply_pa * 1e-3),
            (f"{root}/rpm", tru.rpm),
            (f"{root}/interlock_trips", float(tru.interlock_trips)),
        ))

    def _on_schedule(self, sched: SolenoidSchedule) -> None:
        """The commanded solenoid-1 angles, relative to their cycle (the edges as fired are the
        frames' read-back)."""
        t_ns, cycle = self._event_time(sched.header.t_ns, sched.cycle)
        if sched.active:
            start = 720.0 * sched.cycle
            self._rows_at(cycle, t_ns, ((f"{SCHEDULE_ROOT}/sol1_on", sched.sol1_on_deg - start),
                                        (f"{SCHEDULE_ROOT}/sol1_off", sched.sol1_off_deg - start)))

    def _on_injection(self, inj: Injection) -> None:
        who = f"{inj.header.sender or '?'} #{inj.header.seq}"
        if inj.clear:
            text = f"clear {inj.quantity} ({who})"
        else:
            ramp = f" over {inj.ramp_s:g} s" if inj.ramp_s > 0 else " (step)"
            text = f"set {inj.quantity} = {inj.value:g}{ramp} ({who})"
        self._text(f"{OPERATOR_ROOT}/injection", text, "INFO")

    def _on_ack(self, ack: Ack) -> None:
        verdict = "accepted" if ack.accepted else "refused"
        text = (f"{ack.header.sender or '?'} {verdict} {ack.quantity} "
                f"({ack.request_sender or '?'} #{ack.request_seq}): {ack.detail}")
        self._text(f"{OPERATOR_ROOT}/ack", text, "INFO" if ack.accepted else "WARN")

    def _on_stats(self, snapshot: dict) -> None:
        """Latency p50/p99/max, counters and numeric values of one service's statistics map."""
        import rerun as rr

        service = snapshot.get("service")
        if not isinstance(service, str) or not service:
            return
        root = f"{STATS_ROOT}/{_path_part(service)}"
        scalars: list[tuple[str, list[float]]] = []
        latency = snapshot.get("latency")
        for name, summary in (latency.items() if isinstance(latency, dict) else ()):
            if isinstance(summary, dict):
                values = [_number(summary.get(k)) for k in _LATENCY_KEYS]
                if any(math.isfinite(v) for v in values):
                    scalars.append((f"{root}/latency/{_path_part(name)}", values))
        for group in ("counters", "values"):
            table = snapshot.get(group)
            for name, value in (table.items() if isinstance(table, dict) else ()):
                number = _number(value)
                if math.isfinite(number):
                    scalars.append((f"{root}/{group}/{_path_part(name)}", [number]))
        for stream in self._streams:
            self._set_now(stream.rec)
            for entity, values in scalars:
                if entity not in self._styled_stats and "/latency/" in entity:
                    stream.rec.log(entity, rr.SeriesLines(names=list(_LATENCY_NAMES),
                                                          colors=[_BLUE, _ORANGE, _RED]), static=True)
                stream.rec.log(entity, rr.Scalars(values))
        self._styled_stats.update(entity for entity, _ in scalars)

    # -- sending --------------------------------------------------------------------

    def _row(self, entity: str, cycle: int, t_ns: int, value: float) -> None:
        cycles, times, values = self._rows.setdefault(entity, ([], [], []))
        cycles.append(cycle)
        times.append(t_ns)
        values.append(float(value))
        self._pending_rows += 1

    def _rows_at(self, cycle: int, t_ns: int, pairs: tuple[tuple[str, float], ...]) -> None:
        for entity, value in pairs:
            self._row(entity, cycle, t_ns, value)

    def _set_now(self, rec) -> None:
        rec.set_time(SIM_TIME, duration=np.timedelta64(self._now_tick * TICK_NS, "ns"))
        rec.set_time(CYCLE, sequence=self._now_cycle)

    def _text(self, entity: str, text: str, level: str) -> None:
        import rerun as rr

        for stream in self._streams:
            self._set_now(stream.rec)
            stream.rec.log(entity, rr.TextLog(text, level=level))

    def _flush(self) -> None:
        """Send the buffered frame samples and per-event rows in columns."""
        import rerun as rr

        if self._frames:
            ticks, cycles, *values = self._frame_columns()
            self._frames.clear()
            self._cycle_starts(ticks, cycles)
            self._pending_ticks = 0
            for stream in self._streams:
                keep = slice(None) if stream.every_n == 1 else ticks % stream.every_n == 0
                crank_abs = np.rint((cycles[keep] * 720.0 + values[4][keep]) * 3.0).astype(np.int64)
                indexes = [rr.TimeColumn(SIM_TIME, duration=(ticks[keep] * TICK_NS).astype("timedelta64[ns]")),
                           rr.TimeColumn(CYCLE, sequence=cycles[keep]),
                           rr.TimeColumn(CRANK, sequence=crank_abs)]
                for entity, column in zip(_FRAME_SERIES, values):
                    stream.rec.send_columns(entity, indexes=indexes, columns=rr.Scalars.columns(scalars=column[keep]))
        if self._rows:
            for entity, (cycles, times, values) in self._rows.items():
                indexes = [rr.TimeColumn(SIM_TIME, duration=np.asarray(times, dtype="timedelta64[ns]")),
                           rr.TimeColumn(CYCLE, sequence=cycles)]
                for stream in self._streams:
                    stream.rec.send_columns(entity, indexes=indexes,
                                            columns=rr.Scalars.columns(scalars=np.asarray(values)))
            self._rows.clear()
            self._pending_rows = 0


def _path_part(name: object) -> str:
    """One entity-path part from a name off the wire: safe characters only, bounded length."""
    return _PATH_UNSAFE.sub("_", str(name))[:64] or "_"


def _number(value: object) -> float:
    """A float from a statistics value (a bool counts 0/1); NaN for anything that is not a number."""
    return float(value) if isinstance(value, (bool, int, float)) else math.nan


__all__ = ["APPLICATION_ID", "CYCLE", "NULL_TRACER", "NullTracer", "RerunSinks", "RerunTracer", "SIM_TIME",
           "Tracer", "blueprint", "has_display"]
