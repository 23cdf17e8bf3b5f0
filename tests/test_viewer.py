"""The Rerun adapter and the viewer bridge (valvebench/rerun_adapter.py, valvebench/viewer.py).

A short closed-loop run with an oil-temperature step is recorded to an .rrd file and
read back with Rerun's own reader (``rerun.chunk.RrdReader``); the viewer's loop is
driven through an in-memory bus with hand-made and garbage payloads; and a tracer
must never change what the bench computes.
"""

from __future__ import annotations

import dataclasses
import inspect
import math
import signal
import subprocess
import threading
import time
import warnings
from collections import defaultdict

import numpy as np
import pyarrow as pa
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from rerun.chunk import RrdReader

from common.bus import LocalNetwork
from common.messages import Ack, EventCommand, Frame, Header, Injection
from common.topics import NODES
from common.scenario import parse_scenario
from common.timebase import TICK_NS
from valvebench.rerun_adapter import (COMMAND_SERIES, ENVELOPE_BUCKET_TICKS, ESTIMATE_SERIES, EVENT_ROOT, KNOT_TOLERANCE,
                                      FRAME_ROOT, FRAME_SERIES, LIVE_BATCH_S, LIVE_ENTITIES, LIVE_EVENT_WINDOW_S,
                                      LIVE_FAST_WINDOW_S, LIVE_PLOTS, NULL_TRACER, PLOTS, REF_HELD, SIM_TIME, STATS_ROOT,
                                      SOLENOID_SERIES, TRUTH_SERIES, RerunSinks, RerunTracer, envelope,
                                      polyline_knots, _check_complete)
from valvebench.viewer import _listening, find_rerun
from valvebench.tracer_process import RecordingIncomplete, TracerProcess
from valvebench.zenoh_run import free_ports
from valvebench.runner import CYCLE_COLUMNS, run_cores, run_inproc
from valvebench import viewer

from helpers import wait_until

CYCLES = 200
"""Long enough for ζ̂_c to settle after the step at cycle 70 (it takes about 100 cycles)."""
STEP_CYCLE = 70
FRAME_TICKS = 1000
"""Not a divisor of the 2500-tick cycle at 1200 r/min: crank wraps fall inside frames."""

OIL_STEP_TOML = f"""
name = "viewer-oil-step"
seed = 1
rpm = 1200
oil_temp_c = 40
cycles = {CYCLES}

[identification]
cycles = 60

[[reference]]
cycle = 60
lift_mm = 9.0

[[disturbance]]
quantity = "oil_temp_c"
value = 90
at_cycle = {STEP_CYCLE}
ramp_s = 0
"""

SCENARIO = parse_scenario(OIL_STEP_TOML, "<test_viewer>")


class _TickCounter:
    """Counts the frame samples that pass, and hands every message on."""

    def __init__(self, inner) -> None:
        self.inner = inner
        self.ticks = 0

    def on_message(self, topic_name, msg) -> None:
        if isinstance(msg, Frame):
            self.ticks += msg.n_ticks
        self.inner.on_message(topic_name, msg)

    def begin_run(self, label) -> None:
        self.inner.begin_run(label)

    def close(self) -> None:
        self.inner.close()


