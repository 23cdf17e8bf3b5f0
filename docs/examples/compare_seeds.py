"""Two seeds of one scenario, run, read and compared with the Python API (docs/api.md).

    python docs/examples/compare_seeds.py [OUT] [--cycles N]

Runs paper-steps-1200 shortened to N cycles (default 600: identification, 9.3 mm, then the
step to 6 mm) with seeds 1 and 2 into OUT (default runs/compare-seeds), prints each run's
closed-loop lift statistics from its per-cycle table, then compares the two runs as
`valvebench compare` does, guarding the step response. Exit status 1 if the guard fails.
"""

import argparse
import sys
from pathlib import Path

import valvebench


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", nargs="?", type=Path, default=Path("runs/compare-seeds"))
    parser.add_argument("--cycles", type=int, default=600)
    args = parser.parse_args()

    # one run per seed: the same command as `valvebench run`, its folder read back
    results = [valvebench.run("paper-steps-1200", seed=seed, cycles=args.cycles, out=args.out / f"seed-{seed}")
               for seed in (1, 2)]
    for result in results:
        print(result)
        cycles = result.cycles  # a pandas DataFrame, one row per engine cycle
        controlled = cycles[cycles["closed_loop"] & cycles["valid"]]
        print(controlled.groupby("ref_mm")["lift_mm"].agg(["count", "mean", "std"]).round(3), "\n")

    # a folder gives the same result back
    assert valvebench.load(results[0].path).report == results[0].report

    # seed 2 against seed 1: every shared figure, the paper's, the differences; the plots overlaid
    comparison = valvebench.compare(*results, fail_if_worse={"cycles_to_within_0p5mm": 1},
                                    out=args.out / "comparison")
    print(comparison.markdown())
    table = comparison.table  # one row per subject, metric and run
    print(table[table["metric"] == "max_ss_abs_error_mm"][["subject", "run", "value", "paper", "difference"]])
    print("plots:", ", ".join(str(path) for path in comparison.plots.values()))
    return 0 if comparison.passed else 1


if __name__ == "__main__":
    sys.exit(main())
