"""The live viewer of ``valvebench up``, as a user meets it: the address it prints, the
ports it opens, and a viewer that dies while the bench runs on.

Real processes throughout: ``valvebench up`` with its services, the viewer bridge and the
``rerun`` it starts; the address is checked by fetching the web viewer's page and reading
the bench's live recording from the gRPC server the page's ``?url=`` names (the gRPC-web
call the page makes), the binding from the kernel's table of listening sockets.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

from helpers import children_of

from valvebench.zenoh_run import free_ports

UP_START_S = 90.0
"""Deadline for `up` to print what it prints at start (the machine is shared and often loaded)."""
LOGGED_CYCLES = 150
"""Cycles a live log must hold before its bench is stopped and it is replayed."""


class Up:
    """`valvebench up` as a child process, its stderr collected line by line (status lines split at \\r)."""

    def __init__(self, tmp_path: Path, *extra: str, env: dict[str, str] | None = None) -> None:
        self.base = free_ports(3, contiguous=True)[0]
        self.web_port, self.grpc_port = free_ports(2)
        self.bench_id = f"live{os.getpid() % 10000}{self.base % 1000}"
        self.lines: list[str] = []
        self.process = subprocess.Popen(
            [sys.executable, "-m", "valvebench.cli", "up", "--bench-id", self.bench_id, "--port-base", str(self.base),
             "--web-port", str(self.web_port), "--grpc-port", str(self.grpc_port), "--logs", str(tmp_path),
             "--scenario", "paper-steps-1200", *extra],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env or _headless_env(), process_group=0)
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        buffer = b""
        for chunk in iter(lambda: self.process.stderr.read1(4096), b""):
            buffer += chunk
            *done, buffer = buffer.replace(b"\r", b"\n").split(b"\n")
            self.lines += [line.decode(errors="replace") for line in done if line.strip()]

    def wait_for(self, prefix: str, timeout_s: float = UP_START_S) -> str:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            found = [line for line in self.lines if line.startswith(prefix)]
            if found:
                return found[-1]
            assert self.process.poll() is None, f"up exited {self.process.returncode}: {self.lines[-5:]}"
            time.sleep(0.1)
        raise AssertionError(f"up never printed {prefix!r}: {self.lines[-5:]}")

    def cli(self, *args: str, code: int = 0) -> str:
        """A `valvebench` command (status, set, inject) on this bench; its output (it must exit ``code``)."""
        connect = [a for p in range(self.base, self.base + 3) for a in ("--connect", f"tcp/127.0.0.1:{p}")]
        out = subprocess.run([sys.executable, "-m", "valvebench.cli", *args, "--bench-id", self.bench_id, *connect],
                             capture_output=True, text=True, timeout=60)
        assert out.returncode == code, out.stdout + out.stderr
        return out.stdout + out.stderr

    def status(self, as_json: bool = True):
        out = self.cli("status", "--wait", "2.5", *(["--json"] if as_json else []))
        return json.loads(out) if as_json else out

    def wait_for_cycle(self, cycle: int, timeout_s: float = UP_START_S) -> None:
        """Until a status line of `up` reports ``cycle`` or later (``cycle –`` until the first event)."""
        deadline = time.monotonic() + timeout_s
        while not any(line.startswith("cycle ") and line.split()[1].isdigit() and int(line.split()[1]) >= cycle
                      for line in self.lines):
            assert time.monotonic() < deadline and self.process.poll() is None, self.lines[-5:]
            time.sleep(0.2)

    def cycle(self) -> int:
        """The newest cycle the bench reported, from `status` (retried: statistics may be lost)."""
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            st = self.status()
            if "last_event" in st:
                return st["last_event"]["cycle"]
        raise AssertionError("the bench reports no cycle")

    def stop(self) -> int:
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
        try:
            return self.process.wait(timeout=60)
        except subprocess.TimeoutExpired:
            self.process.kill()
            raise


def _headless_env(**extra: str) -> dict[str, str]:
    """No display, and a PATH without this virtual environment: the viewer must come from the interpreter's."""
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY", "VIRTUAL_ENV")}
    venv_bin = str(Path(sys.executable).parent)
    env["PATH"] = os.pathsep.join(p for p in env.get("PATH", "/usr/bin:/bin").split(os.pathsep) if p != venv_bin)
    env.update(extra)
    return env


