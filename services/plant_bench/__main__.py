"""``python -m services.plant_bench``: the plant service."""

from __future__ import annotations

import sys

import click

from common.bus import ZenohBus
from common.clock import MonotonicClock
from common.service_cli import load_scenario_or_exit, pin_cpus, service_options, setup_logging, stop_on_signals, zenoh_options
from services.plant_bench import shell
from services.plant_bench.core import plant_from_scenario, warm_up


@click.command()
@service_options
@click.option("--frame-ticks", type=click.IntRange(1, 2500), default=25, show_default=True,
              envvar="VALVEBENCH_FRAME_TICKS", help="40 µs ticks per published frame.")
@click.option("--wait-for", "wait_for", multiple=True, type=click.Choice(["viewer", "runner", "operator"]),
              help="Also wait for these services before the run starts (lockstep batch runs wait for the runner).")
def main(bench_id, mode, zenoh_mode, connect, listen, user, password, scenario, seed, cycles, log_level, cpus, frame_ticks, wait_for) -> None:
    """The EPVA plant: physics, sensors, crank; the bench's time master."""
    log = setup_logging(log_level, "plant")
    sc = load_scenario_or_exit(scenario, seed, cycles)
    pin_cpus(cpus)
    stop = stop_on_signals()
    warm_up()
    bus = ZenohBus.open(zenoh_options(zenoh_mode, connect, listen, user, password), bench_id, "plant")
    try:
        for topic in shell.subscriptions():
            bus.subscribe(topic)
        bus.watch_alive()
        bus.declare_alive()
        core = plant_from_scenario(sc, sc.seed)
        settings = shell.PlantShellSettings(mode=mode, frame_ticks=frame_ticks,
                                            participants=("cpu2", "cpu1", *wait_for),
                                            max_cycles=None if cycles is None else sc.cycles + 1)
        shell.run(bus, MonotonicClock(), core, settings, stop)
    except shell.ParticipantLost as exc:
        log.error("%s", exc)
        sys.exit(3)
    finally:
        bus.close()


if __name__ == "__main__":
    main()
