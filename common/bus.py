"""The bus: how a service shell publishes and receives messages.

Two implementations with one interface:

- ``ZenohBus``: a real Zenoh session; messages travel as msgpack (``common.codec``).
- ``LocalNetwork`` / ``LocalBus``: an in-memory hub for driving shells in tests;
  it runs the very same encode/decode, so a payload Zenoh would refuse is
  refused here too.

Incoming messages are decoded on the transport's own receiving thread (no
hand-off to a Python thread first), stamped with their arrival time
(``header.rx_wall_ns``) and queued on ``inbox`` as ``(topic_name, message)``
for the service loop. A topic subscribed with ``on_message`` is handed to that
function on the receiving thread instead, with no queue in between: the
control path's estimates and frames take it, so that no thread wake-up lies
between a message's arrival and the work it triggers (the handler must be
short and take the service's lock; one that raises is logged with its traceback and
counted in ``handler_errors``, and the topic keeps flowing). Undecodable payloads are counted in
``rejects`` and dropped; the service goes on.

The operator repeats a request until it is answered (``valvebench.operator.send_request``):
its first copy may go out before the bench's routes to it are in place, or an answer may be
lost the same way. Each bus delivers a request, and each answer to it, once (``_Requests``);
a repeated request that this service has answered gets the same answer again.
"""

from __future__ import annotations

import logging
import queue
import re
import threading
import time
from collections import OrderedDict
from collections.abc import Callable

import msgpack

from common import topics
from common.codec import RejectCounter, encode
from common.link_faults import DelayLine, LinkFaults

log = logging.getLogger(__name__)

MAX_MAP_BYTES = 65536

_receiving_thread = threading.local()

REQUESTS_REMEMBERED = 256
"""Requests and answers a bus remembers to deliver each once (an operator has one in flight at a time)."""


class _Requests:
    """The operator's requests (injections) and their answers (acks) a bus has delivered, and
    the answers its own service published: a repeat is not delivered again, and a repeated
    request this service has answered is answered again (`answer_to_repeat`)."""

    def __init__(self) -> None:
        self._delivered: OrderedDict[tuple, None] = OrderedDict()
        self._answers: OrderedDict[tuple, object] = OrderedDict()
        self._lock = threading.Lock()

    @staticmethod
    def _remember(table: OrderedDict, key: tuple, value) -> None:
        table[key] = value
        while len(table) > REQUESTS_REMEMBERED:
            table.popitem(last=False)

    def first_delivery(self, topic_name: str, msg) -> bool:
        """True the first time this request or answer arrives (other topics: always)."""
        if topic_name == "injection":
            key = ("injection", msg.header.sender, msg.header.seq)
        elif topic_name == "ack":
            key = ("ack", msg.header.sender, msg.request_sender, msg.request_seq)
        else:
            return True
        with self._lock:
            if key in self._delivered:
                return False
            self._remember(self._delivered, key, None)
            return True

    def published(self, topic_name: str, msg) -> None:
        """Note an answer this bus's service publishes."""
        if topic_name == "ack":
            with self._lock:
                self._remember(self._answers, (msg.request_sender, msg.request_seq), msg)

    def answer_to_repeat(self, msg):
        """This service's answer to the request ``msg`` repeats, if it has answered it; else None."""
        with self._lock:
            return self._answers.get((msg.header.sender, msg.header.seq))


def keep_thread_state() -> None:
    """Keep the Python state of the calling (transport-created) thread between callbacks.

    Zenoh calls Python from threads of its own, through ``PyGILState_Ensure`` and
    ``PyGILState_Release``: each callback created a fresh thread state and freed it after,
    and with it the frame stack (mmap, page faults, munmap; about 1000 page faults a
    second in CPU2 at 1 ms frames). One extra, never-released ``PyGILState_Ensure`` per
    thread keeps the state, its frame stack and this thread-local alive. Idempotent.
    """
    if getattr(_receiving_thread, "kept", False):
        return
    import ctypes

    ctypes.pythonapi.PyGILState_Ensure()
    _receiving_thread.kept = True