class _Recording:
    """The temporal chunks of an .rrd file, by entity path, read back with RrdReader."""

    def __init__(self, path) -> None:
        self.reader = RrdReader(path)
        self.batches: dict[str, list[pa.RecordBatch]] = defaultdict(list)
        for chunk in self.reader.stream().filter(is_static=False).to_chunks():
            self.batches[chunk.entity_path.lstrip("/")].append(chunk.to_record_batch())

    def column(self, entity: str, name: str) -> pa.Array:
        return pa.concat_arrays([batch.column(name) for batch in self.batches[entity]])

    def scalars(self, entity: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(sim_time in ns, cycle, value) of a one-series scalar entity, in time order."""
        t_ns = self.column(entity, "sim_time").cast(pa.int64()).to_numpy()
        cycle = self.column(entity, "cycle").to_numpy()
        value = self.column(entity, "Scalars:scalars").flatten().to_numpy()
        order = np.argsort(t_ns, kind="stable")
        return t_ns[order], cycle[order], value[order]

    def by_cycle(self, entity: str) -> dict[int, float]:
        _, cycle, value = self.scalars(entity)
        return dict(zip(cycle.tolist(), value.tolist()))

    def texts(self, entity: str) -> list[str]:
        return self.column(entity, "TextLog:text").flatten().to_pylist()

    def styles(self) -> dict[str, dict[str, list]]:
        """The static components of every entity (its ``SeriesLines``), by entity path."""
        out: dict[str, dict[str, list]] = {}
        for chunk in self.reader.stream().filter(is_static=True).to_chunks():
            batch = chunk.to_record_batch()
            out.setdefault(chunk.entity_path.lstrip("/"), {}).update(
                {name: batch.column(name)[0].as_py() for name in batch.schema.names if ":" in name})
        return out


class StoredBlueprint:
    """The blueprint stored in a recording: container and view names, each view's contents and properties."""

    def __init__(self, reader) -> None:
        blueprints = reader.blueprints()
        assert len(blueprints) == 1, "no blueprint in the file"
        by_path: dict[str, dict[str, list]] = defaultdict(dict)
        for chunk in reader.stream(store=blueprints[0]).to_chunks():
            batch = chunk.to_record_batch()
            for name in batch.schema.names:
                if ":" in name:
                    by_path[chunk.entity_path][name] = batch.column(name)[0].as_py()
        self.names = {v["ContainerBlueprint:display_name"][0] for v in by_path.values()
                      if "ContainerBlueprint:display_name" in v} | {
                     v["ViewBlueprint:display_name"][0] for v in by_path.values() if "ViewBlueprint:display_name" in v}
        self.timelines = {v["TimePanelBlueprint:timeline"][0] for v in by_path.values()
                          if "TimePanelBlueprint:timeline" in v}
        self.views: dict[str, dict] = {}
        for path, view in by_path.items():
            if "ViewBlueprint:display_name" not in view or view.get("ViewBlueprint:class_identifier") != ["TimeSeries"]:
                continue
            props = {"origin": view.get("ViewBlueprint:space_origin", ["/"])[0].lstrip("/"),
                     "contents": {q.lstrip("/") for q in by_path[f"{path}/ViewContents"].get("ViewContents:query", [])},
                     "x": by_path.get(f"{path}/TimeAxis", {}),
                     "legend": by_path.get(f"{path}/PlotLegend", {}),
                     "time_ranges": by_path.get(f"{path}/VisibleTimeRanges", {}).get("VisibleTimeRanges:ranges"),
                     "visible": {}}
            prefix = f"{path}/ViewContents/overrides/"
            for other, comps in by_path.items():  # per-entity overrides: which series of a live entity it shows
                if other.startswith(prefix) and "SeriesLines:visible_series" in comps:
                    props["visible"][other[len(prefix):].split("/visualizers")[0]] = comps["SeriesLines:visible_series"]
            axis = by_path.get(f"{path}/ScalarAxis", {}).get("ScalarAxis:range")
            if axis:
                props["range"] = tuple(axis[0])
            self.views[view["ViewBlueprint:display_name"][0]] = props


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """The oil-step scenario run with a full-rate RerunTracer, with a compact one (the
    default), and once without any tracer."""
    folder = tmp_path_factory.mktemp("rrd")
    full, compact = folder / "recording.rrd", folder / "compact.rrd"
    counter = _TickCounter(RerunTracer("viewer test", RerunSinks(rrd_path=full, rrd_full_rate=True)))
    traced = run_inproc(SCENARIO, frame_ticks=FRAME_TICKS, tracer=counter)
    counter.close()
    with RerunTracer("viewer test", compact) as tracer:
        traced_compact = run_inproc(SCENARIO, frame_ticks=FRAME_TICKS, tracer=tracer)
    plain = run_inproc(SCENARIO, frame_ticks=FRAME_TICKS)
    return {"recording": _Recording(full), "ticks": counter.ticks, "traced": traced, "plain": plain,
            "compact": _Recording(compact), "traced_compact": traced_compact,
            "bytes": {"full": full.stat().st_size, "compact": compact.stat().st_size}}


def test_the_recording_holds_every_entity_and_a_blueprint(recorded):
    rec = recorded["recording"]
    expected = {
        "plant/frame/lift", "plant/frame/coil1", "plant/frame/coil2", "plant/frame/supply", "plant/frame/crank",
        "cpu1/command/ref_lift", "cpu1/command/lift_error", "cpu1/command/lag/total",
        "cpu1/command/lag/feedforward", "cpu1/command/lag/proportional", "cpu1/command/lag/integral",
        "cpu2/estimates/lift", "cpu2/estimates/zeta_open_hat", "cpu2/estimates/zeta_close_hat",
        "cpu2/estimates/delta1_hat", "cpu2/estimates/delta2_hat", "cpu2/estimates/delta1_off_hat",
        "cpu2/estimates/open", "cpu2/estimates/close",
        "plant/truth/zeta_open", "plant/truth/zeta_close", "plant/truth/delta1", "plant/truth/delta2",
        "plant/truth/delta1_off", "plant/truth/oil_temp", "plant/truth/seat_speed",
        "plant/frame/sol1", "plant/frame/sol2", "cpu2/schedule/sol1_on", "cpu2/schedule/sol1_off",
        "cpu2/estimates/open_deg", "cpu2/estimates/close_deg", "cpu1/command/timing_saturated", "operator/run",
        "cpu1/command/law_error", "cpu2/estimates/estimator_error",
    }
    assert expected <= set(rec.batches), sorted(expected - set(rec.batches))
    bp = StoredBlueprint(rec.reader)
    assert {"overview", "coils", "per event", "identification", "delays", "timing", "oil & supply",
            "operator log"} <= bp.names
    assert "stats" not in bp.names, "a batch recording has no statistics: no stats tab"
    assert bp.timelines == {"sim_time"}
    assert rec.texts("operator/run") == ["run 1: group 0, seed 1"]


def test_every_series_tells_its_peaks_zoomed_out_and_every_plot_has_its_own_range(recorded):
    """Zoomed out, Rerun aggregates the points of a pixel column; the default averages the
    peaks away (a 9.3 mm lift read 4.5 mm). Every series must ask for min/max, every
    comparison plot carries a range that holds the estimate and the truth apart from its edges."""
    import rerun as rr

    styles = recorded["recording"].styles()
    min_max = rr.components.AggregationPolicy.MinMax.value
    for series in (*FRAME_SERIES, *ESTIMATE_SERIES, *TRUTH_SERIES, *COMMAND_SERIES, *SOLENOID_SERIES):
        assert styles[series.entity]["SeriesLines:aggregation_policy"] == [min_max], series.entity
        assert styles[series.entity]["SeriesLines:names"] == [series.label]
    bp = StoredBlueprint(recorded["recording"].reader)
    rec = recorded["recording"]
    for key, plot in PLOTS.items():
        view = bp.views[plot.name]
        assert view["contents"] == {s.entity for s in plot.series}, key
        assert "TimeAxis:view_range" in view["x"] and "TimeAxis:link" not in view["x"], key  # each view: the whole run
        if plot.y is None:
            continue
        low, high = view["range"]
        margin = 0.025 * (high - low)
        for series in plot.series:  # the run's values (after the first cycles of identification) inside, off the edges
            _, cycle, value = rec.scalars(series.entity)
            value = value[(cycle >= 20) & np.isfinite(value)]
            assert low + margin <= value.min() and value.max() <= high - margin, (key, series.entity, value.min(),
                                                                                   value.max())


def test_frames_are_recorded_at_full_rate_on_both_timelines(recorded):
    rec = recorded["recording"]
    t_ns, cycle, lift_mm = rec.scalars("plant/frame/lift")
    n = recorded["ticks"]
    assert n > CYCLES * 2500 - 2500  # 0.1 s cycles of 40 µs ticks at 1200 r/min
    assert len(lift_mm) == n
    assert np.array_equal(t_ns, np.arange(n, dtype=np.int64) * TICK_NS)
    _, _, crank_deg = rec.scalars("plant/frame/crank")
    assert np.all((0.0 <= crank_deg) & (crank_deg < 720.0))  # the angle within its cycle
    wraps = np.flatnonzero(np.diff(crank_deg) < 0) + 1
    assert np.array_equal(np.flatnonzero(np.diff(cycle)) + 1, wraps)
    assert cycle[0] == 0 and cycle[-1] >= CYCLES - 1
    assert -0.1 < lift_mm.min() and 8.0 < lift_mm.max() < 12.0  # sensor noise about the seat, 9 mm reference
    for entity in ("plant/frame/coil1", "plant/frame/coil2", "plant/frame/supply"):
        assert len(rec.scalars(entity)[2]) == n, entity
    # the crank-angle timeline: absolute 1/3 degrees, never decreasing, one cycle = 2160 steps
    crank = rec.column("plant/frame/lift", "crank_third_deg").to_numpy()[np.argsort(t_ns, kind="stable")]
    assert np.all(np.diff(crank) >= 0) and crank[-1] - crank[0] > 2160 * (CYCLES - 2)
    assert np.array_equal(crank, np.rint((cycle * 720.0 + crank_deg) * 3.0).astype(np.int64))
    assert crank[wraps[0]] == 2160


def test_a_compact_recording_draws_the_same_traces_in_a_tenth_of_the_bytes(recorded):
    """The default file: the lift, solenoid and crank traces by their polyline's knots, which
    give back every 40 µs sample; the noisy coil and supply traces as their envelope."""
    full, compact = recorded["recording"], recorded["compact"]
    kept = 0
    for series in FRAME_SERIES:
        t_ns, cycle, value = full.scalars(series.entity)
        ct_ns, c_cycle, c_value = compact.scalars(series.entity)
        at = np.searchsorted(t_ns, ct_ns)
        assert np.array_equal(t_ns[at], ct_ns), "rows at real ticks"
        assert np.array_equal(cycle[at], c_cycle), series.entity
        full_crank = full.column(series.entity, "crank_third_deg").to_numpy()[np.argsort(
            full.column(series.entity, "sim_time").cast(pa.int64()).to_numpy(), kind="stable")]
        compact_crank = compact.column(series.entity, "crank_third_deg").to_numpy()[np.argsort(
            compact.column(series.entity, "sim_time").cast(pa.int64()).to_numpy(), kind="stable")]
        assert np.array_equal(full_crank[at], compact_crank), series.entity
        if series.noisy:
            rows, expected = envelope(t_ns // TICK_NS, value[:, None], ENVELOPE_BUCKET_TICKS)
            assert np.array_equal(ct_ns, t_ns[rows]) and np.array_equal(c_value, expected[:, 0]), series.entity
        else:
            assert np.array_equal(c_value, value[at]), series.entity
            redrawn = np.interp(t_ns, ct_ns, c_value)
            assert np.max(np.abs(redrawn - value)) <= 1e-6 * max(1.0, np.max(np.abs(value))), series.entity
            kept += len(c_value)
            assert len(c_value) < len(value) / (2 if series.entity.endswith("lift") else 50), series.entity
    assert recorded["bytes"]["compact"] < recorded["bytes"]["full"] / 8, recorded["bytes"]


def test_polyline_knots_keep_the_ends_bends_and_gaps_of_a_trace():
    ticks = np.arange(12, dtype=np.int64)
    flat_ramp_flat = np.array([1.0, 1, 1, 1, 2, 3, 4, 4, 4, np.nan, 4, 4])
    assert polyline_knots(ticks, flat_ramp_flat).tolist() == [0, 3, 6, 8, 9, 10, 11]
    assert polyline_knots(ticks[:2], flat_ramp_flat[:2]).tolist() == [0, 1]
    crank = (ticks * 0.288) % 3.0  # wraps at 3: the last sample before each wrap and the first after
    assert polyline_knots(ticks, crank).tolist() == [0, 10, 11]
    gappy = np.array([0, 1, 2, 10, 11, 12], dtype=np.int64)  # a straight line across a gap stays out
    assert polyline_knots(gappy, gappy * 2.0).tolist() == [0, 5]


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.integers(1, 3), st.sampled_from([0.0, 0.0, 1.0, -2.5, 0.015, math.nan]),
                          st.integers(1, 12)), min_size=1, max_size=30),
       st.sampled_from([1e-3, 1.0, 6e5]))
