"""Speed benchmarks of the bench, with figures measured in one run (quoted in README.md).

    python benchmarks/run_benchmarks.py inproc      # RTF in process vs a fine-step pure-Python plant
    python benchmarks/run_benchmarks.py zenoh       # RTF lockstep over Zenoh vs in process
    python benchmarks/run_benchmarks.py realtime --rpm 5000 --duration 300 [--runs 5]
    python benchmarks/run_benchmarks.py campaign    # campaign runs/min: 1 core, every core, a 2-worker LocalCluster
    python benchmarks/run_benchmarks.py mainjob     # ./scripts/run.sh end to end, its recording, its parts
    python benchmarks/run_benchmarks.py all         # inproc, mainjob, zenoh (100 ms frames) and campaign in one run

Each prints a JSON object; ``--out FILE`` writes it too. Timings are wall-clock
on a shared machine: compare the ratios measured in one run, not across runs.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from common.messages import Header, SolenoidSchedule
from common.scenario import load_scenario
from common.timebase import TICK_S
from common.topics import PLACEMENTS
from services.plant_bench.core import PlantConfig, PlantCore
from valvebench.runner import run_inproc, warm_up


def machine() -> dict:
    return {"cpus": os.cpu_count(), "machine": platform.machine(), "python": platform.python_version(),
            "processor": platform.processor() or platform.machine()}


def plant_rtf(reference: bool, cycles: int) -> float:
    """Real-time factor of the plant alone, open loop at 5 ms lag, 1200 r/min, 1 ms frames."""
    plant = PlantCore(PlantConfig(rpm=1200.0, reference_kernel=reference, substeps=40 if reference else 2))
    period = 2500
    t0 = time.perf_counter()
    for c in range(cycles):
        plant.apply_schedule(SolenoidSchedule(
            header=Header(), cycle=c, active=True, sol1_on_deg=720.0 * c + 10 * 0.288, lag_ticks=125,
            sol1_off_deg=720.0 * c + 635 * 0.288, hold_ticks=100, horizon_deg=720.0 * (c + 1) - 120.0))
        for _ in range(period // 25):
            plant.step(25)
    wall = time.perf_counter() - t0
    return cycles * period * TICK_S / wall


def bench_inproc(args) -> dict:
    warm_up()
    sc = load_scenario("paper-steps-1200")
    result = run_inproc(sc)
    plant_fast = plant_rtf(False, 20)
    plant_ref = plant_rtf(True, args.reference_cycles)
    return {
        "benchmark": "inproc paper-steps-1200", "machine": machine(),
        "sim_s": result.sim_s, "wall_s": result.wall_s, "rtf_inproc_full_bench": result.rtf,
        "rtf_plant_compiled_1ms_frames": plant_fast, "rtf_plant_pure_python_1us_rk4": plant_ref,
        "speedup_full_bench_vs_pure_python_plant": result.rtf / plant_ref,
    }


def bench_zenoh(args) -> dict:
    from valvebench.service_processes import start_fork_server
    from valvebench.zenoh_run import run_zenoh

    start_fork_server()  # it loads the services while this process warms up: a runner's later runs
    warm_up()
    sc = load_scenario("paper-steps-1200")
    if args.cycles:
        sc = sc.with_overrides(cycles=args.cycles)
    inproc = run_inproc(sc)
    out = {"benchmark": "lockstep over zenoh, paper-steps-1200", "machine": machine(), "sim_s": inproc.sim_s,
           "rtf_inproc": inproc.rtf}
    for ft in args.frame_ticks:
        marks: dict[str, float] = {}
        t0 = time.perf_counter()

        def reported(done: int, total: int) -> None:  # start-up: to the first cycle; then the chain's pace
            marks.setdefault("first", time.perf_counter() - t0)
            marks["last"], marks["done"] = time.perf_counter() - t0, done

        z = run_zenoh(sc, ["--scenario", "paper-steps-1200"], frame_ticks=ft, on_cycle=reported)
        same = all(np.array_equal(z.cycles[k], inproc.cycles[k], equal_nan=z.cycles[k].dtype.kind == "f")
                   for k in z.cycles)
        out[f"rtf_zenoh_frames_{ft}"] = z.rtf
        out[f"identical_to_inproc_frames_{ft}"] = same
        out[f"startup_s_frames_{ft}"] = marks["first"]
        out[f"cycle_ms_frames_{ft}"] = (marks["last"] - marks["first"]) / max(marks["done"] - 1, 1) * 1e3
    return out


def bench_main_job(args) -> dict:
    """``./scripts/run.sh`` (set up already) from command to report, ``--runs`` times, and
    the same run without its recording, without its plots and with a full-rate recording; with
    the recording's size per simulated second."""
    import subprocess
    import tempfile

    root = Path(__file__).resolve().parent.parent
    subprocess.run([str(root / "scripts" / "setup.sh")], check=True)
    out: dict = {"benchmark": "main job: ./scripts/run.sh (paper-steps-1200)", "machine": machine()}
    with tempfile.TemporaryDirectory() as tmp:
        for label, extra in (("", []), ("_without_recording", ["--no-rrd"]), ("_without_plots", ["--no-plots"]),
                             ("_full_rate_recording", ["--rrd-full-rate"])):
            walls = []
            for k in range(args.runs):
                folder = Path(tmp) / f"run{label}{k}"
                t0 = time.perf_counter()
                subprocess.run([str(root / "scripts" / "run.sh"), "paper-steps-1200", "--out", str(folder),
                                "--no-progress", *extra], check=True, stdout=subprocess.DEVNULL)
                walls.append(time.perf_counter() - t0)
            report = json.loads((folder / "report.json").read_text())
            out[f"wall_s{label}"] = min(walls)
            out[f"wall_s{label}_each"] = walls
            out[f"run_wall_s{label}"] = report["wall_s"]
            if (folder / "recording.rrd").exists():
                size = (folder / "recording.rrd").stat().st_size
                out[f"recording_mb{label}"] = size / 1e6
                out[f"recording_mb_per_sim_s{label}"] = size / 1e6 / report["sim_s"]
        out["sim_s"] = report["sim_s"]
    return out


