"""CPU2 configured by a scenario: the one place the CPU2 service reads the scenario file's model
(``common.scenario``); `Cpu2Core` itself takes a plain `Cpu2Config`."""

from __future__ import annotations

from common.params import NominalModel
from common.scenario import Scenario
from services.cpu2_fast.core import Cpu2Config, Cpu2Core
from services.cpu2_fast.estimator import load_estimator


def cpu2_from_scenario(scenario: Scenario, nominal: NominalModel) -> Cpu2Core:
    """CPU2 configured for ``scenario``: its start-up engine speed, its estimator and MIT-rule gain.

    Raises `common.plugins.PluginError` for an estimator that cannot be loaded or built."""
    ident = scenario.identification
    return Cpu2Core(Cpu2Config(nominal=nominal, rpm=scenario.rpm, mras_gain=ident.mras_gain,
                               estimator=load_estimator(ident.estimator)))
