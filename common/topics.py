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
from dataclasses import dataclass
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

SERVICES: tuple[str, ...] = ("plant", "cpu2", "cpu1", "viewer", "operator", "runner")
"""Every service that takes part in a bench."""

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
