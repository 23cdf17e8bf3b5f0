"""``python -m services.cpu2_fast``: the CPU2 service."""

from __future__ import annotations

import click

from common.clock import MonotonicClock
from common.params import ActuatorParams
from common.service_cli import ServiceContext, service_options
from services.cpu2_fast import shell
from services.cpu2_fast.configure import cpu2_from_scenario
from services.cpu2_fast.core import warm_up


@click.command()
@service_options
@click.option("--estimator", default=None, envvar="VALVEBENCH_ESTIMATOR",
              help="The estimator of zeta, instead of the scenario's [identification] estimator: a built-in or a name "
                   "registered in the entry-point group valvebench.estimators (`valvebench estimators` lists them), "
                   "or package.module:Class (docs/estimators.md).")
def main(estimator: str | None, **options) -> None:
    """CPU2: the 40 µs loop (MRAS, delay detection, solenoid edges)."""

    def build(scenario):
        return cpu2_from_scenario(scenario.with_overrides(estimator=estimator), ActuatorParams().nominal())

    with ServiceContext("cpu2", options, bool(options["wait_for"]), warm_up, build) as ctx:
        ctx.log.info("estimator %r (%s)", ctx.core.estimator.name, ctx.core.estimator.target)
        shell.run(ctx.bus, MonotonicClock(), ctx.core, ctx.stop, wait_for=options["wait_for"])


if __name__ == "__main__":
    main()
