"""Scenario files: strict TOML loading into frozen dataclasses (docs/scenarios.md).

A scenario fixes what a batch run does: engine speed, seed, oil temperature, the
open-loop identification phase, the controller configuration, a reference schedule by
engine cycle, timed disturbances, optional open/closed-loop statistics groups, and the
expectations checked at the end. The built-in scenarios (the paper's protocols, docs/control.md
§4) are files of this format in ``valvebench/scenarios/``; ``docs/scenarios.md``
documents every key.

Validation is strict: an unknown key, a wrong type (a boolean is never a
number; an integer is accepted where a float is expected), a value out of its bounds, a
missing required key or a TOML syntax error raises :class:`ScenarioError`, whose message
names the file, the TOML line and the key. ``tomllib`` reports no line numbers for
values, so they are found by scanning the text for table headers and ``key =`` lines.

Units are those of the file (mm, ms, s, kPa, °C, crank degrees), spelled in the key
names; converting to SI is the runner's job. This module does no I/O beyond reading the
scenario file and imports no service.
"""

from __future__ import annotations

import difflib
import math
import os
import re
import tomllib
import typing
from collections.abc import Mapping, Sequence
from dataclasses import MISSING, asdict, dataclass, field, fields
from functools import cached_property
from importlib import resources
from pathlib import Path
from typing import Any

from common.quantities import ANGLE_DEG, BY_FILE_KEY, DISTURBANCE_BOUNDS, LAG_CONTROL_MS, LIFT_MM, Bounds
from common.timebase import cycle_period_s

CONTROL_MODES: tuple[str, ...] = ("closed", "open")
"""``closed``: lift and timing PI after identification; ``open``: fixed lag forever."""

FEEDFORWARD_READINGS: tuple[str, ...] = ("exact", "first")
"""The two readings of the paper's lift feedforward, eqs. 22-24 (docs/control.md §3.4)."""

MAX_CYCLES = 100_000
"""Engine cycles one run (one group) may take: at 1200 r/min about 2.8 h of simulated time."""

MAX_GROUPS = 100
"""Groups a statistics run may repeat."""

NAME_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")
"""A scenario name: it names the default output folder, so it is a plain name, never a path."""


LEVEL_METRICS: tuple[str, ...] = (
    "cycles_to_within_0p5mm",
    "max_ss_abs_error_mm",
    "mean_mm",
    "sigma3_mm",
    "area_sigma3_pct",
    "valid_fraction",
    "max_ss_open_error_deg",
    "mean_ss_open_error_deg",
    "max_ss_close_error_deg",
    "mean_ss_close_error_deg",
)
"""Metrics reported per reference level (or per statistics group); ``ref_mm`` selects one."""

RUN_METRICS: tuple[str, ...] = (
    "zeta_o_cycles_to_90pct",
    "zeta_c_cycles_to_90pct",
    "rtf",
    "deadline_misses",
    "interlock_trips",
    "timing_saturated_cycles",
    "law_errors",
    "estimator_errors",
    "zeta_o_final",
    "zeta_c_final",
)
"""Metrics reported once per run; they take no ``ref_mm``."""


class ScenarioError(ValueError):
    """An invalid scenario: the message names the file, the TOML line and the key.

    For example ``scenario.toml:12: [control] unknown key 'lagms' (...)``. The CLI exits
    with status 2 on this error; nothing is run.

    Attributes
    ----------
    key : str
        The offending key ("" for a syntax error or an unreadable file).
    line : int or None
        1-based TOML line, when known (never for a scenario built from a dict).
    source : str
        The file path, ``<builtin:NAME>``, or another label of the text.
    """

    def __init__(
        self, detail: str, *, key: str = "", line: int | None = None, source: str = "<string>"
    ) -> None:
        where = source if line is None else f"{source}:{line}"
        super().__init__(f"{where}: {detail}")
        self.key = key
        self.line = line
        self.source = source


@dataclass(frozen=True)
class _Key:
    """Type and bounds of one key of a scenario file; ``high_open`` excludes the upper bound."""

    kind: type
    required: bool = False
    low: float | None = None
    high: float | None = None
    high_open: bool = False
    choices: tuple[str, ...] | None = None

    def contains(self, value: Any) -> bool:
        """Whether ``value`` (already of the right kind) lies within the bounds."""
        above_low = self.low is None or value >= self.low
        below_high = self.high is None or (value < self.high if self.high_open else value <= self.high)
        return above_low and below_high

    def bounds_text(self) -> str:
        """The bounds as an interval, e.g. ``[0, 720)`` or ``>= 0``."""
        if self.high is None:
            return f">= {self.low:g}"
        if self.low is None:
            return f"<= {self.high:g}"
        return f"[{self.low:g}, {self.high:g}{')' if self.high_open else ']'}"


