"""The message log: everything that crossed the bus, in MCAP (docs/replay.md).

`McapTracer` is a tracer (``valvebench.rerun_adapter.Tracer``): the in-process runner
and the viewer bridge hand it every message as it flows, and it writes each one to an
MCAP file with the bench's own wire encoding (``common.codec.encode``, msgpack), so a
log holds the very bytes a Zenoh bench carries:

- one channel per topic, named by its key below ``valvebench/<bench_id>/``
  (``plant/frame``, ``cpu2/estimates``, …, ``stats/cpu2``), message encoding
  ``msgpack``, channel metadata ``topic`` (the name in ``common.topics.TOPICS``);
- one schema per message type, named by its wire schema (``frame``, …), encoding
  ``jsonschema``: the fields, their kinds and units, derived from ``common.codec.SCHEMAS``;
- log time and publish time: the message's simulated time, ``header.t_ns``;
  sequence: ``header.seq``;
- a channel ``valvebench/group`` (JSON) whose messages mark the start of each
  statistics group (the plant starts again at tick 0);
- a metadata record ``valvebench.run``: the format and its version, the scenario
  as run (JSON, ``Scenario.to_dict``, with the ``--seed`` and ``--cycles`` applied), its
  name and seed, the run's options and the software versions.

Messages are written in the order they flowed; `read_log` gives them back in that
order (not sorted by log time: a command carries the time of the estimates it answers).
"""

from __future__ import annotations

import json
import os
import struct
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any

import msgpack

from common.codec import SCHEMAS, DecodeError, decode, encode
from common.topics import TOPICS

LOG_FORMAT = "valvebench-log"
"""``format`` of the ``valvebench.run`` metadata: what tells a valvebench log from any MCAP file."""
LOG_FORMAT_VERSION = 2
"""Raised when the layout of a log changes meaning, or a message's version does (2: `ack` carries its request)."""
RUN_METADATA = "valvebench.run"
"""Name of the metadata record that describes the run."""
GROUP_TOPIC = "valvebench/group"
"""Channel of the group markers (JSON ``{"group": g, "label": ...}``)."""
MESSAGE_ENCODING = "msgpack"


def json_schema(schema_name: str) -> bytes:
    """A JSON Schema of a wire schema, from the codec's own table: the keys, their kinds and units."""
    spec = SCHEMAS[schema_name]
    kinds = {"int": {"type": "integer"}, "float": {"type": ["number", "null"]}, "bool": {"type": "boolean"},
             "str": {"type": "string"}}
    array = {"type": "object", "properties": {"dtype": {"type": "string"}, "shape": {"type": "array"},
                                              "data": {"description": "little-endian bytes"}}}
    properties: dict[str, Any] = {"schema": {"const": spec.schema}, "version": {"const": spec.version}}
    for field in spec.header_fields + spec.body_fields:
        entry = dict(array if field.kind == "array" else kinds[field.kind])
        words = [f"{field.rule['dtype']} array"] if field.kind == "array" else []
        words += [field.rule["unit"]] if field.rule["unit"] else []
        if words:
            entry["description"] = ", ".join(words)
        properties[field.name] = entry
    return json.dumps({"title": spec.schema, "type": "object", "properties": properties}).encode()


class LogError(ValueError):
    """A file is not a valvebench message log (missing, not MCAP, not ours, or damaged)."""


