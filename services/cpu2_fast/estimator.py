"""The plug-in interface of CPU2's estimator (docs/estimators.md).

CPU2 identifies the damping ratios ζ_o (opening) and ζ_c (closing) from every valve event
(docs/control.md §2.6). The work is split in two:

- the **core** (`services.cpu2_fast.core.Cpu2Core`) owns what every estimator shares: the
  ring buffers, the event bookkeeping, the delays δ̂1, δ̂2, δ̂1,off read from the coil
  currents and the latch release (they place the windows), the windows themselves (the
  opening's [t2, t_p], the closing's [t6, t_h]) and the checks that an event's samples can
  be used (none lost, the valve opened, enough samples), the messages, and the checks below;
- the **estimator** turns each window's samples into the new ζ̂ and says whether it has
  converged (CPU1 closes its loop once both have). It keeps its own state between events.

An estimator is a class built once per run with an `EstimatorSetup`; the core calls
``opening(window)`` with the opening window of every event whose opening it could measure
and ``closing(window)`` with the closing window of every event it could measure to the end;
each returns a `ZetaEstimate`. An estimator that raises, or returns anything but a
`ZetaEstimate` whose ζ̂ is a finite number within `ZETA_BOUNDS`, costs only that window: the
core counts it (``estimator_error`` on the event's estimates, ``estimator_errors`` in the
report) and keeps ζ̂ and its flag as they were.

Estimators are named by ``[identification] estimator`` in a scenario or ``--estimator`` on the
command line: a built-in (`BUILTIN_ESTIMATORS`), an entry point of the group
``valvebench.estimators``, or ``package.module:Class`` (``common.plugins``).
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

import numpy as np

from common.params import NominalModel
from common.plugins import LoadedPlugin, load_checked, target_or_none
from services.cpu2_fast.mras import ZETA_BOUNDS, ZETA_START

ENTRY_POINT_GROUP = "valvebench.estimators"
"""The entry-point group a package registers its estimators in (``name = "package.module:Class"``)."""

BUILTIN_ESTIMATORS = {
    "paper": "services.cpu2_fast.paper:PaperEstimator",
    "fast": "services.cpu2_fast.paper:FastEstimator",
}
"""The estimators the bench ships, by name; ``paper`` is the default."""

DEFAULT_ESTIMATOR = "paper"

WINDOWS = ("opening", "closing")
"""The estimator's methods, one per window of an event."""


@dataclass(frozen=True)
class EstimatorSetup:
    """What an estimator is built with, once per run (SI units)."""

    nominal: NominalModel
    """The actuator's nominal model (ω_n, x_e0, areas, spring, pressures, the damper height)."""
    mras_gain: float | None
    """The scenario's ``[identification] mras_gain`` (None: not set): the MIT rule's gain until
    ζ̂ settles; an estimator with no such gain ignores it."""
    zeta_start: float = ZETA_START
    """ζ̂ before the first window (what CPU2 reports until then)."""


@dataclass(frozen=True)
class EstimatorWindow:
    """One window of one event, as the COM (docs/control.md §2.5) sees it.

    The COM y'' + 2ζω_n y' + ω_n² y = ω_n² u, y = x − x_e0, starts at rest state (y0, v0) at
    the window's start and is driven by a pulse of height ``u_height`` lasting ``pulse_s``
    from that start (the closing window has none: 0, 0). ``measured_y`` are the lift samples
    of the window as y, taken at ``t_first_s + k·dt_s`` after its start.
    """

    cycle: int
    """The engine cycle of the event."""
    zeta: float
    """The ζ̂ in force for this window (what CPU2 reports now)."""
    measured_y: np.ndarray
    """Lift samples minus x_e0, m (a copy: the estimator may keep or change it)."""
    y0: float
    v0: float
    """The COM's state at the window's start: y (m) and y' (m/s)."""
    u_height: float
    """Height of the input pulse, m (the opening: x_ss − x_e0 at the supply measured; the closing: 0)."""
    pulse_s: float
    """Its duration from the window's start, s (the opening: lag + δ̂2 − δ̂1; the closing: 0)."""
    t_first_s: float
    """Time of the first sample after the window's start, s (in [0, dt_s))."""
    dt_s: float
    """Sample period, s (40 µs)."""


@dataclass(frozen=True)
class ZetaEstimate:
    """An estimator's answer for one window: the new ζ̂ and whether it has converged."""

    zeta: float
    converged: bool = False


class Estimator:
    """A base class for estimators (optional: any class with the same methods will do)."""

    def __init__(self, setup: EstimatorSetup) -> None:
        self.setup = setup

    def opening(self, window: EstimatorWindow) -> ZetaEstimate:
        """ζ̂_o after this event's opening window."""
        raise NotImplementedError

    def closing(self, window: EstimatorWindow) -> ZetaEstimate:
        """ζ̂_c after this event's closing window."""
        raise NotImplementedError


class LoadedEstimator(LoadedPlugin):
    """An estimator class found and checked (`common.plugins.LoadedPlugin`)."""

    kind = "estimator"


def load_estimator(name: str) -> LoadedEstimator:
    """The estimator ``name`` names, its interface checked; raises `PluginError` with what is wrong."""
    cls, target = load_checked(name, ENTRY_POINT_GROUP, BUILTIN_ESTIMATORS, "estimator", Estimator,
                               tuple((method, True) for method in WINDOWS), "window", "an estimator",
                               "docs/estimators.md")
    return LoadedEstimator(name, target, cls)


def estimator_target(name: str) -> str | None:
    """The ``package.module:Class`` the estimator ``name`` names, found without importing it; None
    where it names nothing (here, now: an entry point of a package not installed)."""
    return target_or_none(name, ENTRY_POINT_GROUP, BUILTIN_ESTIMATORS, "estimator")


def estimate_problem(out: object) -> str | None:
    """Why an estimator's answer cannot be taken, or None: it must be a `ZetaEstimate` whose ζ̂
    is a finite real number within `ZETA_BOUNDS` and whose ``converged`` is a bool."""
    if not isinstance(out, ZetaEstimate):
        return f"returned {type(out).__name__}, not a ZetaEstimate"
    zeta = out.zeta
    real = type(zeta) is float or (isinstance(zeta, numbers.Real) and not isinstance(zeta, bool))
    if not real or not math.isfinite(zeta):
        return f"returned a ζ̂ that is not a finite number ({zeta!r})"
    lo, hi = ZETA_BOUNDS
    if not lo <= zeta <= hi:
        return f"returned ζ̂ = {zeta:g}, outside [{lo:g}, {hi:g}]"
    if not isinstance(out.converged, (bool, np.bool_)):
        return f"returned a converged flag that is not a bool ({out.converged!r})"
    return None