def _decode_map(data: bytes) -> dict | None:
    """A plain msgpack map (loop statistics), or None if it is not one."""
    if len(data) > MAX_MAP_BYTES:
        return None
    try:
        value = msgpack.unpackb(data, raw=False, strict_map_key=True)
    except Exception:  # noqa: BLE001 - any garbage is just not a map
        return None
    return value if isinstance(value, dict) else None


class _BusBase:
    """What both buses share: the inbox, the reject counter, the liveliness view."""

    def __init__(self, bench_id: str, service: str) -> None:
        self.bench_id = topics.validate_bench_id(bench_id)
        self.service = service
        self.inbox: queue.Queue = queue.Queue()
        self.rejects = RejectCounter(log)
        self.handler_errors = 0
        """Messages whose ``on_message`` handler raised (logged with the traceback)."""
        self.scheduling: dict[str, object] = {}
        """How the process is scheduled (real-time priority, CPU latency request), as set up."""
        self._alive: set[str] = set()
        self._alive_lock = threading.Lock()
        self._requests = _Requests()

    def _deliver(self, topic_name: str, data: bytes, on_message: Callable[[object], None] | None = None) -> None:
        rx_wall_ns = time.time_ns()
        keep_thread_state()
        topic = topics.TOPICS[topic_name]
        if topic.message_type is None:
            value = _decode_map(data)
            if value is None:
                self._reject_map()
                return
            self.inbox.put((topic_name, value))
            return
        msg = self.rejects.decode(data, topic.message_type)
        if msg is None:
            return
        msg.header.rx_wall_ns = rx_wall_ns
        if not self._requests.first_delivery(topic_name, msg):
            answer = self._requests.answer_to_repeat(msg) if topic_name == "injection" else None
            if answer is not None:
                self.publish("ack", answer)
            return
        if on_message is None:
            self.inbox.put((topic_name, msg))
            return
        try:
            on_message(msg)
        except Exception:  # noqa: BLE001 - a handler's bug must not silence the topic
            self.handler_errors += 1
            log.exception("%s: the handler of a %s message failed; the service goes on", self.service, topic_name)

    def join(self, topic_names: tuple[str, ...],
             on_message: dict[str, Callable[[object], None]] | None = None) -> None:
        """Subscribe to ``topic_names`` (to ``on_message[topic]`` where given, else to the
        inbox), then declare this service's liveliness: a service is seen only once it listens."""
        for topic in topic_names:
            self.subscribe(topic, (on_message or {}).get(topic))
        self.declare_alive()

    def join_as_node(self, shell: object | None = None) -> None:
        """`join` as this bus's service is wired in the node table (``common.topics.NODES``):
        its topics, those it handles on arrival to ``shell.on_<topic>``, the rest to the inbox."""
        node = topics.NODES[self.service]
        self.join(node.subscribes, node.handlers(shell))

    def publish_stats(self, stats) -> None:
        """Publish a loop's statistics (``common.stats.LoopStats``) with the bus's own:
        payloads rejected, handler errors, the link faults set on this publisher and the
        messages they dropped and delayed, and how the process is scheduled."""
        stats.counters["rejected"] = self.rejects.total
        stats.counters["handler_errors"] = self.handler_errors
        stats.counters["link_dropped"] = self.faults.dropped
        stats.counters["link_delayed"] = self.faults.delayed
        stats.values["link_faults"] = self.faults.active()
        stats.values["scheduling"] = self.scheduling
        self.publish_map("stats", stats.snapshot())

    def _reject_map(self) -> None:
        self.rejects.by_reason["map: not_a_map"] = self.rejects.by_reason.get("map: not_a_map", 0) + 1
        self.rejects.total += 1

    def _set_alive(self, service: str, alive: bool) -> None:
        with self._alive_lock:
            (self._alive.add if alive else self._alive.discard)(service)

    def alive(self) -> set[str]:
        """Services whose liveliness token is visible now."""
        with self._alive_lock:
            return set(self._alive)


class ZenohOpenError(RuntimeError):
    """A Zenoh session could not be opened; the message says why, in one line.

    ``unreachable``: no endpoint answered in time (nothing is wrong with the options);
    otherwise an endpoint could not be used (a port in use, a host that does not resolve).
    """

    def __init__(self, message: str, unreachable: bool) -> None:
        super().__init__(message)
        self.unreachable = unreachable


