"""``valvebench replay``: one service fed the recorded inputs of a message log, its outputs
compared with the recorded ones (docs/replay.md).

The service is rebuilt from the scenario the log recorded, as the runner builds it
(`valvebench.runner.build_cores`, seed ``scenario.seed + group`` for each group), and is
driven through its shell's own handlers (``services/<service>/shell.py``), with a bus that
keeps what it publishes: the inputs are the topics the shell subscribes to, in the order
they were recorded; the outputs, the topics the service publishes. Each output is matched
with the recorded one of the same group and cycle and compared field by field (header:
``seq``, ``t_ns``, ``sample_t_ns``, ``sender``; never the wall-clock stamps), floats bit
for bit (NaN equal to NaN).

``settings`` change the rebuilt core's configuration (``cpu2.nominal.mass_kg=0.25``,
``cpu2.mras_gain=0.3``), ``law`` CPU1's control law and ``estimator`` CPU2's: a changed
estimator or law, whose differences the replay reports.
"""

from __future__ import annotations

import dataclasses
import importlib
import itertools
import logging
import math
import os
import struct
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from common.clock import MonotonicClock
from common.codec import SCHEMAS
from common.messages import SETPOINT_QUANTITIES, Injection
from common.stats import LoopStats
from common.timebase import TICK_NS
from common.topics import CONTROLLERS, NODES, Node, topics_published_by
from valvebench.message_log import LogError, read_info, read_log

REPLAY_SERVICES = CONTROLLERS
"""The services a log can be replayed against."""
HEADER_FIELDS = ("seq", "t_ns", "sample_t_ns", "sender")
"""Header fields compared (the wall-clock stamps are not results)."""


def _check_replayable(service: str) -> Node:
    if service not in REPLAY_SERVICES:
        raise LogError(f"cannot replay service {service!r}: expected one of {', '.join(REPLAY_SERVICES)}")
    return NODES[service]


def _shell(service: str):
    return importlib.import_module(f"{_check_replayable(service).module}.shell")


def service_topics(service: str) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """(inputs, outputs) of ``service``: the topics it subscribes to, and those it alone publishes."""
    node = _check_replayable(service)
    outputs = tuple(topic.name for topic in topics_published_by(service) if topic.publisher == service)
    return node.subscribes, outputs


# -- settings --------------------------------------------------------------------------------


def parse_setting(text: str) -> tuple[str, tuple[str, ...], str]:
    """``"cpu2.nominal.mass_kg=0.25"`` → ("cpu2", ("nominal", "mass_kg"), "0.25"); ValueError if malformed."""
    name, sep, value = text.partition("=")
    parts = tuple(name.strip().split("."))
    if not sep or len(parts) < 2 or not all(parts) or not value.strip():
        raise ValueError(f"--set {text!r}: expected SERVICE.FIELD=VALUE, e.g. cpu2.nominal.mass_kg=0.25")
    return parts[0], parts[1:], value.strip()


def _convert(current: Any, text: str, where: str) -> Any:
    if isinstance(current, bool):
        if text.lower() not in ("true", "false", "1", "0"):
            raise ValueError(f"{where} is a bool: give true or false, not {text!r}")
        return text.lower() in ("true", "1")
    try:
        if isinstance(current, int):
            return int(text)
        if isinstance(current, float) or current is None:
            value = float(text)
            if not math.isfinite(value):
                raise ValueError
            return value
    except ValueError:
        raise ValueError(f"{where} is a number: {text!r} is not a finite one") from None
    if isinstance(current, str):
        return text
    raise ValueError(f"{where} ({type(current).__name__}) cannot be set from the command line")


def apply_setting(config: Any, path: Sequence[str], text: str, where: str) -> Any:
    """``config`` (a dataclass) with the field at ``path`` set from ``text``, converted to the field's type."""
    names = [f.name for f in dataclasses.fields(config)]
    if path[0] not in names:
        raise ValueError(f"{where}: {type(config).__name__} has no field {path[0]!r}; its fields: {', '.join(names)}")
    current = getattr(config, path[0])
    if len(path) > 1:
        if not dataclasses.is_dataclass(current):
            raise ValueError(f"{where}: {path[0]} is not a group of settings")
        return dataclasses.replace(config, **{path[0]: apply_setting(current, path[1:], text, where)})
    if dataclasses.is_dataclass(current):
        fields = ", ".join(f.name for f in dataclasses.fields(current))
        raise ValueError(f"{where}: {path[0]} is a group of settings; set one of its fields ({fields})")
    return dataclasses.replace(config, **{path[0]: _convert(current, text, where)})


