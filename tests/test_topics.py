"""Checks of the bench wiring (``common.topics``)."""

from __future__ import annotations

import pytest
import zenoh

from common.bus import LocalNetwork
from common.messages import MESSAGE_TYPES, Header, Injection
from common.topics import (
    ANY_SERVICE,
    CONTROL_PATH,
    CONTROLLERS,
    NODES,
    PLACEMENTS,
    SERVICES,
    TOPICS,
    bench_wildcard,
    key,
    liveliness_key,
    topics_published_by,
    topics_subscribed_by,
    validate_bench_id,
)

from helpers import drained, event_estimates

BENCH_ID = "bench-1_a"


def every_concrete_key(bench_id: str) -> list[str]:
    """Every key a service may publish or declare on a bench: topics, per-service stats, liveliness."""
    keys = []
    for topic in TOPICS.values():
        if topic.per_service:
            keys.extend(key(bench_id, topic.name, service) for service in SERVICES)
        else:
            keys.append(key(bench_id, topic.name))
    keys.extend(liveliness_key(bench_id, service) for service in SERVICES)
    return keys


def test_keys_are_valid_zenoh_key_expressions_under_the_bench_root() -> None:
    bench = zenoh.KeyExpr(bench_wildcard(BENCH_ID))
    for concrete in every_concrete_key(BENCH_ID):
        assert concrete.startswith(f"valvebench/{BENCH_ID}/")
        assert str(zenoh.KeyExpr(concrete)) == concrete
        assert bench.includes(zenoh.KeyExpr(concrete))


def test_no_two_topics_share_a_key() -> None:
    keys = every_concrete_key(BENCH_ID)
    assert len(keys) == len(set(keys))
    expressions = [zenoh.KeyExpr(concrete) for concrete in keys]
    for index, first in enumerate(expressions):
        for second in expressions[index + 1 :]:
            assert not first.intersects(second), (first, second)


def test_benches_do_not_hear_each_other() -> None:
    other = zenoh.KeyExpr(bench_wildcard("bench-2"))
    assert not any(other.intersects(zenoh.KeyExpr(concrete)) for concrete in every_concrete_key(BENCH_ID))


def test_the_documented_keys() -> None:
    assert key("b1", "frame") == "valvebench/b1/plant/frame"
    assert key("b1", "truth") == "valvebench/b1/plant/truth"
    assert key("b1", "schedule") == "valvebench/b1/cpu2/schedule"
    assert key("b1", "estimates") == "valvebench/b1/cpu2/estimates"
    assert key("b1", "command") == "valvebench/b1/cpu1/command"
    assert key("b1", "injection") == "valvebench/b1/operator/injection"
    assert key("b1", "stats", "cpu2") == "valvebench/b1/stats/cpu2"
    assert liveliness_key("b1", "plant") == "valvebench/b1/alive/plant"
    assert bench_wildcard("b1") == "valvebench/b1/**"


def test_service_wildcards_match_every_service() -> None:
    stats = zenoh.KeyExpr(key(BENCH_ID, "stats", ANY_SERVICE))
    alive = zenoh.KeyExpr(liveliness_key(BENCH_ID, ANY_SERVICE))
    for service in SERVICES:
        assert stats.includes(zenoh.KeyExpr(key(BENCH_ID, "stats", service)))
        assert alive.includes(zenoh.KeyExpr(liveliness_key(BENCH_ID, service)))
        assert not stats.intersects(zenoh.KeyExpr(liveliness_key(BENCH_ID, service)))


def test_controllers_never_subscribe_to_ground_truth() -> None:
    assert not set(CONTROLLERS) & set(TOPICS["truth"].subscribers)
    for controller in CONTROLLERS:
        assert "truth" not in {topic.name for topic in topics_subscribed_by(controller)}


