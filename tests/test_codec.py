"""Property and rejection tests of the wire codec (``common.codec``)."""

from __future__ import annotations

import dataclasses
import logging
import typing

import msgpack
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from common.codec import SCHEMAS, DecodeError, RejectCounter, decode, encode
from common.messages import (
    MESSAGE_TYPES,
    EventCommand,
    EventEstimates,
    Frame,
    GroundTruth,
    Header,
    Injection,
    Ack,
    SolenoidSchedule,
)

INT64 = st.integers(-(2**63), 2**63 - 1)
FINITE = st.floats(allow_nan=False, allow_infinity=False)


def bounded(lo: float, hi: float, exclude_max: bool = False) -> st.SearchStrategy[float]:
    return st.floats(lo, hi, exclude_max=exclude_max)


headers = st.builds(
    Header,
    seq=st.integers(0, 2**63 - 1),
    t_ns=INT64,
    sample_t_ns=INT64,
    sender=st.text(max_size=64),
)


@st.composite
def frames(draw: st.DrawFn) -> Frame:
    n_ticks = draw(st.integers(1, 60))

    def samples(elements: st.SearchStrategy[float]) -> st.SearchStrategy[np.ndarray]:
        return arrays(np.float64, n_ticks, elements=elements)

    return Frame(
        header=draw(headers),
        tick0=draw(INT64),
        rpm=draw(bounded(100.0, 10_000.0)),
        cycle0=draw(INT64),
        lift_m=draw(samples(FINITE)),
        coil1_a=draw(samples(FINITE)),
        coil2_a=draw(samples(FINITE)),
        supply_pa=draw(samples(FINITE)),
        crank_abs_deg=draw(samples(st.floats(0.0, allow_infinity=False))),
        solenoids=draw(arrays(np.uint8, n_ticks, elements=st.integers(0, 3))),
    )


schedules = st.builds(
    SolenoidSchedule,
    header=headers,
    cycle=INT64,
    active=st.booleans(),
    sol1_on_deg=st.floats(0.0, allow_infinity=False),
    lag_ticks=st.integers(1, 2500),
    sol1_off_deg=st.floats(0.0, allow_infinity=False),
    hold_ticks=st.integers(1, 2500),
    horizon_deg=st.floats(0.0, allow_infinity=False),
)


UNBOUNDED_BY_ANNOTATION: dict[type, st.SearchStrategy] = {
    int: INT64,
    float: FINITE,
    bool: st.booleans(),
    str: st.text(max_size=64),
}


def scalar_messages(message_type: type, **bounded_fields: st.SearchStrategy) -> st.SearchStrategy:
    """Valid messages of a type without arrays: fields not named draw from `UNBOUNDED_BY_ANNOTATION`.

    Filling by annotation keeps the round trip covering fields added later.
    """
    hints = typing.get_type_hints(message_type)
    fields = {
        field.name: bounded_fields.get(field.name, UNBOUNDED_BY_ANNOTATION[hints[field.name]])
        for field in dataclasses.fields(message_type)
        if field.name != "header"
    }
    return st.builds(message_type, header=headers, **fields)


estimates = scalar_messages(
    EventEstimates, zeta_open_hat=bounded(0.0, 10.0), zeta_close_hat=bounded(0.0, 10.0)
)
commands = scalar_messages(
    EventCommand,
    sol1_on_deg=bounded(-720.0, 1440.0),
    lag_s=bounded(0.0, 0.02),
    sol1_off_deg=bounded(-720.0, 1440.0),
)
truths = scalar_messages(GroundTruth, interlock_trips=st.integers(0, 2**63 - 1), late_edges=st.integers(0, 2**63 - 1))
injections = scalar_messages(
    Injection, quantity=st.text(min_size=1, max_size=64), ramp_s=st.floats(min_value=0.0, allow_infinity=False)
)

acks = scalar_messages(
    Ack,
    request_seq=st.integers(0, 2**63 - 1),
    request_sender=st.text(max_size=64),
    quantity=st.text(min_size=1, max_size=64),
    detail=st.text(max_size=200),
    request_ramp_s=st.floats(min_value=0.0, allow_infinity=False),
)

MESSAGES = {
    Ack: acks,
    Frame: frames(),
    SolenoidSchedule: schedules,
    EventEstimates: estimates,
    EventCommand: commands,
    GroundTruth: truths,
    Injection: injections,
}


