"""Every command of the CLI, and every service program, driven with bad arguments.

None may print a Python traceback for a user's mistake: each says what is wrong in one
line and exits with the documented code (2: bad input, nothing was run; 3: the bench
could not be reached), having changed nothing.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from valvebench.zenoh_run import free_ports

UNUSED = "{unused}"
"""Stands for a loopback endpoint nothing listens on (no bench is there), drawn as the test runs: the
tests' names stay the same from one collection to the next."""


def bad_toml(tmp_path: Path) -> str:
    path = tmp_path / "bad.toml"
    path.write_text('name = "x"\nrpm = [\n')
    return str(path)


def a_file(tmp_path: Path) -> str:
    path = tmp_path / "a-file"
    path.write_text("not a folder\n")
    return str(path)


CLI_CASES = [
    # run
    (["run", "no-such-scenario"], 2, "unknown built-in scenario"),
    (["run", "missing/file.toml"], 2, "cannot read scenario file"),
    (["run", "{bad_toml}"], 2, "TOML syntax error"),
    (["run", "paper-ol-1200", "--seed", "-1"], 2, "--seed"),
    (["run", "paper-ol-1200", "--cycles", "0"], 2, "--cycles"),
    (["run", "paper-ol-1200", "--cycles", "many"], 2, "--cycles"),
    (["run", "paper-ol-1200", "--transport", "carrier-pigeon"], 2, "--transport"),
    (["run", "paper-ol-1200", "--frame-ticks", "0"], 2, "--frame-ticks"),
    (["run", "paper-ol-1200", "--out", "{a_file}"], 2, "--out"),
    (["run", "paper-ol-1200", "--router", "tcp/127.0.0.1:7447"], 2, "--router"),
    (["run", "paper-ol-1200", "--transport", "zenoh", "--router", "no-such-protocol/x"], 2, "endpoint"),
    # sweep
    (["sweep", "--rpm", "fast"], 2, "'fast' is not a number"),
    (["sweep", "--rpm", "100"], 2, "outside [500, 7000]"),
    (["sweep", "--lag-ms", "3:1:1"], 2, "STOP ≥ START"),
    (["sweep", "--oil-temp", "nan"], 2, "not a finite number"),
    # up
    (["up", "--scenario", "no-such-scenario"], 2, "unknown built-in scenario"),
    (["up", "--port-base", "80"], 2, "--port-base"),
    (["up", "--mode", "warp"], 2, "--mode"),
    (["up", "--frame-ticks", "0"], 2, "--frame-ticks"),
    # status, inject, set
    (["status", "--connect", "no-such-protocol/x"], 2, "endpoint"),
    (["status", "--wait", "0"], 2, "--wait"),
    (["status", "--connect", UNUSED, "--wait", "0.5"], 3, "not running on bench"),
    (["inject", "warp-drive", "9"], 2, "unknown quantity"),
    (["inject", "oil-temp", "900"], 2, "outside [-30, 150]"),
    (["inject", "oil-temp"], 2, "needs a value"),
    (["inject", "oil-temp", "hot"], 2, "VALUE"),
    (["inject", "oil-temp", "90", "--ramp", "soon"], 2, "not a duration"),
    (["inject", "link-jitter", "1"], 2, "needs a topic"),
    (["inject", "link-jitter", "1", "--topic", "bogus"], 2, "unknown topic 'bogus'"),
    (["inject", "link-delay", "5", "--topic", "estimates", "--ramp", "10s"], 2, "--ramp"),
    (["inject", "oil-temp", "90", "--connect", "no-such-protocol/x"], 2, "endpoint"),
    (["inject", "oil-temp", "90", "--connect", UNUSED], 3, "not running on bench"),
    (["set", "height", "7"], 2, "'height' is not one of 'lift', 'open', 'close'"),
    (["set", "open", "-10"], 2, "open = -10 is outside [0, 720) deg"),
    (["set", "open", "720"], 2, "open = 720 is outside [0, 720) deg"),
    (["set", "lift", "12"], 2, "outside [0.5, 11.5]"),
    (["set", "lift", "7", "--connect", UNUSED], 3, "not running on bench"),
    # router, credentials, scenarios
    (["router", "--listen", "no-such-protocol/x"], 2, "endpoint"),
    (["router", "--users", "/no/such/users-file"], 2, "--users"),
    (["credentials", "/no/such/folder/users.txt"], 2, "does not exist"),
    (["credentials", "{a_file}"], 2, "exists"),
    (["scenarios", "extra"], 2, "unexpected extra argument"),
    (["no-such-command"], 2, "No such command"),
]


@pytest.mark.parametrize(("args", "code", "message"), CLI_CASES, ids=lambda case: " ".join(case)
                         if isinstance(case, list) else None)
def test_a_bad_cli_argument_gets_a_clear_error_and_no_traceback(tmp_path: Path, args: list[str], code: int,
                                                                message: str) -> None:
    args = [arg.format(bad_toml=bad_toml(tmp_path), a_file=a_file(tmp_path), unused=f"tcp/127.0.0.1:{free_ports(1)[0]}")
            for arg in args]
    done = subprocess.run([sys.executable, "-m", "valvebench.cli", *args], capture_output=True, text=True,
                          timeout=120, cwd=tmp_path)
    output = done.stdout + done.stderr
    assert "Traceback" not in output, output
    assert done.returncode == code, output
    assert message in output, output
    assert not (tmp_path / "runs").exists()  # nothing was run


SERVICE_CASES = [
    (["--scenario", "no-such-scenario"], "unknown built-in scenario"),
    (["--connect", "no-such-protocol/x"], "endpoint"),
    (["--listen", "tcp/not-a-host-at-all:99999"], "endpoint"),
    (["--cpus", "lots"], "--cpus"),
    (["--seed", "-1"], "--seed"),
    (["--mode", "warp"], "--mode"),
]


SERVICE_PROGRAMS = ("services.plant_bench", "services.cpu2_fast", "services.cpu1_event", "valvebench.viewer")


@pytest.mark.parametrize(("module", "args", "message"), [
    (module, args, message) for module in SERVICE_PROGRAMS for args, message in SERVICE_CASES
    # the viewer only names its recording after the scenario: any name will do
    if not (module == "valvebench.viewer" and args[0] == "--scenario")
])
def test_a_service_started_with_bad_arguments_says_why_and_exits_2(module: str, args: list[str],
                                                                   message: str) -> None:
    done = subprocess.run([sys.executable, "-m", module, *args], capture_output=True, text=True, timeout=120)
    output = done.stdout + done.stderr
    assert "Traceback" not in output, output
    assert done.returncode == 2, output
    assert message in output, output