def test_polyline_knots_give_back_every_sample_and_keep_only_what_is_off_the_line(stretches, scale):
    # a trace of straight stretches (slope, length) over ticks with gaps, NaN slopes making gaps in value
    ticks, values, t, v = [], [], 0, 0.0
    for step, slope, length in stretches:
        for _ in range(length):
            t += step
            v = math.nan if math.isnan(slope) else (0.0 if math.isnan(v) else v) + slope * step * scale
            ticks.append(t)
            values.append(v)
    ticks, values = np.array(ticks, dtype=np.int64), np.array(values)
    knots = polyline_knots(ticks, values)
    assert knots[0] == 0 and knots[-1] == len(ticks) - 1 and np.all(np.diff(knots) > 0)
    bound = KNOT_TOLERANCE * max(np.max(np.abs(values[np.isfinite(values)]), initial=1.0), 1.0)
    finite = np.isfinite(values)
    assert set(np.flatnonzero(~finite).tolist()) <= set(knots.tolist()), "a NaN is always kept"
    # between two consecutive finite knots, every sample lies on their straight line
    for a, b in zip(knots[:-1], knots[1:]):
        if b - a > 1 and finite[a] and finite[b]:
            inside = np.arange(a + 1, b)
            line = values[a] + (values[b] - values[a]) * (ticks[inside] - ticks[a]) / (ticks[b] - ticks[a])
            assert np.all(np.abs(values[inside] - line) <= 4 * bound * (b - a)), (a, b)
    # and every inner knot is needed: off the line through its neighbours, or a NaN or next to one
    for k in knots[1:-1]:
        near = values[k - 1:k + 2]
        if np.all(np.isfinite(near)):
            line = near[0] + (near[2] - near[0]) * (ticks[k] - ticks[k - 1]) / (ticks[k + 1] - ticks[k - 1])
            assert abs(near[1] - line) > bound, k


def test_polyline_knots_tolerance_is_relative_to_the_largest_finite_magnitude_but_at_least_one():
    ticks = np.arange(5, dtype=np.int64)

    def middle_kept(level: float, bump: float, extra: float = 0.0) -> bool:
        values = np.array([level, level, level + bump, level, level + extra])
        return 2 in polyline_knots(ticks, values).tolist()

    assert polyline_knots(ticks[:3], np.array([1.0, 2.0, 3.0])).tolist() == [0, 2]  # three on a line: two knots
    bound = KNOT_TOLERANCE * 6e5  # supply pressure in kPa-scaled units: the bound grows with the magnitude
    assert not middle_kept(6e5, 0.5 * bound) and middle_kept(6e5, 2 * bound)
    # below 1 the bound stays KNOT_TOLERANCE (a lift in mm near 0.01 is not held to 1e-11)
    assert not middle_kept(0.01, 0.5 * KNOT_TOLERANCE) and middle_kept(0.01, 1.5 * KNOT_TOLERANCE)
    # NaN and infinity are no magnitudes: they do not loosen the bound
    for odd in (math.nan, math.inf):
        assert middle_kept(0.01, 1.5 * KNOT_TOLERANCE, extra=odd)


def test_reference_steps_at_cycle_60_and_edges_alternate(recorded):
    rec = recorded["recording"]
    ref = rec.by_cycle("cpu1/command/ref_lift")
    assert all(np.isnan(ref[c]) for c in range(60))
    assert all(ref[c] == pytest.approx(9.0) for c in range(60, CYCLES))
    for channel in (1, 2):  # the solenoid commands as the plant read them back, one sample a tick
        _, cycle, level = rec.scalars(f"plant/frame/sol{channel}")
        assert set(level.tolist()) == {0.0, 1.0}
        assert np.count_nonzero(np.diff(level) > 0) >= CYCLES - 1, "a switch-on every event"
        assert np.count_nonzero(np.diff(level) > 0) == np.count_nonzero(np.diff(level) < 0) + level[-1]