def assert_same_message(decoded: object, original: object) -> None:
    """Field-by-field equality; arrays compared by dtype and values."""
    assert type(decoded) is type(original)
    assert decoded.header == original.header
    for field in dataclasses.fields(original):
        got, want = getattr(decoded, field.name), getattr(original, field.name)
        if isinstance(want, np.ndarray):
            assert got.dtype == want.dtype, field.name
            np.testing.assert_array_equal(got, want, err_msg=field.name)
        else:
            assert type(got) is type(want), field.name
            assert got == want, field.name


def valid_frame(n_ticks: int = 25) -> Frame:
    return Frame(
        header=Header(seq=7, t_ns=1_000_000, sample_t_ns=960_000, sender="plant"),
        tick0=25,
        rpm=1200.0,
        cycle0=0,
        lift_m=np.linspace(0.0, 8e-3, n_ticks),
        coil1_a=np.full(n_ticks, 1.5),
        coil2_a=np.zeros(n_ticks),
        supply_pa=np.full(n_ticks, 6e5),
        crank_abs_deg=np.linspace(0.0, 7.2, n_ticks),
        solenoids=np.ones(n_ticks, dtype=np.uint8),
    )


def valid_schedule() -> SolenoidSchedule:
    return SolenoidSchedule(
        header=Header(seq=3, t_ns=2_000_000, sample_t_ns=1_000_000, sender="cpu2"),
        cycle=1,
        active=True,
        sol1_on_deg=730.0,
        lag_ticks=125,
        sol1_off_deg=910.0,
        hold_ticks=100,
        horizon_deg=1320.0,
    )


def valid_command() -> EventCommand:
    return EventCommand(
        header=Header(seq=1, t_ns=3_000_000, sample_t_ns=2_000_000, sender="cpu1"),
        cycle=2,
        sol1_on_deg=340.0,
        lag_s=0.004,
        sol1_off_deg=520.0,
        closed_loop=True,
        ref_lift_m=7e-3,
        lift_error_m=1e-4,
        lag_ff_s=0.0039,
        lag_p_s=5e-5,
        lag_i_s=5e-5,
        ref_open_deg=40.0,
        ref_close_deg=300.0,
        timing_saturated=False,
    )


def valid_injection() -> Injection:
    return Injection(header=Header(sender="operator"), quantity="oil_temp_c", value=90.0, ramp_s=30.0)


def tampered(msg: object, **changes: object) -> bytes:
    """Payload of ``msg`` with keys replaced; a value of ``...`` deletes the key."""
    payload = msgpack.unpackb(encode(msg))
    for name, value in changes.items():
        if value is ...:
            del payload[name]
        else:
            payload[name] = value
    return msgpack.packb(payload, use_bin_type=True)


def typed_array(array: np.ndarray) -> dict[str, object]:
    return {"dtype": array.dtype.str, "shape": list(array.shape), "data": array.tobytes()}


@pytest.mark.parametrize("message_type", MESSAGE_TYPES, ids=lambda cls: cls.SCHEMA)
@given(data=st.data())
def test_every_message_type_round_trips(message_type: type, data: st.DataObject) -> None:
    original = data.draw(MESSAGES[message_type])
    assert_same_message(decode(encode(original), message_type), original)
    assert_same_message(decode(encode(original)), original)


def test_strategies_cover_every_message_type() -> None:
    assert set(MESSAGES) == set(MESSAGE_TYPES) == {spec.message_type for spec in SCHEMAS.values()}


def test_payload_is_a_map_with_named_keys_and_typed_arrays() -> None:
    payload = msgpack.unpackb(encode(valid_frame()))
    assert payload["schema"] == "frame" and payload["version"] == Frame.VERSION
    assert {"seq", "t_ns", "sample_t_ns", "sender", "tick0", "rpm", "cycle0"} <= payload.keys()
    assert payload["lift_m"]["dtype"] == "<f8"
    assert payload["lift_m"]["shape"] == [25]
    assert isinstance(payload["lift_m"]["data"], bytes) and len(payload["lift_m"]["data"]) == 25 * 8
    assert payload["solenoids"]["dtype"] == "|u1"
    schedule = msgpack.unpackb(encode(valid_schedule()))
    assert (schedule["sol1_on_deg"], schedule["lag_ticks"], schedule["active"]) == (730.0, 125, True)