def _listeners(port: int) -> set[str]:
    """Local addresses listening on TCP ``port`` (IPv4 and IPv6), from /proc/net/tcp*."""
    found = set()
    for table, width in (("/proc/net/tcp", 8), ("/proc/net/tcp6", 32)):
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            fields = line.split()
            address, hex_port = fields[1].split(":")
            if fields[3] == "0A" and int(hex_port, 16) == port:  # LISTEN
                if width == 8:
                    found.add(".".join(str(int(address[i:i + 2], 16)) for i in (6, 4, 2, 0)))
                else:
                    found.add("::1" if address == "0" * 24 + "01000000" else
                              "::" if set(address) == {"0"} else address)
    return found


def _read_live_stream(grpc_url: str, seconds: float) -> list[int]:
    """Bytes received per second from the gRPC server's ReadMessages, called as the web page does (gRPC-web)."""
    parts = urlsplit(grpc_url.replace("rerun+http", "http"))
    request = urllib.request.Request(
        f"http://{parts.netloc}/rerun.sdk_comms.v1alpha1.MessageProxyService/ReadMessages",
        data=b"\x00\x00\x00\x00\x00", method="POST",
        headers={"content-type": "application/grpc-web+proto", "x-grpc-web": "1"})
    per_second = [0] * int(seconds)
    seen = b""
    t0 = time.monotonic()
    with urllib.request.urlopen(request, timeout=30) as response:
        while (elapsed := time.monotonic() - t0) < seconds:
            data = response.read1(65536)
            if not data:
                break
            per_second[min(int(elapsed), len(per_second) - 1)] += len(data)
            if len(seen) < 1 << 20:
                seen += data
    assert b"valvebench" in seen, "the gRPC server does not carry the bench's recording"
    return per_second


def test_up_prints_the_address_that_shows_the_live_bench_and_status_shows_it(tmp_path):
    up = Up(tmp_path)
    try:
        line = up.wait_for("Rerun web viewer: ")
        up.wait_for_cycle(1)  # the address comes as the viewer starts; the services may still be starting
        address = line.split(": ", 1)[1].split(" ")[0]
        parts = urlsplit(address)
        assert (parts.hostname, parts.port) == ("127.0.0.1", up.web_port), address
        grpc_url = parse_qs(parts.query)["url"][0]
        assert grpc_url == f"rerun+http://127.0.0.1:{up.grpc_port}/proxy"  # the page opens on the bench, not its welcome
        with urllib.request.urlopen(address, timeout=30) as page:
            assert page.status == 200 and b"re_viewer.js" in page.read()
        per_second = _read_live_stream(grpc_url, 8.0)
        # a send per simulated second (LIVE_BATCH_S): on a loaded machine one can slip past a
        # one-second bin into the next, so the stream flows if every two seconds bring data
        assert all(a + b > 0 for a, b in zip(per_second[2:], per_second[3:])), f"the live stream stops: {per_second}"
        for port in (up.web_port, up.grpc_port):  # loopback only, like the services
            assert _listeners(port) == {"127.0.0.1"}, (port, _listeners(port))
        text = up.status(as_json=False)
        assert f"Rerun viewer: web at {address}" in text, text
        assert up.status()["stats"]["viewer"]["values"]["web_address"] == address
    finally:
        assert up.stop() == 0


def test_the_viewer_listens_on_every_interface_only_when_asked(tmp_path):
    web_port, grpc_port, unused = free_ports(3)
    bridge = subprocess.Popen([sys.executable, "-m", "valvebench.viewer", "--bench-id", "bindtest", "--serve-web",
                               "--bind", "0.0.0.0", "--web-port", str(web_port), "--grpc-port", str(grpc_port),
                               "--connect", f"tcp/127.0.0.1:{unused}"],
                              stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=_headless_env())
    try:
        line = bridge.stdout.readline()
        assert line.startswith("Rerun web viewer: http://localhost:"), line  # as a browser on the host names it
        for port in (web_port, grpc_port):
            assert _listeners(port) == {"0.0.0.0"}, (port, _listeners(port))
    finally:
        bridge.send_signal(signal.SIGTERM)
        assert bridge.wait(timeout=60) == 0
    for port in (web_port, grpc_port):  # and its viewer went with it
        deadline = time.monotonic() + 20
        while _listeners(port) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not _listeners(port), port


def _command(pid: int) -> list[str]:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().decode().split("\0")
    except OSError:
        return []


