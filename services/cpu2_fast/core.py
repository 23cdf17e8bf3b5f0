"""The CPU2 service's core: the 40 µs sample loop (docs/control.md §2).

Every sample of every frame goes into a ring buffer. For the valve event under
way CPU2 watches the lift for the end of the closing window (the lift falling
through the damper height x_h after the peak, or through half the peak for
small lifts). At that sample it reads the event's delays from the coil
currents, runs the MRAS windows for ζ_o ([t2, t_p]) and ζ_c ([t6, t_h]), and
publishes the estimates to CPU1 at once (within the frame, ≤ 1 ms).

It also turns CPU1's per-event command (crank angles and lag) into solenoid
edges on the 40 µs grid and grants the plant a lockstep horizon: no edge of
its will fall before the start of the next engine cycle.

Every decision is taken from sample values and tick numbers only, never from
arrival times, so results do not depend on the frame size or the transport.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from common.messages import EventCommand, EventEstimates, Frame, Header, SolenoidSchedule
from common.params import NominalModel
from common.scenario import Scenario
from common.timebase import DEG_PER_CYCLE, TICK_NS, TICK_S, ticks_to_reach
from services.cpu2_fast import mras, windows
from services.cpu2_fast.delays import detect_delays

RING_TICKS = 1 << 14
COIL1_WINDOW_S = 8e-3
COIL2_TICKS = int(round(3.5e-3 / TICK_S))
PEAK_WINDOW_TICKS = int(round(4e-3 / TICK_S))
"""The peak lift is sought up to 4 ms after solenoid 2 (the air force is gone ~1 ms after it)."""
SOL2_HOLD_S = 4e-3
"""Solenoid 2 is released this long after it was turned on."""
MIN_LIFT_M = 0.3e-3


@dataclass(frozen=True)
class Cpu2Config:
    """CPU2 configuration: the nominal model and the start-up engine speed."""

    nominal: NominalModel
    rpm: float = 1200.0
    timeout_deg: float = 690.0
    """An event not finished by this crank angle is reported invalid."""


@dataclass(frozen=True)
class _Opening:
    """What the opening stage of an event found (sample indices from the solenoid-1 tick)."""

    cycle: int
    k_peak: int
    peak: float
    supply_pa: float
    open_s: float


@dataclass(frozen=True)
class _Plan:
    cycle: int
    t1_tick: int
    t3_tick: int
    t5_tick: int
    lag_s: float
    sol1_on_deg: float


class Cpu2Core:
    """MRAS estimation, delay detection and solenoid-edge construction."""

    sender = "cpu2"

    def __init__(self, config: Cpu2Config) -> None:
        self.config = config
        self.reset()

    def reset(self) -> None:
        """Forget every sample, plan and estimate; idempotent."""
        self._ring_reset()
        self._last_tick = -1
        self._last_cycle0 = -1
        self._gaps: list[tuple[int, int]] = []
        self.restarts = 0
        self.late_frames = 0
        """Frames that came after newer ones (a link that reordered them): dropped, counted."""
        self._behind_ticks = 0
        """Samples of the frames in a row that came from behind the newest (see `on_frame`)."""
        self._ref_tick = 0
        self._ref_crank_abs = 0.0
        self._rpm = self.config.rpm
        self._plans: dict[int, _Plan] = {}
        self._report_cycle: int | None = None
        """Next cycle to report; set from the first frame seen."""
        self._expected_on_deg = 0.0
        """Solenoid-1 angle of the last command: where the next command's first edge is
        expected, so how long CPU2 waits for it before reporting its cycle unscheduled."""
        self._opening: _Opening | None = None
        self._end_scan: tuple[_Plan, int, float] | None = None
        """(plan, next tick to scan, running maximum) of the search for the window end."""
        self.zeta_open = mras.MrasState()
        self.zeta_close = mras.MrasState()
        nominal = self.config.nominal
        self.delta1_hat_s = 3.5e-3
        self.delta2_hat_s = 1.0e-3
        self.delta1_off_hat_s = 1.8e-3
        self._x_e0 = nominal.x_e0_m
        self._seq = 0
        self.rejected_commands = 0
        self.late_commands = 0
        """Commands that came too late to apply: their first edge's tick had passed, or CPU2
        had reported their cycle unscheduled. Deadline misses."""
        self.invalid_reasons: dict[int, str] = {}
        """Why each event reported without measurements by the last ``on_frame`` was so, by cycle."""

    # -- commands from CPU1 -------------------------------------------------

    def _has_gap(self, first_tick: int, last_tick: int) -> bool:
        """True if samples between the two ticks were lost with a frame."""
        return any(a <= last_tick and b >= first_tick for a, b in self._gaps)

    def _ring_reset(self) -> None:
        self._lift = np.zeros(RING_TICKS)
        self._coil1 = np.zeros(RING_TICKS)
        self._coil2 = np.zeros(RING_TICKS)
        self._supply = np.zeros(RING_TICKS)

    @property
    def last_tick(self) -> int:
        """Tick of the newest sample seen (−1 before the first frame)."""
        return self._last_tick

    def cycle_start_tick(self, cycle: int) -> int:
        """Tick at which engine cycle ``cycle`` starts, from the latest crank sample."""
        return self._ref_tick + ticks_to_reach(self._ref_crank_abs, DEG_PER_CYCLE * cycle, self._rpm)

    def on_command(self, cmd: EventCommand) -> SolenoidSchedule:
        """Solenoid edges for ``cmd``'s cycle, crank-synchronised on the 40 µs grid.

        A command that is not physically sensible (solenoid 1 off before
        solenoid 2 on, angles outside the cycle: ``rejected_commands``), or that
        came too late to apply (CPU2 has seen its first edge's tick pass, or has
        reported its cycle unscheduled: a deadline miss, ``late_commands``), is
        refused: the schedule then has no edges (the valve stays shut) but still
        grants the horizon.
        """
        self._seq += 1
        header = Header(seq=self._seq, t_ns=max(self._last_tick + 1, 0) * TICK_NS,
                        sample_t_ns=cmd.header.sample_t_ns, sender=self.sender)
        horizon = self.cycle_start_tick(cmd.cycle + 1)

        def refused() -> SolenoidSchedule:  # no edges (the valve stays shut), the horizon still granted
            empty = np.zeros(0, dtype=np.int64)
            return SolenoidSchedule(header=header, cycle=cmd.cycle, edge_tick=empty, channel=empty.astype(np.int8),
                                    level=empty.astype(np.int8), horizon_tick=horizon)

        if not (0.0 <= cmd.sol1_on_deg < DEG_PER_CYCLE and cmd.sol1_on_deg < cmd.sol1_off_deg <= 1.5 * DEG_PER_CYCLE
                and 0.5e-3 <= cmd.lag_s <= 12e-3):
            self.rejected_commands += 1
            return refused()
        start = self.cycle_start_tick(cmd.cycle)
        t1 = start + ticks_to_reach(0.0, cmd.sol1_on_deg, self._rpm)
        if (self._report_cycle is not None and cmd.cycle < self._report_cycle) or self._last_tick >= t1:
            self.late_commands += 1
            return refused()
        self._expected_on_deg = cmd.sol1_on_deg
        t3 = t1 + int(round(cmd.lag_s / TICK_S))
        t5 = max(start + ticks_to_reach(0.0, cmd.sol1_off_deg, self._rpm), t3 + 1)
        t_release2 = t3 + int(round(SOL2_HOLD_S / TICK_S))
        self._plans[cmd.cycle] = _Plan(cmd.cycle, t1, t3, t5, (t3 - t1) * TICK_S, cmd.sol1_on_deg)
        return SolenoidSchedule(
            header=header,
            cycle=cmd.cycle,
            edge_tick=np.array([t1, t3, t5, t_release2], dtype=np.int64),
            channel=np.array([1, 2, 1, 2], dtype=np.int8),
            level=np.array([1, 1, 0, 0], dtype=np.int8),
            horizon_tick=horizon,
        )

    # -- samples from the plant ---------------------------------------------

    def restart_timeline(self) -> None:
        """Forget samples, plans and the cycle count, keep what was identified.

        For a plant that restarted (its ticks begin again at 0) or a CPU2 that
        joins a bench already running: reporting resumes at the first cycle seen.
        """
        self._ring_reset()
        self._last_tick = -1
        self._gaps.clear()
        self._plans.clear()
        self._expected_on_deg = 0.0
        self._opening = None
        self._end_scan = None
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
        windows.ring_write(self._lift, frame.tick0, frame.lift_m)
        windows.ring_write(self._coil1, frame.tick0, frame.coil1_a)
        windows.ring_write(self._coil2, frame.tick0, frame.coil2_a)
        windows.ring_write(self._supply, frame.tick0, frame.supply_pa)
        self._last_tick = frame.tick0 + n - 1
        self._rpm = frame.rpm
        self._ref_tick = frame.tick0
        self._ref_crank_abs = float(frame.crank_deg[0]) + DEG_PER_CYCLE * frame.cycle0
        out: list[EventEstimates] = []
        while True:
            est = self._scan(frame)
            if est is None:
                return out
            out.append(est)

    def _scan(self, frame: Frame) -> EventEstimates | None:
        """Report the pending cycle if its closing window ended or it timed out."""
        cycle = self._report_cycle
        if cycle is None:
            return None
        plan = self._plans.get(cycle)
        timeout_tick = self.cycle_start_tick(cycle) + ticks_to_reach(0.0, self.config.timeout_deg, self._rpm)
        if plan is not None and self._last_tick >= plan.t1_tick:
            if self._opening is None and self._last_tick >= self._opening_ready_tick(plan):
                if self._has_gap(plan.t1_tick, self._opening_ready_tick(plan)):
                    return self._finish(plan, None, "samples lost")  # measure nothing from this event
                self._opening = self._analyse_opening(plan)
                if self._opening.peak < MIN_LIFT_M:
                    # the valve never opened (e.g. its schedule was lost): say so now, not at 690°
                    return self._finish(plan, None, "the valve never opened")
            end = self._find_window_end(plan)
            if end is not None and end <= timeout_tick and self._opening is not None:
                lost = self._has_gap(plan.t1_tick, end)
                return self._finish(plan, None if lost else end, "samples lost" if lost else "")
        if self._last_tick >= timeout_tick or (plan is None and self._last_tick >= self._command_due_tick(cycle)):
            # nothing was scheduled for this cycle by the time its first edge was due: say so
            # at once, leaving CPU1 most of a cycle to command the next one (a bench joining or
            # recovering starts here)
            return self._finish(plan, None, "nothing scheduled" if plan is None else "no window end by the timeout")
        return None

    def _command_due_tick(self, cycle: int) -> int:
        """Tick by which ``cycle``'s command is due: its first edge, at the last command's angle."""
        return self.cycle_start_tick(cycle) + ticks_to_reach(0.0, self._expected_on_deg, self._rpm)

    def _find_window_end(self, plan: _Plan) -> int | None:
        """First tick after t5 where the lift falls through the closing threshold.

        Each call scans only the samples that arrived since the last one.
        """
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
        lift_m = area = open_s = close_s = supply = math.nan
        valid = plan is not None and end_tick is not None and opening is not None
        if not valid:
            self.invalid_reasons[cycle] = why_invalid or "incomplete"
        if valid:
            close_s, area = self._analyse_closing(plan, opening, end_tick)
            lift_m, open_s, supply = opening.peak, opening.open_s, opening.supply_pa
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
            rpm=self._rpm,
        )

    def _opening_ready_tick(self, plan: _Plan) -> int:
        """Last sample the opening stage needs: the peak window and both coil windows."""
        return max(plan.t3_tick + PEAK_WINDOW_TICKS, plan.t1_tick + self._coil1_ticks(plan) - 1,
                   plan.t3_tick + COIL2_TICKS - 1)

    def _coil1_ticks(self, plan: _Plan) -> int:
        return min(int(COIL1_WINDOW_S / TICK_S), plan.t5_tick - plan.t1_tick)

    def _analyse_opening(self, plan: _Plan) -> _Opening:
        """Delays from this event's coil currents and the MRAS step for ζ_o over [t2, t_p].

        Runs as soon as its samples are in, well before the closing window
        ends, so that little work is left for the moment the estimates are due.
        """
        nominal = self.config.nominal
        wn = nominal.omega_n_rad_s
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
            step = mras.window_step(self.zeta_open.zeta, wn, lift[k2:k_peak + 1] - x_e0, -x_e0, 0.0, x_ss - x_e0,
                                    pulse_s, k2 * dt - t2_rel, dt)
            self.zeta_open = mras.update(self.zeta_open, step)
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
                step = mras.window_step(self.zeta_close.zeta, wn, lift[k6:k_end + 1] - x_e0, x6 - x_e0, 0.0,
                                        0.0, 0.0, k6 * dt - t6_rel, dt)
                self.zeta_close = mras.update(self.zeta_close, step)
        close_s = windows.crossing_time(lift, nominal.damper_height_m, False, k_peak, dt)
        return close_s, windows.positive_area(lift, dt)


def cpu2_from_scenario(scenario: Scenario, nominal: NominalModel) -> Cpu2Core:
    """CPU2 configured for ``scenario``'s start-up engine speed."""
    return Cpu2Core(Cpu2Config(nominal=nominal, rpm=scenario.rpm))


def warm_up() -> None:
    """Load the compiled kernels (COM, delay detection) before the loop must keep up."""
    y = np.empty(8)
    mras.window_step(1.5, 651.0, y, 0.005, 0.0, 0.02, 0.003, 0.0, TICK_S)
    detect_delays(np.zeros(64), TICK_S)
    windows.warm_up()