def build_core(service: str, scenario, seed: int, settings: Sequence[tuple[tuple[str, ...], str, str]] = ()):
    """The core of ``service`` as the runner builds it for ``scenario`` and ``seed``, with ``settings``
    ((field path, value, as typed) each) applied to its configuration."""
    from valvebench.runner import build_cores

    core = getattr(build_cores(scenario, seed), service)
    if settings:
        config = core.config
        for path, value, typed in settings:
            config = apply_setting(config, path, value, f"--set {typed}")
        core = type(core)(config)
    return core


def check_settings(service: str, texts: Sequence[str], scenario) -> list[tuple[tuple[str, ...], str, str]]:
    """Parse and try ``--set`` texts on ``service``'s core for ``scenario``; ValueError on the first bad one."""
    settings = []
    for text in texts:
        target, path, value = parse_setting(text)
        if target != service:
            raise ValueError(f"--set {text}: sets {target}, but the replay is of {service}")
        settings.append((path, value, text))
    try:
        probe = _Service(service, build_core(service, scenario, scenario.seed, settings))
        if service == "cpu1":
            probe.feed("start", None)
    except ValueError:
        raise
    except Exception as exc:  # noqa: BLE001 - a configuration the core cannot start with
        raise ValueError(f"--set {', '.join(texts)}: {service} cannot start with it ({type(exc).__name__}: "
                         f"{exc})") from None
    return settings


# -- driving the service ---------------------------------------------------------------------


class _Capture:
    """The bus a replayed shell publishes on: it keeps the messages."""

    def __init__(self) -> None:
        self.published: list[tuple[str, object]] = []

    def publish(self, topic_name: str, msg: object) -> None:
        self.published.append((topic_name, msg))

    def publish_stats(self, stats) -> None:  # noqa: ARG002 - not a result
        return


class _Service:
    """One group's service: its core behind its shell's handlers."""

    def __init__(self, service: str, core) -> None:
        shell = _shell(service)
        self.service, self.core, self.bus = service, core, _Capture()
        self.handlers = shell._Handlers(self.bus, MonotonicClock(), core, LoopStats(service), *(
            (False,) if service == "cpu1" else ()))
        self.shell = shell

    def feed(self, topic: str, msg: object) -> list[tuple[str, object]]:
        """Hand ``msg`` to the service as its bus would (``"start"``: CPU1's start-up command is due);
        what it published in answer."""
        self.bus.published = []
        if topic == "start":
            self.bus.publish("command", self.core.start())
        elif topic == "frame":
            self.handlers.on_frame(msg)
        elif topic == "command":
            self.handlers.on_command(msg)
        elif topic == "estimates":
            self.handlers.on_estimates(msg)
        elif topic == "injection" and self.service == "cpu1" and isinstance(msg, Injection) \
                and msg.quantity in SETPOINT_QUANTITIES:
            self.shell.apply_setpoint(self.core, msg)
        # CPU2 answers only link-fault injections, which act on its bus, not on its core
        return self.bus.published


class ReplayFailed(RuntimeError):
    """The replayed service raised on a recorded input (a changed core that cannot run)."""


# -- comparing ---------------------------------------------------------------------------------


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, float) and isinstance(b, float):
        return (math.isnan(a) and math.isnan(b)) or struct.pack("<d", a) == struct.pack("<d", b)
    return type(a) is type(b) and a == b


def _field_values(msg: object) -> dict[str, Any]:
    spec = SCHEMAS[type(msg).SCHEMA]
    values = {f"header.{name}": getattr(msg.header, name) for name in HEADER_FIELDS}
    for body in spec.body_fields:
        value = getattr(msg, body.name)
        values[body.name] = float(value) if body.kind == "float" else value
    return values


