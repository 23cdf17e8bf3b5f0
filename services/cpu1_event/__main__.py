"""``python -m services.cpu1_event``: the CPU1 service."""

from __future__ import annotations

import click

from common.bus import ZenohBus
from common.clock import MonotonicClock
from common.params import ActuatorParams
from common.service_cli import load_scenario_or_exit, pin_cpus, service_options, setup_logging, stop_on_signals, zenoh_options
from services.cpu1_event import shell
from services.cpu1_event.core import cpu1_from_scenario, warm_up


@click.command()
@service_options
def main(bench_id, mode, zenoh_mode, connect, listen, user, password, scenario, seed, cycles, cpus, log_level) -> None:
    """CPU1: once-per-event feedforward + PI, crank-synchronised commands."""
    setup_logging(log_level, "cpu1")
    sc = load_scenario_or_exit(scenario, seed, cycles)
    pin_cpus(cpus)
    stop = stop_on_signals()
    warm_up()
    bus = ZenohBus.open(zenoh_options(zenoh_mode, connect, listen, user, password), bench_id, "cpu1")
    try:
        for topic in shell.subscriptions():
            bus.subscribe(topic)
        bus.watch_alive()
        bus.declare_alive()
        shell.run(bus, MonotonicClock(), cpu1_from_scenario(sc, ActuatorParams().nominal()), stop,
                  open_the_run=mode == "lockstep")
    finally:
        bus.close()


if __name__ == "__main__":
    main()
