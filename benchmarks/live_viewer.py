"""How far behind the bench is the live web viewer, in a real browser, for as long as the bench runs?

    python benchmarks/live_viewer.py [--minutes 10] [--node-modules DIR] [--chromium PATH]
                                     [--shots DIR] [--out DIR] [--viewport 1600x1000]

Starts ``valvebench up`` (a realtime bench with its viewer bridge, no display), opens the
address it prints in headless Chromium (software WebGL, SwiftShader) driven by
playwright-core (``benchmarks/live_viewer.js``), and every `SAMPLE_EVERY_S` reads from the page
how far the viewer has got: the newest ``sim_time`` it holds and where its cursor is.
The bench's own simulated time comes from its estimates on the bus (stamped on arrival),
so the lag is the bench's time now minus the viewer's, in simulated seconds.

On the way it does what an operator does: ``inject oil-temp 90 --ramp 30s`` after two
minutes and ``set lift 7.0`` after four, and reports how long until the viewer holds data
from after each took effect; screenshots of the page go to ``--shots`` (the overview after a
minute; the oil ramp and the lift step once the viewer holds them, at most two minutes
later; the last minute). The bridge's own statistics (data rate to the
viewer, backlog, frames dropped) are collected from the bus.

Needs Debian's Chromium and playwright-core from npm, outside the repository::

    apt-get install -y chromium
    mkdir -p ~/viewer-tools && (cd ~/viewer-tools && npm i playwright-core)
    python benchmarks/live_viewer.py --node-modules ~/viewer-tools/node_modules

Prints a JSON summary (also ``--out``/summary.json, with every sample in samples.jsonl).
The machine is shared: the load average at start and end is part of the summary.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import shlex
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

import numpy as np

from common.messages import Ack, EventEstimates
from common.zenoh_conf import loopback_endpoint
from valvebench.operator import open_operator
from valvebench.zenoh_run import free_ports

HERE = Path(__file__).resolve().parent
DRIVER = HERE / "live_viewer.js"
INJECTIONS = ((120.0, ["inject", "oil-temp", "90", "--ramp", "30s"], "oil", 33.0),
              (240.0, ["set", "lift", "7.0"], "lift", 4.0))
"""(seconds after the page opened, valvebench command, name, simulated seconds after it took effect that
its screenshot shows: the whole ramp, a few events after the step)."""
SHOT_WAIT_S = 120.0
"""A screenshot waits at most this long for the viewer to reach its time."""
SAMPLE_EVERY_S = 0.77
"""Wall seconds between two reads of the page. Not a divisor or multiple of the bridge's batches (one a
second, `valvebench.rerun_adapter.LIVE_BATCH_S`), so that the reads fall at every point of a batch's
second: read once a second, every read fell at the same point of its batch for minutes on end (the lag
read 0.98 s, read after read, where it runs from about 0 to 1 s between two batches)."""
RPM = 1200.0
"""Engine speed of the scenario (paper-steps-1200): one cycle is 120 / RPM seconds."""


def find_node_modules(given: str | None) -> Path:
    """A node_modules folder holding playwright-core: --node-modules, NODE_PATH, then npm's global root."""
    candidates = [Path(given)] if given else []
    candidates += [Path(p) for p in os.environ.get("NODE_PATH", "").split(os.pathsep) if p]
    npm = shutil.which("npm")
    if npm and not given:
        root = subprocess.run([npm, "root", "-g"], capture_output=True, text=True, timeout=60).stdout.strip()
        if root:
            candidates.append(Path(root))
    for folder in candidates:
        if (folder / "playwright-core" / "package.json").is_file():
            return folder
    raise SystemExit("playwright-core not found (--node-modules DIR, NODE_PATH or npm's global root); "
                     "install it outside the repository: mkdir -p ~/viewer-tools && "
                     "(cd ~/viewer-tools && npm i playwright-core)")


