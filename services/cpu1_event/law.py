"""The plug-in interface of CPU1's control law (docs/laws.md).

CPU1 makes one decision per valve event: when event k's estimates arrive it commands
event k + 1. The decision is split in two:

- the **core** (`services.cpu1_event.core.Cpu1Core`) owns what every law shares: the
  references and operator set-points, the mode logic (identification, open loop, when
  the loop closes), degraded mode (it hands the law the last converged ζ̂ while CPU2
  re-identifies), the limits the interlocks impose, the output grid (it rounds every
  command: angles to 1/3°, the lag to 40 µs), the messages, and the checks below;
- the **law** turns the references, the estimates and the measurements into the
  three timing commands: solenoid-1 on angle, lag, solenoid-1 off angle. It keeps its
  own state (integrators, filters) between events.

A law is a class built once per run with a `LawSetup`; the core calls
``observe(estimates)`` (optional) with every event's estimates, in open loop too, and
``command(event)`` with a `LawEvent` for every closed-loop event, which returns a
`LawCommand`. A law that raises, or returns anything but a `LawCommand` of finite
values within the event's limits, costs only that event: the core counts it
(``law_error`` on the command, ``law_errors`` in the report) and sends a safe command
instead (the last good one again if it still fits the limits, else the open-loop one).

Laws are named by ``[control] law`` in a scenario or ``--law`` on the command line:
a built-in (`BUILTIN_LAWS`), an entry point of the group ``valvebench.laws``, or
``package.module:Class`` (``common.plugins``).
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

from common.messages import EventCommand, EventEstimates
from common.params import NominalModel
from common.plugins import LoadedPlugin, load_checked, target_or_none
from common.quantities import LAG_COMMAND_MS
from common.timebase import quantise_deg, quantise_s_to_tick

ENTRY_POINT_GROUP = "valvebench.laws"
"""The entry-point group a package registers its laws in (``name = "package.module:Class"``)."""

BUILTIN_LAWS = {
    "paper": "services.cpu1_event.paper:PaperLaw",
    "paper-raw": "services.cpu1_event.paper:PaperRawLaw",
    "paper-kf": "services.cpu1_event.paper:PaperKfLaw",
}
"""The laws the bench ships, by name; ``paper`` is the default."""

DEFAULT_LAW = "paper"


@dataclass(frozen=True)
class LawSetup:
    """What a law is built with, once per run (SI units, angles in crank degrees)."""

    nominal: NominalModel
    """The actuator's nominal model (design values: areas, spring, pressures, ω_n, x_e0)."""
    feedforward: str
    """The scenario's ``[control] feedforward`` reading of the paper's lift feedforward
    ("first" or "exact"); a law that has no use for it ignores it."""
    sol1_on_deg: float
    """Open loop's solenoid-1 on angle (10°): where the valve's timing was while ζ̂ was identified."""
    sol1_duty_deg: float
    """Open loop's solenoid-1 on duration in degrees (180°)."""


@dataclass(frozen=True)
class LawEvent:
    """One closed-loop decision's input: event k's estimates, the references for k + 1, the limits."""

    cycle: int
    """The engine cycle being commanded (k + 1)."""
    estimates: EventEstimates
    """Event k as CPU2 reported it, raw (``valid`` False: nothing of it was measured)."""
    zeta_open: float
    zeta_close: float
    """ζ̂_o, ζ̂_c to use: CPU2's, or in degraded mode the last converged pair."""
    degraded: bool
    """CPU2 is re-identifying: the ζ̂ above are held, not CPU2's current ones."""
    lift_ref_m: float
    """The lift reference for cycle k + 1."""
    open_ref_deg: float | None
    close_ref_deg: float | None
    """The valve opening and closing angle references (None: no timing control, keep the
    angle where open loop had it: `LawSetup.sol1_on_deg`, `LawSetup.sol1_duty_deg`)."""
    last: EventCommand | None
    """The last command CPU1 sent (for event k; its ``ref_lift_m`` is event k's reference
    when its ``closed_loop`` is set), None before any."""
    deg_per_s: float
    """Crank speed expected at the next event, degrees per second."""
    sol1_on_range_deg: tuple[float, float]
    """Solenoid-1 on angles the interlock allows (its switch-on window less one output step)."""
    max_on_deg: float
    """Longest solenoid-1 on time CPU1 may command, in degrees (11/12 of the interlock's, at
    the slower of the last and the next speed)."""