def _key(default: Any = MISSING, *, low: float | None = None, high: float | None = None,
         bounds: Bounds | None = None, choices: tuple[str, ...] | None = None, computed: bool = False) -> Any:
    """A field that is a key of the file: its default (none: the key is required) and bounds.

    The key's kind is the field's annotation (``float | None`` reads as an optional float).
    ``computed``: the file may leave the key out; the loader then works it out.
    """
    if bounds is not None:
        low, high = bounds.low, bounds.high
    key = {"low": low, "high": high, "high_open": bool(bounds and bounds.high_open), "choices": choices,
           "computed": computed}
    if default is MISSING:
        return field(metadata={"key": key})
    return field(default=default, metadata={"key": key})


@dataclass(frozen=True)
class Identification:
    """Open-loop phase that runs first, while CPU2 identifies ζ_o and ζ_c (docs/control.md §3.2)."""

    cycles: int = _key(60, low=1, high=MAX_CYCLES)
    lag_ms: float = _key(5.0, bounds=LAG_CONTROL_MS)
    mras_gain: float | None = _key(None, low=0.01, high=1.0)
    """CPU2's MIT-rule gain until ζ̂ settles; None: the estimator's own (0.12 for "paper", 0.3 for "fast")."""
    estimator: str = _key("paper")
    """CPU2's estimator of ζ_o and ζ_c: a built-in (`valvebench estimators` lists them), a name a
    package registers in the entry-point group ``valvebench.estimators``, or ``package.module:Class``
    (docs/estimators.md). Resolved by CPU2, not here: this module imports no service."""


@dataclass(frozen=True)
class Control:
    """Controller configuration after identification.

    ``open_deg`` and ``close_deg`` are the desired valve opening and closing crank
    angles in [0, 720); ``None`` holds what identification measured.
    """

    mode: str = _key("closed", choices=CONTROL_MODES)
    feedforward: str = _key("first", choices=FEEDFORWARD_READINGS)
    lag_ms: float = _key(5.0, bounds=LAG_CONTROL_MS)
    timing_control: bool = _key(True)
    open_deg: float | None = _key(None, bounds=ANGLE_DEG)
    close_deg: float | None = _key(None, bounds=ANGLE_DEG)
    law: str = _key("paper")
    """The control law of closed loop: a built-in (`valvebench laws` lists them), a name a
    package registers in the entry-point group ``valvebench.laws``, or ``package.module:Class``
    (docs/laws.md). Resolved by CPU1, not here: this module imports no service."""


@dataclass(frozen=True)
class ReferenceStep:
    """A step of the reference schedule, effective from engine cycle ``cycle`` on.

    ``open_deg`` / ``close_deg`` of ``None`` keep the desired timing unchanged.
    """

    cycle: int = _key(low=0)
    lift_mm: float = _key(bounds=LIFT_MM)
    open_deg: float | None = _key(None, bounds=ANGLE_DEG)
    close_deg: float | None = _key(None, bounds=ANGLE_DEG)


@dataclass(frozen=True)
class Disturbance:
    """A step (``ramp_s`` = 0) or linear ramp of an injectable quantity to ``value``.

    It starts at the beginning of engine cycle ``at_cycle`` or at simulated time
    ``at_s``: exactly one of the two is set. ``value`` is in the unit the quantity's
    name carries (``supply_pressure_kpa``: kPa).
    """

    quantity: str = _key(choices=tuple(DISTURBANCE_BOUNDS))
    value: float = _key()
    at_cycle: int | None = _key(None, low=0)
    at_s: float | None = _key(None, low=0.0)
    ramp_s: float = _key(0.0, low=0.0)


@dataclass(frozen=True)
class SpeedPoint:
    """A point of an engine-speed profile (a dyno table): the speed at simulated time ``at_s``.

    Between two points the speed changes linearly; after the last it holds. Before the
    first it is the scenario's ``rpm``; a first point away from it is a step.
    """

    at_s: float = _key(low=0.0)
    rpm: float = _key(bounds=BY_FILE_KEY["rpm"].bounds)


@dataclass(frozen=True)
class Statistics:
    """Repeat the run ``groups`` times (seeds differ by group); take statistics on the last ``cycles``."""

    groups: int = _key(1, low=1, high=MAX_GROUPS)
    cycles: int = _key(200, low=1, high=MAX_CYCLES)
    settle_cycles: int = _key(0, low=0, high=MAX_CYCLES)


@dataclass(frozen=True)
class Expectation:
    """A bound on a reported metric, checked at the end of the run: ``min <= metric <= max``."""

    metric: str = _key(choices=LEVEL_METRICS + RUN_METRICS)
    ref_mm: float | None = _key(None, bounds=LIFT_MM)
    max: float | None = _key(None)
    min: float | None = _key(None)


