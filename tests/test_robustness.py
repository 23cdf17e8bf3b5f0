"""Nothing hangs, nothing is orphaned, nothing is lost (issue 11), through the real CLI and
real processes: unreachable routers, signals at every stage, a killed runner, outputs that
cannot be written, a second bench on the same ports, bad endpoints, exit codes."""

from __future__ import annotations

import contextlib
import json
import os
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from valvebench.zenoh_run import free_ports

from helpers import alive, processes_with, wait_until

PYTHON = sys.executable
SERVICE_MODULES = ("services.plant_bench", "services.cpu2_fast", "services.cpu1_event")


def cli(*args: str, timeout: float = 120, **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run([PYTHON, "-m", "valvebench.cli", *args], capture_output=True, text=True, timeout=timeout,
                          **kwargs)


def unused_endpoint() -> str:
    """A loopback endpoint nothing listens on."""
    return f"tcp/127.0.0.1:{free_ports(1)[0]}"


def assert_clear_error(result: subprocess.CompletedProcess, *fragments: str) -> None:
    """An error for the user: no traceback, the fragments said on stderr."""
    assert "Traceback" not in result.stderr + result.stdout, result.stderr
    for fragment in fragments:
        assert fragment in result.stderr, (fragment, result.stderr)


def logs_say(folder: Path, names: tuple[str, ...], text: str) -> bool:
    for name in names:
        path = folder / f"{name}.log"
        if not path.exists() or text not in path.read_text(errors="replace"):
            return False
    return True


@pytest.fixture(autouse=True)
def _no_stray_processes():
    """Whatever this session's tests started and left running is killed after each test."""
    yield
    for pid in processes_with("services.") + processes_with("valvebench.cli"):
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)


# -- a jittered link keeps the order of what it carries --------------------------------------


def test_jitter_on_the_frame_link_delays_frames_but_keeps_them_in_order_and_events_valid(tmp_path: Path) -> None:
    """`inject link-jitter 1 --topic frame` made CPU2 count ten thousand plant restarts
    and every event invalid: a jittered link reordered the frames."""
    from valvebench.operator import collect_events, gather_status, open_operator

    base = free_ports(1)[0]
    connect = [a for p in range(base, base + 3) for a in ("--connect", f"tcp/127.0.0.1:{p}")]
    up = subprocess.Popen([PYTHON, "-m", "valvebench.cli", "up", "--bench-id", "jitter", "--port-base", str(base),
                           "--logs", str(tmp_path), "--scenario", "paper-cl-5000", "--no-viewer"],
                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    bus = None
    try:
        bus = open_operator("jitter", tuple(connect[1::2]))
        assert wait_until(lambda: {"plant", "cpu2", "cpu1"} <= bus.alive(), 90)
        assert wait_until(lambda: any(e.valid for e, _ in collect_events(bus, 1.0)), 60)
        applied = cli("inject", "link-jitter", "1", "--topic", "frame", "--bench-id", "jitter", *connect)
        assert applied.returncode == 0 and "plant: applied" in applied.stdout, applied.stdout + applied.stderr
        before = gather_status(bus, 1.5)["stats"]["cpu2"]["counters"]
        events = collect_events(bus, 5.0)
        after = gather_status(bus, 1.5)["stats"]["cpu2"]["counters"]
    finally:
        if bus is not None:
            bus.close()
        up.send_signal(signal.SIGTERM)
        up.wait(timeout=30)
    assert after.get("plant_restarts", 0) == 0
    assert after.get("frames_late", 0) == 0  # delivered in order
    assert after.get("frames_lost", 0) == before.get("frames_lost", 0)
    assert len(events) > 100 and sum(e.valid for e, _ in events) >= 0.9 * len(events)


def test_a_delay_line_keeps_each_lane_in_order_whatever_the_delays() -> None:
    import numpy as np

    from common.link_faults import DelayLine

    rng = np.random.default_rng(3)
    line = DelayLine()
    out: list[tuple[str, int]] = []
    try:
        for k in range(300):
            lane = "ab"[k % 2]
            line.after(float(rng.uniform(0.0, 0.02)), lambda lane=lane, k=k: out.append((lane, k)), lane=lane)
        assert wait_until(lambda: len(out) == 300, 30)
    finally:
        line.close()
    for lane in "ab":
        sent = [k for k in range(300) if "ab"[k % 2] == lane]
        assert [k for name, k in out if name == lane] == sent
    assert out != sorted(out, key=lambda item: item[1])  # the lanes themselves do not wait for each other


def test_a_jittered_topic_arrives_in_order_even_once_the_jitter_is_cleared() -> None:
    """Over real Zenoh sessions: commands published under 5 ms of jitter, then without it
    while some are still held, arrive in the order they were published."""
    from common.bus import ZenohBus
    from common.messages import EventCommand, Header
    from common.zenoh_conf import ZenohOptions

    port = free_ports(1)[0]
    listener = ZenohBus.open(ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",)), "order", "cpu2")
    talker = ZenohBus.open(ZenohOptions(connect=(f"tcp/127.0.0.1:{port}",)), "order", "cpu1")
    got: list[int] = []

    def command(cycle: int) -> EventCommand:
        return EventCommand(header=Header(seq=cycle, sender="cpu1"), cycle=cycle, sol1_on_deg=10.0, lag_s=5e-3,
                            sol1_off_deg=300.0, closed_loop=True, ref_lift_m=8e-3, lift_error_m=0.0, lag_ff_s=5e-3,
                            lag_p_s=0.0, lag_i_s=0.0)

    try:
        listener.join(("command",), {"command": lambda m: got.append(m.cycle)})
        assert wait_until(lambda: (talker.publish("command", command(10_000)), bool(got))[1], 10, 0.05)
        talker.faults.set("link_jitter_ms:command", 5.0)
        for cycle in range(200):
            talker.publish("command", command(cycle))
            if cycle == 150:
                talker.faults.clear("link_jitter_ms:command")
            time.sleep(0.0005)
        assert wait_until(lambda: len([c for c in got if c < 200]) >= 200, 20)
    finally:
        talker.close()
        listener.close()
    assert [c for c in got if c < 200] == list(range(200))


