"""The operator's side of a running bench: status, injections and set-points.

``valvebench status``, ``inject`` and ``set`` open a Zenoh session of their own
("operator"), speak only through the bench's topics, and wait for the
services' acknowledgements. ``valvebench up`` starts a bench as child
processes on fixed loopback ports so that these commands find it by default.
"""

from __future__ import annotations

import math
import queue
import time

from common import topics
from common.messages import Ack, EventCommand, EventEstimates, Header, Injection
from common.link_faults import parse_link_quantity
from common.quantities import BY_ALIAS, QUANTITIES, quantity_of
from common.zenoh_conf import ZenohOptions, loopback_endpoint

UP_PORTS = (7447, 7448, 7449)
"""Loopback ports of plant, CPU2 and CPU1 under ``valvebench up``."""
DEFAULT_CONNECT = tuple(loopback_endpoint(p) for p in UP_PORTS)


def resolve_request(name: str, value: float | None, clear: bool, topic: str | None = None) -> tuple[str, float]:
    """What an operator's request becomes on the wire: the quantity's wire name (a link fault's
    with ``:<topic>``) and the value in SI.

    ``name`` is any name the CLI takes (an alias such as ``oil-temp``, a wire name, a scenario
    key; a link fault's topic also as ``NAME:TOPIC``), ``value`` is in the quantity's unit.
    Raises ``ValueError``, saying why, for an unknown name or topic or a value out of bounds:
    nothing is sent then.
    """
    if topic is None and ":" in name:
        name, _, topic = name.partition(":")
    quantity = BY_ALIAS.get(name)
    if quantity is None:
        known = sorted(q.aliases[0] if q.aliases else q.name for q in QUANTITIES.values())
        raise ValueError(f"unknown quantity {name!r}; known: {', '.join(known)}")
    wire_name = quantity.name
    if quantity.owner == "publisher":
        wire_name = f"{quantity.name}:{topic or ''}"
        parse_link_quantity(wire_name)  # ValueError: no topic, or an unknown one
    elif topic:
        raise ValueError(f"--topic is for link faults only; {name} is applied by {quantity.owner}")
    if clear:
        return wire_name, 0.0
    unit = f" {quantity.unit}" if quantity.unit else ""
    if value is None:
        raise ValueError(f"{name} needs a value in {quantity.bounds.text()}{unit} (or --clear to remove it)")
    if not quantity.bounds.contains(value):
        raise ValueError(f"{name} = {value:g} is outside {quantity.bounds.text()}{unit}")
    return wire_name, quantity.to_si(value)


def open_operator(bench_id: str, connect: tuple[str, ...]):
    """An operator session on the bench, listening to acks, stats and the control path."""
    from common.bus import ZenohBus

    bus = ZenohBus.open(ZenohOptions(mode="peer", connect=connect or DEFAULT_CONNECT), bench_id, "operator")
    for topic in topics.NODES["operator"].subscribes:
        bus.subscribe(topic)
    bus.watch_alive()
    return bus


def benches_at(endpoints: tuple[str, ...], wait_s: float = 1.5) -> dict[str, list[str]]:
    """The benches whose services are reachable through ``endpoints``: {bench id: services alive}.

    Listens to every bench's liveliness tokens for up to ``wait_s`` (less once some were seen).
    """
    import threading

    from common.bus import open_session

    seen: dict[str, set[str]] = {}
    lock = threading.Lock()
    first = threading.Event()

    def changed(sample) -> None:
        parsed = topics.parse_liveliness_key(sample.key_expr)
        if parsed is not None:
            with lock:
                seen.setdefault(parsed[0], set()).add(parsed[1])
            first.set()

    session = open_session(ZenohOptions(mode="peer", connect=endpoints))
    try:
        subscriber = session.liveliness().declare_subscriber(topics.any_bench_liveliness_key(), changed, history=True)
        if first.wait(wait_s):
            time.sleep(0.3)  # the rest of the tokens, which come together
        subscriber.undeclare()
    finally:
        session.close()
    with lock:
        return {bench: sorted(services) for bench, services in sorted(seen.items())}


def _drain(bus, seconds: float):
    """Yield (topic, message) from the bus for ``seconds``."""
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        try:
            yield bus.inbox.get(timeout=0.05)
        except queue.Empty:
            continue


def deadline_misses(status: dict) -> tuple[int, int]:
    """(late edges, late commands) of a realtime bench from `gather_status`'s map.

    A deadline miss is either: a schedule that reached the plant after its
    first edge (the plant's ``late_edges``), or a command that reached CPU2
    too late to apply (CPU2's ``late_commands``: CPU2 had seen its first edge's
    tick pass, or had reported its cycle unscheduled, and refuses it).
    """
    stats = status.get("stats", {})
    return (stats.get("plant", {}).get("counters", {}).get("late_edges", 0),
            stats.get("cpu2", {}).get("counters", {}).get("late_commands", 0))