@dataclass(frozen=True, kw_only=True)
class Scenario:
    """A validated scenario; build it with :func:`load_scenario` or :func:`parse_scenario`.

    The fields up to ``noise`` are the file's top-level keys. ``cycles`` is the number of
    engine cycles of one run (of each group, with statistics). ``source`` is the file path
    or ``<builtin:NAME>``.
    """

    name: str = _key()
    description: str = _key("")
    seed: int = _key(1, low=0)
    rpm: float = _key(bounds=BY_FILE_KEY["rpm"].bounds)
    oil_temp_c: float = _key(40.0, bounds=BY_FILE_KEY["oil_temp_c"].bounds)
    cycles: int = _key(low=1, high=MAX_CYCLES, computed=True)
    """A file may leave it out (see `_default_cycles`)."""
    frame_ticks: int | None = _key(None, low=1, high=2500)
    """Ticks per frame the plant service publishes on a bench over Zenoh (``up``, ``run --transport
    zenoh``; their ``--frame-ticks`` wins); None: ``up``'s frames span `common.timebase.FRAME_CRANK_DEG`
    of crank (`frame_ticks_at`), ``run --transport zenoh``'s 100 ms. In process the frame size is
    ``run --frame-ticks``. Results do not depend on it."""
    noise: bool = _key(True)
    identification: Identification = field(default_factory=Identification)
    control: Control = field(default_factory=Control)
    references: tuple[ReferenceStep, ...] = ()
    disturbances: tuple[Disturbance, ...] = ()
    speed: tuple[SpeedPoint, ...] = ()
    statistics: Statistics | None = None
    expectations: tuple[Expectation, ...] = ()
    source: str = "<string>"

    def to_dict(self) -> dict[str, Any]:
        """Return a plain JSON-able dict in the file's layout, plus ``source``.

        Keys are those of the TOML file (``reference``, ``disturbance``, ``expect`` for
        the arrays); unset optional values are left out. :meth:`from_dict` turns it
        back into an equal scenario.

        Returns
        -------
        dict
            The scenario, for ``report.json``.
        """
        document: dict[str, Any] = {key: getattr(self, key) for key in _TOP_KEYS if getattr(self, key) is not None}
        document["identification"] = _set_fields(self.identification)
        document["control"] = _set_fields(self.control)
        if self.statistics is not None:
            document["statistics"] = _set_fields(self.statistics)
        document["reference"] = [_set_fields(step) for step in self.references]
        document["disturbance"] = [_set_fields(disturbance) for disturbance in self.disturbances]
        document["speed"] = [_set_fields(point) for point in self.speed]
        document["expect"] = [_set_fields(expectation) for expectation in self.expectations]
        document["source"] = self.source
        return document

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Scenario:
        """Validate a dict in the file's layout (as made by :meth:`to_dict`).

        Parameters
        ----------
        data : Mapping
            The scenario; an optional ``source`` key labels it (default ``<dict>``).

        Returns
        -------
        Scenario

        Raises
        ------
        ScenarioError
            On any invalid content, as for a file (without line numbers).
        """
        document = dict(data)
        source = document.pop("source", "<dict>")
        if not isinstance(source, str):
            raise ScenarioError(
                f"'source' must be a string, got {_describe(source)}", key="source", source="<dict>"
            )
        return _build(document, _Reader(source, text=None))

    def with_overrides(self, seed: int | None = None, cycles: int | None = None, law: str | None = None,
                       estimator: str | None = None) -> Scenario:
        """Return the scenario with the CLI's ``--seed`` / ``--cycles`` / ``--law`` / ``--estimator`` applied.

        A ``cycles`` override sets the length of one run (of each group). When it
        shortens the run, reference steps and ``at_cycle`` disturbances from that
        cycle on are dropped, with the expectations on reference levels no longer
        reached; with statistics, the statistics window shrinks to fit after
        identification and settling.

        Parameters
        ----------
        seed : int, optional
            New seed, >= 0.
        cycles : int, optional
            New number of engine cycles per run, >= 1.
        law : str, optional
            The control law, ``[control] law`` (checked where it is loaded, by CPU1).
        estimator : str, optional
            The estimator, ``[identification] estimator`` (checked where it is loaded, by CPU2).

        Returns
        -------
        Scenario

        Raises
        ------
        ScenarioError
            If an override is invalid or leaves no statistics cycles.
        """
        document = self.to_dict()
        if seed is not None:
            document["seed"] = seed
        if law is not None:
            document["control"]["law"] = law
        if estimator is not None:
            document["identification"]["estimator"] = estimator
        if cycles is not None:
            _Reader(self.source, text=None).value(cycles, _TOP_KEYS["cycles"], (), "cycles")
            _fit_to_cycles(document, cycles)
        return Scenario.from_dict(document)


def expectations_not_checked(original: Scenario, shortened: Scenario) -> list[dict[str, Any]]:
    """The expectations of ``original`` that a ``--cycles`` override left out of ``shortened``, with why.

    Parameters
    ----------
    original : Scenario
        The scenario as written.
    shortened : Scenario
        ``original.with_overrides(cycles=...)``.

    Returns
    -------
    list of dict
        ``{metric, ref_mm, min, max, reason}`` for each expectation no longer checked, in order.
    """
    kept = list(shortened.expectations)
    first_cycle = {}
    for step in original.references:
        first_cycle.setdefault(step.lift_mm, step.cycle)
    out = []
    for expectation in original.expectations:
        if expectation in kept:
            kept.remove(expectation)
            continue
        reason = (f"its level {expectation.ref_mm:g} mm starts at cycle {first_cycle[expectation.ref_mm]},"
                  f" past the end of the {shortened.cycles}-cycle run")
        out.append({**_set_fields(expectation), "reason": reason})
    return out