def _zenoh_reason(exc: Exception) -> str:
    """Zenoh's error message, on one line, without the Rust source locations in it."""
    text = " ".join(str(exc).split()) or type(exc).__name__
    return re.sub(r"\s+at\s+\S+\.rs:\d+\.?", "", text)


def open_session(options):
    """A Zenoh session for ``options`` (``common.zenoh_conf.ZenohOptions``).

    ``zenoh.open`` blocks in native code (a client waits up to ``connect_timeout_s``
    for its router) where Python runs no signal handler; it runs on a helper thread
    while this thread waits in short steps, so that a signal handler runs at once and,
    if it raises (Ctrl-C, a service's start-up handler), ends the wait. Failures raise
    ``ZenohOpenError``.
    """
    import zenoh

    from common.zenoh_conf import build_config

    config = build_config(options)
    result: dict[str, object] = {}
    done = threading.Event()

    def opener() -> None:
        try:
            result["session"] = zenoh.open(config)
        except Exception as exc:  # noqa: BLE001 - handed to the waiting thread
            result["error"] = exc
        finally:
            done.set()

    threading.Thread(target=opener, name="zenoh-open", daemon=True).start()
    while not done.wait(0.05):
        pass
    if "error" in result:
        reason = _zenoh_reason(result["error"])
        if reason.startswith("Unable to connect to any of"):
            raise ZenohOpenError(f"could not reach {', '.join(options.connect)} within "
                                 f"{options.connect_timeout_s:g} s", unreachable=True)
        raise ZenohOpenError(_plain_reason(reason), unreachable=False)
    return result["session"]


def _plain_reason(reason: str) -> str:
    """Zenoh's wording of the usual failures, in the user's terms."""
    listener = re.match(r"Can not create a new \S+ listener (?:bound to|on) (\S+?):?\s", reason)
    if listener:
        detail = re.sub(r"\s*\(os error \d+\)", "", reason).strip(" .[]").rsplit(": ", 1)[-1].strip(" .[]")
        return f"cannot listen on {listener[1]}: {detail.lower()}"
    if "failed to lookup address information" in reason:
        return f"a host name does not resolve ({reason})"
    return reason


