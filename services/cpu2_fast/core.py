"""The CPU2 service's core: the 40 µs sample loop (docs/control.md §2).

Every sample of every frame goes into a ring buffer. For the valve event under
way CPU2 watches the lift for the end of the closing window (the lift falling
through the damper height x_h after the peak, or through half the peak for
small lifts). At that sample it reads the event's delays from the coil
currents, runs the MRAS windows for ζ_o ([t2, t_p]) and ζ_c ([t6, t_h]), and
publishes the estimates to CPU1 at once (within the frame, ≤ 1 ms). What the windows'
samples say of ζ_o and ζ_c is the estimator's, a plug-in (``estimator.py``; the paper's
MRAS, ``paper.py``, by default); an estimator that fails a window is counted and ζ̂ kept.

It also turns CPU1's per-event command (crank angles relative to the cycle, and
the lag) into one event's schedule in the crank-angle domain (solenoid 1 on and
off at absolute crank angles, solenoid 2 after it in time) and grants the plant a
lockstep horizon: no edge of its before the earliest angle at which the next
event may begin (the interlock's window opens 120° before the next cycle's 0°).
It reports every event by 590° of its cycle, before that horizon, so a lockstep
plant never waits for an event that cannot end.

The ticks at which solenoid 1 actually switched on and off come from the frames'
read-back of the solenoid commands; the engine speed from the crank samples. Every
decision is taken from sample values and tick numbers only, never from arrival
times, so results do not depend on the frame size or the transport.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np

from common.messages import EventCommand, EventEstimates, Frame, Header, SolenoidSchedule
from common.params import Interlocks, NominalModel
from common.plugins import describe_exception
from common.quantities import LAG_COMMAND_MS
from common.timebase import DEG_PER_CYCLE, TICK_NS, TICK_S, ticks_to_reach
from services.cpu2_fast import delays, mras, windows
from services.cpu2_fast.delays import detect_delays
from services.cpu2_fast.estimator import (DEFAULT_ESTIMATOR, EstimatorSetup, EstimatorWindow, LoadedEstimator,
                                          ZetaEstimate, estimate_problem, load_estimator)

log = logging.getLogger("cpu2")

RING_TICKS = 1 << 14
COIL1_WINDOW_S = 8e-3
COIL2_TICKS = int(round(3.5e-3 / TICK_S))
PEAK_WINDOW_TICKS = int(round(4e-3 / TICK_S))
"""The peak lift is sought up to 4 ms after solenoid 2 (the air force is gone ~1 ms after it)."""
SOL2_HOLD_TICKS = int(round(4e-3 / TICK_S))
"""Solenoid 2 is released 4 ms after it was turned on."""
MIN_LIFT_M = 0.3e-3


REPORT_MARGIN_DEG = 10.0
"""CPU2 reports an event at the latest this far before the horizon it granted."""
SPEED_SPAN_TICKS = 25
"""The engine speed is read from the crank over this many samples (1 ms), to 0.01 r/min."""
ESTIMATOR_ERRORS_LOGGED = 5
"""An estimator's failures are logged one by one up to this many per run; all are counted."""


@dataclass(frozen=True)
class Cpu2Config:
    """CPU2 configuration: the nominal model, the start-up engine speed and the interlocks."""

    nominal: NominalModel
    rpm: float = 1200.0
    interlocks: Interlocks = field(default_factory=Interlocks)
    mras_gain: float | None = None
    """The MIT rule's gain until ζ̂ has settled (None: the estimator's own; `EstimatorSetup.mras_gain`)."""
    estimator: LoadedEstimator | None = None
    """The estimator of ζ_o and ζ_c (None: the default, the paper's)."""

    @property
    def report_by_deg(self) -> float:
        """An event not finished by this crank angle of its cycle is reported invalid: before
        the next event's earliest switch-on angle, the lockstep horizon."""
        return DEG_PER_CYCLE + self.interlocks.on_window_deg[0] - REPORT_MARGIN_DEG