def steal_s() -> float | None:
    """CPU time the hypervisor took from this VM's vCPUs so far (/proc/stat 'steal'), in seconds."""
    try:
        fields = Path("/proc/stat").read_text().split("\n", 1)[0].split()
        return int(fields[8]) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None


def bench_realtime(args) -> dict:
    """``runs`` realtime benches one after another; one run's figures, or each run's and a summary."""
    if args.runs == 1:
        return realtime_run(args, Path(args.log_dir))
    runs = [realtime_run(args, Path(args.log_dir) / f"run-{k + 1}") for k in range(args.runs)]
    return {"benchmark": runs[0]["benchmark"], "machine": machine(), "runs": len(runs),
            "summary": realtime_summary(runs), "each": runs}


def realtime_summary(runs: list[dict]) -> dict:
    """The figures the README quotes, one entry per run, in order."""
    def p99(run: dict, name: str):
        return None if run.get(name) is None else run[name]["p99_ms"]

    return {
        "deadline_misses": [r["deadline_misses"] for r in runs],
        "events": [r["events"] for r in runs],
        "estimate_latency_p99_ms": [p99(r, "estimate_latency_ms") for r in runs],
        "schedule_margin_min_ms": [r["schedule_margin_min_ms"] for r in runs],
        "frame_lateness_p99_ms": [p99(r, "frame_lateness_ms") for r in runs],
        "plant_slipped_ms": [round(r["plant_slipped_ms"]) for r in runs],
        "frames_lost": [r["frames_lost"] for r in runs],
    }


