"""Message types exchanged by the services (DESIGN.md "Topics and messages").

One dataclass per message. Every message carries a header: schema name and
version (class attributes), sequence number, the simulated time it was sent
(``t_ns``), the simulated time of the data it is based on (``sample_t_ns``) and
the sender. The same objects travel through the in-process bus unchanged and
through Zenoh as msgpack maps (``common.codec``).

Who publishes and who consumes each message is written in ``common.topics``.
Units are SI; names carry them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np


@dataclass
class Header:
    """Fields every message carries."""

    seq: int = 0
    t_ns: int = 0
    sample_t_ns: int = 0
    sender: str = ""
    wall_ns: int = 0
    """Realtime latency stamp: the sender's wall clock (ns since the epoch) when the
    data it answers arrived; 0 in lockstep and in process. Never used by control."""
    rx_wall_ns: int = field(default=0, compare=False, metadata={"wire": False})
    """Wall clock (ns since the epoch) at which the receiving bus got the payload;
    set by the receiver, never sent (0 for a message that did not travel)."""


@dataclass
class Frame:
    """Plant → CPU2, viewer: a block of 40 µs sensor samples.

    Sample ``j`` was taken at tick ``tick0 + j`` (time ``(tick0 + j) * TICK_NS``).
    """

    SCHEMA: ClassVar[str] = "frame"
    VERSION: ClassVar[int] = 1
    header: Header
    tick0: int
    rpm: float
    cycle0: int
    """Engine cycle index of the first sample."""
    lift_m: np.ndarray
    coil1_a: np.ndarray
    coil2_a: np.ndarray
    supply_pa: np.ndarray
    crank_deg: np.ndarray
    """Crank angle in the cycle, 0 ≤ θ < 720."""

    @property
    def n_ticks(self) -> int:
        return int(self.lift_m.shape[0])


@dataclass
class SolenoidSchedule:
    """CPU2 → plant: solenoid edges on the 40 µs grid, and a lockstep horizon.

    ``edge_tick[i]`` is the tick at which ``channel[i]`` (1 or 2) goes to
    ``level[i]`` (0 or 1). ``horizon_tick``: CPU2 promises to send no edge for
    a tick earlier than this one.
    """

    SCHEMA: ClassVar[str] = "solenoid_schedule"
    VERSION: ClassVar[int] = 1
    header: Header
    cycle: int
    edge_tick: np.ndarray
    channel: np.ndarray
    level: np.ndarray
    horizon_tick: int


@dataclass
class EventEstimates:
    """CPU2 → CPU1: what one valve event showed, and the identified parameters.

    Sent within 1 ms (simulated) of the end of the closing window (MODEL.md §4).
    Times are relative to the event's solenoid-1 command.
    """

    SCHEMA: ClassVar[str] = "event_estimates"
    VERSION: ClassVar[int] = 1
    header: Header
    cycle: int
    valid: bool
    """False when the event was incomplete (valve never opened or closed)."""
    lift_m: float
    area_m_s: float
    """Lift integral over the open period."""
    open_s: float
    close_s: float
    """Time the lift crossed the damper height on the way down (t_h)."""
    zeta_open_hat: float
    zeta_close_hat: float
    zeta_open_converged: bool
    zeta_close_converged: bool
    delta1_hat_s: float
    delta2_hat_s: float
    delta1_off_hat_s: float
    lag_s: float
    """The lag that was applied in this event."""
    sol1_on_deg: float
    supply_pa: float
    """Mean supply pressure measured over the opening window."""
    rpm: float
    """Engine speed CPU2 last read from the crank."""


@dataclass
class EventCommand:
    """CPU1 → CPU2: the command for one valve event, in crank angle and lag.

    The diagnostic fields (mode, reference, feedforward and PI parts) are for
    the viewer and the reports; CPU2 uses only the three timing fields.
    """

    SCHEMA: ClassVar[str] = "event_command"
    VERSION: ClassVar[int] = 1
    header: Header
    cycle: int
    sol1_on_deg: float
    lag_s: float
    sol1_off_deg: float
    closed_loop: bool
    ref_lift_m: float
    lift_error_m: float
    lag_ff_s: float
    lag_p_s: float
    lag_i_s: float


@dataclass
class GroundTruth:
    """Plant → viewer, reports (never the controllers): one event's truth."""

    SCHEMA: ClassVar[str] = "ground_truth"
    VERSION: ClassVar[int] = 1
    header: Header
    cycle: int
    t1_tick: int
    lift_m: float
    area_m_s: float
    open_s: float
    peak_s: float
    dwell_s: float
    close_s: float
    seat_s: float
    seat_speed_m_s: float
    zeta_open: float
    zeta_close: float
    delta1_s: float
    delta2_s: float
    delta1_off_s: float
    oil_temp_c: float
    supply_pa: float
    rpm: float
    interlock_trips: int


SETPOINT_QUANTITIES: tuple[str, ...] = ("lift_mm", "open_deg", "close_deg")
"""Injections CPU1 takes as references; every other quantity is the plant's."""


@dataclass
class Injection:
    """Operator → plant/controllers: set or ramp a quantity, or clear it."""

    SCHEMA: ClassVar[str] = "injection"
    VERSION: ClassVar[int] = 1
    header: Header
    quantity: str
    value: float
    ramp_s: float = 0.0
    clear: bool = False


@dataclass
class Ack:
    """Plant or CPU1 → operator, viewer: what became of one injection or set-point."""

    SCHEMA: ClassVar[str] = "ack"
    VERSION: ClassVar[int] = 1
    header: Header
    request_seq: int
    """``header.seq`` of the injection this answers."""
    request_sender: str
    quantity: str
    accepted: bool
    detail: str
    """What was applied and from when, or why it was refused."""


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
]
