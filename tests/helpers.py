"""Helpers shared by the integration tests."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from common.messages import Header, SolenoidSchedule
from common.scenario import Scenario, parse_scenario

SHORT = """
name = "short-steps"
rpm = {rpm}
cycles = {cycles}
[identification]
cycles = 60
[[reference]]
cycle = 60
lift_mm = 9.0
[[reference]]
cycle = {step}
lift_mm = 7.0
"""


def short_scenario(tmp_path: Path, rpm: int = 1200, cycles: int = 90) -> tuple[Scenario, list[str]]:
    """A short closed-loop scenario in a file: 60 identification cycles, 9 mm, then a step to 7 mm."""
    text = SHORT.format(rpm=rpm, cycles=cycles, step=max(cycles - 15, 61))
    path = tmp_path / f"short-{rpm}.toml"
    path.write_text(text)
    return parse_scenario(text, str(path)), ["--scenario", str(path)]


def assert_same_columns(a: dict, b: dict) -> None:
    """Per-cycle columns equal bit for bit (NaN equal to NaN)."""
    assert a.keys() == b.keys()
    for name in a:
        x, y = a[name], b[name]
        if x.dtype.kind == "f":
            assert np.array_equal(x, y, equal_nan=True), name
        else:
            assert np.array_equal(x, y), name


def solenoid_schedule(ticks, channels, levels, cycle: int = 0, horizon: int = 0) -> SolenoidSchedule:
    """A schedule of solenoid edges (tick, channel, level), as CPU2 sends the plant."""
    return SolenoidSchedule(header=Header(sender="test"), cycle=cycle, edge_tick=np.array(ticks, dtype=np.int64),
                            channel=np.array(channels, dtype=np.int8), level=np.array(levels, dtype=np.int8),
                            horizon_tick=horizon)
