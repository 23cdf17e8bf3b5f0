"""Every quantity an operator or a scenario can change, written once.

One row per quantity: its name on the wire (SI, unit in the name), what it is, the unit
people read and write (scenario files, the CLI, status, the viewer), the SI scale, the
bounds, the service that applies it, the scenario key and the CLI names. The scenario
loader, the codec, the CLI, the operator, the services and the viewer all read this
table; messages carry SI values (an injection of 90 °C oil is ``oil_temp_c = 90``, of
480 kPa supply ``supply_pressure_pa = 480000``).

A `Bounds` is a closed interval, or half-open at the top (crank angles live in [0, 720));
`Bounds.check` raises the one error message every caller shows.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from types import MappingProxyType


@dataclass(frozen=True)
class Bounds:
    """``low <= value <= high`` (``value < high`` when ``high_open``)."""

    low: float
    high: float
    high_open: bool = False

    def contains(self, value: float) -> bool:
        """Whether ``value`` is finite and within the bounds."""
        if not math.isfinite(value) or value < self.low:
            return False
        return value < self.high if self.high_open else value <= self.high

    def text(self) -> str:
        """The interval, e.g. ``[0, 720)``."""
        return f"[{self.low:g}, {self.high:g}{')' if self.high_open else ']'}"

    def check(self, name: str, value: float | None) -> float:
        """Return ``value``, or raise ``ValueError`` naming ``name`` and the bounds."""
        if value is None:
            raise ValueError(f"{name} needs a value in {self.text()}")
        if not self.contains(value):
            raise ValueError(f"{name} = {value:g} is outside {self.text()}")
        return value

    def scaled(self, factor: float) -> Bounds:
        """The same interval in another unit: ``factor`` × each end."""
        return Bounds(self.low * factor, self.high * factor, self.high_open)


@dataclass(frozen=True)
class Quantity:
    """One quantity an operator or a scenario may change.

    Attributes
    ----------
    name : str
        Name on the wire (``Injection.quantity``), SI, with its unit in the name.
    label : str
        What it is, in words.
    unit : str
        The unit people read and write: scenario files, the CLI, status, the viewer.
    scale : float
        SI value = ``scale`` × the value in ``unit``.
    bounds : Bounds
        Allowed target values, in ``unit``.
    owner : str
        The service that applies it: ``plant``, ``cpu1``, or ``publisher`` (a link fault
        is applied by whichever service publishes its topic).
    file_key : str or None
        Its name in scenario files (``[[disturbance]] quantity``, ``[[reference]]`` keys),
        with the file's unit in the name; None where a scenario cannot script it.
    aliases : tuple of str
        Names the CLI takes (``valvebench inject oil-temp``, ``valvebench set lift``).
    """

    name: str
    label: str
    unit: str
    scale: float
    bounds: Bounds
    owner: str
    file_key: str | None
    aliases: tuple[str, ...] = ()

    def to_si(self, value: float) -> float:
        """``value`` in ``unit`` → SI."""
        return value * self.scale if self.scale != 1.0 else value

    def from_si(self, value_si: float) -> float:
        """SI → ``unit``."""
        return value_si / self.scale if self.scale != 1.0 else value_si

    @property
    def si_bounds(self) -> Bounds:
        """``bounds`` in SI."""
        return self.bounds.scaled(self.scale) if self.scale != 1.0 else self.bounds

    def shown(self, value_si: float) -> str:
        """A value in SI as people read it: ``90 °C``, ``480 kPa``."""
        return f"{self.from_si(value_si):g} {self.unit}".rstrip()

    def check_si(self, value_si: float) -> float:
        """Return ``value_si``, or raise ``ValueError`` saying, in ``unit``, that it is out of bounds."""
        if not self.si_bounds.contains(value_si):
            raise ValueError(f"{self.name} = {self.shown(value_si)} is outside {self.bounds.text()} {self.unit}".rstrip())
        return value_si


ANGLE_DEG = Bounds(0.0, 720.0, high_open=True)
"""A crank angle within the four-stroke cycle."""

LIFT_MM = Bounds(0.5, 11.5)
"""A lift reference; 11.5 mm is the stroke stop."""

LAG_CONTROL_MS = Bounds(2.5, 8.0)
"""The solenoid lag Δt_s CPU1 commands: the lift PI's anti-windup limits, and the fixed
lags a scenario may ask for."""

LAG_COMMAND_MS = Bounds(0.5, 12.0)
"""Lags CPU2 turns into solenoid edges: wider than CPU1's range, narrower than a valve
event (the open-loop sweep covers it too)."""

QUANTITIES: MappingProxyType[str, Quantity] = MappingProxyType({q.name: q for q in (
    Quantity("oil_temp_c", "oil temperature", "°C", 1.0, Bounds(-30.0, 150.0), "plant", "oil_temp_c",
             ("oil-temp",)),
    Quantity("supply_pressure_pa", "air supply pressure (gauge)", "kPa", 1e3, Bounds(100.0, 900.0), "plant",
             "supply_pressure_kpa", ("supply-pressure",)),
    Quantity("oil_pressure_pa", "oil pressure of the latch and damper (gauge)", "kPa", 1e3, Bounds(100.0, 1000.0),
             "plant", "oil_pressure_kpa", ("oil-pressure",)),
    Quantity("rpm", "engine speed", "r/min", 1.0, Bounds(500.0, 7000.0), "plant", "rpm", ("engine-speed", "rpm")),
    Quantity("delay1_offset_s", "fault: added to solenoid 1's delay δ1", "ms", 1e-3, Bounds(-2.0, 2.0), "plant",
             "delay1_offset_ms", ("delay1",)),
    Quantity("delay2_offset_s", "fault: added to solenoid 2's delay δ2", "ms", 1e-3, Bounds(-2.0, 2.0), "plant",
             "delay2_offset_ms", ("delay2",)),
    Quantity("lift_sensor_offset_m", "fault: offset of the lift sensor", "mm", 1e-3, Bounds(-2.0, 2.0), "plant",
             "lift_sensor_offset_mm", ("lift-sensor-offset",)),
    Quantity("lift_sensor_dropout", "fault: the lift sensor reads 0 (at 0.5 and above)", "", 1.0,
             Bounds(0.0, 1.0), "plant", "lift_sensor_dropout", ("lift-sensor-dropout",)),
    Quantity("lift_m", "lift reference", "mm", 1e-3, LIFT_MM, "cpu1", "lift_mm", ("lift",)),
    Quantity("open_deg", "valve-opening reference", "deg", 1.0, ANGLE_DEG, "cpu1", "open_deg", ("open",)),
    Quantity("close_deg", "valve-closing reference", "deg", 1.0, ANGLE_DEG, "cpu1", "close_deg", ("close",)),
    Quantity("link_delay_s", "link fault: added delay on a topic", "ms", 1e-3, Bounds(0.0, 100.0), "publisher",
             None, ("link-delay",)),
    Quantity("link_jitter_s", "link fault: random extra delay on a topic (order kept)", "ms", 1e-3,
             Bounds(0.0, 100.0), "publisher", None, ("link-jitter",)),
    Quantity("link_drop", "link fault: share of a topic's messages lost", "", 1.0, Bounds(0.0, 1.0), "publisher",
             None, ("link-drop",)),
)})
"""Every quantity, by wire name."""

PLANT_QUANTITIES = tuple(name for name, q in QUANTITIES.items() if q.owner == "plant")
"""Plant inputs and faults: what a scenario's ``[[disturbance]]`` and ``valvebench inject`` change."""

