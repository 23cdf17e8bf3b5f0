"""``python -m services.cpu1_event``: the CPU1 service."""

from __future__ import annotations

import click

from common.clock import MonotonicClock
from common.params import ActuatorParams
from common.service_cli import ServiceContext, service_options
from services.cpu1_event import shell
from services.cpu1_event.core import cpu1_from_scenario, warm_up


@click.command()
@service_options
def main(**options) -> None:
    """CPU1: once-per-event feedforward + PI, crank-synchronised commands."""
    with ServiceContext("cpu1", options, True, warm_up) as ctx:
        shell.run(ctx.bus, MonotonicClock(), cpu1_from_scenario(ctx.scenario, ActuatorParams().nominal()), ctx.stop,
                  open_the_run=ctx.mode == "lockstep")


if __name__ == "__main__":
    main()