def _difference(a: Any, b: Any) -> float:
    """|a − b| of two numbers (bools and ints too); NaN when one is NaN or they are not numbers."""
    if isinstance(a, (bool, int, float)) and isinstance(b, (bool, int, float)):
        return abs(float(a) - float(b))
    return math.nan


@dataclass
class TopicComparison:
    """One output topic: the events compared and how they differ."""

    topic: str
    compared: int = 0
    identical: int = 0
    missing: list[tuple[int, int]] = field(default_factory=list)
    """(group, cycle) of recorded outputs the replay did not produce."""
    extra: list[tuple[int, int]] = field(default_factory=list)
    """(group, cycle) of outputs the replay produced within the recording's cycles that the log lacks."""
    beyond: int = 0
    """Outputs produced for cycles after the last one recorded (the recorded run stopped there)."""
    fields: dict[str, dict[str, Any]] = field(default_factory=dict)
    """Per differing field: ``events`` differing, ``max_abs_diff`` (numbers), ``nan_mismatches``."""
    events: list[dict[str, Any]] = field(default_factory=list)
    """Per differing event: group, cycle and {field: |difference| or None (NaN against a number, text)}."""
    late_start: dict[int, int] = field(default_factory=dict)
    """Groups whose log began after the run did (the service's first output in it is not its first: a
    bridge that joined a live bench late), with the first cycle recorded."""

    @property
    def same(self) -> bool:
        return self.compared == self.identical and not self.missing and not self.extra

    def add(self, group: int, cycle: int, recorded: object, replayed: object) -> None:
        self.compared += 1
        want, got = _field_values(recorded), _field_values(replayed)
        differing = {name: _difference(want[name], got[name]) for name in want if not _same(want[name], got[name])}
        if not differing:
            self.identical += 1
            return
        for name, diff in differing.items():
            entry = self.fields.setdefault(name, {"events": 0, "max_abs_diff": 0.0, "nan_mismatches": 0})
            entry["events"] += 1
            if math.isnan(diff):
                entry["nan_mismatches"] += 1
            else:
                entry["max_abs_diff"] = max(entry["max_abs_diff"], diff)
        self.events.append({"group": group, "cycle": cycle,
                            "fields": {n: (None if math.isnan(d) else d) for n, d in differing.items()}})

    def as_dict(self) -> dict[str, Any]:
        return {"events_compared": self.compared, "identical": self.identical, "missing": len(self.missing),
                "extra": len(self.extra), "beyond_recording": self.beyond, "same": self.same,
                "fields": dict(sorted(self.fields.items(), key=lambda kv: -kv[1]["events"])),
                "events": self.events, "missing_events": [list(k) for k in self.missing],
                "extra_events": [list(k) for k in self.extra], "late_start": self.late_start}


