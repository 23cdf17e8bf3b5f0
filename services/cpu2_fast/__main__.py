"""``python -m services.cpu2_fast``: the CPU2 service."""

from __future__ import annotations

import click

from common.clock import MonotonicClock
from common.params import ActuatorParams
from common.service_cli import ServiceContext, service_options
from services.cpu2_fast import shell
from services.cpu2_fast.core import cpu2_from_scenario, warm_up


@click.command()
@service_options
def main(**options) -> None:
    """CPU2: the 40 µs loop (MRAS, delay detection, solenoid edges)."""
    with ServiceContext("cpu2", options, False, warm_up) as ctx:
        shell.run(ctx.bus, MonotonicClock(), cpu2_from_scenario(ctx.scenario, ActuatorParams().nominal()), ctx.stop)


if __name__ == "__main__":
    main()
