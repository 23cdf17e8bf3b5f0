"""Command-line options and start-up shared by the three service programs.

``python -m services.plant_bench`` (and cpu2_fast, cpu1_event) all take the
same bench and Zenoh options, open the bus the same way and stop on SIGINT or
SIGTERM at every stage: during start-up (loading the kernels, waiting for the
router) a signal ends the process at once, once running it stops the loop
cleanly. ``main()`` parses and connects; ``run(bus, clock, core, …)`` in each
shell does the work, so a test can drive a shell with an in-memory bus and a simulated clock.
"""

from __future__ import annotations

import gc
import logging
import os
import signal
import time
from collections.abc import Callable

import click

from common.topics import CONTROL_PATH, SERVICES
from common.zenoh_conf import CONNECT_TIMEOUT_S, MODES, ZenohOptions

MODES_OF_TIME = ("lockstep", "realtime")
BENCH_TOOLS = tuple(n for n in SERVICES if n not in CONTROL_PATH)
"""Participants other than the control path, which a service may be told to wait for."""


def service_options(func: Callable) -> Callable:
    """Decorate a click command with the shared bench and Zenoh options."""
    options = [
        click.option("--bench-id", default="bench", show_default=True, envvar="VALVEBENCH_BENCH_ID",
                     help="Bench name: keys live under valvebench/<bench-id>/."),
        click.option("--mode", type=click.Choice(MODES_OF_TIME), default="realtime", show_default=True,
                     envvar="VALVEBENCH_MODE", help="Time model."),
        click.option("--zenoh-mode", type=click.Choice(MODES), default="peer", show_default=True,
                     envvar="VALVEBENCH_ZENOH_MODE"),
        click.option("--connect", multiple=True, envvar="VALVEBENCH_CONNECT",
                     help="Zenoh endpoint to connect to (repeatable), e.g. tcp/router:7447."),
        click.option("--listen", multiple=True, envvar="VALVEBENCH_LISTEN", help="Zenoh endpoint to listen on."),
        click.option("--connect-timeout", "connect_timeout_s", type=click.FloatRange(min=0.1, max=86400.0),
                     default=CONNECT_TIMEOUT_S, show_default=True, envvar="VALVEBENCH_CONNECT_TIMEOUT_S",
                     help="Client mode: give up (exit 3) if the router does not answer within this many seconds."),
        click.option("--user", default=None, envvar="VALVEBENCH_USER",
                     help="Authenticate to a secured router as this user (the service's name)."),
        click.option("--password", default=None, envvar="VALVEBENCH_PASSWORD", help="Password for --user."),
        click.option("--scenario", default="paper-steps-1200", show_default=True, envvar="VALVEBENCH_SCENARIO",
                     help="Scenario name or TOML file that configures the core."),
        click.option("--seed", type=click.IntRange(min=0), default=None, help="Override the scenario's seed."),
        click.option("--cycles", type=click.IntRange(min=1), default=None,
                     help="Stop after this many cycles (lockstep runs)."),
        click.option("--cpus", default=None, envvar="VALVEBENCH_CPUS",
                     help="Pin the process to these CPUs (e.g. 1 or 0,1): realtime benches put all three services "
                          "on one core, so that a host stall of it stops the plant with the controllers."),
        click.option("--rt-priority", type=click.IntRange(1, 99), default=None, envvar="VALVEBENCH_RT_PRIORITY",
                     help="Run under SCHED_FIFO at this priority (needs CAP_SYS_NICE; without it the service "
                          "warns and runs normally). Realtime benches give CPU1 > CPU2 > plant."),
        click.option("--cpu-latency-us", type=click.IntRange(0, 10_000), default=None,
                     envvar="VALVEBENCH_CPU_LATENCY_US",
                     help="While the service runs, ask the kernel to keep CPU wake-up latency under this many µs "
                          "(PM QoS, /dev/cpu_dma_latency; 0: idle cores poll instead of halting, which on a VM "
                          "keeps the hypervisor from parking them). Needs write access to the device; without "
                          "it the service warns and runs normally."),
        click.option("--wait-for", "wait_for", multiple=True, type=click.Choice(BENCH_TOOLS),
                     help="Also wait for these participants before taking part in the run (lockstep batch runs "
                          "wait for their runner: nothing the runner must log is published before it listens)."),
        click.option("--log-level", type=click.Choice(["DEBUG", "INFO", "WARNING", "ERROR"]), default="INFO",
                     show_default=True),
    ]
    for option in reversed(options):
        func = option(func)
    return func


