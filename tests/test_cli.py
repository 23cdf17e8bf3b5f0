"""The operator's command line, run as users run it (issue: core and operator's bench)."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import pytest

from valvebench.zenoh_run import free_ports

from helpers import alive, children_of, wait_until


def cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "valvebench.cli", *args], capture_output=True, text=True,
                          timeout=timeout)


def test_run_writes_the_report_plots_and_summary_and_passes(tmp_path: Path) -> None:
    out = tmp_path / "run"
    result = cli("run", "paper-steps-1200", "--cycles", "200", "--out", str(out), "--no-progress")
    assert result.returncode == 0, result.stdout + result.stderr
    report = json.loads((out / "report.json").read_text())
    for field in ("levels", "groups", "zeta_o_cycles_to_90pct", "zeta_c_cycles_to_90pct", "sim_s", "wall_s", "rtf",
                  "seed", "scenario"):
        assert field in report
    assert report["levels"][0]["ref_mm"] == pytest.approx(9.3)
    for field in ("ref_mm", "cycles_to_within_0p5mm", "max_ss_abs_error_mm", "mean_mm", "sigma3_mm",
                  "area_sigma3_pct"):
        assert field in report["levels"][0]
    assert report["passed"] is True
    for name in ("summary.md", "step_response.png", "zeta_convergence.png", "lift_histograms.png", "cycles.csv"):
        assert (out / name).stat().st_size > 0, name
    assert "paper" in (out / "summary.md").read_text()


def test_same_scenario_and_seed_give_the_same_report(tmp_path: Path) -> None:
    reports = []
    for k in range(2):
        out = tmp_path / f"r{k}"
        assert cli("run", "paper-ol-5000", "--cycles", "120", "--out", str(out), "--no-progress").returncode in (0, 1)
        report = json.loads((out / "report.json").read_text())
        for wall_clock in ("wall_s", "rtf"):
            report.pop(wall_clock)
        reports.append(report)
    assert reports[0] == reports[1]
    assert reports[0]["groups"] and reports[0]["groups"][0]["sigma3_mm"] > 0


def test_no_plots_gives_the_same_report_and_leaves_no_plot_of_an_earlier_run(tmp_path: Path) -> None:
    reports, stale = {}, ("step_response.png", "oil_temperature.png")
    for flag in ("--plots", "--no-plots"):
        out = tmp_path / flag
        out.mkdir()
        for name in stale:  # an earlier run's plots in the folder
            (out / name).write_bytes(b"an earlier run's plot")
        result = cli("run", "paper-steps-1200", "--cycles", "100", "--out", str(out), "--no-progress", "--no-rrd",
                     flag)
        assert result.returncode == 0, result.stdout + result.stderr
        report = json.loads((out / "report.json").read_text())
        reports[flag] = {key: value for key, value in report.items() if key not in ("wall_s", "rtf", "startup_s")}
        assert all((out / name).stat().st_size > 0 for name in ("summary.md", "cycles.csv", "cycles.parquet"))
        pngs = {png.name: png.read_bytes()[:8] for png in out.glob("*.png")}
        if flag == "--plots":  # drawn anew; the oil plot has no data (the oil stays at 40 °C): gone
            assert set(pngs) == {"step_response.png", "lift_histograms.png", "zeta_convergence.png", "timing.png"}
            assert set(pngs.values()) == {b"\x89PNG\r\n\x1a\n"}
        else:
            assert pngs == {}
    assert reports["--plots"] == reports["--no-plots"]


def test_a_failed_expectation_exits_1(tmp_path: Path) -> None:
    scenario = tmp_path / "strict.toml"
    scenario.write_text('name = "strict"\nrpm = 1200\ncycles = 100\n[[reference]]\ncycle = 60\nlift_mm = 9.0\n'
                        '[[expect]]\nmetric = "max_ss_abs_error_mm"\nref_mm = 9.0\nmax = 0.001\n')
    result = cli("run", str(scenario), "--out", str(tmp_path / "o"), "--no-progress")
    assert result.returncode == 1
    assert "FAIL max_ss_abs_error_mm" in result.stdout


def test_a_bad_scenario_exits_2_names_key_and_line_and_runs_nothing(tmp_path: Path) -> None:
    scenario = tmp_path / "bad.toml"
    scenario.write_text('name = "bad"\nrpm = 1200\n[control]\nlagms = 5\n')
    out = tmp_path / "never"
    result = cli("run", str(scenario), "--out", str(out), "--no-progress")
    assert result.returncode == 2
    assert "bad.toml:4" in result.stderr and "lagms" in result.stderr
    assert not out.exists()


@pytest.mark.parametrize("args", [["run", "no-such-scenario"], ["run", "paper-ol-1200", "--cycles", "0"],
                                  ["run", "paper-ol-1200", "--transport", "carrier-pigeon"],
                                  ["sweep", "--lag-ms", "5:3:1"], ["sweep", "--rpm", "99999"],
                                  ["inject", "oil-temp", "900"], ["inject", "warp-drive", "1"], ["set", "lift", "20"],
                                  ["inject", "oil-temp", "90", "--ramp", "soon"]])
def test_bad_arguments_exit_2_with_a_message(args: list[str]) -> None:
    result = cli(*args)
    assert result.returncode == 2, result.stdout + result.stderr
    assert result.stderr.strip()


def test_sweep_json_has_the_documented_fields_and_the_model_table() -> None:
    result = cli("sweep", "--rpm", "1200", "--oil-temp", "40", "--lag-ms", "3.4,5.0", "--json")
    assert result.returncode == 0, result.stderr
    rows = json.loads(result.stdout)
    assert [r["lag_ms"] for r in rows] == [3.4, 5.0]
    for field in ("lag_ms", "lift_mm", "open_ms", "peak_ms", "dwell_ms", "seat_ms", "seat_speed_m_s"):
        assert all(field in r for r in rows)
    assert rows[1]["lift_mm"] == pytest.approx(8.99, abs=0.15)
    assert rows[0]["lift_mm"] == pytest.approx(2.94, abs=0.15)


def reject_non_json(constant: str) -> None:
    """``json.loads`` hook: NaN and Infinity are not JSON."""
    raise AssertionError(f"status --json wrote {constant}, which is not JSON")


@pytest.fixture(scope="module")
def live_bench(tmp_path_factory):
    """``valvebench up`` at 5000 r/min in realtime, shared by this module's tests of a running
    bench (each touches quantities of its own); yields the CLI arguments that reach it."""
    base = free_ports(3, contiguous=True)[0]
    args = ["--bench-id", f"cli{base}"]
    args += [a for p in range(base, base + 3) for a in ("--connect", f"tcp/127.0.0.1:{p}")]
    up = subprocess.Popen([sys.executable, "-m", "valvebench.cli", "up", *args[:2], "--port-base", str(base),
                           "--logs", str(tmp_path_factory.mktemp("up")), "--scenario", "paper-cl-5000", "--no-viewer"],
                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

    def running() -> bool:  # the three services up and the loop closed, however loaded the machine
        status = cli("status", "--json", *args)
        if status.returncode != 0:
            return False
        st = json.loads(status.stdout)
        return st.get("last_command", {}).get("closed_loop", False) and "plant" in st["stats"]

    try:
        assert wait_until(running, 90, 0.5), "the bench did not come up"
        yield args
    finally:
        up.send_signal(signal.SIGTERM)
        up.wait(timeout=30)


def status_once(bench: list[str], condition, timeout_s: float = 60.0) -> dict:
    """The bench's ``status --json`` once ``condition(status)`` holds (statistics come once a second)."""
    seen: dict = {}

    def holds() -> bool:
        seen["status"] = json.loads(cli("status", "--json", *bench).stdout or "{}", parse_constant=reject_non_json)
        try:
            return bool(condition(seen["status"]))
        except (KeyError, TypeError):  # a service's statistics not in yet
            return False

    assert wait_until(holds, timeout_s, 0.0), f"the bench's status never showed it: {seen.get('status')}"
    return seen["status"]