def load_scenario(name_or_path: str | os.PathLike[str]) -> Scenario:
    """Load a scenario file, or a built-in scenario by name.

    An argument ending in ``.toml`` or containing a path separator is a file path;
    anything else names a built-in (see :func:`builtin_names`).

    Parameters
    ----------
    name_or_path : str or path-like
        ``paper-steps-1200``, or ``my/scenario.toml``.

    Returns
    -------
    Scenario

    Raises
    ------
    ScenarioError
        If the file cannot be read, the name is not a built-in, or the content is invalid.
    """
    spelled = os.fspath(name_or_path)
    if isinstance(name_or_path, os.PathLike) or spelled.endswith(".toml") or _has_separator(spelled):
        try:
            text = Path(spelled).read_text(encoding="utf-8-sig")  # a byte-order mark is not TOML
        except (OSError, UnicodeDecodeError) as exc:
            raise ScenarioError(f"cannot read scenario file: {exc}", source=spelled) from exc
        return parse_scenario(text, source=spelled)
    if spelled not in builtin_names():
        raise ScenarioError(
            f"unknown built-in scenario {spelled!r} (built-ins: {', '.join(builtin_names())};"
            " a file path must end in .toml)",
            source=spelled,
        )
    text = (_builtin_folder() / f"{spelled}.toml").read_text(encoding="utf-8")
    return parse_scenario(text, source=f"<builtin:{spelled}>")


def parse_scenario(text: str, source: str = "<string>") -> Scenario:
    """Parse and validate scenario TOML text.

    Parameters
    ----------
    text : str
        The TOML document.
    source : str
        Label of the text in error messages and in ``Scenario.source``.

    Returns
    -------
    Scenario

    Raises
    ------
    ScenarioError
        On a TOML syntax error or any invalid content.
    """
    text = text.removeprefix("\ufeff")
    try:
        document = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        located = re.search(r"at line (\d+)", str(exc))
        line = int(located[1]) if located else None
        raise ScenarioError(f"TOML syntax error: {exc}", line=line, source=source) from exc
    return _build(document, _Reader(source, text))


def builtin_names() -> list[str]:
    """Return the names of the built-in scenarios, sorted."""
    return sorted(
        entry.name.removesuffix(".toml")
        for entry in _builtin_folder().iterdir()
        if entry.name.endswith(".toml")
    )


# --- schema ---------------------------------------------------------------------------


def _keys(cls: type) -> dict[str, _Key]:
    """The file keys of a record, from its fields: the kind is the annotation (``float | None``
    is an optional float), a key without a default is required."""
    hints = typing.get_type_hints(cls)
    keys = {}
    for record_field in fields(cls):
        key = record_field.metadata.get("key")
        if key is None:
            continue
        kinds = [kind for kind in typing.get_args(hints[record_field.name]) if kind is not type(None)]
        required = record_field.default is MISSING and not key["computed"]
        keys[record_field.name] = _Key(kinds[0] if kinds else hints[record_field.name], required,
                                       key["low"], key["high"], key["high_open"], key["choices"])
    return keys


_TOP_KEYS = _keys(Scenario)
_TABLES = ("identification", "control", "statistics")
_ARRAYS = ("reference", "disturbance", "speed", "expect")
_IDENTIFICATION_KEYS = _keys(Identification)
_CONTROL_KEYS = _keys(Control)
_STATISTICS_KEYS = _keys(Statistics)
_REFERENCE_KEYS = _keys(ReferenceStep)
_DISTURBANCE_KEYS = _keys(Disturbance)
_EXPECT_KEYS = _keys(Expectation)
_SPEED_KEYS = _keys(SpeedPoint)

_KIND_NAMES = {
    str: "a string",
    int: "an integer",
    float: "a number (float or integer)",
    bool: "a boolean (true or false)",
}

_Path = tuple[str | int, ...]
"""Location in the document: ``("control", "lag_ms")``, ``("reference", 2, "cycle")``."""


# --- validation -----------------------------------------------------------------------


def _build(document: Mapping[str, Any], reader: _Reader) -> Scenario:
    """Validate a parsed document and assemble the scenario."""
    top = reader.table(document, _TOP_KEYS, (), sections=_TABLES + _ARRAYS)
    if not top["name"].strip():
        raise reader.error((), "name", "'name' must not be empty")
    if not NAME_PATTERN.fullmatch(top["name"]):
        raise reader.error((), "name", f"'name' = {top['name']!r} is not a plain name: use 1 to 64 letters,"
                                       " digits, '.', '_' or '-', starting with a letter or digit (it names the"
                                       " output folder)")
    identification = Identification(
        **reader.table(reader.section(document, "identification"), _IDENTIFICATION_KEYS, ("identification",))
    )
    control = Control(**reader.table(reader.section(document, "control"), _CONTROL_KEYS, ("control",)))
    statistics = None
    if "statistics" in document:
        statistics = Statistics(
            **reader.table(reader.section(document, "statistics"), _STATISTICS_KEYS, ("statistics",))
        )
    references = _read_references(document, reader, identification)
    cycles = top.pop("cycles", None) or _default_cycles(identification, statistics, references)
    if cycles > MAX_CYCLES:
        raise reader.error((), "cycles", f"the run takes {cycles} cycles (identification, settling and statistics,"
                                         f" or 500 past the last reference); at most {MAX_CYCLES}")
    _check_run_length(reader, cycles, identification, statistics)
    for index, step in enumerate(references):
        if step.cycle >= cycles:
            raise reader.error(
                ("reference", index),
                "cycle",
                f"'cycle' = {step.cycle} is past the end of the run (cycles = {cycles})",
            )
    return Scenario(
        **top,
        cycles=cycles,
        identification=identification,
        control=control,
        references=references,
        disturbances=_read_disturbances(document, reader, cycles, top["rpm"]),
        speed=_read_speed(document, reader, cycles, top["rpm"]),
        statistics=statistics,
        expectations=_read_expectations(document, reader, references),
        source=reader.source,
    )


