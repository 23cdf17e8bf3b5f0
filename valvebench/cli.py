"""The operator's command line: ``valvebench run``, ``sweep`` and friends.

Exit codes: 0 success, 1 a scenario expectation failed, 2 bad input (a bad
argument or scenario file; nothing was run).
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

import click

from common.scenario import ScenarioError, builtin_names, load_scenario


def _scenario_argument(sc) -> str:
    """How a child service names the scenario: the built-in's name, or the file's absolute path."""
    if sc.source.startswith("<builtin:"):
        return sc.source[len("<builtin:"):-1]
    return str(Path(sc.source).resolve())


def _fail_input(message: str) -> None:
    click.echo(f"error: {message}", err=True)
    sys.exit(2)


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="valvebench")
def main() -> None:
    """valvebench: a software-in-the-loop bench for adaptive camless valve control."""


@main.command()
@click.argument("scenario")
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Output folder (default runs/<scenario>-s<seed>).")
@click.option("--seed", type=click.IntRange(min=0), default=None, help="Override the scenario's seed.")
@click.option("--cycles", type=click.IntRange(min=1), default=None, help="Shorten the run to this many cycles per group.")
@click.option("--transport", type=click.Choice(["inproc", "zenoh"]), default="inproc", show_default=True,
              help="inproc: the three cores in this process; zenoh: three service processes in lockstep.")
@click.option("--frame-ticks", type=click.IntRange(1, 2500), default=None,
              help="Ticks per plant frame (default 2500, 100 ms; results do not depend on it).")
@click.option("--router", default=None, help="With --transport zenoh: join this router instead of peer-to-peer.")
@click.option("--rrd/--no-rrd", "record", default=True, show_default=True,
              help="Write recording.rrd (full-rate traces, about 3 MB per simulated second) in process.")
@click.option("--progress/--no-progress", default=True, show_default=True)
def run(scenario: str, out_dir: Path | None, seed: int | None, cycles: int | None, transport: str,
        frame_ticks: int | None, router: str | None, record: bool, progress: bool) -> None:
    """Run SCENARIO (a built-in name or a TOML file) and write its report."""
    try:
        sc = load_scenario(scenario).with_overrides(seed=seed, cycles=cycles)
    except ScenarioError as exc:
        _fail_input(str(exc))
    except FileNotFoundError as exc:
        _fail_input(f"{exc}; built-in scenarios: {', '.join(builtin_names())}")
    from valvebench import report as report_mod
    from valvebench.runner import INPROC_FRAME_TICKS, run_inproc, software_versions, warm_up

    t0 = time.perf_counter()
    if transport == "inproc":
        warm_up()
    startup_s = time.perf_counter() - t0
    out = out_dir or Path("runs") / f"{sc.name}-s{sc.seed}"
    out.mkdir(parents=True, exist_ok=True)
    import signal as signal_mod

    def interrupt(signum, frame) -> None:  # noqa: ARG001
        raise KeyboardInterrupt

    # SIGTERM ends the run like Ctrl-C: the recording is closed, the last checkpoint stays
    signal_mod.signal(signal_mod.SIGTERM, interrupt)

    def partial_info(sim_s: float, cycles_done: int, error: str | None = None) -> dict:
        return {"sim_s": sim_s, "wall_s": time.perf_counter() - t0, "rtf": None, "seed": sc.seed,
                "transport": transport, "partial": True, "cycles_done": cycles_done, "error": error,
                "versions": software_versions()}

    def checkpoint(columns, sim_s: float) -> None:
        """A report of what is done so far, replaced atomically: a killed run leaves it."""
        report_mod.write_report_json(out, columns, sc, partial_info(sim_s, int(len(columns["cycle"]))))

    def execute(on_cycle=None):
        if transport == "inproc":
            if not record:
                return run_inproc(sc, on_cycle=on_cycle, frame_ticks=frame_ticks, checkpoint=checkpoint)
            from valvebench.rerun_adapter import RerunTracer

            with RerunTracer(sc.name, out / "recording.rrd") as tracer:
                return run_inproc(sc, on_cycle=on_cycle, frame_ticks=frame_ticks, tracer=tracer,
                                  checkpoint=checkpoint)
        from valvebench.zenoh_run import BenchFailure, run_zenoh

        source = _scenario_argument(sc)
        try:
            return run_zenoh(sc, ["--scenario", source], frame_ticks=frame_ticks or INPROC_FRAME_TICKS, router=router,
                             log_dir=str(out), on_cycle=on_cycle)
        except BenchFailure as exc:
            n = max(exc.log.estimates, default=-1) + 1
            if n:
                report_mod.write_outputs(out, exc.log.columns(n), sc, partial_info(exc.log.sim_s(), n, str(exc)))
            click.echo(f"error: {exc}; partial report of {n} cycles in {out}", err=True)
            sys.exit(3)

    try:
        if progress and sys.stderr.isatty():
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeRemainingColumn

            with Progress("[bold]{task.description}", BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                          transient=True) as bar:
                task = bar.add_task(sc.name, total=None)
                result = execute(lambda done, total: bar.update(task, completed=done, total=total))
        else:
            result = execute()
    except KeyboardInterrupt:
        click.echo(f"interrupted; the last checkpoint report and the recording are in {out}", err=True)
        sys.exit(130)
    run_info = {
        "sim_s": result.sim_s,
        "wall_s": result.wall_s,
        "rtf": result.rtf,
        "startup_s": startup_s,
        "seed": sc.seed,
        "transport": transport,
        "deadline_misses": result.deadline_misses,
        "interlock_trips": result.interlock_trips,
        "rejected_messages": result.rejected,
        "versions": software_versions(),
    }
    rep = report_mod.write_outputs(out, result.cycles, sc, run_info)
    _print_outcome(rep, out)
    sys.exit(0 if rep["passed"] else 1)


def _print_outcome(rep: dict, out: Path) -> None:
    click.echo(f"{rep['name']}: {rep['sim_s']:.1f} s simulated in {rep['wall_s']:.2f} s "
               f"({rep['rtf']:.0f}x real time); report in {out}")
    for e in rep["expectations"]:
        mark = "PASS" if e["passed"] else "FAIL"
        where = f" @ {e['ref_mm']} mm" if e.get("ref_mm") is not None else ""
        bound = " ".join(f"{k} {e[k]}" for k in ("min", "max") if e.get(k) is not None)
        values = ", ".join("None" if v is None else f"{v:.4g}" for v in e["values"])
        click.echo(f"  {mark} {e['metric']}{where} ({bound}): {values}")


@main.command()
@click.option("--rpm", default="1200", show_default=True, help="Engine speed(s): 1200, 1200,5000 or START:STOP:STEP.")
@click.option("--oil-temp", default="40", show_default=True, help="Oil temperature(s) in °C, same forms.")
@click.option("--lag-ms", default="3.0:5.8:0.4", show_default=True, help="Solenoid lag(s) in ms, same forms.")
@click.option("--json", "as_json", is_flag=True, help="Print a JSON list of objects instead of a table.")
def sweep(rpm: str, oil_temp: str, lag_ms: str, as_json: bool) -> None:
    """The actuator's open-loop map, noise off: lift and timings against lag, speed, oil temperature."""
    from valvebench.sweep import parse_range, sweep as run_sweep

    try:
        rpms, temps, lags = parse_range(rpm), parse_range(oil_temp), parse_range(lag_ms)
    except ValueError as exc:
        _fail_input(str(exc))
    for name, values, lo, hi in (("--rpm", rpms, 500, 7000), ("--oil-temp", temps, -30, 150), ("--lag-ms", lags, 0.5, 12)):
        bad = [v for v in values if not (lo <= v <= hi)]
        if bad:
            _fail_input(f"{name} {bad[0]:g} is outside [{lo}, {hi}]")
    rows = run_sweep(rpms, temps, lags)
    if as_json:
        clean = [{k: (None if isinstance(v, float) and not math.isfinite(v) else round(float(v), 6))
                  for k, v in r.items()} for r in rows]
        click.echo(json.dumps(clean, indent=2))
        return
    from rich.console import Console
    from rich.table import Table

    table = Table(title="open-loop map (noise off; times from the solenoid-1 command)")
    heads = [("r/min", "rpm", "{:.0f}"), ("oil °C", "oil_temp_c", "{:.0f}"), ("lag ms", "lag_ms", "{:.2f}"),
             ("lift mm", "lift_mm", "{:.2f}"), ("opens ms", "open_ms", "{:.2f}"), ("peak ms", "peak_ms", "{:.2f}"),
             ("dwell ms", "dwell_ms", "{:.1f}"), ("x_h ms", "close_ms", "{:.2f}"), ("seat ms", "seat_ms", "{:.1f}"),
             ("seat m/s", "seat_speed_m_s", "{:.2f}")]
    for head, _, _ in heads:
        table.add_column(head, justify="right")
    for r in rows:
        table.add_row(*("–" if not math.isfinite(r[k]) else fmt.format(r[k]) for _, k, fmt in heads))
    Console().print(table)


