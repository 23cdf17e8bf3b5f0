"""``python -m services.plant_bench``: the plant service."""

from __future__ import annotations

import sys

import click

from common.clock import MonotonicClock
from common.service_cli import ServiceContext, service_options
from common.timebase import frame_rule
from common.topics import CONTROLLERS
from services.plant_bench import shell
from services.plant_bench.configure import plant_from_scenario
from services.plant_bench.core import warm_up


@click.command()
@service_options
@click.option("--frame-ticks", type=click.IntRange(1, 2500), default=None, envvar="VALVEBENCH_FRAME_TICKS",
              help=f"40 µs ticks per published frame [default: the scenario's frame_ticks, else {frame_rule()}].")
def main(frame_ticks: int | None, **options) -> None:
    """The EPVA plant: physics, sensors, crank; the bench's time master."""
    with ServiceContext("plant", options, True, warm_up) as ctx:
        sc = ctx.scenario
        settings = shell.PlantShellSettings(mode=ctx.mode, frame_ticks=frame_ticks or sc.frame_ticks,
                                            participants=(*CONTROLLERS, *options["wait_for"]),
                                            max_cycles=None if options["cycles"] is None else sc.cycles + 1)
        try:
            shell.run(ctx.bus, MonotonicClock(), plant_from_scenario(sc, sc.seed), settings, ctx.stop)
        except shell.ParticipantLost as exc:
            ctx.log.error("%s", exc)
            sys.exit(3)


if __name__ == "__main__":
    main()
