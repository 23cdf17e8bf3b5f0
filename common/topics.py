"""The wiring of the bench in one table: topic → key → message → publisher → subscribers.

Every Zenoh key expression is rooted at ``valvebench/<bench_id>/`` so that
several benches can share one network (docs/architecture.md, "Topics and messages").
This module is the only place that spells a key; the services, the viewer
and the CLI ask it with `key`, `liveliness_key` and `bench_wildcard`.

`TOPICS` is the table; read it as the bench's dataflow diagram.

The controllers (cpu1, cpu2) never subscribe to the plant's ground truth.
Each running service also declares a liveliness token at ``alive/<service>``;
``valvebench status`` lists the tokens.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass, field
from types import MappingProxyType

from common.messages import (
    Ack,
    EventCommand,
    EventEstimates,
    Frame,
    GroundTruth,
    Injection,
    SolenoidSchedule,
)

ROOT = "valvebench"
"""First chunk of every key expression."""

ANY_SERVICE = "*"
"""As a publisher: each service publishes its own key. As the ``service``
argument of `key` or `liveliness_key`: a wildcard that matches all of them."""

_SERVICE_PLACEHOLDER = "{service}"
_BENCH_ID_PATTERN = re.compile(r"[A-Za-z0-9_-]{1,32}")


@dataclass(frozen=True)
class Topic:
    """One topic of the bench.

    Parameters
    ----------
    name : str
        Short name used in code and in the CLI (``"frame"``).
    suffix : str
        Key expression below ``valvebench/<bench_id>/``; ``{service}`` stands
        for the publishing service on per-service topics.
    message_type : type or None
        Dataclass from ``common.messages``, or None for a plain msgpack map.
    publisher : str
        The one service that publishes, or `ANY_SERVICE` when each service
        publishes its own key.
    subscribers : tuple of str
        Services that subscribe.
    reliable : bool
        Sent with Zenoh's reliable reliability: the control path and the
        operator's commands must not lose a sample; statistics may.
    """

    name: str
    suffix: str
    message_type: type | None
    publisher: str
    subscribers: tuple[str, ...]
    reliable: bool

    @property
    def per_service(self) -> bool:
        """True when each service publishes under its own key (``stats/<service>``)."""
        return _SERVICE_PLACEHOLDER in self.suffix


TOPICS: MappingProxyType[str, Topic] = MappingProxyType(
    {
        topic.name: topic
        for topic in (
            Topic("frame", "plant/frame", Frame, "plant", ("cpu2", "viewer"), reliable=True),
            Topic("truth", "plant/truth", GroundTruth, "plant", ("viewer", "runner"), reliable=True),
            Topic("schedule", "cpu2/schedule", SolenoidSchedule, "cpu2", ("plant", "viewer", "runner"), reliable=True),
            Topic("estimates", "cpu2/estimates", EventEstimates, "cpu2", ("cpu1", "viewer", "runner", "operator"),
                  reliable=True),
            Topic("command", "cpu1/command", EventCommand, "cpu1", ("cpu2", "viewer", "runner", "operator"),
                  reliable=True),
            Topic("injection", "operator/injection", Injection, "operator", ("plant", "cpu2", "cpu1", "viewer"),
                  reliable=True),
            Topic("ack", "ack/{service}", Ack, ANY_SERVICE, ("operator", "viewer"), reliable=True),
            Topic("stats", "stats/{service}", None, ANY_SERVICE, ("viewer", "operator"), reliable=False),
        )
    }
)
"""Every topic of the bench, by name."""

_LIVELINESS_SUFFIX = "alive/{service}"


@dataclass(frozen=True)
class Node:
    """One service of the bench: what it is, the program that runs it, where it handles what.

    What it publishes and subscribes to is in `TOPICS` (`subscribes`; `topics_published_by`).

    Parameters
    ----------
    name : str
        The service's name on the bus (keys, liveliness, user name).
    role : str
        ``"plant"`` (the simulated valve and engine), ``"controller"`` (CPU2, CPU1) or
        ``"tool"`` (the viewer bridge and the parts the CLI plays).
    module : str or None
        The program, ``python -m <module>``; None for a part the CLI plays in its own process.
    on_arrival : tuple of str
        Topics handled on the bus's receiving thread as they arrive (the control path: no
        queue, no thread wake-up); the shell gives an ``on_<topic>`` method for each
        (`handlers`). The rest of its topics go to the service loop's inbox.
    rt_priority : int or None
        SCHED_FIFO priority on a realtime bench (where the system permits it); None for a
        service off the control path.
    cores : mapping of str to int
        On a realtime bench, the core of each placement (`PLACEMENTS`), as an index into the
        cores the bench may use (−1: the last).
    """

    name: str
    role: str
    module: str | None = None
    on_arrival: tuple[str, ...] = ()
    rt_priority: int | None = None
    cores: MappingProxyType[str, int] = field(default_factory=lambda: MappingProxyType({}))

    @property
    def subscribes(self) -> tuple[str, ...]:
        """Names of the topics this service subscribes to, in `TOPICS` order."""
        return tuple(topic.name for topic in topics_subscribed_by(self.name))

    def handlers(self, shell: object) -> dict[str, Callable[[object], None]]:
        """``{topic: shell.on_<topic>}`` for each topic handled on arrival."""
        return {topic: getattr(shell, f"on_{topic}") for topic in self.on_arrival}


PLACEMENTS: tuple[str, ...] = ("shared", "split")
"""Where a realtime bench puts the control path (`Node.cores`). ``shared``, the default: all
three on one core, so that when the host stops that core the plant stops with the
controllers and slips, rather than running on while they miss; the viewer bridge keeps off
it. ``split``: the plant on one core, CPU2 and CPU1 together on another (lower frame
lateness; a stall of the controllers' core alone is a miss). 5 minutes at 5000 r/min on this
project's VM (docs/architecture.md): shared, no miss in ten runs, least schedule margin
6.4 ms; split, 1.4–5.4 ms and 5 misses in one run of five, from a ~100 ms stall of the
controllers' core alone."""

_LAST_CORE = MappingProxyType({"shared": -1, "split": -1})

NODES: MappingProxyType[str, Node] = MappingProxyType(
    {
        node.name: node
        for node in (
            # priorities: CPU1 above CPU2, so that the estimates, once published, are taken at
            # once rather than after CPU2's next frame; the plant below both, so that on their
            # shared core it yields to them (the plant on top: estimate latency p99 1.75 ms and
            # misses), and above the rest of the machine so that its pacing holds
            Node("plant", "plant", "services.plant_bench", rt_priority=10,
                 cores=MappingProxyType({"shared": -1, "split": 0})),
            Node("cpu2", "controller", "services.cpu2_fast", ("frame", "command"), rt_priority=20, cores=_LAST_CORE),
            Node("cpu1", "controller", "services.cpu1_event", ("estimates",), rt_priority=30, cores=_LAST_CORE),
            Node("viewer", "tool", "valvebench.viewer"),
            Node("operator", "tool"),
            Node("runner", "tool"),
        )
    }
)
"""Every service of the bench, by name: the one table the shells, the runners, ``up`` and
the deployment (compose.yaml, checked against it by a test) read."""

SERVICES: tuple[str, ...] = tuple(NODES)
"""Every service that takes part in a bench."""

CONTROL_PATH: tuple[str, ...] = tuple(name for name, node in NODES.items() if node.role != "tool")
"""The services a bench cannot run without, in start order: the plant, CPU2, CPU1."""

CONTROLLERS: tuple[str, ...] = tuple(name for name, node in NODES.items() if node.role == "controller")
"""CPU2 and CPU1: what the plant waits for, what a log can be replayed against."""


def validate_bench_id(bench_id: str) -> str:
    """Check that ``bench_id`` can be one chunk of a key expression.

    Parameters
    ----------
    bench_id : str
        1 to 32 ASCII letters, digits, ``-`` or ``_``.

    Returns
    -------
    str
        ``bench_id`` unchanged.

    Raises
    ------
    ValueError
        ``bench_id`` is not a str of that form.
    """
    if not isinstance(bench_id, str) or not _BENCH_ID_PATTERN.fullmatch(bench_id):
        raise ValueError(
            f"invalid bench id {bench_id!r}: use 1 to 32 ASCII letters, digits, '-' or '_'"
        )
    return bench_id


def _check_service(service: str, allow_any: bool) -> None:
    if service in SERVICES or (allow_any and service == ANY_SERVICE):
        return
    allowed = ", ".join(SERVICES + ((ANY_SERVICE,) if allow_any else ()))
    raise ValueError(f"unknown service {service!r}: expected one of {allowed}")


def key(bench_id: str, topic_name: str, service: str | None = None) -> str:
    """Key expression of a topic on one bench.

    Parameters
    ----------
    bench_id : str
        The bench, see `validate_bench_id`.
    topic_name : str
        A name in `TOPICS`.
    service : str or None
        The publishing service, for per-service topics only (``stats``);
        `ANY_SERVICE` gives the wildcard over all services.

    Returns
    -------
    str
        e.g. ``"valvebench/bench1/plant/frame"`` or ``"valvebench/bench1/stats/cpu2"``.

    Raises
    ------
    ValueError
        Unknown bench id form, topic or service, or ``service`` missing for a
        per-service topic or given for another one.
    """
    validate_bench_id(bench_id)
    topic = TOPICS.get(topic_name)
    if topic is None:
        raise ValueError(f"unknown topic {topic_name!r}: expected one of {', '.join(TOPICS)}")
    if topic.per_service:
        if service is None:
            raise ValueError(f"topic {topic_name!r} is per service: give the service")
        _check_service(service, allow_any=True)
        suffix = topic.suffix.replace(_SERVICE_PLACEHOLDER, service)
    else:
        if service is not None:
            raise ValueError(f"topic {topic_name!r} has one publisher ({topic.publisher}): give no service")
        suffix = topic.suffix
    return f"{ROOT}/{bench_id}/{suffix}"


def liveliness_key(bench_id: str, service: str) -> str:
    """Key expression of a service's liveliness token.

    Parameters
    ----------
    bench_id : str
        The bench, see `validate_bench_id`.
    service : str
        A name in `SERVICES`, or `ANY_SERVICE` for the wildcard that
        ``valvebench status`` queries.

    Returns
    -------
    str
        e.g. ``"valvebench/bench1/alive/plant"``.

    Raises
    ------
    ValueError
        Unknown bench id form or service.
    """
    validate_bench_id(bench_id)
    _check_service(service, allow_any=True)
    return f"{ROOT}/{bench_id}/{_LIVELINESS_SUFFIX.replace(_SERVICE_PLACEHOLDER, service)}"


def any_bench_liveliness_key() -> str:
    """Key expression of every liveliness token of every bench: ``valvebench/*/alive/*``
    (to find out which bench holds an endpoint)."""
    return f"{ROOT}/*/{_LIVELINESS_SUFFIX.replace(_SERVICE_PLACEHOLDER, ANY_SERVICE)}"


def parse_liveliness_key(key_expr: str) -> tuple[str, str] | None:
    """``"valvebench/bench1/alive/plant"`` → ("bench1", "plant"); None for any other key."""
    parts = str(key_expr).split("/")
    prefix = _LIVELINESS_SUFFIX.split("/")[0]
    if len(parts) != 4 or parts[0] != ROOT or parts[2] != prefix:
        return None
    return parts[1], parts[3]


def bench_wildcard(bench_id: str) -> str:
    """Key expression matching every key of one bench: ``valvebench/<bench_id>/**``.

    Raises
    ------
    ValueError
        Unknown bench id form.
    """
    return f"{ROOT}/{validate_bench_id(bench_id)}/**"


def topics_published_by(service: str) -> tuple[Topic, ...]:
    """Topics that ``service`` publishes, per-service ones included, in `TOPICS` order.

    Raises
    ------
    ValueError
        Unknown service.
    """
    _check_service(service, allow_any=False)
    return tuple(topic for topic in TOPICS.values() if topic.publisher in (service, ANY_SERVICE))


def topics_subscribed_by(service: str) -> tuple[Topic, ...]:
    """Topics that ``service`` subscribes to, in `TOPICS` order.

    Raises
    ------
    ValueError
        Unknown service.
    """
    _check_service(service, allow_any=False)
    return tuple(topic for topic in TOPICS.values() if service in topic.subscribers)