DISTURBANCE_BOUNDS: MappingProxyType[str, tuple[float, float]] = MappingProxyType(
    {QUANTITIES[name].file_key: (QUANTITIES[name].bounds.low, QUANTITIES[name].bounds.high)
     for name in PLANT_QUANTITIES}
)
"""Injectable plant quantities (by scenario-file name) and the closed bounds of their target values."""

SETPOINTS = tuple(name for name, q in QUANTITIES.items() if q.owner == "cpu1")
"""References CPU1 takes from the operator (``valvebench set``)."""

LINK_FAULTS = tuple(name for name, q in QUANTITIES.items() if q.owner == "publisher")
"""Link faults; on the wire ``<name>:<topic>``, applied by the topic's publisher."""

BY_FILE_KEY: MappingProxyType[str, Quantity] = MappingProxyType(
    {q.file_key: q for q in QUANTITIES.values() if q.file_key is not None})
"""Quantities by their scenario-file name."""

BY_ALIAS: MappingProxyType[str, Quantity] = MappingProxyType(
    {alias: q for q in QUANTITIES.values() for alias in (*q.aliases, q.name, *((q.file_key,) if q.file_key else ()))})
"""Quantities by every name the CLI takes (aliases, wire names, file keys)."""


def quantity_of(name: str) -> Quantity:
    """The quantity a wire name stands for (a link fault's ``link_…:<topic>`` by its kind; the
    topic is checked where link faults are applied, ``common.link_faults``); ValueError if none."""
    kind = name.partition(":")[0] if name.startswith("link_") else name
    if kind not in QUANTITIES:
        raise ValueError(f"unknown quantity {name!r}; known: {', '.join(QUANTITIES)}")
    return QUANTITIES[kind]


def shown(name: str, value_si: float) -> str:
    """A value of the quantity named ``name`` (a wire name), in SI, as people read it
    (``90 °C``); as it is, for a name that is no quantity."""
    try:
        return quantity_of(name).shown(value_si)
    except ValueError:
        return f"{value_si:g}"