def realtime_run(args, log_dir: Path) -> dict:
    """A realtime bench for ``duration`` seconds; the services' own statistics at the end."""
    from valvebench.operator import deadline_misses, gather_status, open_operator
    from valvebench.zenoh_run import free_ports, start_bench

    scenario = "paper-cl-5000" if args.rpm == 5000 else "paper-cl-1200"
    ports = free_ports(3)
    log_dir.mkdir(parents=True, exist_ok=True)
    stolen_before = steal_s()
    bench = start_bench(["--scenario", scenario], "rtbench", "realtime", None, log_dir=str(log_dir), ports=ports,
                        poll_idle=not args.no_poll_idle, placement=args.placement)
    try:
        # nothing else listens meanwhile: the figures are the three services' own
        end = time.monotonic() + args.duration
        while time.monotonic() < end and not bench.dead():
            time.sleep(0.5)
        dead = {name: bench.processes[name].returncode for name in bench.dead()}
        if dead:  # a bench that lost a service has no figures to give
            raise SystemExit(f"realtime benchmark: {', '.join(f'{n} exited ({c})' for n, c in dead.items())} "
                             f"after {args.duration - (end - time.monotonic()):.0f} s; see {log_dir}")
        bus = open_operator("rtbench", bench.endpoints)
        try:
            status = gather_status(bus, 2.5)
        finally:
            bus.close()
    finally:
        bench.stop()
    late_edges, late_commands = deadline_misses(status)

    def stat(service: str, kind: str, name: str, default=None):
        """One figure of a service's statistics map (kind: counters, values or latency)."""
        return status["stats"].get(service, {}).get(kind, {}).get(name, default)

    return {
        "benchmark": f"realtime {args.rpm} r/min for {args.duration} s", "machine": machine(),
        "placement": args.placement, "poll_idle": not args.no_poll_idle,
        # a miss: a schedule that reached the plant after its first edge, or a command that reached
        # CPU2 after its first edge was due (refused)
        "deadline_misses": late_edges + late_commands,
        "late_edges": late_edges,
        "late_commands": late_commands,
        "invalid_events": stat("cpu1", "counters", "invalid_events"),
        "events": stat("cpu1", "counters", "events"),
        "estimate_latency_ms": stat("cpu1", "latency", "estimate_latency"),
        "estimate_compute_ms": stat("cpu2", "latency", "estimate_compute"),
        "frame_ms": stat("plant", "values", "frame_ms"),
        "frame_lateness_ms": stat("plant", "latency", "frame_lateness"),
        "schedule_margin_min_ms": stat("plant", "values", "schedule_margin_min_ms"),
        "schedule_margin_ms": stat("plant", "latency", "schedule_margin"),
        "plant_overruns": stat("plant", "counters", "overruns", 0),
        "plant_slipped_ms": stat("plant", "values", "slipped_ms", 0.0),
        "frame_transport_ms": stat("cpu2", "latency", "frame_transport"),
        # the rest of the chain, estimates → command → schedule → applied by the plant
        "cpu1_event_exec_ms": stat("cpu1", "latency", "event_exec"),
        "command_transport_ms": stat("cpu2", "latency", "command_transport"),
        "command_margin_ms": stat("cpu2", "latency", "command_margin"),
        "schedule_transport_ms": stat("plant", "latency", "schedule_transport"),
        "schedule_wait_ms": stat("plant", "latency", "schedule_wait"),
        "frames_lost": stat("cpu2", "counters", "frames_lost", 0),
        "alive": status["alive"],
        "scheduling": {name: stats.get("values", {}).get("scheduling") for name, stats in status["stats"].items()},
        "host_steal_s": None if stolen_before is None else round(steal_s() - stolen_before, 2),
    }


def bench_campaign(args) -> dict:
    """Runs per minute of one campaign on 1 worker, on every core and on a 2-worker Dask LocalCluster.

    Runs per minute count from the workers being up to the last report; ``startup_s`` is
    the time to start them (the local pool's first start includes its fork server's).
    The executors take turns ``--repeat`` times and each keeps its best, which a
    machine shared with other work needs. Then one statistics run, its groups the tasks,
    on 1 worker and on every core.
    """
    from valvebench.campaign import DaskExecutor, LocalPool, default_workers, parse_seeds, plan, run_campaign, summary_of

    entries = plan([load_scenario(name) for name in args.scenarios], parse_seeds(args.seeds))
    cores = default_workers()
    makers = {"1_core": lambda: LocalPool(1), "all_cores": lambda: LocalPool(cores),
              "local_cluster_2": lambda: DaskExecutor(local_workers=2)}
    out = {"benchmark": f"campaign of {', '.join(args.scenarios)} × seeds {args.seeds}", "machine": machine(),
           "runs": len(entries), "cores": cores, "repeat": args.repeat}
    aggregates = {}
    for _ in range(args.repeat):
        for name, make in makers.items():
            campaign = run_campaign(entries, make())
            if not campaign.complete:
                raise SystemExit(f"campaign benchmark: {name}: {len(campaign.errors)} runs did not complete: "
                                 f"{next(iter(campaign.errors.values()))}")
            ex = campaign.execution
            per_min = 60.0 * len(entries) / (ex["wall_s"] - ex["startup_s"])
            if per_min > out.get(f"runs_per_min_{name}", 0.0):
                out[f"runs_per_min_{name}"] = per_min
                out[f"startup_s_{name}"] = ex["startup_s"]
            aggregates[name] = summary_of(campaign)["variants"]
    out["speedup_all_cores_vs_1_core"] = out["runs_per_min_all_cores"] / out["runs_per_min_1_core"]
    out["speedup_local_cluster_2_vs_1_core"] = out["runs_per_min_local_cluster_2"] / out["runs_per_min_1_core"]
    out["identical_aggregates"] = all(a == aggregates["1_core"] for a in aggregates.values())
    groups = plan([load_scenario(args.groups_scenario)])
    for _ in range(args.repeat):
        for name, workers in (("1_core", 1), ("all_cores", cores)):
            ex = run_campaign(groups, LocalPool(workers)).execution
            wall = ex["wall_s"] - ex["startup_s"]
            out[f"groups_run_wall_s_{name}"] = min(wall, out.get(f"groups_run_wall_s_{name}", wall))
    out["groups_run"] = f"{args.groups_scenario}, {ex['tasks']} groups"
    out["groups_run_speedup_all_cores_vs_1_core"] = out["groups_run_wall_s_1_core"] / out["groups_run_wall_s_all_cores"]
    return out


def positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text}: at least 1")
    return value


HEADLINE = {
    "rtf_inproc": ("inproc", "rtf_inproc_full_bench"),
    "rtf_pure_python_plant": ("inproc", "rtf_plant_pure_python_1us_rk4"),
    "inproc_vs_pure_python": ("inproc", "speedup_full_bench_vs_pure_python_plant"),
    "main_job_wall_s": ("mainjob", "wall_s"),
    "recording_mb_per_sim_s": ("mainjob", "recording_mb_per_sim_s"),
    "rtf_lockstep": ("zenoh", "rtf_zenoh_frames_2500"),
    "lockstep_identical_to_inproc": ("zenoh", "identical_to_inproc_frames_2500"),
    "campaign_runs_per_min_1_core": ("campaign", "runs_per_min_1_core"),
    "campaign_runs_per_min_all_cores": ("campaign", "runs_per_min_all_cores"),
    "campaign_runs_per_min_local_cluster_2": ("campaign", "runs_per_min_local_cluster_2"),
}
"""The figures the README's speed table quotes: (benchmark, its key)."""


def bench_all(args, defaults: dict[str, argparse.Namespace]) -> dict:
    """Every benchmark but the realtime one, one after another in one run, and the headline figures."""
    out: dict = {"benchmark": "all: inproc, mainjob, zenoh, campaign", "machine": machine(),
                 "load_average_start": os.getloadavg()}
    own = {"mainjob": {"runs": args.runs}, "campaign": {"repeat": args.repeat}, "zenoh": {"frame_ticks": [2500]}}
    for name, bench in (("inproc", bench_inproc), ("mainjob", bench_main_job), ("zenoh", bench_zenoh),
                        ("campaign", bench_campaign)):
        options = argparse.Namespace(**{**vars(defaults[name]), **own.get(name, {})})
        t0 = time.perf_counter()
        out[name] = bench(options)
        out[name]["benchmark_wall_s"] = time.perf_counter() - t0
        print(f"{name}: done in {out[name]['benchmark_wall_s']:.0f} s", file=sys.stderr, flush=True)
    out["load_average_end"] = os.getloadavg()
    out["headline"] = {label: out[name].get(key) for label, (name, key) in HEADLINE.items()}
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="which", required=True)
    p = sub.add_parser("inproc")
    p.add_argument("--reference-cycles", type=int, default=5)
    p = sub.add_parser("zenoh")
    p.add_argument("--cycles", type=int, default=None)
    p.add_argument("--frame-ticks", type=int, nargs="+", default=[2500, 250, 25])
    p = sub.add_parser("realtime")
    p.add_argument("--rpm", type=int, choices=[1200, 5000], default=5000)
    p.add_argument("--duration", type=float, default=300.0)
    p.add_argument("--runs", type=positive_int, default=1, help="Benches one after another (a summary lists each).")
    p.add_argument("--log-dir", default="runs/benchmark-realtime")
    p.add_argument("--no-poll-idle", action="store_true",
                   help="Let idle cores halt (the kernel's default) instead of polling while the bench runs.")
    p.add_argument("--placement", choices=PLACEMENTS, default=PLACEMENTS[0],
                   help="shared: all three services on one core; split: the plant on one, the controllers on another.")
    p = sub.add_parser("campaign")
    p.add_argument("--scenarios", nargs="+", default=["paper-steps-1200", "paper-steps-5000"])
    p.add_argument("--seeds", default="1:4")
    p.add_argument("--groups-scenario", default="paper-cl-1200", help="A statistics scenario: one run, split by group.")
    p.add_argument("--repeat", type=positive_int, default=1, help="Turns of each executor; each keeps its best.")
    p = sub.add_parser("mainjob")
    p.add_argument("--runs", type=positive_int, default=3, help="Runs of each variant; each keeps its fastest.")
    p = sub.add_parser("all")
    p.add_argument("--runs", type=positive_int, default=3, help="Main-job runs of each variant (as mainjob --runs).")
    p.add_argument("--repeat", type=positive_int, default=1, help="Campaign turns of each executor (as campaign --repeat).")
    for p in sub.choices.values():
        p.add_argument("--out", default=None)
    args = parser.parse_args()
    if args.which == "all":
        result = bench_all(args, {name: p.parse_args([]) for name, p in sub.choices.items()})
    else:
        result = {"inproc": bench_inproc, "zenoh": bench_zenoh, "realtime": bench_realtime,
                  "campaign": bench_campaign, "mainjob": bench_main_job}[args.which](args)
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")


if __name__ == "__main__":
    sys.exit(main())
