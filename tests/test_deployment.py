"""Deployment: compose.yaml is valid and wired as the bench expects, and the compose
topology (a router, every service a client of it, each on its own host) runs a
lockstep scenario with the same result as in process.

Docker cannot run here; the file is validated with Debian's docker-compose and
the hosts are network namespaces joined to the router's by veth pairs.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from common.bus import ZenohBus
from common.topics import CONTROL_PATH, NODES
from common.zenoh_conf import ZenohOptions
from valvebench.runner import CycleLog, run_inproc
from valvebench.zenoh_run import collect

from helpers import assert_same_columns, short_scenario

ROOT = Path(__file__).resolve().parents[1]
SERVICE_MODULES = {name: NODES[name].module for name in CONTROL_PATH}


def compose_config() -> dict:
    """compose.yaml as docker-compose resolves it (anchors, merges, defaults)."""
    exe = shutil.which("docker-compose")
    assert exe, "docker-compose is installed by scripts/test.sh"
    out = subprocess.run([exe, "-f", str(ROOT / "compose.yaml"), "config"], capture_output=True, text=True,
                         cwd=ROOT, timeout=60)
    assert out.returncode == 0, out.stderr
    return yaml.safe_load(out.stdout)


def test_compose_file_is_valid_and_wired_through_the_router() -> None:
    config = compose_config()
    services = config["services"]
    assert {"router", "plant", "cpu2", "cpu1"} <= set(services)
    assert services["router"]["command"][:1] == ["router"]
    assert "7447:7447" in [str(p) if isinstance(p, str) else f"{p['published']}:{p['target']}"
                           for p in services["router"].get("ports", [])]
    images = {svc.get("image") for svc in services.values()}
    assert images == {"valvebench:latest"}, "one image built from the project's Dockerfile"
    assert services["viewer"]["entrypoint"] == ["python", "-m", NODES["viewer"].module]
    for name, module in SERVICE_MODULES.items():
        svc = services[name]
        assert svc["entrypoint"] == ["python", "-m", module]
        env = svc["environment"]
        assert env["VALVEBENCH_RT_PRIORITY"] == str(NODES[name].rt_priority), "priorities as the node table has them"
        assert env["VALVEBENCH_ZENOH_MODE"] == "client"
        assert env["VALVEBENCH_CONNECT"] == "tcp/router:7447", "services reach the router by service name"
        assert "router" in svc["depends_on"]
        assert svc.get("init") is True
        # realtime: SCHED_FIFO and the PM QoS device the services hold while they run
        assert "SYS_NICE" in svc["cap_add"]
        assert any(d.split(":")[0] == "/dev/cpu_dma_latency" for d in svc["devices"])
        assert env["VALVEBENCH_CPU_LATENCY_US"] == "0"


def test_compose_environment_is_understood_by_the_services() -> None:
    """The variables compose sets are the ones the service programs read."""
    env = compose_config()["services"]["plant"]["environment"]
    options = subprocess.run([sys.executable, "-c",
                              "import services.plant_bench.__main__ as m;"
                              "print(' '.join(sorted(e for p in m.main.params for e in ([p.envvar] if p.envvar else []))))"],
                             capture_output=True, text=True, timeout=60, cwd=ROOT).stdout.split()
    assert set(env) <= set(options)


def test_dockerfile_installs_the_project_and_runs_the_cli() -> None:
    text = (ROOT / "Dockerfile").read_text()
    assert "pip install ." in text
    assert 'ENTRYPOINT ["valvebench"]' in text
    for folder in ("common", "services", "valvebench"):
        assert f"COPY {folder} ./{folder}" in text


# -- the compose topology on separate network hosts -----------------------------------------

NETNS = ("vbr", "vbp", "vbc2", "vbc1", "vbx")
"""Router, plant, CPU2, CPU1 and the runner, each its own host."""


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, timeout=30)


def _can_make_namespaces() -> bool:
    if os.geteuid() != 0 or shutil.which("ip") is None:
        return False
    probe = "vbprobe"
    try:
        _ip("netns", "add", probe)
        _ip("netns", "del", probe)
        return True
    except subprocess.CalledProcessError:
        return False


@pytest.fixture
def hosts():
    """Five namespaces; each service host joined to the router host by a veth pair (10.201.k.0/30)."""
    if not _can_make_namespaces():
        pytest.skip("needs root and iproute2 to create network namespaces (CI runs as root)")
    for ns in NETNS:
        subprocess.run(["ip", "netns", "del", ns], capture_output=True)
        _ip("netns", "add", ns)
        _ip("-n", ns, "link", "set", "lo", "up")
    addresses = {}
    for k, ns in enumerate(NETNS[1:], start=1):
        a, b = f"vr{k}", f"vs{k}"
        _ip("link", "add", a, "type", "veth", "peer", "name", b)
        _ip("link", "set", a, "netns", "vbr")
        _ip("link", "set", b, "netns", ns)
        _ip("-n", "vbr", "addr", "add", f"10.201.{k}.1/30", "dev", a)
        _ip("-n", ns, "addr", "add", f"10.201.{k}.2/30", "dev", b)
        _ip("-n", "vbr", "link", "set", a, "up")
        _ip("-n", ns, "link", "set", b, "up")
        addresses[ns] = f"10.201.{k}.1"  # the router as this host sees it
    try:
        yield addresses
    finally:
        for ns in NETNS:
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)


def test_lockstep_across_hosts_through_a_router_equals_in_process(hosts, tmp_path: Path) -> None:
    scenario, arg = short_scenario(tmp_path, rpm=1200, cycles=80)
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    procs: dict[str, subprocess.Popen] = {}

    def spawn(name: str, ns: str, args: list[str]) -> None:
        log = open(tmp_path / f"{name}.log", "w")
        procs[name] = subprocess.Popen(["ip", "netns", "exec", ns, sys.executable, *args], stdout=log,
                                       stderr=subprocess.STDOUT, env=env, cwd=ROOT)

    spawn("router", "vbr", ["-m", "valvebench.cli", "router", "--listen", "tcp/0.0.0.0:7447"])
    time.sleep(1.0)
    common = ["--bench-id", "hosts", "--mode", "lockstep", "--zenoh-mode", "client", *arg, "--seed",
              str(scenario.seed), "--cycles", str(scenario.cycles)]
    for (name, module), ns in zip(SERVICE_MODULES.items(), ("vbp", "vbc2", "vbc1")):
        # each takes part once the runner listens, as `valvebench run --transport zenoh` tells them
        spawn(name, ns, ["-m", module, *common, "--wait-for", "runner", "--connect", f"tcp/{hosts[ns]}:7447"])

    # the runner is a fifth host: enter its namespace for the session's sockets
    runner = subprocess.run(
        ["ip", "netns", "exec", "vbx", sys.executable, "-c", _RUNNER.format(
            endpoint=f"tcp/{hosts['vbx']}:7447", cycles=scenario.cycles, out=str(tmp_path / "cols.npz"))],
        capture_output=True, text=True, timeout=240, env=env, cwd=ROOT)
    for p in procs.values():
        p.send_signal(signal.SIGTERM)
    for p in procs.values():
        try:
            p.wait(timeout=15)
        except subprocess.TimeoutExpired:
            p.kill()
    assert runner.returncode == 0, runner.stderr + "".join(
        (tmp_path / f"{n}.log").read_text() for n in procs)
    got = dict(np.load(tmp_path / "cols.npz"))
    assert_same_columns(got, run_inproc(scenario).cycles)


_RUNNER = """
import numpy as np
from common.bus import ZenohBus
from common.zenoh_conf import ZenohOptions
from valvebench.runner import CycleLog
from valvebench.zenoh_run import Bench, collect, join_as_listener
bus = ZenohBus.open(ZenohOptions(mode="client", connect=("{endpoint}",)), "hosts", "runner")
join_as_listener(bus)
log = CycleLog()
collect(bus, log, {cycles}, Bench())
bus.close()
np.savez("{out}", **log.columns({cycles}))
"""

# the helpers below are imported by name in _RUNNER's process; keep them referenced here
_ = (ZenohBus, ZenohOptions, CycleLog, collect)