def test_oil_step_changes_the_truth_at_its_cycle_and_zeta_hat_follows(recorded):
    rec = recorded["recording"]
    oil = rec.by_cycle("plant/truth/oil_temp")
    assert all(oil[c] == pytest.approx(40.0) for c in range(STEP_CYCLE))
    assert all(oil[c] == pytest.approx(90.0) for c in range(STEP_CYCLE, CYCLES))
    for name in ("zeta_open", "zeta_close"):
        true = rec.by_cycle(f"plant/truth/{name}")
        assert true[STEP_CYCLE] != pytest.approx(true[STEP_CYCLE - 1], abs=1e-3), name
        assert all(true[c] == pytest.approx(true[0]) for c in range(STEP_CYCLE)), name
        assert all(true[c] == pytest.approx(true[STEP_CYCLE]) for c in range(STEP_CYCLE, CYCLES)), name
    true_c = rec.by_cycle("plant/truth/zeta_close")
    hat_c = rec.by_cycle("cpu2/estimates/zeta_close_hat")
    before, after = hat_c[STEP_CYCLE - 1], [hat_c[c] for c in range(CYCLES - 5, CYCLES)]
    assert max(after) - min(after) < 0.01, "ζ̂_c has not settled"
    assert abs(after[-1] - before) > 0.05, "ζ̂_c did not move"
    assert np.sign(after[-1] - before) == np.sign(true_c[STEP_CYCLE] - true_c[STEP_CYCLE - 1])
    assert abs(after[-1] - true_c[CYCLES - 1]) < abs(before - true_c[CYCLES - 1])
    for entity in ("cpu2/estimates/delta1_hat", "plant/truth/delta1", "cpu2/estimates/open", "plant/truth/close"):
        assert set(rec.by_cycle(entity)) >= set(range(CYCLES - 1)), entity


def test_a_tracer_does_not_change_the_run(recorded):
    plain = recorded["plain"].cycles
    for traced in (recorded["traced"].cycles, recorded["traced_compact"].cycles):
        for name in CYCLE_COLUMNS:
            assert traced[name].tobytes() == plain[name].tobytes(), name


def test_groups_follow_one_another_on_the_timelines(tmp_path):
    short = parse_scenario('name = "two-groups"\nrpm = 5000\ncycles = 4\n[identification]\ncycles = 2\n'
                           '[statistics]\ngroups = 2\ncycles = 2\n', "<two-groups>")
    path = tmp_path / "groups.rrd"
    with RerunTracer("groups", RerunSinks(rrd_path=path, rrd_full_rate=True)) as tracer:
        run_inproc(short, frame_ticks=250, tracer=tracer)
    rec = _Recording(path)
    t_ns, cycle, _ = rec.scalars("plant/frame/lift")
    assert np.all(np.diff(t_ns) == TICK_NS), "the second group must follow the first, not overwrite it"
    assert rec.texts("operator/run") == ["run 1: group 0, seed 1", "run 2: group 1, seed 2"]
    assert sorted(rec.by_cycle("cpu2/estimates/lift")) == list(range(8))


def _contents(path) -> dict[str, dict[str, list[str]]]:
    """Everything a recording holds, by entity and column, in a comparable form: row ids and the
    recording's start time (which differ between any two recordings) left out."""
    out: dict[str, dict[str, list[str]]] = defaultdict(lambda: defaultdict(list))
    for chunk in RrdReader(str(path)).stream().to_chunks():
        batch = chunk.to_record_batch()
        for name in batch.schema.names:
            if "RowId" not in name and name != "RecordingInfo:start_time":
                out[chunk.entity_path][name] += map(repr, batch.column(name).to_pylist())
    return {entity: {name: sorted(values) for name, values in columns.items()} for entity, columns in out.items()}


TWO_GROUPS = parse_scenario('name = "two-groups"\nrpm = 5000\ncycles = 40\n[identification]\ncycles = 20\n'
                            '[statistics]\ngroups = 2\ncycles = 20\n', "<two-groups>")


def test_a_recording_written_by_the_recorder_process_is_the_one_the_run_would_write(tmp_path):
    here, there = tmp_path / "here.rrd", tmp_path / "there.rrd"
    with RerunTracer("same", here) as tracer:
        alone = run_inproc(TWO_GROUPS, frame_ticks=250, tracer=tracer)
    with TracerProcess("same", RerunSinks(rrd_path=there)) as tracer:
        beside = run_inproc(TWO_GROUPS, frame_ticks=250, tracer=tracer)
    assert all(alone.cycles[name].tobytes() == beside.cycles[name].tobytes() for name in CYCLE_COLUMNS)
    mine, its = _contents(here), _contents(there)
    assert len(mine) > 50 and sum(len(v) for c in mine.values() for v in c.values()) > 10_000
    assert mine == its


def test_a_recorder_that_dies_or_cannot_write_fails_only_the_recording(tmp_path):
    tracer = TracerProcess("dies", RerunSinks(rrd_path=tmp_path / "dies.rrd"))
    tracer._process.kill()
    result = run_inproc(TWO_GROUPS, frame_ticks=250, tracer=tracer)  # the run goes on
    assert len(result.cycles["cycle"]) == 80
    with pytest.raises(RuntimeError, match="recorder process"):
        tracer.close()
    nowhere = TracerProcess("nowhere", RerunSinks(rrd_path=tmp_path / "no-such-folder" / "x.rrd"))
    run_inproc(TWO_GROUPS, frame_ticks=250, tracer=nowhere)
    with pytest.raises((RuntimeError, OSError)) as failed:
        nowhere.close()
    assert "x.rrd" in str(failed.value) or "No such file" in str(failed.value), failed.value
    assert nowhere._process.poll() is not None and tracer._process.poll() is not None  # no process is left


