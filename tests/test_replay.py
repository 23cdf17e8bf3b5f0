"""The message log and its replay (docs/replay.md): ``run --log`` writes what crossed the bus
to MCAP; ``replay --service cpu2|cpu1`` feeds one service the recorded inputs and compares."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from common.codec import decode, encode
from common.timebase import TICK_NS
from common.scenario import parse_scenario
from common.topics import NODES, TOPICS
from services.cpu2_fast import mras
from valvebench.message_log import GROUP_TOPIC, LOG_FORMAT_VERSION, RUN_METADATA, LogError, read_info, read_log
from valvebench.replay import replay
from valvebench.rerun_adapter import NULL_TRACER
from valvebench.runner import run_inproc

from helpers import short_scenario

CYCLES = 90
GROUPS_TOML = """
name = "short-groups"
rpm = 1200
[identification]
cycles = 20
[[reference]]
cycle = 20
lift_mm = 9.0
[statistics]
groups = 2
cycles = 10
settle_cycles = 5
"""
"""Two groups of 35 cycles: the log marks where the plant starts again."""


def cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "valvebench.cli", *args], capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def logged(tmp_path_factory) -> tuple[Path, object]:
    """A short closed-loop run in process, written with --log: (log, scenario)."""
    folder = tmp_path_factory.mktemp("logged")
    scenario, _ = short_scenario(folder, cycles=CYCLES)
    log = folder / "run.mcap"
    result = cli("run", scenario.source, "--out", str(folder / "run"), "--no-rrd", "--no-plots", "--no-progress",
                 "--log", str(log))
    assert result.returncode == 0, result.stdout + result.stderr
    assert f"message log: {log}" in result.stdout
    return log, scenario


class _Keep:
    """A tracer that keeps the encoded messages, in the order they flow."""

    def __init__(self) -> None:
        self.messages: list[tuple[str, bytes]] = []

    def on_message(self, topic_name: str, msg: object) -> None:
        self.messages.append((topic_name, encode(msg)))

    def begin_run(self, label: str) -> None:
        self.messages.append((GROUP_TOPIC, label.encode()))

    def close(self) -> None:
        pass


def _read(log: Path):
    with open(log, "rb") as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
        messages = [(channel, message) for _, channel, message in reader.iter_messages(log_time_order=False)]
    return summary, messages


def test_the_log_holds_every_message_in_the_bench_encoding_at_its_simulated_time(logged) -> None:
    log, scenario = logged
    flowed = _Keep()
    run_inproc(scenario, tracer=flowed)
    summary, messages = _read(log)
    written = [(channel.metadata["topic"], message.data if channel.topic != GROUP_TOPIC else None)
               for channel, message in messages]
    assert [t for t, _ in written] == [t for t, _ in flowed.messages]  # every message, in the order it flowed
    assert all(data == sent for (_, data), (t, sent) in zip(written, flowed.messages) if t != GROUP_TOPIC)
    for channel, message in messages:
        if channel.topic == GROUP_TOPIC:
            continue
        topic = TOPICS[channel.metadata["topic"]]
        assert channel.topic == topic.suffix and channel.message_encoding == "msgpack"
        schema = summary.schemas[channel.schema_id]
        assert schema.name == topic.message_type.SCHEMA and schema.encoding == "jsonschema"
        assert "lift_m" in json.loads(schema.data)["properties"] or topic.name != "frame"
        header = decode(message.data, topic.message_type).header
        assert message.log_time == message.publish_time == header.t_ns and message.sequence == header.seq
    counts = {summary.channels[c].topic: n for c, n in summary.statistics.channel_message_counts.items()}
    assert counts["cpu2/estimates"] == counts["cpu1/command"] == counts["plant/truth"] == CYCLES


def test_the_log_says_which_run_it_is(logged) -> None:
    log, scenario = logged
    info = read_info(log)
    assert info.scenario == scenario  # with its source: the replay rebuilds exactly this
    assert info.metadata["scenario_name"] == "short-steps" and info.metadata["seed"] == str(scenario.seed)
    assert json.loads(info.metadata["options"]) == {"transport": "inproc", "frame_ticks": 2500}
    with open(log, "rb") as stream:
        assert [m.name for m in make_reader(stream).iter_metadata()] == [RUN_METADATA]


@pytest.mark.parametrize("service, outputs", [("cpu2", ("schedule", "estimates")), ("cpu1", ("command",))])
def test_an_unchanged_service_reproduces_its_recorded_outputs_bit_for_bit(logged, service, outputs) -> None:
    log, _ = logged
    result = cli("replay", str(log), "--service", service, "--json")
    assert result.returncode == 0, result.stdout + result.stderr
    data = json.loads(result.stdout)
    assert data["identical"] is True and tuple(data["outputs"]) == outputs
    for name in outputs:
        out = data["outputs"][name]
        assert out["events_compared"] == out["identical"] == CYCLES, name
        assert out["missing"] == out["extra"] == 0 and not out["fields"]
    markdown = cli("replay", str(log), "--service", service)
    assert markdown.returncode == 0 and "**Identical**" in markdown.stdout
    assert f"| {outputs[-1]} | {CYCLES} | {CYCLES} | 0 | 0 |" in markdown.stdout


def test_every_group_replays_on_a_fresh_service(tmp_path) -> None:
    scenario = parse_scenario(GROUPS_TOML, "<groups>")
    log = tmp_path / "groups.mcap"
    (tmp_path / "groups.toml").write_text(GROUPS_TOML)
    assert cli("run", str(tmp_path / "groups.toml"), "--out", str(tmp_path / "run"), "--no-rrd", "--no-plots",
               "--no-progress", "--log", str(log)).returncode == 0
    for service, topic in (("cpu2", "estimates"), ("cpu1", "command")):
        result = replay(log, service)
        assert result.identical, result.markdown()
        compared = result.topics[topic]
        assert compared.compared == compared.identical == 2 * scenario.cycles


def test_a_changed_estimator_reports_its_differences_per_event_and_field(logged, tmp_path) -> None:
    log, _ = logged
    plots = tmp_path / "plots"
    result = cli("replay", str(log), "--service", "cpu2", "--set", "cpu2.nominal.mass_kg=0.11", "--json",
                 "--plot", str(plots))
    assert result.returncode == 1, result.stdout + result.stderr
    data = json.loads(result.stdout)
    assert data["identical"] is False and data["settings"] == ["cpu2.nominal.mass_kg=0.11"]
    estimates = data["outputs"]["estimates"]
    assert estimates["events_compared"] == CYCLES and estimates["identical"] < CYCLES
    assert estimates["fields"]["zeta_open_hat"]["max_abs_diff"] > 1e-3
    assert len(estimates["events"]) == CYCLES - estimates["identical"]
    assert data["outputs"]["schedule"]["same"]  # CPU2 still turns the recorded commands into the same edges
    assert (plots / "replay-cpu2.png").stat().st_size > 10_000
    markdown = cli("replay", str(log), "--service", "cpu2", "--set", "cpu2.nominal.mass_kg=0.11")
    assert markdown.returncode == 1 and "## estimates: fields that differ" in markdown.stdout
    assert "| zeta_open_hat |" in markdown.stdout and "**Different**" in markdown.stdout


def test_a_changed_law_reports_its_differences(logged) -> None:
    log, _ = logged
    result = cli("replay", str(log), "--service", "cpu1", "--law", "paper-raw", "--json")
    assert result.returncode == 1, result.stdout + result.stderr
    command = json.loads(result.stdout)["outputs"]["command"]
    assert command["fields"]["lag_s"]["events"] > 0 and command["identical"] >= 60  # open loop is untouched
    assert json.loads(result.stdout)["plugin"] == "law paper-raw"
    text = cli("replay", str(log), "--service", "cpu1", "--law", "paper-raw").stdout
    assert "; law paper-raw." in text and "unchanged" not in text  # the summary says what was replayed
    assert cli("replay", str(log), "--service", "cpu1", "--law", "paper").returncode == 0  # the logged law
    refused = cli("replay", str(log), "--service", "cpu2", "--law", "paper-raw")
    assert refused.returncode == 2 and "cpu1" in refused.stderr and "Traceback" not in refused.stderr
    unknown = cli("replay", str(log), "--service", "cpu1", "--law", "no-such-law")
    assert unknown.returncode == 2 and "no-such-law" in unknown.stderr and "Traceback" not in unknown.stderr


def test_an_estimator_changed_in_python_is_replayed_through_the_same_function(logged, monkeypatch) -> None:
    log, _ = logged
    assert replay(log, "cpu2").identical
    monkeypatch.setattr(mras, "LOW_GAIN", 0.1)  # an MRAS variant that keeps adapting faster once settled
    changed = replay(log, "cpu2")
    assert not changed.identical
    assert changed.topics["estimates"].fields["zeta_open_hat"]["events"] > 0


def _foreign_mcap(path: Path) -> None:
    with open(path, "wb") as stream:
        writer = Writer(stream)
        writer.start()
        writer.add_metadata("other", {"format": "something"})
        writer.finish()


@pytest.mark.parametrize("make, args, message", [
    (None, ["missing.mcap", "--service", "cpu2"], "no such file"),
    (lambda p: p.write_text("not a log"), ["file.mcap", "--service", "cpu2"], "not an MCAP file"),
    (lambda p: p.write_bytes(b""), ["file.mcap", "--service", "cpu1"], "not an MCAP file"),
    (_foreign_mcap, ["file.mcap", "--service", "cpu2"], "not a valvebench message log"),
    ("cut", ["file.mcap", "--service", "cpu2"], "MCAP"),
    ("log", ["file.mcap", "--service", "plant"], "'plant' is not one of"),
    ("log", ["file.mcap", "--service", "cpu2", "--set", "cpu2.nominal.mass=1"], "has no field 'mass'"),
    ("log", ["file.mcap", "--service", "cpu2", "--set", "cpu1.ki_lift_s=1"], "the replay is of cpu2"),
    ("log", ["file.mcap", "--service", "cpu1", "--set", "cpu1.open_loop_lag_s=fast"], "not a finite one"),
    ("log", ["file.mcap", "--service", "cpu1", "--set", "ki_lift_s"], "expected SERVICE.FIELD=VALUE"),
    ("log", ["file.mcap", "--service", "cpu1", "--set", "cpu1.rpm=0"], "cannot start with it"),
])
def test_bad_input_exits_2_with_a_message_and_no_traceback(logged, tmp_path, make, args, message) -> None:
    target = tmp_path / "file.mcap"
    if make == "log":
        target.write_bytes(logged[0].read_bytes())
    elif make == "cut":
        target.write_bytes(logged[0].read_bytes()[:100_000])
    elif make is not None:
        make(target)
    result = subprocess.run([sys.executable, "-m", "valvebench.cli", "replay", *args], capture_output=True,
                            text=True, timeout=120, cwd=tmp_path)
    assert result.returncode == 2, result.stdout + result.stderr
    assert message in result.stderr and "Traceback" not in result.stderr


def test_read_info_refuses_a_log_of_another_format_version_and_names_both(tmp_path) -> None:
    path = tmp_path / "old.mcap"
    with open(path, "wb") as stream:
        writer = Writer(stream)
        writer.start()
        writer.add_metadata(RUN_METADATA, {"format": "valvebench-log", "format_version": str(LOG_FORMAT_VERSION - 1),
                                           "scenario": "{}"})
        writer.finish()
    with pytest.raises(LogError, match=f"log format version '{LOG_FORMAT_VERSION - 1}', this valvebench reads "
                                       f"version {LOG_FORMAT_VERSION} \\(another valvebench wrote it"):
        read_info(path)


def test_read_info_refuses_a_log_whose_scenario_is_damaged(tmp_path) -> None:
    path = tmp_path / "bad.mcap"
    with open(path, "wb") as stream:
        writer = Writer(stream)
        writer.start()
        writer.add_metadata(RUN_METADATA, {"format": "valvebench-log", "format_version": str(LOG_FORMAT_VERSION), "scenario": "{}"})
        writer.finish()
    with pytest.raises(LogError, match="scenario cannot be read"):
        read_info(path)


@pytest.mark.parametrize("transport", ["inproc", "zenoh"])
@pytest.mark.parametrize("folder, message", [("no/such/folder", "does not exist"),
                                             ("/proc", "cannot write there")])  # not even root may add a file
def test_run_refuses_a_log_it_cannot_write(tmp_path, transport, folder, message) -> None:
    log = tmp_path / folder / "run.mcap"  # an absolute folder replaces tmp_path
    result = cli("run", "paper-steps-1200", "--cycles", "3", "--out", str(tmp_path / "run"), "--no-rrd",
                 "--no-progress", "--log", str(log), "--transport", transport)
    assert result.returncode == 2, result.stdout + result.stderr
    assert message in result.stderr and "Traceback" not in result.stderr and not log.exists()
    assert not (tmp_path / "run").exists()  # refused before anything ran or was made


@pytest.mark.parametrize("given, logged", [(None, 1250), (500, 500)])
def test_a_lockstep_run_logs_the_frames_its_plant_published(tmp_path, given, logged) -> None:
    """The scenario's ``frame_ticks`` sizes the plant service's frames over Zenoh, ``--frame-ticks`` wins; the
    log's options say what ran (they said 2500 whatever the scenario set)."""
    scenario = tmp_path / "frames.toml"
    scenario.write_text('name = "frames"\nrpm = 1200\ncycles = 3\nframe_ticks = 1250\n')
    log = tmp_path / "run.mcap"
    result = cli("run", str(scenario), "--out", str(tmp_path / "run"), "--no-rrd", "--no-plots", "--no-progress",
                 "--transport", "zenoh", "--log", str(log), *(() if given is None else ("--frame-ticks", str(given))))
    assert result.returncode in (0, 1), result.stdout + result.stderr  # a run this short may fail expectations
    assert json.loads(read_info(log).metadata["options"]) == {"transport": "zenoh", "frame_ticks": logged}
    frames = [msg for _, topic, msg in read_log(log) if topic == "frame"]
    assert frames and max(frame.n_ticks for frame in frames) == logged