def _read_references(
    document: Mapping[str, Any], reader: _Reader, identification: Identification
) -> tuple[ReferenceStep, ...]:
    """Read ``[[reference]]``: steps strictly increasing in cycle, none inside identification."""
    steps: list[ReferenceStep] = []
    for index, raw in enumerate(reader.items(document, "reference")):
        step = ReferenceStep(**reader.table(raw, _REFERENCE_KEYS, ("reference", index)))
        if steps and step.cycle <= steps[-1].cycle:
            raise reader.error(
                ("reference", index),
                "cycle",
                f"'cycle' = {step.cycle} is not after the previous step's cycle {steps[-1].cycle}"
                " (steps must be sorted by cycle, strictly increasing)",
            )
        if step.cycle < identification.cycles:
            raise reader.error(
                ("reference", index),
                "cycle",
                f"'cycle' = {step.cycle} falls inside identification"
                f" (cycles 0 to {identification.cycles - 1}); the first closed-loop cycle is"
                f" {identification.cycles}",
            )
        steps.append(step)
    return tuple(steps)


def _default_cycles(
    identification: Identification, statistics: Statistics | None, references: Sequence[ReferenceStep]
) -> int:
    """Run length when ``cycles`` is not given: enough for the statistics, or 500 cycles on the last step."""
    if statistics is not None:
        return _statistics_run_cycles(identification, statistics)
    if references:
        return references[-1].cycle + 500
    return identification.cycles + 200


def _statistics_run_cycles(identification: Identification, statistics: Statistics) -> int:
    """Cycles a statistics run needs: identification, settling, then the statistics window."""
    return identification.cycles + statistics.settle_cycles + statistics.cycles


def _check_run_length(
    reader: _Reader, cycles: int, identification: Identification, statistics: Statistics | None
) -> None:
    """A statistics run must hold identification, settling and the statistics window."""
    if statistics is None:
        return
    needed = _statistics_run_cycles(identification, statistics)
    if cycles < needed:
        raise reader.error(
            (),
            "cycles",
            f"'cycles' = {cycles} is shorter than identification + settle_cycles + statistics cycles"
            f" = {identification.cycles} + {statistics.settle_cycles} + {statistics.cycles} = {needed}",
        )


def _read_disturbances(
    document: Mapping[str, Any], reader: _Reader, cycles: int, rpm: float
) -> tuple[Disturbance, ...]:
    """Read ``[[disturbance]]``: value within the quantity's bounds, exactly one start."""
    disturbances = []
    for index, raw in enumerate(reader.items(document, "disturbance")):
        table: _Path = ("disturbance", index)
        disturbance = Disturbance(**reader.table(raw, _DISTURBANCE_KEYS, table))
        low, high = DISTURBANCE_BOUNDS[disturbance.quantity]
        bounds = _Key(float, low=low, high=high)
        if not bounds.contains(disturbance.value):
            raise reader.error(
                table,
                "value",
                f"'value' = {disturbance.value!r} is out of range for quantity {disturbance.quantity!r}"
                f" (allowed: {bounds.bounds_text()})",
            )
        if disturbance.at_cycle is not None and disturbance.at_s is not None:
            raise reader.error(table, "at_s", "give either 'at_cycle' or 'at_s', not both")
        if disturbance.at_cycle is None and disturbance.at_s is None:
            raise reader.error(
                table, "at_cycle", "needs a start: 'at_cycle' (engine cycle) or 'at_s' (simulated seconds)"
            )
        if disturbance.at_cycle is not None and disturbance.at_cycle >= cycles:
            raise reader.error(
                table,
                "at_cycle",
                f"'at_cycle' = {disturbance.at_cycle} is past the end of the run (cycles = {cycles})",
            )
        disturbances.append(disturbance)
    longest_s, slowest_rpm = _longest_run_s(cycles, [rpm, *(d.value for d in disturbances if d.quantity == "rpm")])
    for index, disturbance in enumerate(disturbances):
        if disturbance.at_s is not None and disturbance.at_s >= longest_s:
            raise reader.error(
                ("disturbance", index),
                "at_s",
                f"'at_s' = {disturbance.at_s!r} is past the end of the run ({cycles} cycles last at most"
                f" {longest_s:.6g} s, at {slowest_rpm:g} r/min)",
            )
    return tuple(disturbances)