def zenoh_options(zenoh_mode: str, connect: tuple[str, ...], listen: tuple[str, ...], user: str | None = None,
                  password: str | None = None, connect_timeout_s: float = CONNECT_TIMEOUT_S) -> ZenohOptions:
    """Split comma-separated endpoints (from the environment) and build the options."""

    def split(values: tuple[str, ...]) -> tuple[str, ...]:
        return tuple(e.strip() for v in values for e in v.replace(" ", ",").split(",") if e.strip())

    try:
        return ZenohOptions(mode=zenoh_mode, connect=split(connect), listen=split(listen), user=user,
                            password=password, connect_timeout_s=connect_timeout_s)
    except ValueError as exc:
        raise click.BadParameter(str(exc)) from exc


class StopRequested(BaseException):
    """SIGINT or SIGTERM during start-up (a BaseException: no ``except Exception`` swallows it)."""


def exit_on_signals() -> None:
    """Until `stop_on_signals`: SIGINT or SIGTERM raise `StopRequested`, wherever start-up is.

    Start-up has nothing to clean up, and its waits (loading the kernels, a client
    waiting for its router) would otherwise only notice a stop request once done.
    """

    def handler(signum, frame) -> None:  # noqa: ARG001
        # raised once: a burst of signals (see `StopFlag`) must not interrupt the way out
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        raise StopRequested(signal.Signals(signum).name)

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)


class StopFlag:
    """A stop request that a signal handler may set: a plain attribute, no lock taken.

    A handler calling ``threading.Event.set`` deadlocks when it interrupts the main
    thread while that thread holds the event's lock, and it does: a child asked for
    PR_SET_PDEATHSIG gets the signal once per thread of a dying multi-threaded parent
    (the kernel re-parents it to each remaining thread in turn), so a killed runner
    sends a burst of SIGTERMs and the second interrupted the first's ``Event.set``.
    Same ``is_set``/``set``/``wait`` as an Event, so tests may pass either to a loop.
    """

    POLL_S = 0.05

    def __init__(self) -> None:
        self._requested = False

    def set(self) -> None:
        self._requested = True

    def is_set(self) -> bool:
        return self._requested

    def wait(self, timeout: float | None = None) -> bool:
        end = None if timeout is None else time.monotonic() + timeout
        while not self._requested and (end is None or time.monotonic() < end):
            time.sleep(self.POLL_S)
        return self._requested


def stop_on_signals() -> StopFlag:
    """A flag set by SIGINT or SIGTERM, for the running service's loop to stop on
    (Python skips atexit on SIGTERM otherwise). Any number of signals, in any burst: the
    first is enough and the rest are ignored, so that none ends the orderly way out
    (Python restores the default action, death, for its own handlers as it exits)."""
    stop = StopFlag()

    def handler(signum, frame) -> None:  # noqa: ARG001
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    return stop


def pin_cpus(cpus: str | None) -> None:
    """Restrict this process to ``cpus`` ('1', '0,1'); bad lists are a usage error."""
    if not cpus:
        return
    try:
        wanted = {int(c) for c in cpus.split(",") if c.strip()}
        os.sched_setaffinity(0, wanted)
    except (ValueError, OSError) as exc:
        raise click.BadParameter(f"--cpus {cpus!r}: {exc}") from exc


def set_realtime_priority(priority: int | None, log: logging.Logger) -> bool:
    """Put this process under SCHED_FIFO at ``priority`` before any thread starts (they inherit it).

    Returns False, with a warning, where the system refuses (no CAP_SYS_NICE): the
    service then runs under the normal scheduler.
    """
    if priority is None:
        return False
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (PermissionError, OSError) as exc:
        log.warning("running without real-time priority (SCHED_FIFO %d refused: %s)", priority, exc)
        return False
    return True


CPU_LATENCY_DEVICE = "/dev/cpu_dma_latency"


def request_cpu_latency(latency_us: int | None, log: logging.Logger, device: str = CPU_LATENCY_DEVICE) -> int | None:
    """Hold a PM QoS request for CPU wake-up latency of at most ``latency_us``; the open descriptor.

    The kernel keeps the request while the descriptor is open (it lapses when the
    process exits, however it exits) and honours the smallest of all requests. With
    0, an idle core polls rather than halts: on a virtual machine a halted vCPU must be
    woken by the host, which here took up to ~10 ms a few times a minute, one core at a
    time (docs/architecture.md). None, with a warning, where the device is not writable.
    """
    if latency_us is None:
        return None
    import struct

    try:
        fd = os.open(device, os.O_WRONLY)
    except OSError as exc:
        log.warning("running without a CPU latency request (%s: %s)", device, exc.strerror or exc)
        return None
    try:
        os.write(fd, struct.pack("=i", latency_us))
    except OSError as exc:
        os.close(fd)
        log.warning("running without a CPU latency request (%s refused %d µs: %s)", device, latency_us, exc)
        return None
    return fd