def test_inject_and_set_on_a_running_bench_are_acknowledged_and_seen_in_status(live_bench) -> None:
    bench = live_bench  # CLI arguments that name the bench and reach it
    oil = cli("inject", "oil-temp", "90", "--ramp", "30s", *bench)
    assert oil.returncode == 0, oil.stdout + oil.stderr
    assert "plant: applied" in oil.stdout and "oil_temp_c -> 90 °C over 30 s" in oil.stdout
    lift = cli("set", "lift", "7.0", *bench)
    assert lift.returncode == 0, lift.stdout + lift.stderr
    assert "cpu1: applied" in lift.stdout and "lift_m = 7 mm" in lift.stdout
    applied_at_s = float(re.search(r"applied at t=([0-9.]+) s", lift.stdout)[1])
    assert applied_at_s > 1.0  # the simulated time of the event CPU1 last acted on, not 0
    unreachable = cli("set", "open", "719.9", *bench)  # solenoid 1 may not switch on there
    assert unreachable.returncode == 2 and "cpu1: REFUSED" in unreachable.stdout
    assert "out of reach" in unreachable.stdout
    st = status_once(bench, lambda st: "oil_temp_c" in st["stats"]["plant"]["values"]["injections"]
                     and st["stats"]["cpu1"]["values"]["ref_mm"] == pytest.approx(7.0))
    injections = st["stats"]["plant"]["values"]["injections"]
    assert injections["oil_temp_c"]["state"] == "ramping" and injections["oil_temp_c"]["target"] == 90.0
    assert 40.0 < st["stats"]["plant"]["values"]["oil_temp_c"] < 90.0
    assert st["stats"]["cpu1"]["values"]["setpoints"] == {"lift_m": pytest.approx(7e-3)}
    assert st["stats"]["cpu1"]["values"]["ref_mm"] == pytest.approx(7.0)
    plain = cli("status", *bench).stdout
    assert "injection oil_temp_c: " in plain and "target 90" in plain and "set-point lift_m = 7 mm" in plain
    cleared = cli("set", "lift", "--clear", *bench)
    assert cleared.returncode == 0 and "back to the scenario" in cleared.stdout
    status_once(bench, lambda st: st["stats"]["cpu1"]["values"]["setpoints"] == {})


