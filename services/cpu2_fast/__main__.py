"""``python -m services.cpu2_fast``: the CPU2 service."""

from __future__ import annotations

import click

from common.bus import ZenohBus
from common.clock import MonotonicClock
from common.params import ActuatorParams
from common.service_cli import load_scenario_or_exit, pin_cpus, service_options, setup_logging, stop_on_signals, zenoh_options
from services.cpu2_fast import shell
from services.cpu2_fast.core import cpu2_from_scenario, warm_up


@click.command()
@service_options
def main(bench_id, mode, zenoh_mode, connect, listen, user, password, scenario, seed, cycles, cpus, log_level) -> None:
    """CPU2: the 40 µs loop (MRAS, delay detection, solenoid edges)."""
    setup_logging(log_level, "cpu2")
    sc = load_scenario_or_exit(scenario, seed, cycles)
    pin_cpus(cpus)
    stop = stop_on_signals()
    warm_up()
    bus = ZenohBus.open(zenoh_options(zenoh_mode, connect, listen, user, password), bench_id, "cpu2")
    try:
        for topic in shell.subscriptions():
            bus.subscribe(topic)
        bus.declare_alive()
        shell.run(bus, MonotonicClock(), cpu2_from_scenario(sc, ActuatorParams().nominal()), stop)
    finally:
        bus.close()


if __name__ == "__main__":
    main()
