"""Strict scenario loading (common/scenario.py): built-ins, round trips, errors with their line."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common.scenario import (
    DISTURBANCE_BOUNDS,
    LEVEL_METRICS,
    NAME_PATTERN,
    RUN_METRICS,
    Control,
    Disturbance,
    Expectation,
    Identification,
    ReferenceStep,
    Scenario,
    ScenarioError,
    Statistics,
    builtin_names,
    load_scenario,
    parse_scenario,
)

# --- a valid scenario whose every line number is known ------------------------------

BASE_SECTIONS: list[tuple[str, str, dict[str, str]]] = [
    ("top", "", {"name": '"custom"', "rpm": "1200"}),
    ("identification", "[identification]", {"cycles": "60", "lag_ms": "5.0"}),
    ("control", "[control]", {"mode": '"closed"'}),
    ("statistics", "[statistics]", {"groups": "2", "cycles": "200"}),
    ("reference1", "[[reference]]", {"cycle": "60", "lift_mm": "9.0"}),
    ("reference2", "[[reference]]", {"cycle": "160", "lift_mm": "7.0"}),
    ("disturbance", "[[disturbance]]", {"quantity": '"oil_temp_c"', "value": "60", "at_cycle": "100"}),
    ("expect", "[[expect]]", {"metric": '"sigma3_mm"', "max": "0.5"}),
]
"""(label, header, keys): ``render`` writes them with comments and blank lines between."""

SECTION_LABELS = {
    "top": "",
    "identification": "[identification] ",
    "control": "[control] ",
    "statistics": "[statistics] ",
    "reference1": "[[reference]] #1 ",
    "reference2": "[[reference]] #2 ",
    "disturbance": "[[disturbance]] #1 ",
    "expect": "[[expect]] #1 ",
}


def render(
    changes: dict[tuple[str, str], str | None] | None = None,
) -> tuple[str, dict[tuple[str, str], int], dict[str, int]]:
    """Write BASE_SECTIONS with ``changes`` ({(section, key): value text, or None to drop}).

    Returns the text, the line of every key and the line of every header.
    """
    changes = changes or {}
    lines = ["# a user scenario"]
    key_lines: dict[tuple[str, str], int] = {}
    header_lines: dict[str, int] = {}
    for section, header, keys in BASE_SECTIONS:
        if header:
            lines += ["", f"{header}  # {section}"]
            header_lines[section] = len(lines)
        values = dict(keys)
        for (changed_section, key), value in changes.items():
            if changed_section == section:
                values[key] = value
        for key, value in values.items():
            if value is not None:
                lines.append(f"{key} = {value}")
                key_lines[(section, key)] = len(lines)
    return "\n".join(lines) + "\n", key_lines, header_lines


def error_of(text: str) -> ScenarioError:
    with pytest.raises(ScenarioError) as caught:
        parse_scenario(text, source="s.toml")
    return caught.value


def assert_located(error: ScenarioError, key: str, line: int | None) -> None:
    """The error names ``key`` and, when known, starts with ``s.toml:LINE:``."""
    assert error.key == key
    assert error.line == line
    assert str(error).startswith("s.toml:" if line is None else f"s.toml:{line}: ")
    assert f"'{key}'" in str(error)


# --- built-ins -------------------------------------------------------------------------


def test_builtin_names_are_the_paper_protocols_the_oil_and_the_speed_scenarios() -> None:
    assert builtin_names() == [
        "drive-profile",
        "oil-ramp",
        "oil-ramp-open",
        "paper-cl-1200",
        "paper-cl-5000",
        "paper-ol-1200",
        "paper-ol-3mm",
        "paper-ol-5000",
        "paper-steps-1200",
        "paper-steps-5000",
        "speed-ramp",
        "speed-steps",
        "warmup",
    ]


@pytest.mark.parametrize("name", builtin_names())
def test_every_builtin_loads_and_round_trips(name: str) -> None:
    scenario = load_scenario(name)
    assert scenario.name == name
    assert scenario.source == f"<builtin:{name}>"
    assert len(scenario.description) > 80, "each built-in explains what it reproduces"
    assert scenario.expectations
    assert Scenario.from_dict(json.loads(json.dumps(scenario.to_dict()))) == scenario


@pytest.mark.parametrize("rpm", [1200, 5000])
def test_paper_steps_follow_the_protocol(rpm: int) -> None:
    scenario = load_scenario(f"paper-steps-{rpm}")
    assert scenario.rpm == rpm
    assert scenario.identification == Identification(cycles=60, lag_ms=5.0)
    assert scenario.control.mode == "closed"
    assert [(step.cycle, step.lift_mm) for step in scenario.references] == [
        (60, 9.3),
        (560, 6.0),
        (1060, 10.0),
        (1560, 7.0),
        (2060, 9.0),
    ]
    assert scenario.cycles == 2560
    assert scenario.statistics is None


def test_paper_steps_expectations_are_the_papers_bars() -> None:
    bars_1200 = {(e.metric, e.ref_mm, e.max, e.min) for e in load_scenario("paper-steps-1200").expectations}
    assert bars_1200 == {
        *{("cycles_to_within_0p5mm", level, 1.0, None) for level in (6.0, 10.0, 7.0, 9.0)},
        ("max_ss_abs_error_mm", 10.0, 0.4, None),
        ("max_ss_abs_error_mm", 9.0, 0.5, None),
        ("max_ss_abs_error_mm", 9.3, 0.5, None),
        ("max_ss_abs_error_mm", 6.0, 1.3, None),
        ("max_ss_abs_error_mm", 7.0, 1.3, None),
        ("zeta_o_cycles_to_90pct", None, 25.0, None),
        ("zeta_c_cycles_to_90pct", None, 25.0, None),
    }
    bars_5000 = {(e.metric, e.ref_mm, e.max, e.min) for e in load_scenario("paper-steps-5000").expectations}
    assert bars_5000 == {
        *{("cycles_to_within_0p5mm", level, 2.0, None) for level in (6.0, 10.0, 7.0, 9.0)},
        *{("max_ss_abs_error_mm", level, 0.8, None) for level in (9.3, 10.0, 9.0)},
        *{("max_ss_abs_error_mm", level, 1.1, None) for level in (6.0, 7.0)},
        ("zeta_o_cycles_to_90pct", None, 25.0, None),
        ("zeta_c_cycles_to_90pct", None, 25.0, None),
    }


@pytest.mark.parametrize(
    ("name", "rpm", "lag_ms", "bars"),
    [
        (
            "paper-ol-1200",
            1200,
            5.0,
            {("sigma3_mm", 1.0, 0.3), ("mean_mm", 9.8, 8.7), ("area_sigma3_pct", 12.0, None)},
        ),
        ("paper-ol-5000", 5000, 5.0, {("sigma3_mm", 0.8, 0.1)}),
        ("paper-ol-3mm", 1200, 3.4, {("mean_mm", 3.6, 2.5), ("sigma3_mm", 2.8, None)}),
    ],
)
def test_paper_open_loop_statistics(name: str, rpm: int, lag_ms: float, bars: set) -> None:
    scenario = load_scenario(name)
    assert scenario.rpm == rpm
    assert scenario.control.mode == "open"
    assert scenario.control.lag_ms == lag_ms
    assert scenario.identification == Identification(cycles=60, lag_ms=lag_ms)
    assert scenario.statistics == Statistics(groups=5, cycles=200, settle_cycles=0)
    assert scenario.cycles == 260, "identification, then the statistics window"
    assert {(e.metric, e.max, e.min) for e in scenario.expectations} == bars
    assert all(e.ref_mm is None for e in scenario.expectations), "applies to every group"


@pytest.mark.parametrize("rpm", [1200, 5000])
def test_paper_closed_loop_statistics(rpm: int) -> None:
    scenario = load_scenario(f"paper-cl-{rpm}")
    assert scenario.control.mode == "closed"
    assert scenario.references == (ReferenceStep(cycle=60, lift_mm=9.0),)
    assert scenario.statistics == Statistics(groups=5, cycles=200, settle_cycles=40)
    assert scenario.cycles == 60 + 40 + 200
    assert scenario.expectations == (Expectation(metric="sigma3_mm", max=0.45),)


def test_warmup_ramps_the_oil() -> None:
    scenario = load_scenario("warmup")
    assert (scenario.rpm, scenario.oil_temp_c, scenario.cycles) == (1200, 25.0, 1000)
    assert scenario.references == (ReferenceStep(cycle=60, lift_mm=9.0),)
    assert scenario.disturbances == (
        Disturbance(quantity="oil_temp_c", value=75.0, at_cycle=100, ramp_s=60.0),
    )
    assert scenario.expectations == (Expectation(metric="max_ss_abs_error_mm", ref_mm=9.0, max=0.5),)


# --- a good custom scenario ------------------------------------------------------------

CUSTOM = """\
name = "my-bench"
description = "fault while stepping"
seed = 42
rpm = 3000
oil_temp_c = 60.5
cycles = 900
frame_ticks = 50
noise = false