def test_link_faults_are_applied_by_the_publisher_and_show_in_status(live_bench) -> None:
    bench = live_bench  # CLI arguments that name the bench and reach it
    delay = cli("inject", "link-delay", "20", "--topic", "estimates", *bench)
    assert delay.returncode == 0, delay.stdout + delay.stderr
    assert delay.stdout.startswith("cpu2: applied") and "link_delay_s = 20 ms on estimates" in delay.stdout
    bad = cli("inject", "link-delay", "20", "--topic", "bogus", *bench)
    assert bad.returncode == 2 and "unknown topic 'bogus'" in bad.stderr
    st = status_once(bench, lambda st: st["stats"]["cpu2"]["values"]["link_faults"]
                     and st["stats"]["cpu1"]["latency"]["estimate_latency"]["max_ms"] >= 20.0)
    assert st["stats"]["cpu2"]["values"]["link_faults"] == {"estimates": {"link_delay_s": pytest.approx(0.02)}}
    cleared = cli("inject", "link-delay", "--clear", "--topic", "estimates", *bench)
    assert cleared.returncode == 0 and "cleared on estimates" in cleared.stdout


def test_a_request_whose_first_copy_is_lost_is_sent_again_and_applied_once(live_bench) -> None:
    """What a new session's first publication may meet: it goes nowhere. The operator sends the
    request again until it is answered; here every later copy goes out twice, and the plant
    applies one and the operator takes one answer."""
    from valvebench.operator import _drain, gather_status, open_operator, send_request

    bus = open_operator(live_bench[1], live_bench[3::2])
    try:
        def injections() -> int | None:
            plant = gather_status(bus, 1.5)["stats"].get("plant")
            return None if plant is None else plant["counters"].get("injections", 0)

        before = injections()
        assert before is not None
        publish, sent = bus.publish, []

        def lossy_publish(topic: str, msg) -> None:
            sent.append(topic)
            if topic == "injection" and len(sent) > 1:  # the first copy is lost, each later one doubled
                publish(topic, msg)
                publish(topic, msg)

        bus.publish = lossy_publish
        acks = send_request(bus, "lift_sensor_offset_m", 0.0, 0.0, False, timeout_s=20.0, resend_s=0.05)
        bus.publish = publish
        assert [(a.header.sender, a.accepted) for a in acks] == [("plant", True)]
        assert len(sent) >= 2
        again = [m for _, m in _drain(bus, 1.0) if getattr(m, "request_seq", None) == acks[0].request_seq]
        assert again == []
        assert wait_until(lambda: (injections() or 0) > before, 30, 0.0)
        assert injections() == before + 1
    finally:
        bus.close()


