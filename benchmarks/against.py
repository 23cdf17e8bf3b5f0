"""This checkout against another revision, timed in turns: is a change faster, on a noisy machine?

    python benchmarks/against.py HEAD~1                       # the in-process run, 6 turns each
    python benchmarks/against.py 40f87a6 --what mainjob --runs 8
    python benchmarks/against.py main --scenario my.toml      # a scenario name or file

The revision is checked out beside this one (a detached ``git worktree`` in a temporary folder,
removed at the end) and both run with this environment's interpreter, each tree first on the
path, so the comparison is of the code alone (a revision that needs other packages than this
environment has is not comparable this way). Each side runs once untimed first (the worktree's
numeric kernels compile into its own cache), then the two take turns, ABBA, so that the
machine's drift falls on both. ``--what inproc`` times the simulation of one in-process run
without a recording (the warm-up excluded); ``mainjob`` times ``valvebench run`` from command
to exit, recording and plots included. A JSON object gives each side's times, their medians and
bests, and the ratios this / revision: under 1, this checkout is faster.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

INPROC = """
import sys, time
from common.scenario import load_scenario
from valvebench.runner import run_inproc, warm_up
warm_up()
scenario = load_scenario(sys.argv[1])
t0 = time.perf_counter()
run_inproc(scenario)
print(time.perf_counter() - t0)
"""
"""The child of one ``inproc`` turn: it prints the seconds the run took."""


class Failed(RuntimeError):
    """A step that did not work: what it was, and the last line it wrote."""


def _run(what: str, command: list[str], ok: tuple[int, ...] = (0,), **options) -> subprocess.CompletedProcess:
    done = subprocess.run(command, capture_output=True, text=True, **options)
    if done.returncode not in ok:
        last = (done.stderr.strip().splitlines() or [""])[-1]
        raise Failed(f"{what} failed (exit {done.returncode})" + (f": {last}" if last else ""))
    return done


def timed(tree: Path, what: str, scenario: str, out_dir: Path) -> float:
    """Seconds of one turn of ``what`` with ``tree``'s code."""
    env = {**os.environ, "PYTHONPATH": str(tree)}
    if what == "inproc":
        done = _run(f"the in-process run in {tree}", [sys.executable, "-c", INPROC, scenario], cwd=tree, env=env)
        return float(done.stdout.split()[-1])
    t0 = time.perf_counter()
    _run(f"valvebench run in {tree}", [sys.executable, "-m", "valvebench.cli", "run", scenario, "--out", str(out_dir),
                                       "--no-progress"], ok=(0, 1), cwd=tree, env=env)  # 1: ran, a verdict failed
    return time.perf_counter() - t0


def summary(times: list[float]) -> dict:
    return {"each_s": times, "median_s": statistics.median(times), "best_s": min(times)}


def compare(revision: str, what: str, scenario: str, runs: int) -> dict:
    """Both sides' turns and the ratios, with ``revision`` checked out in a worktree for the while."""
    if Path(scenario).exists():
        scenario = str(Path(scenario).resolve())  # each side runs in its own tree
    with tempfile.TemporaryDirectory(prefix="valvebench-against-") as tmp:
        tree = Path(tmp) / "tree"
        _run(f"git worktree add {revision}", ["git", "-C", str(ROOT), "worktree", "add", "--detach", "--quiet",
                                              str(tree), revision])
        try:
            sides = {"this": ROOT, "revision": tree}
            times: dict[str, list[float]] = {name: [] for name in sides}
            for name, where in sides.items():  # untimed: kernels compiled or loaded, files cached
                timed(where, what, scenario, Path(tmp) / f"warm-{name}")
            for turn in range(runs):
                order = list(sides) if turn % 2 == 0 else list(sides)[::-1]
                for name in order:
                    times[name].append(timed(sides[name], what, scenario, Path(tmp) / f"{name}-{turn}"))
        finally:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(tree)], capture_output=True)
    this, other = summary(times["this"]), summary(times["revision"])
    return {"benchmark": f"against {revision}: {what} {Path(scenario).name}", "runs": runs, "this": this,
            "revision": other, "ratio_median": this["median_s"] / other["median_s"],
            "ratio_best": this["best_s"] / other["best_s"]}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("revision", help="A commit, branch or tag of this repository.")
    parser.add_argument("--what", choices=("inproc", "mainjob"), default="inproc")
    parser.add_argument("--scenario", default="paper-steps-1200", help="A built-in scenario or a TOML file.")
    parser.add_argument("--runs", type=int, default=6, help="Timed turns of each side (at least 1).")
    args = parser.parse_args()
    if args.runs < 1:
        parser.error("--runs: at least 1")
    try:
        result = compare(args.revision, args.what, args.scenario, args.runs)
    except Failed as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # the worktree is gone already
        print("interrupted", file=sys.stderr)
        return 130
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
