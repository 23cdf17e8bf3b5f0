"""Run every built-in paper scenario in process and print the run's figures beside the paper's.

    python benchmarks/paper_tables.py [--out runs/paper]

The Markdown it prints is what README.md quotes.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

SCENARIOS = ["paper-steps-1200", "paper-steps-5000", "paper-ol-1200", "paper-ol-5000", "paper-ol-3mm",
             "paper-cl-1200", "paper-cl-5000", "warmup", "oil-ramp", "oil-ramp-open"]


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--out", default="runs/paper")
    args = parser.parse_args()
    reports = {}
    for name in SCENARIOS:
        out = Path(args.out) / name
        code = subprocess.run([sys.executable, "-m", "valvebench.cli", "run", name, "--out", str(out),
                               "--no-progress", "--no-rrd"], capture_output=True, text=True).returncode
        reports[name] = (code, json.loads((out / "report.json").read_text()))
    print("| scenario | passed | sim s | wall s | RTF |")
    print("|---|---|---|---|---|")
    for name, (code, r) in reports.items():
        print(f"| {name} | {'yes' if code == 0 else 'NO'} | {r['sim_s']:.0f} | {r['wall_s']:.2f} | {r['rtf']:.0f} |")
    for name in ("paper-steps-1200", "paper-steps-5000"):
        r = reports[name][1]
        print(f"\n{name}:\n\n| ref mm | cycles to ±0.5 mm | max ss error mm | mean mm | 3σ mm | area 3σ % |")
        print("|---|---|---|---|---|---|")
        for lv in r["levels"]:
            print(f"| {lv['ref_mm']:.1f} | {lv['cycles_to_within_0p5mm']} | {lv['max_ss_abs_error_mm']:.3f} | "
                  f"{lv['mean_mm']:.3f} | {lv['sigma3_mm']:.3f} | {lv['area_sigma3_pct']:.2f} |")
        print(f"\nζ̂_o → {r['zeta_o_final']:.3f} (90 % in {r['zeta_o_cycles_to_90pct']} cycles), "
              f"ζ̂_c → {r['zeta_c_final']:.3f} (90 % in {r['zeta_c_cycles_to_90pct']} cycles)")
    for name in ("paper-ol-1200", "paper-ol-5000", "paper-ol-3mm", "paper-cl-1200", "paper-cl-5000"):
        r = reports[name][1]
        groups = r["groups"]
        means = ", ".join(f"{g['mean_mm']:.2f}" for g in groups)
        s3 = ", ".join(f"{g['sigma3_mm']:.2f}" for g in groups)
        a3 = ", ".join(f"{g['area_sigma3_pct']:.1f}" for g in groups)
        print(f"\n{name}: mean mm [{means}]; 3σ mm [{s3}]; area 3σ % [{a3}]")
    for name in ("warmup", "oil-ramp"):
        w = reports[name][1]
        print(f"\n{name}: " + "; ".join(f"{lv['ref_mm']} mm max ss error {lv['max_ss_abs_error_mm']:.3f}"
                                        for lv in w["levels"]))
    print(f"\noil-ramp-open: mean lift over the hot end {reports['oil-ramp-open'][1]['groups'][0]['mean_mm']:.2f} mm")


if __name__ == "__main__":
    main()
