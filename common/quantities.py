"""Bounds of the quantities an operator may set, written once for the scenario loader,
the CLI, the operator and CPU1.

A `Bounds` is a closed interval, or half-open at the top (crank angles live in
[0, 720)); `check` raises the one error message every caller shows.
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


ANGLE_DEG = Bounds(0.0, 720.0, high_open=True)
"""A crank angle within the four-stroke cycle."""

LIFT_MM = Bounds(0.5, 11.5)
"""A lift reference; 11.5 mm is the stroke stop."""

SETPOINTS: MappingProxyType[str, Bounds] = MappingProxyType(
    {"lift_mm": LIFT_MM, "open_deg": ANGLE_DEG, "close_deg": ANGLE_DEG}
)
"""References CPU1 takes from the operator (``valvebench set``), by injection quantity."""
