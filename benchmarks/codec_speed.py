"""Encode and decode time of the wire codec on frames, estimates and commands.

    python benchmarks/codec_speed.py [--repeat N]

Prints microseconds per message (the fastest of five rounds). Run it from another checkout
to compare two versions of ``common/codec.py`` on the same machine, in the same minute.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from common.codec import decode, encode
from common.messages import EventCommand, EventEstimates, Frame, Header


def frame(n: int) -> Frame:
    rng = np.random.default_rng(1)
    return Frame(header=Header(seq=1, t_ns=40_000, sample_t_ns=0, sender="plant"), tick0=0, rpm=1200.0, cycle0=0,
                 lift_m=rng.random(n) * 1e-2, coil1_a=rng.random(n), coil2_a=rng.random(n),
                 supply_pa=5e5 + rng.random(n), crank_abs_deg=np.arange(n) * 0.288,
                 solenoids=np.zeros(n, dtype=np.uint8))


def estimates() -> EventEstimates:
    return EventEstimates(header=Header(seq=1, sender="cpu2"), cycle=7, valid=True, lift_m=9e-3, area_m_s=1e-4,
                          open_s=3.8e-3, close_s=30e-3, zeta_open_hat=1.1, zeta_close_hat=1.3,
                          zeta_open_converged=True, zeta_close_converged=True, delta1_hat_s=3.5e-3,
                          delta2_hat_s=1e-3, delta1_off_hat_s=1.8e-3, lag_s=5e-3, sol1_on_deg=10.0,
                          supply_pa=5.5e5, rpm=1200.0)


def command() -> EventCommand:
    return EventCommand(header=Header(seq=1, sender="cpu1"), cycle=8, sol1_on_deg=10.0, lag_s=5e-3,
                        sol1_off_deg=190.0, closed_loop=True, ref_lift_m=9e-3, lift_error_m=0.0, lag_ff_s=5e-3,
                        lag_p_s=0.0, lag_i_s=0.0)


def per_call_us(work, repeat: int) -> float:
    rounds = []
    for _ in range(5):
        start = time.perf_counter()
        for _ in range(repeat):
            work()
        rounds.append((time.perf_counter() - start) / repeat * 1e6)
    return min(rounds)  # the least disturbed round: this machine is shared


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=2000)
    repeat = parser.parse_args().repeat
    for label, msg in (("frame, 25 samples", frame(25)), ("frame, 2500 samples", frame(2500)),
                       ("estimates", estimates()), ("command", command())):
        data = encode(msg)
        kind = type(msg)
        print(f"{label:22s} encode {per_call_us(lambda: encode(msg), repeat):7.1f} µs   "
              f"decode {per_call_us(lambda: decode(data, kind), repeat):7.1f} µs   {len(data)} bytes")


if __name__ == "__main__":
    main()
