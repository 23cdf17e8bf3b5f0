"""Typed parameters of the actuator, with units in the names (docs/model.md §4).

``ActuatorParams`` holds the physical design values at 40 °C oil. The plant uses
all of them as its truth; the controllers use only the nominal design values a
calibration engineer would know (mass, spring, areas, pressures) through
``NominalModel``, never the damping or the delays, which they must identify.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace

PSI_PA = 6894.757


@dataclass(frozen=True)
class Interlocks:
    """The actuator's safety limits on solenoid 1: enforced by the plant, respected by CPU1.

    Solenoid 1 may switch on only inside ``on_window_deg`` of its cycle: from 120° before
    the cycle's 0° (at high speed the valve must be commanded that early to open near 0°:
    its delay δ1 of about 3.5 ms is 147° of crank at 7000 r/min) to 360° (an intake valve
    opening later would meet the piston near compression). It is forced off after
    ``max_on_s`` or ``max_on_fraction`` of a cycle, whichever is shorter, and no event may
    switch it on before the previous event switched it off.
    """

    on_window_deg: tuple[float, float] = (-120.0, 360.0)
    max_on_s: float = 0.06
    max_on_fraction: float = 0.6

    def max_on_time_s(self, period_s: float) -> float:
        """Longest time solenoid 1 may stay on in a cycle of ``period_s``."""
        return min(self.max_on_s, self.max_on_fraction * period_s)


@dataclass(frozen=True)
class ActuatorParams:
    """EPVA truth-model parameters at 40 °C oil (docs/model.md §4.1 table)."""

    piston_mass_kg: float = 0.035
    valve_mass_kg: float = 0.045
    cap_mass_kg: float = 0.010
    spring_mass_kg: float = 0.045
    spring_rate_n_m: float = 44.5e3
    spring_preload_n: float = 250.0
    piston_radius_m: float = 24.0e-3
    rod_radius_m: float = 4.0e-3
    cap_radius_m: float = 4.5e-3
    supply_pressure_pa: float = 80.0 * PSI_PA
    oil_pressure_pa: float = 90.0 * PSI_PA
    tau_charge_s: float = 0.15e-3
    tau_exhaust_s: float = 0.15e-3
    zeta_open: float = 0.95
    zeta_dwell: float = 8.0
    zeta_close: float = 1.0
    coulomb_friction_n: float = 8.0
    polytropic_n: float = 300.0
    latch_volume_m3: float = 1.5e-6
    damper_height_m: float = 1.5e-3
    damper_area0_m2: float = 4.0e-6
    damper_area_min_m2: float = 0.4e-6
    discharge_coefficient: float = 0.62
    oil_density_kg_m3: float = 860.0
    delta1_electrical_s: float = 1.0e-3
    delta1_magnetic_s: float = 2.5e-3
    delta2_electrical_s: float = 0.5e-3
    delta2_magnetic_s: float = 0.5e-3
    delta1_off_s: float = 1.8e-3
    stroke_stop_m: float = 11.5e-3
    open_threshold_m: float = 0.1e-3
    """Lift above which the valve counts as open (docs/model.md §2, §11)."""

    @property
    def moving_mass_kg(self) -> float:
        """m = m_p + m_v + m_c + m_s/3: a third of the spring mass moves [P]."""
        return self.piston_mass_kg + self.valve_mass_kg + self.cap_mass_kg + self.spring_mass_kg / 3.0

    @property
    def piston_area_m2(self) -> float:
        """A = π (r_p² − r_o²)."""
        return math.pi * (self.piston_radius_m**2 - self.rod_radius_m**2)

    @property
    def cap_area_m2(self) -> float:
        """A_c = π r_cap²."""
        return math.pi * self.cap_radius_m**2

    def nominal(self) -> "NominalModel":
        """The design values a controller may know (no damping, no delays)."""
        return NominalModel(
            mass_kg=self.moving_mass_kg,
            spring_rate_n_m=self.spring_rate_n_m,
            spring_preload_n=self.spring_preload_n,
            piston_area_m2=self.piston_area_m2,
            cap_area_m2=self.cap_area_m2,
            supply_pressure_pa=self.supply_pressure_pa,
            oil_pressure_pa=self.oil_pressure_pa,
            damper_height_m=self.damper_height_m,
            open_threshold_m=self.open_threshold_m,
        )


@dataclass(frozen=True)
class NominalModel:
    """Control-oriented model constants shared by CPU2 and CPU1 (docs/control.md §1).

    COM: ÿ + 2ζω_n ẏ + ω_n² y = ω_n² u, y = x − x_e0, with u a pulse of height
    x_ss − x_e0 while the air force acts (eqs. 8–10).
    """

    mass_kg: float
    spring_rate_n_m: float
    spring_preload_n: float
    piston_area_m2: float
    cap_area_m2: float
    supply_pressure_pa: float
    oil_pressure_pa: float
    damper_height_m: float
    open_threshold_m: float

    @property
    def omega_n_rad_s(self) -> float:
        """ω_n = √(k/m)."""
        return math.sqrt(self.spring_rate_n_m / self.mass_kg)

    @property
    def x_e0_m(self) -> float:
        """Equilibrium without air (negative: the seat holds the valve at 0)."""
        return (self.cap_area_m2 * self.oil_pressure_pa - self.spring_preload_n) / self.spring_rate_n_m

    @property
    def x_ss_m(self) -> float:
        """Static lift with the air force on."""
        return (
            self.piston_area_m2 * self.supply_pressure_pa
            + self.cap_area_m2 * self.oil_pressure_pa
            - self.spring_preload_n
        ) / self.spring_rate_n_m


def params_with(base: ActuatorParams, **changes: float) -> ActuatorParams:
    """Return a copy of ``base`` with ``changes``; unknown names are an error."""
    names = {f.name for f in fields(ActuatorParams)}
    unknown = sorted(set(changes) - names)
    if unknown:
        raise KeyError(f"unknown actuator parameter(s): {', '.join(unknown)}")
    return replace(base, **changes)


__all__ = ["ActuatorParams", "Interlocks", "NominalModel", "PSI_PA", "params_with", "field"]