def test_encode_converts_numpy_scalars_and_lossless_arrays() -> None:
    frame = valid_frame()
    frame.tick0 = np.int64(25)
    frame.rpm = np.float32(1200.0)
    frame.coil2_a = np.zeros(25, dtype=np.float32)
    frame.solenoids = [1] * 25
    decoded = decode(encode(frame), Frame)
    assert type(decoded.tick0) is int and type(decoded.rpm) is float
    assert decoded.coil2_a.dtype == np.float64 and decoded.solenoids.dtype == np.uint8


@pytest.mark.parametrize(
    ("message", "field", "value", "error_type"),
    [
        (valid_frame(), "tick0", 25.0, TypeError),
        (valid_frame(), "rpm", True, TypeError),
        (valid_command(), "closed_loop", 1, TypeError),
        (valid_injection(), "quantity", b"oil", TypeError),
        (valid_frame(), "solenoids", np.full(25, 1.5), ValueError),
        (valid_frame(), "lift_m", np.zeros((5, 5)), ValueError),
    ],
)
def test_encode_refuses_values_that_cannot_travel_as_their_kind(
    message: object, field: str, value: object, error_type: type[Exception]
) -> None:
    with pytest.raises(error_type, match=field):
        encode(dataclasses.replace(message, **{field: value}))


def test_decoded_arrays_are_read_only() -> None:
    with pytest.raises(ValueError):
        decode(encode(valid_frame())).lift_m[0] = 1.0


def test_ints_are_accepted_for_float_fields() -> None:
    decoded = decode(tampered(valid_command(), sol1_on_deg=340, lag_s=0), EventCommand)
    assert type(decoded.sol1_on_deg) is float and decoded.sol1_on_deg == 340.0
    assert decoded.lag_s == 0.0


def test_unknown_extra_fields_are_ignored() -> None:
    decoded = decode(tampered(valid_command(), added_in_a_later_release=[1, 2, 3]), EventCommand)
    assert_same_message(decoded, valid_command())


def test_array_length_limits_are_inclusive() -> None:
    assert decode(encode(valid_frame(10_000)), Frame).n_ticks == 10_000
    assert decode(encode(valid_frame(1)), Frame).n_ticks == 1


def reject(payload: bytes, expected: type | None, field: str, reason: str, id: str) -> object:
    """One rejection case: the payload, the type asked for, the field the error names, the reason code."""
    return pytest.param(payload, expected, field, reason, id=id)


