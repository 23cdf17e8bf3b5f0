"""A frame's 40 µs channels in compiled loops.

The plant integrates a frame in stretches that end at the next solenoid edge, cycle start or
speed change (about six a frame). Over a stretch it fills the coil currents, the crank angle
and the values that hold across it; at the end of the frame the sensors add their noise.
Written as numpy operations these were some ten array calls per stretch and a dozen per
frame, each costing more than its numbers: here each is one call. The numbers are the ones
those operations gave, bit for bit (the same arithmetic in the same order).

Pure: no I/O, no clock, no random draws (the caller passes the sensors' normals).
"""

from __future__ import annotations

import numba
import numpy as np

from services.plant_bench.coils import fill_current
from services.plant_bench.crank import fill_constant_speed


@numba.njit(cache=True)
def fill_stretch(j, n, tick, dt, coil1, coil2, crank_n0, deg_per_tick, deg0, lift_offset_m, supply_pa,
                 solenoids, out_coil1, out_coil2, out_crank, out_lift_offset, out_supply, out_solenoids):
    """Samples ``j`` … ``j + n − 1`` of a frame, at ticks ``tick`` … ``tick + n − 1``: both coils'
    currents (`fill_current` parameters ``coil1``, ``coil2``), the crank angle at constant speed
    (`fill_constant_speed` from ``crank_n0``; not written when ``deg_per_tick`` is NaN: a speed
    ramp, which the caller fills), and the lift sensor offset, supply pressure and solenoid levels
    that hold over the stretch."""
    fill_current(out_coil1[j:j + n], tick, dt, coil1)
    fill_current(out_coil2[j:j + n], tick, dt, coil2)
    if not np.isnan(deg_per_tick):
        fill_constant_speed(out_crank[j:j + n], crank_n0, deg_per_tick, deg0)
    for k in range(j, j + n):
        out_lift_offset[k] = lift_offset_m
        out_supply[k] = supply_pa
        out_solenoids[k] = solenoids


@numba.njit(cache=True)
def read_sensors(lift, lift_normals, lift_noise_m, lift_offset_m, lift_quantum_m, coil1, coil1_normals, coil2,
                 coil2_normals, current_noise_a, supply, supply_normals, supply_noise_pa):
    """A frame's true values turned into the sensors' readings, in place: the lift with its noise
    and offset, rounded to its quantum (half to even); the currents and supply pressure with their
    noise (each noise: a standard normal times its spread)."""
    for k in range(lift.shape[0]):
        lift[k] = np.rint((lift[k] + lift_normals[k] * lift_noise_m + lift_offset_m[k]) / lift_quantum_m) \
            * lift_quantum_m
        coil1[k] += coil1_normals[k] * current_noise_a
        coil2[k] += coil2_normals[k] * current_noise_a
        supply[k] += supply_normals[k] * supply_noise_pa