def test_every_message_type_is_carried_by_exactly_one_topic() -> None:
    carried = [topic.message_type for topic in TOPICS.values() if topic.message_type is not None]
    for message_type in MESSAGE_TYPES:
        assert carried.count(message_type) == 1, message_type.__name__
    assert set(carried) == set(MESSAGE_TYPES)


def test_publishers_and_subscribers_are_known_services() -> None:
    for topic in TOPICS.values():
        assert topic.publisher in SERVICES or (topic.per_service and topic.publisher == ANY_SERVICE), topic.name
        assert topic.subscribers and set(topic.subscribers) <= set(SERVICES), topic.name
        assert len(set(topic.subscribers)) == len(topic.subscribers), topic.name
        assert topic.publisher not in topic.subscribers, topic.name


def test_the_viewer_hears_every_topic() -> None:
    assert topics_subscribed_by("viewer") == tuple(TOPICS.values())


def test_publishers_and_subscribers_by_service() -> None:
    assert [topic.name for topic in topics_published_by("plant")] == ["frame", "truth", "ack", "stats"]
    assert [topic.name for topic in topics_published_by("cpu2")] == ["schedule", "estimates", "ack", "stats"]
    assert [topic.name for topic in topics_published_by("cpu1")] == ["command", "ack", "stats"]
    assert [topic.name for topic in topics_published_by("operator")] == ["injection", "ack", "stats"]
    assert [topic.name for topic in topics_subscribed_by("plant")] == ["schedule", "injection"]
    assert [topic.name for topic in topics_subscribed_by("cpu2")] == ["frame", "command", "injection"]
    assert [topic.name for topic in topics_subscribed_by("cpu1")] == ["estimates", "injection"]
    assert [topic.name for topic in topics_subscribed_by("runner")] == ["truth", "schedule", "estimates", "command"]
    assert [topic.name for topic in topics_subscribed_by("operator")] == ["estimates", "command", "ack", "stats"]


def test_only_statistics_may_be_lost() -> None:
    assert {topic.name for topic in TOPICS.values() if not topic.reliable} == {"stats"}


@pytest.mark.parametrize("bench_id", ["a", "Bench-01_x", "x" * 32, "0"])
def test_good_bench_ids_are_accepted(bench_id: str) -> None:
    assert validate_bench_id(bench_id) == bench_id


@pytest.mark.parametrize(
    "bench_id",
    ["", "x" * 33, "a/b", "a*", "**", "a$b", "a b", "bench?", "a#b", "bänch", "a\n", "../x", None, 7],
)
def test_bad_bench_ids_are_rejected(bench_id: object) -> None:
    with pytest.raises(ValueError, match="bench id"):
        validate_bench_id(bench_id)
    with pytest.raises(ValueError, match="bench id"):
        key(bench_id, "frame")
    with pytest.raises(ValueError, match="bench id"):
        liveliness_key(bench_id, "plant")
    with pytest.raises(ValueError, match="bench id"):
        bench_wildcard(bench_id)


