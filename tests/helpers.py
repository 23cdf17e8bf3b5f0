"""Helpers shared by the integration tests."""

from __future__ import annotations

import os
import re
import time
from pathlib import Path

import numpy as np

from common.messages import EventEstimates, Header, SolenoidSchedule
from common.params import ActuatorParams
from common.scenario import Scenario, parse_scenario
from common.timebase import TICK_S, cycle_period_s

CLOSED_9MM = """
name = "{name}"
rpm = {rpm}
oil_temp_c = {oil_temp_c}
cycles = {cycles}
[identification]
cycles = 60
[[reference]]
cycle = 60
lift_mm = 9.0
{extra}
"""


def closed_loop_9mm(name: str, rpm: float = 1200, oil_temp_c: float = 40, cycles: int = 340, extra: str = "") -> str:
    """A scenario's text: 60 identification cycles, then closed loop at 9 mm; ``extra`` TOML appended."""
    return CLOSED_9MM.format(name=name, rpm=rpm, oil_temp_c=oil_temp_c, cycles=cycles, extra=extra)


def short_steps(rpm: float = 1200, cycles: int = 90, step: int = 75, extra: str = "") -> str:
    """A short closed-loop scenario's text: 60 identification cycles, 9 mm, then 7 mm from cycle ``step``."""
    return closed_loop_9mm("short-steps", rpm, cycles=cycles, extra=f"[[reference]]\ncycle = {step}\nlift_mm = 7.0\n{extra}")


def short_scenario(tmp_path: Path, rpm: int = 1200, cycles: int = 90) -> tuple[Scenario, list[str]]:
    """`short_steps` in a file, the step 15 cycles before the end."""
    text = short_steps(rpm, cycles, max(cycles - 15, 61))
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


# -- processes ------------------------------------------------------------------------------

# every process this test session starts carries this mark, so a test can tell its own
# services from a bench someone else runs on the machine (which it must not touch)
SESSION_MARK = ("PYTEST_VALVEBENCH_SESSION", str(os.getpid()))
os.environ[SESSION_MARK[0]] = SESSION_MARK[1]


def started_by_this_session(pid: int) -> bool:
    """Marked by its environment as it began; or forked by a fork server so marked (a lockstep
    service, `valvebench.service_processes`, writes its title over where its environment was)."""
    if _marked(pid):
        return True
    try:
        parent = int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])
        cmdline = Path(f"/proc/{parent}/cmdline").read_bytes()
    except (OSError, IndexError, ValueError):
        return False
    return b"multiprocessing.forkserver" in cmdline and _marked(parent)


def _marked(pid: int) -> bool:
    try:
        environ = Path(f"/proc/{pid}/environ").read_bytes().split(b"\0")
    except OSError:
        return False
    return "=".join(SESSION_MARK).encode() in environ


def alive(pids: list[int]) -> list[int]:
    """Those of ``pids`` still running (zombies, exited but not reaped, count as gone)."""
    out = []
    for pid in pids:
        try:
            state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        except (OSError, IndexError):
            continue
        if state not in ("Z", "X"):
            out.append(pid)
    return out


def processes_with(text: str) -> list[int]:
    """This session's running processes whose command line contains ``text``."""
    out = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if text in cmdline and started_by_this_session(int(entry.name)):
            out.append(int(entry.name))
    return alive(out)


def wait_until(condition, timeout_s: float, interval_s: float = 0.1) -> bool:
    """Poll ``condition()`` until it is true (True) or ``timeout_s`` passed (False)."""
    deadline = time.monotonic() + timeout_s
    while True:
        if condition():
            return True
        if time.monotonic() > deadline:
            return False
        time.sleep(interval_s)


def drained(bus) -> list:
    """What ``bus``'s inbox holds now, taken out: (topic, message) pairs."""
    out = []
    while not bus.inbox.empty():
        out.append(bus.inbox.get_nowait())
    return out


