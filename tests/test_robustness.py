"""Nothing hangs, nothing is orphaned, nothing is lost (issue 11), through the real CLI and
real processes: unreachable routers, signals at every stage, a killed runner, outputs that
cannot be written, a second bench on the same ports, bad endpoints, exit codes."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from common.topics import CONTROL_PATH, NODES
from valvebench.zenoh_run import free_ports

from helpers import alive, processes_with, wait_or_dump, wait_until

PYTHON = sys.executable
SERVICE_MODULES = tuple(NODES[name].module for name in CONTROL_PATH)


def cli(*args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run([PYTHON, "-m", "valvebench.cli", *args], capture_output=True, text=True, timeout=timeout)


def unused_endpoint() -> str:
    """A loopback endpoint nothing listens on."""
    return f"tcp/127.0.0.1:{free_ports(1)[0]}"


def assert_clear_error(result: subprocess.CompletedProcess, *fragments: str) -> None:
    """An error for the user: no traceback, the fragments said on stderr."""
    assert "Traceback" not in result.stderr + result.stdout, result.stderr
    for fragment in fragments:
        assert fragment in result.stderr, (fragment, result.stderr)


def gone(pids: list[int], within_s: float = 60) -> bool:
    """True once every process of ``pids`` has ended; else False, with what is left printed."""
    if wait_until(lambda: not alive(pids), within_s):
        return True
    for pid in alive(pids):
        with contextlib.suppress(OSError):
            print(pid, Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()[:160])
    return False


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


# -- a router that cannot be reached ------------------------------------------------------


def test_a_zenoh_run_whose_router_cannot_be_reached_fails_with_a_clear_error_and_leaves_no_process(
        tmp_path: Path) -> None:
    """The issue's command: it printed nothing for over ten minutes."""
    proc = subprocess.Popen([PYTHON, "-m", "valvebench.cli", "run", "paper-steps-1200", "--transport", "zenoh",
                             "--router", unused_endpoint(), "--cycles", "70", "--no-rrd", "--no-progress",
                             "--out", str(tmp_path / "out")], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        stdout, stderr = proc.communicate(timeout=600)
    finally:
        if proc.poll() is None:
            proc.kill()
    result = subprocess.CompletedProcess(proc.args, proc.returncode, stdout, stderr)
    assert proc.returncode == 3, stderr
    assert_clear_error(result, "could not reach", "tcp/127.0.0.1:")
    assert wait_until(lambda: not processes_with(f"run{proc.pid}n"), 30)


@pytest.mark.parametrize("how", [signal.SIGINT, signal.SIGTERM, signal.SIGKILL])
def test_a_zenoh_run_waiting_for_its_router_honours_a_signal_and_leaves_no_process(tmp_path: Path,
                                                                                  how: int) -> None:
    """SIGINT and SIGTERM stop the runner and its services while they wait for the router;
    after SIGKILL of the runner its services follow it. They would wait 10 minutes."""
    out = tmp_path / "out"
    proc = subprocess.Popen([PYTHON, "-m", "valvebench.cli", "run", "paper-steps-1200", "--transport", "zenoh",
                             "--router", unused_endpoint(), "--connect-timeout", "600", "--cycles", "70",
                             "--no-rrd", "--no-progress", "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert wait_until(lambda: logs_say(out, ("plant", "cpu2", "cpu1"), "connecting to"), 90), \
            "the services never began to connect"
        services = processes_with(f"run{proc.pid}n0")
        assert len(services) == 3
        proc.send_signal(how)
        wait_or_dump(proc, 60)
        stderr = proc.stderr.read()
        if how != signal.SIGKILL:
            assert proc.returncode == 130, stderr
            assert "interrupted" in stderr and "Traceback" not in stderr, stderr
        assert gone(services), "services outlived their runner"
    finally:
        if proc.poll() is None:
            proc.kill()


def _sigint_ignored() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def test_a_run_started_with_sigint_ignored_still_stops_on_it(tmp_path: Path) -> None:
    """A background job of a script starts with SIGINT ignored, and Python then leaves it so:
    `kill -INT` (or a CI's Ctrl-C) did nothing to a run, and the router-wait test above hung."""
    out = tmp_path / "out"
    proc = subprocess.Popen([PYTHON, "-m", "valvebench.cli", "run", "paper-steps-1200", "--transport", "zenoh",
                             "--router", unused_endpoint(), "--connect-timeout", "600", "--no-rrd", "--no-progress",
                             "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=_sigint_ignored)
    try:
        assert wait_until(lambda: logs_say(out, ("plant", "cpu2", "cpu1"), "connecting to"), 90)
        services = processes_with(f"run{proc.pid}n0")
        proc.send_signal(signal.SIGINT)
        assert wait_or_dump(proc, 60) == 130
        assert "interrupted" in proc.stderr.read()
        assert gone(services), "services outlived their runner"
    finally:
        if proc.poll() is None:
            proc.kill()


@pytest.mark.parametrize("how", [signal.SIGTERM, signal.SIGINT, "burst"])
def test_services_waiting_for_their_router_stop_on_a_signal(tmp_path: Path, how: int | str) -> None:
    router = unused_endpoint()
    procs = {}
    for module in SERVICE_MODULES:
        name = module.split(".")[1]
        with (tmp_path / f"{name}.log").open("w") as log:
            procs[name] = subprocess.Popen([PYTHON, "-m", module, "--zenoh-mode", "client", "--connect", router,
                                            "--connect-timeout", "600", "--mode", "lockstep"],
                                           stdout=log, stderr=subprocess.STDOUT)
    try:
        assert wait_until(lambda: logs_say(tmp_path, tuple(procs), "connecting to"), 90), \
            {n: (tmp_path / f"{n}.log").read_text() for n in procs}
        for p in procs.values():
            if how == "burst":
                send_burst(p.pid)
            else:
                p.send_signal(how)
        codes = {name: p.wait(timeout=60) for name, p in procs.items()}
        assert codes == {name: 0 for name in procs}
        for name in procs:
            assert "Traceback" not in (tmp_path / f"{name}.log").read_text()
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()


def send_burst(pid: int, signum: int = signal.SIGTERM, count: int = 3000) -> None:
    """What a killed multi-threaded parent sends a child that asked for PR_SET_PDEATHSIG:
    the signal once per thread, back to back."""
    for _ in range(count):
        try:
            os.kill(pid, signum)
        except ProcessLookupError:
            return


# the shape of every service loop: poll a queue with a timeout until the stop flag is set
STOP_LOOP = """
import queue, sys
from common.service_cli import stop_on_signals
stop = stop_on_signals()
inbox = queue.Queue()
print("running", flush=True)
while not stop.is_set():
    try:
        inbox.get(timeout=0.001)
    except queue.Empty:
        pass
"""


def test_a_burst_of_signals_stops_a_running_service_loop() -> None:
    # a handler that takes a lock (threading.Event.set) deadlocked in about one burst of three
    hung = []
    for attempt in range(20):
        proc = subprocess.Popen([PYTHON, "-c", STOP_LOOP], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            assert proc.stdout.readline() == "running\n", proc.stderr.read()
            send_burst(proc.pid)
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            hung.append(attempt)
        finally:
            proc.kill()
            proc.wait()
        assert proc.returncode == 0 or attempt in hung, proc.stderr.read()
    assert hung == [], f"the loop never stopped after bursts {hung}"


def test_a_service_that_cannot_reach_its_router_says_so_and_exits_3() -> None:
    result = subprocess.run([PYTHON, "-m", "services.cpu2_fast", "--zenoh-mode", "client", "--connect",
                             unused_endpoint(), "--connect-timeout", "1"], capture_output=True, text=True, timeout=90)
    assert result.returncode == 3, result.stderr
    assert_clear_error(result, "could not reach")


# -- a killed lockstep run leaves its checkpoint -------------------------------------------


def test_kill_9_of_a_zenoh_run_leaves_a_checkpoint_report_and_no_orphan(tmp_path: Path) -> None:
    out = tmp_path / "killed"
    proc = subprocess.Popen([PYTHON, "-m", "valvebench.cli", "run", "paper-steps-1200", "--transport", "zenoh",
                             "--no-rrd", "--no-progress", "--out", str(out)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

    def cycles_done() -> int:
        try:
            return json.loads((out / "report.json").read_text()).get("cycles_done", 0)
        except (OSError, ValueError):
            return 0

    try:
        assert wait_until(lambda: cycles_done() >= 200, 180), "no checkpoint report"
        services = processes_with(f"run{proc.pid}n0")
        assert len(services) == 3
        proc.kill()
        proc.wait(timeout=30)
        report = json.loads((out / "report.json").read_text())  # never half written
        assert report["partial"] is True and report["cycles_done"] >= 200 and report["transport"] == "zenoh"
        assert report["levels"] and report["levels"][0]["ref_mm"] == pytest.approx(9.3)
        assert gone(services), "services outlived their runner"
    finally:
        if proc.poll() is None:
            proc.kill()


# -- outputs that cannot be written ---------------------------------------------------------


@contextlib.contextmanager
def read_only_folder(parent: Path):
    """A folder nobody may write in: a read-only mount for root (permissions do not stop
    root), else one without write permission."""
    folder = parent / "read-only"
    folder.mkdir()
    if os.geteuid() != 0:
        folder.chmod(0o555)
        try:
            yield folder
        finally:
            folder.chmod(0o755)
        return
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "ro,size=64k", "tmpfs", str(folder)],
                             capture_output=True).returncode == 0
    if not mounted:  # no mount here: the immutable attribute stops root as well
        subprocess.run(["chattr", "+i", str(folder)], check=True, capture_output=True)
    try:
        yield folder
    finally:
        if mounted:
            subprocess.run(["umount", str(folder)], check=True)
        else:
            subprocess.run(["chattr", "-i", str(folder)], check=True)


def test_an_output_folder_that_cannot_be_written_is_refused_before_anything_runs(tmp_path: Path) -> None:
    with read_only_folder(tmp_path) as folder:
        for out in (folder, folder / "run"):  # the folder itself, or a new one inside it
            result = cli("run", "paper-steps-1200", "--out", str(out), "--no-progress")
            assert result.returncode == 2, result.stderr
            assert_clear_error(result, str(out))
            assert result.stdout == ""  # nothing ran: no outcome
    (tmp_path / "a-file").write_text("")
    result = cli("run", "paper-steps-1200", "--out", str(tmp_path / "a-file"), "--no-progress")
    assert result.returncode == 2 and "a-file" in result.stderr and "Traceback" not in result.stderr


def cli_with_file_size_limit(limit_bytes: int, *args: str) -> subprocess.CompletedProcess:
    """The CLI with every file it writes stopped at ``limit_bytes`` (EFBIG), as on a full disk.

    A fresh interpreter sets the limit and execs the CLI (both the limit and an ignored
    SIGXFSZ, so that a write fails rather than kills, survive exec): no preexec_fn, which
    is not safe in this test process once Zenoh's threads run in it.
    """
    setup = ("import os, resource, signal, sys; signal.signal(signal.SIGXFSZ, signal.SIG_IGN); "
             f"resource.setrlimit(resource.RLIMIT_FSIZE, ({limit_bytes}, {limit_bytes})); "
             "os.execv(sys.executable, [sys.executable, '-m', 'valvebench.cli', *sys.argv[1:]])")
    return subprocess.run([PYTHON, "-c", setup, *args], capture_output=True, text=True, timeout=600)


def test_a_recording_that_cannot_be_written_loses_only_itself(tmp_path: Path) -> None:
    """The recording outgrows what may be written; the report, summary, plots and table are kept."""
    import re

    out = tmp_path / "run"
    result = cli_with_file_size_limit(4_000_000, "run", "paper-steps-1200", "--cycles", "200", "--out", str(out),
                                      "--no-progress")
    assert result.returncode == 3, result.stderr
    assert_clear_error(result, "recording.rrd")
    assert "max_ss_abs_error_mm" in result.stdout  # the verdict is printed
    report = json.loads((out / "report.json").read_text())
    assert not report.get("partial") and report["levels"] and report["expectations"]
    for name in ("summary.md", "cycles.csv", "step_response.png", "zeta_convergence.png", "lift_histograms.png"):
        assert (out / name).stat().st_size > 0, name
    assert not (out / "report.json.tmp").exists()
    # what was written before the limit stays readable by Rerun (up to the message the limit cut)
    stats = subprocess.run([str(Path(PYTHON).with_name("rerun")), "rrd", "stats", str(out / "recording.rrd")],
                           capture_output=True, text=True, timeout=120)
    chunks = re.search(r"num_chunks = ([\d ]+)", stats.stdout)
    assert stats.returncode == 0 and chunks and int(chunks[1].replace(" ", "")) > 10, stats.stdout + stats.stderr


def test_when_no_output_can_be_written_the_run_says_which_and_still_prints_its_verdict(tmp_path: Path) -> None:
    """Every file stops at 2000 bytes: checkpoints, the report, the summary, the plots, the table all fail.

    (Without the recording: Rerun 0.41 can hang opening a file it cannot write from its first
    kilobytes; on a real disk the run refuses to record on less than 1 MB free, below.)"""
    out = tmp_path / "run"
    result = cli_with_file_size_limit(2000, "run", "paper-steps-1200", "--cycles", "200", "--out", str(out),
                                      "--no-progress", "--no-rrd")
    assert result.returncode == 3, result.stderr
    assert_clear_error(result, "report.json", "cycles.csv", "File too large", "checkpoint")
    assert "max_ss_abs_error_mm" in result.stdout  # the verdict is what can be kept
    assert not (out / "report.json.tmp").exists() and not (out / "report.json").exists()
    assert not (out / "cycles.csv").exists()  # no half-written table left behind


@contextlib.contextmanager
def small_disk(parent: Path, size: str = "2m"):
    """A real filesystem of ``size`` (tmpfs), mounted for the test."""
    disk = parent / "small-disk"
    disk.mkdir()
    subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(disk)], check=True,
                   capture_output=True)
    try:
        yield disk
    finally:
        subprocess.run(["umount", str(disk)], check=True)


def test_on_a_full_disk_nothing_is_recorded_and_the_report_comes_first(tmp_path: Path) -> None:
    """A real full disk (ENOSPC): the recording is refused before the run; without it, the
    report is written and what does not fit is named, none of it half written."""
    import shutil

    if os.geteuid() != 0:
        pytest.skip("mounting a small disk needs root; the file size limit tests above need nothing")
    with small_disk(tmp_path) as disk:
        filler = disk / "filler"

        def leave_free(n_bytes: int) -> None:
            with filler.open("ab") as stream:
                stream.write(b"\0" * (shutil.disk_usage(disk).free - n_bytes))

        leave_free(512 * 1024)
        result = cli("run", "paper-steps-1200", "--cycles", "300", "--out", str(disk / "run"), "--no-progress")
        assert result.returncode == 2, result.stderr
        assert_clear_error(result, "free", "--no-rrd")
        assert not (disk / "run" / "recording.rrd").exists() and result.stdout == ""
        leave_free(48 * 1024)
        result = cli("run", "paper-steps-1200", "--cycles", "300", "--out", str(disk / "run"), "--no-progress",
                     "--no-rrd")
        assert result.returncode == 3, result.stderr
        assert_clear_error(result, "No space left on device")
        assert "max_ss_abs_error_mm" in result.stdout
        report = json.loads((disk / "run" / "report.json").read_text())  # first, and whole
        assert report["levels"] and not report.get("partial")
        missing = [line.split()[3] for line in result.stderr.splitlines() if line.startswith("error: could not write")]
        assert missing and "report.json" not in missing
        for name in missing:
            assert not (disk / "run" / name).exists(), name  # not left half written
        assert not (disk / "run" / "report.json.tmp").exists()


# -- a second bench on the same ports ------------------------------------------------------


def test_a_second_up_on_the_ports_or_logs_of_a_running_bench_is_refused_and_touches_nothing(tmp_path: Path) -> None:
    base = free_ports(3, contiguous=True)[0]
    logs = tmp_path / "logs"
    first = subprocess.Popen([PYTHON, "-m", "valvebench.cli", "up", "--bench-id", "first", "--port-base", str(base),
                              "--logs", str(logs), "--scenario", "paper-cl-5000", "--no-viewer"],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    connect = [a for p in range(base, base + 3) for a in ("--connect", f"tcp/127.0.0.1:{p}")]
    try:
        def running() -> bool:
            st = cli("status", "--bench-id", "first", "--json", *connect, timeout=60)
            return st.returncode == 0 and len(json.loads(st.stdout)["alive"]) == 3

        assert wait_until(running, 90, 0.5)
        before = {p.name: p.read_bytes() for p in logs.iterdir()}
        for args in (["--logs", str(logs)], ["--logs", str(tmp_path / "other")]):  # same ports
            second = cli("up", "--bench-id", "second", "--port-base", str(base), *args, "--no-viewer", timeout=60)
            assert second.returncode == 2, second.stderr
            assert_clear_error(second, f"port {base}", "in use", "bench 'first'")
            assert not (tmp_path / "other").exists()
        # other ports, the same logs: the first bench's logs would be truncated
        other_base = free_ports(3, contiguous=True)[0]
        second = cli("up", "--bench-id", "second", "--port-base", str(other_base), "--logs", str(logs),
                     "--no-viewer", timeout=60)
        assert second.returncode == 2, second.stderr
        assert_clear_error(second, str(logs), "in use")
        for name, text in before.items():
            now = (logs / name).read_bytes()
            assert now.startswith(text) and b"\0" not in now, name
        assert first.poll() is None and running()
    finally:
        first.send_signal(signal.SIGTERM)
        first.wait(timeout=30)


def test_up_writes_whole_status_lines_when_stderr_is_not_a_terminal(tmp_path: Path) -> None:
    base = free_ports(3, contiguous=True)[0]
    err = tmp_path / "up.err"
    with err.open("w") as stream:
        up = subprocess.Popen([PYTHON, "-m", "valvebench.cli", "up", "--bench-id", "lines", "--port-base", str(base),
                               "--logs", str(tmp_path / "logs"), "--scenario", "paper-cl-5000", "--no-viewer"],
                              stdout=subprocess.DEVNULL, stderr=stream)
    try:  # bytes: reading text would turn each \r into a newline
        assert wait_until(lambda: err.read_bytes().count(b"\ncycle ") >= 2, 90, 0.5), err.read_bytes()
    finally:
        up.send_signal(signal.SIGTERM)
        up.wait(timeout=30)
    text = err.read_bytes()
    assert b"\r" not in text
    assert all(line.startswith((b"cycle ", b"bench ", b"stopped")) for line in text.split(b"\n") if line), text


# -- bad endpoints, ignored options, exit codes --------------------------------------------


BAD_ENDPOINTS = ["localhost", "foo/bar:1", "tcp/127.0.0.1", "tcp/127.0.0.1:99999", "tcp/:7447", "tcp/host:port"]


@pytest.mark.parametrize("endpoint", BAD_ENDPOINTS)
def test_a_bad_endpoint_is_refused_by_every_command_in_one_line(endpoint: str) -> None:
    commands = [["run", "paper-ol-1200", "--transport", "zenoh", "--router", endpoint],
                ["status", "--connect", endpoint], ["inject", "oil-temp", "50", "--connect", endpoint],
                ["set", "lift", "8", "--connect", endpoint], ["router", "--listen", endpoint]]
    for args in commands:
        result = cli(*args, timeout=60)
        assert result.returncode == 2, (args, result.stderr)
        assert_clear_error(result, endpoint)
        assert len([line for line in result.stderr.splitlines() if line.strip()]) <= 3, result.stderr  # usage, hint


@pytest.mark.parametrize("endpoint", ["localhost", "tcp/127.0.0.1:99999"])
def test_a_bad_endpoint_is_refused_by_every_service(endpoint: str) -> None:
    for module in SERVICE_MODULES:
        for option in ("--connect", "--listen"):
            result = subprocess.run([PYTHON, "-m", module, option, endpoint], capture_output=True, text=True,
                                    timeout=60)
            assert result.returncode == 2, (module, option, result.stderr)
            assert_clear_error(result, endpoint)


def test_a_router_that_cannot_listen_says_why(tmp_path: Path) -> None:
    import socket

    taken = socket.socket()
    taken.bind(("127.0.0.1", 0))
    taken.listen()
    try:
        result = cli("router", "--listen", f"tcp/127.0.0.1:{taken.getsockname()[1]}", timeout=60)
    finally:
        taken.close()
    assert result.returncode == 2, result.stderr
    assert_clear_error(result, "in use")


def test_options_that_would_be_ignored_are_refused() -> None:
    result = cli("run", "paper-ol-1200", "--router", unused_endpoint())  # in process: no router
    assert result.returncode == 2 and "--router" in result.stderr and "zenoh" in result.stderr, result.stderr
    result = cli("inject", "link-delay", "5", "--topic", "estimates", "--ramp", "10s")
    assert result.returncode == 2 and "--ramp" in result.stderr, result.stderr


def test_no_bench_to_talk_to_exits_3_with_a_clear_message() -> None:
    endpoint = unused_endpoint()
    for args in (["status", "--wait", "0.5"], ["status", "--json", "--wait", "0.5"], ["inject", "oil-temp", "50"],
                 ["set", "lift", "8"], ["inject", "link-delay", "5", "--topic", "estimates"]):
        result = cli(*args, "--bench-id", "nobody", "--connect", endpoint, timeout=60)
        assert result.returncode == 3, (args, result.returncode, result.stderr)
        assert_clear_error(result, "not running", "nobody")


# -- a jittered link keeps the order of what it carries --------------------------------------


def test_jitter_on_the_frame_link_delays_frames_but_keeps_them_in_order_and_events_valid(tmp_path: Path) -> None:
    """`inject link-jitter 1 --topic frame` made CPU2 count ten thousand plant restarts
    and every event invalid: a jittered link reordered the frames."""
    from valvebench.operator import collect_events, gather_status, open_operator

    base = free_ports(3, contiguous=True)[0]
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
        stats_before = gather_status(bus, 1.5)["stats"]
        events = collect_events(bus, 5.0)
        stats_after = gather_status(bus, 1.5)["stats"]
    finally:
        if bus is not None:
            bus.close()
        up.send_signal(signal.SIGTERM)
        up.wait(timeout=30)
    before, after = stats_before["cpu2"]["counters"], stats_after["cpu2"]["counters"]
    # the plant, whose frames the fault holds back, counts them; it dropped none
    delayed = stats_after["plant"]["counters"]["link_delayed"] - stats_before["plant"]["counters"]["link_delayed"]
    assert delayed >= 40 and stats_after["plant"]["counters"]["link_dropped"] == 0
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
        talker.faults.set("link_jitter_s:command", 5e-3)
        for cycle in range(200):
            talker.publish("command", command(cycle))
            if cycle == 150:
                talker.faults.clear("link_jitter_s:command")
            time.sleep(0.0005)
        assert wait_until(lambda: len([c for c in got if c < 200]) >= 200, 20)
    finally:
        talker.close()
        listener.close()
    assert [c for c in got if c < 200] == list(range(200))


def test_a_service_refuses_a_link_fault_with_a_ramp_in_its_acknowledgement() -> None:
    from common.bus import LocalNetwork
    from common.link_faults import answer_link_injection
    from common.messages import Header, Injection

    cpu2 = LocalNetwork().bus("t", "cpu2")
    ramped = Injection(header=Header(seq=4, sender="operator"), quantity="link_delay_s:estimates", value=5e-3,
                       ramp_s=10.0, clear=False)
    ack = answer_link_injection(cpu2, ramped)
    assert ack is not None and not ack.accepted and "ramp" in ack.detail
    assert cpu2.faults.active() == {}


def test_a_lockstep_run_that_never_moves_fails_though_other_messages_keep_coming(monkeypatch) -> None:
    """A bench whose plant never started (its peers' links never came up) while acks kept arriving
    used to hold the runner for ever: only a quiet inbox counted as a stall. Now only the run's own
    messages (estimates, commands, truth, schedules) say it moves on."""
    import threading

    from common.bus import LocalNetwork
    from common.messages import Ack, Header, Injection
    from valvebench import zenoh_run
    from valvebench.runner import CycleLog

    monkeypatch.setattr(zenoh_run, "QUIET_S", 1.0)
    net = LocalNetwork()
    runner, chatter = net.bus("b", "runner"), net.bus("b", "plant")
    runner.subscribe("ack")
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"])
    bench = zenoh_run.Bench(processes={"plant": sleeper})
    stop = threading.Event()

    sent = [0]

    def chatter_on() -> None:
        while not stop.is_set():
            sent[0] += 1
            seq = sent[0]
            request = Injection(header=Header(seq=seq, sender="operator"), quantity="oil_temp_c", value=60.0)
            chatter.publish("ack", Ack.answering(request, Header(seq=seq, sender="plant"), True, ""))
            time.sleep(0.02)

    worker = threading.Thread(target=chatter_on)
    worker.start()
    t0 = time.monotonic()
    try:
        with pytest.raises(zenoh_run.BenchFailure, match="the bench stalled"):
            zenoh_run.collect(runner, CycleLog(), 10, bench)
    finally:
        stop.set()
        worker.join()
        sleeper.kill()
        sleeper.wait()
    assert time.monotonic() - t0 < 30.0  # the bound is 1 s of no run message; generous under load
    assert sent[0] > 20  # acks kept coming meanwhile


_STOPPING_CHILD = """
import os, signal, sys, time
name, journal = sys.argv[1], sys.argv[2]

def on_term(signum, frame):
    with open(journal, "a") as f:
        f.write(f"{name} term {time.monotonic():.6f}\\n")
    time.sleep(0.3)  # the last messages of a service on their way out
    with open(journal, "a") as f:
        f.write(f"{name} exit {time.monotonic():.6f}\\n")
    os._exit(0)

signal.signal(signal.SIGTERM, on_term)
open(journal + "." + name, "w").close()
while True:
    time.sleep(0.05)
"""


def test_a_bench_stops_its_control_path_before_its_viewer_bridge(tmp_path) -> None:
    """The bridge must outlive the services' last messages (a message log ends on what they sent), so
    `Bench.stop` signals it only once the plant, CPU2 and CPU1 have exited."""
    from valvebench import zenoh_run

    journal = tmp_path / "journal"
    names = ("viewer", "plant", "cpu2", "cpu1")  # the bridge first in the table: the order is stop's own
    bench = zenoh_run.Bench(processes={n: subprocess.Popen([sys.executable, "-c", _STOPPING_CHILD, n, str(journal)])
                                       for n in names})
    try:
        assert wait_until(lambda: all(Path(f"{journal}.{n}").exists() for n in names), 60)
        bench.stop()
    finally:
        for p in bench.processes.values():
            if p.poll() is None:
                p.kill()
    events = {(name, what): float(t) for name, what, t in (line.split() for line in journal.read_text().splitlines())}
    assert len(events) == 2 * len(names)
    last_service_exit = max(events[(n, "exit")] for n in ("plant", "cpu2", "cpu1"))
    assert events[("viewer", "term")] >= last_service_exit
    assert all(p.returncode == 0 for p in bench.processes.values())


def test_a_bus_closes_while_a_handler_still_holds_one_of_its_publishers() -> None:
    """A lockstep CPU1 died in its exit with `RuntimeError: Already borrowed`: its bus undeclared a publisher
    that a handler, finishing on a receiving thread, was still putting on. The close goes on past it and
    closes the session (which undeclares what is left)."""
    from common.bus import ZenohBus
    from common.zenoh_conf import ZenohOptions

    bus = ZenohBus.open(ZenohOptions(listen=(f"tcp/127.0.0.1:{free_ports(1)[0]}",)), "closing", "cpu1")
    bus.publish_map("stats", {"service": "cpu1"})
    key, publisher = next(iter(bus._publishers.items()))

    class InUse:
        """The publisher as a putting thread leaves it: borrowed, so it cannot be undeclared now."""

        def undeclare(self) -> None:
            raise RuntimeError("Already borrowed")

    bus._publishers[key] = InUse()
    try:
        bus.close()
        assert bus._session.is_closed()
    finally:
        publisher.undeclare()
