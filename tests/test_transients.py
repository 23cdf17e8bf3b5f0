"""Engine transients: crank-angle outputs and a lockstep horizon that hold for any speed profile."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common.scenario import parse_scenario
from common.timebase import cycle_period_s
from helpers import HOW_IT_RAN, report_in
from valvebench.report import compute_report
from valvebench.runner import run_inproc

SPEED_BOUNDS = (500, 7000)
SHORTEST_RUN_CYCLES = 90
FIRST_POINT_BEFORE_S = SHORTEST_RUN_CYCLES * cycle_period_s(SPEED_BOUNDS[1])
"""A profile's first point comes before this: within a run of `SHORTEST_RUN_CYCLES` at the top speed (1.54 s)."""

PROFILE = """
name = "profile"
rpm = {rpm0}
cycles = {cycles}
[identification]
cycles = 30
[[reference]]
cycle = 30
lift_mm = 8.0
{points}
"""


@st.composite
def speed_profiles(draw: st.DrawFn) -> tuple[int, list[tuple[float, int]]]:
    """A start speed and a table of (time, speed): ramps and steps (two points 40 µs apart), both ways."""
    rpm0 = draw(st.integers(*SPEED_BOUNDS))
    points: list[tuple[float, int]] = []
    # the first point lies within the shortest run made of it: one past the run's end is a bad
    # scenario the parser refuses (3.0 s drawn with 90 cycles at 3600 r/min, 3.0 s long, failed CI)
    t_s = draw(st.floats(0.5, FIRST_POINT_BEFORE_S, exclude_max=True))
    for _ in range(draw(st.integers(1, 5))):
        target = draw(st.integers(*SPEED_BOUNDS))
        if draw(st.booleans()):  # a step: the previous speed up to t, the new one a tick later
            previous = points[-1][1] if points else rpm0
            points += [(t_s, previous), (t_s + 40e-6, target)]
        else:  # a ramp of 0.1 to 3 s: up to 65 000 r/min per second
            points.append((t_s, points[-1][1] if points else rpm0))
            t_s += draw(st.floats(0.1, 3.0))
            points.append((t_s, target))
        t_s += draw(st.floats(0.05, 1.5))
    return rpm0, points


def scenario_text(rpm0: int, points: list[tuple[float, int]], cycles: int) -> str:
    table = "".join(f"\n[[speed]]\nat_s = {t_s!r}\nrpm = {rpm}\n" for t_s, rpm in points)
    return PROFILE.format(rpm0=rpm0, cycles=cycles, points=table)


def run_text(text: str) -> dict:
    scenario = parse_scenario(text, source="<profile>")
    result = run_inproc(scenario)
    return compute_report(result.cycles, scenario, {**result.run_info(), "seed": scenario.seed})


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(speed_profiles())
def test_no_speed_profile_makes_a_lockstep_run_miss_a_deadline(profile) -> None:
    rpm0, points = profile
    report = run_text(scenario_text(rpm0, points, cycles=150))
    assert report["deadline_misses"] == 0 and report["n_cycles"] == 150


def test_500_to_7000_rpm_in_2_s_and_back_misses_nothing() -> None:
    points = [(4.0, 500), (6.0, 7000), (7.0, 7000), (9.0, 500)]
    report = run_text(scenario_text(500, points, cycles=240))
    assert report["deadline_misses"] == 0 and report["interlock_trips"] == 0
    assert report["levels"][0]["n_invalid_cycles"] == 0


def zenoh_report(tmp_path: Path, text: str, name: str) -> dict:
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    out = tmp_path / name
    done = subprocess.run([sys.executable, "-m", "valvebench.cli", "run", str(path), "--transport", "zenoh",
                           "--no-rrd", "--no-plots", "--no-progress", "--out", str(out)], capture_output=True,
                          text=True, timeout=600)
    assert done.returncode in (0, 1), done.stdout + done.stderr
    return json.loads((out / "report.json").read_text())


