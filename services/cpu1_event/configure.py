"""CPU1 configured by a scenario: the one place the CPU1 service reads the scenario file's model
(``common.scenario``); `Cpu1Core` itself takes a plain `Cpu1Config`."""

from __future__ import annotations

from common.params import NominalModel
from common.scenario import Scenario
from services.cpu1_event.core import Cpu1Config, Cpu1Core, Reference
from services.cpu1_event.law import load_law


def cpu1_from_scenario(scenario: Scenario, nominal: NominalModel) -> Cpu1Core:
    """CPU1 configured by ``scenario``: mode, feedforward reading, references (SI), its law.

    Raises `common.plugins.PluginError` for a law that cannot be loaded or built."""
    ctl = scenario.control
    return Cpu1Core(Cpu1Config(
        nominal=nominal,
        rpm=scenario.rpm,
        closed_loop=ctl.mode == "closed",
        feedforward=ctl.feedforward,
        identification_cycles=scenario.identification.cycles,
        identification_lag_s=scenario.identification.lag_ms * 1e-3,
        open_loop_lag_s=ctl.lag_ms * 1e-3,
        timing_control=ctl.timing_control,
        open_deg=ctl.open_deg,
        close_deg=ctl.close_deg,
        references=tuple(Reference(r.cycle, r.lift_mm * 1e-3, r.open_deg, r.close_deg) for r in scenario.references),
        law=load_law(ctl.law),
    ))
