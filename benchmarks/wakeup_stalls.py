"""How late does this machine wake a sleeping core, and does polling idle cores help?

One process per core sleeps to an absolute 1 ms grid under SCHED_FIFO (where
permitted) and notes every wake-up later than 1 ms. A stall seen on one core while
the other woke on time is what makes a realtime controller miss while the plant runs
on (the plant slips through stalls of its own). The same probe runs twice, in one
invocation: once with idle cores allowed to halt (the kernel's default), once holding
the PM QoS request a realtime bench holds (``/dev/cpu_dma_latency`` = 0: idle cores
poll). Compare the two halves of one run; the host's load drifts between runs.

    python benchmarks/wakeup_stalls.py --duration 120
"""

from __future__ import annotations

import argparse
import json
import logging
import multiprocessing
import os
import time

from common.service_cli import request_cpu_latency

LATE_S = 1e-3
PERIOD_NS = 1_000_000


def probe(cpu: int, duration_s: float, out) -> None:
    """Sleep to a 1 ms grid on ``cpu``; send back (start offset s, lateness s) of each late wake-up."""
    os.sched_setaffinity(0, {cpu})
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(50))
    except PermissionError:
        pass
    late = []
    t0 = time.monotonic_ns()
    due = t0
    end = t0 + int(duration_s * 1e9)
    while due < end:
        due += PERIOD_NS
        delay = (due - time.monotonic_ns()) * 1e-9
        if delay > 0:
            time.sleep(delay)
        now = time.monotonic_ns()
        if now - due > LATE_S * 1e9:
            late.append(((due - t0) * 1e-9, (now - due) * 1e-9))
            due = now  # a stall is one event, not a burst of late ticks after it
    out.send(late)


def stalls(duration_s: float, cpus: list[int]) -> dict[int, list[tuple[float, float]]]:
    """Late wake-ups per core, all cores probed at once."""
    pipes, procs = {}, []
    for cpu in cpus:
        here, there = multiprocessing.Pipe(duplex=False)
        proc = multiprocessing.Process(target=probe, args=(cpu, duration_s, there))
        proc.start()
        pipes[cpu] = here
        procs.append(proc)
    result = {cpu: pipe.recv() for cpu, pipe in pipes.items()}
    for proc in procs:
        proc.join()
    return result


def summary(late: dict[int, list[tuple[float, float]]], duration_s: float) -> dict:
    """Per core: late wake-ups, the worst, and stalls over 5 ms with no stall on any other core meanwhile."""
    out = {}
    for cpu, events in late.items():
        others = [e for c, ev in late.items() if c != cpu for e in ev]
        alone = [length for start, length in events
                 if length > 5e-3 and not any(s < start + length and start < s + ln for s, ln in others)]
        out[f"cpu{cpu}"] = {
            "late_over_1ms_per_min": round(len(events) / duration_s * 60, 1),
            "worst_ms": round(max((ln for _, ln in events), default=0.0) * 1e3, 1),
            "alone_over_5ms": len(alone),
            "alone_worst_ms": round(max(alone, default=0.0) * 1e3, 1),
        }
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--duration", type=float, default=120.0, help="Seconds for each half.")
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    cpus = sorted(os.sched_getaffinity(0))
    result = {"cpus": cpus, "duration_s_each": args.duration,
              "halting": summary(stalls(args.duration, cpus), args.duration)}
    fd = request_cpu_latency(0, logging.getLogger("wakeup_stalls"))
    if fd is None:
        result["polling"] = "not measured: /dev/cpu_dma_latency is not writable here"
    else:
        try:
            result["polling"] = summary(stalls(args.duration, cpus), args.duration)
        finally:
            os.close(fd)
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text + "\n")


if __name__ == "__main__":
    main()