def _longest_run_s(cycles: int, rpms: Sequence[float]) -> tuple[float, float]:
    """How long ``cycles`` last at most (at the slowest of ``rpms``), and that speed: a start
    after it is never reached."""
    slowest_rpm = min(rpms)
    return cycles * cycle_period_s(slowest_rpm), slowest_rpm


def _read_speed(document: Mapping[str, Any], reader: _Reader, cycles: int, rpm: float) -> tuple[SpeedPoint, ...]:
    """Read ``[[speed]]``: points strictly increasing in time, the first within the run."""
    points: list[SpeedPoint] = []
    for index, raw in enumerate(reader.items(document, "speed")):
        point = SpeedPoint(**reader.table(raw, _SPEED_KEYS, ("speed", index)))
        if points and point.at_s <= points[-1].at_s:
            raise reader.error(("speed", index), "at_s", f"'at_s' = {point.at_s!r} is not after the previous"
                                                         f" point's {points[-1].at_s!r} (points must be in time order)")
        points.append(point)
    longest_s, slowest_rpm = _longest_run_s(cycles, [rpm, *(point.rpm for point in points)])
    if points and points[0].at_s >= longest_s:
        raise reader.error(("speed", 0), "at_s", f"'at_s' = {points[0].at_s!r} is past the end of the run ({cycles}"
                                                 f" cycles last at most {longest_s:.6g} s, at {slowest_rpm:g} r/min)")
    return tuple(points)


def speed_profile_disturbances(scenario: Scenario) -> tuple[Disturbance, ...]:
    """The ``[[speed]]`` profile as engine-speed disturbances: a step to its first point (if
    that differs from ``rpm``), then a ramp between each two points that differ."""
    points = scenario.speed
    out = []
    if points and points[0].rpm != scenario.rpm:
        out.append(Disturbance(quantity="rpm", value=points[0].rpm, at_s=points[0].at_s))
    for point, following in zip(points, points[1:]):
        if following.rpm != point.rpm:
            out.append(Disturbance(quantity="rpm", value=following.rpm, at_s=point.at_s,
                                   ramp_s=following.at_s - point.at_s))
    return tuple(out)


def _read_expectations(
    document: Mapping[str, Any], reader: _Reader, references: Sequence[ReferenceStep]
) -> tuple[Expectation, ...]:
    """Read ``[[expect]]``: a bound or two, ``ref_mm`` only on a level metric and a scheduled level."""
    levels_mm = sorted({step.lift_mm for step in references})
    expectations = []
    for index, raw in enumerate(reader.items(document, "expect")):
        table: _Path = ("expect", index)
        expectation = Expectation(**reader.table(raw, _EXPECT_KEYS, table))
        if expectation.max is None and expectation.min is None:
            raise reader.error(
                table, "max", f"expectation on {expectation.metric!r} needs 'max', 'min' or both"
            )
        if expectation.max is not None and expectation.min is not None and expectation.min > expectation.max:
            raise reader.error(
                table, "min", f"'min' = {expectation.min!r} is greater than 'max' = {expectation.max!r}"
            )
        if expectation.ref_mm is not None:
            if expectation.metric in RUN_METRICS:
                raise reader.error(
                    table, "ref_mm", f"'ref_mm' does not apply to the run metric {expectation.metric!r}"
                )
            if expectation.ref_mm not in levels_mm:
                levels_text = ", ".join(f"{level:g}" for level in levels_mm) or "none"
                raise reader.error(
                    table,
                    "ref_mm",
                    f"'ref_mm' = {expectation.ref_mm!r} is not a reference level of this scenario"
                    f" (levels: {levels_text})",
                )
        expectations.append(expectation)
    return tuple(expectations)


