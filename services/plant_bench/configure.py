"""The plant configured by a scenario: the one place the plant service reads the scenario file's
model (``common.scenario``); `PlantCore` itself takes a plain `PlantConfig`."""

from __future__ import annotations

from common.messages import Header, Injection
from common.params import ActuatorParams
from common.quantities import BY_FILE_KEY
from common.scenario import Scenario, speed_profile_disturbances
from services.plant_bench.core import PlantConfig, PlantCore


def plant_from_scenario(scenario: Scenario, seed: int) -> PlantCore:
    """A plant configured by ``scenario`` with its timed disturbances queued."""
    actuator = ActuatorParams()
    plant = PlantCore(PlantConfig(rpm=scenario.rpm, oil_temp_c=scenario.oil_temp_c, seed=seed, noise=scenario.noise,
                                  actuator=actuator))
    for d in (*scenario.disturbances, *speed_profile_disturbances(scenario)):
        quantity = BY_FILE_KEY[d.quantity]  # the file's name and unit → the wire's, SI
        change = Injection(header=Header(sender="scenario"), quantity=quantity.name, value=quantity.to_si(d.value),
                           ramp_s=d.ramp_s)
        plant.apply_injection(change, at_cycle=d.at_cycle, at_s=d.at_s, scripted=True)
    return plant