@pytest.mark.parametrize("how", [signal.SIGKILL, signal.SIGTERM])
def test_a_killed_run_leaves_a_readable_partial_report_and_recording(tmp_path: Path, how: int) -> None:
    from rerun.chunk import RrdReader

    out = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "valvebench.cli", "run", "paper-steps-1200", "--out", str(out),
                             "--no-progress"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            report = out / "report.json"
            if report.exists() and json.loads(report.read_text()).get("cycles_done", 0) >= 300:
                break
            time.sleep(0.2)
        recorder = children_of(proc.pid)
        proc.send_signal(how)
        proc.wait(timeout=60)
        # the recorder finishes what reached it, then exits (after a SIGKILL of the run too)
        assert wait_until(lambda: not alive(recorder), 60), "the recorder outlived the run"
    finally:
        if proc.poll() is None:
            proc.kill()
    report = json.loads((out / "report.json").read_text())  # never half written
    assert report["partial"] is True and report["cycles_done"] >= 300
    assert report["levels"] and report["levels"][0]["ref_mm"] == pytest.approx(9.3)
    assert not (out / "report.json.tmp").exists() or how == signal.SIGKILL
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        reader = RrdReader(str(out / "recording.rrd"))
    # the recording is finished, footer and all: by the run on SIGTERM, by the recorder on its own
    # after a SIGKILL of the run
    assert not any("no footer" in str(w.message) for w in caught)
    chunks = reader.stream().filter(content="/plant/frame/lift").to_chunks()
    samples = sum(chunk.to_record_batch().num_rows for chunk in chunks)
    assert samples > 0


def test_the_live_status_line_keeps_what_a_short_window_missed() -> None:
    """Statistics come once a second; a half-second window that misses one keeps the last."""
    from valvebench.cli import _status_line
    from valvebench.operator import carry_status

    first = {"alive": ["cpu1", "cpu2", "plant"],
             "stats": {"plant": {"values": {"oil_temp_c": 40.0}, "counters": {"late_edges": 1}},
                       "cpu2": {"counters": {"late_commands": 2}}},
             "last_event": {"cycle": 7, "lift_mm": 8.9, "zeta_open_hat": 1.1, "zeta_close_hat": 1.3},
             "last_command": {"cycle": 8, "closed_loop": True, "ref_mm": 9.0}}
    window = {"alive": ["cpu1", "cpu2", "plant"], "stats": {"cpu1": {"values": {}}},
              "last_event": {"cycle": 8, "lift_mm": 9.1, "zeta_open_hat": 1.1, "zeta_close_hat": 1.3}}
    shown = carry_status(carry_status(None, first), window)
    line = _status_line(shown)
    assert "cycle 8" in line and "lift 9.10 mm" in line and "ref 9.00 mm" in line
    assert "oil 40.0 °C" in line and "misses 3" in line
    assert _status_line(window).count("–") >= 2 and "misses 0" in _status_line(window)  # what it was before