class _Reader:
    """Checks parsed values against the schema; errors carry the TOML line of the key."""

    def __init__(self, source: str, text: str | None) -> None:
        self.source = source
        self._text = text

    @cached_property
    def _lines(self) -> _LineIndex | None:
        # Built on the first error only: a valid file never pays for the scan.
        return None if self._text is None else _LineIndex(self._text)

    def error(self, table: _Path, key: str, detail: str) -> ScenarioError:
        """Build the error for ``key`` of ``table``, at the key's line (its table's if unwritten)."""
        line = None if self._lines is None else self._lines.line((*table, key))
        return ScenarioError(_label(table) + detail, key=key, line=line, source=self.source)

    def section(self, document: Mapping[str, Any], name: str) -> Mapping[str, Any]:
        """The table ``[name]`` of the document, empty when absent."""
        raw = document.get(name, {})
        if not isinstance(raw, Mapping):
            raise self.error((), name, f"{name!r} must be a table ([{name}]), got {_describe(raw)}")
        return raw

    def items(self, document: Mapping[str, Any], name: str) -> list[Mapping[str, Any]]:
        """The array of tables ``[[name]]`` of the document, empty when absent."""
        raw = document.get(name, [])
        if not isinstance(raw, (list, tuple)):
            raise self.error(
                (), name, f"{name!r} must be an array of tables ([[{name}]]), got {_describe(raw)}"
            )
        for index, item in enumerate(raw):
            if not isinstance(item, Mapping):
                raise self.error(
                    (),
                    name,
                    f"{name!r} must be an array of tables; element #{index + 1} is {_describe(item)}",
                )
        return list(raw)

    def table(
        self, raw: Mapping[str, Any], spec: Mapping[str, _Key], table: _Path, sections: Sequence[str] = ()
    ) -> dict[str, Any]:
        """Validate the keys of one table; return the values present, floats as ``float``.

        ``sections`` are keys allowed here but read separately (sub-tables and arrays).
        """
        allowed = [*spec, *sections]
        for key in raw:
            if key not in allowed:
                close = difflib.get_close_matches(key, allowed, n=1)
                hint = f"; did you mean {close[0]!r}?" if close else ""
                raise self.error(table, key, f"unknown key {key!r}{hint} (allowed: {', '.join(allowed)})")
        for key, key_spec in spec.items():
            if key_spec.required and key not in raw:
                raise self.error(table, key, f"missing required key {key!r}")
        return {
            key: self.value(raw[key], key_spec, table, key) for key, key_spec in spec.items() if key in raw
        }

    def value(self, value: Any, spec: _Key, table: _Path, key: str) -> Any:
        """Check the type, finiteness, choices and bounds of one value."""
        if not _is_kind(value, spec.kind):
            raise self.error(table, key, f"{key!r} must be {_KIND_NAMES[spec.kind]}, got {_describe(value)}")
        if spec.kind is float:
            value = float(value)
            if not math.isfinite(value):
                raise self.error(table, key, f"{key!r} must be finite, got {value!r}")
        if spec.choices is not None and value not in spec.choices:
            raise self.error(table, key, f"{key!r} = {value!r} is not one of: {', '.join(spec.choices)}")
        if not spec.contains(value):
            raise self.error(
                table, key, f"{key!r} = {value!r} is out of range (allowed: {spec.bounds_text()})"
            )
        return value


def _is_kind(value: Any, kind: type) -> bool:
    """TOML typing: a boolean is no number, an integer is a valid float."""
    if isinstance(value, bool):
        return kind is bool
    if kind is float:
        return isinstance(value, (int, float))
    return isinstance(value, kind)


def _describe(value: Any) -> str:
    """Name a value's TOML type, with the value itself when it is short."""
    if isinstance(value, bool):
        return f"boolean {str(value).lower()}"
    if value is None:
        return "null"
    for python_type, name in ((int, "integer"), (float, "float"), (str, "string")):
        if isinstance(value, python_type):
            shown = repr(value) if len(repr(value)) <= 40 else repr(value)[:37] + "..."
            return f"{name} {shown}"
    if isinstance(value, Mapping):
        return "table"
    if isinstance(value, (list, tuple)):
        return "array"
    return type(value).__name__  # the date and time types of TOML


def _label(table: _Path) -> str:
    """``[control] ``, ``[[reference]] #3 `` or "" for the top level."""
    if not table:
        return ""
    if isinstance(table[-1], int):
        return f"[[{'.'.join(map(str, table[:-1]))}]] #{table[-1] + 1} "
    return f"[{'.'.join(map(str, table))}] "


def _set_fields(record: Any) -> dict[str, Any]:
    """A dataclass as a dict, without the optional fields left unset."""
    return {key: value for key, value in asdict(record).items() if value is not None}


def _fit_to_cycles(document: dict[str, Any], cycles: int) -> None:
    """Apply a ``cycles`` override to a scenario dict (see ``Scenario.with_overrides``)."""
    document["cycles"] = cycles
    statistics = document.get("statistics")
    if statistics is not None:
        warm_up_cycles = document["identification"]["cycles"] + statistics["settle_cycles"]
        if cycles <= warm_up_cycles:
            raise ScenarioError(
                f"cycles = {cycles} leaves no statistics cycles after identification and settling"
                f" ({warm_up_cycles} cycles)",
                key="cycles",
                source=document["source"],
            )
        statistics["cycles"] = min(statistics["cycles"], cycles - warm_up_cycles)
    document["reference"] = [step for step in document["reference"] if step["cycle"] < cycles]
    longest_s, _ = _longest_run_s(cycles, [document["rpm"], *(d["value"] for d in document["disturbance"]
                                                              if d["quantity"] == "rpm")])
    document["disturbance"] = [item for item in document["disturbance"]
                               if (item["at_cycle"] < cycles if item.get("at_cycle") is not None
                                   else item["at_s"] < longest_s)]
    # a profile is kept whole (its next point shapes the ramp under way at the end) if it starts in the run
    longest_s, _ = _longest_run_s(cycles, [document["rpm"], *(point["rpm"] for point in document["speed"])])
    if document["speed"] and document["speed"][0]["at_s"] >= longest_s:
        document["speed"] = []
    levels_mm = {step["lift_mm"] for step in document["reference"]}
    document["expect"] = [
        item for item in document["expect"] if "ref_mm" not in item or item["ref_mm"] in levels_mm
    ]


def _builtin_folder() -> Any:
    """The packaged folder of built-in scenario files (a ``Traversable``)."""
    return resources.files("valvebench") / "scenarios"


