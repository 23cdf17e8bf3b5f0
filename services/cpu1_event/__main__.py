"""``python -m services.cpu1_event``: the CPU1 service."""

from __future__ import annotations

import click

from common.clock import MonotonicClock
from common.params import ActuatorParams
from common.service_cli import ServiceContext, service_options
from services.cpu1_event import shell
from services.cpu1_event.configure import cpu1_from_scenario
from services.cpu1_event.core import warm_up


@click.command()
@service_options
@click.option("--law", default=None, envvar="VALVEBENCH_LAW",
              help="The control law, instead of the scenario's [control] law: a built-in or a name registered in the "
                   "entry-point group valvebench.laws (`valvebench laws` lists them), or package.module:Class "
                   "(docs/laws.md).")
def main(law: str | None, **options) -> None:
    """CPU1: once-per-event feedforward + PI, crank-synchronised commands."""

    def build(scenario):
        return cpu1_from_scenario(scenario.with_overrides(law=law), ActuatorParams().nominal())

    with ServiceContext("cpu1", options, True, warm_up, build) as ctx:
        ctx.log.info("control law %r (%s)", ctx.core.law.name, ctx.core.law.target)
        shell.run(ctx.bus, MonotonicClock(), ctx.core, ctx.stop, also_wait_for=options["wait_for"],
                  open_the_run=ctx.mode == "lockstep")


if __name__ == "__main__":
    main()