@main.command()
@click.option("--mode", type=click.Choice(["realtime", "lockstep"]), default="realtime", show_default=True)
@click.option("--scenario", default="paper-steps-1200", show_default=True,
              help="Scenario that configures the cores (references, oil temperature, speed).")
@click.option("--bench-id", default="bench", show_default=True)
@click.option("--frame-ticks", type=click.IntRange(1, 2500), default=25, show_default=True)
@click.option("--logs", "log_dir", type=click.Path(file_okay=False, path_type=Path), default=Path("runs/up"),
              show_default=True, help="Folder for the services' logs.")
@click.option("--port-base", type=click.IntRange(1024, 65000), default=7447, show_default=True,
              help="Plant, CPU2 and CPU1 listen on loopback at this port and the next two.")
@click.option("--viewer/--no-viewer", default=True, show_default=True,
              help="Start the Rerun viewer bridge: the native viewer with a display, else the web viewer.")
@click.option("--web", is_flag=True, help="Serve the web viewer even with a display, and open it in the browser.")
@click.option("--rrd", "rrd_path", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Also record the bench to this .rrd file (2 ms min/max envelopes of the 40 µs traces, "
                   "about 0.27 MB a second; --rrd-full-rate keeps every sample, 3 MB a second).")
@click.option("--rrd-full-rate", is_flag=True, help="The --rrd file keeps every 40 µs sample.")
@click.option("--bind", default="127.0.0.1", show_default=True,
              help="Address the viewer's ports listen on (0.0.0.0: every interface).")
@click.option("--web-port", type=click.IntRange(1, 65534), default=9090, show_default=True)
@click.option("--grpc-port", type=click.IntRange(1, 65534), default=9876, show_default=True,
              help="Port the viewer reads the live stream from.")
@click.option("--poll-idle/--no-poll-idle", default=True, show_default=True,
              help="Realtime: while the bench runs, idle cores poll instead of halting (PM QoS; needs root). "
                   "On a VM this keeps the host from waking the bench's core late; it costs the cores' "
                   "idle time.")
@click.option("--placement", type=click.Choice(["shared", "split"]), default="shared", show_default=True,
              help="Realtime: all three services on one core (a host stall of it stops the plant too, which "
                   "slips), or the plant on one core and CPU2 + CPU1 on another (lower frame lateness).")
def up(mode: str, scenario: str, bench_id: str, frame_ticks: int, log_dir: Path, port_base: int, viewer: bool,
       web: bool, rrd_path: Path | None, rrd_full_rate: bool, bind: str, web_port: int, grpc_port: int,
       poll_idle: bool, placement: str) -> None:
    """Start plant, CPU2 and CPU1 on loopback Zenoh with a live status line; Ctrl-C stops all."""
    import signal as signal_mod

    from valvebench.operator import carry_status, gather_status, open_operator
    from valvebench.rerun_adapter import has_display
    from valvebench.zenoh_run import start_bench

    try:
        sc = load_scenario(scenario)
    except (ScenarioError, FileNotFoundError) as exc:
        _fail_input(str(exc))
    source = _scenario_argument(sc)
    log_dir.mkdir(parents=True, exist_ok=True)
    stopping = {"now": False}

    def on_term(signum, frame) -> None:  # noqa: ARG001
        stopping["now"] = True

    signal_mod.signal(signal_mod.SIGTERM, on_term)
    ports = [port_base + i for i in range(3)]
    bench = start_bench(["--scenario", source], bench_id, mode, frame_ticks, log_dir=str(log_dir), ports=ports,
                        poll_idle=poll_idle, placement=placement)
    pinned = f" (core {', '.join(map(str, sorted(bench.control_cpus)))})" if bench.control_cpus else ""
    click.echo(f"bench {bench_id!r} up ({mode}); plant, cpu2, cpu1{pinned} on {', '.join(bench.endpoints)}; "
               f"logs in {log_dir}; Ctrl-C stops", err=True)
    address = None
    if viewer:
        address = _start_viewer_bridge(bench, bench_id, log_dir, web, rrd_path, rrd_full_rate, bind, web_port,
                                       grpc_port)
    bus = open_operator(bench_id, bench.endpoints)
    code = 0
    shown = None
    viewer_told = None
    status_out = True  # until writing the status line fails (stderr closed: `up 2>&1 | head`)
    try:
        while not stopping["now"]:
            dead = bench.dead()
            if [name for name in dead if name != "viewer"]:
                _echo_quietly(f"\nerror: {', '.join(dead)} exited; see {log_dir}")
                code = 1
                break
            shown = carry_status(shown, gather_status(bus, 0.5))
            news = _viewer_news(bench, shown, log_dir, address)
            if news and news != viewer_told:  # told once: the address when it serves, a viewer that fails or is
                viewer_told = news            # closed (the bench goes on)
                _echo_quietly(f"\n{news}")
                if news.startswith("Rerun web viewer: ") and has_display():
                    _open_browser(address)
            if status_out:  # the bench runs on without it; `valvebench status` still shows it
                status_out = _echo_quietly("\r" + _status_line(shown) + "   ", nl=False)
    except KeyboardInterrupt:
        pass
    finally:
        signal_mod.signal(signal_mod.SIGINT, signal_mod.SIG_IGN)  # a second Ctrl-C does not cut the stop short
        bus.close()
        bench.stop()
        _echo_quietly("\nstopped")
    sys.exit(code)


def _start_viewer_bridge(bench, bench_id: str, log_dir: Path, web: bool, rrd_path: Path | None, rrd_full_rate: bool,
                         bind: str, web_port: int, grpc_port: int) -> str | None:
    """Start the viewer bridge; return the address that will show the live bench in a browser (web viewer)."""
    from valvebench.rerun_adapter import has_display, web_viewer_address
    from valvebench.zenoh_run import start_viewer

    serve_web = web or not has_display()
    sink = ["--serve-web", "--web-port", str(web_port)] if serve_web else ["--spawn"]
    sink += ["--bind", bind, "--grpc-port", str(grpc_port)]
    if rrd_path is not None:
        sink += ["--rrd", str(rrd_path)] + (["--rrd-full-rate"] if rrd_full_rate else [])
    start_viewer(bench, bench_id, sink, str(log_dir))
    if not serve_web:
        click.echo("Rerun viewer: the native viewer opens in a window (--web serves the web viewer instead)", err=True)
        return None
    return web_viewer_address(bind, web_port, grpc_port)


def _open_browser(address: str) -> bool:
    """Open ``address`` in a graphical browser if there is one; never raises, never waits for it."""
    import threading
    import webbrowser

    try:
        browser = webbrowser.get()
    except Exception:  # noqa: BLE001 - no browser: the address is printed anyway
        return False
    if getattr(browser, "name", "") in ("www-browser", "lynx", "w3m", "links", "elinks"):
        return False  # a text browser would take over the terminal of the status line
    threading.Thread(target=lambda: _quietly(browser.open, address), daemon=True).start()
    return True


def _quietly(call, *args) -> None:
    try:
        call(*args)
    except Exception:  # noqa: BLE001
        pass


def _viewer_news(bench, status: dict, log_dir: Path, address: str | None) -> str | None:
    """What to tell the user about the viewer: its address once it serves, or that it failed or went away."""
    process = bench.processes.get("viewer")
    if process is not None and process.poll() is not None:
        return f"viewer bridge exited (code {process.returncode}); the bench runs on; see {log_dir / 'viewer.log'}"
    state = status.get("stats", {}).get("viewer", {}).get("values", {}).get("live_viewer")
    if isinstance(state, str) and state.startswith(("failed", "exited")):
        return f"Rerun viewer {state}; the bench runs on; see {log_dir / 'viewer.log'}"
    if state == "web" and address is not None:
        return f"Rerun web viewer: {address}"
    return None


def _echo_quietly(text: str, nl: bool = True) -> bool:
    """Write ``text`` to stderr; False, and nothing raised, if stderr is gone."""
    try:
        click.echo(text, nl=nl, err=True)
        return True
    except OSError:
        return False


def _status_line(st: dict) -> str:
    ev, cmd = st.get("last_event", {}), st.get("last_command", {})
    plant = st.get("stats", {}).get("plant", {}).get("values", {})
    from valvebench.operator import deadline_misses

    misses = sum(deadline_misses(st))

    def f(v, spec):
        return "–" if v is None else format(v, spec)

    return (f"cycle {ev.get('cycle', '–')}  {'closed' if cmd.get('closed_loop') else 'open'}  "
            f"ref {f(cmd.get('ref_mm'), '.2f')} mm  lift {f(ev.get('lift_mm'), '.2f')} mm  "
            f"ζ̂o {f(ev.get('zeta_open_hat'), '.3f')} ζ̂c {f(ev.get('zeta_close_hat'), '.3f')}  "
            f"oil {f(plant.get('oil_temp_c'), '.1f')} °C  misses {misses}  alive {','.join(st['alive'])}")


@main.command()
@click.option("--bench-id", default="bench", show_default=True)
@click.option("--connect", multiple=True, help="Zenoh endpoint(s) of the bench (default: valvebench up's ports).")
@click.option("--json", "as_json", is_flag=True)
@click.option("--wait", "wait_s", type=click.FloatRange(0.2, 30), default=1.5, show_default=True)
def status(bench_id: str, connect: tuple[str, ...], as_json: bool, wait_s: float) -> None:
    """List the live services of a bench with their loop statistics."""
    from valvebench.operator import gather_status, open_operator

    bus = open_operator(bench_id, connect)
    try:
        st = gather_status(bus, wait_s)
    finally:
        bus.close()
    if as_json:
        click.echo(json.dumps(st, indent=2, default=str))
        return
    click.echo(f"bench {bench_id}: alive {', '.join(st['alive']) or 'none'}")
    for service, snap in sorted(st["stats"].items()):
        lat = "; ".join(f"{k} p50 {v['p50_ms']:.3f} p99 {v['p99_ms']:.3f} max {v['max_ms']:.3f} ms"
                        for k, v in snap.get("latency", {}).items() if v.get("p50_ms") is not None)
        counters = ", ".join(f"{k} {v}" for k, v in sorted(snap.get("counters", {}).items()))
        click.echo(f"  {service}: {counters}" + (f"\n    {lat}" if lat else ""))
    if "last_event" in st:
        click.echo("  " + _status_line(st))
    viewer = st["stats"].get("viewer", {}).get("values", {})
    if viewer:
        where = f" at {viewer['web_address']}" if viewer.get("web_address") else ""
        rate = (f"; live {viewer.get('live_kB_s', 0):g} kB/s in {viewer.get('live_msgs_s', 0):g} messages/s, "
                f"{viewer.get('live_queue_s', 0):g} s queued"
                if "live_kB_s" in viewer and viewer.get("live_viewer") in ("web", "native") else "")
        click.echo(f"  Rerun viewer: {viewer.get('live_viewer', '?')}{where}{rate}")


def _request(bench_id: str, connect: tuple[str, ...], quantity: str, value: float | None, ramp: str | None,
             clear: bool) -> None:
    from valvebench.operator import open_operator, parse_duration_s, send_request, validate_request

    try:
        validate_request(quantity, value, clear)
        ramp_s = parse_duration_s(ramp) if ramp else 0.0
    except ValueError as exc:
        _fail_input(str(exc))
    bus = open_operator(bench_id, connect)
    try:
        acks = send_request(bus, quantity, value, ramp_s, clear)
    finally:
        bus.close()
    if not acks:
        click.echo(f"error: no service acknowledged {quantity} (is the bench up?)", err=True)
        sys.exit(1)
    for ack in acks:
        state = "applied" if ack.accepted else "REFUSED"
        click.echo(f"{ack.header.sender}: {state} at t={ack.header.t_ns * 1e-9:.3f} s (simulated): {ack.detail}")
    if not all(a.accepted for a in acks):
        sys.exit(2)


@main.command()
@click.argument("quantity")
@click.argument("value", type=float, required=False)
@click.option("--ramp", default=None, help="Ramp to VALUE over this long (30s, 2m); a step without it.")
@click.option("--clear", is_flag=True, help="Remove the injection: back to the scenario's value.")
@click.option("--topic", default=None, help="For link faults (link-delay, link-jitter, link-drop): the topic.")
@click.option("--bench-id", default="bench", show_default=True)
@click.option("--connect", multiple=True)
def inject(quantity: str, value: float | None, ramp: str | None, clear: bool, topic: str | None, bench_id: str,
           connect: tuple[str, ...]) -> None:
    """Inject a quantity on a running bench: oil temperature, supply pressure, engine speed, solenoid
    delay and sensor faults on the plant, and link faults on a topic.

    Short names work: oil-temp, supply-pressure, engine-speed, delay1, delay2, lift-sensor-offset,
    lift-sensor-dropout, link-delay (ms), link-jitter (ms), link-drop (0..1) with --topic.
    """
    aliases = {"oil-temp": "oil_temp_c", "supply-pressure": "supply_pressure_kpa", "engine-speed": "rpm",
               "rpm": "rpm", "delay1": "delay1_offset_ms", "delay2": "delay2_offset_ms",
               "lift-sensor-offset": "lift_sensor_offset_mm", "lift-sensor-dropout": "lift_sensor_dropout",
               "link-delay": "link_delay_ms", "link-jitter": "link_jitter_ms", "link-drop": "link_drop"}
    name = aliases.get(quantity, quantity)
    if name.startswith("link_") and ":" not in name:
        name = f"{name}:{topic or ''}"
    _request(bench_id, connect, name, value, ramp, clear)


@main.command("set")
@click.argument("reference", type=click.Choice(["lift", "open", "close"]))
@click.argument("value", type=float, required=False)
@click.option("--clear", is_flag=True, help="Back to the scenario's reference schedule.")
@click.option("--bench-id", default="bench", show_default=True)
@click.option("--connect", multiple=True)
def set_cmd(reference: str, value: float | None, clear: bool, bench_id: str, connect: tuple[str, ...]) -> None:
    """Set a reference on a running bench: lift (mm), open or close (crank degrees)."""
    quantity = {"lift": "lift_mm", "open": "open_deg", "close": "close_deg"}[reference]
    _request(bench_id, connect, quantity, value, None, clear)


@main.command()
@click.option("--listen", multiple=True, default=("tcp/0.0.0.0:7447",), show_default=True)
@click.option("--users", "users_file", type=click.Path(exists=True, dir_okay=False), default=None,
              envvar="VALVEBENCH_USERS_FILE",
              help="Require authentication against this user:password file and enforce the bench's access policy.")
@click.option("--bench-id", default="bench", show_default=True, help="With --users: the bench the policy is for.")
def router(listen: tuple[str, ...], users_file: str | None, bench_id: str) -> None:
    """Run a Zenoh router (no separate binary needed for compose or several hosts).

    With --users only known services may connect, each may publish and subscribe
    only what the bench's wiring gives it (common/security.py).
    """
    import signal as signal_mod
    import threading

    import zenoh

    from common.zenoh_conf import ZenohOptions, build_config

    stop = threading.Event()
    for sig in (signal_mod.SIGINT, signal_mod.SIGTERM):
        signal_mod.signal(sig, lambda *_: stop.set())
    opts = ZenohOptions(mode="router", listen=listen)
    if users_file is not None:
        from common.security import access_policy, read_users

        try:
            read_users(users_file)
            topics_bench = access_policy(bench_id)
        except ValueError as exc:
            _fail_input(str(exc))
        opts = ZenohOptions(mode="router", listen=listen, users_file=str(Path(users_file).resolve()),
                            access_control=topics_bench)
    session = zenoh.open(build_config(opts))
    click.echo(f"zenoh router listening on {', '.join(listen)}"
               + (f", authenticated, access control for bench {bench_id!r}" if users_file else ""), err=True)
    stop.wait()
    session.close()


@main.command()
@click.argument("path", type=click.Path(dir_okay=False, path_type=Path))
def credentials(path: Path) -> None:
    """Write a user:password file with a random password for every service (for router --users)."""
    from common.security import write_users

    users = write_users(path)
    click.echo(f"wrote {path} for {', '.join(users)}; give each service VALVEBENCH_USER and VALVEBENCH_PASSWORD")


@main.command("scenarios")
def scenarios_cmd() -> None:
    """List the built-in scenarios."""
    for name in builtin_names():
        sc = load_scenario(name)
        click.echo(f"{name:20s} {sc.description.splitlines()[0] if sc.description else ''}")


if __name__ == "__main__":
    main()