def _by_group_and_topic(log: Path) -> dict[tuple[int, str], list[bytes]]:
    """Each group's messages of each topic, in the order logged, in the bench's encoding with the services'
    wall-clock stamps left out (``header.wall_ns``: latency figures, not results)."""
    out: dict[tuple[int, str], list[bytes]] = {}
    for group, topic, msg in read_log(log):
        msg.header.wall_ns = 0
        out.setdefault((group, topic), []).append(encode(msg))
    return out


def test_a_lockstep_run_logs_what_the_same_run_in_process_logs_and_replays_bit_for_bit(tmp_path) -> None:
    (tmp_path / "groups.toml").write_text(GROUPS_TOML)
    logs = {}
    for transport in ("inproc", "zenoh"):
        logs[transport] = tmp_path / f"{transport}.mcap"
        result = cli("run", str(tmp_path / "groups.toml"), "--out", str(tmp_path / transport), "--no-rrd",
                     "--no-plots", "--no-progress", "--transport", transport, "--log", str(logs[transport]))
        assert result.returncode == 0, result.stdout + result.stderr
    inproc, zenoh = (_by_group_and_topic(logs[t]) for t in ("inproc", "zenoh"))
    assert set(zenoh) == set(inproc) == {(g, t) for g in (0, 1) for t in ("frame", "schedule", "estimates", "command",
                                                                         "truth")}
    for key in sorted(inproc):
        if key[1] != "frame":  # every command, schedule, estimate and truth, in the same order
            assert zenoh[key] == inproc[key], key
    for group in (0, 1):
        # the frames up to the one the last truth came with: the in-process run's, but for the one-tick frame
        # with which it lets that truth arrive
        frames, ran = zenoh[(group, "frame")], inproc[(group, "frame")]
        assert frames == ran[:len(frames)] and len(frames) >= len(ran) - 1, group
        last_frame = decode(frames[-1])
        last_sample_ns = decode(inproc[(group, "estimates")][-1]).header.sample_t_ns
        assert (last_frame.tick0 + last_frame.n_ticks) * TICK_NS > last_sample_ns, group
    for service, topic in (("cpu2", "estimates"), ("cpu1", "command")):
        result = replay(logs["zenoh"], service)
        assert result.identical, result.markdown()
        assert result.topics[topic].compared == result.topics[topic].identical == 2 * parse_scenario(
            GROUPS_TOML, "<groups>").cycles