@pytest.mark.parametrize(
    ("topic_name", "service", "message"),
    [
        ("nope", None, "unknown topic"),
        ("stats", None, "per service"),
        ("stats", "cpu3", "unknown service"),
        ("frame", "plant", "give no service"),
    ],
)
def test_bad_key_requests_are_rejected(topic_name: str, service: str | None, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        key(BENCH_ID, topic_name, service)


def test_unknown_services_are_rejected() -> None:
    with pytest.raises(ValueError, match="unknown service"):
        liveliness_key(BENCH_ID, "cpu3")
    with pytest.raises(ValueError, match="unknown service"):
        topics_published_by("cpu3")
    with pytest.raises(ValueError, match="unknown service"):
        topics_subscribed_by(ANY_SERVICE)


def test_the_control_path_starts_with_the_plant_and_is_prioritised_towards_cpu1() -> None:
    assert CONTROL_PATH == ("plant", "cpu2", "cpu1")
    assert CONTROLLERS == ("cpu2", "cpu1")
    priority = [NODES[name].rt_priority for name in CONTROL_PATH]
    assert priority == sorted(priority) and len(set(priority)) == 3 and all(1 <= p <= 99 for p in priority)
    for name, node in NODES.items():
        assert (node.rt_priority is not None) == (name in CONTROL_PATH), name
        assert set(node.cores) == (set(PLACEMENTS) if name in CONTROL_PATH else set()), name
        assert set(node.on_arrival) <= set(node.subscribes), name
    # shared: one core for the whole control path; split: the plant apart from the controllers
    assert len({NODES[name].cores["shared"] for name in CONTROL_PATH}) == 1
    assert NODES["plant"].cores["split"] != NODES["cpu2"].cores["split"] == NODES["cpu1"].cores["split"]


def test_a_node_handles_on_arrival_what_the_table_says_and_queues_the_rest() -> None:
    """`join_as_node` wires each on-arrival topic to the shell's ``on_<topic>`` and the rest to the inbox."""
    network = LocalNetwork()
    cpu2, cpu1 = network.bus(BENCH_ID, "cpu2"), network.bus(BENCH_ID, "cpu1")
    operator = network.bus(BENCH_ID, "operator")

    class Shell:
        def __init__(self) -> None:
            self.handled: list[str] = []

        def on_estimates(self, msg) -> None:
            self.handled.append(type(msg).__name__)

    shell = Shell()
    cpu1.join_as_node(shell)
    assert "cpu1" in operator.alive()  # liveliness declared once it listens
    cpu2.publish("estimates", event_estimates(0))
    operator.publish("injection", Injection(header=Header(seq=1, sender="operator"), quantity="lift_m", value=8e-3))
    assert shell.handled == ["EventEstimates"]
    topic, msg = cpu1.inbox.get_nowait()
    assert topic == "injection" and isinstance(msg, Injection)
    assert cpu1.inbox.empty()
    with pytest.raises(AttributeError, match="on_frame"):
        network.bus(BENCH_ID, "cpu2").join_as_node(shell)


def test_a_repeated_request_is_delivered_once_and_a_lost_answer_is_given_again() -> None:
    """What lets the operator repeat a request until it is answered (`send_request`): its first
    answer is lost (the operator's session does not listen yet); the repeat is not applied again
    but answered with the same ack, which the operator's bus then delivers once however often it comes."""
    from common.bus import REQUESTS_REMEMBERED
    from common.messages import Ack

    network = LocalNetwork()
    plant, operator, viewer = (network.bus(BENCH_ID, s) for s in ("plant", "operator", "viewer"))
    plant.subscribe("injection")
    viewer.subscribe("injection")
    request = Injection(header=Header(seq=7, sender="operator"), quantity="oil_temp_c", value=60.0)
    operator.publish("injection", request)
    plant.publish("ack", Ack.answering(request, Header(sender="plant"), True, "applied"))
    operator.subscribe("ack")
    viewer.subscribe("ack")
    for _ in range(3):
        operator.publish("injection", request)
    assert [type(m).__name__ for _, m in drained(plant)] == ["Injection"]  # applied once
    answers = drained(operator)
    assert [(t, m.request_seq, m.detail) for t, m in answers] == [("ack", 7, "applied")]
    assert [t for t, _ in drained(viewer)] == ["injection", "ack"]  # the log shows each once
    # another request, and the first forgotten once many more have passed: a bounded memory
    operator.publish("injection", Injection(header=Header(seq=8, sender="operator"), quantity="oil_temp_c", value=1.0))
    assert [m.header.seq for _, m in drained(plant)] == [8]
    for seq in range(100, 100 + REQUESTS_REMEMBERED):
        operator.publish("injection", Injection(header=Header(seq=seq, sender="operator"), quantity="rpm", value=1e3))
    drained(plant)
    operator.publish("injection", request)
    assert [m.header.seq for _, m in drained(plant)] == [7]
