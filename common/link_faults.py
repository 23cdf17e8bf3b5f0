"""Link faults a publisher applies to its own topics: added delay, jitter, drops.

They emulate a worse link than loopback Zenoh (the rig's IEEE 1394 bus, a busy
lab network) on one topic at a time. An injection names them
``link_delay_s:<topic>``, ``link_jitter_s:<topic>`` or ``link_drop:<topic>`` (values in SI,
as every injection's; ``common.quantities``);
the service that publishes the topic applies it to what it sends. A link keeps
the order of what it carries, as the bench's links do (TCP, Unix sockets,
Zenoh's channels): delayed messages leave from a delay line, and none leaves
before one sent ahead of it on the same topic, so jitter bunches messages up
behind a late one but never reorders them. (It once did, and every jittered
frame that overtook another looked like a plant restart to CPU2.) Drops are
drawn from a seeded generator. A fault is set at once: a ramp does not apply.
"""

from __future__ import annotations

import heapq
import itertools
import math
import threading
import time
from collections.abc import Callable

import numpy as np

from common.quantities import LINK_FAULTS, QUANTITIES, Quantity

LINK_TOPICS = ("frame", "schedule", "estimates", "command")
LINK_QUANTITIES: dict[str, Quantity] = {name: QUANTITIES[name] for name in LINK_FAULTS}


def parse_link_quantity(quantity: str) -> tuple[str, str] | None:
    """``"link_delay_s:estimates"`` → ("link_delay_s", "estimates"); None if not a link fault.

    Raises ``ValueError`` for a link fault with an unknown kind or topic.
    """
    if not quantity.startswith("link_"):
        return None
    kind, _, topic = quantity.partition(":")
    if kind not in LINK_QUANTITIES:
        raise ValueError(f"unknown link fault {kind!r}; known: {', '.join(LINK_QUANTITIES)}")
    if not topic:
        raise ValueError(f"link fault {kind} needs a topic (--topic): one of {', '.join(LINK_TOPICS)}")
    if topic not in LINK_TOPICS:
        raise ValueError(f"unknown topic {topic!r} for link fault {kind}; topics: {', '.join(LINK_TOPICS)}")
    return kind, topic


class LinkFaults:
    """The faults now set on each topic, and the seeded draws that apply them."""

    def __init__(self, seed: int = 0) -> None:
        self._settings: dict[str, dict[str, float]] = {}
        self._rng = np.random.default_rng(seed)
        self._lock = threading.Lock()
        self.dropped = 0
        self.delayed = 0
        self.lockstep = False
        """A lockstep service waits for each message before it goes on: a drop would stop the bench."""

    def set(self, quantity: str, value: float) -> str:
        """Set a fault; returns what was applied. ValueError for bad names or values."""
        kind, topic = parse_link_quantity(quantity) or (None, None)
        if kind is None:
            raise ValueError(f"{quantity!r} is not a link fault")
        LINK_QUANTITIES[kind].check_si(value)
        if kind == "link_drop" and value > 0.0 and self.lockstep:
            raise ValueError(f"link_drop on {topic} is refused on a lockstep bench: each service waits for the "
                             "message before it, so one dropped stops the bench (drops are for a realtime bench; "
                             "link-delay and link-jitter apply here)")
        with self._lock:
            self._settings.setdefault(topic, {})[kind] = float(value)
        return f"{kind} = {LINK_QUANTITIES[kind].shown(value)} on {topic}"

    def clear(self, quantity: str) -> str:
        kind, topic = parse_link_quantity(quantity) or (None, None)
        if kind is None:
            raise ValueError(f"{quantity!r} is not a link fault")
        with self._lock:
            self._settings.get(topic, {}).pop(kind, None)
        return f"{kind} cleared on {topic}"

    def active(self) -> dict[str, dict[str, float]]:
        with self._lock:
            return {t: dict(s) for t, s in self._settings.items() if s}

    def plan(self, topic: str) -> tuple[bool, float]:
        """(drop, delay_s) for the next message on ``topic``."""
        with self._lock:
            s = self._settings.get(topic)
            if not s:
                return False, 0.0
            if s.get("link_drop", 0.0) > 0.0 and self._rng.random() < s["link_drop"]:
                self.dropped += 1
                return True, 0.0
            delay_s = s.get("link_delay_s", 0.0) + s.get("link_jitter_s", 0.0) * abs(self._rng.standard_normal())
        if delay_s > 0.0:
            self.delayed += 1
        return False, delay_s


class DelayLine:
    """A thread that runs callables at their due (monotonic) time, earliest first.

    Each ``lane`` (a topic) is first in, first out: an action is never due before
    the one given ahead of it in its lane, as on a link that keeps order.
    """

    def __init__(self) -> None:
        self._heap: list[tuple[float, int, str, Callable[[], None]]] = []
        self._order = itertools.count()
        self._last_due: dict[str, float] = {}
        self._pending: dict[str, int] = {}
        self._wake = threading.Condition()
        self._stopped = False
        self._thread = threading.Thread(target=self._run, name="link-delay", daemon=True)
        self._thread.start()

    def after(self, delay_s: float, action: Callable[[], None], lane: str = "") -> None:
        """Run ``action`` in ``delay_s``, or when the last action of ``lane`` ran if that is later."""
        with self._wake:
            due = max(time.monotonic() + delay_s, self._last_due.get(lane, -math.inf))
            self._last_due[lane] = due
            self._pending[lane] = self._pending.get(lane, 0) + 1
            heapq.heappush(self._heap, (due, next(self._order), lane, action))
            self._wake.notify()

    def holds(self, lane: str) -> bool:
        """True while actions of ``lane`` wait (a message sent now without delay must queue behind them)."""
        with self._wake:
            return self._pending.get(lane, 0) > 0

    def _run(self) -> None:
        with self._wake:
            while not self._stopped:
                if not self._heap:
                    self._wake.wait()
                    continue
                due, _, lane, action = self._heap[0]
                wait = due - time.monotonic()
                if wait > 0:
                    self._wake.wait(wait)
                    continue
                heapq.heappop(self._heap)
                self._wake.release()
                try:
                    action()
                finally:
                    self._wake.acquire()
                    self._pending[lane] -= 1

    def close(self) -> None:
        with self._wake:
            self._stopped = True
            self._wake.notify()
        self._thread.join(timeout=1.0)


def answer_link_injection(bus, msg, t_ns: int = 0):
    """Apply a link-fault injection if ``bus``'s service publishes its topic; return the Ack or None.

    Every service shell calls this for each injection it receives, so the one
    place that handles link faults is here.
    """
    from common import topics
    from common.messages import Ack, Header

    try:
        parsed = parse_link_quantity(msg.quantity)
    except ValueError as exc:
        parsed, error = None, str(exc)
        if bus.service != "plant":  # one service answers a malformed link fault
            return None
        return Ack.answering(msg, Header(t_ns=t_ns, sender=bus.service), False, error)
    if parsed is None or topics.TOPICS[parsed[1]].publisher != bus.service:
        return None
    try:
        if msg.ramp_s > 0 and not msg.clear:
            raise ValueError(f"{parsed[0]} is set at once: a ramp ({msg.ramp_s:g} s) does not apply to a link fault")
        detail = bus.faults.clear(msg.quantity) if msg.clear else bus.faults.set(msg.quantity, msg.value)
        accepted = True
    except ValueError as exc:
        detail, accepted = str(exc), False
    return Ack.answering(msg, Header(t_ns=t_ns, sender=bus.service), accepted, detail)
