"""``python -m valvebench.viewer``: the viewer bridge, from the bench's topics to Rerun.

A process of its own, off the control path: it subscribes to every topic of one
bench, declares the liveliness token ``viewer`` and feeds every message to a
`valvebench.rerun_adapter.RerunTracer` (an ``.rrd`` file and a live viewer).
Nothing it does can slow or change the control loop: a message it cannot decode
is counted and dropped by the bus, a message the tracer cannot log is counted and
skipped, and when the bridge itself falls behind it drops frames rather than
letting its queue grow.

The live viewer is a Rerun process the bridge starts and watches (`LiveViewer`):
Rerun's web viewer (an HTTP server and the gRPC server it reads from) or the native
viewer, both bound to loopback unless told otherwise, both the ``rerun`` of the
environment the bridge runs in. A viewer that fails to start, or exits (its window
closed), is reported in the bridge's statistics and log; the bridge and the bench go on.

The bridge publishes its own statistics on the bus once a second (``stats/viewer``,
read by ``valvebench status``): messages per topic, the live viewer's state and
address, the data rate to it and the backlog on the way.

``main()`` parses and connects; `run` does the work, so a test drives it with
``common.bus.LocalNetwork``. SIGINT and SIGTERM stop it normally, so the ``.rrd``
file gets its footer.
"""

from __future__ import annotations

import importlib.util
import ipaddress
import logging
import os
import queue
import shutil
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import click

from common.clock import MonotonicClock
from common.messages import Frame
from common.service_cli import pin_cpus, service_options, setup_logging, stop_on_signals, zenoh_options

from valvebench.rerun_adapter import (LIVE_BATCH_S, NULL_TRACER, SERVER_MEMORY_LIMIT, VIEWER_MEMORY_LIMIT, RerunSinks,
                                      RerunTracer, Tracer, has_display, web_viewer_address, recorder_process)

log = logging.getLogger("viewer")

SERVICE = "viewer"
INBOX_LIMIT = 2000
"""Messages waiting in the bridge (2 s of 1 ms frames) beyond which it drops frames until it has caught up."""
INBOX_PERIOD_S = 0.02
"""How often the bridge takes in what the bus has queued (the live viewer gets a batch a second)."""
STOP_QUIET_S = 0.25
"""On stop the bridge takes in messages until none has come for this long..."""
STOP_DRAIN_MAX_S = 3.0
"""...or this long has passed (a bench that runs on keeps its inbox full)."""
VIEWER_START_S = 20.0
"""How long a live viewer may take to listen."""


class ViewerError(RuntimeError):
    """The live viewer could not be found or started."""


def find_rerun() -> str:
    """The Rerun viewer of the environment this process runs in.

    The binary of the ``rerun-sdk`` installed with this interpreter comes first (the
    ``rerun`` script next to ``sys.executable`` only wraps it), then that script,
    then ``rerun`` on PATH: so an un-activated virtual environment still finds its own
    viewer, of the SDK's version.
    """
    suffix = ".exe" if sys.platform == "win32" else ""
    candidates = []
    spec = importlib.util.find_spec("rerun_cli")
    if spec is not None and spec.origin:
        candidates.append(Path(spec.origin).with_name(f"rerun{suffix}"))
    candidates.append(Path(sys.executable).with_name(f"rerun{suffix}"))
    for path in candidates:
        if path.is_file() and os.access(path, os.X_OK):
            return str(path)
    found = shutil.which("rerun")
    if found:
        return found
    raise ViewerError(f"no Rerun viewer next to {sys.executable} nor on PATH (pip install rerun-sdk==0.41.0)")


def _connect_host(bind: str) -> str:
    """Where this machine reaches a server bound to ``bind``."""
    try:
        address = ipaddress.ip_address(bind)
    except ValueError:
        return bind
    if address.is_unspecified:
        return "::1" if address.version == 6 else "127.0.0.1"
    return bind