class _Publish:
    """A tracer that publishes every message on a bus, as the services would."""

    def __init__(self, bus) -> None:
        self.bus = bus

    def on_message(self, topic_name: str, msg: object) -> None:
        self.bus.publish(topic_name, msg)

    def begin_run(self, label: str) -> None:
        pass

    def close(self) -> None:
        pass


def test_the_viewer_bridge_writes_a_log_that_replays_bit_for_bit(logged, tmp_path) -> None:
    import threading

    from common.bus import LocalNetwork
    from valvebench import viewer

    _, scenario = logged
    network = LocalNetwork()
    bridge = network.bus("bench", "viewer")
    for topic in NODES["viewer"].subscribes:
        bridge.subscribe(topic)
    run_inproc(scenario, tracer=_Publish(network.bus("bench", "runner")))
    path = tmp_path / "live.mcap"
    log = viewer._open_message_log(str(path), "bench", "lockstep", scenario.source, {})
    stop = threading.Event()
    stop.set()  # what is queued is still logged
    try:
        counters = viewer.run(bridge, NULL_TRACER, stop, message_log=log)
    finally:
        log.close()
    assert counters["log_errors"] == 0 and counters["frame_messages"] > CYCLES
    assert json.loads(read_info(path).metadata["options"]) == {"transport": "zenoh", "mode": "lockstep",
                                                               "bench_id": "bench"}
    for service in ("cpu2", "cpu1"):
        result = replay(path, service)
        assert result.identical and all(t.compared == CYCLES for t in result.topics.values()), result.markdown()