class BenchClock:
    """The bench's simulated time now, from its latest estimates (CPU2's newest tick, stamped on arrival)."""

    def __init__(self, bench_id: str, endpoints: tuple[str, ...]) -> None:
        self.bus = open_operator(bench_id, endpoints)
        self.latest: tuple[int, int] | None = None  # (sim ns, arrival wall ns)
        self.viewer_stats: list[dict] = []
        self.acks: list[Ack] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                topic, msg = self.bus.inbox.get(timeout=0.1)
            except queue.Empty:
                continue
            if isinstance(msg, EventEstimates):
                if self.latest is None or msg.header.t_ns > self.latest[0]:
                    self.latest = (msg.header.t_ns, msg.header.rx_wall_ns)
            elif topic == "stats" and isinstance(msg, dict) and msg.get("service") == "viewer":
                self.viewer_stats.append({"wall_ms": time.time() * 1e3, **msg})

    def sim_s(self, wall_ms: float) -> float | None:
        """The bench's simulated seconds at ``wall_ms`` (it runs in real time between estimates)."""
        if self.latest is None:
            return None
        t_ns, rx_ns = self.latest
        return t_ns * 1e-9 + (wall_ms * 1e6 - rx_ns) * 1e-9

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        self.bus.close()


def percentiles(values: list[float]) -> dict:
    if not values:
        return {}
    a = np.asarray(values)
    return {"p50": round(float(np.percentile(a, 50)), 3), "p95": round(float(np.percentile(a, 95)), 3),
            "p99": round(float(np.percentile(a, 99)), 3), "max": round(float(a.max()), 3), "n": len(values)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--node-modules", default=None, help="folder holding playwright-core")
    parser.add_argument("--chromium", default=shutil.which("chromium") or "/usr/bin/chromium")
    parser.add_argument("--shots", type=Path, default=None, help="folder for the screenshots (default: --out)")
    parser.add_argument("--out", type=Path, default=Path("runs/live-viewer"))
    parser.add_argument("--viewport", default="1600x1000")
    parser.add_argument("--scenario", default="paper-steps-1200")
    parser.add_argument("--up-options", default="", metavar="OPTIONS",
                        help="further options for `valvebench up`, as one string (e.g. \"--frame-ticks 250\")")
    parser.add_argument("--nice", type=int, default=0,
                        help="run the browser at this niceness (negative needs root): a desktop favours the "
                             "window in front, a shared machine's other jobs compete with it at 0")
    args = parser.parse_args(argv)
    node_modules = find_node_modules(args.node_modules)
    node = shutil.which("node")
    if node is None or not Path(args.chromium).exists():
        raise SystemExit(f"needs node and Chromium ({args.chromium}): apt-get install -y nodejs chromium")
    width, height = (int(v) for v in args.viewport.split("x"))
    args.out.mkdir(parents=True, exist_ok=True)
    shots_dir = args.shots or args.out
    shots_dir.mkdir(parents=True, exist_ok=True)
    seconds = args.minutes * 60.0

    base = free_ports(3, contiguous=True)[0]
    web_port, grpc_port = free_ports(2)
    bench_id = f"lv{os.getpid() % 100000}"
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    up = subprocess.Popen([sys.executable, "-m", "valvebench.cli", "up", "--bench-id", bench_id, "--port-base", str(base),
                           "--web-port", str(web_port), "--grpc-port", str(grpc_port), "--logs", str(args.out / "logs"),
                           "--scenario", args.scenario, *shlex.split(args.up_options)],
                          stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env)
    endpoints = tuple(loopback_endpoint(p) for p in range(base, base + 3))
    load_start = os.getloadavg()
    address = None
    deadline = time.monotonic() + 180
    buffer = b""
    t_up = time.monotonic()
    while address is None and time.monotonic() < deadline and up.poll() is None:
        buffer += up.stderr.read1(4096)
        for line in buffer.replace(b"\r", b"\n").split(b"\n"):
            if line.startswith(b"Rerun web viewer: "):
                address = line.decode().split(": ", 1)[1].split(" ")[0]
    if address is None:
        up.kill()
        raise SystemExit(f"valvebench up printed no web viewer address: {buffer[-500:]!r}")
    printed_after_s = time.monotonic() - t_up
    threading.Thread(target=lambda: [None for _ in iter(lambda: up.stderr.read1(4096), b"")], daemon=True).start()
    assert parse_qs(urlsplit(address).query)["url"][0] == f"rerun+http://127.0.0.1:{grpc_port}/proxy"
    clock = BenchClock(bench_id, endpoints)

    shots = [(60.0, shots_dir / "live-overview.png"), (seconds - 15.0, shots_dir / "live-last-minute.png")]
    config = {"url": address, "seconds": seconds, "sample_ms": SAMPLE_EVERY_S * 1e3, "chromium": args.chromium,
              "width": width, "height": height, "shots": [[t, str(p)] for t, p in shots if t < seconds]}
    driver = subprocess.Popen([node, str(DRIVER), json.dumps(config)], stdout=subprocess.PIPE, stdin=subprocess.PIPE,
                              text=True,
                              env=dict(os.environ, NODE_PATH=str(node_modules)),
                              preexec_fn=(lambda: os.nice(args.nice)) if args.nice else None)
    samples, events = [], []
    opened_wall_ms = None
    injections = list(INJECTIONS)
    done_injections: list[dict] = []
    pending_shots: list[tuple[float, float, Path]] = []  # (viewer sim time to reach, wall deadline ms, path)
    with open(args.out / "samples.jsonl", "w") as log:
        for line in driver.stdout:
            try:
                event = json.loads(line)
            except json.JSONDecodeError:
                continue
            kind = event.get("event")
            if kind == "open":
                opened_wall_ms = event["wall_ms"]
            if kind == "sample":
                recs = [r for r in event["recordings"] if r["end_ns"] is not None]
                bench_s = clock.sim_s(event["page_ms"])
                event["bench_s"] = bench_s
                if recs and bench_s is not None:
                    event["lag_s"] = bench_s - recs[0]["end_ns"] * 1e-9
                for shot in [p for p in pending_shots if (recs and recs[0]["end_ns"] * 1e-9 >= p[0])
                             or event["page_ms"] > p[1]]:
                    pending_shots.remove(shot)  # the viewer shows the change (or it waited long enough)
                    driver.stdin.write(json.dumps({"shot": str(shot[2])}) + "\n")
                    driver.stdin.flush()
                    if recs[0]["cursor_ns"] is not None:
                        event["cursor_lag_s"] = bench_s - recs[0]["cursor_ns"] * 1e-9
                samples.append(event)
            elif kind in ("shot", "error", "started", "done"):
                events.append(event)
                print(json.dumps(event), file=sys.stderr)
            log.write(json.dumps(event) + "\n")
            since_open = (time.time() * 1e3 - opened_wall_ms) / 1e3 if opened_wall_ms else 0.0
            while injections and since_open >= injections[0][0]:
                at, command, name, show_s = injections.pop(0)
                connect = [a for ep in endpoints for a in ("--connect", ep)]
                result = subprocess.run([sys.executable, "-m", "valvebench.cli", *command, "--bench-id", bench_id,
                                         *connect], capture_output=True, text=True, timeout=60)
                # it applies from the next cycle start after the service took it ("plant: applied at t=123.456 s
                # (simulated)"; CPU1's acks carry no time): the viewer shows it once it holds two cycles more
                effect_s = clock.sim_s(time.time() * 1e3) or 0.0
                for out_line in result.stdout.splitlines():
                    if " at t=" in out_line:
                        effect_s = max(effect_s, float(out_line.split(" at t=")[1].split(" ")[0]))
                effect_s += 2 * 120.0 / RPM
                pending_shots.append((effect_s + show_s, time.time() * 1e3 + SHOT_WAIT_S * 1e3,
                                      shots_dir / f"live-{name}-{'ramp' if name == 'oil' else 'step'}.png"))
                done_injections.append({"name": name, "command": " ".join(command), "at_page_s": round(since_open, 1),
                                        "wall_ms": time.time() * 1e3, "effect_sim_s": effect_s,
                                        "exit": result.returncode, "output": result.stdout.strip()})
                print(json.dumps(done_injections[-1]), file=sys.stderr)
    driver.wait()
    viewer_stats = list(clock.viewer_stats)
    clock.close()
    up.send_signal(signal.SIGTERM)
    up_exit = up.wait(timeout=60)
    load_end = os.getloadavg()

    lagged = [s for s in samples if "lag_s" in s]
    first = lagged[0] if lagged else None
    within = next((s for s in lagged if s["lag_s"] <= 1.0), None)
    per_minute = {}
    for s in lagged:
        minute = int((s["page_ms"] - opened_wall_ms) / 60e3)
        per_minute[minute] = max(per_minute.get(minute, 0.0), s["lag_s"])
    for inj in done_injections:
        seen = next((s for s in lagged if inj["effect_sim_s"] is not None and s["wall_ms"] > inj["wall_ms"]
                     and s["bench_s"] - s["lag_s"] >= inj["effect_sim_s"]), None)
        inj["visible_after_s"] = round((seen["wall_ms"] - inj["wall_ms"]) / 1e3, 1) if seen else None
    rates = [v["values"] for v in viewer_stats if "live_kB_s" in v.get("values", {})]
    frames = [s["frames"] for s in samples]
    summary = {
        "benchmark": "live web viewer behind the bench", "minutes": args.minutes, "viewport": args.viewport,
        "browser_nice": args.nice,
        "up_options": args.up_options,
        "load_average_start": [round(x, 2) for x in load_start], "load_average_end": [round(x, 2) for x in load_end],
        "address": address, "address_printed_after_s": round(printed_after_s, 1),
        "first_data_after_open_s": round((first["page_ms"] - opened_wall_ms) / 1e3, 1) if first else None,
        "within_1s_after_open_s": round((within["page_ms"] - opened_wall_ms) / 1e3, 1) if within else None,
        "lag_s": percentiles([s["lag_s"] for s in lagged]),
        "lag_s_after_first_minute": percentiles([s["lag_s"] for s in lagged if s["page_ms"] - opened_wall_ms > 60e3]),
        "cursor_lag_s": percentiles([s["cursor_lag_s"] for s in lagged if "cursor_lag_s" in s]),
        "share_within_1s": round(float(np.mean([s["lag_s"] <= 1.0 for s in lagged])), 4) if lagged else None,
        "max_lag_s_per_minute": {m: round(v, 2) for m, v in sorted(per_minute.items())},
        "viewer_frames_per_s": round((frames[-1] - frames[0]) / max((samples[-1]["page_ms"] - samples[0]["page_ms"])
                                                                  / 1e3, 1e-9), 2) if len(frames) > 1 else None,
        "injections": done_injections,
        "bridge": {"live_kB_s": percentiles([r["live_kB_s"] for r in rates]),
                   "live_msgs_s": percentiles([r["live_msgs_s"] for r in rates]),
                   "live_queue_s": percentiles([r["live_queue_s"] for r in rates]),
                   "inbox_backlog": percentiles([r.get("inbox_backlog", 0) for r in rates]),
                   "counters": viewer_stats[-1]["counters"] if viewer_stats else None},
        "screenshots": [e["path"] for e in events if e.get("event") == "shot"],
        "errors": [e for e in events if e.get("event") == "error"],
        "up_exit": up_exit,
    }
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(json.dumps(summary, indent=2))
    return 0 if lagged else 1


if __name__ == "__main__":
    sys.exit(main())
