"""The plant service's core: actuator physics, coils, sensors, crank and variation.

A pure object with no I/O and no clock: ``step(n_ticks)`` advances simulated
time by whole 40 µs ticks and returns the sensor frame and the ground truth of
events that ended. Solenoid edges arrive as ``SolenoidSchedule`` messages and
are applied at the start of the tick they name, like output-compare timers.

Slow inputs (oil temperature, supply pressure, engine speed, injected faults)
are sampled at the start of each engine cycle, so results do not depend on
the frame size.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass, field, replace
from functools import lru_cache

import numpy as np

from common.messages import Frame, GroundTruth, Header, Injection, SolenoidSchedule
from common.params import ActuatorParams, Interlocks
from common.quantities import PLANT_QUANTITIES, Quantity
from common.quantities import QUANTITIES as ALL_QUANTITIES
from common.timebase import DEG_PER_CYCLE, TICK_NS, TICK_S, cycle_period_s, deg_per_tick
from services.plant_bench import physics
from services.plant_bench.channels import fill_stretch, read_sensors
from services.plant_bench.coils import NO_CURRENT, CoilActivation
from services.plant_bench.crank import Segment
from services.plant_bench.oil import at_temperature
from services.plant_bench.variation import VariationModel, short_lag_sigma_s

LIFT_QUANTUM_M = 15e-6
LIFT_NOISE_M = 3e-6
CURRENT_NOISE_A = 0.004
SUPPLY_NOISE_PA = 1000.0
_NOISE_CHANNELS = 4
"""Sensor generators whose draws `draw_ahead` may make early: lift, coil 1, coil 2, supply."""
NOISE_BLOCK_TICKS = 2500
"""Normals a sensor generator draws at the least when it draws (a 100 ms frame's): the same numbers in
the same order whatever the block, so results do not change."""


@dataclass(frozen=True)
class PlantConfig:
    """Configuration of the plant core; SI units."""

    rpm: float = 1200.0
    oil_temp_c: float = 40.0
    seed: int = 1
    noise: bool = True
    actuator: ActuatorParams = field(default_factory=ActuatorParams)
    substeps: int = 2
    """RK4 sub-steps per 40 µs tick (split further at events); 2 agrees with a
    1 µs reference to under 1 µm of lift (tests/test_physics.py)."""
    reference_kernel: bool = False
    """Integrate with the interpreted fine-step oracle (``physics.advance_reference``)
    instead of the compiled kernel: for tests and the speed baseline only."""
    interlocks: Interlocks = field(default_factory=Interlocks)
    """Solenoid 1's switch-on window and longest on time, enforced here."""


QUANTITIES: dict[str, Quantity] = {name: ALL_QUANTITIES[name] for name in PLANT_QUANTITIES}
"""Quantities the plant accepts as injections (by wire name; values in SI)."""


@dataclass
class _Ramp:
    start_s: float
    start_value: float
    end_value: float
    duration_s: float

    def value(self, t_s: float) -> float:
        if self.duration_s <= 0.0 or t_s >= self.start_s + self.duration_s:
            return self.end_value
        frac = max(t_s - self.start_s, 0.0) / self.duration_s
        return self.start_value + frac * (self.end_value - self.start_value)


@dataclass(frozen=True)
class _Start:
    """A scheduled event waiting for its solenoid-1 angle."""

    on_deg: float
    cycle: int
    lag_ticks: int
    off_deg: float
    hold_ticks: int


def _tick_at_or_after(t_s: float) -> int:
    """The first tick at or after simulated time ``t_s``."""
    return int(math.ceil(t_s / TICK_S - 1e-9))


@dataclass
class _Event:
    """The valve event under way (from one solenoid-1 on to the next)."""

    cycle: int
    t1_tick: int
    params: ActuatorParams
    delta1_s: float
    delta2_s: float
    delta1_off_s: float
    supply_pa: float
    friction_n: float
    short_lag_normal: float
    record: np.ndarray
    oil_temp_c: float
    rpm: float
    published: bool = False


class PlantCore:
    """EPVA plant: physics, sensors, crank, variation, interlocks."""

    sender = "plant"

    def __init__(self, config: PlantConfig) -> None:
        self.config = config
        self._advance = physics.advance_reference if config.reference_kernel else physics.advance
        self.reset()

    def reset(self) -> None:
        """Back to a seated valve at tick 0, cycle 0, crank 0; idempotent."""
        cfg = self.config
        self.tick = 0
        self.cycle = 0
        self._segment = Segment(0, 0.0, cfg.rpm)
        self._speed_target = cfg.rpm
        """The speed a ramp of the segment ends at (its end re-anchors there exactly)."""
        self._last_angle = -math.inf
        """Crank angle of the last tick simulated: an edge at or before it has passed."""
        self.state = physics.new_state()
        self.events = physics.new_events()
        self._edges: list[tuple[int, int, int, int]] = []
        """Time-based edges: (tick, order, channel, level) of solenoid 2."""
        self._edge_order = 0
        self._starts: list[_Start] = []
        """Scheduled events whose solenoid 1 has not switched on yet, in crank order."""
        self._off: tuple[float, int] | None = None
        """(angle, earliest tick) at which solenoid 1 of the event under way switches off."""
        self._last_off_deg = -math.inf
        """Solenoid-1 off angle of the last event scheduled: the next may not switch on before it."""
        self._sol = {1: 0, 2: 0}
        self._coil: dict[int, CoilActivation | None] = {1: None, 2: None}
        self._forced_off_tick: int | None = None
        self._event: _Event | None = None
        self._event_cycle = 0
        self._variation = VariationModel(cfg.seed, cfg.noise)
        seeds = np.random.SeedSequence([cfg.seed, 2]).spawn(5)
        self._sensor_rng = [np.random.Generator(np.random.PCG64(s)) for s in seeds]
        """Lift noise, coil 1 and 2 noise, supply noise, lift-sample dropout (the first four
        are what spawn(4) gave before the fifth was added: earlier runs are unchanged)."""
        self._ahead = [np.empty(0) for _ in range(_NOISE_CHANNELS)]
        """Standard normals the first four sensor generators drew ahead (`draw_ahead`), next in line."""
        self._cycle_tick_memo: tuple[tuple[Segment, int] | None, int | None] = (None, None)
        """(segment, cycle) and the tick the next cycle starts at (`_next_cycle_tick`)."""
        self._seq = {"frame": 0, "truth": 0}
        self.values = self._defaults()
        self._ramps: dict[str, _Ramp] = {}
        self._pending: list[tuple[float | None, int | None, Injection, bool]] = []
        """Injections waiting for their time: (at_s, at_cycle, message, from the scenario's script)."""
        self._script: dict[str, _Ramp] = {}
        """What the scenario's script has each quantity doing since its last change, applied or not."""
        self._live: set[str] = set()
        """Quantities a live injection holds until it is cleared: the script's changes to them wait."""
        self._cycle_values = dict(self.values)
        self._started = False
        self._idle_prm = physics.param_vector(at_temperature(cfg.actuator, cfg.oil_temp_c).params)
        self._idle_record = physics.new_record()
        self._event_prm = self._idle_prm
        self.interlock_trips = 0
        self.watchdog_trips = 0
        self.late_edges = 0

    # -- inputs -------------------------------------------------------------

    def apply_schedule(self, msg: SolenoidSchedule) -> None:
        """Queue the event ``msg`` schedules: solenoid 1 on and off at its crank angles.

        A schedule whose solenoid-1 angle the crank has already passed arrived too late:
        it is a deadline miss, counted in ``late_edges`` and dropped whole, so the valve
        stays shut for that event rather than firing shifted (as an output compare set
        after its angle never fires). One outside the interlock's switch-on window, or
        that would switch on before the previous event switched off, is refused whole
        (``interlock_trips``).
        """
        if not msg.active:
            return
        if msg.sol1_on_deg <= self._last_angle:
            self.late_edges += 1
            return
        lo, hi = self.config.interlocks.on_window_deg
        relative_deg = msg.sol1_on_deg - DEG_PER_CYCLE * msg.cycle
        if not lo <= relative_deg < hi or msg.sol1_on_deg <= self._last_off_deg or msg.sol1_off_deg <= msg.sol1_on_deg:
            self.interlock_trips += 1  # refused whole: the valve stays shut
            return
        self._last_off_deg = msg.sol1_off_deg
        self._starts.append(_Start(msg.sol1_on_deg, msg.cycle, msg.lag_ticks, msg.sol1_off_deg, msg.hold_ticks))
        self._starts.sort(key=lambda start: start.on_deg)

    def ticks_before(self, angle_deg: float, limit: int) -> int:
        """Ticks the plant may simulate, at most ``limit``, before its crank reaches ``angle_deg``.

        A lockstep horizon: 0 when the next tick is at or past the angle. Within the present
        speed segment: at its end, or at a speed change, the count stops short and the next
        call goes on from there.
        """
        self._speed_now()
        ends = [tick for tick in (self._segment.first_tick_at_or_past(angle_deg), self._segment.end_tick,
                                  self._next_speed_change_tick()) if tick is not None]
        stop = min(ends) if ends else self.tick + limit
        return max(min(stop - self.tick, limit), 0)

    def apply_injection(self, msg: Injection, at_cycle: int | None = None, at_s: float | None = None,
                        scripted: bool = False) -> str:
        """Set, ramp or clear a plant quantity; returns a one-line acknowledgement.

        Raises ``ValueError`` for an unknown quantity or a value out of bounds
        (nothing changes then). The change takes effect at the next cycle start
        at or after ``at_cycle``/``at_s`` (default: the next cycle start). A live
        injection (not ``scripted``, from the scenario) holds its quantity until it
        is cleared: the script's changes to it wait. Cleared, the quantity goes at
        once to the script's value of the moment, and on along the script's ramp if
        one is under way.
        """
        quantity = QUANTITIES.get(msg.quantity)
        if quantity is None:
            raise ValueError(f"unknown quantity {msg.quantity!r}; known: {', '.join(QUANTITIES)}")
        if not msg.clear:
            quantity.check_si(msg.value)
        if not (msg.ramp_s >= 0.0 and math.isfinite(msg.ramp_s)):
            raise ValueError(f"ramp_s = {msg.ramp_s} must be finite and >= 0")
        self._pending.append((at_s, at_cycle, msg, scripted))
        what = ("clear" if msg.clear else quantity.shown(msg.value)
                + (f" over {msg.ramp_s:g} s" if msg.ramp_s > 0 else ""))
        return f"{msg.quantity} -> {what} from the next cycle start after t={self.tick * TICK_S:.3f} s"

    def time_to_angle_s(self, angle_deg: float) -> float:
        """Simulated time until the crank reaches ``angle_deg`` at the present speed (negative: passed)."""
        return (angle_deg - self._last_angle_now()) / (6.0 * self.rpm)

    @property
    def rpm(self) -> float:
        """Engine speed (r/min) at the next tick."""
        return self._segment.rpm_at(self.tick)

    def watchdog_off(self) -> bool:
        """Solenoids off now and pending edges dropped (the controllers went quiet).

        Returns True if that changed anything (a solenoid was on or an edge pending).
        """
        changed = bool(self._edges) or bool(self._starts) or any(self._sol.values())
        self._edges.clear()
        self._starts.clear()
        for channel in (1, 2):
            self._set_solenoid(channel, 0)
        if changed:
            self.watchdog_trips += 1
        return changed

    def active_injections(self) -> dict[str, dict[str, float | str]]:
        """Quantities now away from the configuration, ramping or waiting to apply."""
        defaults = self._defaults()
        out: dict[str, dict[str, float | str]] = {}
        for name, value in self.values.items():
            if value != defaults[name]:
                out[name] = {"value": value, "state": "applied"}
        for name, ramp in self._ramps.items():
            out[name] = {"value": self.values[name], "target": ramp.end_value, "state": "ramping"}
        rpm = self.rpm
        if self._segment.rpm_per_s != 0.0:
            out["rpm"] = {"value": rpm, "target": self._speed_target, "state": "ramping"}
        elif rpm != self.config.rpm:
            out["rpm"] = {"value": rpm, "state": "applied"}
        for name in self._live:
            now = {"value": rpm} if name == "rpm" else {"value": self.values[name]}
            out.setdefault(name, now)["held"] = "live, the scenario waits until --clear"
        for _, _, msg, scripted in self._pending:
            if not scripted:  # the scenario's later changes are its script, not injections in force
                out[msg.quantity] = {"target": msg.value, "state": "clear pending" if msg.clear else "pending"}
        return out

    # -- stepping -----------------------------------------------------------

    def draw_ahead(self, n_ticks: int) -> None:
        """Draw the sensor noise of the next ``n_ticks`` ticks now, while there is time (a
        shell calls this while it waits for its next frame). The draws are the ones `step`
        would make: results do not change, only when the work is done."""
        for channel in range(_NOISE_CHANNELS):
            self._top_up(channel, n_ticks)

    def _top_up(self, channel: int, n: int) -> None:
        """At least ``n`` standard normals of sensor generator ``channel`` drawn ahead, in blocks of at
        least `NOISE_BLOCK_TICKS` (a call per 1 ms frame cost more than its 25 numbers)."""
        ahead = self._ahead[channel]
        if ahead.shape[0] < n:
            more = self._sensor_rng[channel].standard_normal(max(n - ahead.shape[0], NOISE_BLOCK_TICKS))
            self._ahead[channel] = np.concatenate((ahead, more)) if ahead.shape[0] else more

    def step(self, n_ticks: int) -> tuple[Frame, list[GroundTruth]]:
        """Advance ``n_ticks`` ticks; return the sensor frame and finished events' truth."""
        n = int(n_ticks)
        tick0 = self.tick
        truths: list[GroundTruth] = []
        self._apply_due(truths)
        out = {name: np.empty(n) for name in ("lift", "coil1", "coil2", "supply", "crank")}
        solenoids = np.empty(n, dtype=np.uint8)
        lift_offset_m = np.empty(n)
        dropouts: list[tuple[slice, float]] = []
        cycle0 = self.cycle
        rpm0 = self.rpm
        j = 0
        while j < n:
            self._apply_due(truths)
            # run until the next edge, interlock, cycle start, speed change or the frame end
            stop = min(tick for tick in (tick0 + n, self._next_cycle_tick(), self._segment.end_tick,
                                         self._next_speed_change_tick(), self._forced_off_tick,
                                         self._edges[0][0] if self._edges else None, self._next_angle_edge_tick())
                       if tick is not None)
            count = max(stop - self.tick, 1)
            part = slice(j, j + count)
            self._advance(self.state, self._event_params(), self.events, self._record(), self.tick,
                          count, TICK_S, self.config.substeps, out["lift"][part])
            # what the sensors add is drawn for the whole frame below; here what holds in this part
            v = self._cycle_values
            if v["lift_sensor_dropout"] > 0.0:
                dropouts.append((part, v["lift_sensor_dropout"]))
            segment = self._segment
            constant_speed = segment.rpm_per_s == 0.0
            fill_stretch(j, count, self.tick, TICK_S, self._coil_params(1), self._coil_params(2),
                         self.tick - segment.tick0, deg_per_tick(segment.rpm0) if constant_speed else math.nan,
                         segment.deg0, v["lift_sensor_offset_m"],
                         self._event.supply_pa if self._event is not None else v["supply_pressure_pa"],
                         self._sol[1] | (self._sol[2] << 1),
                         out["coil1"], out["coil2"], out["crank"], lift_offset_m, out["supply"], solenoids)
            if not constant_speed:
                segment.angles_into(self.tick, out["crank"][part])
            self._last_angle = float(out["crank"][j + count - 1])
            self.tick += count
            j += count
            self._finish_event_if_seated(truths)
        self._sense(out, lift_offset_m, dropouts)
        self._speed_now()  # so that `ticks_before` sees the segment the next tick is in
        frame = Frame(
            header=self._header("frame", tick0),
            tick0=tick0,
            rpm=rpm0,
            cycle0=cycle0,
            lift_m=out["lift"],
            coil1_a=out["coil1"],
            coil2_a=out["coil2"],
            supply_pa=out["supply"],
            crank_abs_deg=out["crank"],
            solenoids=solenoids,
        )
        return frame, truths

    # -- internals ----------------------------------------------------------

    def _header(self, stream: str, tick0: int) -> Header:
        """Header with its own sequence per stream, so gaps in frames mean lost frames."""
        self._seq[stream] += 1
        return Header(seq=self._seq[stream], t_ns=self.tick * TICK_NS, sample_t_ns=tick0 * TICK_NS, sender=self.sender)

    def _coil_params(self, channel: int) -> np.ndarray:
        """The kernel parameters of coil ``channel``'s present activation (`NO_CURRENT`: none yet)."""
        act = self._coil[channel]
        return NO_CURRENT if act is None else act.kernel_params

    def _next_cycle_tick(self) -> int | None:
        """Where the next cycle starts, if within the present speed segment."""
        key = (self._segment, self.cycle)
        if self._cycle_tick_memo[0] != key:  # the segment and the cycle stay for several stretches
            self._cycle_tick_memo = (key, self._segment.first_tick_at_or_past(DEG_PER_CYCLE * (self.cycle + 1)))
        return self._cycle_tick_memo[1]

    def _next_angle_edge_tick(self) -> int | None:
        """Where the next solenoid-1 edge at a crank angle fires, if within the present segment."""
        ticks = []
        if self._starts:
            ticks.append(self._segment.first_tick_at_or_past(self._starts[0].on_deg))
        if self._off is not None:
            tick = self._segment.first_tick_at_or_past(self._off[0])
            ticks.append(None if tick is None else max(tick, self._off[1]))
        ticks = [tick for tick in ticks if tick is not None]
        return min(ticks) if ticks else None

    def _next_speed_change_tick(self) -> int | None:
        """The tick of the next engine-speed change that is timed in seconds (``at_s``)."""
        ticks = [_tick_at_or_after(at_s) for at_s, at_cycle, msg, _ in self._pending
                 if msg.quantity == "rpm" and at_s is not None and at_cycle is None]
        return max(min(ticks), self.tick) if ticks else None

    def _speed_now(self) -> None:
        """The speed segment of the current tick: a ramp that ends here, a timed change due here."""
        segment = self._segment
        if segment.end_tick is not None and self.tick >= segment.end_tick:
            self._segment = segment.at(self.tick, rpm=self._speed_target, rpm_per_s=0.0, end_tick=None)
        due = self._next_speed_change_tick()
        if due is not None and self.tick >= due:
            self._apply_pending(lambda at_s, at_cycle, msg: msg.quantity == "rpm" and at_cycle is None
                                and at_s is not None and _tick_at_or_after(at_s) <= self.tick)

    def _apply_due(self, truths: list[GroundTruth]) -> None:
        """Speed changes, cycle start, interlock and edges due at the current tick."""
        self._speed_now()
        start = self._next_cycle_tick()
        if start is not None and self.tick >= start and self.tick > 0:
            self._start_cycle()
        elif not self._started:
            self._started = True
            self._start_cycle(first=True)
        if self._forced_off_tick is not None and self.tick >= self._forced_off_tick:
            self._forced_off_tick = None
            if self._sol[1]:
                self.interlock_trips += 1
                self._set_solenoid(1, 0)
        if self._off is not None and self.tick >= self._off[1] and self._last_angle_now() >= self._off[0]:
            self._off = None
            self._set_solenoid(1, 0)
        if self._starts and self._last_angle_now() >= self._starts[0].on_deg:
            start_event = self._starts.pop(0)
            if self._sol[1]:  # still on from the previous event (forced off later than planned)
                self.interlock_trips += 1
            else:
                self._fire(start_event, truths)
        while self._edges and self._edges[0][0] <= self.tick:
            _, _, channel, level = heapq.heappop(self._edges)
            self._set_solenoid(channel, level, truths)

    def _last_angle_now(self) -> float:
        """The crank angle of the tick about to be simulated."""
        return float(self._segment.angle_at(self.tick))

    def _fire(self, start: _Start, truths: list[GroundTruth]) -> None:
        """Solenoid 1 on for ``start``'s event; solenoid 2 on and off after it, in time."""
        self._event_cycle = start.cycle
        self._set_solenoid(1, 1, truths)
        sol2_on = self.tick + start.lag_ticks
        for tick, level in ((sol2_on, 1), (sol2_on + start.hold_ticks, 0)):
            heapq.heappush(self._edges, (tick, self._edge_order, 2, level))
            self._edge_order += 1
        self._off = (start.off_deg, sol2_on + 1)

    def _start_cycle(self, first: bool = False) -> None:
        if not first:
            self._segment = self._segment.at(self.tick, deg=DEG_PER_CYCLE * (self.cycle + 1))
            self.cycle += 1
        t_s = self.tick * TICK_S
        self._apply_pending(lambda at_s, at_cycle, msg: not ((at_s is not None and t_s < at_s)
                                                            or (at_cycle is not None and self.cycle < at_cycle)))
        for name, ramp in list(self._ramps.items()):
            self.values[name] = ramp.value(t_s)
            if t_s >= ramp.start_s + ramp.duration_s:
                del self._ramps[name]
        self._cycle_values = dict(self.values)

    def _apply_pending(self, due) -> None:
        """Start the pending injections ``due(at_s, at_cycle, msg)`` selects."""
        t_s = self.tick * TICK_S
        still: list[tuple[float | None, int | None, Injection, bool]] = []
        for entry in self._pending:
            at_s, at_cycle, msg, scripted = entry
            if not due(at_s, at_cycle, msg):
                still.append(entry)
                continue
            name = msg.quantity
            default = self.config.rpm if name == "rpm" else self._defaults()[name]
            target, ramp_s = (default, 0.0) if msg.clear else (msg.value, msg.ramp_s)
            if scripted:
                before = self._script[name].value(t_s) if name in self._script else default
                self._script[name] = _Ramp(t_s, before, target, ramp_s)
                if name in self._live:
                    continue  # held by a live injection: the script's change waits
            elif msg.clear:
                self._live.discard(name)
                if name in self._script:  # back to the script: its value now, then on along its ramp
                    script = self._script[name]
                    self._move(name, script.value(t_s), 0.0)
                    target, ramp_s = script.end_value, max(script.start_s + script.duration_s - t_s, 0.0)
            else:
                self._live.add(name)
            self._move(name, target, ramp_s)
        self._pending = still

    def _move(self, name: str, target: float, ramp_s: float) -> None:
        """Quantity ``name`` goes to ``target`` from this tick on, at once or over ``ramp_s`` seconds.

        Held as a float whatever the number given (an ``int`` through the Python API): the
        kernels take these values, and a new argument type would compile one again mid-run."""
        target = float(target)
        if name == "rpm":
            self._change_speed(target, ramp_s)
        elif ramp_s > 0.0:
            self._ramps[name] = _Ramp(self.tick * TICK_S, self.values[name], target, ramp_s)
        else:
            self._ramps.pop(name, None)
            self.values[name] = target

    def _change_speed(self, rpm: float, ramp_s: float) -> None:
        """The engine speed goes to ``rpm`` from this tick on, at once or over ``ramp_s`` seconds."""
        self._speed_target = rpm
        ticks = int(round(ramp_s / TICK_S))
        if ticks < 1:
            self._segment = self._segment.at(self.tick, rpm=rpm, rpm_per_s=0.0, end_tick=None)
        else:
            rate = (rpm - self._segment.rpm_at(self.tick)) / (ticks * TICK_S)
            self._segment = self._segment.at(self.tick, rpm_per_s=rate, end_tick=self.tick + ticks)

    def _defaults(self) -> dict[str, float]:
        """The quantities' values before any change, as floats (as `_move` holds them)."""
        cfg = self.config
        return {
            "oil_temp_c": float(cfg.oil_temp_c),
            "supply_pressure_pa": float(cfg.actuator.supply_pressure_pa),
            "oil_pressure_pa": float(cfg.actuator.oil_pressure_pa),
            "delay1_offset_s": 0.0,
            "delay2_offset_s": 0.0,
            "lift_sensor_offset_m": 0.0,
            "lift_sensor_dropout": 0.0,
        }

    def _set_solenoid(self, channel: int, level: int, truths: list[GroundTruth] | None = None) -> None:
        if self._sol[channel] == level:
            return
        self._sol[channel] = level
        t_s = self.tick * TICK_S
        if channel == 1 and level == 1:
            self._begin_event(truths if truths is not None else [])
            ev = self._event
            limit = self.config.interlocks.max_on_time_s(cycle_period_s(self.rpm))
            self._forced_off_tick = self.tick + max(int(round(limit / TICK_S)), 1)
            self._coil[1] = CoilActivation(t_s, math.inf, ev.params.delta1_electrical_s,
                                           ev.delta1_s - ev.params.delta1_electrical_s,
                                           self.config.actuator.delta1_electrical_s, self._cycle_values["oil_temp_c"])
            self.events[physics.E_AIR_ON] = t_s + ev.delta1_s
            self.events[physics.E_AIR_OFF] = math.inf
            self.events[physics.E_RELEASE] = math.inf
        elif channel == 2 and level == 1 and self._event is not None:
            ev = self._event
            lag_s = t_s - ev.t1_tick * TICK_S
            jitter = short_lag_sigma_s(lag_s, ev.delta1_s) * ev.short_lag_normal if self.config.noise else 0.0
            ev.delta2_s = max(ev.delta2_s + jitter, 0.2e-3)
            self._coil[2] = CoilActivation(t_s, math.inf, ev.params.delta2_electrical_s,
                                           ev.delta2_s - ev.params.delta2_electrical_s,
                                           self.config.actuator.delta2_electrical_s, self._cycle_values["oil_temp_c"])
            self.events[physics.E_AIR_OFF] = max(t_s + ev.delta2_s, self.events[physics.E_AIR_ON])
        elif level == 0:
            act = self._coil[channel]
            if act is not None:
                self._coil[channel] = act.switched_off(t_s)
            if channel == 1 and self._event is not None:
                self._forced_off_tick = None
                self.events[physics.E_RELEASE] = t_s + self._event.delta1_off_s
                if math.isinf(self.events[physics.E_AIR_OFF]):
                    self.events[physics.E_AIR_OFF] = max(self.events[physics.E_RELEASE], self.events[physics.E_AIR_ON])

    def _begin_event(self, truths: list[GroundTruth]) -> None:
        if self._event is not None and not self._event.published:
            truths.append(self._truth(self._event))
        v = self._cycle_values
        p = _actuator_at(self.config.actuator, v["oil_temp_c"], v["oil_pressure_pa"])
        var = self._variation.draw(self.tick * TICK_S)
        self._event = _Event(
            cycle=self._event_cycle,
            t1_tick=self.tick,
            params=p,
            delta1_s=p.delta1_electrical_s + p.delta1_magnetic_s + var.delta1_offset_s + v["delay1_offset_s"],
            delta2_s=p.delta2_electrical_s + p.delta2_magnetic_s + var.delta2_offset_s + v["delay2_offset_s"],
            delta1_off_s=max(p.delta1_off_s + var.delta1_off_offset_s, 0.1e-3),
            supply_pa=v["supply_pressure_pa"] * var.supply_factor,
            friction_n=p.coulomb_friction_n * var.friction_factor,
            short_lag_normal=var.short_lag_normal,
            record=physics.new_record(),
            oil_temp_c=v["oil_temp_c"],
            rpm=self.rpm,
        )
        self._event.delta1_s = max(self._event.delta1_s, p.delta1_electrical_s + 0.2e-3)
        self._event_prm = physics.param_vector(p, supply_pa=self._event.supply_pa, friction_n=self._event.friction_n)

    def _event_params(self) -> np.ndarray:
        return self._idle_prm if self._event is None else self._event_prm

    def _record(self) -> np.ndarray:
        return self._idle_record if self._event is None else self._event.record

    def _finish_event_if_seated(self, truths: list[GroundTruth]) -> None:
        ev = self._event
        if ev is not None and not ev.published and not math.isnan(ev.record[physics.R_SEAT_T]):
            truths.append(self._truth(ev))

    def _truth(self, ev: _Event) -> GroundTruth:
        ev.published = True
        r = ev.record
        t1 = ev.t1_tick * TICK_S
        release = self.events[physics.E_RELEASE] if self._event is ev else math.nan

        def rel(t: float) -> float:
            return float(t - t1) if math.isfinite(t) else math.nan

        return GroundTruth(
            header=self._header("truth", self.tick),
            cycle=ev.cycle,
            t1_tick=ev.t1_tick,
            lift_m=float(r[physics.R_PEAK_X]),
            area_m_s=float(r[physics.R_AREA]),
            open_s=rel(r[physics.R_OPEN_T]),
            peak_s=rel(r[physics.R_PEAK_T]),
            dwell_s=float(release - r[physics.R_PEAK_T]) if math.isfinite(release) else math.nan,
            close_s=rel(r[physics.R_DAMPER_T]),
            seat_s=rel(r[physics.R_SEAT_T]),
            seat_speed_m_s=float(r[physics.R_SEAT_V]),
            zeta_open=ev.params.zeta_open,
            zeta_close=ev.params.zeta_close,
            delta1_s=ev.delta1_s,
            delta2_s=ev.delta2_s,
            delta1_off_s=ev.delta1_off_s,
            oil_temp_c=ev.oil_temp_c,
            supply_pa=ev.supply_pa,
            rpm=ev.rpm,
            interlock_trips=self.interlock_trips,
            late_edges=self.late_edges,
        )

    def _sense(self, out: dict[str, np.ndarray], lift_offset_m: np.ndarray,
               dropouts: list[tuple[slice, float]]) -> None:
        """The sensors' readings of a frame's true values, in place: lift noise, offset and 15 µm
        quantisation, dropped lift samples, current and supply noise. Each sensor has its own
        generator and one draw per tick, so a frame's draws at once are the same numbers as
        its parts' draws one after another: frame sizes change nothing."""
        n = lift_offset_m.shape[0]
        on = self.config.noise
        read_sensors(out["lift"], self._normals(0, n), LIFT_NOISE_M if on else 0.0, lift_offset_m, LIFT_QUANTUM_M,
                     out["coil1"], self._normals(1, n), out["coil2"], self._normals(2, n),
                     CURRENT_NOISE_A if on else 0.0, out["supply"], self._normals(3, n), SUPPLY_NOISE_PA if on else 0.0)
        for part, share in dropouts:
            # each sample is lost (reads 0) with probability ``share``; drawn only while the
            # fault is on, one draw per tick, so frame sizes do not change which ones
            reading = out["lift"][part]
            reading[self._sensor_rng[4].random(reading.shape[0]) < share] = 0.0

    def _normals(self, channel: int, n: int) -> np.ndarray:
        """The next ``n`` standard normals of sensor generator ``channel``: those drawn ahead first."""
        self._top_up(channel, n)
        ahead = self._ahead[channel]
        self._ahead[channel] = ahead[n:]
        return ahead[:n]


@lru_cache(maxsize=8)
def _actuator_at(base: ActuatorParams, temp_c: float, oil_pressure_pa: float) -> ActuatorParams:
    """``base`` at this oil temperature and pressure: the same for every event while they hold."""
    return replace(at_temperature(base, temp_c).params, oil_pressure_pa=oil_pressure_pa)


def warm_up() -> None:
    """Load the compiled kernels (numba cache) before a realtime loop starts pacing."""
    plant = PlantCore(PlantConfig(noise=False))
    plant.step(10)