def test_a_message_the_sdk_cannot_take_is_reported_and_the_rest_is_recorded(tmp_path, monkeypatch):
    # outside the suite Rerun's SDK only warns about a value it cannot convert, and drops it: the
    # recorder makes the SDK strict itself, leaves that message out and says so
    monkeypatch.delenv("RERUN_STRICT")
    request = Injection(header=Header(seq=7, sender="operator"), quantity="oil_temp_c", value=90.0)
    answer = Header(seq=1, t_ns=TICK_NS, sender="plant")
    path = tmp_path / "lost.rrd"
    tracer = TracerProcess("lost", RerunSinks(rrd_path=path))
    tracer.on_message("injection", request)  # (an ack is logged after the request it answers)
    tracer.on_message("ack", Ack.answering(request, answer, True, "set to 90 °C"))
    tracer.on_message("ack", Ack.answering(request, answer, True, "set to 90 \ud800C"))  # no UTF-8 for it
    run_inproc(TWO_GROUPS, frame_ticks=250, tracer=tracer)
    with pytest.raises(RecordingIncomplete, match=r"^the recorder failed on 1 message\(s\) .*\(the first on ack: "
                                                  r"UnicodeEncodeError.*the rest of the run is in the file$"):
        tracer.close()
    rec = _Recording(path)
    assert rec.texts("operator/ack") == ["plant accepted oil_temp_c (operator #7): set to 90 °C"]
    assert sorted(rec.by_cycle("cpu2/estimates/lift")) == list(range(80))
    # an ack whose request never came is logged at the close: the file is still finished, with its footer
    # (here, before any exit handler of the process could finish it)
    for late, tracer, failure, says in (
            (tmp_path / "late.rrd", TracerProcess, RecordingIncomplete, r"\(the first at the close: UnicodeEncodeError"),
            (tmp_path / "late-here.rrd", RerunTracer, UnicodeEncodeError, "surrogates not allowed")):
        tracer = tracer("late", RerunSinks(rrd_path=late))
        run_inproc(TWO_GROUPS, frame_ticks=250, tracer=tracer)
        tracer.on_message("ack", Ack.answering(request, answer, True, "set to 90 \ud800C"))
        with pytest.raises(failure, match=says):
            tracer.close()
        _check_complete(late)  # raises without the footer
        assert sorted(_Recording(late).by_cycle("cpu2/estimates/lift")) == list(range(80))


def test_the_run_queues_a_bounded_backlog_ahead_of_a_stalled_recorder(tmp_path, monkeypatch):
    import valvebench.tracer_process as tracer_process

    monkeypatch.setattr(tracer_process, "BACKLOG_BYTES", 4 << 20)
    frames = [_frame(k * 2500, 2500, varied=True) for k in range(400)]  # 40 MB of frames
    tracer = TracerProcess("stalled", RerunSinks(rrd_path=tmp_path / "stalled.rrd"))
    tracer._process.send_signal(signal.SIGSTOP)  # the recorder takes nothing more
    sent = {"frames": 0}

    def feed() -> None:
        for frame in frames:
            tracer.on_message("frame", frame)
            sent["frames"] += 1

    feeder = threading.Thread(target=feed, daemon=True)
    feeder.start()
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and tracer.backlog_bytes < 4 << 20:
        time.sleep(0.05)
    before = sent["frames"]
    feeder.join(1.0)
    assert feeder.is_alive() and sent["frames"] == before  # the run waits ...
    assert 4 << 20 < tracer.backlog_bytes < (4 << 20) + (1 << 20)  # ... with at most the bound (and a frame) queued
    tracer._process.send_signal(signal.SIGCONT)
    feeder.join(120)
    assert not feeder.is_alive() and sent["frames"] == 400
    tracer.close()
    # every frame reached the file, as the run would have written it itself
    with RerunTracer("stalled", tmp_path / "here.rrd") as here:
        for frame in frames:
            here.on_message("frame", frame)
    assert _contents(tmp_path / "stalled.rrd") == _contents(tmp_path / "here.rrd")