[identification]
cycles = 80
lag_ms = 4.6

[control]
mode = "closed"
feedforward = "first"
lag_ms = 5
timing_control = false
open_deg = 20.0
close_deg = 250

[[reference]]
cycle = 80
lift_mm = 8

[[reference]]
cycle = 400
lift_mm = 6.5
open_deg = 30
close_deg = 719.5

[[disturbance]]
quantity = "delay2_offset_ms"
value = -0.4
at_s = 5.0

[[disturbance]]
quantity = "supply_pressure_kpa"
value = 480
at_cycle = 500
ramp_s = 2.5

[[expect]]
metric = "max_ss_abs_error_mm"
ref_mm = 6.5
max = 0.6

[[expect]]
metric = "deadline_misses"
max = 0

[[expect]]
metric = "zeta_o_final"
min = 0.9
max = 1.3
"""


def test_custom_scenario_parses_every_key() -> None:
    scenario = parse_scenario(CUSTOM, source="custom.toml")
    assert scenario == Scenario(
        name="my-bench",
        description="fault while stepping",
        seed=42,
        rpm=3000.0,
        oil_temp_c=60.5,
        cycles=900,
        frame_ticks=50,
        noise=False,
        identification=Identification(cycles=80, lag_ms=4.6),
        control=Control(
            mode="closed",
            feedforward="first",
            lag_ms=5.0,
            timing_control=False,
            open_deg=20.0,
            close_deg=250.0,
        ),
        references=(
            ReferenceStep(cycle=80, lift_mm=8.0),
            ReferenceStep(cycle=400, lift_mm=6.5, open_deg=30.0, close_deg=719.5),
        ),
        disturbances=(
            Disturbance(quantity="delay2_offset_ms", value=-0.4, at_s=5.0),
            Disturbance(quantity="supply_pressure_kpa", value=480.0, at_cycle=500, ramp_s=2.5),
        ),
        statistics=None,
        expectations=(
            Expectation(metric="max_ss_abs_error_mm", ref_mm=6.5, max=0.6),
            Expectation(metric="deadline_misses", max=0.0),
            Expectation(metric="zeta_o_final", min=0.9, max=1.3),
        ),
        source="custom.toml",
    )
    assert isinstance(scenario.rpm, float) and isinstance(scenario.control.close_deg, float), (
        "integers become floats"
    )


def test_custom_scenario_round_trips_through_json() -> None:
    scenario = parse_scenario(CUSTOM, source="custom.toml")
    document = json.loads(json.dumps(scenario.to_dict()))
    assert document["source"] == "custom.toml"
    assert document["reference"][0] == {"cycle": 80, "lift_mm": 8.0}, "unset optional values are left out"
    assert "statistics" not in document
    assert Scenario.from_dict(document) == scenario


def test_from_dict_is_as_strict_as_a_file() -> None:
    document = parse_scenario(CUSTOM).to_dict()
    document["control"]["lagms"] = 5.0
    with pytest.raises(ScenarioError, match=r"^<string>: \[control\] unknown key 'lagms'") as caught:
        Scenario.from_dict(document)
    assert (caught.value.key, caught.value.line) == ("lagms", None)


def test_minimal_scenario_gets_the_documented_defaults() -> None:
    scenario = parse_scenario('name = "minimal"\nrpm = 1200\n')
    assert (scenario.description, scenario.seed, scenario.oil_temp_c) == ("", 1, 40.0)
    assert (scenario.frame_ticks, scenario.noise) == (None, True)
    assert scenario.identification == Identification(cycles=60, lag_ms=5.0)
    assert scenario.control == Control(mode="closed", feedforward="first", lag_ms=5.0, timing_control=True)
    assert (scenario.references, scenario.disturbances, scenario.expectations) == ((), (), ())
    assert scenario.statistics is None
    assert scenario.cycles == 60 + 200, "identification plus 200 cycles"


def test_default_cycles_run_500_cycles_past_the_last_step() -> None:
    text = 'name = "x"\nrpm = 1200\n[[reference]]\ncycle = 60\nlift_mm = 9\n'
    text += "[[reference]]\ncycle = 700\nlift_mm = 6\n"
    assert parse_scenario(text).cycles == 1200


def test_default_cycles_hold_identification_settling_and_statistics() -> None:
    text = 'name = "x"\nrpm = 1200\n[identification]\ncycles = 30\n'
    text += "[statistics]\ncycles = 100\nsettle_cycles = 20\n"
    assert parse_scenario(text).cycles == 150


def test_load_scenario_reads_a_file(tmp_path: Path) -> None:
    path = tmp_path / "mine.toml"
    path.write_text(CUSTOM, encoding="utf-8")
    assert load_scenario(str(path)) == parse_scenario(CUSTOM, source=str(path))
    assert load_scenario(path).source == str(path)


def test_load_scenario_reports_a_missing_file_and_an_unknown_builtin(tmp_path: Path) -> None:
    missing = tmp_path / "absent.toml"
    with pytest.raises(ScenarioError, match="cannot read scenario file") as caught:
        load_scenario(str(missing))
    assert caught.value.source == str(missing)
    with pytest.raises(
        ScenarioError, match=r"unknown built-in scenario 'paper-steps-9000' \(built-ins: drive-profile, oil-ramp, oil-ramp-open"
    ):
        load_scenario("paper-steps-9000")


# --- strictness: every error names its key and line ------------------------------------


def test_render_is_valid() -> None:
    scenario = parse_scenario(render()[0])
    assert scenario.cycles == 260 and len(scenario.references) == 2


@pytest.mark.parametrize("section", SECTION_LABELS)
def test_unknown_key_reports_its_table_and_line(section: str) -> None:
    text, key_lines, _ = render({(section, "bogus_key"): "1"})
    error = error_of(text)
    assert_located(error, "bogus_key", key_lines[(section, "bogus_key")])
    assert f"{SECTION_LABELS[section]}unknown key 'bogus_key' (allowed: " in str(error)


def test_unknown_key_suggests_the_close_one() -> None:
    text, key_lines, _ = render({("control", "lagms"): "5.0"})
    error = error_of(text)
    assert_located(error, "lagms", key_lines[("control", "lagms")])
    assert "did you mean 'lag_ms'?" in str(error)
    assert "allowed: mode, feedforward, lag_ms, timing_control, open_deg, close_deg" in str(error)


def test_unknown_table_reports_its_header_line() -> None:
    text = render()[0] + "\n[controller]\nmode = 'open'\n"
    error = error_of(text)
    assert_located(error, "controller", text.count("\n") - 1)


@pytest.mark.parametrize(
    ("section", "key", "bad", "expected", "got"),
    [
        ("top", "seed", "true", "an integer", "boolean true"),
        ("top", "seed", "1.5", "an integer", "float 1.5"),
        ("top", "rpm", "true", "a number (float or integer)", "boolean true"),
        ("top", "rpm", '"1200"', "a number (float or integer)", "string '1200'"),
        ("top", "noise", "1", "a boolean (true or false)", "integer 1"),
        ("top", "name", "3", "a string", "integer 3"),
        ("identification", "cycles", "60.0", "an integer", "float 60.0"),
        ("control", "lag_ms", "false", "a number (float or integer)", "boolean false"),
        ("control", "timing_control", '"yes"', "a boolean (true or false)", "string 'yes'"),
        ("statistics", "groups", "[5]", "an integer", "array"),
        ("reference2", "lift_mm", "true", "a number (float or integer)", "boolean true"),
        ("disturbance", "value", '"hot"', "a number (float or integer)", "string 'hot'"),
        ("expect", "max", "{ a = 1 }", "a number (float or integer)", "table"),
    ],
)
def test_wrong_type_names_expected_and_got(section: str, key: str, bad: str, expected: str, got: str) -> None:
    text, key_lines, _ = render({(section, key): bad})
    error = error_of(text)
    assert_located(error, key, key_lines[(section, key)])
    assert f"{SECTION_LABELS[section]}'{key}' must be {expected}, got {got}" in str(error)


@pytest.mark.parametrize("key", ["identification", "control", "statistics"])
def test_a_table_written_as_a_value_is_a_type_error(key: str) -> None:
    error = error_of(f'name = "x"\nrpm = 1200\n{key} = 3\n')
    assert_located(error, key, 3)
    assert f"must be a table ([{key}]), got integer 3" in str(error)


def test_a_single_table_where_an_array_is_expected() -> None:
    error = error_of('name = "x"\nrpm = 1200\n\n[reference]\ncycle = 60\nlift_mm = 9\n')
    assert_located(error, "reference", 4)
    assert "must be an array of tables ([[reference]]), got table" in str(error)


@pytest.mark.parametrize(
    ("section", "key", "bad", "bounds"),
    [
        ("top", "seed", "-1", ">= 0"),
        ("top", "rpm", "499.9", "[500, 7000]"),
        ("top", "rpm", "7001", "[500, 7000]"),
        ("top", "oil_temp_c", "-31", "[-30, 150]"),
        ("top", "cycles", "0", "[1, 100000]"),
        ("top", "cycles", "100001", "[1, 100000]"),
        ("top", "frame_ticks", "2501", "[1, 2500]"),
        ("identification", "cycles", "0", "[1, 100000]"),
        ("identification", "lag_ms", "2.4", "[2.5, 8]"),
        ("control", "lag_ms", "8.01", "[2.5, 8]"),
        ("control", "open_deg", "720", "[0, 720)"),
        ("control", "close_deg", "-0.5", "[0, 720)"),
        ("statistics", "groups", "0", "[1, 100]"),
        ("statistics", "groups", "101", "[1, 100]"),
        ("statistics", "settle_cycles", "-1", "[0, 100000]"),
        ("reference1", "lift_mm", "11.6", "[0.5, 11.5]"),
        ("reference2", "lift_mm", "0.4", "[0.5, 11.5]"),
        ("reference2", "close_deg", "720.0", "[0, 720)"),
        ("disturbance", "at_cycle", "-1", ">= 0"),
        ("disturbance", "ramp_s", "-0.1", ">= 0"),
        ("expect", "ref_mm", "12", "[0.5, 11.5]"),
    ],
)
def test_out_of_range_gives_the_bounds(section: str, key: str, bad: str, bounds: str) -> None:
    text, key_lines, _ = render({(section, key): bad})
    error = error_of(text)
    assert_located(error, key, key_lines[(section, key)])
    assert f"is out of range (allowed: {bounds})" in str(error)


@pytest.mark.parametrize(("section", "key"), [("top", "rpm"), ("control", "lag_ms"), ("expect", "max")])
@pytest.mark.parametrize("bad", ["nan", "inf", "-inf"])
def test_non_finite_numbers_are_rejected(section: str, key: str, bad: str) -> None:
    text, key_lines, _ = render({(section, key): bad})
    error = error_of(text)
    assert_located(error, key, key_lines[(section, key)])
    assert "must be finite" in str(error) or "out of range" in str(error)


@pytest.mark.parametrize(
    ("section", "key"),
    [("control", "mode"), ("control", "feedforward"), ("disturbance", "quantity"), ("expect", "metric")],
)
def test_enumerations_list_their_choices(section: str, key: str) -> None:
    text, key_lines, _ = render({(section, key): '"nonsense"'})
    error = error_of(text)
    assert_located(error, key, key_lines[(section, key)])
    assert f"'{key}' = 'nonsense' is not one of: " in str(error)


@pytest.mark.parametrize("key", ["name", "rpm"])
def test_missing_top_level_key(key: str) -> None:
    error = error_of(render({("top", key): None})[0])
    assert_located(error, key, None)
    assert f"missing required key '{key}'" in str(error)


@pytest.mark.parametrize(
    ("section", "key"),
    [
        ("reference2", "cycle"),
        ("reference2", "lift_mm"),
        ("disturbance", "quantity"),
        ("disturbance", "value"),
        ("expect", "metric"),
    ],
)
def test_missing_key_in_an_array_element_points_at_its_header(section: str, key: str) -> None:
    text, _, header_lines = render({(section, key): None})
    error = error_of(text)
    assert_located(error, key, header_lines[section])
    assert f"{SECTION_LABELS[section]}missing required key '{key}'" in str(error)


def test_empty_name_is_rejected() -> None:
    text, key_lines, _ = render({("top", "name"): '"  "'})
    assert_located(error_of(text), "name", key_lines[("top", "name")])


def test_disturbance_with_both_starts() -> None:
    text, key_lines, _ = render({("disturbance", "at_s"): "10.0"})
    error = error_of(text)
    assert_located(error, "at_s", key_lines[("disturbance", "at_s")])
    assert "either 'at_cycle' or 'at_s', not both" in str(error)


def test_disturbance_with_no_start() -> None:
    text, _, header_lines = render({("disturbance", "at_cycle"): None})
    error = error_of(text)
    assert_located(error, "at_cycle", header_lines["disturbance"])
    assert "needs a start" in str(error)


@pytest.mark.parametrize("quantity", sorted(DISTURBANCE_BOUNDS))
def test_disturbance_value_is_bounded_by_its_quantity(quantity: str) -> None:
    low, high = DISTURBANCE_BOUNDS[quantity]
    for inside in (low, high, (low + high) / 2):
        text = render({("disturbance", "quantity"): f'"{quantity}"', ("disturbance", "value"): repr(inside)})[
            0
        ]
        assert parse_scenario(text).disturbances[0].value == inside
    for outside in (low - 0.01, high + 0.01):
        text, key_lines, _ = render(
            {("disturbance", "quantity"): f'"{quantity}"', ("disturbance", "value"): repr(outside)}
        )
        error = error_of(text)
        assert_located(error, "value", key_lines[("disturbance", "value")])
        assert f"for quantity '{quantity}' (allowed: [{low:g}, {high:g}])" in str(error)


def test_disturbance_after_the_end_of_the_run() -> None:
    text, key_lines, _ = render({("disturbance", "at_cycle"): "260"})
    error = error_of(text)
    assert_located(error, "at_cycle", key_lines[("disturbance", "at_cycle")])
    assert "past the end of the run (cycles = 260)" in str(error)


@pytest.mark.parametrize("cycle", ["50", "60"])
def test_references_must_be_strictly_increasing(cycle: str) -> None:
    text, key_lines, _ = render({("reference2", "cycle"): cycle})
    error = error_of(text)
    assert_located(error, "cycle", key_lines[("reference2", "cycle")])
    assert "[[reference]] #2 'cycle' = " in str(error)
    assert "sorted by cycle, strictly increasing" in str(error)


def test_reference_inside_identification() -> None:
    text, key_lines, _ = render({("reference1", "cycle"): "59"})
    error = error_of(text)
    assert_located(error, "cycle", key_lines[("reference1", "cycle")])
    assert "falls inside identification" in str(error)


def test_reference_after_the_end_of_the_run() -> None:
    text, key_lines, _ = render({("top", "cycles"): "300", ("reference2", "cycle"): "300"})
    error = error_of(text)
    assert_located(error, "cycle", key_lines[("reference2", "cycle")])
    assert "past the end of the run (cycles = 300)" in str(error)


def test_statistics_run_too_short() -> None:
    text, key_lines, _ = render({("top", "cycles"): "259"})
    error = error_of(text)
    assert_located(error, "cycles", key_lines[("top", "cycles")])
    assert "= 60 + 0 + 200 = 260" in str(error)


def test_expectation_needs_a_bound() -> None:
    text, _, header_lines = render({("expect", "max"): None})
    error = error_of(text)
    assert_located(error, "max", header_lines["expect"])
    assert "needs 'max', 'min' or both" in str(error)


def test_expectation_min_above_max() -> None:
    text, key_lines, _ = render({("expect", "min"): "0.6"})
    assert_located(error_of(text), "min", key_lines[("expect", "min")])


@pytest.mark.parametrize("metric", RUN_METRICS)
def test_run_metrics_take_no_reference_level(metric: str) -> None:
    text, key_lines, _ = render({("expect", "metric"): f'"{metric}"', ("expect", "ref_mm"): "9.0"})
    error = error_of(text)
    assert_located(error, "ref_mm", key_lines[("expect", "ref_mm")])
    assert f"does not apply to the run metric '{metric}'" in str(error)


@pytest.mark.parametrize("metric", LEVEL_METRICS)
def test_level_metrics_need_a_scheduled_level(metric: str) -> None:
    assert parse_scenario(render({("expect", "metric"): f'"{metric}"', ("expect", "ref_mm"): "7"})[0])
    text, key_lines, _ = render({("expect", "metric"): f'"{metric}"', ("expect", "ref_mm"): "8.0"})
    error = error_of(text)
    assert_located(error, "ref_mm", key_lines[("expect", "ref_mm")])
    assert "is not a reference level of this scenario (levels: 7, 9)" in str(error)


def test_toml_syntax_error_gives_tomllibs_message_and_line() -> None:
    text = render()[0].replace('mode = "closed"', 'mode = "closed')
    error = error_of(text)
    assert error.line == text.split("\n").index('mode = "closed') + 1
    assert error.key == ""
    assert str(error).startswith(f"s.toml:{error.line}: TOML syntax error: ")
    assert f"(at line {error.line}, column" in str(error)


# --- line numbers where the text is tricky ---------------------------------------------


def test_lines_inside_multi_line_strings_are_not_keys() -> None:
    decoy = 'name = "x"\ndescription = """\n[control]\nbogus_key = 1\n"""\n'
    # A scanner fooled by the string would see [control] at line 3 and bogus_key at line 4.
    assert_located(error_of(decoy + "rpm = 1200\n[control]\nbogus_key = 2\n"), "bogus_key", 8)
    literal = "name = 'x'\nnotes = '''\nrpm = 1\n[[reference]]\n'''\n"
    assert_located(error_of(literal), "notes", 2)


def test_lines_inside_multi_line_arrays_are_not_headers() -> None:
    text = 'name = "x"\nrpm = 1200\n[identification]\nlag_ms = [\n  [1],\n]\nbogus_key = 1\n'
    # A scanner taking "[1]" for a header would put bogus_key in table "1".
    error = error_of(text)
    assert_located(error, "bogus_key", 7)
    assert "[identification] unknown key 'bogus_key'" in str(error)


def test_dotted_and_inline_keys_are_located() -> None:
    dotted = 'name = "x"\nrpm = 1200\n\ncontrol.lag_ms = 5\ncontrol.lagms = 5\n'
    assert_located(error_of(dotted), "lagms", 5)
    inline = 'name = "x"\nrpm = 1200\nidentification = { cycles = 60, lagms = 5 }\n'
    assert_located(error_of(inline), "lagms", 3)
    quoted = 'name = "x"\nrpm = 1200\n[ "control" ]\n"lag ms" = 5\n'
    assert_located(error_of(quoted), "lag ms", 4)


def test_sub_table_header_is_located() -> None:
    text = 'name = "x"\nrpm = 1200\n[[reference]]\ncycle = 60\nlift_mm = 9\n'
    text += "[[reference]]\ncycle = 70\nlift_mm = 9\n[reference.shape]\nx = 1\n"
    error = error_of(text)
    assert_located(error, "shape", 9)
    assert "[[reference]] #2 unknown key 'shape'" in str(error)


def test_windows_line_endings() -> None:
    text, key_lines, _ = render({("control", "lagms"): "5"})
    assert_located(error_of(text.replace("\n", "\r\n")), "lagms", key_lines[("control", "lagms")])


# --- overrides -------------------------------------------------------------------------


def test_with_overrides_sets_the_seed() -> None:
    scenario = load_scenario("paper-steps-1200")
    seeded = scenario.with_overrides(seed=7)
    assert seeded.seed == 7
    assert seeded == dataclasses.replace(scenario, seed=7)
    assert scenario.seed == 1, "the original is unchanged"
    assert scenario.with_overrides() == scenario


def test_with_overrides_shortens_a_step_run() -> None:
    short = load_scenario("paper-steps-1200").with_overrides(cycles=600)
    assert short.cycles == 600
    assert [(step.cycle, step.lift_mm) for step in short.references] == [(60, 9.3), (560, 6.0)]
    assert {(e.metric, e.ref_mm) for e in short.expectations} == {
        ("cycles_to_within_0p5mm", 6.0),
        ("max_ss_abs_error_mm", 9.3),
        ("max_ss_abs_error_mm", 6.0),
        ("zeta_o_cycles_to_90pct", None),
        ("zeta_c_cycles_to_90pct", None),
    }, "bars on levels no longer reached are dropped"


def test_with_overrides_shrinks_the_statistics_window() -> None:
    scenario = load_scenario("paper-cl-1200")
    assert scenario.with_overrides(cycles=150).statistics == Statistics(groups=5, cycles=50, settle_cycles=40)
    longer = scenario.with_overrides(cycles=1000)
    assert (longer.cycles, longer.statistics) == (1000, scenario.statistics)


def test_with_overrides_drops_disturbances_after_the_end() -> None:
    assert load_scenario("warmup").with_overrides(cycles=100).disturbances == ()
    assert len(load_scenario("warmup").with_overrides(cycles=101).disturbances) == 1
    # by time: 400 cycles last at most 40 s (at 1200 r/min, the slowest): the step at 40 s is never reached
    steps = load_scenario("speed-steps")
    assert [d.at_s for d in steps.with_overrides(cycles=400).disturbances] == [d.at_s for d in steps.disturbances
                                                                              if d.at_s < 40.0]
    assert len(steps.with_overrides(cycles=400).disturbances) == len(steps.disturbances) - 1
    # a speed profile that starts in the run is kept whole: its next point shapes the ramp under way
    profile = load_scenario("drive-profile")
    assert profile.with_overrides(cycles=100).speed == profile.speed


@pytest.mark.parametrize(
    ("overrides", "key", "message"),
    [
        ({"seed": -1}, "seed", "'seed' = -1 is out of range (allowed: >= 0)"),
        ({"seed": True}, "seed", "'seed' must be an integer, got boolean true"),
        ({"cycles": 0}, "cycles", "'cycles' = 0 is out of range (allowed: [1, 100000])"),
        ({"cycles": 2.5}, "cycles", "'cycles' must be an integer, got float 2.5"),
        (
            {"cycles": 100},
            "cycles",
            "leaves no statistics cycles after identification and settling (100 cycles)",
        ),
    ],
)
def test_with_overrides_rejects_bad_values(overrides: dict, key: str, message: str) -> None:
    with pytest.raises(ScenarioError) as caught:
        load_scenario("paper-cl-1200").with_overrides(**overrides)
    assert caught.value.key == key
    assert str(caught.value).startswith("<builtin:paper-cl-1200>: ")
    assert message in str(caught.value)


# --- docs/scenarios.md ----------------------------------------------------------------

DOCS = Path(__file__).resolve().parents[1] / "docs" / "scenarios.md"


def test_the_documented_example_is_valid() -> None:
    text = DOCS.read_text(encoding="utf-8")
    example = text.split("```toml\n", 1)[1].split("```", 1)[0]
    scenario = parse_scenario(example, source="example.toml")
    assert scenario.name == "supply-sag-3000"
    assert len(scenario.references) == 2 and len(scenario.disturbances) == 2


def test_every_key_quantity_and_metric_is_documented() -> None:
    text = DOCS.read_text(encoding="utf-8")
    records = (Identification, Control, ReferenceStep, Disturbance, Statistics, Expectation)
    keys = {field.name for record in records for field in dataclasses.fields(record)}
    keys |= set(parse_scenario(CUSTOM).to_dict()) - {"source"}
    names = keys | set(DISTURBANCE_BOUNDS) | set(LEVEL_METRICS) | set(RUN_METRICS) | set(builtin_names())
    spellings = ("`{}`", "`[{}]`", "`[[{}]]`")
    missing = sorted(name for name in names if not any(form.format(name) in text for form in spellings))
    assert not missing


# --- properties ------------------------------------------------------------------------

DECOY_LINES = [
    "[control]",
    "[[reference]]",
    "[statistics]",
    "bogus_key = 0",
    "rpm = 3",
    "name = 'decoy'",
    "free text",
]
TEXT = st.characters(blacklist_categories=("Cs", "Cc"))


def finite(low: float, high: float) -> st.SearchStrategy[float]:
    return st.floats(low, high, allow_nan=False, allow_infinity=False)


def optional(strategy: st.SearchStrategy) -> st.SearchStrategy:
    return st.none() | strategy


def drop_none(table: dict) -> dict:
    return {key: value for key, value in table.items() if value is not None}


@st.composite
def scenario_documents(draw: st.DrawFn) -> dict:
    """Valid scenario dicts in the file layout, covering every key."""
    identification = drop_none({"cycles": draw(st.integers(1, 100)), "lag_ms": draw(finite(2.5, 8.0)),
                                "mras_gain": draw(optional(finite(0.01, 1.0)))})
    angle = optional(finite(0.0, 719.9))
    cycles_of_steps = sorted(
        draw(st.lists(st.integers(identification["cycles"], 3000), unique=True, max_size=4))
    )
    references = [
        drop_none(
            {
                "cycle": c,
                "lift_mm": draw(finite(0.5, 11.5)),
                "open_deg": draw(angle),
                "close_deg": draw(angle),
            }
        )
        for c in cycles_of_steps
    ]
    statistics = draw(
        optional(
            st.fixed_dictionaries(
                {
                    "groups": st.integers(1, 9),
                    "cycles": st.integers(1, 500),
                    "settle_cycles": st.integers(0, 99),
                }
            )
        )
    )
    needed = 1 + (references[-1]["cycle"] if references else 0)
    if statistics is not None:
        needed = max(needed, identification["cycles"] + statistics["settle_cycles"] + statistics["cycles"])
    cycles = draw(st.integers(needed, needed + 1000))
    disturbances = []
    for quantity in draw(st.lists(st.sampled_from(sorted(DISTURBANCE_BOUNDS)), max_size=3)):
        start = draw(st.sampled_from(["at_cycle", "at_s"]))
        disturbances.append(
            {
                "quantity": quantity,
                "value": draw(finite(*DISTURBANCE_BOUNDS[quantity])),
                # before the end of the run at any speed (7000 r/min is the fastest)
                start: draw(st.integers(0, cycles - 1)) if start == "at_cycle" else draw(
                    finite(0.0, 0.999 * cycles * 120.0 / 7000.0)),
                "ramp_s": draw(finite(0.0, 100.0)),
            }
        )
    expectations = []
    for metric in draw(st.lists(st.sampled_from(LEVEL_METRICS + RUN_METRICS), max_size=4)):
        bound_a, bound_b = sorted(draw(st.lists(finite(-1e6, 1e6), min_size=2, max_size=2)))
        kept = draw(st.sampled_from([("min", "max"), ("min",), ("max",)]))
        expectation = {
            "metric": metric,
            **{name: value for name, value in (("min", bound_a), ("max", bound_b)) if name in kept},
        }
        if metric in LEVEL_METRICS and references and draw(st.booleans()):
            expectation["ref_mm"] = draw(st.sampled_from(references))["lift_mm"]
        expectations.append(expectation)
    document = {
        "name": draw(st.from_regex(NAME_PATTERN, fullmatch=True)),
        "description": draw(
            st.text(TEXT, max_size=30)
            | st.lists(st.sampled_from(DECOY_LINES), min_size=2, max_size=6).map("\n".join)
        ),
        "seed": draw(st.integers(0, 2**63 - 1)),
        "rpm": draw(finite(500.0, 7000.0)),
        "oil_temp_c": draw(finite(-30.0, 150.0)),
        "cycles": cycles,
        "frame_ticks": draw(st.integers(1, 2500)),
        "noise": draw(st.booleans()),
        "identification": identification,
        "control": drop_none(
            {
                "mode": draw(st.sampled_from(["closed", "open"])),
                "feedforward": draw(st.sampled_from(["exact", "first"])),
                "lag_ms": draw(finite(2.5, 8.0)),
                "timing_control": draw(st.booleans()),
                "open_deg": draw(angle),
                "close_deg": draw(angle),
            }
        ),
        "reference": references,
        "disturbance": disturbances,
        "expect": expectations,
    }
    if statistics is not None:
        document["statistics"] = statistics
    return document


def toml_value(value: object) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        # Multi-line strings are written literally so that the line index must skip them.
        return f'"""{value}"""' if "\n" in value else json.dumps(value, ensure_ascii=False)
    return repr(value)


def to_toml(document: dict) -> tuple[str, dict[tuple, int]]:
    """Write a scenario dict as TOML; return the text and the line of every key and header."""
    lines: list[str] = []
    line_of: dict[tuple, int] = {}

    def write_keys(table: tuple, values: dict) -> None:
        for key, value in values.items():
            line_of[(*table, key)] = len(lines) + 1
            lines.extend(f"{json.dumps(key)} = {toml_value(value)}".split("\n"))

    write_keys(
        (),
        {
            key: value
            for key, value in document.items()
            if not isinstance(value, (dict, list)) and key != "source"
        },
    )
    for name in ("identification", "control", "statistics"):
        if name in document:
            lines.append(f"[{name}]")
            line_of[(name,)] = len(lines)
            write_keys((name,), document[name])
    for name in ("reference", "disturbance", "expect"):
        for index, item in enumerate(document[name]):
            lines.append(f"[[{name}]]")
            line_of[(name, index)] = len(lines)
            write_keys((name, index), item)
    return "\n".join(lines) + "\n", line_of


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(scenario_documents())
def test_valid_scenarios_round_trip_through_toml_and_json(document: dict) -> None:
    scenario = Scenario.from_dict(document)
    assert Scenario.from_dict(json.loads(json.dumps(scenario.to_dict()))) == scenario
    text, _ = to_toml(scenario.to_dict())
    assert parse_scenario(text, source="<dict>") == scenario


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(scenario_documents(), st.data())
def test_an_unknown_key_is_located_in_any_table(document: dict, data: st.DataObject) -> None:
    text, line_of = to_toml(document)
    tables = [()] + [
        path
        for path in line_of
        if (len(path) == 1 and path[0] in ("identification", "control", "statistics"))
        or (len(path) == 2 and isinstance(path[1], int))
    ]
    table = data.draw(st.sampled_from(tables))
    insert_after = line_of.get(table, 0)
    lines = text.split("\n")
    lines.insert(insert_after, "bogus_key = 1")
    with pytest.raises(ScenarioError) as caught:
        parse_scenario("\n".join(lines), source="s.toml")
    assert (caught.value.key, caught.value.line) == ("bogus_key", insert_after + 1)


WRONG_VALUES = {bool: 1, int: 1.5, float: '"x"', str: 7}


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(scenario_documents(), st.data())
def test_a_wrong_type_is_located_at_its_key(document: dict, data: st.DataObject) -> None:
    text, line_of = to_toml(document)
    keys = [
        path
        for path in line_of
        if isinstance(path[-1], str)
        and not (len(path) == 1 and path[0] in ("identification", "control", "statistics"))
    ]
    path = data.draw(st.sampled_from(keys))
    line = line_of[path]
    current = document
    for part in path:
        current = current[part]
    wrong = WRONG_VALUES[
        str if isinstance(current, str) else bool if isinstance(current, bool) else type(current)
    ]
    lines = text.split("\n")
    lines[line - 1] = f"{json.dumps(path[-1])} = {wrong}"
    if isinstance(current, str) and "\n" in current:
        del lines[line : line + current.count("\n")]
    with pytest.raises(ScenarioError) as caught:
        parse_scenario("\n".join(lines), source="s.toml")
    assert (caught.value.key, caught.value.line) == (path[-1], line)
    assert " must be " in str(caught.value)


FRAGMENTS = st.sampled_from(
    [
        "[identification]",
        "[control]",
        "[statistics]",
        "[[reference]]",
        "[[disturbance]]",
        "[[expect]]",
        "[other]",
        'name = "x"',
        "rpm = 1200",
        "rpm = true",
        "cycles = 10",
        "cycle = 60",
        "cycle = 10",
        "lift_mm = 9",
        'quantity = "rpm"',
        "value = 3000",
        "at_cycle = 5",
        "at_s = 1.0",
        'metric = "rtf"',
        "max = 2",
        "min = 3",
        "ref_mm = 9",
        'mode = "open"',
        "lag_ms = 9",
        "groups = 0",
        "x = [",
        "]",
        '"""',
        "a.b = 1",
        "= 1",
        "#",
    ]
)


@settings(max_examples=300, deadline=None)
@given(st.lists(FRAGMENTS, max_size=25).map("\n".join) | st.text(max_size=200))
def test_any_text_gives_a_scenario_or_a_scenario_error(text: str) -> None:
    try:
        parse_scenario(text, source="s.toml")
    except ScenarioError as error:
        assert error.line is None or 1 <= error.line <= text.count("\n") + 1
        assert error.key == "" or repr(error.key) in str(error)
