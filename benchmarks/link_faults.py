"""How the closed loop degrades with link faults: the table in docs/reliability.md.

    python benchmarks/link_faults.py [--seconds 10] [--only jitter]

One realtime bench at 5000 r/min (paper-cl-5000, 9 mm), link faults set one at
a time from the operator's side; for each: lift error of the valid closed-loop
events, share of events lost (not scheduled or not measured) and deadline misses.
"""

from __future__ import annotations

import argparse
import json
import math

import numpy as np

from valvebench.operator import (collect_events, deadline_misses, gather_status, open_operator, resolve_request,
                                 send_request)
from valvebench.zenoh_run import free_ports, start_bench

SETTINGS = [
    ("none", None, 0.0),
    ("estimates +2 ms", "link-delay:estimates", 2.0),
    ("estimates +5 ms", "link-delay:estimates", 5.0),
    ("estimates +10 ms", "link-delay:estimates", 10.0),
    ("estimates +15 ms", "link-delay:estimates", 15.0),
    ("command +5 ms", "link-delay:command", 5.0),
    ("estimates jitter 3 ms", "link-jitter:estimates", 3.0),
    ("frame jitter 1 ms", "link-jitter:frame", 1.0),
    ("estimates drop 5 %", "link-drop:estimates", 0.05),
    ("estimates drop 20 %", "link-drop:estimates", 0.20),
    ("command drop 5 %", "link_drop:command", 0.05),
    ("schedule drop 5 %", "link_drop:schedule", 0.05),
    ("frame drop 1 %", "link_drop:frame", 0.01),
]


def measure(bus, seconds: float) -> dict:
    events = collect_events(bus, seconds)
    errors = [abs(est.lift_m - cmd.ref_lift_m) * 1e3 for est, cmd in events
              if est.valid and cmd is not None and cmd.closed_loop and math.isfinite(cmd.ref_lift_m)]
    lost = sum(1 for est, _ in events if not est.valid)
    cycles = events
    e = np.array(errors) if errors else np.array([math.nan])
    return {"events": len(cycles), "lost_pct": 100.0 * lost / max(len(cycles), 1),
            "max_abs_error_mm": float(np.max(e)), "sigma3_mm": float(3 * np.std(e, ddof=1)) if len(e) > 1 else None}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--out", default=None)
    parser.add_argument("--only", default=None, help="Only the rows whose label contains this (and 'none').")
    args = parser.parse_args()
    settings = [row for row in SETTINGS if args.only is None or row[1] is None or args.only in row[0]]
    # the frames `valvebench up` runs (36° of crank: 1.2 ms at this speed)
    bench = start_bench(["--scenario", "paper-cl-5000"], "links", "realtime", None, ports=free_ports(3))
    bus = open_operator("links", bench.endpoints)
    rows = []
    try:
        measure(bus, 6.0)  # start-up and identification
        for label, quantity, value in settings:
            status0 = gather_status(bus, 1.2)
            misses0, cpu2_0 = sum(deadline_misses(status0)), status0["stats"].get("cpu2", {}).get("counters", {})
            if quantity:
                send_request(bus, *resolve_request(quantity, value, False), 0.0, False)
            row = {"fault": label, **measure(bus, args.seconds)}
            status1 = gather_status(bus, 1.2)
            misses1, cpu2_1 = sum(deadline_misses(status1)), status1["stats"].get("cpu2", {}).get("counters", {})
            row["deadline_misses"] = misses1 - misses0
            # what CPU2 made of the frames: a reordering link once made every late frame a plant restart
            for counter in ("plant_restarts", "frames_lost", "frames_late"):
                row[counter] = cpu2_1.get(counter, 0) - cpu2_0.get(counter, 0)
            if quantity:
                send_request(bus, *resolve_request(quantity, None, True), 0.0, True)
            measure(bus, 1.0)
            rows.append(row)
            print(json.dumps(row))
    finally:
        bus.close()
        bench.stop()
    print("\n| link fault | events | events lost % | deadline misses | max abs error mm | lift 3σ mm |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        s3 = "–" if r["sigma3_mm"] is None else f"{r['sigma3_mm']:.2f}"
        print(f"| {r['fault']} | {r['events']} | {r['lost_pct']:.1f} | {r['deadline_misses']} | "
              f"{r['max_abs_error_mm']:.2f} | {s3} |")
    if args.out:
        with open(args.out, "w") as fh:
            json.dump(rows, fh, indent=2)


if __name__ == "__main__":
    main()
