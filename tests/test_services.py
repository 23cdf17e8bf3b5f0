"""The three services as real processes over real Zenoh sessions (issue: services).

Lockstep over Zenoh gives the same per-cycle results as in process, peer to
peer and through a router; a participant that dies ends a run with a clear
error; garbage on every topic is rejected and counted while the bench keeps
running; ``valvebench up`` leaves no process behind on SIGTERM.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
from helpers import (
    SESSION_MARK,
    alive,
    assert_same_columns,
    children_of,
    drained,
    short_scenario,
    started_by_this_session,
    wait_or_dump,
    wait_until,
)

from common import topics
from common.bus import ZenohBus
from common.codec import encode
from common.messages import EventCommand, Frame, Header, Injection, SolenoidSchedule
from common.zenoh_conf import ZenohOptions
from valvebench.rerun_adapter import LIVE_BATCH_S
from valvebench.runner import CycleLog, run_inproc
from valvebench.zenoh_run import (
    BenchFailure,
    collect,
    free_ports,
    ports_in_use,
    realtime_cores,
    run_zenoh,
    start_bench,
)


def test_lockstep_over_zenoh_equals_in_process(tmp_path: Path) -> None:
    scenario, arg = short_scenario(tmp_path, rpm=5000, cycles=90)
    over_zenoh = run_zenoh(scenario, arg, frame_ticks=25, log_dir=str(tmp_path))
    in_process = run_inproc(scenario, frame_ticks=2500)
    assert_same_columns(over_zenoh.cycles, in_process.cycles)
    assert over_zenoh.sim_s == in_process.sim_s
    assert over_zenoh.cycles["closed_loop"][-1]
    assert abs(over_zenoh.cycles["lift_mm"][-1] - 7.0) < 1.0


def test_lockstep_through_a_router_equals_in_process(tmp_path: Path) -> None:
    (port,) = free_ports(1)
    router = subprocess.Popen([sys.executable, "-m", "valvebench.cli", "router", "--listen", f"tcp/127.0.0.1:{port}"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        assert wait_until(lambda: ports_in_use([port]), 60), "the router never listened"
        scenario, arg = short_scenario(tmp_path, cycles=80)
        through_router = run_zenoh(scenario, arg, frame_ticks=250, router=f"tcp/127.0.0.1:{port}",
                                   log_dir=str(tmp_path))
        logs = {name: (tmp_path / f"{name}.log").read_text() for name in ("plant", "cpu2", "cpu1")}
    finally:
        router.send_signal(signal.SIGTERM)
        router.wait(timeout=10)
    assert_same_columns(through_router.cycles, run_inproc(scenario).cycles)
    tracebacks = {name: text[max(text.index("Traceback") - 300, 0):]
                  for name, text in logs.items() if "Traceback" in text}
    for name, text in tracebacks.items():  # in full on the captured stderr (an assertion's message is cut short)
        print(f"--- {name}.log, from its first traceback:\n{text}", file=sys.stderr)
    assert not tracebacks, tracebacks


def test_a_participant_that_dies_ends_a_lockstep_run_with_a_partial_log(tmp_path: Path) -> None:
    scenario, arg = short_scenario(tmp_path, cycles=400)
    bench = start_bench(arg, "dies", "lockstep", 250, log_dir=str(tmp_path))
    bus = ZenohBus.open(ZenohOptions(connect=bench.endpoints), "dies", "runner")
    log = CycleLog()
    failure: list[BenchFailure] = []

    def collector() -> None:
        try:
            collect(bus, log, scenario.cycles, bench)
        except BenchFailure as exc:
            failure.append(exc)

    for topic in ("estimates", "command", "truth"):
        bus.subscribe(topic)
    worker = threading.Thread(target=collector)
    worker.start()
    try:
        deadline = time.monotonic() + 60
        while len(log.estimates) < 20 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert len(log.estimates) >= 20
        bench.processes["cpu1"].kill()
        worker.join(timeout=40)
        assert not worker.is_alive()
        plant_code = bench.processes["plant"].wait(timeout=20)
    finally:
        bus.close()
        bench.stop()
    assert failure and "cpu1" in str(failure[0])
    assert 20 <= len(failure[0].log.estimates) < scenario.cycles
    assert plant_code == 3  # ParticipantLost: a clear error, not a hang
    assert "lost cpu1" in (tmp_path / "plant.log").read_text()


def _garbage(bench_id: str, rng: np.random.Generator) -> list[tuple[str, bytes]]:
    """Payloads that must all be refused: random bytes, wrong versions, NaN, out-of-range, wrong types."""
    out: list[tuple[str, bytes]] = []
    header = Header(seq=1, sender="fuzz")
    good_frame = encode(Frame(header=header, tick0=0, rpm=1200.0, cycle0=0, lift_m=np.zeros(4), coil1_a=np.zeros(4),
                              coil2_a=np.zeros(4), supply_pa=np.zeros(4), crank_abs_deg=np.zeros(4),
                              solenoids=np.zeros(4, dtype=np.uint8)))
    wrong_version = msgpack.unpackb(good_frame)
    wrong_version["version"] = 99
    nan_frame = msgpack.unpackb(good_frame)
    nan_frame["rpm"] = float("nan")
    bad_command = encode(EventCommand(header=header, cycle=5, sol1_on_deg=10.0, lag_s=5e-3, sol1_off_deg=190.0,
                                      closed_loop=True, ref_lift_m=9e-3, lift_error_m=0.0, lag_ff_s=5e-3, lag_p_s=0.0,
                                      lag_i_s=0.0, ref_open_deg=40.0, ref_close_deg=300.0, timing_saturated=False))
    out_of_range = msgpack.unpackb(bad_command)
    out_of_range["lag_s"] = 1.0
    bad_schedule = msgpack.unpackb(encode(SolenoidSchedule(
        header=header, cycle=0, active=True, late=False, sol1_on_deg=5.0, lag_ticks=125, sol1_off_deg=200.0,
        hold_ticks=100, horizon_deg=600.0)))
    bad_schedule["lag_ticks"] = 0
    bad_injection = msgpack.unpackb(encode(Injection(header=header, quantity="oil_temp_c", value=90.0)))
    bad_injection["value"] = "hot"
    for name in ("frame", "schedule", "estimates", "command", "injection", "truth"):
        out.append((name, rng.bytes(int(rng.integers(0, 300)))))
    out += [("frame", msgpack.packb(wrong_version)), ("frame", msgpack.packb(nan_frame)),
            ("command", msgpack.packb(out_of_range)), ("schedule", msgpack.packb(bad_schedule)),
            ("injection", msgpack.packb(bad_injection)), ("estimates", msgpack.packb([1, 2, 3]))]
    return [(topics.key(bench_id, name), data) for name, data in out]


def test_garbage_on_every_topic_is_counted_and_the_bench_keeps_running(tmp_path: Path) -> None:
    from valvebench.operator import collect_events, gather_status, open_operator

    bench = start_bench(["--scenario", "paper-cl-5000"], "fuzz", "realtime", 25, log_dir=str(tmp_path))
    op = open_operator("fuzz", bench.endpoints)
    fuzz = ZenohBus.open(ZenohOptions(connect=bench.endpoints), "fuzz", "operator")
    rng = np.random.default_rng(7)
    sent = [0]
    flooding = threading.Event()

    def flood() -> None:
        while flooding.is_set():
            for key, data in _garbage("fuzz", rng):
                fuzz.publish_raw(key, data)
                sent[0] += 1

    try:
        # warm-up: services up, identified, closed loop at 9 mm
        assert wait_until(lambda: any(cmd is not None and cmd.closed_loop and est.valid
                                      for est, cmd in collect_events(op, 1.0)), 90)
        before = gather_status(op, 1.5)
        flooding.set()
        worker = threading.Thread(target=flood)
        worker.start()
        # flood until 60 closed-loop events were seen (a loaded machine runs the bench slower)
        during: list = []
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline and sum(_closed(during)) <= 60:
            during += collect_events(op, 1.0)
        flooding.clear()
        worker.join()
        time.sleep(0.5)
        after = gather_status(op, 2.5)
    finally:
        flooding.clear()
        fuzz.close()
        op.close()
        alive_processes = [name for name, p in bench.processes.items() if p.poll() is None]
        bench.stop()
    assert sent[0] > 1000
    assert alive_processes == ["plant", "cpu2", "cpu1"]
    assert set(after["alive"]) >= {"plant", "cpu2", "cpu1"}
    for service in ("plant", "cpu2", "cpu1"):
        assert after["stats"][service]["counters"]["rejected"] > 0, service
    # the control loop went on, unaffected: events kept coming, within the steady-state bound
    assert after["stats"]["cpu1"]["counters"]["events"] > before["stats"]["cpu1"]["counters"]["events"] + 50
    errors = [abs(est.lift_m - cmd.ref_lift_m) for (est, cmd), closed in zip(during, _closed(during)) if closed]
    assert len(errors) > 50 and max(errors) < 0.8e-3  # the paper's bound at 9 mm, 5000 r/min
    for name in ("plant", "cpu2", "cpu1"):
        assert "Traceback" not in (tmp_path / f"{name}.log").read_text(), name


def _closed(events: list) -> list[bool]:
    """Per (estimates, command) pair: a valid estimate of a closed-loop cycle."""
    return [est.valid and cmd is not None and cmd.closed_loop for est, cmd in events]


def _stop_leaving_no_orphan(up: subprocess.Popen, children: list[int], how: int) -> None:
    """Signal `valvebench up`: it exits 0 and every child it had is gone within 10 s."""
    up.send_signal(how)
    assert wait_or_dump(up, 30) == 0
    deadline = time.monotonic() + 10
    while alive(children) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert alive(children) == []


@pytest.mark.parametrize(("how", "frame_ticks", "frame_ms", "viewer_batch_s"), [
    (signal.SIGTERM, None, 1.2, None),  # 36° of crank at 5000 r/min; the bridge's own batches
    (signal.SIGINT, 50, 2.0, 0.25),  # the scenario's frame_ticks; `--viewer-batch`
])
def test_up_starts_a_bench_status_lists_it_and_a_signal_leaves_no_orphan(tmp_path: Path, how: int,
                                                                         frame_ticks: int | None, frame_ms: float,
                                                                         viewer_batch_s: float | None) -> None:
    """And the plant's frames are the scenario's ``frame_ticks``, or by default 36° of crank; the viewer
    bridge's batches are ``--viewer-batch``, or by default its own."""
    base = free_ports(3, contiguous=True)[0]
    web_port, grpc_port = free_ports(2)
    scenario = "paper-cl-5000"
    if frame_ticks is not None:
        scenario = str(tmp_path / "frames.toml")
        Path(scenario).write_text(f'name = "frames"\nrpm = 5000\nframe_ticks = {frame_ticks}\n')
    up = subprocess.Popen([sys.executable, "-m", "valvebench.cli", "up", "--bench-id", "uptest", "--port-base",
                           str(base), "--logs", str(tmp_path), "--scenario", scenario,
                           "--web-port", str(web_port), "--grpc-port", str(grpc_port),
                           *(() if viewer_batch_s is None else ("--viewer-batch", str(viewer_batch_s)))],
                          stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        connect = [a for p in range(base, base + 3) for a in ("--connect", f"tcp/127.0.0.1:{p}")]
        seen: list[dict] = []

        def up_and_running() -> bool:
            assert up.poll() is None, f"up exited {up.returncode}: {up.stderr.read().decode(errors='replace')}"
            status = subprocess.run([sys.executable, "-m", "valvebench.cli", "status", "--bench-id", "uptest",
                                     "--json", *connect], capture_output=True, text=True, timeout=60)
            st = json.loads(status.stdout) if status.stdout.strip() else {}
            seen[:] = [st]
            return (status.returncode == 0 and set(st["alive"]) == {"plant", "cpu2", "cpu1", "viewer"}
                    and "plant" in st["stats"] and st["stats"].get("cpu1", {}).get("counters", {}).get("events", 0) > 0
                    and "live_batch_s" in st["stats"].get("viewer", {}).get("values", {}))

        assert wait_until(up_and_running, 90, 0.5), seen
        st = seen[0]
        children = children_of(up.pid)
        assert len(children) == 4  # plant, cpu2, cpu1 and the viewer bridge
        assert st["stats"]["plant"]["values"]["mode"] == "realtime"
        assert st["stats"]["plant"]["values"]["frame_ms"] == pytest.approx(frame_ms)
        assert st["stats"]["viewer"]["values"]["live_batch_s"] == pytest.approx(viewer_batch_s or LIVE_BATCH_S)
        assert st["stats"]["cpu1"]["counters"]["events"] > 0
        cores = {Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")[2].decode(): os.sched_getaffinity(pid)
                 for pid in children}
        if (os.cpu_count() or 1) >= 2:  # the services share one core; the viewer keeps off it
            assert cores["services.plant_bench"] == cores["services.cpu2_fast"] == cores["services.cpu1_event"]
            assert cores["valvebench.viewer"] and not cores["valvebench.viewer"] & cores["services.plant_bench"]
        _stop_leaving_no_orphan(up, children, how)
    finally:
        if up.poll() is None:
            up.kill()


def test_up_runs_on_when_its_status_output_goes_away_and_still_stops_cleanly(tmp_path: Path) -> None:
    """`valvebench up 2>&1 | head -1`: the status line can no longer be written; the bench runs on
    and a signal still stops every child (it used to leave `up` hung, its Zenoh session open)."""
    base = free_ports(3, contiguous=True)[0]
    up = subprocess.Popen([sys.executable, "-m", "valvebench.cli", "up", "--bench-id", "pipegone", "--port-base",
                           str(base), "--logs", str(tmp_path), "--scenario", "paper-cl-5000", "--no-viewer"],
                          stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        assert b"up (realtime)" in up.stderr.readline()
        up.stderr.close()  # the reader goes away
        time.sleep(4.0)  # several status lines' worth
        children = children_of(up.pid)
        assert up.poll() is None and len(alive(children)) == 3
        _stop_leaving_no_orphan(up, children, signal.SIGTERM)
    finally:
        if up.poll() is None:
            up.kill()


def test_a_service_refuses_a_bad_endpoint_with_a_clear_error() -> None:
    result = subprocess.run([sys.executable, "-m", "services.plant_bench", "--connect", "localhost"],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 2
    assert "expected PROTOCOL/ADDRESS:PORT" in result.stderr


def test_a_service_refuses_a_bad_scenario_with_a_clear_error(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\nrpm = 1200\nsede = 3\n')
    result = subprocess.run([sys.executable, "-m", "services.cpu2_fast", "--scenario", str(bad)],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 2
    # file, line, key and the suggestion, in one message; no traceback
    assert f"{bad}:3: unknown key 'sede'; did you mean 'seed'?" in result.stderr
    assert "Traceback" not in result.stderr


def _kill_stray_services() -> None:
    """SIGKILL the services this session started that are still running."""
    out = subprocess.run(["pgrep", "-f", "services\\.(plant_bench|cpu2_fast|cpu1_event)"], capture_output=True,
                         text=True)
    for pid in out.stdout.split():
        if int(pid) != os.getpid() and started_by_this_session(int(pid)):
            try:
                os.kill(int(pid), signal.SIGKILL)
            except ProcessLookupError:
                pass


@pytest.fixture(autouse=True)
def _no_stray_services():
    yield
    _kill_stray_services()  # a failing test must not leave its services running into the next one


def test_the_clean_up_after_a_test_kills_its_own_services_and_leaves_anyone_elses_alone() -> None:
    """A bench run beside the tests (a benchmark, a user's `valvebench up`) must survive them."""
    sleeper = [sys.executable, "-c", "import time; time.sleep(60)", "services.plant_bench"]
    foreign_env = {k: v for k, v in os.environ.items() if k != SESSION_MARK[0]}
    ours, theirs = subprocess.Popen(sleeper), subprocess.Popen(sleeper, env=foreign_env)
    try:
        time.sleep(0.3)
        _kill_stray_services()
        assert ours.wait(timeout=10) == -signal.SIGKILL
        assert theirs.poll() is None
    finally:
        for proc in (ours, theirs):
            proc.kill()
            proc.wait()


def test_the_bus_stamps_arrival_hands_handled_topics_over_directly_and_never_sends_the_stamp() -> None:
    """``on_message`` topics skip the inbox; every message carries its arrival wall time."""
    from common.codec import decode

    est_payload = encode(EventCommand(header=Header(seq=1, sender="cpu1", rx_wall_ns=123), cycle=4, sol1_on_deg=10.0,
                                      lag_s=5e-3, sol1_off_deg=300.0, closed_loop=True, ref_lift_m=8e-3,
                                      lift_error_m=0.0, lag_ff_s=5e-3, lag_p_s=0.0, lag_i_s=0.0))
    assert b"rx_wall_ns" not in est_payload and decode(est_payload).header.rx_wall_ns == 0
    port = free_ports(1)[0]
    listener = ZenohBus.open(ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",)), "bustest", "cpu2")
    talker = ZenohBus.open(ZenohOptions(connect=(f"tcp/127.0.0.1:{port}",)), "bustest", "cpu1")
    handled: list[tuple[EventCommand, int]] = []
    try:
        listener.join(("command", "injection"), {"command": lambda m: handled.append((m, threading.get_ident()))})
        sent_after = time.time_ns()
        deadline = time.monotonic() + 10.0
        queued: list = []
        while not (handled and queued) and time.monotonic() < deadline:  # until both routes are up
            talker.publish("command", decode(est_payload))
            talker.publish("injection", Injection(header=Header(seq=1, sender="operator"), quantity="oil_temp_c",
                                                  value=40.0, ramp_s=0.0, clear=False))
            time.sleep(0.05)
            queued += drained(listener)
        assert handled, "the handler never ran"
        msg, thread = handled[0]
        assert msg.cycle == 4 and sent_after <= msg.header.rx_wall_ns <= time.time_ns()
        assert thread != threading.get_ident()  # run on the bus's receiving thread
        assert queued and {topic for topic, _ in queued} == {"injection"}  # commands never queued
        assert all(m.header.rx_wall_ns >= sent_after for _, m in queued)
    finally:
        talker.close()
        listener.close()


def test_zenoh_receiving_threads_keep_their_python_state_between_callbacks() -> None:
    """A thread-local set in one callback is still there in the next on the same thread.

    Without ``keep_thread_state`` every callback ran in a fresh Python thread state (and
    allocated and freed a frame stack: ~1000 page faults a second in CPU2)."""
    port = free_ports(1)[0]
    listener = ZenohBus.open(ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",)), "tstate", "cpu2")
    talker = ZenohBus.open(ZenohOptions(connect=(f"tcp/127.0.0.1:{port}",)), "tstate", "cpu1")
    local = threading.local()
    seen: list[tuple[int, bool]] = []  # (receiving thread, whether its thread-local was set)

    def handler(msg) -> None:
        seen.append((threading.get_ident(), getattr(local, "visited", False)))
        local.visited = True

    try:
        listener.join(("command",), {"command": handler})
        deadline = time.monotonic() + 10.0
        while len(seen) < 50 and time.monotonic() < deadline:
            talker.publish("command", EventCommand(header=Header(seq=len(seen), sender="cpu1"), cycle=1,
                                                   sol1_on_deg=10.0, lag_s=5e-3, sol1_off_deg=300.0,
                                                   closed_loop=True, ref_lift_m=8e-3, lift_error_m=0.0,
                                                   lag_ff_s=5e-3, lag_p_s=0.0, lag_i_s=0.0))
            time.sleep(0.005)
        assert len(seen) >= 50
        # the first callback on each receiving thread finds nothing; every later one finds its mark
        # (Zenoh may hand callbacks to another of its threads at any time, under load too)
        by_thread: dict[int, list[bool]] = {}
        for thread, visited in seen:
            by_thread.setdefault(thread, []).append(visited)
        assert all(marks[0] is False and all(marks[1:]) for marks in by_thread.values()), by_thread
        assert max(len(marks) for marks in by_thread.values()) >= 10, by_thread
    finally:
        talker.close()
        listener.close()


def test_a_realtime_bench_runs_cpu1_above_cpu2_above_the_plant_under_sched_fifo(tmp_path: Path) -> None:
    """The main thread and Zenoh's runtime threads of each service carry its SCHED_FIFO priority.

    (numpy's BLAS starts idle helper threads at import, before the priority is set.)
    """
    priority = {name: topics.NODES[name].rt_priority for name in topics.CONTROL_PATH}

    probe = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(5)"])
    try:
        os.sched_setscheduler(probe.pid, os.SCHED_FIFO, os.sched_param(1))
    except PermissionError:
        pytest.skip("this machine does not grant SCHED_FIFO (no CAP_SYS_NICE): the services run without it")
    finally:
        probe.kill()
        probe.wait()
    bench = start_bench(["--scenario", "paper-cl-5000"], "rtprio", "realtime", 25, log_dir=str(tmp_path))
    try:
        bus = ZenohBus.open(ZenohOptions(connect=bench.endpoints), "rtprio", "operator")
        bus.watch_alive()
        deadline = time.monotonic() + 30
        while not {"plant", "cpu2", "cpu1"} <= bus.alive() and time.monotonic() < deadline:
            time.sleep(0.05)
        bus.close()
        for name, process in bench.processes.items():
            task = Path(f"/proc/{process.pid}/task")
            zenoh_threads = [int(t.name) for t in task.iterdir() if (t / "comm").read_text().strip() != "python"]
            assert len(zenoh_threads) >= 3  # Zenoh's runtime: app, net, acc, rx, tx …
            for tid in [process.pid, *zenoh_threads]:
                assert os.sched_getscheduler(tid) == os.SCHED_FIFO, (name, tid)
                assert os.sched_getparam(tid).sched_priority == priority[name], (name, tid)
        assert priority["cpu1"] > priority["cpu2"] > priority["plant"]
    finally:
        bench.stop()


def _cpu_latency_request_us() -> int | None:
    """The kernel's current aggregate CPU latency request (reading the device returns it)."""
    import struct

    try:
        with open("/dev/cpu_dma_latency", "rb") as device:
            return struct.unpack("=i", device.read(4))[0]
    except OSError:
        return None


def test_realtime_placement_picks_among_the_cores_the_bench_may_use() -> None:
    """Under taskset or a container's cpuset the cores are not 0..n-1; one core pins nothing."""
    assert realtime_cores("shared", {2, 3}) == {"plant": 3, "cpu2": 3, "cpu1": 3}
    assert realtime_cores("split", {3, 2, 7}) == {"plant": 2, "cpu2": 7, "cpu1": 7}
    assert realtime_cores("shared", {5}) == {} == realtime_cores("split", {0})


def _cores(status: dict) -> dict[str, tuple[int, ...]]:
    """The cores each service reports it is pinned to."""
    return {name: tuple(status["stats"][name]["values"]["scheduling"]["cpus"]) for name in ("plant", "cpu2", "cpu1")}


def _status_once_up(bench, bench_id: str, timeout_s: float = 30.0) -> dict:
    """The bench's status once all three services have published their statistics."""
    from valvebench.operator import gather_status, open_operator

    bus = open_operator(bench_id, bench.endpoints)
    try:
        deadline = time.monotonic() + timeout_s
        while True:
            status = gather_status(bus, 1.2)
            if {"plant", "cpu2", "cpu1"} <= set(status["stats"]) or time.monotonic() > deadline:
                return status
    finally:
        bus.close()


def _latency_request_holders() -> set[int]:
    """Processes holding /dev/cpu_dma_latency open: each one's request is in force while it does."""
    holders = set()
    for fd_dir in Path("/proc").glob("[0-9]*/fd"):
        try:
            links = [os.readlink(fd) for fd in fd_dir.iterdir()]
        except OSError:  # gone, or not ours to read
            continue
        if "/dev/cpu_dma_latency" in links:
            holders.add(int(fd_dir.parent.name))
    return holders


def test_a_realtime_bench_shares_one_core_and_holds_idle_cores_polling_only_while_it_runs(tmp_path: Path) -> None:
    """All three services on one core (the default placement; `split` parts the plant from the controllers);
    each service holds the PM QoS request (the kernel reports 0 µs) only while it runs.

    The kernel's figure is the strictest request of any process on the machine (other tests' benches
    too, when the suite runs on every core): what this bench holds is read from its processes' open
    files, and the kernel's figure is compared with the one before only when no one else holds one."""
    if _cpu_latency_request_us() is None:
        pytest.skip("/dev/cpu_dma_latency is not readable here (needs root; CI runs as root)")
    others = _latency_request_holders()
    before = _cpu_latency_request_us()
    assert others or before > 0, "a zero-latency request nobody holds open: the test could not tell"
    bench = start_bench(["--scenario", "paper-cl-5000"], "qos", "realtime", 25, log_dir=str(tmp_path))
    try:
        status = _status_once_up(bench, "qos")
        pids = {name: process.pid for name, process in bench.processes.items()}
        assert {name for name, pid in pids.items() if pid in _latency_request_holders()} == {"plant", "cpu2", "cpu1"}
        assert _cpu_latency_request_us() == 0
        for name in ("plant", "cpu2", "cpu1"):
            assert status["stats"][name]["values"]["scheduling"]["cpu_latency_us"] == 0, name
        cores = _cores(status)
        if (os.cpu_count() or 1) >= 2:  # the default placement: all three on one core
            assert len(set(cores.values())) == 1 and len(cores["plant"]) == 1, cores
        # every link of the chain estimates → command → schedule → plant is timed
        time.sleep(1.5)
        latency = {name: stats["latency"] for name, stats in _status_once_up(bench, "qos")["stats"].items()}
        for service, figure in (("cpu1", "estimate_latency"), ("cpu2", "command_transport"),
                                ("cpu2", "command_margin"), ("plant", "schedule_transport"),
                                ("plant", "schedule_wait")):
            summary = latency[service][figure]
            assert summary["n"] > 0 and 0.0 <= summary["p50_ms"] < 24.0, (service, figure, summary)
    finally:
        bench.stop()
    assert not set(pids.values()) & _latency_request_holders()
    if not _latency_request_holders():  # with nobody's request open, the kernel's figure is its default again
        after = _cpu_latency_request_us()
        assert after == before if not others else after > 0, (before, after)
    # a bench told not to poll leaves the kernel's default alone
    bench = start_bench(["--scenario", "paper-cl-5000"], "qos2", "realtime", 25, log_dir=str(tmp_path),
                        poll_idle=False, placement="split")
    try:
        status = _status_once_up(bench, "qos2")
        for name in ("plant", "cpu2", "cpu1"):
            assert status["stats"][name]["values"]["scheduling"]["cpu_latency_us"] is None, name
        assert not {process.pid for process in bench.processes.values()} & _latency_request_holders()
        cores = _cores(status)
        if (os.cpu_count() or 1) >= 2:  # split: the plant apart from the controllers, which share a core
            assert cores["cpu2"] == cores["cpu1"] != cores["plant"], cores
    finally:
        bench.stop()


def test_a_cpu_latency_request_writes_the_value_and_a_refusal_warns(tmp_path: Path, caplog) -> None:
    import logging
    import struct

    from common import service_cli

    device = tmp_path / "cpu_dma_latency"
    device.write_bytes(b"")
    fd = service_cli.request_cpu_latency(0, logging.getLogger("plant"), device=str(device))
    assert fd is not None
    os.close(fd)
    assert struct.unpack("=i", device.read_bytes()) == (0,)
    with caplog.at_level(logging.WARNING):
        assert service_cli.request_cpu_latency(0, logging.getLogger("plant"), str(tmp_path / "absent")) is None
    assert "without a CPU latency request" in caplog.text
    assert service_cli.request_cpu_latency(None, logging.getLogger("plant"), str(device)) is None


def test_without_the_right_to_real_time_priority_a_service_warns_and_runs_normally(monkeypatch, caplog) -> None:
    import logging

    from common import service_cli

    def refuse(*_args):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    with caplog.at_level(logging.WARNING):
        assert service_cli.set_realtime_priority(20, logging.getLogger("cpu2")) is False
    assert "without real-time priority" in caplog.text
    assert service_cli.set_realtime_priority(None, logging.getLogger("cpu2")) is False


def test_a_handler_that_raises_is_logged_and_counted_and_the_topic_keeps_flowing(caplog) -> None:
    import logging

    from common.bus import LocalNetwork

    network = LocalNetwork()
    cpu2, cpu1 = network.bus("t", "cpu2"), network.bus("t", "cpu1")
    seen: list[int] = []

    def handler(msg) -> None:
        seen.append(msg.cycle)
        if msg.cycle == 1:
            raise RuntimeError("a bug in the handler")

    cpu2.join(("command",), {"command": handler})
    with caplog.at_level(logging.ERROR):
        for cycle in range(3):
            cpu1.publish("command", EventCommand(header=Header(seq=cycle, sender="cpu1"), cycle=cycle, sol1_on_deg=10.0,
                                                 lag_s=5e-3, sol1_off_deg=300.0, closed_loop=True, ref_lift_m=8e-3,
                                                 lift_error_m=0.0, lag_ff_s=5e-3, lag_p_s=0.0, lag_i_s=0.0))
    assert seen == [0, 1, 2] and cpu2.handler_errors == 1
    assert "the handler of a command message failed" in caplog.text and "a bug in the handler" in caplog.text


def test_socket_directories_of_dead_benches_are_swept_and_live_ones_kept(tmp_path: Path) -> None:
    from valvebench.zenoh_run import sweep_socket_dirs

    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    for name in (f"valvebench-{dead.pid}-abc", f"valvebench-{os.getpid()}-def", "valvebench-x-1", "other"):
        (tmp_path / name).mkdir()
        (tmp_path / name / "plant.sock").touch()
    assert sweep_socket_dirs(str(tmp_path)) == [f"valvebench-{dead.pid}-abc"]
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([f"valvebench-{os.getpid()}-def", "valvebench-x-1", "other"])


def test_cpu2_answers_no_command_before_the_participants_it_waits_for_are_seen() -> None:
    """A lockstep runner's handshake: CPU2 told to wait for the runner publishes no schedule
    (which the runner logs) before it sees the runner's token, and answers CPU1's repeat after."""
    from common.bus import LocalNetwork
    from common.clock import MonotonicClock
    from common.params import ActuatorParams
    from common.scenario import parse_scenario
    from common.stats import LoopStats
    from helpers import short_steps
    from services.cpu1_event.configure import cpu1_from_scenario
    from services.cpu2_fast import shell
    from services.cpu2_fast.configure import cpu2_from_scenario

    scenario = parse_scenario(short_steps(), "<short>")
    nominal = ActuatorParams().nominal()
    network = LocalNetwork()
    bus, plant = network.bus("t", "cpu2"), network.bus("t", "plant")
    schedules = []
    plant.subscribe("schedule", schedules.append)
    stats = LoopStats("cpu2")
    handlers = shell._Handlers(bus, MonotonicClock(), cpu2_from_scenario(scenario, nominal), stats, ("runner",))
    start = cpu1_from_scenario(scenario, nominal).start()
    handlers.on_command(start)
    assert schedules == [] and stats.counters["commands_before_start"] == 1
    network.bus("t", "runner").declare_alive()
    handlers.on_command(start)  # CPU1's repeat
    assert [s.cycle for s in schedules] == [start.cycle]
    handlers.on_command(start)
    assert len(schedules) == 1 and stats.counters["duplicate_commands"] == 1


def test_a_script_that_runs_a_lockstep_bench_unguarded_runs_once(tmp_path: Path) -> None:
    """The services are forked from a fork server (`valvebench.service_processes`); Python's
    ``multiprocessing`` would have each child run the caller's main script again, and a user's
    script calling the runner at its top level (no ``if __name__ == "__main__"``) would then
    start benches within benches. It must run once and get its run."""
    scenario, arg = short_scenario(tmp_path, cycles=70)
    marks = tmp_path / "marks.txt"
    script = tmp_path / "user_script.py"
    script.write_text(
        "from common.scenario import load_scenario\n"
        "from valvebench.zenoh_run import run_zenoh\n"
        f"open({str(marks)!r}, 'a').write('ran\\n')\n"
        f"result = run_zenoh(load_scenario({arg[1]!r}), {arg!r}, frame_ticks=2500)\n"
        f"open({str(marks)!r}, 'a').write(f\"cycles {{len(result.cycles['cycle'])}}\\n\")\n")
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=180, env=env,
                          cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert marks.read_text().splitlines() == ["ran", f"cycles {scenario.cycles}"]