class LiveViewer:
    """A Rerun viewer process the bridge streams to, started and watched by it.

    Parameters
    ----------
    kind : str
        ``"web"``: Rerun's web viewer (an HTTP server on ``web_port`` and a gRPC server
        on ``grpc_port`` it reads from, keeping ``server_memory_limit`` of history for a
        browser that connects later, newest first); ``"native"``: the native viewer,
        listening on ``grpc_port``, dropping its oldest data beyond ``memory_limit``.
    bind : str
        Address both servers listen on (``127.0.0.1``: this machine only).
    log_path : path-like or None
        The viewer's own output (appended); None: the bridge's output.
    """

    def __init__(self, kind: str, bind: str = "127.0.0.1", web_port: int = 9090, grpc_port: int = 9876,
                 log_path: str | os.PathLike[str] | None = None, memory_limit: str = VIEWER_MEMORY_LIMIT,
                 server_memory_limit: str = SERVER_MEMORY_LIMIT) -> None:
        if kind not in ("web", "native"):
            raise ValueError(f"kind must be web or native, got {kind!r}")
        self.kind = kind
        self.bind = bind
        self.web_port = web_port
        self.grpc_port = grpc_port
        self.log_path = log_path
        self.memory_limit = memory_limit
        self.server_memory_limit = server_memory_limit
        self.process: subprocess.Popen | None = None
        host = _connect_host(bind)
        self.url = f"rerun+http://{'[' + host + ']' if ':' in host else host}:{grpc_port}/proxy"
        """The gRPC address the bridge streams to."""
        self.address = web_viewer_address(bind, web_port, grpc_port) if kind == "web" else None
        """The address that shows the live bench in a browser (web viewer only)."""

    def command(self, executable: str) -> list[str]:
        """The viewer's command line."""
        args = [executable, "--bind", self.bind, "--port", str(self.grpc_port),
                "--server-memory-limit", self.server_memory_limit]
        if self.kind == "web":
            return args + ["--serve-web", "--web-viewer-port", str(self.web_port), "--newest-first"]
        return args + ["--memory-limit", self.memory_limit, "--expect-data-soon"]

    def start(self, timeout_s: float = VIEWER_START_S) -> None:
        """Start the viewer and wait until it listens; ViewerError if it cannot."""
        from common.processes import die_with_parent

        args = self.command(find_rerun())
        out = open(self.log_path, "ab") if self.log_path else None
        try:
            self.process = subprocess.Popen(args, stdin=subprocess.DEVNULL, stdout=out,
                                            stderr=subprocess.STDOUT if out else None,
                                            env=dict(os.environ, RERUN_APP_ONLY="true"), preexec_fn=die_with_parent())
        except OSError as exc:
            raise ViewerError(f"could not start {args[0]}: {exc}") from exc
        finally:
            if out is not None:
                out.close()
        ports = [self.grpc_port] + ([self.web_port] if self.kind == "web" else [])
        deadline = time.monotonic() + timeout_s
        while not all(_listening(_connect_host(self.bind), p) for p in ports):
            code = self.process.poll()
            if code is not None:
                raise ViewerError(f"the {self.kind} viewer exited at start-up (code {code}; "
                                  f"ports {', '.join(map(str, ports))} in use?)" + self._log_hint())
            if time.monotonic() > deadline:
                self.stop()
                raise ViewerError(f"the {self.kind} viewer did not listen on {', '.join(map(str, ports))} "
                                  f"within {timeout_s:.0f} s" + self._log_hint())
            time.sleep(0.05)

    def _log_hint(self) -> str:
        return f"; see {self.log_path}" if self.log_path else ""

    def exit_code(self) -> int | None:
        """The viewer's exit code once it has exited (closed, killed, crashed); None while it runs."""
        return None if self.process is None else self.process.poll()

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop the viewer (SIGTERM, then SIGKILL)."""
        if self.process is None or self.process.poll() is not None:
            return
        self.process.terminate()
        try:
            self.process.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()


def _listening(host: str, port: int) -> bool:
    try:
        with socket.create_connection((host, port), timeout=0.5):
            return True
    except OSError:
        return False


def run(bus, tracer: Tracer, stop: threading.Event, clock: MonotonicClock | None = None,
        stats_period_s: float = 1.0, live: LiveViewer | None = None,
        viewer_state: str = "none", message_log: Tracer = NULL_TRACER) -> dict[str, int]:
    """Feed every message of ``bus.inbox`` to ``tracer`` until ``stop`` is set.

    What is queued when ``stop`` is seen, and what comes until the bus has been quiet for
    `STOP_QUIET_S` (at most `STOP_DRAIN_MAX_S`), is still logged. Every
    ``stats_period_s`` (and once at the end) the bridge's statistics go to the
    tracer and onto the bus as service ``viewer``: messages per topic, payloads the
    bus rejected, messages the tracer failed on, frames dropped to catch up, and
    (values) the live viewer's state and address, the data rate to it and the backlog.

    Parameters
    ----------
    bus : common.bus.ZenohBus or common.bus.LocalBus
        Subscribed to every topic (``common.topics.NODES``); its inbox holds ``(topic_name, message)``.
    tracer : Tracer
        Where the messages go.
    stop : threading.Event
        Set to return.
    clock : MonotonicClock or None
        Paces the statistics (a `MonotonicClock` when None).
    stats_period_s : float
        Wall seconds between two statistics of the bridge.
    live : LiveViewer or None
        The live viewer to watch: once it exits the tracer stops feeding it, and the
        statistics say so; the bridge goes on.
    viewer_state : str
        The live viewer's state to report at first (``web``, ``native``, ``failed: …``, ``none``).
    message_log : Tracer
        The message log (``valvebench.message_log.McapTracer``): it gets every message the bus
        delivered, frames the bridge drops to catch up included (``log_errors`` counts failures).

    Returns
    -------
    dict of str to int
        The final counters: ``<topic>_messages``, ``rejected``, ``trace_errors``, ``frames_dropped``.
    """
    clock = clock or MonotonicClock()
    counters: dict[str, int] = {"rejected": 0, "trace_errors": 0, "frames_dropped": 0, "log_errors": 0}
    values: dict[str, object] = {"live_viewer": viewer_state}
    if live is not None and live.address:
        values["web_address"] = live.address
    started_ns = clock.now_ns()
    next_stats_ns = started_ns + int(stats_period_s * 1e9)
    last = {"ns": started_ns, "messages": 0, "bytes": 0}
    newest_tick = [0]
    catching_up = [False]
    live_stats = getattr(tracer, "live_stats", dict)

    def feed(topic: str, msg: object) -> None:
        try:
            tracer.on_message(topic, msg)
        except Exception:  # noqa: BLE001 - a message the tracer cannot log must not stop the viewer
            if not counters["trace_errors"]:
                log.exception("could not log a %s message (later failures are only counted)", topic)
            counters["trace_errors"] += 1

    def handle(topic: str, msg: object) -> None:
        if topic == "stats" and isinstance(msg, dict) and msg.get("service") == SERVICE:
            return  # the bridge's own, published below and already traced
        counters[f"{topic}_messages"] = counters.get(f"{topic}_messages", 0) + 1
        try:
            message_log.on_message(topic, msg)
        except Exception:  # noqa: BLE001 - the log may fail, the viewer goes on
            if not counters["log_errors"]:
                log.exception("could not write a %s message to the message log (later failures are only counted)",
                              topic)
            counters["log_errors"] += 1
        if isinstance(msg, Frame):
            newest_tick[0] = max(newest_tick[0], msg.tick0 + msg.n_ticks)
            backlog = bus.inbox.qsize()
            if backlog > INBOX_LIMIT or (catching_up[0] and backlog > INBOX_LIMIT // 2):
                catching_up[0] = True
                counters["frames_dropped"] += 1
                return
            catching_up[0] = False
        feed(topic, msg)

    def watch_live() -> None:
        if live is None or values["live_viewer"] not in ("web", "native"):
            return
        code = live.exit_code()
        if code is not None:
            values["live_viewer"] = f"exited (code {code})"
            log.warning("the %s viewer exited (code %s); the bridge and the bench go on%s", live.kind, code,
                        ", recording to the file" if getattr(tracer, "sinks", None) and tracer.sinks.rrd_path else "")
            drop = getattr(tracer, "drop_live", None)
            if drop is not None:
                drop()

    def report() -> None:
        counters["rejected"] = bus.rejects.total
        now_ns = clock.now_ns()
        sent = live_stats()
        dt = max((now_ns - last["ns"]) * 1e-9, 1e-9)
        if sent:
            values["live_msgs_s"] = round((sent["live_messages"] - last["messages"]) / dt, 1)
            values["live_kB_s"] = round((sent["live_bytes"] - last["bytes"]) / dt / 1e3, 1)
            values["live_queue_s"] = round(sent["live_queue_s"], 3)
            values["live_queue_items"] = sent["live_queue_items"]
            values["live_batch_s"] = round(sent["live_batch_s"], 6)
            counters["live_dropped_frames"] = sent["live_dropped_frames"]
            counters["live_dropped_other"] = sent["live_dropped_other"]
            last.update(messages=sent["live_messages"], bytes=sent["live_bytes"])
        last["ns"] = now_ns
        values["inbox_backlog"] = bus.inbox.qsize()
        values["sim_s"] = round(newest_tick[0] * 40e-6, 3)
        rrd = getattr(getattr(tracer, "sinks", None), "rrd_path", None)
        if rrd is not None and os.path.exists(rrd):
            values["rrd_MB"] = round(os.path.getsize(rrd) / 1e6, 1)
        snapshot = {"service": SERVICE, "counters": dict(counters), "values": dict(values)}
        feed("stats", snapshot)
        try:
            bus.publish_map("stats", snapshot)
        except Exception:  # noqa: BLE001 - statistics may be lost, the bridge goes on
            log.debug("could not publish the bridge's statistics", exc_info=True)

    while not stop.is_set():
        # what has queued since the last look, then a wait: one wake-up a period, where a wait for each
        # message (1000 frames a second) cost the bridge a context switch and a GIL hand-over each
        for _ in range(bus.inbox.qsize()):
            try:
                handle(*bus.inbox.get_nowait())
            except queue.Empty:
                break
        stop.wait(INBOX_PERIOD_S)
        now_ns = clock.now_ns()
        if now_ns >= next_stats_ns:
            next_stats_ns = now_ns + int(stats_period_s * 1e9)
            watch_live()
            report()
    # what is queued, and what the bus still delivers until it has been quiet a moment (the services
    # stop first: their last messages may still be on the way), within a bound against a bench that runs on
    give_up = time.monotonic() + STOP_DRAIN_MAX_S
    while time.monotonic() < give_up:
        try:
            handle(*bus.inbox.get(timeout=STOP_QUIET_S))
        except queue.Empty:
            break
    watch_live()
    report()
    return counters


@click.command()
@service_options
@click.option("--rrd", "rrd_path", type=click.Path(dir_okay=False, writable=True), default=None,
              envvar="VALVEBENCH_RRD", help="Write the recording to this .rrd file (frames as 2 ms min/max "
                                            "envelopes, about 0.27 MB a second; see --rrd-full-rate).")
@click.option("--rrd-full-rate", is_flag=True,
              help="The .rrd file keeps every 40 µs sample (about 3 MB per second, 11 GB an hour).")
@click.option("--log", "log_path", type=click.Path(dir_okay=False), default=None, envvar="VALVEBENCH_LOG",
              help="Also write every message of the bench to this MCAP file, for `valvebench replay` (docs/replay.md).")
@click.option("--law", default=None, help="With --log: CPU1's control law, where the bench runs another than the "
                                         "scenario's (`up --law`), so that the log describes the run as it was.")
@click.option("--estimator", default=None, help="With --log: CPU2's estimator, where the bench runs another than the "
                                               "scenario's (`up --estimator`).")
@click.option("--spawn", is_flag=True, help="Start the native Rerun viewer (needs a display; else the web viewer).")
@click.option("--serve-web", is_flag=True, help="Serve Rerun's web viewer and print the address that shows the bench.")
@click.option("--bind", default="127.0.0.1", show_default=True, envvar="VALVEBENCH_VIEWER_BIND",
              help="Address the viewer's servers listen on (0.0.0.0: every interface, as in a container).")
@click.option("--web-port", type=click.IntRange(1, 65534), default=9090, show_default=True,
              help="HTTP port of the web viewer.")
@click.option("--grpc-port", type=click.IntRange(1, 65534), default=9876, show_default=True,
              help="gRPC port the viewer reads the live stream from.")
@click.option("--batch", "batch_s", type=click.FloatRange(0.01, 5.0), default=LIVE_BATCH_S, show_default=True,
              help="Simulated seconds of data sent to the viewer at once.")
@click.option("--server-memory-limit", default=SERVER_MEMORY_LIMIT, show_default=True,
              help="History the web viewer's server keeps for a browser that connects later.")
@click.option("--memory-limit", default=VIEWER_MEMORY_LIMIT, show_default=True,
              help="Memory limit of the native viewer (it drops its oldest data beyond it).")
def main(bench_id, mode, zenoh_mode, connect, listen, scenario, log_level, rrd_path, rrd_full_rate, log_path, law,
         estimator, spawn, serve_web, bind, web_port, grpc_port, batch_s, server_memory_limit, memory_limit,
         cpus=None, user=None, password=None, **core_options) -> None:
    """Viewer bridge: log every topic of the bench to Rerun.

    With no sink option it starts the native viewer when there is a display and
    serves the web viewer otherwise. A viewer that fails or is closed is reported;
    the bridge goes on (recording to --rrd, if given). --mode and --scenario
    name the recording; with --log they (and --seed, --cycles, --law,
    --estimator) are written into the message log as the run's description, for
    the replay.
    """
    setup_logging(log_level, SERVICE)
    pin_cpus(cpus)
    recorder_process()
    message_log = NULL_TRACER if log_path is None else _open_message_log(
        log_path, bench_id, mode, scenario, {**core_options, "law": law, "estimator": estimator})
    if spawn and not has_display():
        log.warning("no display: serving the web viewer instead of starting the native one")
        spawn, serve_web = False, True
    if not (rrd_path or spawn or serve_web):
        spawn, serve_web = has_display(), not has_display()
    stop = stop_on_signals()
    live, state = None, "none"
    if spawn or serve_web:
        live = LiveViewer("web" if serve_web else "native", bind, web_port, grpc_port, memory_limit=memory_limit,
                          server_memory_limit=server_memory_limit)
        try:
            live.start()
            state = live.kind
        except ViewerError as exc:
            log.error("%s; the bridge goes on without a live viewer", exc)
            live, state = None, f"failed: {exc}"
    if live is not None and live.address:
        click.echo(f"Rerun web viewer: {live.address}")
    name = f"bench {bench_id} ({mode}, {scenario})"
    if rrd_path or live is not None:
        tracer = RerunTracer(name, RerunSinks(rrd_path=rrd_path, rrd_full_rate=rrd_full_rate,
                                              live_url=live.url if live else None, bench_stats=True), batch_s=batch_s)
    else:
        tracer = NULL_TRACER
    try:
        bus = _open_bus(zenoh_options(zenoh_mode, connect, listen, user, password), bench_id)
        try:
            run(bus, tracer, stop, live=live, viewer_state=state, message_log=message_log)
        finally:
            bus.close()
    finally:
        message_log.close()
        try:
            tracer.close()
        except OSError as exc:  # a full disk: the file keeps what was written before
            log.error("--rrd %s was written only in part: %s", rrd_path, exc)
        if live is not None:
            live.stop()


def _open_message_log(path: str, bench_id: str, mode: str, scenario: str, core_options: dict) -> Tracer:
    """The message log of the bench, described by the scenario its services run; exit 2 if it cannot be."""
    from common.scenario import ScenarioError, load_scenario
    from valvebench.message_log import McapTracer

    try:
        sc = load_scenario(scenario).with_overrides(seed=core_options.get("seed"), cycles=core_options.get("cycles"),
                                                    law=core_options.get("law"),
                                                    estimator=core_options.get("estimator"))
    except (ScenarioError, FileNotFoundError) as exc:
        log.error("--log: the scenario %s cannot be read (%s)", scenario, exc)
        sys.exit(2)
    try:
        return McapTracer(path, {"scenario": sc.to_dict(), "scenario_name": sc.name, "seed": str(sc.seed),
                                 "cycles": str(sc.cycles),
                                 "options": {"transport": "zenoh", "mode": mode, "bench_id": bench_id}})
    except OSError as exc:
        log.error("--log %s: cannot write there (%s)", path, exc.strerror or exc)
        sys.exit(2)


def _open_bus(options, bench_id: str):
    """A Zenoh bus subscribed to every topic, with the viewer's liveliness token."""
    from common.bus import ZenohBus

    bus = ZenohBus.open(options, bench_id, SERVICE)
    bus.join_as_node()
    return bus


if __name__ == "__main__":
    main()