class ZenohBus(_BusBase):
    """A service's Zenoh session: publishers, subscribers, liveliness."""

    def __init__(self, session, bench_id: str, service: str) -> None:
        super().__init__(bench_id, service)
        self._session = session
        self._publishers: dict[str, object] = {}
        self._subscribers: list[object] = []
        self._token = None
        self.faults = LinkFaults(seed=sum(service.encode()))
        self._delay_line: DelayLine | None = None

    @classmethod
    def open(cls, options, bench_id: str, service: str) -> "ZenohBus":
        """Open a session with ``options`` (``common.zenoh_conf.ZenohOptions``); see `open_session`."""
        return cls(open_session(options), bench_id, service)

    def _publisher(self, topic_name: str, service: str | None):
        k = topics.key(self.bench_id, topic_name, service)
        pub = self._publishers.get(k)
        if pub is None:
            import zenoh

            reliable = topics.TOPICS[topic_name].reliable
            pub = self._session.declare_publisher(
                k, congestion_control=zenoh.CongestionControl.BLOCK if reliable else zenoh.CongestionControl.DROP)
            self._publishers[k] = pub
        return pub

    def publish(self, topic_name: str, msg) -> None:
        """Encode and publish a message on its topic (this service's key of a per-service topic).

        Link faults set on the topic (``faults``) drop or delay it; a topic's messages
        stay in order (one sent while earlier ones are still delayed waits behind them).
        """
        service = self.service if topics.TOPICS[topic_name].per_service else None
        publisher = self._publisher(topic_name, service)
        data = encode(msg)
        self._requests.published(topic_name, msg)
        drop, delay_s = self.faults.plan(topic_name)
        if drop:
            return
        if delay_s > 0.0 or (self._delay_line is not None and self._delay_line.holds(topic_name)):
            if self._delay_line is None:
                self._delay_line = DelayLine()
            self._delay_line.after(delay_s, lambda: publisher.put(data), lane=topic_name)
            return
        publisher.put(data)

    def publish_map(self, topic_name: str, value: dict) -> None:
        """Publish a plain map on this service's own key of a per-service topic (stats)."""
        self._publisher(topic_name, self.service).put(msgpack.packb(value, use_bin_type=True))

    def publish_raw(self, key_expr: str, data: bytes) -> None:
        """Publish bytes on any key (tests and fault injection only)."""
        self._session.put(key_expr, data)

    def subscribe(self, topic_name: str, on_message: Callable[[object], None] | None = None) -> None:
        """Queue every valid message of ``topic_name`` on ``inbox``, or hand it to ``on_message``."""
        import zenoh

        topic = topics.TOPICS[topic_name]
        service = topics.ANY_SERVICE if topic.per_service else None
        k = topics.key(self.bench_id, topic_name, service)
        # indirect=False: the callback runs on Zenoh's receiving thread, not on a Python
        # thread of its own woken for it (a wake-up costs ~0.1 ms on a busy 2-vCPU machine)
        callback = zenoh.handlers.Callback(
            lambda sample: self._deliver(topic_name, sample.payload.to_bytes(), on_message), indirect=False)
        self._subscribers.append(self._session.declare_subscriber(k, callback))

    def declare_alive(self) -> None:
        """Declare this service's liveliness token."""
        self._token = self._session.liveliness().declare_token(topics.liveliness_key(self.bench_id, self.service))

    def watch_alive(self, on_change: Callable[[str, bool], None] | None = None) -> None:
        """Track the bench's liveliness tokens in ``alive()``."""
        import zenoh

        def changed(sample) -> None:
            service = str(sample.key_expr).rsplit("/", 1)[-1]
            up = sample.kind == zenoh.SampleKind.PUT
            self._set_alive(service, up)
            if on_change is not None:
                on_change(service, up)

        self._subscribers.append(self._session.liveliness().declare_subscriber(
            topics.liveliness_key(self.bench_id, topics.ANY_SERVICE), changed, history=True))

    def close(self) -> None:
        """Undeclare everything, then close the session."""
        if self._delay_line is not None:
            self._delay_line.close()
        # each undeclared on its own; one that fails (gone with the session, or a publisher still in use by a
        # handler finishing on a receiving thread: "Already borrowed") is left to the session's close
        for entity in (*self._subscribers, self._token, *self._publishers.values()):
            if entity is None:
                continue
            try:
                entity.undeclare()
            except Exception:  # noqa: BLE001 - the session's close undeclares what is left
                pass
        self._session.close()


class LocalNetwork:
    """An in-memory hub joining ``LocalBus`` endpoints (tests of the shells)."""

    def __init__(self) -> None:
        self._subscribers: dict[str, list[tuple["LocalBus", Callable[[object], None] | None]]] = {}
        self._members: list["LocalBus"] = []

    def bus(self, bench_id: str, service: str) -> "LocalBus":
        b = LocalBus(self, bench_id, service)
        self._members.append(b)
        return b

    def _route(self, topic_name: str, data: bytes) -> None:
        for b, on_message in self._subscribers.get(topic_name, []):
            b._deliver(topic_name, data, on_message)

    def _liveliness(self, service: str, up: bool) -> None:
        for b in self._members:
            b._set_alive(service, up)


class LocalBus(_BusBase):
    """One service's endpoint on a ``LocalNetwork``."""

    def __init__(self, network: LocalNetwork, bench_id: str, service: str) -> None:
        super().__init__(bench_id, service)
        self._network = network
        self.faults = LinkFaults()

    def publish(self, topic_name: str, msg) -> None:
        data = encode(msg)
        self._requests.published(topic_name, msg)
        self._network._route(topic_name, data)

    def publish_map(self, topic_name: str, value: dict) -> None:
        self._network._route(topic_name, msgpack.packb(value, use_bin_type=True))

    def publish_raw_topic(self, topic_name: str, data: bytes) -> None:
        self._network._route(topic_name, data)

    def subscribe(self, topic_name: str, on_message: Callable[[object], None] | None = None) -> None:
        self._network._subscribers.setdefault(topic_name, []).append((self, on_message))

    def declare_alive(self) -> None:
        self._network._liveliness(self.service, True)

    def watch_alive(self, on_change: Callable[[str, bool], None] | None = None) -> None:
        """Liveliness is tracked by the hub for every endpoint already."""

    def close(self) -> None:
        self._network._liveliness(self.service, False)