def solenoid_schedule(on_tick: int, lag_ticks: int, off_tick: int | None, hold_ticks: int = 100, cycle: int = 0,
                      rpm: float = 1200.0) -> SolenoidSchedule:
    """One event as CPU2 schedules it, with its solenoid-1 edges on the given ticks of a run at a
    constant ``rpm`` (at 1200 r/min a tick is 0.288° and a cycle exactly 2500 ticks): the angles
    of those ticks as the plant counts them, from the start of their cycle. ``off_tick`` None:
    solenoid 1 is never switched off."""
    period = int(round(cycle_period_s(rpm) / TICK_S))

    def angle(tick: int) -> float:
        return 720.0 * (tick // period) + (tick % period) * (rpm * 6.0 * TICK_S)

    return SolenoidSchedule(header=Header(sender="test"), cycle=cycle, active=True, sol1_on_deg=angle(on_tick),
                            lag_ticks=lag_ticks, sol1_off_deg=1e9 if off_tick is None else angle(off_tick),
                            hold_ticks=hold_ticks, horizon_deg=720.0 * (cycle + 1) - 120.0)


def children_of(pid: int) -> list[int]:
    """The processes whose parent is ``pid``."""
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                out.append(int(entry.name))
    return out


def doc_example(doc: Path, section: str) -> str:
    """The first Python block under the heading ``## {section}`` of ``doc`` (a worked example)."""
    text = doc.read_text(encoding="utf-8").split(f"## {section}", 1)[1]
    return re.search(r"```python\n(.*?)```", text, re.DOTALL)[1]


BROKEN_MODULE = "import math\n\nRATIO = 1 / 0\n"
"""A plug-in module whose import fails (a ZeroDivisionError)."""


def user_package_site(site: Path, package: str, modules: dict[str, str], entry_points: str) -> Path:
    """A folder holding a user's plug-in package and its dist-info, as ``pip install`` would leave
    them: ``modules`` maps module names (``__init__`` too) to their source; ``entry_points`` is the
    text of its ``entry_points.txt``. With the folder on ``sys.path`` (or ``PYTHONPATH``)
    ``importlib.metadata`` finds the entry points."""
    folder = site / package
    folder.mkdir()
    for name, source in modules.items():
        (folder / f"{name}.py").write_text(source)
    dist = site / f"{package}-1.0.dist-info"
    dist.mkdir()
    name = package.replace("_", "-")
    (dist / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text(entry_points)
    return site


def user_package_fixtures(package: str, doc: Path, section: str, faulty: str, entry_points: str):
    """The ``user_site`` (module scope) and ``on_path`` fixtures of a plug-in test module: the user's
    package, its ``__init__`` the worked example under ``## {section}`` of ``doc``, ``faulty`` and a
    ``broken`` module beside it; ``on_path`` makes it importable, its entry points found, here."""
    import pytest

    @pytest.fixture(scope="module", name="user_site")
    def user_site(tmp_path_factory) -> Path:
        modules = {"__init__": doc_example(doc, section), "faulty": faulty, "broken": BROKEN_MODULE}
        return user_package_site(tmp_path_factory.mktemp("site"), package, modules, entry_points)

    @pytest.fixture(name="on_path")
    def on_path(user_site: Path, monkeypatch) -> Path:
        monkeypatch.syspath_prepend(str(user_site))
        return user_site

    return user_site, on_path


def env_with_path(folder: Path) -> dict[str, str]:
    """This process's environment with ``folder`` first on ``PYTHONPATH`` (for a child process)."""
    return dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in (str(folder), os.environ.get("PYTHONPATH")) if p))


HOW_IT_RAN = ("wall_s", "rtf", "transport", "startup_s")
"""Report keys that say how and how fast a run ran, not what it found: left out where reports are compared."""


def report_in(folder: Path) -> dict:
    """``folder``'s report.json without the keys of `HOW_IT_RAN`."""
    import json

    report = json.loads((folder / "report.json").read_text())
    for key in HOW_IT_RAN:
        report.pop(key, None)
    return report


def cli_with_user_site(tmp_path: Path, user_site: Path, *args: str):
    """``valvebench ARGS`` in ``tmp_path`` with the user's plug-in package on ``PYTHONPATH``; no traceback."""
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-m", "valvebench.cli", *args], capture_output=True, text=True,
                          timeout=600, env=env_with_path(user_site), cwd=tmp_path)
    assert "Traceback" not in done.stderr + done.stdout, done.stderr
    return done


def run_with_user_site(tmp_path: Path, user_site: Path, scenario: Path, out: str, *args: str,
                       transport: str = "inproc"):
    """`cli_with_user_site` of ``valvebench run SCENARIO`` (no recording) into ``tmp_path / out``;
    the finished process and that folder."""
    folder = tmp_path / out
    done = cli_with_user_site(tmp_path, user_site, "run", str(scenario), "--transport", transport, "--no-rrd",
                              "--no-plots", "--no-progress", "--out", str(folder), *args)
    return done, folder


def wait_or_dump(proc, timeout_s: float) -> int:
    """``proc.wait(timeout_s)``; if it does not exit by then, fail with the Python stacks of its
    threads (``kill -USR1`` makes a valvebench process write them to its stderr, which must be a
    pipe here) so that a hang says where it hangs. The process is killed."""
    import signal
    import subprocess

    try:
        return proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGUSR1)
        time.sleep(2.0)
        proc.kill()
        try:
            _, err = proc.communicate(timeout=10)
        except (subprocess.TimeoutExpired, ValueError):  # stderr read already, or closed
            err = ""
        err = err.decode(errors="replace") if isinstance(err, bytes) else (err or "")
        raise AssertionError(f"{proc.args[:5]} did not exit within {timeout_s:g} s; its threads:\n{err[-6000:]}")


def event_estimates(cycle: int, converged: bool = True, lift_m: float = 9e-3, lag_s: float = 5e-3, valid: bool = True,
               zeta_open: float = 1.14, zeta_close: float = 1.34, delta1_s: float = 3.5e-3,
               delta2_s: float = 1.0e-3, rpm: float = 1200.0, event_rpm: float = 1200.0) -> EventEstimates:
    """CPU2's estimates of one event, by default a converged 9 mm event at 1200 r/min."""
    return EventEstimates(
        header=Header(seq=cycle + 1, t_ns=cycle * 100_000_000 + 35_000_000, sample_t_ns=cycle * 100_000_000,
                      sender="cpu2"),
        cycle=cycle, valid=valid, lift_m=lift_m, area_m_s=1.8e-4, open_s=3.81e-3, close_s=30.2e-3,
        open_deg=10.0 + 3.81e-3 * 6.0 * event_rpm, close_deg=10.0 + 30.2e-3 * 6.0 * event_rpm,
        zeta_open_hat=zeta_open, zeta_close_hat=zeta_close, zeta_open_converged=converged,
        zeta_close_converged=converged, delta1_hat_s=delta1_s, delta2_hat_s=delta2_s, delta1_off_hat_s=1.8e-3,
        lag_s=lag_s, sol1_on_deg=10.0, supply_pa=ActuatorParams().nominal().supply_pressure_pa, rpm=rpm)