def test_up_refuses_a_log_without_the_viewer_bridge(tmp_path) -> None:
    result = cli("up", "--no-viewer", "--log", str(tmp_path / "live.mcap"), "--logs", str(tmp_path / "logs"))
    assert result.returncode == 2 and "--log is written by the viewer bridge" in result.stderr
    assert "Traceback" not in result.stderr and not (tmp_path / "logs").exists()


def test_cpu2_takes_in_each_command_where_the_recorded_cpu2_did(logged, tmp_path) -> None:
    """A live bridge may hear a command after frames CPU2 had not yet seen: the replay goes by the
    schedule's stamp, not by the order of the log."""
    from valvebench.message_log import McapTracer

    log, _ = logged
    metadata = {k: v for k, v in read_info(log).metadata.items() if k not in ("format", "format_version")}
    late = tmp_path / "late.mcap"
    held = []
    with McapTracer(late, metadata) as writer:
        writer.begin_run("group 0")
        for _, topic, msg in read_log(log):
            if topic == "command":
                held.append(msg)
                continue
            writer.on_message(topic, msg)
            if topic == "frame":  # each command reaches the log a frame late
                for msg in held:
                    writer.on_message("command", msg)
                held = []
        for msg in held:
            writer.on_message("command", msg)
    order = [topic for _, topic, _ in read_log(late, ("frame", "command"))]
    assert order[:3] == ["frame", "command", "frame"]  # the first command is now after the first frame
    result = replay(late, "cpu2")
    assert result.identical, result.markdown()


