"""The report's figures: pure functions of a run's per-cycle columns, its scenario and run info.

A batch run yields per-cycle columns (``valvebench.runner.CYCLE_COLUMNS``: one row per
engine cycle, the groups of a statistics run concatenated, each counting its cycles from
0). `compute_report` turns them into the report users script against:

- **levels**: each reference level the scenario schedules, in group 0: cycles until within
  0.5 mm of the new reference, maximum steady-state absolute error (an unmeasured cycle
  counting as the whole reference), the share of cycles measured and controlled, lift
  mean and 3σ, lift-integral 3σ;
- **groups**: in a statistics run, lift mean and 3σ and lift-integral 3σ over the last
  ``statistics.cycles`` cycles of each group (the paper's Tables II-IV, VI, VIII);
- **ζ̂ convergence**: cycles until the MRAS estimates stay within 10 % of their total
  change from their value at the end of identification (the paper's Fig. 14), once CPU2
  has declared them converged;
- **expectations**: each bound of the scenario, and the implied one, evaluated on the above.

Only ``wall_s`` and ``rtf`` come from the wall clock. Non-finite values are ``None``; a
figure that could not be evaluated says why in its entity's ``unevaluated`` map.
``docs/report.md`` documents every field.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from common.scenario import RUN_METRICS, Expectation, Scenario
from services.cpu1_event.law import law_target
from services.cpu2_fast.estimator import estimator_target

REPORT_VERSION = 1
"""Version of the ``report.json`` layout; raised when a field changes meaning or is removed."""

WITHIN_MM = 0.5
"""Tolerance of the step-response figure: |lift − ref| ≤ 0.5 mm (paper Sec. V-B)."""

WITHIN_HOLD_CYCLES = 5
"""A level counts as reached once this many consecutive cycles are within ``WITHIN_MM``."""

STEADY_STATE_FROM_INDEX = 9
"""Steady state of a level: its cycles from the 10th after the reference change on."""

CONVERGED_FRACTION = 0.1
"""ζ̂ has converged once it stays within this fraction of its total change (90 %)."""

REF_TOLERANCE_MM = 1e-6
"""Two references closer than this are the same level."""

_REQUIRED_COLUMNS = (
    "group", "cycle", "closed_loop", "ref_mm", "lift_mm", "area_mm_ms", "valid",
    "zeta_o_hat", "zeta_c_hat", "zeta_o_converged", "zeta_c_converged", "zeta_o_true", "zeta_c_true", "rpm",
)
_RUN_INFO_KEYS = (
    "sim_s", "wall_s", "rtf", "transport", "deadline_misses", "interlock_trips", "rejected_messages",
    "partial", "cycles_done", "error", "scenario_cycles",
)
GROUP_METRICS = ("mean_mm", "sigma3_mm", "area_sigma3_pct")
TIMING_METRICS = ("max_ss_open_error_deg", "mean_ss_open_error_deg", "max_ss_close_error_deg",
                  "mean_ss_close_error_deg")
SPEED_HELD_RPM = 1.0
"""A speed within this of the cycles before it counts as held (steady state needs a held speed)."""
_EVERYWHERE_METRICS = ("valid_fraction",)
"""Level metrics that, without ``ref_mm``, apply to every level and every group."""

IMPLIED_VALID_FRACTION = 1.0
"""Share of the cycles of every level and group that must be measured and controlled,
unless the scenario sets its own ``valid_fraction`` expectation."""



def compute_report(
    cycles: Mapping[str, np.ndarray], scenario: Scenario | Mapping[str, Any], run_info: Mapping[str, Any]
) -> dict[str, Any]:
    """Compute the report of a batch run.

    Parameters
    ----------
    cycles : Mapping of str to numpy.ndarray
        Per-cycle columns of equal length (``valvebench.runner.CYCLE_COLUMNS``), the
        groups concatenated.
    scenario : Scenario or Mapping
        The scenario that was run, or its ``Scenario.to_dict()``.
    run_info : Mapping
        What the runner measured: ``sim_s``, ``wall_s``, ``rtf``, ``seed``, ``transport``,
        ``deadline_misses``, ``interlock_trips``, ``rejected_messages`` and ``versions``
        (a dict of package versions); ``scenario_cycles`` and ``not_checked`` when
        ``--cycles`` shortened the run. Missing entries are reported as ``None``
        (``seed``: the scenario's; ``versions``: empty).

    Returns
    -------
    dict
        JSON-able, without NaN or infinity (``None`` instead); ``docs/report.md`` lists
        the fields.

    Raises
    ------
    ValueError
        If a required column is missing or the columns differ in length.
    """
    if not isinstance(scenario, Scenario):
        scenario = Scenario.from_dict(scenario)
    _check_columns(cycles)
    group0 = group_view(cycles, 0)
    identification_cycles = scenario.identification.cycles
    zeta_o = zeta_convergence(group0["zeta_o_hat"], group0["zeta_o_converged"], identification_cycles, "ζ̂_o")
    zeta_c = zeta_convergence(group0["zeta_c_hat"], group0["zeta_c_converged"], identification_cycles, "ζ̂_c")
    report: dict[str, Any] = {
        "report_version": REPORT_VERSION,
        "name": scenario.name,
        "scenario": scenario.to_dict(),
        "seed": run_info.get("seed", scenario.seed),
        "versions": dict(run_info.get("versions", {})),
        **{key: run_info.get(key) for key in _RUN_INFO_KEYS},
        "not_checked": list(run_info.get("not_checked", [])),
        "n_cycles": len(cycles["cycle"]),
        "levels": _levels(group0, scenario),
        "speeds": _speeds(group0),
        "timing_saturated_cycles": int(np.count_nonzero(np.asarray(cycles["timing_saturated"], dtype=bool))),
        "law": scenario.control.law,
        "law_target": law_target(scenario.control.law),
        "law_errors": _count(cycles, "law_error"),
        "estimator": scenario.identification.estimator,
        "estimator_target": estimator_target(scenario.identification.estimator),
        "estimator_errors": _count(cycles, "estimator_error"),
        "groups": _groups(cycles, scenario) if scenario.statistics is not None else [],
        "zeta_o_cycles_to_90pct": zeta_o.cycles,
        "zeta_c_cycles_to_90pct": zeta_c.cycles,
        "zeta_o_final": zeta_o.final,
        "zeta_c_final": zeta_c.final,
        "zeta_o_true": mean_of(group0["zeta_o_true"][:identification_cycles]),
        "zeta_c_true": mean_of(group0["zeta_c_true"][:identification_cycles]),
        "unevaluated": {
            key: reason for key, reason in (
                ("zeta_o_cycles_to_90pct", zeta_o.reason), ("zeta_o_final", zeta_o.reason),
                ("zeta_c_cycles_to_90pct", zeta_c.reason), ("zeta_c_final", zeta_c.reason),
            ) if reason
        },
    }
    report = json_clean(report)
    for key in RUN_METRICS:
        if report.get(key) is None and key not in report["unevaluated"]:
            report["unevaluated"][key] = "not measured by this run"
    report["expectations"] = [
        *(_evaluate(expectation, report) for expectation in scenario.expectations),
        *(result for result in (_evaluate(expectation, report, implied=True)
                                for expectation in _implied_expectations(scenario)) if result["subjects"]),
    ]
    report["passed"] = all(result["passed"] for result in report["expectations"])
    return report


def _count(cycles: Mapping[str, np.ndarray], flag: str) -> int | None:
    """Cycles whose ``flag`` column is set; None for columns written before the flag was."""
    return int(np.count_nonzero(np.asarray(cycles[flag], dtype=bool))) if flag in cycles else None


def _check_columns(cycles: Mapping[str, np.ndarray]) -> None:
    """Raise ``ValueError`` unless the report's columns are present and of one length."""
    missing = [name for name in _REQUIRED_COLUMNS if name not in cycles]
    if missing:
        raise ValueError(f"cycle columns missing: {', '.join(missing)}")
    lengths = {name: len(column) for name, column in cycles.items()}
    if len(set(lengths.values())) > 1:
        raise ValueError(f"cycle columns differ in length: {lengths}")


def group_view(cycles: Mapping[str, np.ndarray], group: int) -> dict[str, np.ndarray]:
    """The rows of one group, ordered by cycle."""
    rows = np.flatnonzero(np.asarray(cycles["group"]) == group)
    rows = rows[np.argsort(np.asarray(cycles["cycle"])[rows], kind="stable")]
    return {name: np.asarray(column)[rows] for name, column in cycles.items()}


def segments(view: Mapping[str, np.ndarray]) -> list[tuple[int, int]]:
    """Index ranges ``[start, stop)`` of consecutive closed-loop rows with one finite reference."""
    ref_mm = view["ref_mm"]
    closed = np.asarray(view["closed_loop"], dtype=bool) & np.isfinite(ref_mm)
    continues = np.zeros(len(ref_mm), dtype=bool)
    continues[1:] = closed[1:] & closed[:-1] & (np.abs(np.diff(ref_mm)) < REF_TOLERANCE_MM)
    breaks = np.append(np.flatnonzero(~continues), len(ref_mm))
    starts = np.flatnonzero(closed & ~continues)
    stops = breaks[np.searchsorted(breaks, starts, side="right")]
    return [(int(start), int(stop)) for start, stop in zip(starts, stops)]


def _scheduled_levels(scenario: Scenario) -> list[tuple[float, int, int]]:
    """``(ref_mm, first_cycle, stop_cycle)`` of each level a closed-loop scenario asks for.

    A level runs from its reference step to the next step with another lift (steps that
    change only the timing references continue it) or to the end of the run.
    """
    if scenario.control.mode != "closed":
        return []
    levels: list[tuple[float, int, int]] = []
    for step in scenario.references:
        if levels and abs(levels[-1][0] - step.lift_mm) < REF_TOLERANCE_MM:
            continue
        if levels:
            levels[-1] = (levels[-1][0], levels[-1][1], step.cycle)
        levels.append((step.lift_mm, step.cycle, scenario.cycles))
    return levels


def measured(view: Mapping[str, np.ndarray], name: str) -> np.ndarray:
    """Mask of the rows whose event was valid and whose column ``name`` is finite."""
    return np.asarray(view["valid"], dtype=bool) & np.isfinite(view[name])


def _levels(view: Mapping[str, np.ndarray], scenario: Scenario) -> list[dict[str, Any]]:
    """One entry per reference level the scenario schedules, from group 0's ordered rows.

    A cycle whose lift was not measured (the valve did not open, or the event was not
    complete) counts as an error of the whole reference; a cycle of the level the
    controller did not run in closed loop is not under control. Both lower the level's
    ``valid_fraction``.
    """
    closed = np.asarray(view["closed_loop"], dtype=bool)
    lift_measured = measured(view, "lift_mm")
    held = speed_held(view)
    levels = []
    for ref_mm, first_cycle, stop_cycle in _scheduled_levels(scenario):
        start, stop = (int(index) for index in np.searchsorted(view["cycle"], [first_cycle, stop_cycle]))
        if stop <= start:  # a partial run that has not got there yet
            continue
        lift_ok = lift_measured[start:stop]
        controlled = closed[start:stop]
        abs_error_mm = np.where(lift_ok, np.abs(view["lift_mm"][start:stop] - ref_mm), ref_mm)
        within = lift_ok & (abs_error_mm <= WITHIN_MM)
        n_cycles = stop - start
        steady = np.zeros(len(closed), dtype=bool)
        steady[start + STEADY_STATE_FROM_INDEX:stop] = True
        steady &= held
        level = {
            "ref_mm": round(ref_mm, 6),
            "first_cycle": int(view["cycle"][start]),
            "n_cycles": n_cycles,
            "n_ss_cycles": int(np.count_nonzero(steady)),
            "n_invalid_cycles": int(np.count_nonzero(~lift_ok)),
            "n_open_loop_cycles": int(np.count_nonzero(~controlled)),
            "valid_fraction": float(np.count_nonzero(lift_ok & controlled)) / n_cycles,
            "entered_from_open_loop": start == 0 or not closed[start - 1],
            "cycles_to_within_0p5mm": _cycles_to_within(within),
            "max_ss_abs_error_mm": _max(abs_error_mm[steady[start:stop]]),
            **_lift_statistics(view, steady),
            **_timing_errors(view, steady),
        }
        level["unevaluated"] = _level_reasons(level)
        levels.append(level)
    return levels


def speed_held(view: Mapping[str, np.ndarray]) -> np.ndarray:
    """Mask of the cycles whose engine speed and references had been held (the speed within
    ``SPEED_HELD_RPM``) for ``STEADY_STATE_FROM_INDEX`` cycles before: a speed change, like a
    reference step, restarts the steady state."""
    rpm = np.asarray(view["rpm"], dtype=float)
    held = np.isfinite(rpm)
    refs = [np.nan_to_num(np.asarray(view[name], dtype=float), nan=-1.0)
            for name in ("ref_mm", "ref_open_deg", "ref_close_deg")]
    held[:-1] &= np.abs(rpm[1:] - rpm[:-1]) <= SPEED_HELD_RPM  # nor did it change during the event
    for back in range(1, min(STEADY_STATE_FROM_INDEX, len(rpm)) + 1):
        held[:back] = False
        held[back:] &= np.abs(rpm[back:] - rpm[:-back]) <= SPEED_HELD_RPM
        for ref in refs:
            held[back:] &= ref[back:] == ref[:-back]
    return held


def _timing_errors(view: Mapping[str, np.ndarray], rows: np.ndarray) -> dict[str, float | None]:
    """Opening and closing angle against their references over the measured ``rows``: the largest
    error and the mean (signed: a bias). None without timing references."""
    out: dict[str, float | None] = {}
    for edge in ("open", "close"):
        error = view[f"{edge}_deg"] - view[f"ref_{edge}_deg"]
        taken = error[rows & measured(view, f"{edge}_deg") & np.isfinite(error)]
        out[f"max_ss_{edge}_error_deg"] = _max(np.abs(taken))
        out[f"mean_ss_{edge}_error_deg"] = mean_of(taken)
    return out


def _speeds(view: Mapping[str, np.ndarray]) -> list[dict[str, Any]]:
    """One entry per stretch of closed-loop cycles at one held speed, in group 0: lift against its
    reference and the timing errors there, so a speed profile shows how each speed was held."""
    held = speed_held(view) & np.asarray(view["closed_loop"], dtype=bool) & np.isfinite(view["ref_mm"])
    rpm = np.asarray(view["rpm"], dtype=float)
    entries = []
    index = 0
    while index < len(held):
        if not held[index]:
            index += 1
            continue
        stop = index
        while stop < len(held) and held[stop] and abs(rpm[stop] - rpm[index]) <= SPEED_HELD_RPM:
            stop += 1
        rows = np.zeros(len(held), dtype=bool)
        rows[index:stop] = True
        lift_ok = rows & measured(view, "lift_mm")
        error_mm = np.abs(view["lift_mm"] - view["ref_mm"])
        entries.append({
            "rpm": round(float(rpm[index]), 3),
            "first_cycle": int(view["cycle"][index]),
            "n_cycles": stop - index,
            "max_abs_error_mm": _max(np.where(lift_ok, error_mm, view["ref_mm"])[rows]),
            **_timing_errors(view, rows),
        })
        index = stop
    return entries


def _level_reasons(level: Mapping[str, Any]) -> dict[str, str]:
    """Why each metric of a level that is None could not be evaluated."""
    reasons = {}
    for key in TIMING_METRICS:
        if level[key] is None:
            reasons[key] = "no timing reference (timing control off, or open loop) in the steady state"
    if level["cycles_to_within_0p5mm"] is None:
        reasons["cycles_to_within_0p5mm"] = (
            f"never within {WITHIN_MM:g} mm for {WITHIN_HOLD_CYCLES} measured cycles in a row"
        )
    if level["n_ss_cycles"] == 0:
        reason = (f"no steady state: the level has {level['n_cycles']} cycles, steady state starts at its"
                  f" {STEADY_STATE_FROM_INDEX + 1}th, and {STEADY_STATE_FROM_INDEX} cycles after a speed change")
        for key in ("max_ss_abs_error_mm", *GROUP_METRICS):
            reasons[key] = reason
    else:
        for key in GROUP_METRICS:
            if level[key] is None:
                reasons[key] = "fewer than 2 measured steady-state cycles" if key != "mean_mm" else (
                    "no measured steady-state cycle")
    return reasons


def _cycles_to_within(within: np.ndarray) -> int | None:
    """Smallest n ≥ 1 with cycles n − 1 … n + 3 of the level all within ``WITHIN_MM``."""
    for index in range(len(within) - WITHIN_HOLD_CYCLES + 1):
        if within[index : index + WITHIN_HOLD_CYCLES].all():
            return index + 1
    return None


def _lift_statistics(view: Mapping[str, np.ndarray], rows: slice) -> dict[str, float | None]:
    """Lift mean and 3σ (mm) and lift-integral 3σ (% of its mean) over the measured ``rows``."""
    lift_mm = view["lift_mm"][rows][measured(view, "lift_mm")[rows]]
    area_mm_ms = view["area_mm_ms"][rows][measured(view, "area_mm_ms")[rows]]
    area_mean = mean_of(area_mm_ms)
    area_sigma3 = sigma3(area_mm_ms)
    return {
        "mean_mm": mean_of(lift_mm),
        "sigma3_mm": sigma3(lift_mm),
        "area_sigma3_pct": (
            100.0 * area_sigma3 / area_mean if area_sigma3 is not None and area_mean else None
        ),
    }


def _groups(cycles: Mapping[str, np.ndarray], scenario: Scenario) -> list[dict[str, Any]]:
    """Statistics over the last ``statistics.cycles`` cycles of every group.

    In a closed-loop scenario a cycle of the window counts as valid only if it was
    measured and run in closed loop; in an open-loop one, if it was measured.
    """
    entries = []
    for group in np.unique(np.asarray(cycles["group"])):
        view = group_view(cycles, int(group))
        window = statistics_window(len(view["cycle"]), scenario.statistics.cycles)
        closed_rows = np.asarray(view["closed_loop"][window], dtype=bool)
        closed = bool(np.all(closed_rows))
        ref_mm = view["ref_mm"][window]
        single_ref = closed and np.all(np.abs(ref_mm - ref_mm[0]) < REF_TOLERANCE_MM)
        ok = measured(view, "lift_mm")[window]
        if scenario.control.mode == "closed":
            ok = ok & closed_rows
        entry = {
            "group": int(group),
            "first_cycle": int(view["cycle"][window][0]),
            "n_cycles": len(view["cycle"][window]),
            "closed_loop": closed,
            "ref_mm": round(float(ref_mm[0]), 6) if single_ref else None,
            "n_invalid_cycles": int(np.count_nonzero(~measured(view, "lift_mm")[window])),
            "valid_fraction": float(np.count_nonzero(ok)) / len(ok),
            **_lift_statistics(view, window),
        }
        entry["unevaluated"] = {key: "fewer than 2 measured cycles in the window" if key != "mean_mm" else
                                "no measured cycle in the window" for key in GROUP_METRICS if entry[key] is None}
        entries.append(entry)
    return entries


def statistics_window(n_rows: int, window_cycles: int) -> slice:
    """The last ``window_cycles`` rows of a group (all of them, if it is shorter)."""
    return slice(max(n_rows - window_cycles, 0), n_rows)


@dataclass(frozen=True)
class _Convergence:
    """What the identification phase showed of one estimate."""

    cycles: int | None
    final: float | None
    reason: str = ""


def zeta_convergence(zeta_hat: np.ndarray, converged: np.ndarray, identification_cycles: int,
                      name: str) -> _Convergence:
    """Cycles until ζ̂ stays within 10 % of its change over identification, and its final value.

    The final value z_f is ζ̂ at the last identification cycle (or the last cycle, if
    the run is shorter). The count is c + 1 for the first cycle c from which
    |ζ̂ − z_f| ≤ 0.1 |ζ̂_0 − z_f| holds to the end of identification. Both count only
    if CPU2 declared the estimate converged by then (its steps became small); an
    estimate that never moved, or still moves, has not converged.
    """
    n = min(identification_cycles, len(zeta_hat))
    phase = zeta_hat[:n]
    if n == 0 or not (math.isfinite(phase[0]) and math.isfinite(phase[-1])):
        return _Convergence(None, None, f"{name}: no estimate at the start or the end of identification")
    if not bool(np.asarray(converged[:n], dtype=bool)[-1]):
        still = "never moved from" if np.all(phase == phase[0]) else "had not converged from"
        return _Convergence(None, None, f"{name} {still} its initial value {phase[0]:g} by cycle {n - 1}, the end"
                                        " of identification (CPU2 never saw five small steps in a row)")
    final = float(phase[-1])
    outside = np.flatnonzero(~(np.abs(phase - final) <= CONVERGED_FRACTION * abs(phase[0] - final)))
    first_converged = int(outside[-1]) + 1 if len(outside) else 0
    return _Convergence(first_converged + 1, final)


def mean_of(values: np.ndarray) -> float | None:
    """Mean of the finite values, None if there are none."""
    finite = values[np.isfinite(values)]
    return float(np.mean(finite)) if len(finite) else None


def _max(values: np.ndarray) -> float | None:
    """Maximum of the values, None if there are none."""
    return float(np.max(values)) if len(values) else None


def sigma3(values: np.ndarray) -> float | None:
    """Three sample standard deviations (ddof = 1), None below two values."""
    return 3.0 * float(np.std(values, ddof=1)) if len(values) >= 2 else None


def json_clean(value: Any) -> Any:
    """A JSON-able copy: recursively turn numpy scalars into Python ones and non-finite floats into None."""
    if isinstance(value, Mapping):
        return {str(key): json_clean(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_clean(item) for item in value]
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    return value


def _implied_expectations(scenario: Scenario) -> tuple[Expectation, ...]:
    """Expectations every run carries unless its scenario sets its own on the same metric.

    Every cycle of every level and statistics group must be measured (and, in closed
    loop, controlled): ``valid_fraction`` ≥ ``IMPLIED_VALID_FRACTION``.
    """
    if any(expectation.metric == "valid_fraction" for expectation in scenario.expectations):
        return ()
    return (Expectation(metric="valid_fraction", min=IMPLIED_VALID_FRACTION),)


def _evaluate(expectation: Expectation, report: Mapping[str, Any], implied: bool = False) -> dict[str, Any]:
    """Check one scenario expectation against the report (without its expectations).

    A run metric is read from the report. With ``ref_mm`` a level metric applies to every
    level at that reference; without, the lift statistics apply to every group of a
    statistics run, and otherwise (and the step metrics always) to every level;
    ``valid_fraction`` applies to every level and every group. A metric that could not
    be evaluated (None) fails with its reason, and so does an expectation that matches
    nothing (the caller leaves out an implied one that matches nothing: it claims nothing).
    """
    metric = expectation.metric
    if metric in RUN_METRICS:
        matched = [("run", report)]
    elif expectation.ref_mm is not None:
        matched = [(subject, entry) for subject, entry in level_subjects(report)
                   if abs(entry["ref_mm"] - expectation.ref_mm) < REF_TOLERANCE_MM]
    elif metric in _EVERYWHERE_METRICS:
        matched = [*level_subjects(report), *group_subjects(report)]
    elif metric in GROUP_METRICS and report["groups"]:
        matched = group_subjects(report)
    else:
        matched = level_subjects(report)
    subjects = [subject for subject, _ in matched]
    values = [entry.get(metric) for _, entry in matched]
    reasons = [
        None if value is not None else entry.get("unevaluated", {}).get(metric, "not evaluated")
        for (_, entry), value in zip(matched, values)
    ]
    passed = all(
        value is not None
        and (expectation.min is None or value >= expectation.min)
        and (expectation.max is None or value <= expectation.max)
        for value in values
    )
    if not matched:
        passed = False
        where = f"level {expectation.ref_mm:g} mm" if expectation.ref_mm is not None else "level or group"
        reasons = [f"no {where} in this run to apply it to"]
    return {
        "metric": metric,
        "ref_mm": expectation.ref_mm,
        "max": expectation.max,
        "min": expectation.min,
        "implied": implied,
        "subjects": subjects,
        "values": values,
        "reasons": reasons,
        "passed": bool(passed),
    }


def level_subjects(report: Mapping[str, Any]) -> list[tuple[str, Mapping[str, Any]]]:
    return [(f"level {entry['ref_mm']:g} mm from cycle {entry['first_cycle']}", entry) for entry in report["levels"]]


def group_subjects(report: Mapping[str, Any]) -> list[tuple[str, Mapping[str, Any]]]:
    return [(f"group {entry['group']}", entry) for entry in report["groups"]]
