"""Message types exchanged by the services, one declaration each.

Every field is declared on one line with its wire rule: ``wire(unit, bounds…)``, as a
uORB message file declares type, unit and range together. `common.codec` derives the
encoding and every check from these declarations; nothing else repeats them. Each
message has a schema name and a version (raised when a field changes meaning or goes
away) and a header: sequence number, the simulated time it was sent (``t_ns``), the
simulated time of the data it is based on (``sample_t_ns``) and the sender. The same
objects travel through the in-process runner unchanged and over Zenoh as msgpack maps.

Who publishes and who consumes each message is written in ``common.topics``. Values are
SI; names carry their units.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from common.quantities import SETPOINTS

FRAME_SAMPLES = (1, 10_000)
"""Samples a frame may carry (10 000 ticks: 0.4 s)."""
TEXT = (0, 64)
"""Length of a name on the wire (a sender, a quantity)."""


def wire(unit: str = "", *, lo: float | None = None, hi: float | None = None, hi_open: bool = False,
         dtype: str | None = None, length: tuple[int, int] | None = None, missing: bool = False,
         default: Any = None) -> Any:
    """Declare a message field and its wire rule.

    Parameters
    ----------
    unit : str
        The field's SI unit, for documentation and display ("" for counts and flags).
    lo, hi : float or None
        Inclusive bounds on the value (on every element of an array); ``hi_open`` makes
        ``hi`` exclusive.
    dtype : str or None
        Exact numpy dtype of an array field, e.g. ``"<f8"`` (arrays only, and required there).
    length : tuple of int or None
        Inclusive bounds on the length of a string or an array.
    missing : bool
        A float that may be "not measured": NaN travels as nil and comes back as NaN.
    default : object
        The field's default (None: the field has none).
    """
    rule = {"unit": unit, "lo": lo, "hi": hi, "hi_open": hi_open, "dtype": dtype, "length": length,
            "missing": missing}
    if default is None:
        return field(metadata={"wire": rule})
    return field(default=default, metadata={"wire": rule})


@dataclass
class Header:
    """Fields every message carries."""

    seq: int = wire(lo=0, default=0)
    t_ns: int = wire("ns", default=0)
    sample_t_ns: int = wire("ns", default=0)
    sender: str = wire(length=TEXT, default="")
    wall_ns: int = wire("ns", default=0)
    """Latency stamp: the sender's wall clock (ns since the epoch) when the data it answers
    arrived, stamped by the services' shells (lockstep and realtime); 0 in process. Never used
    by control."""
    rx_wall_ns: int = field(default=0, compare=False)
    """Wall clock (ns since the epoch) at which the receiving bus got the payload;
    set by the receiver, never sent (0 for a message that did not travel)."""


@dataclass
class Frame:
    """Plant → CPU2, viewer: a block of 40 µs sensor samples.

    Sample ``j`` was taken at tick ``tick0 + j`` (time ``(tick0 + j) * TICK_NS``). The crank
    angle is absolute: cycle k spans [720·k, 720·(k + 1)) degrees, and the cycle of a sample
    is ``floor(crank_abs_deg / 720)``.
    """

    SCHEMA: ClassVar[str] = "frame"
    VERSION: ClassVar[int] = 2
    header: Header
    tick0: int = wire()
    rpm: float = wire("r/min", lo=100.0, hi=10_000.0)
    """Engine speed at the first sample."""
    cycle0: int = wire()
    """Engine cycle index of the first sample."""
    lift_m: np.ndarray = wire("m", dtype="<f8", length=FRAME_SAMPLES)
    coil1_a: np.ndarray = wire("A", dtype="<f8", length=FRAME_SAMPLES)
    coil2_a: np.ndarray = wire("A", dtype="<f8", length=FRAME_SAMPLES)
    supply_pa: np.ndarray = wire("Pa", dtype="<f8", length=FRAME_SAMPLES)
    crank_abs_deg: np.ndarray = wire("deg", dtype="<f8", length=FRAME_SAMPLES, lo=0.0)
    """Crank angle since the start of the run, ≥ 0."""
    solenoids: np.ndarray = wire(dtype="|u1", length=FRAME_SAMPLES, lo=0, hi=3)
    """The solenoid commands in force at each sample, read back: bit 0 solenoid 1, bit 1 solenoid 2."""

    @property
    def n_ticks(self) -> int:
        return int(self.lift_m.shape[0])


@dataclass
class SolenoidSchedule:
    """CPU2 → plant: one valve event's solenoid commands, and a lockstep horizon.

    Solenoid 1 switches on at the first tick whose crank angle is at or past
    ``sol1_on_deg`` and off at the first at or past ``sol1_off_deg`` (angles absolute, as
    an engine controller's angle-based output compare); solenoid 2 follows solenoid 1
    ``lag_ticks`` later and is released ``hold_ticks`` after that (times: the lag is the
    lift's control variable). ``active`` False: the command was refused, nothing fires.
    ``horizon_deg``: CPU2 promises no edge before this absolute crank angle.
    """

    SCHEMA: ClassVar[str] = "solenoid_schedule"
    VERSION: ClassVar[int] = 2
    header: Header
    cycle: int = wire()
    active: bool = wire()
    sol1_on_deg: float = wire("deg", lo=0.0)
    lag_ticks: int = wire("tick", lo=1, hi=2500)
    sol1_off_deg: float = wire("deg", lo=0.0)
    hold_ticks: int = wire("tick", lo=1, hi=2500)
    horizon_deg: float = wire("deg", lo=0.0)
    late: bool = wire(default=False)


@dataclass
class EventEstimates:
    """CPU2 → CPU1: what one valve event showed, and the identified parameters.

    Sent within 1 ms (simulated) of the end of the closing window. Times are relative
    to the event's solenoid-1 command; an event that did not complete measured nothing
    (NaN, nil on the wire).
    """

    SCHEMA: ClassVar[str] = "event_estimates"
    VERSION: ClassVar[int] = 2
    header: Header
    cycle: int = wire()
    valid: bool = wire()
    """False when the event was incomplete (valve never opened or closed)."""
    lift_m: float = wire("m", missing=True)
    area_m_s: float = wire("m·s", missing=True)
    """Lift integral over the open period."""
    open_s: float = wire("s", missing=True)
    close_s: float = wire("s", missing=True)
    """Time the lift crossed the damper height on the way down (t_h)."""
    zeta_open_hat: float = wire(lo=0.0, hi=10.0)
    zeta_close_hat: float = wire(lo=0.0, hi=10.0)
    zeta_open_converged: bool = wire()
    zeta_close_converged: bool = wire()
    delta1_hat_s: float = wire("s")
    delta2_hat_s: float = wire("s")
    delta1_off_hat_s: float = wire("s")
    lag_s: float = wire("s", missing=True)
    """The lag that was applied in this event."""
    sol1_on_deg: float = wire("deg", missing=True)
    supply_pa: float = wire("Pa", missing=True)
    """Mean supply pressure measured over the opening window."""
    rpm: float = wire("r/min")
    """Engine speed CPU2 read from the crank at the end of the event's window."""
    open_deg: float = wire("deg", missing=True, default=math.nan)
    """Crank angle, relative to the cycle, at which the valve opened (read from the crank samples)."""
    close_deg: float = wire("deg", missing=True, default=math.nan)
    """Crank angle, relative to the cycle, at t_h."""
    estimator_error: bool = wire(default=False)
    """The estimator failed a window of this event (raised, or gave a ζ̂ that could not be taken):
    the ζ̂ it failed are the ones before, kept (services/cpu2_fast/estimator.py)."""


@dataclass
class EventCommand:
    """CPU1 → CPU2: the command for one valve event, in crank angle and lag.

    Angles are relative to the event's cycle (solenoid 1 may switch on before its cycle's
    0°, in the previous cycle, within the interlock's window). The diagnostic fields (mode,
    references, feedforward and PI parts; NaN in open loop) are for the viewer and the
    reports; CPU2 uses only the three timing fields.
    """

    SCHEMA: ClassVar[str] = "event_command"
    VERSION: ClassVar[int] = 2
    header: Header
    cycle: int = wire()
    sol1_on_deg: float = wire("deg", lo=-720.0, hi=1440.0)
    lag_s: float = wire("s", lo=0.0, hi=0.02)
    sol1_off_deg: float = wire("deg", lo=-720.0, hi=1440.0)
    closed_loop: bool = wire()
    ref_lift_m: float = wire("m", missing=True)
    lift_error_m: float = wire("m", missing=True)
    lag_ff_s: float = wire("s", missing=True)
    lag_p_s: float = wire("s", missing=True)
    lag_i_s: float = wire("s", missing=True)
    ref_open_deg: float = wire("deg", missing=True, default=math.nan)
    """The valve-opening reference in force (NaN: no timing control)."""
    ref_close_deg: float = wire("deg", missing=True, default=math.nan)
    timing_saturated: bool = wire(default=False)
    """A timing loop hit a limit: its reference cannot be reached now."""
    law_error: bool = wire(default=False)
    """The control law failed this event (raised, or gave a command that could not be sent):
    this is CPU1's safe stand-in (services/cpu1_event/law.py)."""


@dataclass
class GroundTruth:
    """Plant → viewer, reports (never the controllers): one event's truth.

    Times are relative to the event's solenoid-1 command; a valve that never opened
    has none (NaN, nil on the wire).
    """

    SCHEMA: ClassVar[str] = "ground_truth"
    VERSION: ClassVar[int] = 1
    header: Header
    cycle: int = wire()
    t1_tick: int = wire("tick")
    lift_m: float = wire("m")
    area_m_s: float = wire("m·s")
    open_s: float = wire("s", missing=True)
    peak_s: float = wire("s", missing=True)
    dwell_s: float = wire("s", missing=True)
    close_s: float = wire("s", missing=True)
    seat_s: float = wire("s", missing=True)
    seat_speed_m_s: float = wire("m/s", missing=True)
    zeta_open: float = wire()
    zeta_close: float = wire()
    delta1_s: float = wire("s")
    delta2_s: float = wire("s")
    delta1_off_s: float = wire("s")
    oil_temp_c: float = wire("°C")
    supply_pa: float = wire("Pa")
    rpm: float = wire("r/min")
    interlock_trips: int = wire(lo=0)
    """Interlock trips of the run so far."""
    late_edges: int = wire(lo=0, default=0)
    """Schedules the plant dropped because they came after their solenoid-1 angle, so far."""


SETPOINT_QUANTITIES: tuple[str, ...] = SETPOINTS
"""Injections CPU1 takes as references; link faults are their topic's publisher's, every other
quantity is the plant's."""


@dataclass
class Injection:
    """Operator → plant/controllers: set or ramp a quantity, or clear it.

    ``quantity`` is a name of ``common.quantities.QUANTITIES`` (a link fault's with
    ``:<topic>``) and ``value`` is in SI: 480 kPa of supply is ``supply_pressure_pa`` =
    480000, a lift reference of 8 mm ``lift_m`` = 0.008. (Version 1 carried the scenario
    file's names and units.)"""

    SCHEMA: ClassVar[str] = "injection"
    VERSION: ClassVar[int] = 2
    header: Header
    quantity: str = wire(length=(1, 64))
    value: float = wire()
    ramp_s: float = wire("s", lo=0.0, default=0.0)
    clear: bool = wire(default=False)


@dataclass
class Ack:
    """Plant or CPU1 → operator, viewer: what became of one injection or set-point."""

    SCHEMA: ClassVar[str] = "ack"
    VERSION: ClassVar[int] = 2
    header: Header
    request_seq: int = wire(lo=0)
    """``header.seq`` of the injection this answers."""
    request_sender: str = wire(length=TEXT)
    quantity: str = wire(length=(1, 64))
    accepted: bool = wire()
    detail: str = wire(length=(0, 1024))
    """What was applied and from when, or why it was refused."""
    request_value: float = wire()
    """The request's ``value``; with the two below the answer carries the request whole, so a
    message log that missed the request still has it (version 1 did not)."""
    request_ramp_s: float = wire("s", lo=0.0)
    request_clear: bool = wire()

    @classmethod
    def answering(cls, request: Injection, header: Header, accepted: bool, detail: str) -> Ack:
        """The answer to ``request``, sent with ``header``."""
        return cls(header=header, request_seq=request.header.seq, request_sender=request.header.sender,
                   quantity=request.quantity, accepted=accepted, detail=detail, request_value=request.value,
                   request_ramp_s=request.ramp_s, request_clear=request.clear)

    def request(self) -> Injection:
        """The request this answers, rebuilt from what it carries."""
        return Injection(header=Header(seq=self.request_seq, sender=self.request_sender), quantity=self.quantity,
                         value=self.request_value, ramp_s=self.request_ramp_s, clear=self.request_clear)


MESSAGE_TYPES: tuple[type, ...] = (Frame, SolenoidSchedule, EventEstimates, EventCommand, GroundTruth, Injection, Ack)
"""Every message class, for codecs and wiring checks."""

__all__ = [
    "Header",
    "Frame",
    "SolenoidSchedule",
    "EventEstimates",
    "EventCommand",
    "GroundTruth",
    "Injection",
    "Ack",
    "MESSAGE_TYPES",
    "field",
    "wire",
]