def test_a_viewer_that_dies_leaves_the_bench_running(tmp_path):
    up = Up(tmp_path)
    try:
        up.wait_for("Rerun web viewer: ")
        up.wait_for_cycle(1)  # status says a service still starting is not running
        bridge = next(p for p in children_of(up.process.pid) if "valvebench.viewer" in _command(p))
        rerun = next(p for p in children_of(bridge) if Path(_command(p)[0]).name == "rerun")
        before = up.cycle()
        os.kill(rerun, signal.SIGKILL)  # the viewer crashes (or its window is closed)
        up.wait_for("Rerun viewer exited (code -9); the bench runs on")
        after = up.cycle()
        assert after > before
        st = up.status()
        assert set(st["alive"]) == {"plant", "cpu2", "cpu1", "viewer"}  # the bridge goes on (and records, with --rrd)
        assert st["stats"]["viewer"]["values"]["live_viewer"] == "exited (code -9)"
        os.kill(bridge, signal.SIGKILL)  # and the bridge itself
        up.wait_for("viewer bridge exited (code -9); the bench runs on")
        assert up.cycle() > after and up.process.poll() is None
        assert {"plant", "cpu2", "cpu1"} <= set(up.status()["alive"])
    finally:
        assert up.stop() == 0


def test_a_native_viewer_that_cannot_open_leaves_the_bench_running(tmp_path):
    """A display that is no display (a stale DISPLAY): the native viewer fails; the bench goes on."""
    up = Up(tmp_path, env=_headless_env(DISPLAY=":97531"))
    try:
        up.wait_for("Rerun viewer: the native viewer opens in a window")
        line = up.wait_for("Rerun viewer ")
        assert "the bench runs on" in line and ("failed" in line or "exited" in line), line
        up.wait_for_cycle(1)
        first = up.cycle()
        assert up.cycle() > first
        assert {"plant", "cpu2", "cpu1", "viewer"} <= set(up.status()["alive"])
    finally:
        assert up.stop() == 0


def test_a_live_lockstep_log_replays_bit_for_bit_from_its_first_cycle(tmp_path):
    """`up --log`: the services wait for the bridge, so the log holds cycle 0's command and schedule (CPU1
    used to open the run before the bridge listened: the replayed CPU2 lacked them and its ζ̂ drifted); the
    law and estimator `up` was given are the log's; a set-point from the CLI replays where CPU1 applied it
    (from CPU1's answer, which carries it, should the bridge not have heard the operator's first copy)."""
    from valvebench.message_log import read_info, read_log
    from valvebench.replay import replay, setpoint_releases

    log = tmp_path / "live.mcap"
    up = Up(tmp_path, "--mode", "lockstep", "--frame-ticks", "250", "--scenario", "paper-cl-1200", "--log", str(log),
            "--law", "paper-raw", "--estimator", "fast")  # not the scenario's: the log must say what ran
    try:
        up.wait_for_cycle(LOGGED_CYCLES // 3)
        bridge = next(p for p in children_of(up.process.pid) if "valvebench.viewer" in _command(p))
        assert os.getpgid(bridge) != os.getpgid(up.process.pid)  # a Ctrl-C reaches it only through `up`, last
        assert "refused on a lockstep bench" in up.cli("inject", "link-drop", "0.2", "--topic", "estimates", code=2)
        assert "applied" in up.cli("set", "lift", "7.0")
        up.wait_for_cycle(LOGGED_CYCLES)
        os.killpg(up.process.pid, signal.SIGINT)  # Ctrl-C at a terminal: the whole foreground group
        assert up.process.wait(timeout=60) == 0
    finally:
        up.stop()
    scenario = read_info(log).scenario
    assert (scenario.control.law, scenario.identification.estimator) == ("paper-raw", "fast")
    for service in ("cpu2", "cpu1"):
        result = replay(log, service)
        assert result.identical, result.markdown()
        assert all(t.compared >= LOGGED_CYCLES for t in result.topics.values()), result.markdown()
    assert [len(items) for items in setpoint_releases(log).values()] == [1]  # heard, or rebuilt from CPU1's answer
    commands = [m for _, topic, m in read_log(log, ("command",))]
    assert {round(m.ref_lift_m * 1e3, 6) for m in commands if m.closed_loop} == {9.0, 7.0}  # the set-point took


def test_compose_asks_the_viewer_for_every_interface_and_publishes_its_ports_one_to_one():
    """In a container the published ports reach the container's interface, not its loopback."""
    from test_deployment import compose_config

    from valvebench import viewer

    svc = compose_config()["services"]["viewer"]
    assert svc["entrypoint"] == ["python", "-m", "valvebench.viewer"]
    context = viewer.main.make_context("viewer", list(svc["command"]))  # the bridge takes these options
    assert context.params["serve_web"] and context.params["bind"] == "0.0.0.0"
    ports = {(str(p["published"]), str(p["target"])) for p in svc["ports"]}
    web, grpc = str(context.params["web_port"]), str(context.params["grpc_port"])
    assert ports == {(web, web), (grpc, grpc)}  # the printed address names the same ports on localhost