def test_a_log_that_began_after_the_run_says_so(logged, tmp_path) -> None:
    """A live bench's bridge may join after CPU1 opened the run: cycle 0's command and schedule are not in the log."""
    from valvebench.message_log import McapTracer

    log, _ = logged
    metadata = {k: v for k, v in read_info(log).metadata.items() if k not in ("format", "format_version")}
    joined = tmp_path / "joined.mcap"
    with McapTracer(joined, metadata) as writer:
        for _, topic, msg in read_log(log):
            if not (topic in ("command", "schedule") and msg.cycle == 0):
                writer.on_message(topic, msg)
    result = replay(joined, "cpu1")
    assert not result.identical and result.topics["command"].late_start == {0: 1}
    assert "Note: the recorded command messages of group 0 begin at cycle 1" in result.markdown()


def test_a_log_whose_first_output_is_the_services_first_does_not_say_it_began_late(logged, tmp_path) -> None:
    """A realtime bench has no cycle-0 command: CPU1's first command is cycle 1's, numbered 1. A first cycle
    above 0 alone is no sign of a late log; a first output numbered above 1 is."""
    import dataclasses

    from valvebench.message_log import McapTracer

    log, _ = logged
    metadata = {k: v for k, v in read_info(log).metadata.items() if k not in ("format", "format_version")}
    renumbered = tmp_path / "from-cycle-1.mcap"
    with McapTracer(renumbered, metadata) as writer:
        for _, topic, msg in read_log(log):
            if topic == "command" and msg.cycle == 0:
                continue
            if topic == "command":  # as if cycle 1's were CPU1's first
                msg = dataclasses.replace(msg, header=dataclasses.replace(msg.header, seq=msg.header.seq - 1))
            writer.on_message(topic, msg)
    result = replay(renumbered, "cpu1")
    assert result.topics["command"].late_start == {} and "the log began" not in result.markdown()