def dump_stacks_on_sigusr1() -> None:
    """``kill -USR1 PID`` writes the Python stack of every thread of this process to its stderr
    (a service's log): how to see where a process that does not answer is waiting."""
    import faulthandler

    try:
        faulthandler.register(signal.SIGUSR1, all_threads=True)
    except (AttributeError, ValueError, RuntimeError, OSError):  # no SIGUSR1 here, or stderr has no file
        pass


def setup_logging(level: str, service: str) -> logging.Logger:
    dump_stacks_on_sigusr1()
    logging.basicConfig(level=getattr(logging, level), format=f"%(asctime)s {service} %(levelname)s %(message)s")
    return logging.getLogger(service)


def load_scenario_or_exit(name: str, seed: int | None, cycles: int | None):
    """The scenario, or exit 2 with its error."""
    from common.scenario import ScenarioError, load_scenario

    try:
        return load_scenario(name).with_overrides(seed=seed, cycles=cycles)
    except (ScenarioError, FileNotFoundError) as exc:
        raise click.UsageError(str(exc)) from exc


class ServiceContext:
    """What a service program has once its options are parsed: scenario, bus, stop event."""

    def __init__(self, service: str, options: dict, watch_alive: bool, warm_up: Callable[[], None],
                 build: Callable[[object], object] | None = None) -> None:
        """``build(scenario)``, if given, makes the service's core (``self.core``) before anything
        connects; a plug-in it cannot load (`common.plugins.PluginError`) exits 2 with its message."""
        from common.bus import ZenohBus, ZenohOpenError
        from common.plugins import PluginError

        self.log = setup_logging(options["log_level"], service)
        exit_on_signals()
        self.mode = options["mode"]
        try:
            self.scenario = load_scenario_or_exit(options["scenario"], options["seed"], options["cycles"])
            self.core = build(self.scenario) if build is not None else None
            zenoh_opts = zenoh_options(options["zenoh_mode"], options["connect"], options["listen"], options["user"],
                                       options["password"], options["connect_timeout_s"])
            pin_cpus(options["cpus"])
            warm_up()  # compile or load the numeric kernels before the loop must keep up
            # after the warm-up (it is not real-time work), before Zenoh's threads start (they inherit it)
            self.realtime_priority = set_realtime_priority(options["rt_priority"], self.log)
            self.cpu_latency_fd = request_cpu_latency(options["cpu_latency_us"], self.log)
            where = [f"connecting to {', '.join(zenoh_opts.connect)}"] if zenoh_opts.connect else []
            where += [f"listening on {', '.join(zenoh_opts.listen)}"] if zenoh_opts.listen else []
            self.log.info("%s session: %s", zenoh_opts.mode, "; ".join(where) or "no endpoints")
            self.bus = ZenohBus.open(zenoh_opts, options["bench_id"], service)
            self.stop = stop_on_signals()
        except StopRequested as exc:
            self.log.info("stopped during start-up (%s)", exc)
            raise SystemExit(0) from None
        except ZenohOpenError as exc:
            self.log.error("%s", exc)
            raise SystemExit(3 if exc.unreachable else 2) from None
        except PluginError as exc:
            self.log.error("%s", exc)
            raise SystemExit(2) from None
        self.bus.faults.lockstep = self.mode == "lockstep"
        self.bus.scheduling = {
            "cpus": sorted(os.sched_getaffinity(0)),
            "rt_priority": options["rt_priority"] if self.realtime_priority else None,
            "cpu_latency_us": options["cpu_latency_us"] if self.cpu_latency_fd is not None else None,
        }
        if watch_alive:
            self.bus.watch_alive()
        # what was built up to here lives as long as the service: keep the cyclic garbage
        # collector from walking it again (a full collection costs milliseconds)
        gc.collect()
        gc.freeze()
        # the shell's run() subscribes and then declares liveliness (bus.join)

    def __enter__(self) -> "ServiceContext":
        return self

    def __exit__(self, *exc) -> None:
        self.bus.close()
        if self.cpu_latency_fd is not None:
            os.close(self.cpu_latency_fd)  # the request lapses with it
