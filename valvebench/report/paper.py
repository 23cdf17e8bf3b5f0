"""The paper's results, the bar of the reproduction (Ma, Zhu, Schock, IEEE TCST 19(4), 2011).

The figures are data, in ``paper_figures.toml`` beside this module; docs/control.md §4.1 lists
them with their sources in the paper.
"""

from __future__ import annotations

import copy
import tomllib
from collections.abc import Mapping
from functools import cache
from importlib import resources
from typing import Any


@cache
def _figures() -> dict[int, dict[str, Any]]:
    """The table of ``paper_figures.toml``, by engine speed (r/min)."""
    text = (resources.files("valvebench.report") / "paper_figures.toml").read_text(encoding="utf-8")
    table = tomllib.loads(text)["speed"]
    return {int(entry["rpm"]): {"zeta_cycles_to_90pct": None, **entry} for entry in table}


def paper_figures(rpm: float) -> dict[str, Any]:
    """The paper's results at the nearer of its two engine speeds.

    Parameters
    ----------
    rpm : float
        Engine speed of the run (r/min).

    Returns
    -------
    dict
        A fresh copy with keys ``rpm`` (1200 or 5000), ``cycles_to_within_0p5mm``,
        ``max_ss_abs_error_mm`` (bands ``{ref_low_mm, ref_high_mm, max_mm}``, low bound
        included), ``sigma3_ref_mm`` (the reference of the closed-loop statistics),
        ``open_loop_sigma3_mm`` / ``closed_loop_sigma3_mm`` (worst group's lift 3σ),
        ``open_loop_area_sigma3_pct`` / ``closed_loop_area_sigma3_pct`` (worst group's
        lift-integral 3σ), ``open_loop_mean_mm`` (range of the open-loop group means),
        ``zeta_cycles_to_90pct`` (None where the paper gives none) and ``sources``.
    """
    figures = _figures()
    nearest = min(figures, key=lambda paper_rpm: abs(paper_rpm - rpm))
    return copy.deepcopy(figures[nearest])


def paper_max_ss_abs_error_mm(figures: Mapping[str, Any], ref_mm: float) -> float | None:
    """The paper's maximum steady-state error at ``ref_mm``, None outside its bands.

    Parameters
    ----------
    figures : Mapping
        As returned by :func:`paper_figures`.
    ref_mm : float
        Reference lift (mm).

    Returns
    -------
    float or None
        The bound (mm) of the band holding ``ref_mm``.
    """
    for band in figures["max_ss_abs_error_mm"]:
        if band["ref_low_mm"] <= ref_mm < band["ref_high_mm"]:
            return band["max_mm"]
    return None
