"""Batch runs over Zenoh: the three services as processes, the runner listening.

The runner starts plant, CPU2 and CPU1 as child processes on loopback with
explicit endpoints (or joins a router), collects commands, estimates and
ground truth from the bus into the same per-cycle log as the in-process
transport, and stops the children when the last cycle is reported. On
loopback each service listens on a TCP port (for the operator, the viewer and
the runner) and on a Unix socket in a directory of the bench's own; the
services link to one another through the sockets (a quarter less latency per
hop than loopback TCP here). A child
that dies ends the run with ``BenchFailure`` and what was collected so far.
"""

from __future__ import annotations

import itertools
import os
import queue
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field

from common.messages import EventCommand, EventEstimates, GroundTruth, SolenoidSchedule
from common.scenario import Scenario
from common.processes import die_with_parent
from common.topics import CONTROL_PATH, NODES, TOPICS
from common.zenoh_conf import CONNECT_TIMEOUT_S, ZenohOptions, loopback_endpoint
from valvebench.service_processes import ServiceProcess
from valvebench.runner import CHECKPOINT_EVERY_S, Checkpoints, CycleLog, RunResult, merge_columns

_RUN_NUMBER = itertools.count()
BENCH_CPU_LATENCY_US = 0
"""Benches ask for zero CPU wake-up latency (PM QoS, where permitted): idle cores poll instead
of halting, while the bench runs. On this project's VM a halted vCPU is sometimes woken ~10 ms
late by the host (realtime, 5 minutes at 5000 r/min, all on one core: letting cores halt,
estimate latency p99 0.98 ms and 3.5 s slipped; polling, 0.45-0.71 ms and ~1 s;
docs/architecture.md). A lockstep cycle hands the work from process to process four times, each
a wake-up: polling took a cycle from 2.1 to 1.8 ms (docs/speed.md)."""
QUIET_S = 30.0
"""A run with no new estimates, command, truth or schedule for this long has stalled."""
FINISHED_QUIET_S = 3.0
"""After a service finished, what is still in flight arrives within this long."""


class BenchFailure(RuntimeError):
    """A service died, could not be reached, or the bench stalled.

    ``log`` holds what the failing group collected; ``columns`` and ``sim_s`` what the
    whole run did up to its last reported cycle (earlier groups included, by `run_zenoh`).
    """

    def __init__(self, message: str, log: CycleLog) -> None:
        super().__init__(message)
        self.log = log
        self.columns = log.columns(max(log.estimates, default=-1) + 1)
        self.sim_s = log.sim_s()

    @property
    def cycles_done(self) -> int:
        return len(self.columns["cycle"])


def free_ports(n: int, contiguous: bool = False) -> list[int]:
    """``n`` TCP ports free on loopback now (``contiguous``: ``n`` consecutive ones, for ``--port-base``).

    Drawn below the kernel's ephemeral range: a port the kernel hands out as an outgoing
    connection's local port (the many Zenoh links of a test run) cannot take one of them between
    this check and the bind of the process it is for. Not a simulation draw: no seed."""
    import random

    low, high = _listen_port_range()
    draw = random.SystemRandom()
    for _ in range(1000):
        if contiguous:
            start = draw.randrange(low, high - n)
            ports = list(range(start, start + n))
        else:
            ports = draw.sample(range(low, high), n)
        if not ports_in_use(ports):
            return ports
    raise OSError(f"no {n} free TCP ports on loopback in {low}-{high}")


