"""The Rerun adapter and the viewer bridge (valvebench/rerun_adapter.py, valvebench/viewer.py).

A short closed-loop run with an oil-temperature step is recorded to an .rrd file and
read back with Rerun's own reader (``rerun.chunk.RrdReader``); the viewer's loop is
driven through an in-memory bus with hand-made and garbage payloads; and a tracer
must never change what the bench computes.
"""

from __future__ import annotations

import inspect
import threading
from collections import defaultdict

import numpy as np
import pyarrow as pa
import pytest
from rerun.chunk import RrdReader

from common.bus import LocalNetwork
from common.messages import Ack, EventCommand, Frame, Header, Injection
from common.scenario import parse_scenario
from common.timebase import TICK_NS
from valvebench.rerun_adapter import NULL_TRACER, RerunSinks, RerunTracer
from valvebench.runner import CYCLE_COLUMNS, run_cores, run_inproc
from valvebench import viewer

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


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """The oil-step scenario run with a RerunTracer, and once without any tracer."""
    path = tmp_path_factory.mktemp("rrd") / "recording.rrd"
    counter = _TickCounter(RerunTracer("viewer test", path))
    traced = run_inproc(SCENARIO, frame_ticks=FRAME_TICKS, tracer=counter)
    counter.close()
    plain = run_inproc(SCENARIO, frame_ticks=FRAME_TICKS)
    return {"recording": _Recording(path), "ticks": counter.ticks, "traced": traced, "plain": plain}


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
    }
    assert expected <= set(rec.batches), sorted(expected - set(rec.batches))
    blueprints = rec.reader.blueprints()
    assert len(blueprints) == 1, "no blueprint in the file"
    names = set()
    for chunk in rec.reader.stream(store=blueprints[0]).to_chunks():
        batch = chunk.to_record_batch()
        for column in batch.schema.names:
            if column.endswith(":display_name") or column == "TimePanelBlueprint:timeline":
                names.update(batch.column(column).flatten().to_pylist())
    assert {"valve: lift and reference", "coils", "per event", "identification", "delays", "timing",
            "oil & supply", "operator log", "stats", "sim_time"} <= names
    assert rec.texts("operator/run") == ["run 1: group 0, seed 1"]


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
    traced, plain = recorded["traced"].cycles, recorded["plain"].cycles
    for name in CYCLE_COLUMNS:
        assert traced[name].tobytes() == plain[name].tobytes(), name


def test_groups_follow_one_another_on_the_timelines(tmp_path):
    short = parse_scenario('name = "two-groups"\nrpm = 5000\ncycles = 4\n[identification]\ncycles = 2\n'
                           '[statistics]\ngroups = 2\ncycles = 2\n', "<two-groups>")
    path = tmp_path / "groups.rrd"
    with RerunTracer("groups", path) as tracer:
        run_inproc(short, frame_ticks=250, tracer=tracer)
    rec = _Recording(path)
    t_ns, cycle, _ = rec.scalars("plant/frame/lift")
    assert np.all(np.diff(t_ns) == TICK_NS), "the second group must follow the first, not overwrite it"
    assert rec.texts("operator/run") == ["run 1: group 0, seed 1", "run 2: group 1, seed 2"]
    assert sorted(rec.by_cycle("cpu2/estimates/lift")) == list(range(8))


def _frame(tick0: int, n: int) -> Frame:
    crank = np.arange(tick0, tick0 + n) * 0.288
    return Frame(header=Header(seq=1 + tick0 // n, t_ns=(tick0 + n) * TICK_NS, sample_t_ns=tick0 * TICK_NS,
                               sender="plant"),
                 tick0=tick0, rpm=1200.0, cycle0=0, lift_m=np.full(n, 1e-3), coil1_a=np.zeros(n),
                 coil2_a=np.ones(n), supply_pa=np.full(n, 551.6e3), crank_abs_deg=crank,
                 solenoids=np.zeros(n, dtype=np.uint8))


def test_the_viewer_logs_hand_made_messages_and_survives_garbage(tmp_path):
    network = LocalNetwork()
    bus = network.bus("bench", "viewer")
    for topic in viewer.subscriptions():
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
    plant.publish("injection", Injection(header=Header(seq=7, sender="operator"), quantity="oil_temp_c",
                                         value=90.0, ramp_s=30.0))
    plant.publish("ack", Ack(header=Header(seq=1, t_ns=TICK_NS, sender="plant"), request_seq=7,
                             request_sender="operator", quantity="oil_temp_c", accepted=True,
                             detail="ramp to 90 °C over 30 s from tick 1"))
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
    with RerunTracer("viewer", path) as tracer:
        counters = viewer.run(bus, tracer, stop)
    assert counters["rejected"] == 3
    assert counters["trace_errors"] == 0
    assert counters["frame_messages"] == 2 and counters["stats_messages"] == 3
    rec = _Recording(path)
    assert len(rec.scalars("plant/frame/lift")[2]) == 50
    assert rec.by_cycle("cpu1/command/ref_lift") == {0: pytest.approx(9.0)}
    assert rec.texts("operator/injection") == ["set oil_temp_c = 90 over 30 s (operator #7)"]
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
    for topic in viewer.subscriptions():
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
    with pytest.raises(ValueError, match="live_every_n"):
        RerunSinks(serve_web=True, live_every_n=0)


def test_the_viewer_subscribes_to_what_the_wiring_says():
    from common.topics import topics_subscribed_by

    assert viewer.subscriptions() == tuple(topic.name for topic in topics_subscribed_by("viewer"))