@dataclass(frozen=True)
class LawCommand:
    """A law's decision for one event. The three timing fields are required; the rest is
    for the record (cycles.csv, the viewer): NaN where the law has no such part."""

    sol1_on_deg: float
    lag_s: float
    sol1_off_deg: float
    timing_saturated: bool = False
    """A timing loop was held at a limit: its reference is out of reach."""
    lift_error_m: float = math.nan
    lag_ff_s: float = math.nan
    lag_p_s: float = math.nan
    lag_i_s: float = math.nan


class Law:
    """A base class for laws (optional: any class with the same methods will do)."""

    def __init__(self, setup: LawSetup) -> None:
        self.setup = setup

    def observe(self, estimates: EventEstimates) -> None:
        """Every event's estimates, in open loop too, before `command` (nothing by default)."""

    def command(self, event: LawEvent) -> LawCommand:
        """The command for ``event.cycle``."""
        raise NotImplementedError


class LoadedLaw(LoadedPlugin):
    """A law class found and checked (`common.plugins.LoadedPlugin`)."""

    kind = "law"


def load_law(name: str) -> LoadedLaw:
    """The law ``name`` names, its interface checked; raises `PluginError` with what is wrong."""
    cls, target = load_checked(name, ENTRY_POINT_GROUP, BUILTIN_LAWS, "law", Law,
                               (("command", True), ("observe", False)), "...", "a control law", "docs/laws.md")
    return LoadedLaw(name, target, cls)


def law_target(name: str) -> str | None:
    """The ``package.module:Class`` the law ``name`` names, found without importing it; None
    where it names nothing (here, now: an entry point of a package not installed)."""
    return target_or_none(name, ENTRY_POINT_GROUP, BUILTIN_LAWS, "law")


def command_problem(cmd: object, event: LawEvent) -> str | None:
    """Why a law's output cannot be sent for ``event``, or None.

    It must be a `LawCommand` of real numbers (NaN allowed in the diagnostics only), and its
    timing, rounded to the output grid as the core will send it, within the interlock's
    switch-on window, CPU2's lag range, and the on-time limit: a law that clamps to
    ``max_on_deg`` and rounds passes.
    """
    if not isinstance(cmd, LawCommand):
        return f"returned {type(cmd).__name__}, not a LawCommand"
    on, lag, off = cmd.sol1_on_deg, cmd.lag_s, cmd.sol1_off_deg
    if not (_finite(on) and _finite(lag) and _finite(off)):
        return f"returned a timing that is not a finite number (on {on!r}°, lag {lag!r} s, off {off!r}°)"
    if not (_real(cmd.lift_error_m) and _real(cmd.lag_ff_s) and _real(cmd.lag_p_s) and _real(cmd.lag_i_s)):
        diagnostics = {name: getattr(cmd, name) for name in ("lift_error_m", "lag_ff_s", "lag_p_s", "lag_i_s")}
        return f"returned diagnostics that are not numbers (NaN where there is none): {diagnostics!r}"
    on, lag, off = quantise_deg(on), quantise_s_to_tick(lag), quantise_deg(off)
    lo, hi = event.sol1_on_range_deg
    lo, hi = quantise_deg(lo), quantise_deg(hi)
    if not lo <= on <= hi:
        return f"solenoid-1 on angle {on:g}° outside the interlock's window [{lo:g}, {hi:g}]°"
    if not LAG_COMMAND_MS.contains(lag * 1e3):
        return f"lag {lag * 1e3:g} ms outside {LAG_COMMAND_MS.text()} ms"
    if not on < off <= quantise_deg(on + event.max_on_deg):
        return (f"solenoid-1 off angle {off:g}° not after its on angle {on:g}° and within the on-time limit"
                f" ({event.max_on_deg:.1f}° later)")
    return None


def _real(value: object) -> bool:
    return type(value) is float or (isinstance(value, numbers.Real) and not isinstance(value, bool))


def _finite(value: object) -> bool:
    return _real(value) and math.isfinite(value)
