"""Independent numerical oracles for the tests: a classical Runge–Kutta integrator with event
location, and a bisection root finder, in plain Python.

The code under test uses closed forms (an RC/RL charge, a first-order approach, the
second-order model's response); these integrate the differential equations themselves, with
none of the code's formulas, so that an error in a closed form shows as a difference. They
take the place of scipy's ``solve_ivp``/``brentq``: with scipy installed, numba imports
``scipy.linalg`` in every process that loads a kernel (0.35 s of CPU each), and the product's
own environment has no scipy.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

State = tuple[float, ...]
Derivative = Callable[[float, State], Sequence[float]]

def _rk4(f: Derivative, t: float, z: State, h: float) -> State:
    k1 = f(t, z)
    k2 = f(t + 0.5 * h, tuple(a + 0.5 * h * b for a, b in zip(z, k1)))
    k3 = f(t + 0.5 * h, tuple(a + 0.5 * h * b for a, b in zip(z, k2)))
    k4 = f(t + h, tuple(a + h * b for a, b in zip(z, k3)))
    return tuple(a + h * (b1 + 2.0 * b2 + 2.0 * b3 + b4) / 6.0 for a, b1, b2, b3, b4 in zip(z, k1, k2, k3, k4))


def integrate(f: Derivative, z0: Sequence[float], t_end: float, h: float,
              event: Callable[[State], float] | None = None,
              on_event: Callable[[float, State], bool] | None = None) -> tuple[float, State]:
    """Integrate ż = f(t, z) from z0 at t = 0 to ``t_end`` in RK4 steps of about ``h``.

    Where ``event(z)`` changes sign within a step, the crossing is found by bisecting that
    step to a double's resolution (each trial one RK4 step of the shorter length from the
    step's start, `bisect_root`) and handed to
    ``on_event(t, z)``; when it returns True the integration ends there. Returns the final
    ``(t, z)``.
    """
    n = max(int(math.ceil(t_end / h)), 1)
    h = t_end / n
    t, z = 0.0, tuple(float(v) for v in z0)
    g = event(z) if event is not None else 0.0
    for k in range(n):
        t_next = (k + 1) * h
        z_next = _rk4(f, t, z, t_next - t)
        if event is not None:
            g_next = event(z_next)
            if (g < 0.0 <= g_next) or (g > 0.0 >= g_next):
                start_t, start_z = t, z
                s = bisect_root(lambda s: event(_rk4(f, start_t, start_z, s)), 0.0, t_next - t, xtol=0.0)
                hit = _rk4(f, t, z, s)
                if on_event is not None and on_event(t + s, hit):
                    return t + s, hit
            g = g_next
        t, z = t_next, z_next
    return t, z


def first_crossing(f: Derivative, z0: Sequence[float], t_end: float, h: float,
                   event: Callable[[State], float]) -> tuple[float, State] | None:
    """The first ``(t, z)`` within ``t_end`` at which ``event(z)`` changes sign; None if it does not."""
    found: list[tuple[float, State]] = []

    def stop(t: float, z: State) -> bool:
        found.append((t, z))
        return True

    integrate(f, z0, t_end, h, event, stop)
    return found[0] if found else None


def bisect_root(g: Callable[[float], float], lo: float, hi: float, xtol: float) -> float:
    """A root of ``g`` between ``lo`` and ``hi`` (where g's signs differ, or g is 0 at ``hi``), to within
    ``xtol`` (0: to a double's resolution)."""
    g_lo = g(lo)
    if g_lo * g(hi) > 0.0:
        raise ValueError(f"g has the same sign at {lo} and {hi}")
    while hi - lo > xtol:
        mid = 0.5 * (lo + hi)
        if mid in (lo, hi):
            break
        if (g(mid) > 0.0) == (g_lo > 0.0):
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)