def _listen_port_range() -> tuple[int, int]:
    """Ports to listen on: below the ephemeral range (Linux: /proc/sys/net/ipv4/ip_local_port_range)."""
    try:
        with open("/proc/sys/net/ipv4/ip_local_port_range") as kernel:
            ephemeral_low = int(kernel.read().split()[0])
    except (OSError, ValueError, IndexError):
        ephemeral_low = 32768
    return (10000, ephemeral_low) if ephemeral_low > 12000 else (ephemeral_low // 2, ephemeral_low)


def ports_in_use(ports: list[int]) -> list[int]:
    """Those of ``ports`` something already listens on (on loopback)."""
    taken = []
    for port in ports:
        probe = socket.socket()
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # a closed connection's TIME_WAIT is no owner
        try:
            probe.bind(("127.0.0.1", port))
        except OSError:
            taken.append(port)
        finally:
            probe.close()
    return taken


LOGS_LOCK = "up.lock"
"""In a bench's log folder while `valvebench up` runs: who holds it (a lock, gone with the process)."""


class LogsInUse(RuntimeError):
    """The log folder belongs to a bench that is running."""


def claim_log_dir(log_dir: str, holder: str):
    """Make ``log_dir`` this bench's: the open lock file, to keep while the bench runs.

    The lock (``flock``) goes with the process however it ends, ``kill -9`` included;
    children do not inherit it. ``LogsInUse`` names the holder if another process has
    it; nothing in the folder is touched then.
    """
    import fcntl

    os.makedirs(log_dir, exist_ok=True)
    lock = open(os.path.join(log_dir, LOGS_LOCK), "a+", encoding="utf-8")
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        lock.seek(0)
        held_by = lock.read().strip() or "another process"
        lock.close()
        raise LogsInUse(f"{log_dir} is in use: it holds the logs of a running bench ({held_by})") from None
    lock.seek(0)
    lock.truncate()
    lock.write(f"{holder}, pid {os.getpid()}\n")
    lock.flush()
    return lock


@dataclass
class Bench:
    """Child processes of one bench and how to reach them."""

    processes: dict[str, subprocess.Popen | ServiceProcess] = field(default_factory=dict)
    """Realtime services are programs of their own; lockstep ones forks of a warm fork server."""
    endpoints: tuple[str, ...] = ()
    socket_dir: str | None = None
    """Where the services' Unix sockets live (peer-to-peer benches); removed by `stop`."""
    control_cpus: frozenset[int] = frozenset()
    """Cores the services are pinned to (realtime); the bench's other processes keep off them."""

    def stop(self, timeout_s: float = 10.0) -> None:
        """SIGTERM every child, then SIGKILL what is left after ``timeout_s`` (each stage).

        The control path goes first and the bench's tools (the viewer bridge) after it has
        exited: the bridge then hears the last frames and estimates the services sent, and a
        message log ends on a whole cycle rather than with estimates of frames it never got."""
        control = [p for name, p in self.processes.items() if name in CONTROL_PATH]
        tools = [p for name, p in self.processes.items() if name not in CONTROL_PATH]
        for stage in (control, tools):
            for p in stage:
                if p.poll() is None:
                    p.send_signal(signal.SIGTERM)
            deadline = time.monotonic() + timeout_s
            for p in stage:
                try:
                    p.wait(timeout=max(deadline - time.monotonic(), 0.1))
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
        if self.socket_dir is not None:
            shutil.rmtree(self.socket_dir, ignore_errors=True)

    def dead(self) -> list[str]:
        """Services that exited (for any reason)."""
        return [name for name, p in self.processes.items() if p.poll() is not None]

    def failed(self) -> list[str]:
        """Services that exited with an error (a plant that finished its cycles exits 0)."""
        return [name for name, p in self.processes.items() if p.poll() not in (None, 0)]

    def restart(self, name: str) -> None:
        """Start service ``name`` again with the arguments it had (fault tests)."""
        old = self.processes[name]
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        if isinstance(old, ServiceProcess):
            self.processes[name] = ServiceProcess(old.args, env)
            return
        self.processes[name] = subprocess.Popen(old.args, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT,
                                                env=env, preexec_fn=die_with_parent())


SOCKET_DIR_PREFIX = "valvebench-"


def sweep_socket_dirs(root: str | None = None) -> list[str]:
    """Remove the socket directories of benches whose starting process is gone (killed -9).

    A directory is named ``valvebench-<pid>-…`` after the process that started
    the bench; `Bench.stop` removes it, this sweeps what a killed one left.
    Returns the directories removed.
    """
    root = root or tempfile.gettempdir()
    removed = []
    for name in os.listdir(root):
        owner = re.fullmatch(rf"{SOCKET_DIR_PREFIX}(\d+)-.+", name)
        if owner and not os.path.exists(f"/proc/{owner[1]}"):
            shutil.rmtree(os.path.join(root, name), ignore_errors=True)
            removed.append(name)
    return removed


def realtime_cores(placement: str, allowed: set[int]) -> dict[str, int]:
    """The core of each service under ``placement``, chosen among the ``allowed`` cores.

    Picked from the process's own affinity, not the machine's core count, so that a bench
    started under ``taskset`` or in a container's cpuset pins only to cores it may use.
    Empty (nothing pinned) with fewer than two cores.
    """
    if len(allowed) < 2:
        return {}
    ordered = sorted(allowed)
    return {name: ordered[NODES[name].cores[placement]] for name in CONTROL_PATH}


def start_bench(scenario_arg: list[str], bench_id: str, mode: str, frame_ticks: int | None,
                router: str | None = None, log_dir: str | None = None,
                extra: dict[str, list[str]] | None = None, ports: list[int] | None = None,
                credentials: dict[str, str] | None = None, poll_idle: bool = True,
                placement: str = "shared", connect_timeout_s: float = CONNECT_TIMEOUT_S) -> Bench:
    """Spawn plant, CPU2 and CPU1; peer-to-peer on loopback, or as clients of ``router``
    (each gives up, exit 3, if the router does not answer within ``connect_timeout_s``).

    Realtime benches are pinned and run under SCHED_FIFO; every bench (``poll_idle``) keeps
    idle cores polling, each where the system permits it. Lockstep services are forked from
    a warm fork server (`valvebench.service_processes`), realtime ones are programs of their own.
    ``frame_ticks`` None leaves the frame size to the plant (the scenario's ``frame_ticks``, else frames
    of `common.timebase.FRAME_CRANK_DEG`).
    """
    bench = Bench()
    if router is None:
        listens = [loopback_endpoint(p) for p in (ports or free_ports(len(CONTROL_PATH)))]
        sweep_socket_dirs()
        bench.socket_dir = tempfile.mkdtemp(prefix=f"{SOCKET_DIR_PREFIX}{os.getpid()}-")
        sockets = [f"unixsock-stream/{bench.socket_dir}/{name}.sock" for name in CONTROL_PATH]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    cores = realtime_cores(placement, os.sched_getaffinity(0)) if mode == "realtime" else {}
    bench.control_cpus = frozenset(cores.values())
    for i, name in enumerate(CONTROL_PATH):
        args = [sys.executable, "-m", NODES[name].module, "--bench-id", bench_id, "--mode", mode, *scenario_arg]
        if router is None:
            args += ["--listen", listens[i], "--listen", sockets[i]]
            for ep in sockets[:i]:
                args += ["--connect", ep]
        else:
            args += ["--zenoh-mode", "client", "--connect", router, "--connect-timeout", f"{connect_timeout_s:g}"]
        if name == "plant" and frame_ticks is not None:
            args += ["--frame-ticks", str(frame_ticks)]
        if mode == "realtime":
            if name in cores:
                args += ["--cpus", str(cores[name])]
            args += ["--rt-priority", str(NODES[name].rt_priority)]
        if poll_idle:
            args += ["--cpu-latency-us", str(BENCH_CPU_LATENCY_US)]
        args += (extra or {}).get(name, [])
        if credentials is not None:
            env_name = dict(env, VALVEBENCH_USER=name, VALVEBENCH_PASSWORD=credentials[name])
        else:
            env_name = env
        log_path = os.path.join(log_dir, f"{name}.log") if log_dir else None
        if mode == "lockstep":  # forked from the warm fork server: no second of start-up per service
            bench.processes[name] = ServiceProcess(args, env_name, log_path)
            continue
        out = open(log_path, "w") if log_path else subprocess.DEVNULL
        bench.processes[name] = subprocess.Popen(args, stdout=out, stderr=subprocess.STDOUT, env=env_name,
                                                 preexec_fn=die_with_parent())
    bench.endpoints = tuple(listens) if router is None else (router,)
    return bench


def start_viewer(bench: Bench, bench_id: str, sink_args: list[str], log_dir: str | None = None) -> None:
    """Add the Rerun viewer bridge to ``bench``, connected to its services (off the control path)."""
    args = [sys.executable, "-m", NODES["viewer"].module, "--bench-id", bench_id, *sink_args]
    elsewhere = set(os.sched_getaffinity(0)) - bench.control_cpus
    if bench.control_cpus and elsewhere:
        args += ["--cpus", ",".join(str(c) for c in sorted(elsewhere))]
    for ep in bench.endpoints:
        args += ["--connect", ep]
    out = open(os.path.join(log_dir, "viewer.log"), "w") if log_dir else subprocess.DEVNULL
    # a process group of its own: a Ctrl-C at the terminal signals the whole foreground group at once, and the
    # bridge must outlive the services' last messages (`Bench.stop` stops it after them)
    bench.processes["viewer"] = subprocess.Popen(args, stdout=out, stderr=subprocess.STDOUT,
                                                 env=dict(os.environ, PYTHONUNBUFFERED="1"),
                                                 preexec_fn=die_with_parent(), process_group=0)


LOGGED_TOPICS = tuple(topic.name for topic in TOPICS.values() if topic.publisher in CONTROL_PATH)
"""What a batch run's message log holds (`valvebench.message_log`): the topics the three services
publish, every message the in-process runner hands its tracer (frame, truth, schedule, estimates,
command); over Zenoh the runner's own topics and the plant's frames."""


def join_as_listener(bus, bench: Bench | None = None, timeout_s: float = 60.0, also: tuple[str, ...] = ()) -> None:
    """Subscribe to the runner's topics (and the topics ``also``), and declare liveliness only once every
    service is reachable.

    A peer session's links come up in the background after ``open()``. The token is
    declared once the three services' tokens were seen (their links are up); each service
    is told to wait for it (``--wait-for runner``) before it publishes anything the runner
    logs, and on each link Zenoh delivers this session's subscriptions before its token,
    so a service that sees the token has them. (A fixed 0.3 s for the subscriptions to
    propagate was a sixth of a lockstep run.)
    """
    bus.watch_alive()
    for topic in dict.fromkeys((*NODES["runner"].subscribes, *also)):
        bus.subscribe(topic)
    deadline = time.monotonic() + timeout_s
    while not set(CONTROL_PATH) <= bus.alive():
        if bench is not None and bench.failed():
            raise BenchFailure(f"service(s) {', '.join(bench.failed())} exited at start-up", CycleLog())
        if time.monotonic() > deadline:
            raise BenchFailure(f"services not up after {timeout_s:.0f} s: {sorted(bus.alive())}", CycleLog())
        time.sleep(0.02)
    bus.declare_alive()


def collect(bus, log: CycleLog, n_cycles: int, bench: Bench, on_cycle=None, tracer=None) -> None:
    """Fill ``log`` from the bus until cycle ``n_cycles − 1`` is reported with its truth.

    ``tracer``, if given, gets the messages of `LOGGED_TOPICS` in the order they came, as far as they
    belong to the run: the cycles' own (not the next cycle's command or schedule, in flight as the
    run ends) and the frames up to the one the last truth came with (the plant sends a frame, then the
    truths it completed, in one stream): what the same run in process hands its tracer.
    """
    last_news = time.monotonic()
    last = n_cycles - 1
    while True:
        try:
            topic, msg = bus.inbox.get(timeout=0.2)
        except queue.Empty:
            topic, msg = None, None
        if tracer is not None and topic in LOGGED_TOPICS and (
                msg.cycle < n_cycles if topic != "frame" else last not in log.truths):
            tracer.on_message(topic, msg)
        if isinstance(msg, (EventEstimates, EventCommand, GroundTruth, SolenoidSchedule)):
            last_news = time.monotonic()  # the run moved on (other messages, such as liveliness, do not say so)
        else:  # nothing came, or nothing of the run: has it stalled?
            failed = bench.failed()
            if failed:
                raise BenchFailure(f"service(s) {', '.join(failed)} exited during the run", log)
            quiet = time.monotonic() - last_news
            if bench.dead() and quiet > FINISHED_QUIET_S:
                raise BenchFailure(f"service(s) {', '.join(bench.dead())} finished but the run is incomplete", log)
            if quiet > QUIET_S:
                raise BenchFailure(f"no estimates, command, truth or schedule for {QUIET_S:.0f} s: the bench stalled",
                                   log)
        if isinstance(msg, EventEstimates):
            log.estimates[msg.cycle] = msg
            if on_cycle is not None:
                on_cycle(msg.cycle + 1)
        elif isinstance(msg, EventCommand):
            log.commands[msg.cycle] = msg
        elif isinstance(msg, GroundTruth):
            log.truths[msg.cycle] = msg
        elif isinstance(msg, SolenoidSchedule):
            log.schedules[msg.cycle] = msg
        if last in log.estimates and last in log.truths and all(c in log.commands for c in range(n_cycles)):
            return


def run_group(scenario: Scenario, scenario_arg: list[str], group: int, frame_ticks: int, bench_id: str,
              router: str | None, log_dir: str | None, on_cycle=None,
              credentials: dict[str, str] | None = None, log: CycleLog | None = None,
              connect_timeout_s: float = CONNECT_TIMEOUT_S, tracer=None) -> CycleLog:
    """One seeded group of ``scenario`` over Zenoh in lockstep; returns the log of the run's own cycles
    (`CycleLog.upto`).

    ``on_cycle(done)`` as cycles are reported; ``log``, if given, is filled. A router
    that does not answer within ``connect_timeout_s`` is a `BenchFailure`. ``tracer`` (a message log),
    if given, gets the group's start (``begin_run``, as in process) and every message of `LOGGED_TOPICS`.
    """
    from common.bus import ZenohBus, ZenohOpenError

    seed_args = ["--seed", str(scenario.seed + group), "--cycles", str(scenario.cycles)]
    # every service waits for this runner (`join_as_listener`), so that nothing is sent before it listens; CPU1 loads
    # the scenario's law, which an override (`valvebench run --law`) may have changed; CPU2 its estimator
    own = {"cpu1": ["--law", scenario.control.law], "cpu2": ["--estimator", scenario.identification.estimator]}
    bench = start_bench(scenario_arg + seed_args, bench_id, "lockstep", frame_ticks, router, log_dir,
                        credentials=credentials,
                        extra={name: ["--wait-for", "runner", *own.get(name, [])] for name in CONTROL_PATH},
                        connect_timeout_s=connect_timeout_s)
    log = log if log is not None else CycleLog(group=group)
    try:
        opts = ZenohOptions(mode="client" if router else "peer", connect=bench.endpoints,
                            user="runner" if credentials else None, password=(credentials or {}).get("runner"),
                            connect_timeout_s=connect_timeout_s)
        try:
            bus = ZenohBus.open(opts, bench_id, "runner")
        except ZenohOpenError as exc:
            hint = " (is a Zenoh router, e.g. `valvebench router`, listening there?)" if exc.unreachable else ""
            raise BenchFailure(f"{'the router: ' if router else ''}{exc}{hint}", log) from None
        try:
            join_as_listener(bus, bench, also=LOGGED_TOPICS if tracer is not None else ())
            if tracer is not None:
                tracer.begin_run(f"group {group}, seed {scenario.seed + group}")
            collect(bus, log, scenario.cycles, bench, on_cycle, tracer)
        finally:
            bus.close()
    finally:
        bench.stop()
    return log.upto(scenario.cycles)


def run_zenoh(scenario: Scenario, scenario_arg: list[str], frame_ticks: int = 25, bench_id: str | None = None,
              router: str | None = None, log_dir: str | None = None, on_cycle=None,
              credentials: dict[str, str] | None = None, checkpoint=None, checkpoint_every_s: float = CHECKPOINT_EVERY_S,
              connect_timeout_s: float = CONNECT_TIMEOUT_S, tracer=None) -> RunResult:
    """Run every group of ``scenario`` over Zenoh in lockstep (a fresh bench per group).

    ``checkpoint(columns, sim_s)`` every ``checkpoint_every_s`` wall seconds, as in process
    (`valvebench.runner.run_inproc`): a runner killed midway leaves a report. ``tracer`` (a message
    log, `valvebench.message_log.McapTracer`) gets what an in-process run's gets; the caller closes it.
    """
    groups = scenario.statistics.groups if scenario.statistics is not None else 1
    total = groups * scenario.cycles
    bench_id = bench_id or f"run{os.getpid()}n{next(_RUN_NUMBER)}"
    done = Checkpoints(checkpoint, checkpoint_every_s)
    counts = [0, 0, 0]  # deadline misses, interlock trips, refused commands
    t0 = time.perf_counter()
    for g in range(groups):
        log = CycleLog(group=g)

        def progress(n_done: int, g: int = g, log: CycleLog = log) -> None:
            if on_cycle is not None:
                on_cycle(g * scenario.cycles + n_done, total)
            done.cycle_done(log, n_done, scenario.cycles)

        try:
            ran = run_group(scenario, scenario_arg, g, frame_ticks, bench_id if groups == 1 else f"{bench_id}-g{g}",
                            router, log_dir, progress, credentials, log, connect_timeout_s, tracer)
        except BenchFailure as exc:  # what the run did: the groups before and this one's reported cycles
            exc.columns = merge_columns([*done.columns, exc.columns])
            exc.sim_s += done.sim_s
            raise
        done.group_done(ran.columns(scenario.cycles), ran.sim_s())
        counts = [total + n for total, n in zip(counts, ran.counts())]
    wall = time.perf_counter() - t0
    return RunResult(merge_columns(done.columns), done.sim_s, wall, *counts)


__all__ = ["LOGGED_TOPICS", "BenchFailure", "Bench", "LogsInUse", "claim_log_dir", "collect", "die_with_parent", "free_ports",
           "join_as_listener", "ports_in_use", "run_group", "run_zenoh", "start_bench"]