def _has_separator(spelled: str) -> bool:
    return os.sep in spelled or (os.altsep is not None and os.altsep in spelled)


# --- line numbers ---------------------------------------------------------------------

_KEY_PART = r"""(?:[A-Za-z0-9_-]+|"(?:[^"\\\n]|\\.)*"|'[^'\n]*')"""
_DOTTED_KEY = rf"{_KEY_PART}(?:[ \t]*\.[ \t]*{_KEY_PART})*"
_ARRAY_HEADER = re.compile(rf"[ \t]*\[\[[ \t]*({_DOTTED_KEY})[ \t]*\]\]")
_TABLE_HEADER = re.compile(rf"[ \t]*\[[ \t]*({_DOTTED_KEY})[ \t]*\]")
_KEY_LINE = re.compile(rf"[ \t]*({_DOTTED_KEY})[ \t]*=")


class _LineIndex:
    """First TOML line of each table header and key, by document path.

    Array-of-tables elements are numbered by occurrence: the second ``[[reference]]``
    header is path ``("reference", 1)``. Lines that continue a multi-line string or a
    multi-line array are skipped. Only used on text ``tomllib`` has accepted.
    """

    def __init__(self, text: str) -> None:
        self._line_of: dict[_Path, int] = {}
        self._array_lengths: dict[_Path, int] = {}
        table: _Path = ()
        continuation = _Continuation()
        for number, line in enumerate(text.split("\n"), start=1):
            if continuation.at_line_start():
                table = self._record(line, number, table)
            continuation.scan(line)

    def line(self, path: _Path) -> int | None:
        """Line of ``path``, or of its closest enclosing key or header; None if none is written."""
        while path:
            if path in self._line_of:
                return self._line_of[path]
            path = path[:-1]
        return None

    def _record(self, line: str, number: int, table: _Path) -> _Path:
        """Index a header or key on ``line``; return the table in force after it."""
        if match := _ARRAY_HEADER.match(line):
            *parents, name = _key_parts(match[1])
            array = (*self._resolve(parents), name)
            self._array_lengths[array] = self._array_lengths.get(array, 0) + 1
            self._line_of.setdefault(array, number)
            table = (*array, self._array_lengths[array] - 1)
            self._line_of[table] = number
            return table
        if match := _TABLE_HEADER.match(line):
            table = self._resolve(_key_parts(match[1]))
            self._line_of.setdefault(table, number)
            return table
        if match := _KEY_LINE.match(line):
            path = (*table, *_key_parts(match[1]))
            # A dotted key also writes its enclosing tables on this line.
            for length in range(len(table) + 1, len(path) + 1):
                self._line_of.setdefault(path[:length], number)
        return table

    def _resolve(self, parts: Sequence[str]) -> _Path:
        """Header key parts to a path; a name of an array of tables means its last element."""
        path: _Path = ()
        for part in parts:
            path = (*path, part)
            if path in self._array_lengths:
                path = (*path, self._array_lengths[path] - 1)
        return path


def _key_parts(key_text: str) -> tuple[str, ...]:
    """Split a (dotted, possibly quoted) TOML key into its names, by letting tomllib read it."""
    node: Any = tomllib.loads(f"{key_text} = 0")
    parts = []
    while isinstance(node, dict):
        ((name, node),) = node.items()
        parts.append(name)
    return tuple(parts)


class _Continuation:
    """What is still open at the end of a TOML line: a multi-line string, brackets."""

    def __init__(self) -> None:
        self.open_string: str | None = None  # '"""' or "'''"
        self.bracket_depth = 0

    def at_line_start(self) -> bool:
        """Whether the next line starts a new statement (a header or a key)."""
        return self.open_string is None and self.bracket_depth == 0

    def scan(self, line: str) -> None:
        """Advance over one line of valid TOML."""
        index = 0
        while index < len(line):
            if self.open_string is not None:
                index = self._scan_multi_line_string(line, index)
                continue
            char = line[index]
            if char == "#":
                return
            if line.startswith('"""', index) or line.startswith("'''", index):
                self.open_string = line[index : index + 3]
                index += 3
            elif char in "\"'":
                index = _single_line_string_end(line, index)
            else:
                self.bracket_depth += (char in "[{") - (char in "]}")
                index += 1

    def _scan_multi_line_string(self, line: str, index: int) -> int:
        """Step inside the open multi-line string; return the next index."""
        delimiter = self.open_string
        if delimiter == '"""' and line[index] == "\\":
            return index + 2
        if not line.startswith(delimiter, index):
            return index + 1
        index += 3
        # Up to two more quotes still belong to the string's content.
        for _ in range(2):
            if line.startswith(delimiter[0], index):
                index += 1
        self.open_string = None
        return index


def _single_line_string_end(line: str, start: int) -> int:
    """Index just past the one-line string that opens at ``line[start]``."""
    quote = line[start]
    index = start + 1
    while index < len(line):
        if quote == '"' and line[index] == "\\":
            index += 2
        elif line[index] == quote:
            return index + 1
        else:
            index += 1
    return index