@settings(max_examples=2, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(speed_profiles())
def test_a_speed_profile_gives_the_same_report_in_process_and_over_zenoh(tmp_path: Path, profile) -> None:
    rpm0, points = profile
    text = scenario_text(rpm0, points, cycles=SHORTEST_RUN_CYCLES)
    here = run_text(text)
    there = zenoh_report(tmp_path, text, f"z{abs(hash(text)) % 10**8}")
    for report in (here, there):
        for key in (*HOW_IT_RAN, "versions", "seed"):
            report.pop(key, None)
        report["scenario"].pop("source")  # a file there, a string here
    assert there == here
    assert there["deadline_misses"] == 0


@pytest.mark.parametrize("name", ["speed-ramp", "speed-steps"])
def test_the_built_in_speed_scenarios_give_the_same_report_in_process_and_over_zenoh(tmp_path: Path,
                                                                                    name: str) -> None:
    reports = []
    for transport in ("inproc", "zenoh"):
        out = tmp_path / transport
        done = subprocess.run([sys.executable, "-m", "valvebench.cli", "run", name, "--transport", transport,
                               "--no-rrd", "--no-plots", "--no-progress", "--out", str(out), "--cycles", "400"],
                              capture_output=True, text=True, timeout=900)
        assert done.returncode == 0, done.stdout + done.stderr
        reports.append(report_in(out))
    assert reports[0] == reports[1]
    assert reports[0]["deadline_misses"] == 0 and np.isfinite(reports[0]["levels"][0]["max_ss_open_error_deg"])


LIVE_SCENARIO = """
name = "live-ramp"
rpm = 1500
[identification]
cycles = 30
[control]
open_deg = 40.0
close_deg = 320.0
[[reference]]
cycle = 30
lift_mm = 9.0
"""


def _status(args: list[str]) -> dict:
    done = subprocess.run([sys.executable, "-m", "valvebench.cli", "status", "--json", "--wait", "1.5", *args],
                          capture_output=True, text=True, timeout=60)
    return json.loads(done.stdout) if done.returncode == 0 else {}


def _wait_for(condition, timeout_s: float) -> bool:
    """Poll ``condition()`` (each poll listens to the bench for 1.5 s) until true or ``timeout_s``."""
    import time

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
    return False


def test_a_live_speed_ramp_on_a_realtime_bench_misses_nothing(tmp_path: Path) -> None:
    from valvebench.zenoh_run import free_ports

    scenario = tmp_path / "live.toml"
    scenario.write_text(LIVE_SCENARIO)
    base = free_ports(3, contiguous=True)[0]
    bench = ["--bench-id", "liveramp"]
    connect = [a for port in range(base, base + 3) for a in ("--connect", f"tcp/127.0.0.1:{port}")]
    up = subprocess.Popen([sys.executable, "-m", "valvebench.cli", "up", *bench, "--port-base", str(base),
                           "--logs", str(tmp_path / "logs"), "--scenario", str(scenario), "--no-viewer"],
                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        def closed_loop() -> bool:
            return bool(_status(bench + connect).get("last_command", {}).get("closed_loop"))

        assert _wait_for(closed_loop, 120.0), "the bench never reached closed loop"
        done = subprocess.run([sys.executable, "-m", "valvebench.cli", "inject", "engine-speed", "4500", "--ramp",
                               "10s", *bench, *connect], capture_output=True, text=True, timeout=60)
        assert done.returncode == 0 and "plant: applied" in done.stdout, done.stdout + done.stderr

        def at_speed() -> bool:
            plant = _status(bench + connect).get("stats", {}).get("plant", {}).get("values", {})
            return (plant.get("rpm") or 0.0) >= 4500.0 - 1e-6

        assert _wait_for(at_speed, 90.0), "the engine never reached 4500 r/min"
        frames = _status(bench + connect)["stats"]["plant"]["values"]["frame_ms"]
        assert frames == pytest.approx(1.32), "frames of 36° of crank: 4 ms at 1500 r/min, 1.32 ms at 4500"
        stats: dict = {}

        def every_service_reported() -> bool:
            stats.update(_status(bench + connect).get("stats", {}))
            return {"plant", "cpu2", "cpu1"} <= stats.keys()

        assert _wait_for(every_service_reported, 30.0)
        misses = stats["plant"]["counters"].get("late_edges", 0) + stats["cpu2"]["counters"].get("late_commands", 0)
        assert misses == 0
        assert stats["cpu1"]["counters"]["events"] > 300  # the ramp alone is ~450 events
    finally:
        up.terminate()
        up.wait(timeout=60)