_lift = valid_frame().lift_m
FRAME_ARRAYS = ("lift_m", "coil1_a", "coil2_a", "supply_pa", "crank_abs_deg", "solenoids")
REJECTIONS = [
    reject(tampered(valid_frame(), version=Frame.VERSION + 1), Frame, "version", "wrong_version", id="wrong-version"),
    reject(tampered(valid_frame(), version=True), Frame, "version", "wrong_version", id="bool-version"),
    reject(tampered(valid_command(), lag_s=float("nan")), EventCommand, "lag_s", "non_finite", id="nan"),
    reject(tampered(valid_command(), ref_lift_m=float("-inf")), EventCommand, "ref_lift_m", "non_finite", id="inf"),
    reject(
        tampered(valid_frame(), lift_m=typed_array(np.where(np.arange(25) == 3, np.inf, _lift))),
        Frame, "lift_m", "non_finite", id="inf-in-array",
    ),
    reject(
        tampered(valid_frame(), crank_abs_deg=typed_array(np.full(25, np.nan))), Frame, "crank_abs_deg", "non_finite",
        id="nan-in-bounded-array",
    ),
    reject(
        tampered(valid_frame(), lift_m=typed_array(_lift.astype(np.float32))), Frame, "lift_m", "wrong_dtype",
        id="wrong-dtype",
    ),
    reject(
        tampered(valid_frame(), lift_m=typed_array(_lift.astype(">f8"))), Frame, "lift_m", "wrong_dtype",
        id="big-endian",
    ),
    reject(tampered(valid_frame(), lift_m=_lift.tolist()), Frame, "lift_m", "wrong_type", id="list-of-floats"),
    reject(
        tampered(valid_frame(), lift_m={**typed_array(_lift), "shape": [5, 5]}), Frame, "lift_m", "wrong_shape",
        id="2d-shape",
    ),
    reject(
        tampered(valid_frame(), lift_m={**typed_array(_lift), "shape": [24]}), Frame, "lift_m", "wrong_shape",
        id="data-size-mismatch",
    ),
    reject(
        tampered(valid_frame(), coil1_a=typed_array(np.zeros(24))), Frame, "coil1_a", "length_mismatch",
        id="frame-lengths-mismatch",
    ),
    reject(encode(valid_frame(10_001)), Frame, "lift_m", "out_of_range", id="frame-too-long"),
    reject(
        tampered(valid_frame(), **{name: typed_array(np.zeros(0, getattr(valid_frame(), name).dtype))
                                   for name in FRAME_ARRAYS}),
        Frame, "lift_m", "out_of_range", id="frame-empty",
    ),
    reject(tampered(valid_command(), lag_s=0.021), EventCommand, "lag_s", "out_of_range", id="lag-too-long"),
    reject(tampered(valid_command(), lag_s=-1e-6), EventCommand, "lag_s", "out_of_range", id="lag-negative"),
    reject(
        tampered(valid_command(), sol1_off_deg=1440.5), EventCommand, "sol1_off_deg", "out_of_range", id="off-angle"
    ),
    reject(tampered(valid_frame(), tick0=True), Frame, "tick0", "wrong_type", id="bool-for-int"),
    reject(tampered(valid_frame(), rpm=False), Frame, "rpm", "wrong_type", id="bool-for-float"),
    reject(tampered(valid_command(), closed_loop=1), EventCommand, "closed_loop", "wrong_type", id="int-for-bool"),
    reject(tampered(valid_frame(), cycle0=2**64 - 1), Frame, "cycle0", "out_of_range", id="beyond-int64"),
    reject(tampered(valid_frame(), rpm=99.0), Frame, "rpm", "out_of_range", id="rpm-low"),
    reject(
        tampered(valid_frame(), crank_abs_deg=typed_array(np.full(25, -0.1))), Frame, "crank_abs_deg",
        "out_of_range", id="crank-negative",
    ),
    reject(tampered(valid_frame(), seq=-1), Frame, "seq", "out_of_range", id="negative-seq"),
    reject(tampered(valid_frame(), sender=None), Frame, "sender", "wrong_type", id="sender-none"),
    reject(tampered(valid_frame(), rpm=...), Frame, "rpm", "missing_field", id="missing-field"),
    reject(tampered(valid_frame(), t_ns=...), Frame, "t_ns", "missing_field", id="missing-header-field"),
    reject(
        tampered(valid_frame(), solenoids=typed_array(np.full(25, 4, np.uint8))), Frame, "solenoids", "out_of_range",
        id="solenoid-bits",
    ),
    reject(
        tampered(valid_frame(), solenoids=typed_array(np.ones(25, np.int8))), Frame, "solenoids", "wrong_dtype",
        id="solenoids-int8",
    ),
    reject(
        tampered(valid_frame(), solenoids=typed_array(np.ones(24, np.uint8))), Frame, "solenoids", "length_mismatch",
        id="frame-solenoids-length",
    ),
    reject(tampered(valid_schedule(), lag_ticks=0), SolenoidSchedule, "lag_ticks", "out_of_range", id="lag-ticks-0"),
    reject(tampered(valid_schedule(), sol1_on_deg=-1.0), SolenoidSchedule, "sol1_on_deg", "out_of_range",
           id="angle-negative"),
    reject(tampered(valid_schedule(), horizon_deg=float("nan")), SolenoidSchedule, "horizon_deg", "non_finite",
           id="horizon-nan"),
    reject(tampered(valid_schedule(), active=1), SolenoidSchedule, "active", "wrong_type", id="active-int"),
    reject(tampered(valid_injection(), quantity=""), Injection, "quantity", "out_of_range", id="empty-quantity"),
    reject(tampered(valid_injection(), quantity="q" * 65), Injection, "quantity", "out_of_range", id="long-quantity"),
    reject(tampered(valid_injection(), ramp_s=-1.0), Injection, "ramp_s", "out_of_range", id="negative-ramp"),
    reject(tampered(valid_injection(), ramp_s=float("inf")), Injection, "ramp_s", "non_finite", id="infinite-ramp"),
    reject(encode(valid_command()), Frame, "schema", "unexpected_schema", id="wrong-expected-schema"),
    reject(tampered(valid_frame(), schema="frame2"), None, "schema", "unknown_schema", id="unknown-schema"),
    reject(tampered(valid_frame(), schema=...), None, "schema", "wrong_type", id="no-schema"),
    reject(msgpack.packb([1, 2, 3]), Frame, "frame", "not_a_map", id="not-a-map"),
    reject(b"\xc1", None, "payload", "not_msgpack", id="not-msgpack"),
    reject(encode(valid_frame()) + b"\x00", Frame, "frame", "not_msgpack", id="trailing-bytes"),
]