def gather_status(bus, wait_s: float = 1.5) -> dict:
    """Live services and their latest statistics, listening for ``wait_s``."""
    stats: dict[str, dict] = {}
    last: dict[str, object] = {}
    for topic, msg in _drain(bus, wait_s):
        if topic == "stats" and isinstance(msg, dict) and isinstance(msg.get("service"), str):
            stats[msg["service"]] = msg
        elif isinstance(msg, (EventEstimates, EventCommand)):
            last[topic] = msg
    alive = sorted(bus.alive() - {"operator"})
    out = {"bench_id": bus.bench_id, "alive": alive, "stats": stats}
    est, cmd = last.get("estimates"), last.get("command")
    if isinstance(est, EventEstimates):
        out["last_event"] = {"cycle": est.cycle, "lift_mm": _mm(est.lift_m), "zeta_open_hat": est.zeta_open_hat,
                             "zeta_close_hat": est.zeta_close_hat, "valid": est.valid}
    if isinstance(cmd, EventCommand):
        out["last_command"] = {"cycle": cmd.cycle, "closed_loop": cmd.closed_loop, "ref_mm": _mm(cmd.ref_lift_m),
                               "lag_ms": cmd.lag_s * 1e3}
    return out


def carry_status(previous: dict | None, new: dict) -> dict:
    """``new`` (a `gather_status` map) with what its short window missed taken from ``previous``.

    Services publish their statistics once a second; a live status line that listens
    for half a second sees each service every other time. Without this the line's oil
    temperature and miss count flickered to "–" and 0 in between.
    """
    if previous is None:
        return new
    out = dict(new)
    out["stats"] = {**previous.get("stats", {}), **new.get("stats", {})}
    for key in ("last_event", "last_command"):
        if key not in new and key in previous:
            out[key] = previous[key]
    return out


def collect_events(bus, seconds: float, lifts: list[float] | None = None) -> list[tuple[EventEstimates,
                                                                                     EventCommand | None]]:
    """(estimates, the command for the same cycle) seen on the bus for ``seconds``, by cycle.

    With ``lifts`` (and a frame subscription), each frame's highest lift is appended to it.
    """
    from common.messages import Frame

    estimates: dict[int, EventEstimates] = {}
    commands: dict[int, EventCommand] = {}
    for _, msg in _drain(bus, seconds):
        if isinstance(msg, EventEstimates):
            estimates[msg.cycle] = msg
        elif isinstance(msg, EventCommand):
            commands[msg.cycle] = msg
        elif isinstance(msg, Frame) and lifts is not None:
            lifts.append(float(msg.lift_m.max()))
    return [(estimates[c], commands.get(c)) for c in sorted(estimates)]


def answering_service(wire_name: str) -> str:
    """The service that applies the quantity ``wire_name`` and acknowledges it (a link fault: its
    topic's publisher)."""
    link = parse_link_quantity(wire_name)
    return topics.TOPICS[link[1]].publisher if link else quantity_of(wire_name).owner


RESEND_S = 0.25
"""An unanswered request goes out again after this long, with the same sequence number: the
first copy can go out before the bench's routes to this session are in place, and each bus
delivers a request once (``common.bus``), so the bench applies it once however often it came."""


def send_request(bus, quantity: str, value: float, ramp_s: float, clear: bool, timeout_s: float = 3.0,
                 resend_s: float = RESEND_S) -> list[Ack]:
    """Publish an injection or set-point (``quantity`` a wire name, ``value`` in SI: see
    `resolve_request`), again every ``resend_s`` until answered, and return the acknowledgements
    that answer it (none if ``timeout_s`` passes first)."""
    seq = int(time.time_ns() % (1 << 62))
    deadline = time.monotonic() + timeout_s
    wanted = answering_service(quantity)
    while wanted not in bus.alive() and time.monotonic() < deadline:
        time.sleep(0.02)
    request = Injection(header=Header(seq=seq, sender="operator"), quantity=quantity,
                        value=0.0 if value is None else float(value), ramp_s=ramp_s, clear=clear)
    acks: list[Ack] = []
    while not acks and time.monotonic() < deadline:
        bus.publish("injection", request)
        resend_at = min(time.monotonic() + resend_s, deadline)
        while not acks and (left := resend_at - time.monotonic()) > 0:
            try:
                topic, msg = bus.inbox.get(timeout=min(left, 0.05))
            except queue.Empty:
                continue
            if isinstance(msg, Ack) and msg.request_seq == seq:
                acks.append(msg)
    return acks


def _mm(value_m: float) -> float | None:
    return value_m * 1e3 if math.isfinite(value_m) else None


def parse_duration_s(text: str) -> float:
    """'30s', '2m', '500ms' or a bare number of seconds → seconds (ValueError otherwise)."""
    t = text.strip().lower()
    for suffix, scale in (("ms", 1e-3), ("s", 1.0), ("m", 60.0), ("h", 3600.0)):
        if t.endswith(suffix):
            number = t[: -len(suffix)]
            break
    else:
        number, scale = t, 1.0
    try:
        value = float(number) * scale
    except ValueError:
        raise ValueError(f"{text!r} is not a duration (e.g. 30s, 2m, 500ms)") from None
    if not math.isfinite(value) or value < 0:
        raise ValueError(f"{text!r} must be a finite, non-negative duration")
    return value