class McapTracer:
    """Writes every message it is handed to an MCAP file (see the module's docstring).

    Parameters
    ----------
    path : path-like
        The file; created (replaced) at once, so that a path that cannot be written fails
        before anything runs (``OSError``).
    run : Mapping
        What describes the run, written as the ``valvebench.run`` metadata (values are
        turned into strings; dicts and lists into JSON): ``scenario`` (``Scenario.to_dict()``),
        ``scenario_name``, ``seed``, options.
    """

    def __init__(self, path: str | os.PathLike[str], run: Mapping[str, Any]) -> None:
        from mcap.writer import CompressionType, Writer

        from valvebench.runner import software_versions

        self.path = os.fspath(path)
        self._file = open(self.path, "wb")
        self._writer = Writer(self._file, compression=CompressionType.LZ4)
        self._writer.start(profile="", library=f"valvebench {software_versions()['valvebench']}")
        metadata = {"format": LOG_FORMAT, "format_version": str(LOG_FORMAT_VERSION), **run}
        self._writer.add_metadata(RUN_METADATA, {str(k): v if isinstance(v, str) else json.dumps(v)
                                                 for k, v in metadata.items()})
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._groups = 0
        self._last_t_ns = 0
        self.messages = 0
        self._closed = False

    def _channel(self, channel_topic: str, topic_name: str, schema_name: str | None) -> int:
        channel = self._channels.get(channel_topic)
        if channel is None:
            schema_id = 0
            if schema_name is not None:
                schema_id = self._schemas.get(schema_name) or self._writer.register_schema(
                    schema_name, "jsonschema", json_schema(schema_name))
                self._schemas[schema_name] = schema_id
            encoding = "json" if topic_name == GROUP_TOPIC else MESSAGE_ENCODING
            channel = self._writer.register_channel(channel_topic, encoding, schema_id, {"topic": topic_name})
            self._channels[channel_topic] = channel
        return channel

    def on_message(self, topic_name: str, msg: object) -> None:
        """Write ``msg`` of topic ``topic_name`` at its simulated time."""
        topic = TOPICS[topic_name]
        if isinstance(msg, dict):  # a plain map (loop statistics): as the bus sends it
            data, seq, t_ns, sender = msgpack.packb(msg, use_bin_type=True), 0, self._last_t_ns, msg.get("service")
            schema_name = None
        else:
            data = encode(msg)
            header = msg.header
            seq, t_ns, sender, schema_name = header.seq, max(header.t_ns, 0), header.sender, type(msg).SCHEMA
            self._last_t_ns = t_ns
        suffix = topic.suffix.replace("{service}", str(sender or "unknown")) if topic.per_service else topic.suffix
        channel = self._channel(suffix, topic_name, schema_name)
        # MCAP's sequence is 32 bits; the operator numbers its requests by the clock (the message keeps the
        # whole number). A field out of range would fail half-way through the record and damage the file.
        self._writer.add_message(channel, log_time=t_ns, publish_time=t_ns, data=data, sequence=seq % (1 << 32))
        self.messages += 1

    def begin_run(self, label: str) -> None:
        """Mark the start of a group: the plant starts again at tick 0."""
        channel = self._channel(GROUP_TOPIC, GROUP_TOPIC, None)
        marker = json.dumps({"group": self._groups, "label": label}).encode()
        self._writer.add_message(channel, log_time=0, publish_time=0, data=marker, sequence=self._groups)
        self._groups += 1
        self._last_t_ns = 0

    def close(self) -> None:
        """Write the summary and close the file; idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.finish()
        finally:
            self._file.close()

    def __enter__(self) -> McapTracer:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()


@dataclass(frozen=True)
class LogInfo:
    """What a log says about its run: the ``valvebench.run`` metadata, decoded."""

    path: str
    metadata: dict[str, str]
    scenario: Any
    """The scenario as run (``common.scenario.Scenario``)."""


_READ_ERRORS = (ValueError, OSError, EOFError, struct.error, KeyError)
"""What the mcap reader raises on a file that is not MCAP, or is cut or damaged (besides McapError)."""


def _why(exc: Exception) -> str:
    return str(exc) or type(exc).__name__


def _reader(path: str, stream):
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    try:
        return make_reader(stream)
    except (McapError, *_READ_ERRORS) as exc:
        raise LogError(f"{path}: not an MCAP file ({_why(exc)})") from None


def read_info(path: str | os.PathLike[str]) -> LogInfo:
    """The run a log describes; `LogError` if ``path`` is not a readable valvebench log."""
    from mcap.exceptions import McapError

    from common.scenario import Scenario, ScenarioError

    path = os.fspath(path)
    if not os.path.exists(path):
        raise LogError(f"{path}: no such file")
    if os.path.isdir(path):
        raise LogError(f"{path}: is a folder, not a message log")
    try:
        with open(path, "rb") as stream:
            records = [m for m in _reader(path, stream).iter_metadata() if m.name == RUN_METADATA]
    except LogError:
        raise
    except (McapError, *_READ_ERRORS) as exc:  # a damaged or cut file
        raise LogError(f"{path}: not a readable MCAP file ({_why(exc)})") from None
    if not records or records[0].metadata.get("format") != LOG_FORMAT:
        raise LogError(f"{path}: an MCAP file, but not a valvebench message log (no {RUN_METADATA!r} metadata; "
                       "`valvebench run SCENARIO --log FILE.mcap` writes one)")
    metadata = dict(records[0].metadata)
    if metadata.get("format_version") != str(LOG_FORMAT_VERSION):
        raise LogError(f"{path}: log format version {metadata.get('format_version')!r}, this valvebench reads "
                       f"version {LOG_FORMAT_VERSION} (another valvebench wrote it: run or record it again with "
                       "this one, or replay it with the valvebench that wrote it)")
    try:
        scenario = Scenario.from_dict(json.loads(metadata["scenario"]))
    except (KeyError, ValueError, TypeError) as exc:  # a ScenarioError is a ValueError
        why = exc if isinstance(exc, ScenarioError) else f"{type(exc).__name__}: {exc}"
        raise LogError(f"{path}: the log's scenario cannot be read ({why})") from None
    return LogInfo(path, metadata, scenario)


def read_log(path: str | os.PathLike[str], topics: tuple[str, ...] | None = None) -> Iterator[tuple[int, str, object]]:
    """Every message of a log in the order it was written: ``(group, topic name, message)``.

    Messages are decoded with ``common.codec.decode`` (plain maps with msgpack);
    ``topics`` keeps only those topic names. `LogError` on a payload that does not decode
    or a file that ends early.
    """
    from mcap.exceptions import McapError

    path = os.fspath(path)
    group = 0  # messages before the first marker (a live bench's log has none) are group 0
    try:
        with open(path, "rb") as stream:
            for _, channel, message in _reader(path, stream).iter_messages(log_time_order=False):
                name = channel.metadata.get("topic", "")
                if name == GROUP_TOPIC:
                    group = int(json.loads(message.data)["group"])
                    continue
                if topics is not None and name not in topics:
                    continue
                topic = TOPICS.get(name)
                if topic is None:
                    continue  # a channel a newer valvebench writes
                if topic.message_type is None:
                    yield group, name, msgpack.unpackb(message.data, raw=False)
                    continue
                try:
                    yield group, name, decode(message.data, topic.message_type)
                except DecodeError as exc:
                    raise LogError(f"{path}: a message of topic {name} does not decode ({exc})") from None
    except LogError:
        raise
    except (McapError, *_READ_ERRORS) as exc:
        raise LogError(f"{path}: the log cannot be read to its end ({_why(exc)})") from None