@dataclass(frozen=True)
class _Opening:
    """What the opening stage of an event found (sample indices from the solenoid-1 tick)."""

    cycle: int
    k_peak: int
    peak: float
    supply_pa: float
    open_s: float


@dataclass
class _Plan:
    """One scheduled event: its angles and lag, and the ticks its solenoid 1 switched at."""

    cycle: int
    on_deg: float
    """Absolute crank angle of solenoid 1 on."""
    off_deg: float
    lag_ticks: int
    sol1_on_deg: float
    """Solenoid 1 on, relative to the cycle (as commanded)."""
    t1_tick: int | None = None
    t5_tick: int | None = None

    @property
    def t3_tick(self) -> int:
        return self.t1_tick + self.lag_ticks

    @property
    def lag_s(self) -> float:
        return self.lag_ticks * TICK_S


class Cpu2Core:
    """Windows for the estimator of ζ̂, delay detection and solenoid-edge construction."""

    sender = "cpu2"

    def __init__(self, config: Cpu2Config) -> None:
        self.config = config
        self.estimator = config.estimator if config.estimator is not None else load_estimator(DEFAULT_ESTIMATOR)
        """The estimator in use (its name, class and where it lives)."""
        self.reset()

    def reset(self) -> None:
        """Forget every sample, plan and estimate, a new instance of the estimator; idempotent.

        Raises `common.plugins.PluginError` if the estimator cannot be built."""
        setup = EstimatorSetup(nominal=self.config.nominal, mras_gain=self.config.mras_gain)
        self._estimator = self.estimator.build(setup)
        self._ring_reset()
        self._last_tick = -1
        self._last_cycle0 = -1
        self._newest_deg = -math.inf
        """Crank angle of the newest sample."""
        self._last_solenoids = 0
        self._gaps: list[tuple[int, int]] = []
        self.restarts = 0
        self.late_frames = 0
        """Frames that came after newer ones (a link that reordered them): dropped, counted."""
        self._behind_ticks = 0
        """Samples of the frames in a row that came from behind the newest (see `on_frame`)."""
        self._rpm = self.config.rpm
        self._plans: dict[int, _Plan] = {}
        self._report_cycle: int | None = None
        """Next cycle to report; set from the first frame seen."""
        self._expected_on_deg = 0.0
        """Solenoid-1 angle (relative) of the last command: where the next command's first edge
        is expected, so how long CPU2 waits for it before reporting its cycle unscheduled."""
        self._opening: _Opening | None = None
        self._end_scan: tuple[_Plan, int, float] | None = None
        """(plan, next tick to scan, running maximum) of the search for the window end."""
        self.zeta_open = ZetaEstimate(setup.zeta_start)
        self.zeta_close = ZetaEstimate(setup.zeta_start)
        """ζ̂_o and ζ̂_c in force, with their converged flags: the estimator's last good answers."""
        self.estimator_errors = 0
        """Windows the estimator failed (raised, or answered what cannot be taken)."""
        self._estimator_failed = False
        """The estimator failed a window of the event under way."""
        nominal = self.config.nominal
        self.delta1_hat_s = 3.5e-3
        self.delta2_hat_s = 1.0e-3
        self.delta1_off_hat_s = 1.8e-3
        self._x_e0 = nominal.x_e0_m
        self._seq = 0
        self.rejected_commands = 0
        self.late_commands = 0
        """Commands that came too late to apply: the crank had passed their solenoid-1 angle,
        or CPU2 had reported their cycle unscheduled. Deadline misses."""
        self.invalid_reasons: dict[int, str] = {}
        """Why each event reported without measurements by the last ``on_frame`` was so, by cycle."""

    def _has_gap(self, first_tick: int, last_tick: int) -> bool:
        """True if samples between the two ticks were lost with a frame."""
        return any(a <= last_tick and b >= first_tick for a, b in self._gaps)

    def _ring_reset(self) -> None:
        self._lift = np.zeros(RING_TICKS)
        self._coil1 = np.zeros(RING_TICKS)
        self._coil2 = np.zeros(RING_TICKS)
        self._supply = np.zeros(RING_TICKS)
        self._crank = np.zeros(RING_TICKS)

    def time_to_angle_s(self, angle_deg: float) -> float:
        """Simulated time from the newest sample until the crank reaches ``angle_deg``, at the speed
        last read (negative: passed)."""
        return (angle_deg - self._newest_deg) / (6.0 * self._rpm)

    @property
    def last_tick(self) -> int:
        """Tick of the newest sample seen (−1 before the first frame)."""
        return self._last_tick

    # -- commands from CPU1 -------------------------------------------------

    def horizon_deg(self, cycle: int) -> float:
        """The earliest absolute crank angle at which an event after ``cycle`` may begin."""
        return DEG_PER_CYCLE * (cycle + 1) + self.config.interlocks.on_window_deg[0]

    def on_command(self, cmd: EventCommand) -> SolenoidSchedule:
        """The schedule of ``cmd``'s event in the crank-angle domain.

        A command that is not physically sensible (solenoid 1 outside the interlock's
        window, off before solenoid 2 on, a lag outside what CPU2 turns into edges:
        ``rejected_commands``), or that came too late to apply (the crank has passed its
        solenoid-1 angle, or CPU2 has reported its cycle unscheduled: a deadline miss,
        ``late_commands``), is refused: the schedule is inactive (the valve stays shut)
        but still grants the horizon.
        """
        self._seq += 1
        header = Header(seq=self._seq, t_ns=max(self._last_tick + 1, 0) * TICK_NS,
                        sample_t_ns=cmd.header.sample_t_ns, sender=self.sender)
        horizon = self.horizon_deg(cmd.cycle)
        lag_ticks = int(round(cmd.lag_s / TICK_S))
        on_deg = DEG_PER_CYCLE * cmd.cycle + cmd.sol1_on_deg
        off_deg = max(DEG_PER_CYCLE * cmd.cycle + cmd.sol1_off_deg, on_deg)

        def schedule(active: bool, late: bool = False) -> SolenoidSchedule:
            return SolenoidSchedule(header=header, cycle=cmd.cycle, active=active, late=late,
                                    sol1_on_deg=max(on_deg, 0.0),
                                    lag_ticks=min(max(lag_ticks, 1), 2500), sol1_off_deg=max(off_deg, 0.0),
                                    hold_ticks=SOL2_HOLD_TICKS, horizon_deg=horizon)

        window_lo, window_hi = self.config.interlocks.on_window_deg
        if not (window_lo <= cmd.sol1_on_deg < window_hi and cmd.sol1_on_deg < cmd.sol1_off_deg
                and cmd.sol1_off_deg <= cmd.sol1_on_deg + DEG_PER_CYCLE and LAG_COMMAND_MS.contains(cmd.lag_s * 1e3)
                and on_deg >= 0.0):
            self.rejected_commands += 1
            return schedule(False)
        if (self._report_cycle is not None and cmd.cycle < self._report_cycle) or self._newest_deg >= on_deg:
            self.late_commands += 1
            return schedule(False, late=True)
        self._expected_on_deg = cmd.sol1_on_deg
        self._plans[cmd.cycle] = _Plan(cmd.cycle, on_deg, off_deg, lag_ticks, cmd.sol1_on_deg)
        return schedule(True)

    # -- samples from the plant ---------------------------------------------

    def restart_timeline(self) -> None:
        """Forget samples, plans and the cycle count, keep what was identified.

        For a plant that restarted (its ticks begin again at 0) or a CPU2 that
        joins a bench already running: reporting resumes at the first cycle seen.
        """
        self._ring_reset()
        self._last_tick = -1
        self._newest_deg = -math.inf
        self._last_solenoids = 0
        self._gaps.clear()
        self._plans.clear()
        self._expected_on_deg = 0.0
        self._opening = None
        self._end_scan = None
        self._estimator_failed = False
        self._report_cycle = None

    def on_frame(self, frame: Frame) -> list[EventEstimates]:
        """Take in a frame of samples; return the estimates of events that ended in it.

        A frame that starts at or before the newest sample is late (the link delivered
        it after newer ones: dropped, counted in ``late_frames``) unless it comes from a
        new plant run (``restarts``: the timeline starts again), which counts its ticks
        and cycles from 0: a frame of the plant's first cycle while CPU2 is two cycles or
        more past it, or frames coming from behind for a whole engine cycle (a new run
        whose first frames were lost).
        """
        self.invalid_reasons = {}
        if frame.tick0 <= self._last_tick:
            self._behind_ticks += frame.n_ticks
            behind_a_cycle = self._behind_ticks > ticks_to_reach(0.0, DEG_PER_CYCLE, self._rpm)
            if not ((frame.cycle0 == 0 and self._last_cycle0 >= 2) or behind_a_cycle):
                self.late_frames += 1
                return []
            self.restarts += 1
            self.restart_timeline()
        elif self._last_tick >= 0 and frame.tick0 > self._last_tick + 1:
            # a frame was lost: the ring holds stale samples for those ticks
            self._gaps.append((self._last_tick + 1, frame.tick0 - 1))
            del self._gaps[:-16]
        self._behind_ticks = 0
        self._last_cycle0 = frame.cycle0
        if self._report_cycle is None:
            self._report_cycle = frame.cycle0
        n = frame.n_ticks
        for ring, samples in ((self._lift, frame.lift_m), (self._coil1, frame.coil1_a), (self._coil2, frame.coil2_a),
                              (self._supply, frame.supply_pa), (self._crank, frame.crank_abs_deg)):
            windows.ring_write(ring, frame.tick0, samples)
        self._read_back(frame, self._last_tick + 1 if self._last_tick >= 0 and frame.tick0 > self._last_tick + 1
                        else None)
        self._last_tick = frame.tick0 + n - 1
        self._newest_deg = float(frame.crank_abs_deg[-1])
        out: list[EventEstimates] = []
        while True:
            est = self._scan()
            if est is None:
                return out
            out.append(est)

    def _read_back(self, frame: Frame, gap_from: int | None) -> None:
        """Date solenoid 1's switching from the frame's read-back, for the scheduled events.

        A switch seen at the first sample after lost samples (``gap_from``: the first tick
        lost) happened somewhere in them unless its angle lies between that sample and the
        one before it: then it is dated at the gap, so the event counts as one with samples
        lost.
        """
        bit1 = frame.solenoids & 1
        changes = np.flatnonzero(bit1[1:] != bit1[:-1]) + 1
        if bit1.shape[0] and bit1[0] != (self._last_solenoids & 1):
            changes = np.concatenate(([0], changes))
        crank = frame.crank_abs_deg
        step_deg = float(crank[1] - crank[0]) if len(crank) > 1 else 0.0
        for index in changes.tolist():
            if bit1[index]:  # on: the earliest scheduled event not yet begun
                waiting = [plan for plan in self._plans.values() if plan.t1_tick is None]
                plan = min(waiting, key=lambda p: p.on_deg) if waiting else None
                angle = plan.on_deg if plan else math.nan
            else:  # off: the event under way
                running = [plan for plan in self._plans.values() if plan.t1_tick is not None and plan.t5_tick is None]
                plan = min(running, key=lambda p: p.on_deg) if running else None
                angle = plan.off_deg if plan else math.nan
            if plan is None:
                continue
            tick = frame.tick0 + index
            if index == 0 and gap_from is not None and not crank[0] - step_deg < angle <= crank[0]:
                tick = gap_from  # it switched in the lost samples
            if bit1[index]:
                plan.t1_tick = tick
            else:
                plan.t5_tick = tick
        self._last_solenoids = int(frame.solenoids[-1])

    def _speed_rpm(self, tick: int) -> float:
        """Engine speed (r/min) read from the crank over the samples up to ``tick``."""
        span = min(SPEED_SPAN_TICKS, tick - max(self._last_tick - RING_TICKS + 1, 0))
        if span < 1:
            return self._rpm
        turned = self._crank[tick & (RING_TICKS - 1)] - self._crank[(tick - span) & (RING_TICKS - 1)]
        if turned <= 0.0:
            return self._rpm
        # read to 0.01 r/min, a tachometer's resolution: the float noise of the difference goes
        self._rpm = float(round(turned / (span * TICK_S) / 6.0, 2))  # numpy's rounding, as a float
        return self._rpm

    def _scan(self) -> EventEstimates | None:
        """Report the pending cycle if its closing window ended, its event did not fire, or it timed out."""
        cycle = self._report_cycle
        if cycle is None:
            return None
        plan = self._plans.get(cycle)
        timeout_deg = DEG_PER_CYCLE * cycle + self.config.report_by_deg
        if plan is not None and plan.t1_tick is None and self._newest_deg >= plan.on_deg:
            return self._finish(plan, None, "the plant did not switch solenoid 1 on (late or refused)")
        if plan is not None and plan.t1_tick is not None:
            ready = self._opening_ready_tick(plan)
            if self._opening is None and ready is not None and self._last_tick >= ready:
                if self._has_gap(plan.t1_tick, ready):
                    return self._finish(plan, None, "samples lost")  # measure nothing from this event
                self._opening = self._analyse_opening(plan)
                if self._opening.peak < MIN_LIFT_M:
                    # the valve never opened: say so now, not at the timeout
                    return self._finish(plan, None, "the valve never opened")
            end = self._find_window_end(plan)
            if end is not None and self._crank[end & (RING_TICKS - 1)] < timeout_deg and self._opening is not None:
                lost = self._has_gap(plan.t1_tick, end)
                return self._finish(plan, None if lost else end, "samples lost" if lost else "")
        due_deg = DEG_PER_CYCLE * cycle + self._expected_on_deg
        if self._newest_deg >= timeout_deg or (plan is None and self._newest_deg >= due_deg):
            # nothing was scheduled for this cycle by the time its first edge was due: say so
            # at once, leaving CPU1 most of a cycle to command the next one (a bench joining or
            # recovering starts here)
            return self._finish(plan, None, "nothing scheduled" if plan is None else "no window end by the timeout")
        return None

    def _find_window_end(self, plan: _Plan) -> int | None:
        """First tick after t5 where the lift falls through the closing threshold.

        Each call scans only the samples that arrived since the last one.
        """
        if plan.t5_tick is None:
            return None
        scan = self._end_scan
        if scan is None or scan[0] is not plan:
            scan = (plan, plan.t1_tick, -math.inf)
        _, first, running = scan
        if self._last_tick < first:
            return None
        end, running = windows.scan_window_end(self._lift, first, self._last_tick, plan.t5_tick, running,
                                               self.config.nominal.damper_height_m, MIN_LIFT_M)
        self._end_scan = (plan, self._last_tick + 1, running)
        return int(end) if end >= 0 else None

    def _finish(self, plan: _Plan | None, end_tick: int | None, why_invalid: str = "") -> EventEstimates:
        """Analyse the event (if it completed) and build its estimates message.

        ``why_invalid`` says why an event without measurements is reported so
        (kept in ``invalid_reasons`` for the shell's log; not on the wire).
        """
        cycle = self._report_cycle
        self._report_cycle += 1
        self._plans.pop(cycle, None)
        opening, self._opening = self._opening, None
        self._end_scan = None
        lift_m = area = open_s = close_s = supply = open_deg = close_deg = math.nan
        valid = plan is not None and end_tick is not None and opening is not None
        if not valid:
            self.invalid_reasons[cycle] = why_invalid or "incomplete"
        if valid:
            close_s, area = self._analyse_closing(plan, opening, end_tick)
            lift_m, open_s, supply = opening.peak, opening.open_s, opening.supply_pa
            open_deg, close_deg = (self._crank_at(plan, t_s) for t_s in (open_s, close_s))
        estimator_failed, self._estimator_failed = self._estimator_failed, False  # either window, closing's too
        self._seq += 1
        sample_tick = end_tick if end_tick is not None else self._last_tick
        return EventEstimates(
            header=Header(seq=self._seq, t_ns=(self._last_tick + 1) * TICK_NS, sample_t_ns=sample_tick * TICK_NS,
                          sender=self.sender),
            cycle=cycle,
            valid=valid,
            lift_m=lift_m,
            area_m_s=area,
            open_s=open_s,
            close_s=close_s,
            open_deg=open_deg,
            close_deg=close_deg,
            zeta_open_hat=self.zeta_open.zeta,
            zeta_close_hat=self.zeta_close.zeta,
            zeta_open_converged=self.zeta_open.converged,
            zeta_close_converged=self.zeta_close.converged,
            delta1_hat_s=self.delta1_hat_s,
            delta2_hat_s=self.delta2_hat_s,
            delta1_off_hat_s=self.delta1_off_hat_s,
            lag_s=plan.lag_s if plan is not None else math.nan,
            sol1_on_deg=plan.sol1_on_deg if plan is not None else math.nan,
            supply_pa=supply,
            rpm=self._speed_rpm(sample_tick) if sample_tick >= 0 else self._rpm,
            estimator_error=estimator_failed,
        )

    def _crank_at(self, plan: _Plan, t_s: float) -> float:
        """Crank angle, relative to the event's cycle, ``t_s`` after solenoid 1 switched on:
        read from the crank samples around it, as an engine controller reads an event's angle."""
        if not math.isfinite(t_s):
            return math.nan
        position = t_s / TICK_S
        sample = int(math.floor(position))
        mask = RING_TICKS - 1
        before = self._crank[(plan.t1_tick + sample) & mask]
        after = self._crank[(plan.t1_tick + sample + 1) & mask]
        return float(before + (position - sample) * (after - before) - DEG_PER_CYCLE * plan.cycle)

    def _opening_ready_tick(self, plan: _Plan) -> int | None:
        """Last sample the opening stage needs: the peak window and both coil windows
        (None while solenoid 1's coil window is not known yet)."""
        coil1_ticks = self._coil1_ticks(plan)
        if coil1_ticks is None:
            return None
        return max(plan.t3_tick + PEAK_WINDOW_TICKS, plan.t1_tick + coil1_ticks - 1, plan.t3_tick + COIL2_TICKS - 1)

    def _coil1_ticks(self, plan: _Plan) -> int | None:
        """Samples of solenoid 1's current the delays are read from: 8 ms, or until it switched off.

        Once 8 ms of samples are in, a switch-off inside them has been read back, so the
        answer does not depend on how the samples arrived.
        """
        full = int(COIL1_WINDOW_S / TICK_S)
        if plan.t5_tick is not None:
            return min(full, plan.t5_tick - plan.t1_tick)
        return full if self._last_tick >= plan.t1_tick + full - 1 else None

    def _analyse_opening(self, plan: _Plan) -> _Opening:
        """Delays from this event's coil currents and the MRAS step for ζ_o over [t2, t_p].

        Runs as soon as its samples are in, well before the closing window
        ends, so that little work is left for the moment the estimates are due.
        """
        nominal = self.config.nominal
        x_e0 = self._x_e0
        dt = TICK_S
        t1 = plan.t1_tick
        lift = windows.ring_window(self._lift, t1, plan.t3_tick + PEAK_WINDOW_TICKS)
        k_peak = int(np.argmax(lift))
        peak = float(lift[k_peak])
        _, d1 = detect_delays(windows.ring_window(self._coil1, t1, t1 + self._coil1_ticks(plan) - 1), dt)
        _, d2 = detect_delays(windows.ring_window(self._coil2, plan.t3_tick, plan.t3_tick + COIL2_TICKS - 1), dt)
        if math.isfinite(d1):
            self.delta1_hat_s = d1
        if math.isfinite(d2):
            self.delta2_hat_s = d2
        t2_rel = self.delta1_hat_s
        k2 = int(math.ceil(t2_rel / dt))
        supply = float(np.mean(windows.ring_window(self._supply, t1 + k2, t1 + max(k_peak, k2))))
        x_ss = (nominal.piston_area_m2 * supply + nominal.cap_area_m2 * nominal.oil_pressure_pa
                - nominal.spring_preload_n) / nominal.spring_rate_n_m
        pulse_s = plan.lag_s + self.delta2_hat_s - self.delta1_hat_s
        if k_peak > k2 + 2 and peak >= MIN_LIFT_M:
            window = EstimatorWindow(plan.cycle, self.zeta_open.zeta, lift[k2:k_peak + 1] - x_e0, -x_e0, 0.0,
                                     x_ss - x_e0, pulse_s, k2 * dt - t2_rel, dt)
            self.zeta_open = self._identify("opening", window, self.zeta_open)
        open_s = windows.crossing_time(lift, nominal.open_threshold_m, True, 0, dt)
        return _Opening(plan.cycle, k_peak, peak, supply, open_s)

    def _analyse_closing(self, plan: _Plan, opening: _Opening, end_tick: int) -> tuple[float, float]:
        """δ̂1,off from the latch release, the MRAS step for ζ_c over [t6, t_h]; (close_s, area)."""
        nominal = self.config.nominal
        wn = nominal.omega_n_rad_s
        x_e0 = self._x_e0
        dt = TICK_S
        t1 = plan.t1_tick
        lift = windows.ring_window(self._lift, t1, end_tick)
        k_peak = opening.k_peak
        k5 = plan.t5_tick - t1
        t6_rel = windows.release_time(lift, max(k5, k_peak), wn * wn * (opening.peak - x_e0), dt)
        k_end = lift.shape[0] - 1
        if math.isfinite(t6_rel):
            self.delta1_off_hat_s = t6_rel - k5 * dt
            k6 = int(math.ceil(t6_rel / dt))
            if k_end > k6 + 2:
                x6 = windows.interpolate(lift, t6_rel / dt)
                window = EstimatorWindow(plan.cycle, self.zeta_close.zeta, lift[k6:k_end + 1] - x_e0, x6 - x_e0,
                                         0.0, 0.0, 0.0, k6 * dt - t6_rel, dt)
                self.zeta_close = self._identify("closing", window, self.zeta_close)
        close_s = windows.crossing_time(lift, nominal.damper_height_m, False, k_peak, dt)
        return close_s, windows.positive_area(lift, dt)

    def _identify(self, method: str, window: EstimatorWindow, before: ZetaEstimate) -> ZetaEstimate:
        """The estimator's answer for ``window``; ``before`` again, the failure counted, if it raises
        or answers what cannot be taken (`estimate_problem`)."""
        try:
            out = getattr(self._estimator, method)(window)
        except Exception as exc:  # noqa: BLE001 - a plug-in's failure costs its window, not the bench
            return self._estimator_error(window.cycle, before, f"{method}() raised {describe_exception(exc)}")
        problem = estimate_problem(out)
        if problem is not None:
            return self._estimator_error(window.cycle, before, f"{method}() {problem}")
        if type(out.zeta) is float and type(out.converged) is bool:
            return out
        return ZetaEstimate(float(out.zeta), bool(out.converged))  # a numpy number, as the wire takes it

    def _estimator_error(self, cycle: int, before: ZetaEstimate, why: str) -> ZetaEstimate:
        self.estimator_errors += 1
        self._estimator_failed = True
        if self.estimator_errors <= ESTIMATOR_ERRORS_LOGGED:
            more = ("; further failures are counted, not logged" if self.estimator_errors == ESTIMATOR_ERRORS_LOGGED
                    else "")
            log.warning("estimator %r failed for the event of cycle %d: %s; ζ̂ kept as it was%s",
                        self.estimator.name, cycle, why, more)
        return before


def warm_up() -> None:
    """Load the compiled kernels (COM, delay detection) before the loop must keep up."""
    y = np.empty(8)
    mras.window_step(1.5, 651.0, y, 0.005, 0.0, 0.02, 0.003, 0.0, TICK_S)
    delays.warm_up()
    windows.warm_up()
