"""``python -m valvebench.viewer``: the viewer bridge, from the bench's topics to Rerun.

A process of its own, off the control path (docs/architecture.md): it subscribes
to every topic of one bench, declares the liveliness token ``viewer`` and feeds
every message to a `valvebench.rerun_adapter.RerunTracer` (an ``.rrd`` file, the
native viewer, or Rerun's web viewer). Nothing it does can slow or change the
control loop: a message it cannot decode is counted and dropped by the bus, a
message the tracer cannot log is counted and skipped.

``main()`` parses and connects; `run` does the work, so a test drives it with
``common.bus.LocalNetwork``. SIGINT and SIGTERM stop it normally,
so the ``.rrd`` file gets its footer.
"""

from __future__ import annotations

import logging
import queue
import threading

import click

from common.clock import MonotonicClock
from common.service_cli import pin_cpus, service_options, setup_logging, stop_on_signals, zenoh_options
from common.topics import TOPICS
from valvebench.rerun_adapter import RerunSinks, RerunTracer, Tracer, has_display

log = logging.getLogger("viewer")

SERVICE = "viewer"


def subscriptions() -> tuple[str, ...]:
    """Topics the viewer listens to: all of them (checked against common.topics by a test)."""
    return tuple(TOPICS)


def run(bus, tracer: Tracer, stop: threading.Event, clock: MonotonicClock | None = None,
        stats_period_s: float = 1.0) -> dict[str, int]:
    """Feed every message of ``bus.inbox`` to ``tracer`` until ``stop`` is set.

    What is already queued when ``stop`` is seen is still logged. Every
    ``stats_period_s`` (and once at the end) the viewer's own counters go to the
    tracer as statistics of service ``viewer``: messages per topic, payloads the
    bus rejected, messages the tracer failed on.

    Parameters
    ----------
    bus : common.bus.ZenohBus or common.bus.LocalBus
        Subscribed to `subscriptions`; its inbox holds ``(topic_name, message)``.
    tracer : Tracer
        Where the messages go.
    stop : threading.Event
        Set to return.
    clock : MonotonicClock or None
        Paces the statistics (a `MonotonicClock` when None).
    stats_period_s : float
        Wall seconds between two statistics of the viewer.

    Returns
    -------
    dict of str to int
        The final counters: ``<topic>_messages``, ``rejected``, ``trace_errors``.
    """
    clock = clock or MonotonicClock()
    counters: dict[str, int] = {"rejected": 0, "trace_errors": 0}
    next_stats_ns = clock.now_ns() + int(stats_period_s * 1e9)

    def feed(topic: str, msg: object) -> None:
        try:
            tracer.on_message(topic, msg)
        except Exception:  # noqa: BLE001 - a message the tracer cannot log must not stop the viewer
            if not counters["trace_errors"]:
                log.exception("could not log a %s message (later failures are only counted)", topic)
            counters["trace_errors"] += 1

    def handle(topic: str, msg: object) -> None:
        counters[f"{topic}_messages"] = counters.get(f"{topic}_messages", 0) + 1
        feed(topic, msg)

    def report() -> None:
        counters["rejected"] = bus.rejects.total
        feed("stats", {"service": SERVICE, "counters": dict(counters)})

    while not stop.is_set():
        try:
            handle(*bus.inbox.get(timeout=0.05))
        except queue.Empty:
            pass
        now_ns = clock.now_ns()
        if now_ns >= next_stats_ns:
            next_stats_ns = now_ns + int(stats_period_s * 1e9)
            report()
    for _ in range(bus.inbox.qsize()):
        try:
            handle(*bus.inbox.get_nowait())
        except queue.Empty:
            break
    report()
    return counters


@click.command()
@service_options
@click.option("--rrd", "rrd_path", type=click.Path(dir_okay=False, writable=True), default=None,
              envvar="VALVEBENCH_RRD", help="Write the recording to this .rrd file (every sample).")
@click.option("--spawn", is_flag=True, help="Start the native Rerun viewer (needs a display).")
@click.option("--serve-web", is_flag=True, help="Serve Rerun's web viewer and print its address.")
@click.option("--web-port", type=click.IntRange(1, 65534), default=9090, show_default=True,
              help="HTTP port of the web viewer.")
@click.option("--grpc-port", type=click.IntRange(1, 65534), default=9876, show_default=True,
              help="gRPC port the web viewer reads the recording from.")
@click.option("--live-every", "live_every_n", type=click.IntRange(min=1), default=5, show_default=True,
              help="Live viewers get every Nth 40 µs sample; the .rrd file keeps all of them.")
def main(bench_id, mode, zenoh_mode, connect, listen, scenario, log_level, rrd_path, spawn, serve_web, web_port,
         grpc_port, live_every_n, cpus=None, user=None, password=None, **_core_options) -> None:
    """Viewer bridge: log every topic of the bench to Rerun.

    With no sink option it spawns the native viewer when there is a display and
    serves the web viewer otherwise. --mode and --scenario only name the
    recording; the options that configure a core (--seed, --cycles) are accepted,
    like every service's, and unused.
    """
    setup_logging(log_level, SERVICE)
    pin_cpus(cpus)
    if spawn and not has_display():
        log.warning("no display: serving the web viewer instead of spawning the native one")
        spawn, serve_web = False, True
    if not (rrd_path or spawn or serve_web):
        spawn, serve_web = has_display(), not has_display()
    sinks = RerunSinks(rrd_path=rrd_path, spawn=spawn, serve_web=serve_web, web_port=web_port,
                       grpc_port=grpc_port, live_every_n=live_every_n)
    stop = stop_on_signals()
    tracer = RerunTracer(f"bench {bench_id} ({mode}, {scenario})", sinks)
    if tracer.web_address is not None:
        click.echo(f"Rerun web viewer: {tracer.web_address}")
    try:
        bus = _open_bus(zenoh_options(zenoh_mode, connect, listen, user, password), bench_id)
        try:
            run(bus, tracer, stop)
        finally:
            bus.close()
    finally:
        tracer.close()


def _open_bus(options, bench_id: str):
    """A Zenoh bus subscribed to every topic, with the viewer's liveliness token."""
    from common.bus import ZenohBus

    bus = ZenohBus.open(options, bench_id, SERVICE)
    for topic in subscriptions():
        bus.subscribe(topic)
    bus.declare_alive()
    return bus


if __name__ == "__main__":
    main()