@dataclass
class ReplayResult:
    """What `replay` found."""

    log: str
    service: str
    scenario: str
    seed: int
    cycles: int
    settings: list[str]
    inputs: dict[str, int]
    topics: dict[str, TopicComparison]
    replay_s: float
    plugin: str | None = None
    """``law NAME`` or ``estimator NAME`` when one was given in place of the logged run's."""

    @property
    def identical(self) -> bool:
        return all(t.same for t in self.topics.values())

    def as_dict(self) -> dict[str, Any]:
        from valvebench.report import json_clean

        return json_clean({"log": self.log, "service": self.service, "scenario": self.scenario, "seed": self.seed,
                           "plugin": self.plugin, "settings": self.settings, "identical": self.identical,
                           "inputs": self.inputs,
                           "replay_s": round(self.replay_s, 3),
                           "outputs": {name: t.as_dict() for name, t in self.topics.items()}})

    def markdown(self) -> str:
        changes = [*([self.plugin] if self.plugin else []),
                   *([f"settings: {', '.join(self.settings)}"] if self.settings else [])]
        lines = [f"# Replay of {self.service} against {self.log}", "",
                 f"Scenario {self.scenario}, seed {self.seed}"
                 + (f"; {'; '.join(changes)}" if changes else "; the service unchanged")
                 + f". Inputs fed: {', '.join(f'{n} {name}' for name, n in self.inputs.items()) or 'none'}"
                 + f" ({self.replay_s:.2f} s).", "",
                 "| output | events compared | identical | missing | extra |", "|---|--:|--:|--:|--:|"]
        for name, t in self.topics.items():
            lines.append(f"| {name} | {t.compared} | {t.identical} | {len(t.missing)} | {len(t.extra)} |")
        lines.append("")
        for name, t in self.topics.items():
            for g, first in t.late_start.items():
                lines += [f"Note: the recorded {name} messages of group {g} begin at cycle {first}: the log began "
                          "after the run did, so the replayed service starts from another state.", ""]
        for name, t in self.topics.items():
            if not t.fields:
                continue
            first = t.events[0]
            lines += [f"## {name}: fields that differ (first at group {first['group']}, cycle {first['cycle']})", "",
                      "| field | events differing | max abs difference | NaN against a number |", "|---|--:|--:|--:|"]
            for fname, entry in sorted(t.fields.items(), key=lambda kv: -kv[1]["events"]):
                lines.append(f"| {fname} | {entry['events']} | {entry['max_abs_diff']:.6g} "
                             f"| {entry['nan_mismatches']} |")
            lines.append("")
        lines.append("**Identical**: every output bit for bit." if self.identical
                     else "**Different**: the replayed outputs differ from the recorded ones.")
        return "\n".join(lines) + "\n"


