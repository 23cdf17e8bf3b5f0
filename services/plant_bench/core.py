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

import numpy as np

from common.messages import Frame, GroundTruth, Header, Injection, SolenoidSchedule
from common.params import ActuatorParams, Interlocks
from common.scenario import DISTURBANCE_BOUNDS, Scenario
from common.timebase import DEG_PER_CYCLE, TICK_NS, TICK_S, cycle_period_s, deg_per_tick, ticks_to_reach
from services.plant_bench import physics
from services.plant_bench.coils import CoilActivation, coil_current
from services.plant_bench.oil import at_temperature
from services.plant_bench.variation import VariationModel, short_lag_sigma_s

LIFT_QUANTUM_M = 15e-6
LIFT_NOISE_M = 3e-6
CURRENT_NOISE_A = 0.004
SUPPLY_NOISE_PA = 1000.0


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


QUANTITIES: dict[str, tuple[float, float]] = dict(DISTURBANCE_BOUNDS)
"""Quantities the plant accepts as injections, with their bounds."""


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
        self._crank_abs_deg = 0.0
        self._crank_tick0 = 0
        self._crank_deg0 = 0.0
        self.state = physics.new_state()
        self.events = physics.new_events()
        self._edges: list[tuple[int, int, int, int]] = []
        self._edge_order = 0
        self._sol = {1: 0, 2: 0}
        self._coil: dict[int, CoilActivation | None] = {1: None, 2: None}
        self._forced_off_tick: int | None = None
        self._event: _Event | None = None
        self._variation = VariationModel(cfg.seed, cfg.noise)
        seeds = np.random.SeedSequence([cfg.seed, 2]).spawn(5)
        self._sensor_rng = [np.random.Generator(np.random.PCG64(s)) for s in seeds]
        """Lift noise, coil 1 and 2 noise, supply noise, lift-sample dropout (the first four
        are what spawn(4) gave before the fifth was added: earlier runs are unchanged)."""
        self._seq = {"frame": 0, "truth": 0}
        self.values = self._defaults()
        self._ramps: dict[str, _Ramp] = {}
        self._pending: list[tuple[float | None, int | None, Injection]] = []
        self.rpm = cfg.rpm
        self._cycle_values = dict(self.values)
        self._started = False
        self._idle_prm = physics.param_vector(at_temperature(cfg.actuator, cfg.oil_temp_c).params)
        self._idle_record = physics.new_record()
        self._event_prm = self._idle_prm
        self.interlock_trips = 0
        self.watchdog_trips = 0
        self.late_edges = 0
        self.rejected_commands = 0

    # -- inputs -------------------------------------------------------------

    def apply_schedule(self, msg: SolenoidSchedule) -> None:
        """Queue the edges of ``msg`` for their ticks.

        A schedule whose first edge is already past arrived too late: it is a
        deadline miss, counted in ``late_edges`` and dropped whole, so the valve
        stays shut for that event rather than firing shifted (as an output
        compare set after its time never fires).
        """
        ticks = msg.edge_tick.tolist()
        if ticks and min(ticks) < self.tick:
            self.late_edges += 1
            return
        lo, hi = self.config.interlocks.on_window_deg
        for tick, channel, level in zip(ticks, msg.channel.tolist(), msg.level.tolist()):
            if channel == 1 and level == 1 and not lo <= self.crank_angle_at(tick) < hi:
                self.interlock_trips += 1  # refused whole: the valve stays shut
                return
        for tick, channel, level in zip(ticks, msg.channel.tolist(), msg.level.tolist()):
            if channel not in (1, 2) or level not in (0, 1):
                self.rejected_commands += 1
                continue
            heapq.heappush(self._edges, (int(tick), self._edge_order, int(channel), int(level)))
            self._edge_order += 1

    def apply_injection(self, msg: Injection, at_cycle: int | None = None, at_s: float | None = None) -> str:
        """Set, ramp or clear a plant quantity; returns a one-line acknowledgement.

        Raises ``ValueError`` for an unknown quantity or a value out of bounds
        (nothing changes then). The change takes effect at the next cycle start
        at or after ``at_cycle``/``at_s`` (default: the next cycle start).
        """
        if msg.quantity not in QUANTITIES:
            raise ValueError(f"unknown quantity {msg.quantity!r}; known: {', '.join(QUANTITIES)}")
        lo, hi = QUANTITIES[msg.quantity]
        if not msg.clear and not (lo <= msg.value <= hi and math.isfinite(msg.value)):
            raise ValueError(f"{msg.quantity} = {msg.value} is outside [{lo}, {hi}]")
        if not (msg.ramp_s >= 0.0 and math.isfinite(msg.ramp_s)):
            raise ValueError(f"ramp_s = {msg.ramp_s} must be finite and >= 0")
        self._pending.append((at_s, at_cycle, msg))
        what = "clear" if msg.clear else f"{msg.value:g}" + (f" over {msg.ramp_s:g} s" if msg.ramp_s > 0 else "")
        return f"{msg.quantity} -> {what} from the next cycle start after t={self.tick * TICK_S:.3f} s"

    def crank_angle_at(self, tick: int) -> float:
        """Crank angle in its cycle (0 ≤ θ < 720) at ``tick``, at the present engine speed."""
        return (self._crank_deg0 + (tick - self._crank_tick0) * deg_per_tick(self.rpm)) % DEG_PER_CYCLE

    def watchdog_off(self) -> bool:
        """Solenoids off now and pending edges dropped (the controllers went quiet).

        Returns True if that changed anything (a solenoid was on or an edge pending).
        """
        changed = bool(self._edges) or any(self._sol.values())
        self._edges.clear()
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
        for _, _, msg in self._pending:
            out[msg.quantity] = {"target": msg.value, "state": "clear pending" if msg.clear else "pending"}
        return out

    # -- stepping -----------------------------------------------------------

    def step(self, n_ticks: int) -> tuple[Frame, list[GroundTruth]]:
        """Advance ``n_ticks`` ticks; return the sensor frame and finished events' truth."""
        n = int(n_ticks)
        tick0 = self.tick
        truths: list[GroundTruth] = []
        self._apply_due(truths)
        out = {name: np.empty(n) for name in ("lift", "coil1", "coil2", "supply", "crank")}
        cycle0 = self.cycle
        rpm0 = self.rpm
        j = 0
        while j < n:
            self._apply_due(truths)
            # run until the next edge, interlock, cycle start or the frame end
            stop = min(tick0 + n, self._next_cycle_tick())
            if self._edges:
                stop = min(stop, self._edges[0][0])
            if self._forced_off_tick is not None:
                stop = min(stop, self._forced_off_tick)
            count = max(stop - self.tick, 1)
            part = slice(j, j + count)
            x = out["lift"][part]
            self._advance(self.state, self._event_params(), self.events, self._record(), self.tick,
                          count, TICK_S, self.config.substeps, x)
            ticks = np.arange(self.tick, self.tick + count)
            out["lift"][part] = self._lift_sensor(x)
            out["coil1"][part] = self._current_sensor(coil_current(self.tick, TICK_S, count, self._coil[1]), 1)
            out["coil2"][part] = self._current_sensor(coil_current(self.tick, TICK_S, count, self._coil[2]), 2)
            out["supply"][part] = self._supply_sensor(count)
            out["crank"][part] = self._crank_deg0 + (ticks - self._crank_tick0) * deg_per_tick(self.rpm) - DEG_PER_CYCLE * self.cycle
            self.tick += count
            j += count
            self._finish_event_if_seated(truths)
        frame = Frame(
            header=self._header("frame", tick0),
            tick0=tick0,
            rpm=rpm0,
            cycle0=cycle0,
            lift_m=out["lift"],
            coil1_a=out["coil1"],
            coil2_a=out["coil2"],
            supply_pa=out["supply"],
            crank_deg=np.clip(out["crank"], 0.0, np.nextafter(DEG_PER_CYCLE, 0.0)),
        )
        return frame, truths

    # -- internals ----------------------------------------------------------

    def _header(self, stream: str, tick0: int) -> Header:
        """Header with its own sequence per stream, so gaps in frames mean lost frames."""
        self._seq[stream] += 1
        return Header(seq=self._seq[stream], t_ns=self.tick * TICK_NS, sample_t_ns=tick0 * TICK_NS, sender=self.sender)

    def _next_cycle_tick(self) -> int:
        ticks = ticks_to_reach(self._crank_deg0, DEG_PER_CYCLE * (self.cycle + 1), self.rpm)
        return self._crank_tick0 + max(ticks, 0)

    def _apply_due(self, truths: list[GroundTruth]) -> None:
        """Cycle start, interlock and edges due at the current tick."""
        if self.tick >= self._next_cycle_tick() and self.tick > 0:
            self._start_cycle()
        elif not self._started:
            self._started = True
            self._start_cycle(first=True)
        if self._forced_off_tick is not None and self.tick >= self._forced_off_tick:
            self._forced_off_tick = None
            if self._sol[1]:
                self.interlock_trips += 1
                self._set_solenoid(1, 0)
        while self._edges and self._edges[0][0] <= self.tick:
            _, _, channel, level = heapq.heappop(self._edges)
            self._set_solenoid(channel, level, truths)

    def _start_cycle(self, first: bool = False) -> None:
        if not first:
            self._crank_deg0 = DEG_PER_CYCLE * (self.cycle + 1)
            self._crank_tick0 = self.tick
            self.cycle += 1
        t_s = self.tick * TICK_S
        still: list[tuple[float | None, int | None, Injection]] = []
        for at_s, at_cycle, msg in self._pending:
            if (at_s is not None and t_s < at_s) or (at_cycle is not None and self.cycle < at_cycle):
                still.append((at_s, at_cycle, msg))
                continue
            if msg.clear:
                self._ramps.pop(msg.quantity, None)
                self.values[msg.quantity] = self._defaults()[msg.quantity]
            else:
                self._ramps[msg.quantity] = _Ramp(t_s, self.values[msg.quantity], msg.value, msg.ramp_s)
        self._pending = still
        for name, ramp in list(self._ramps.items()):
            self.values[name] = ramp.value(t_s)
            if t_s >= ramp.start_s + ramp.duration_s:
                del self._ramps[name]
        self.rpm = self.values["rpm"]
        self._cycle_values = dict(self.values)

    def _defaults(self) -> dict[str, float]:
        cfg = self.config
        return {
            "oil_temp_c": cfg.oil_temp_c,
            "supply_pressure_kpa": cfg.actuator.supply_pressure_pa / 1e3,
            "oil_pressure_kpa": cfg.actuator.oil_pressure_pa / 1e3,
            "rpm": cfg.rpm,
            "delay1_offset_ms": 0.0,
            "delay2_offset_ms": 0.0,
            "lift_sensor_offset_mm": 0.0,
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
                self._coil[channel] = replace(act, t_off_s=t_s)
            if channel == 1 and self._event is not None:
                self._forced_off_tick = None
                self.events[physics.E_RELEASE] = t_s + self._event.delta1_off_s
                if math.isinf(self.events[physics.E_AIR_OFF]):
                    self.events[physics.E_AIR_OFF] = max(self.events[physics.E_RELEASE], self.events[physics.E_AIR_ON])

    def _begin_event(self, truths: list[GroundTruth]) -> None:
        if self._event is not None and not self._event.published:
            truths.append(self._truth(self._event))
        v = self._cycle_values
        oil = at_temperature(self.config.actuator, v["oil_temp_c"])
        var = self._variation.draw(self.tick * TICK_S)
        p = replace(oil.params, oil_pressure_pa=v["oil_pressure_kpa"] * 1e3)
        self._event = _Event(
            cycle=self.cycle,
            t1_tick=self.tick,
            params=p,
            delta1_s=p.delta1_electrical_s + p.delta1_magnetic_s + var.delta1_offset_s + v["delay1_offset_ms"] * 1e-3,
            delta2_s=p.delta2_electrical_s + p.delta2_magnetic_s + var.delta2_offset_s + v["delay2_offset_ms"] * 1e-3,
            delta1_off_s=max(p.delta1_off_s + var.delta1_off_offset_s, 0.1e-3),
            supply_pa=v["supply_pressure_kpa"] * 1e3 * var.supply_factor,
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
            return t - t1 if math.isfinite(t) else math.nan

        return GroundTruth(
            header=self._header("truth", self.tick),
            cycle=ev.cycle,
            t1_tick=ev.t1_tick,
            lift_m=float(r[physics.R_PEAK_X]),
            area_m_s=float(r[physics.R_AREA]),
            open_s=rel(r[physics.R_OPEN_T]),
            peak_s=rel(r[physics.R_PEAK_T]),
            dwell_s=release - r[physics.R_PEAK_T] if math.isfinite(release) else math.nan,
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
        )

    def _lift_sensor(self, x: np.ndarray) -> np.ndarray:
        v = self._cycle_values
        noise = self._sensor_rng[0].standard_normal(x.shape[0]) * (LIFT_NOISE_M if self.config.noise else 0.0)
        reading = np.round((x + noise + v["lift_sensor_offset_mm"] * 1e-3) / LIFT_QUANTUM_M) * LIFT_QUANTUM_M
        share = v["lift_sensor_dropout"]
        if share > 0.0:
            # each sample is lost (reads 0) with probability ``share``; drawn only while the
            # fault is on, one draw per tick, so frame sizes do not change which ones
            reading[self._sensor_rng[4].random(x.shape[0]) < share] = 0.0
        return reading

    def _current_sensor(self, i: np.ndarray, channel: int) -> np.ndarray:
        noise = self._sensor_rng[channel].standard_normal(i.shape[0])
        return i + noise * (CURRENT_NOISE_A if self.config.noise else 0.0)

    def _supply_sensor(self, n: int) -> np.ndarray:
        level = self._event.supply_pa if self._event is not None else self._cycle_values["supply_pressure_kpa"] * 1e3
        noise = self._sensor_rng[3].standard_normal(n)
        return level + noise * (SUPPLY_NOISE_PA if self.config.noise else 0.0)


def plant_from_scenario(scenario: Scenario, seed: int) -> PlantCore:
    """A plant configured by ``scenario`` with its timed disturbances queued."""
    actuator = ActuatorParams()
    plant = PlantCore(PlantConfig(rpm=scenario.rpm, oil_temp_c=scenario.oil_temp_c, seed=seed, noise=scenario.noise,
                                  actuator=actuator))
    for d in scenario.disturbances:
        plant.apply_injection(Injection(header=Header(sender="scenario"), quantity=d.quantity, value=d.value,
                                        ramp_s=d.ramp_s), at_cycle=d.at_cycle, at_s=d.at_s)
    return plant


def warm_up() -> None:
    """Load the compiled kernels (numba cache) before a realtime loop starts pacing."""
    plant = PlantCore(PlantConfig(noise=False))
    plant.step(10)