@pytest.mark.parametrize(("payload", "expected", "field", "reason"), REJECTIONS)
def test_rejections_name_the_field_and_reason(payload: bytes, expected: type | None, field: str, reason: str) -> None:
    with pytest.raises(DecodeError, match=field) as caught:
        decode(payload, expected)
    assert caught.value.reason == reason
    assert isinstance(caught.value, ValueError)


def test_wrong_expected_schema_names_both_schemas() -> None:
    with pytest.raises(DecodeError, match="event_command") as caught:
        decode(encode(valid_command()), Frame)
    assert "'frame'" in str(caught.value)


def test_decode_refuses_a_non_message_expected_type() -> None:
    with pytest.raises(TypeError):
        decode(encode(valid_frame()), Header)


@given(st.binary())
def test_random_bytes_raise_only_decode_error(data: bytes) -> None:
    try:
        decode(data)
    except DecodeError:
        pass


msgpack_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**63), 2**64 - 1)
    | st.floats()
    | st.text(max_size=8)
    | st.binary(max_size=80),
    lambda children: st.lists(children, max_size=3) | st.dictionaries(st.text(max_size=5), children, max_size=3),
    max_leaves=8,
)
array_like = st.fixed_dictionaries(
    {
        "dtype": st.sampled_from(["<f8", "<i8", "|i1", "<f4", ">f8", 3]),
        "shape": st.lists(st.integers(-2, 70), max_size=2) | msgpack_values,
        "data": st.binary(max_size=600) | msgpack_values,
    }
)


@st.composite
def hostile_payloads(draw: st.DrawFn) -> bytes:
    """Maps that look like messages, with every field drawn from arbitrary msgpack values."""
    spec = draw(st.sampled_from(list(SCHEMAS.values())))
    payload: dict[str, object] = {"schema": spec.schema, "version": draw(st.sampled_from([spec.version, 0, None]))}
    for field in spec.header_fields + spec.body_fields:
        if draw(st.integers(0, 20)):
            payload[field.name] = draw(array_like if field.kind == "array" else msgpack_values)
    return msgpack.packb(payload, use_bin_type=True)


@given(hostile_payloads())
def test_hostile_payloads_raise_only_decode_error(data: bytes) -> None:
    try:
        decode(data)
    except DecodeError:
        pass


@given(payload=st.binary(min_size=1, max_size=8), position=st.integers(0, 10_000))
def test_corrupted_frames_raise_only_decode_error(payload: bytes, position: int) -> None:
    valid = bytearray(encode(valid_frame()))
    start = position % len(valid)
    valid[start : start + len(payload)] = payload
    try:
        decode(bytes(valid), Frame)
    except DecodeError:
        pass


def test_reject_counter_counts_logs_once_and_returns_none(caplog: pytest.LogCaptureFixture) -> None:
    counter = RejectCounter(logging.getLogger("test.cpu2"))
    nan_lag = tampered(valid_command(), lag_s=float("nan"))
    with caplog.at_level(logging.WARNING, logger="test.cpu2"):
        assert counter.decode(nan_lag, EventCommand) is None
        assert counter.decode(nan_lag, EventCommand) is None
        assert counter.decode(b"\xc1", EventCommand) is None
        decoded = counter.decode(encode(valid_command()), EventCommand)
    assert_same_message(decoded, valid_command())
    assert counter.total == 3
    assert counter.by_reason == {"event_command.lag_s: non_finite": 2, "event_command: not_msgpack": 1}
    warnings = [record for record in caplog.records if record.levelno == logging.WARNING]
    assert len(warnings) == 2
    assert "lag_s" in warnings[0].getMessage() and "non_finite" in warnings[0].getMessage()


def test_reject_counter_keys_hold_no_payload_text() -> None:
    counter = RejectCounter()
    for index in range(50):
        counter.decode(tampered(valid_frame(), schema=f"garbage-{index}"))
    assert counter.by_reason == {"schema: unknown_schema": 50}