def command_releases(path: str | os.PathLike[str]) -> dict[int, list[tuple[int, int, object]]]:
    """The commands the recorded CPU2 took in, and when: per group, (tick, cycle, command) sorted.

    CPU2 stamps each schedule with the tick after the newest sample it had when the command
    came (``header.t_ns``), so the command goes in just before the first frame from that
    tick on. In process that is where the log has it; on a live bench the viewer bridge may
    hear a command after frames CPU2 had not yet seen, so the order of the log is not CPU2's.
    A command CPU2 did not answer (a repeat) is left out, as the shell drops it.
    """
    commands: dict[tuple[int, int], object] = {}
    ticks: dict[tuple[int, int], int] = {}
    for g, topic, msg in read_log(path, ("command", "schedule")):
        if topic == "command":
            commands.setdefault((g, msg.cycle), msg)
        else:
            ticks.setdefault((g, msg.cycle), msg.header.t_ns // TICK_NS)
    return _by_group(((g, tick, cycle, commands[(g, cycle)]) for (g, cycle), tick in ticks.items()
                      if (g, cycle) in commands))


def _by_group(items) -> dict[int, list[tuple[int, int, object]]]:
    """(group, when, order, message) → per group, (when, order, message) sorted by when, then order."""
    releases: dict[int, list[tuple[int, int, object]]] = {}
    for g, when, order, msg in items:
        releases.setdefault(g, []).append((when, order, msg))
    for group in releases.values():
        group.sort(key=lambda item: item[:2])
    return releases


def setpoint_releases(path: str | os.PathLike[str]) -> dict[int, list[tuple[int, int, object]]]:
    """The operator's set-points the recorded CPU1 answered, and when: per group, (t_ns, n, injection) sorted.

    CPU1 stamps its answer (``ack``) with the simulated time of the last estimates it had acted
    on, so the set-point goes in just after those estimates. On a live bench the viewer bridge
    may hear a set-point before or after estimates CPU1 took in the other way round, so the
    order of the log is not CPU1's. A set-point whose answer from CPU1 is not in the log goes in
    where the log has it; one the bridge never heard (the operator's first copy can go out
    before the bridge's route to it is there) is rebuilt from the answer, which carries it.
    """
    requests: dict[tuple[int, str, int], object] = {}
    answered: dict[tuple[int, str, int], int] = {}
    for g, topic, msg in read_log(path, ("injection", "ack")):
        if topic == "injection" and msg.quantity in SETPOINT_QUANTITIES:
            requests.setdefault((g, msg.header.sender, msg.header.seq), msg)
        elif topic == "ack" and msg.header.sender == "cpu1":
            key = (g, msg.request_sender, msg.request_seq)
            answered.setdefault(key, msg.header.t_ns)
            if key not in requests:
                requests[key] = msg.request()
    return _by_group((key[0], answered[key], n, msg) for n, (key, msg) in enumerate(requests.items())
                     if key in answered)


def replay(path: str | os.PathLike[str], service: str, settings: Sequence[str] = (),
           law: str | None = None, estimator: str | None = None) -> ReplayResult:
    """Replay the log at ``path`` against ``service`` (``"cpu2"`` or ``"cpu1"``) with ``settings``
    (``"cpu2.nominal.mass_kg=0.25"``, …) and, for CPU1, another control ``law`` than the logged
    run's, for CPU2 another ``estimator`` (a name or ``package.module:Class``, as ``run --law``,
    ``run --estimator``). `LogError` on a file that is not a valvebench log, ValueError on a bad
    setting, law, estimator or service; `ReplayFailed` if the replayed service raises.

    Inputs go in in the order of the log, but for three that the recorded run shows better:
    CPU2's commands go in where the recorded CPU2 took them (`command_releases`), CPU1's
    set-points where the recorded CPU1 applied them (`setpoint_releases`), and CPU1's
    start-up command is issued where the log has one (its own timer, repeated in lockstep
    until CPU2 answers).
    """
    inputs, outputs = service_topics(service)
    info = read_info(path)
    scenario = info.scenario
    if law is not None:
        if service != "cpu1":
            raise ValueError(f"--law {law}: a control law runs on CPU1; replay it with --service cpu1")
        scenario = scenario.with_overrides(law=law)
    if estimator is not None:
        if service != "cpu2":
            raise ValueError(f"--estimator {estimator}: an estimator runs on CPU2; replay it with --service cpu2")
        scenario = scenario.with_overrides(estimator=estimator)
    parsed = check_settings(service, settings, scenario)
    t0 = time.perf_counter()
    recorded: dict[str, dict[tuple[int, int], object]] = {name: {} for name in outputs}
    produced: dict[str, dict[tuple[int, int], object]] = {name: {} for name in outputs}
    fed = {name: 0 for name in inputs}
    releases = command_releases(path) if service == "cpu2" else setpoint_releases(path)
    held_topic = "command" if service == "cpu2" else "injection"
    held = {(g, msg.header.sender, msg.header.seq) for g, items in releases.items() for _, _, msg in items}
    pending: list[tuple[int, int, object]] = []
    running: _Service | None = None
    group = -1

    def keep(book: dict[tuple[int, int], object], g: int, msg: object) -> None:
        book.setdefault((g, msg.cycle), msg)  # the first of repeats (CPU1 repeats its start command)

    def feed(topic: str, msg: object) -> None:
        if topic in fed:
            fed[topic] += 1
        try:
            answers = running.feed(topic, msg)
        except Exception as exc:  # noqa: BLE001 - a changed core that fails is a finding, not a crash
            raise ReplayFailed(f"the replayed {service} raised {type(exc).__name__} ({exc}) on the {topic} "
                               f"message no. {fed.get(topic, 0)} of group {group}") from exc
        for out_topic, out in answers:
            if out_topic in produced:
                keep(produced[out_topic], group, out)

    def release(until: float) -> None:
        while pending and pending[0][0] <= until:
            feed(held_topic, pending.pop(0)[2])

    quiet = logging.getLogger(service)
    was_disabled, quiet.disabled = quiet.disabled, True  # its deadline-miss warnings are counted in the outputs
    try:
        for g, topic, msg in read_log(path, inputs + outputs):
            if g != group:
                release(math.inf)
                group = g
                running = _Service(service, build_core(service, scenario, scenario.seed + g, parsed))
                pending = list(releases.get(g, []))
            if topic in recorded:
                keep(recorded[topic], g, msg)
                if service == "cpu1" and msg.cycle == 0:
                    feed("start", None)
                continue
            if topic == "command" and service == "cpu2" and releases:
                continue  # taken in where the recorded CPU2 took it
            if topic == "injection" and (g, msg.header.sender, msg.header.seq) in held:
                continue  # where the recorded CPU1 applied it
            if topic == "frame":
                release(msg.tick0)
            elif topic == "estimates":
                release(msg.header.t_ns - 1)  # what CPU1 applied after the estimates before these
            feed(topic, msg)
        release(math.inf)
    finally:
        quiet.disabled = was_disabled
    if not any(recorded.values()):
        raise LogError(f"{info.path}: the log holds no {' or '.join(outputs)} of {service} to compare with")
    # the log began after the run if the service's first output in it is not its first (the cores number
    # their outputs from 1); a first output at a later cycle alone is no sign (realtime: no cycle-0 command)
    first_seq: dict[int, int] = {}
    for (g, _), msg in itertools.chain.from_iterable(r.items() for r in recorded.values()):
        first_seq[g] = min(first_seq.get(g, msg.header.seq), msg.header.seq)
    late = {g for g, seq in first_seq.items() if seq > 1}
    topics = {name: _compare(name, recorded[name], produced[name], late) for name in outputs}
    plugin = f"law {law}" if law is not None else f"estimator {estimator}" if estimator is not None else None
    return ReplayResult(info.path, service, scenario.name, scenario.seed, scenario.cycles, list(settings), fed,
                        topics, time.perf_counter() - t0, plugin)


def _compare(topic: str, recorded: Mapping[tuple[int, int], object],
             produced: Mapping[tuple[int, int], object], late: set[int]) -> TopicComparison:
    result = TopicComparison(topic)
    span: dict[int, tuple[int, int]] = {}
    for g, cycle in recorded:
        lo, hi = span.get(g, (cycle, cycle))
        span[g] = (min(lo, cycle), max(hi, cycle))
    result.late_start = {g: lo for g, (lo, _) in sorted(span.items()) if g in late}
    for key in sorted(set(recorded) | set(produced)):
        g, cycle = key
        if key in recorded and key in produced:
            result.add(g, cycle, recorded[key], produced[key])
        elif key in recorded:
            result.missing.append(key)
        elif g in span and span[g][0] <= cycle <= span[g][1]:
            result.extra.append(key)
        else:
            result.beyond += 1
    return result


# -- the plot ----------------------------------------------------------------------------------

PLOT_FIELDS = 6
"""Fields drawn per output: those that differ in most events."""


def write_plot(result: ReplayResult, out_dir: str | os.PathLike[str]) -> Path:
    """Draw ``replay-<service>.png`` in ``out_dir`` (created): per output, the absolute difference of
    each differing field against the event (cycle, groups one after another); OSError if it cannot."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    topics = list(result.topics.values())
    figure, all_axes = plt.subplots(len(topics), 1, figsize=(11, 3.6 * len(topics)), squeeze=False)
    try:
        for axes, t in zip(all_axes[:, 0], topics):
            shown = sorted(t.fields, key=lambda n: -t.fields[n]["events"])[:PLOT_FIELDS]
            for name in shown:
                xs = [e["group"] * result.cycles + e["cycle"] for e in t.events if e["fields"].get(name)]
                ys = [e["fields"][name] for e in t.events if e["fields"].get(name)]
                axes.semilogy(xs, ys, ".", label=name)
            if shown:
                axes.legend(fontsize=8, loc="upper right")
            else:
                axes.text(0.5, 0.5, f"{t.identical} of {t.compared} events identical", ha="center", va="center",
                          transform=axes.transAxes)
                axes.set_xticks([])
                axes.set_yticks([])
            for g, cycle in t.missing + t.extra:
                axes.axvline(g * result.cycles + cycle, color="red", alpha=0.3, lw=0.8)
            axes.set_title(f"{result.service} {t.topic}: {t.compared - t.identical} of {t.compared} events differ"
                           + (f", {len(t.missing)} missing, {len(t.extra)} extra (red)" if t.missing or t.extra
                              else ""))
            axes.set_ylabel("|replayed − recorded|")
            axes.grid(True, alpha=0.3)
        all_axes[-1, 0].set_xlabel("event (cycle; groups one after another)")
        figure.tight_layout()
        path = out / f"replay-{result.service}.png"
        figure.savefig(path, dpi=100)
    finally:
        plt.close(figure)
    return path