@pytest.mark.parametrize("heard, answered", [(True, True), (True, False), (False, True)],
                         ids=["heard-and-answered", "unanswered", "answer-only"])
def test_cpu1_takes_a_set_point_where_its_answer_says_it_was_applied(logged, tmp_path, heard, answered) -> None:
    """A live bridge may hear a set-point after estimates CPU1 had not yet taken in when it applied it: the
    replay goes by CPU1's answer, stamped with the time of the last estimates it had acted on, not by the order
    of the log. It may not hear the set-point at all (the operator's route to it was not there yet): the answer
    carries it. The operator numbers its requests by the clock, beyond MCAP's 32-bit sequence: the log keeps
    them whole, and so does every message after them."""
    import time as time_mod

    from common.messages import Ack, Header, Injection
    from services.cpu1_event.shell import apply_setpoint
    from valvebench.message_log import McapTracer
    from valvebench.replay import build_core

    log, scenario = logged
    metadata = {k: v for k, v in read_info(log).metadata.items() if k not in ("format", "format_version")}
    cpu1 = build_core("cpu1", scenario, scenario.seed)
    seq = time_mod.time_ns() % (1 << 62)
    assert seq >= 1 << 32
    setpoint = Injection(header=Header(seq=seq, sender="operator"), quantity="lift_m", value=8e-3)
    late = tmp_path / "heard-late.mcap"
    with McapTracer(late, metadata) as writer:
        writer.on_message("command", cpu1.start())
        for _, topic, msg in read_log(log):
            if topic == "command":
                continue  # CPU1's answers are those of a CPU1 that got the set-point after cycle 70
            writer.on_message(topic, msg)
            if topic == "estimates" and msg.cycle < CYCLES - 1:
                writer.on_message("command", cpu1.on_estimates(msg))
                if msg.cycle == 70:
                    assert apply_setpoint(cpu1, setpoint)[0]
                    applied_at_ns = cpu1.now_ns
                if msg.cycle == 72:  # the bridge heard it two events late
                    if heard:
                        writer.on_message("injection", setpoint)
                    if answered:
                        writer.on_message("ack", Ack.answering(setpoint, Header(t_ns=applied_at_ns, sender="cpu1"),
                                                               True, "applied"))
    assert [m.header.seq for _, _, m in read_log(late, ("injection",))] == ([seq] if heard else [])
    if answered:
        assert [m.request() for _, _, m in read_log(late, ("ack",))] == [setpoint]
    assert sum(1 for _, topic, _ in read_log(late, ("truth",))) == CYCLES
    result = replay(late, "cpu1")
    assert result.inputs["injection"] == 1
    assert result.identical is answered, result.markdown()  # unanswered: applied where the log has it, late


def test_cpu1_takes_operator_set_points_where_the_log_has_them(logged, tmp_path) -> None:
    """A live bench's log has injections: CPU1's replay applies a set-point between the estimates it came between."""
    from common.messages import Header, Injection
    from services.cpu1_event.shell import apply_setpoint
    from valvebench.message_log import McapTracer
    from valvebench.replay import build_core

    log, scenario = logged
    metadata = {k: v for k, v in read_info(log).metadata.items() if k not in ("format", "format_version")}
    cpu1 = build_core("cpu1", scenario, scenario.seed)
    setpoint = Injection(header=Header(seq=1, sender="operator"), quantity="lift_m", value=8e-3)
    with_setpoint = tmp_path / "setpoint.mcap"
    with McapTracer(with_setpoint, metadata) as writer:
        writer.on_message("command", cpu1.start())
        for _, topic, msg in read_log(log):
            if topic == "command":
                continue  # CPU1's answers are those of a CPU1 that got the set-point
            writer.on_message(topic, msg)
            if topic == "estimates" and msg.cycle < CYCLES - 1:
                writer.on_message("command", cpu1.on_estimates(msg))
                if msg.cycle == 70:
                    assert apply_setpoint(cpu1, setpoint)[0]
                    writer.on_message("injection", setpoint)
    result = replay(with_setpoint, "cpu1")
    assert result.identical and result.inputs["injection"] == 1, result.markdown()
    commands = {msg.cycle: msg for _, topic, msg in read_log(with_setpoint, ("command",))}
    assert commands[71].ref_lift_m == pytest.approx(9e-3) and commands[72].ref_lift_m == pytest.approx(8e-3)