def _frame(tick0: int, n: int, varied: bool = False) -> Frame:
    """A frame of ``n`` samples from ``tick0``; ``varied``: every trace changes from sample to sample."""
    ticks = np.arange(tick0, tick0 + n)
    crank = ticks * 0.288
    wave = (ticks % 700) / 700.0 if varied else np.zeros(n)
    return Frame(header=Header(seq=1 + tick0 // n, t_ns=(tick0 + n) * TICK_NS, sample_t_ns=tick0 * TICK_NS,
                               sender="plant"),
                 tick0=tick0, rpm=1200.0, cycle0=0, lift_m=1e-3 + 9e-3 * wave, coil1_a=2.0 * wave,
                 coil2_a=1.0 - wave, supply_pa=551.6e3 + 1e3 * wave, crank_abs_deg=crank,
                 solenoids=(ticks // 300 % 4).astype(np.uint8) if varied else np.zeros(n, dtype=np.uint8))


def test_the_viewer_logs_hand_made_messages_and_survives_garbage(tmp_path):
    network = LocalNetwork()
    bus = network.bus("bench", "viewer")
    for topic in NODES["viewer"].subscribes:
        bus.subscribe(topic)
    plant = network.bus("bench", "plant")
    plant.publish("frame", _frame(0, 25))
    plant.publish_raw_topic("frame", b"\x00 not msgpack")
    plant.publish_raw_topic("estimates", b"\x81\xa6schema\xa5bogus")
    plant.publish_raw_topic("stats", b"\xc1")
    plant.publish("frame", _frame(25, 25))
    plant.publish("command", EventCommand(header=Header(seq=1, sender="cpu1"), cycle=0, sol1_on_deg=10.0,
                                          lag_s=5e-3, sol1_off_deg=200.0, closed_loop=False, ref_lift_m=9e-3,
                                          lift_error_m=0.0, lag_ff_s=5e-3, lag_p_s=0.0, lag_i_s=0.0))
    ramp = Injection(header=Header(seq=7, sender="operator"), quantity="oil_temp_c", value=90.0, ramp_s=30.0)
    plant.publish("injection", ramp)
    plant.publish("ack", Ack.answering(ramp, Header(seq=1, t_ns=TICK_NS, sender="plant"), True,
                                       "ramp to 90 °C over 30 s from tick 1"))
    plant.publish_map("stats", {"service": "cpu2", "counters": {"frames": 2, "bad": "x"},
                                "values": {"zeta_open_hat": 1.1, "converged": False, "note": "text"},
                                "latency": {"frame_exec": {"n": 2, "p50_ms": 0.1, "p99_ms": 0.2, "max_ms": 0.3},
                                            "empty": {"n": 0, "p50_ms": None, "p99_ms": None, "max_ms": None},
                                            "odd name/..": 5}})
    plant.publish_map("stats", {"service": ["not", "a", "name"], "counters": 3})
    plant.publish_map("stats", {"no service": True})
    path = tmp_path / "viewer.rrd"
    stop = threading.Event()
    stop.set()  # what is queued is still logged
    with RerunTracer("viewer", RerunSinks(rrd_path=path, rrd_full_rate=True)) as tracer:
        counters = viewer.run(bus, tracer, stop)
    assert counters["rejected"] == 3
    assert counters["trace_errors"] == 0
    assert counters["frame_messages"] == 2 and counters["stats_messages"] == 3
    rec = _Recording(path)
    assert len(rec.scalars("plant/frame/lift")[2]) == 50
    assert rec.by_cycle("cpu1/command/ref_lift") == {0: pytest.approx(9.0)}
    assert rec.texts("operator/injection") == ["set oil_temp_c = 90 °C over 30 s (operator #7)"]
    assert rec.texts("operator/ack") == ["plant accepted oil_temp_c (operator #7): ramp to 90 °C over 30 s from tick 1"]
    latency = rec.column("stats/cpu2/latency/frame_exec", "Scalars:scalars").to_pylist()
    assert latency == [[0.1, 0.2, 0.3]]
    assert rec.scalars("stats/cpu2/counters/frames")[2].tolist() == [2.0]
    assert rec.scalars("stats/cpu2/values/converged")[2].tolist() == [0.0]
    assert "stats/cpu2/counters/bad" not in rec.batches and "stats/cpu2/latency/empty" not in rec.batches
    assert rec.scalars("stats/viewer/counters/rejected")[2].tolist() == [3.0]


class _FailingTracer:
    """Fails on every frame, on purpose."""

    def __init__(self) -> None:
        self.seen: list[str] = []

    def on_message(self, topic_name, msg) -> None:
        self.seen.append(topic_name)
        if isinstance(msg, Frame):
            raise RuntimeError("cannot log frames")

    def begin_run(self, label) -> None:
        """Not used by the viewer."""

    def close(self) -> None:
        """Nothing to finish."""


def test_a_failing_tracer_does_not_stop_the_viewer():
    network = LocalNetwork()
    bus = network.bus("bench", "viewer")
    for topic in NODES["viewer"].subscribes:
        bus.subscribe(topic)
    plant = network.bus("bench", "plant")
    plant.publish("frame", _frame(0, 25))
    plant.publish("injection", Injection(header=Header(seq=1, sender="operator"), quantity="rpm", value=3000.0))
    stop = threading.Event()
    stop.set()
    tracer = _FailingTracer()
    counters = viewer.run(bus, tracer, stop)
    assert counters["trace_errors"] == 1
    assert tracer.seen == ["frame", "injection", "stats"]


def test_a_stopped_bridge_still_logs_what_the_bus_delivers_until_it_is_quiet():
    """`up` stops the services first and the bridge after: their last messages may reach the bridge's inbox
    after it was told to stop. Here each frame is published only once the one before was logged."""
    network = LocalNetwork()
    bus = network.bus("bench", "viewer")
    for topic in NODES["viewer"].subscribes:
        bus.subscribe(topic)
    plant = network.bus("bench", "plant")

    class ChainLog:
        def __init__(self) -> None:
            self.logged: list[int] = []

        def on_message(self, topic, msg) -> None:
            if topic == "frame":
                self.logged.append(msg.tick0)
                if len(self.logged) < 5:
                    plant.publish("frame", _frame(msg.tick0 + 25, 25))

        def begin_run(self, label) -> None:
            """Not used by the viewer."""

        def close(self) -> None:
            """Nothing to finish."""

    plant.publish("frame", _frame(0, 25))
    stop = threading.Event()
    stop.set()
    log = ChainLog()
    counters = viewer.run(bus, NULL_TRACER, stop, message_log=log)
    assert log.logged == [0, 25, 50, 75, 100] and counters["frame_messages"] == 5


def test_the_null_tracer_is_the_default_and_does_nothing():
    """It takes any message, keeps nothing and answers nothing, however often it is closed."""
    assert NULL_TRACER.on_message("frame", _frame(0, 25)) is None
    assert NULL_TRACER.on_message("no such topic", object()) is None
    assert NULL_TRACER.begin_run("anything") is None
    assert NULL_TRACER.close() is None and NULL_TRACER.close() is None
    assert vars(NULL_TRACER) == {}, "the null tracer kept something"
    for function in (run_inproc, run_cores):
        assert inspect.signature(function).parameters["tracer"].default is NULL_TRACER


def test_sinks_are_checked():
    with pytest.raises(ValueError, match="no Rerun sink"):
        RerunSinks()
    with pytest.raises(ValueError, match="is not rerun"):
        RerunSinks(live_url="http://localhost:9876")


# -- the envelope and the live stream ------------------------------------------------------


def test_the_envelope_keeps_each_buckets_least_and_greatest_sample_in_order():
    rng = np.random.default_rng(5)
    ticks = np.concatenate([np.arange(37, 400), np.arange(460, 1003)])  # a gap, buckets cut at both ends
    values = rng.normal(size=(len(ticks), 3))
    values[100:160, 1] = np.nan  # part of a bucket, and a whole one, missing
    values[:, 2] = np.round(values[:, 2])  # ties: the first of equal samples carries the row
    rows, out = envelope(ticks, values, 50)
    buckets = ticks // 50
    assert np.all(np.diff(rows) >= 0) and len(rows) == 2 * len(np.unique(buckets))
    for b, (first, second) in zip(np.unique(buckets), zip(range(0, len(rows), 2), range(1, len(rows), 2))):
        mine = np.flatnonzero(buckets == b)
        # the rows sit at samples of their own bucket, a quarter and three quarters through it
        assert list(rows[[first, second]]) == [mine[0] + len(mine) // 4, mine[0] + 3 * len(mine) // 4]
        for k in range(3):
            v = values[mine, k]
            if np.all(np.isnan(v)):
                assert np.isnan(out[first, k]) and np.isnan(out[second, k])
                continue
            lo, hi = np.nanargmin(v), np.nanargmax(v)
            expected = (v[lo], v[hi]) if lo <= hi else (v[hi], v[lo])
            assert (out[first, k], out[second, k]) == expected, (b, k)
    same_rows, same = envelope(ticks, values, 1)
    assert np.array_equal(same_rows, np.arange(len(ticks))) and same is values


def _rerun_saving(tmp_path, name: str):
    """A real Rerun process serving gRPC on a free port, saving what it receives to an .rrd file."""
    port = free_ports(1)[0]
    path = tmp_path / f"{name}.rrd"
    process = subprocess.Popen([find_rerun(), "--serve-grpc", "--bind", "127.0.0.1", "--port", str(port),
                                "--save", str(path)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 30
    while not _listening("127.0.0.1", port):
        assert process.poll() is None and time.monotonic() < deadline, "rerun --serve-grpc did not listen"
        time.sleep(0.05)
    return process, f"rerun+http://127.0.0.1:{port}/proxy", path


def _stop_saving(process) -> None:
    process.send_signal(signal.SIGINT)
    try:
        process.wait(timeout=20)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()


@pytest.fixture(scope="module")
def live_recorded(tmp_path_factory):
    """The oil-step scenario traced to a live viewer (a Rerun process saving what it got) and to a file."""
    tmp = tmp_path_factory.mktemp("live")
    saver, url, saved = _rerun_saving(tmp, "live")
    try:
        tracer = RerunTracer("live test", RerunSinks(rrd_path=tmp / "file.rrd", rrd_full_rate=True, live_url=url,
                                                     bench_stats=True),
                             batch_s=LIVE_BATCH_S)
        result = run_inproc(SCENARIO, frame_ticks=FRAME_TICKS, tracer=tracer)
        tracer.on_message("stats", {"service": "cpu2", "latency": {"frame_exec": {"p50_ms": 0.1, "p99_ms": 0.2,
                                                                                "max_ms": 0.3}}})
        sent = tracer.live_stats()
        tracer.close()
        sent_after = tracer.live_stats()
    finally:
        _stop_saving(saver)
    with warnings.catch_warnings():
        # `rerun --save` stopped by a signal writes no footer, and Rerun's reader warns that it scans the file
        warnings.filterwarnings("ignore", message="RRD file has no footer")
        live = _Recording(saved)
    return {"live": live, "file": _Recording(tmp / "file.rrd"), "sent": sent, "sent_after": sent_after,
            "result": result}


def test_the_live_stream_is_an_entity_per_view_in_few_messages(live_recorded):
    live, sent = live_recorded["live"], live_recorded["sent_after"]
    for entity, table in LIVE_ENTITIES.items():
        widths = {len(row) for row in live.column(entity, "Scalars:scalars").to_pylist()}
        assert widths == {len(table)}, entity
    sim_s = CYCLES * 0.1
    messages = sum(len(b) for b in live.batches.values())
    # one per live view and batch, plus the markers and statistics: what the web viewer keeps up with;
    # one message per quantity was about 300 a second and it fell ever further behind
    assert messages <= len(LIVE_ENTITIES) * sim_s / LIVE_BATCH_S + 6, messages
    assert messages <= sent["live_messages"] <= messages + 1  # and the style of the statistics' entity
    assert sent["live_dropped_frames"] == sent["live_dropped_other"] == 0
    assert set(live.batches) == {*LIVE_ENTITIES, "stats/cpu2/latency", "operator/run"}


def _frame_grid(file: _Recording) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """(ticks, cycles, samples by entity) of every 40 µs sample of a full-rate file: the traces (both solenoid
    levels read back included), and the reference in force at each sample, rebuilt from the file's own
    per-cycle reference."""
    t_ns, cycle, _ = file.scalars(FRAME_SERIES[0].entity)
    ticks = t_ns // TICK_NS
    samples = {s.entity: file.scalars(s.entity)[2] for s in FRAME_SERIES}
    refs = file.by_cycle(REF_HELD.entity)
    known = np.array(sorted(refs))
    held = np.array([refs[k] for k in known.tolist()])
    at = np.searchsorted(known, cycle, side="right") - 1
    samples[REF_HELD.entity] = np.where(at >= 0, held[np.maximum(at, 0)], np.nan)
    return ticks, cycle, samples


def test_the_live_frame_views_carry_the_envelope_of_their_own_series(live_recorded):
    """Each live frame entity's rows are the envelope of exactly its view's series on the 40 µs grid, in the
    column order of its legend: the traces, the reference and the solenoid levels in force, every peak kept."""
    live, file = live_recorded["live"], live_recorded["file"]
    ticks, cycle, samples = _frame_grid(file)
    for entity, table in LIVE_ENTITIES.items():
        if not entity.startswith(f"{FRAME_ROOT}/"):
            continue
        rows, expected = envelope(ticks, np.column_stack([samples[s.entity] for s in table]), ENVELOPE_BUCKET_TICKS)
        t_ns, l_cycle, got = _rows(live, entity)
        assert np.array_equal(t_ns, ticks[rows] * TICK_NS) and np.array_equal(l_cycle, cycle[rows]), entity
        for k, series in enumerate(table):
            assert np.array_equal(got[:, k], expected[:, k], equal_nan=True), (entity, series.entity)
    _, v_cycle, valve = _rows(live, f"{FRAME_ROOT}/valve")
    lift = valve[:, [s.entity for s in LIVE_ENTITIES[f"{FRAME_ROOT}/valve"]].index(FRAME_SERIES[0].entity)]
    f_lift = samples[FRAME_SERIES[0].entity]
    for c in range(1, CYCLES - 1):
        assert lift[v_cycle == c].max() == f_lift[cycle == c].max(), c  # the peak of every event, exactly
    assert len(lift) <= 2 * len(f_lift) / ENVELOPE_BUCKET_TICKS + 4
    _, c_cycle, coils = _rows(live, f"{FRAME_ROOT}/coils")
    names = [s.entity for s in LIVE_ENTITIES[f"{FRAME_ROOT}/coils"]]
    for series in SOLENOID_SERIES:  # both solenoids on and off in every cycle
        level = coils[:, names.index(series.entity)]
        for c in range(2, CYCLES - 1):
            assert set(level[c_cycle == c].tolist()) == {0.0, 1.0}, (series.entity, c)


def test_the_live_event_views_carry_one_row_a_cycle_of_their_own_series(live_recorded):
    live, file = live_recorded["live"], live_recorded["file"]
    e_t, e_cycle, _ = file.scalars(ESTIMATE_SERIES[0].entity)
    at_estimates = dict(zip(e_cycle.tolist(), e_t.tolist()))
    for entity, table in LIVE_ENTITIES.items():
        if not entity.startswith(f"{EVENT_ROOT}/"):
            continue
        t_ns, event_cycle, rows = _rows(live, entity)
        assert sorted(event_cycle.tolist()) == sorted(at_estimates), entity  # a row per cycle
        assert dict(zip(event_cycle.tolist(), t_ns.tolist())) == at_estimates, entity  # at its estimates' time
        for k, series in enumerate(table):
            got = dict(zip(event_cycle.tolist(), rows[:, k].tolist()))
            assert got == pytest.approx(file.by_cycle(series.entity), nan_ok=True), (entity, series.entity)
    assert live.column("stats/cpu2/latency", "Scalars:scalars").to_pylist() == [[0.1, 0.2, 0.3]]


def test_the_live_blueprint_follows_the_newest_data_one_entity_a_view(live_recorded):
    """Every live view shows one whole entity, its own series named in its legend, over a window ending at the
    cursor; the live blueprint has no view that points anywhere else."""
    import rerun as rr

    bp = StoredBlueprint(live_recorded["live"].reader)
    assert "stats" in bp.names and "overview" in bp.names
    views = {name: view for name, view in bp.views.items() if not view["origin"].startswith(STATS_ROOT)}
    assert views.keys() == {plot.name for plot in LIVE_PLOTS.values()}
    for entity, plot in LIVE_PLOTS.items():
        view = views[plot.name]
        assert view["contents"] == {entity}, plot.name
        assert view["visible"] == {}, plot.name  # no series hidden by an override
        assert view["legend"].get("PlotLegend:visible") != [False], plot.name
        window = LIVE_FAST_WINDOW_S if plot.fast else LIVE_EVENT_WINDOW_S
        assert view["time_ranges"] == [{"timeline": SIM_TIME, "range": {"start": -int(window * 1e9), "end": 0}}]
        assert view.get("range") == plot.y, plot.name
    styles = live_recorded["live"].styles()
    min_max = rr.components.AggregationPolicy.MinMax.value
    for entity, plot in LIVE_PLOTS.items():  # the entity's columns are its view's series, in the legend's order
        assert styles[entity]["SeriesLines:names"] == [s.label for s in plot.series], entity
        assert styles[entity]["SeriesLines:aggregation_policy"] == [min_max], entity


def _rows(rec: _Recording, entity: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(sim_time ns, cycle, rows) of a multi-series entity, in time order."""
    t_ns = rec.column(entity, "sim_time").cast(pa.int64()).to_numpy()
    cycle = rec.column(entity, "cycle").to_numpy()
    rows = np.array(rec.column(entity, "Scalars:scalars").to_pylist(), dtype=float)
    order = np.argsort(t_ns, kind="stable")
    return t_ns[order], cycle[order], rows[order]


def test_the_operator_log_shows_an_ack_after_the_injection_it_answers(tmp_path):
    path = tmp_path / "log.rrd"
    with RerunTracer("log", path) as tracer:
        tracer.on_message("frame", _frame(0, 25_000))  # one simulated second
        # the plant's ack can overtake the operator's injection on the way to the bridge
        ramp = Injection(header=Header(seq=7, sender="operator"), quantity="oil_temp_c", value=90.0, ramp_s=30.0)
        tracer.on_message("ack", Ack.answering(ramp, Header(seq=1, t_ns=12_500 * TICK_NS, sender="plant"), True,
                                               "ramp to 90 °C over 30 s"))
        tracer.on_message("frame", _frame(25_000, 25_000))
        tracer.on_message("injection", ramp)
        # CPU1 acks a set-point without a simulated time of its own
        setpoint = Injection(header=Header(seq=8, sender="operator"), quantity="lift_m", value=7e-3)
        tracer.on_message("injection", setpoint)
        tracer.on_message("ack", Ack.answering(setpoint, Header(seq=2, sender="cpu1"), True,
                                               "lift 7 mm from cycle 21"))
    rec = _Recording(path)
    rows = []
    for entity in ("operator/injection", "operator/ack"):
        for batch in rec.batches[entity]:
            times = batch.column("sim_time").cast(pa.int64()).to_pylist()
            rows += [(t, entity, text) for t, text in zip(times, batch.column("TextLog:text").flatten().to_pylist())]
    # the text log view lists rows by time, and rows of one time by entity path: operator/ack before operator/injection
    listed = [text for _, _, text in sorted(rows)]
    for request, answer in (("set oil_temp_c", "plant accepted oil_temp_c"), ("set lift_m = 7 mm", "cpu1 accepted lift_m")):
        asked = next(i for i, text in enumerate(listed) if text.startswith(request))
        acked = next(i for i, text in enumerate(listed) if text.startswith(answer))
        assert asked < acked, listed


def test_a_stalled_viewer_loses_frames_and_never_holds_up_the_bridge(tmp_path):
    """A viewer that stops reading (here: its process stopped): the SDK takes some 4000 more
    messages, then blocks its caller; the bridge's sender waits on its own thread and its bounded
    queue drops the oldest frames. Whatever queues for the viewer never waits."""
    import rerun as rr

    from valvebench.rerun_adapter import _LiveSender

    saver, url, _ = _rerun_saving(tmp_path, "stalled")
    rec = rr.RecordingStream("valvebench-stall-test")
    rec.set_sinks(rr.GrpcSink(url))
    sender = _LiveSender(lambda: rec, max_items=8)
    count = [0]
    slowest = [0.0]

    def put() -> None:
        n = count[0]
        indexes = [rr.TimeColumn(SIM_TIME, duration=(np.arange(100) + n * 100).astype("timedelta64[ns]"))]
        columns = rr.Scalars.columns(scalars=np.zeros((100, 8)))
        t0 = time.monotonic()
        sender.put("frames", lambda: rec.send_columns("stall", indexes=indexes, columns=columns), 6400, n * 1e-5)
        slowest[0] = max(slowest[0], time.monotonic() - t0)
        count[0] += 1
        time.sleep(0.001)

    try:
        for _ in range(300):  # a viewer that reads, fed no faster than it takes: everything goes through
            assert wait_until(lambda: sender.backlog()[0] < sender.max_items, 30), "the sender stopped sending"
            put()
        deadline = time.monotonic() + 30
        while sender.sent_messages < count[0] and time.monotonic() < deadline:
            time.sleep(0.01)
        assert sender.sent_messages == count[0] and sender.dropped == {"frames": 0, "other": 0}
        saver.send_signal(signal.SIGSTOP)
        deadline = time.monotonic() + 120
        while sender.dropped["frames"] < 50 and time.monotonic() < deadline:
            put()
        items, behind_s = sender.backlog()
        assert sender.dropped["frames"] >= 50, "the stalled viewer never held the sender up"
        assert items <= 8 and behind_s > 0 and slowest[0] < 0.5, (items, behind_s, slowest[0])
        assert sender.sent_messages + sender.dropped["frames"] + items in (count[0], count[0] - 1)  # one in the SDK
        sender.abandon()
    finally:
        saver.send_signal(signal.SIGCONT)
        # the viewer takes what the SDK still holds, so that nothing is left to fail at exit
        rec.flush(timeout_sec=20)
        rec.disconnect()
        saver.kill()
        saver.wait()


def test_the_recorder_gets_each_packed_message_as_it_was_sent():
    from valvebench.tracer_process import PACKED, _packed, _unpacked

    sent = {}

    class Grab:  # the first message of each kind a run makes
        def on_message(self, topic_name, msg):
            sent.setdefault(topic_name, msg)

        def begin_run(self, label):
            pass

        def close(self):
            pass

    run_inproc(TWO_GROUPS, frame_ticks=250, tracer=Grab())
    sent["frame"] = dataclasses.replace(_frame(2500, 250, varied=True), rpm=np.float64(1234.5))  # numpy scalars too
    sent["estimates"] = dataclasses.replace(sent["estimates"], cycle=np.int64(3), valid=np.bool_(False))
    assert {type(msg) for msg in sent.values()} == PACKED
    for topic, msg in sent.items():
        entry = _packed(topic, msg)
        assert entry[0] == "packed"
        got = _unpacked(*entry[2:])
        assert type(got) is type(msg) and got.header == msg.header
        for name, value in vars(msg).items():
            if isinstance(value, np.ndarray):
                assert vars(got)[name].dtype == value.dtype and vars(got)[name].tobytes() == value.tobytes()
            elif name != "header":
                assert vars(got)[name] == value or (math.isnan(value) and math.isnan(vars(got)[name])), (topic, name)
    unpackable = dataclasses.replace(sent["truth"], cycle=1 << 70)  # no msgpack int that large: pickled instead
    assert _packed("truth", unpackable) == ("message", "truth", unpackable)
