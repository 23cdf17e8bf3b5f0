"""Wire format of the messages: msgpack maps with named keys (DESIGN.md "Topics and messages").

A payload is one msgpack map. It holds the header keys ``schema``, ``version``,
``seq``, ``t_ns``, ``sample_t_ns`` and ``sender``, then one key per field of
the message dataclass (``common.messages``), by name. numpy arrays travel as
typed binary, never as lists of numbers::

    {"dtype": "<f8", "shape": [n], "data": <n * 8 bytes, little-endian>}

`decode` is strict: a payload that does not match its schema raises
`DecodeError`, whose message names the schema and the field. Keys the schema
does not know are ignored, so a newer sender may add fields without breaking
an older receiver; anything else that changes the meaning of a field needs a
new ``VERSION``. A service wraps `decode` in a `RejectCounter`, which counts
and logs the rejects and keeps the service running.

The rules live in one table, `SCHEMAS`: each field's kind comes from the
dataclass annotation, its bounds and array dtype from ``_CONSTRAINTS`` below.
Rules that hold for every schema:

- ``int`` fields are msgpack integers (a bool is not an int) within int64.
- ``float`` fields accept msgpack floats and integers and must be finite.
- ``bool`` fields are msgpack booleans; ``str`` fields are UTF-8 strings.
- arrays have exactly the schema's dtype, one dimension and finite values;
  all arrays of one message have the same length.

Decoded arrays are read-only views of the payload bytes.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import operator
import threading
import typing
from collections.abc import Callable
from types import MappingProxyType

import msgpack
import numpy as np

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

_INT64_MIN = -(2**63)
_INT64_MAX = 2**63 - 1
_MAX_REPR_CHARS = 60
_MISSING = object()


class DecodeError(ValueError):
    """A payload does not match its schema.

    Parameters
    ----------
    reason : str
        Short, fixed code for counting: ``not_msgpack``, ``not_a_map``,
        ``unknown_schema``, ``unexpected_schema``, ``wrong_version``,
        ``missing_field``, ``wrong_type``, ``non_finite``, ``out_of_range``,
        ``wrong_dtype``, ``wrong_shape`` or ``length_mismatch``.
    detail : str
        Readable explanation, with the offending value where it helps.
    schema : str
        Schema name, or ``""`` when the payload does not say one.
    field : str
        Field name, or ``""`` when the whole payload is at fault.
    """

    def __init__(self, reason: str, detail: str, schema: str = "", field: str = "") -> None:
        self.reason = reason
        self.detail = detail
        self.schema = schema
        self.field = field
        super().__init__(f"{self.where}: {detail}")

    @property
    def where(self) -> str:
        """``schema.field``, ``schema`` or ``payload``: the part that is at fault."""
        if self.schema and self.field:
            return f"{self.schema}.{self.field}"
        return self.schema or self.field or "payload"

    @property
    def key(self) -> str:
        """Counting key ``"<where>: <reason>"``, e.g. ``"frame.rpm: out_of_range"``."""
        return f"{self.where}: {self.reason}"


@dataclasses.dataclass(frozen=True)
class Constraint:
    """Bounds on one field beyond its kind.

    Parameters
    ----------
    lo, hi : float or None
        Inclusive bounds on the value (on every element of an array).
    hi_open : bool
        Makes ``hi`` exclusive: the value must be below it.
    dtype : str or None
        Exact numpy dtype string of an array field, e.g. ``"<f8"``.
    length : tuple of int or None
        Inclusive bounds on the length of a ``str`` or of an array.
    missing : bool
        For a float: "not measured" is a legal value. NaN travels as nil and
        comes back as NaN; any other non-finite value is still rejected.
    """

    lo: float | None = None
    hi: float | None = None
    hi_open: bool = False
    dtype: str | None = None
    length: tuple[int, int] | None = None
    missing: bool = False


_MAY_BE_MISSING = Constraint(missing=True)


@dataclasses.dataclass(frozen=True)
class FieldSpec:
    """One field of a schema: its name, wire kind and constraint.

    ``kind`` is ``"int"``, ``"float"``, ``"bool"``, ``"str"`` or ``"array"``.
    """

    name: str
    kind: str
    constraint: Constraint
    array_dtype: np.dtype | None = None
    """``constraint.dtype`` as a numpy dtype, for array fields."""


@dataclasses.dataclass(frozen=True)
class MessageSpec:
    """The schema of one message type: header fields, then body fields."""

    message_type: type
    header_fields: tuple[FieldSpec, ...]
    body_fields: tuple[FieldSpec, ...]

    @property
    def schema(self) -> str:
        """Schema name carried on the wire."""
        return self.message_type.SCHEMA

    @property
    def version(self) -> int:
        """Schema version carried on the wire."""
        return self.message_type.VERSION


_FRAME_SAMPLES = (1, 10_000)
_SCHEDULE_EDGES = (0, 64)

_CONSTRAINTS: dict[type, dict[str, Constraint]] = {
    Header: {
        "seq": Constraint(lo=0),
        "sender": Constraint(length=(0, 64)),
    },
    Frame: {
        "rpm": Constraint(lo=100.0, hi=10_000.0),
        "lift_m": Constraint(dtype="<f8", length=_FRAME_SAMPLES),
        "coil1_a": Constraint(dtype="<f8", length=_FRAME_SAMPLES),
        "coil2_a": Constraint(dtype="<f8", length=_FRAME_SAMPLES),
        "supply_pa": Constraint(dtype="<f8", length=_FRAME_SAMPLES),
        "crank_deg": Constraint(dtype="<f8", length=_FRAME_SAMPLES, lo=0.0, hi=720.0, hi_open=True),
    },
    SolenoidSchedule: {
        "edge_tick": Constraint(dtype="<i8", length=_SCHEDULE_EDGES, lo=0),
        "channel": Constraint(dtype="|i1", length=_SCHEDULE_EDGES, lo=1, hi=2),
        "level": Constraint(dtype="|i1", length=_SCHEDULE_EDGES, lo=0, hi=1),
    },
    EventEstimates: {
        "zeta_open_hat": Constraint(lo=0.0, hi=10.0),
        "zeta_close_hat": Constraint(lo=0.0, hi=10.0),
        # an event that did not complete measured nothing
        **{name: _MAY_BE_MISSING for name in ("lift_m", "area_m_s", "open_s", "close_s", "lag_s", "sol1_on_deg",
                                               "supply_pa")},
    },
    EventCommand: {
        "sol1_on_deg": Constraint(lo=-720.0, hi=1440.0),
        "lag_s": Constraint(lo=0.0, hi=0.02),
        "sol1_off_deg": Constraint(lo=-720.0, hi=1440.0),
        # open loop has no reference, error or PI parts
        **{name: _MAY_BE_MISSING for name in ("ref_lift_m", "lift_error_m", "lag_ff_s", "lag_p_s", "lag_i_s")},
    },
    GroundTruth: {
        "interlock_trips": Constraint(lo=0),
        # a valve that never opened has no timings
        **{name: _MAY_BE_MISSING for name in ("open_s", "peak_s", "dwell_s", "close_s", "seat_s", "seat_speed_m_s")},
    },
    Injection: {
        "quantity": Constraint(length=(1, 64)),
        "ramp_s": Constraint(lo=0.0),
    },
    Ack: {
        "request_seq": Constraint(lo=0),
        "request_sender": Constraint(length=(0, 64)),
        "quantity": Constraint(length=(1, 64)),
        "detail": Constraint(length=(0, 1024)),
    },
}
"""Explicit bounds and array dtypes, by message type and field name."""

_KIND_OF_ANNOTATION: dict[object, str] = {
    int: "int",
    float: "float",
    bool: "bool",
    str: "str",
    np.ndarray: "array",
}


def _field_specs(cls: type) -> tuple[FieldSpec, ...]:
    """Derive the field specs of dataclass ``cls`` from its annotations and ``_CONSTRAINTS``."""
    hints = typing.get_type_hints(cls)
    constraints = _CONSTRAINTS.get(cls, {})
    specs = []
    for dataclass_field in dataclasses.fields(cls):
        if dataclass_field.name == "header" or not dataclass_field.metadata.get("wire", True):
            continue
        annotation = hints[dataclass_field.name]
        if annotation not in _KIND_OF_ANNOTATION:
            raise TypeError(f"{cls.__name__}.{dataclass_field.name}: no wire kind for {annotation!r}")
        kind = _KIND_OF_ANNOTATION[annotation]
        constraint = constraints.get(dataclass_field.name, Constraint())
        if (kind == "array") != (constraint.dtype is not None):
            raise TypeError(f"{cls.__name__}.{dataclass_field.name}: a dtype is required for arrays and only for them")
        array_dtype = None if constraint.dtype is None else np.dtype(constraint.dtype)
        specs.append(FieldSpec(dataclass_field.name, kind, constraint, array_dtype))
    unknown = set(constraints) - {spec.name for spec in specs}
    if unknown:
        raise TypeError(f"{cls.__name__}: constraints for unknown fields {sorted(unknown)}")
    return tuple(specs)


_HEADER_FIELDS = _field_specs(Header)

SCHEMAS: MappingProxyType[str, MessageSpec] = MappingProxyType(
    {cls.SCHEMA: MessageSpec(cls, _HEADER_FIELDS, _field_specs(cls)) for cls in MESSAGE_TYPES}
)
"""Every message schema, by schema name: the one table the codec checks against."""

_SPEC_BY_TYPE: dict[type, MessageSpec] = {spec.message_type: spec for spec in SCHEMAS.values()}


# --- encoding -------------------------------------------------------------------------------


def _int_to_wire(spec: FieldSpec, value: object) -> int:
    if isinstance(value, (bool, np.bool_)):
        raise TypeError("expected an int, got a bool")
    return operator.index(value)


def _float_to_wire(spec: FieldSpec, value: object) -> float | None:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise TypeError(f"expected a float, got {type(value).__name__}")
    value = float(value)
    if spec.constraint.missing and math.isnan(value):
        return None
    return value


def _bool_to_wire(spec: FieldSpec, value: object) -> bool:
    if not isinstance(value, (bool, np.bool_)):
        raise TypeError(f"expected a bool, got {type(value).__name__}")
    return bool(value)


def _str_to_wire(spec: FieldSpec, value: object) -> str:
    if not isinstance(value, str):
        raise TypeError(f"expected a str, got {type(value).__name__}")
    return value


def _array_to_wire(spec: FieldSpec, value: object) -> dict[str, object]:
    array = np.asarray(value)
    if array.ndim != 1:
        raise ValueError(f"expected a 1-D array, got shape {array.shape}")
    if array.dtype != spec.array_dtype:
        converted = array.astype(spec.array_dtype)
        if not np.array_equal(converted, array, equal_nan=True):
            raise ValueError(f"{array.dtype} values do not fit {spec.constraint.dtype}")
        array = converted
    return {"dtype": spec.constraint.dtype, "shape": [array.shape[0]], "data": array.tobytes()}


_TO_WIRE: dict[str, Callable[[FieldSpec, object], object]] = {
    "int": _int_to_wire,
    "float": _float_to_wire,
    "bool": _bool_to_wire,
    "str": _str_to_wire,
    "array": _array_to_wire,
}


def encode(msg: object) -> bytes:
    """Encode a message as a msgpack map with named keys.

    Scalars are converted to their wire kind (numpy scalars become Python
    numbers) and arrays to the schema's dtype when that loses nothing.
    Bounds are not checked here: the receiver's `decode` does that.

    Parameters
    ----------
    msg : message dataclass
        An instance of one of ``common.messages.MESSAGE_TYPES``.

    Returns
    -------
    bytes
        The msgpack payload.

    Raises
    ------
    TypeError
        ``msg`` is not a message, or a field has a type that cannot travel as
        its kind (a float in an int field, a bool in a float field, ...).
    ValueError
        An array is not 1-D, or its values do not fit the schema's dtype.
    """
    spec = _SPEC_BY_TYPE.get(type(msg))
    if spec is None:
        raise TypeError(f"not a message type: {type(msg).__name__}")
    payload: dict[str, object] = {"schema": spec.schema, "version": spec.version}
    for source, fields in ((msg.header, spec.header_fields), (msg, spec.body_fields)):
        for field_spec in fields:
            try:
                payload[field_spec.name] = _TO_WIRE[field_spec.kind](field_spec, getattr(source, field_spec.name))
            except (TypeError, ValueError) as exc:
                error_type = TypeError if isinstance(exc, TypeError) else ValueError
                raise error_type(f"cannot encode {spec.schema}.{field_spec.name}: {exc}") from exc
    return msgpack.packb(payload, use_bin_type=True)


# --- decoding -------------------------------------------------------------------------------


def _short(value: object) -> str:
    """``repr`` of a value read from a payload, cut so that a log line stays a line."""
    text = repr(value)
    return text if len(text) <= _MAX_REPR_CHARS else text[: _MAX_REPR_CHARS - 3] + "..."


def _bounds_text(constraint: Constraint) -> str:
    lo = "-inf" if constraint.lo is None else f"{constraint.lo:g}"
    hi = "inf" if constraint.hi is None else f"{constraint.hi:g}"
    return f"[{lo}, {hi}{')' if constraint.hi_open else ']'}"


def _check_scalar_range(schema: str, spec: FieldSpec, value: float) -> None:
    constraint = spec.constraint
    if (
        (constraint.lo is not None and value < constraint.lo)
        or (constraint.hi is not None and (value >= constraint.hi if constraint.hi_open else value > constraint.hi))
    ):
        raise _range_error(schema, spec, value)


def _range_error(schema: str, spec: FieldSpec, value: float) -> DecodeError:
    return DecodeError("out_of_range", f"{value!r} is outside {_bounds_text(spec.constraint)}", schema, spec.name)


def _check_length(schema: str, spec: FieldSpec, length: int) -> None:
    low, high = spec.constraint.length
    if not low <= length <= high:
        raise DecodeError("out_of_range", f"length {length} is outside [{low}, {high}]", schema, spec.name)


def _wrong_type(schema: str, spec: FieldSpec, expected: str, value: object) -> DecodeError:
    return DecodeError("wrong_type", f"expected {expected}, got {type(value).__name__}", schema, spec.name)


def _int_from_wire(schema: str, spec: FieldSpec, value: object) -> int:
    if type(value) is not int:
        raise _wrong_type(schema, spec, "an int", value)
    if not _INT64_MIN <= value <= _INT64_MAX:
        raise DecodeError("out_of_range", f"{value} does not fit int64", schema, spec.name)
    _check_scalar_range(schema, spec, value)
    return value


def _float_from_wire(schema: str, spec: FieldSpec, value: object) -> float:
    value_type = type(value)
    if value is None and spec.constraint.missing:
        return math.nan
    if value_type is int:
        value = float(value)
    elif value_type is not float:
        raise _wrong_type(schema, spec, "a float", value)
    if not math.isfinite(value):
        raise DecodeError("non_finite", f"{value!r} is not finite", schema, spec.name)
    _check_scalar_range(schema, spec, value)
    return value


def _bool_from_wire(schema: str, spec: FieldSpec, value: object) -> bool:
    if type(value) is not bool:
        raise _wrong_type(schema, spec, "a bool", value)
    return value


def _str_from_wire(schema: str, spec: FieldSpec, value: object) -> str:
    if type(value) is not str:
        raise _wrong_type(schema, spec, "a str", value)
    if spec.constraint.length is not None:
        _check_length(schema, spec, len(value))
    return value


def _array_from_wire(schema: str, spec: FieldSpec, value: object) -> np.ndarray:
    if type(value) is not dict:
        raise _wrong_type(schema, spec, "a typed-array map {dtype, shape, data}", value)
    constraint = spec.constraint
    dtype = value.get("dtype")
    if dtype != constraint.dtype:
        raise DecodeError("wrong_dtype", f"dtype {_short(dtype)}, expected {constraint.dtype!r}", schema, spec.name)
    shape = value.get("shape")
    if type(shape) is not list or len(shape) != 1 or type(shape[0]) is not int:
        raise DecodeError("wrong_shape", f"shape {_short(shape)}, expected [length]", schema, spec.name)
    length = shape[0]
    _check_length(schema, spec, length)
    data = value.get("data")
    size_bytes = length * spec.array_dtype.itemsize
    if type(data) is not bytes or len(data) != size_bytes:
        size = f"{len(data)} bytes" if type(data) is bytes else type(data).__name__
        detail = f"data is {size}, shape [{length}] needs {size_bytes} bytes"
        raise DecodeError("wrong_shape", detail, schema, spec.name)
    array = np.frombuffer(data, dtype=spec.array_dtype)
    if length and not _array_values_ok(array, constraint):
        raise _array_value_error(schema, spec, array)
    return array


def _array_values_ok(array: np.ndarray, constraint: Constraint) -> bool:
    """Fast check that ``array`` is finite and within bounds (a NaN fails any bound test)."""
    low, high = constraint.lo, constraint.hi
    if low is not None and not np.minimum.reduce(array) >= low:
        return False
    if high is not None:
        largest = np.maximum.reduce(array)
        if not (largest < high if constraint.hi_open else largest <= high):
            return False
    if array.dtype.kind == "f" and (low is None or high is None):
        return bool(np.logical_and.reduce(np.isfinite(array)))
    return True


def _array_value_error(schema: str, spec: FieldSpec, array: np.ndarray) -> DecodeError:
    """The `DecodeError` that explains why `_array_values_ok` failed."""
    if array.dtype.kind == "f" and not np.isfinite(array).all():
        index = int(np.flatnonzero(~np.isfinite(array))[0])
        return DecodeError("non_finite", f"element {index} is {array[index].item()!r}", schema, spec.name)
    low = spec.constraint.lo
    worst = array.min() if low is not None and array.min() < low else array.max()
    return _range_error(schema, spec, worst.item())


_FROM_WIRE: dict[str, Callable[[str, FieldSpec, object], object]] = {
    "int": _int_from_wire,
    "float": _float_from_wire,
    "bool": _bool_from_wire,
    "str": _str_from_wire,
    "array": _array_from_wire,
}


def _read_fields(payload: dict, schema: str, fields: tuple[FieldSpec, ...]) -> dict[str, object]:
    values: dict[str, object] = {}
    array_length: tuple[str, int] | None = None
    for spec in fields:
        value = payload.get(spec.name, _MISSING)
        if value is _MISSING:
            raise DecodeError("missing_field", "missing field", schema, spec.name)
        value = _FROM_WIRE[spec.kind](schema, spec, value)
        if spec.kind == "array":
            if array_length is None:
                array_length = (spec.name, value.shape[0])
            elif value.shape[0] != array_length[1]:
                first_name, first_length = array_length
                raise DecodeError(
                    "length_mismatch",
                    f"length {value.shape[0]} differs from {first_name} length {first_length}",
                    schema,
                    spec.name,
                )
        values[spec.name] = value
    return values


def decode(data: bytes, expected: type | None = None) -> object:
    """Decode and validate a payload made by `encode`.

    Parameters
    ----------
    data : bytes
        The msgpack payload.
    expected : message type or None
        When given, the payload must carry this type's schema.

    Returns
    -------
    message dataclass
        A new instance of the schema's type; arrays are read-only.

    Raises
    ------
    DecodeError
        The payload is not a msgpack map, names an unknown or unexpected
        schema or another version, lacks a field, or a field has the wrong
        type, dtype or shape, a non-finite number or a value out of range.
    TypeError
        ``expected`` is not a message type (a bug in the caller, not bad input).
    """
    if expected is not None and expected not in _SPEC_BY_TYPE:
        raise TypeError(f"not a message type: {expected!r}")
    expected_schema = "" if expected is None else expected.SCHEMA
    try:
        payload = msgpack.unpackb(data, raw=False)
    except Exception as exc:  # msgpack raises many types on garbage; all mean "not msgpack"
        cause = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
        raise DecodeError("not_msgpack", f"not a msgpack payload ({cause})", expected_schema) from exc
    if type(payload) is not dict:
        raise DecodeError("not_a_map", f"expected a msgpack map, got {type(payload).__name__}", expected_schema)
    schema = payload.get("schema")
    if type(schema) is not str:
        raise DecodeError("wrong_type", f"expected a str, got {type(schema).__name__}", expected_schema, "schema")
    spec = SCHEMAS.get(schema)
    if expected is not None and schema != expected_schema:
        detail = f"got schema {_short(schema)}, expected {expected_schema!r}"
        raise DecodeError("unexpected_schema", detail, expected_schema, "schema")
    if spec is None:
        raise DecodeError("unknown_schema", f"unknown schema {_short(schema)}", field="schema")
    version = payload.get("version")
    if type(version) is not int or version != spec.version:
        raise DecodeError("wrong_version", f"version {_short(version)}, expected {spec.version}", schema, "version")
    header = Header(**_read_fields(payload, schema, spec.header_fields))
    return spec.message_type(header=header, **_read_fields(payload, schema, spec.body_fields))


class RejectCounter:
    """`decode` for a service: bad payloads are counted and logged, never raised.

    Each distinct reject (`DecodeError.key`: schema, field and reason, e.g.
    ``"frame.rpm: out_of_range"``) is logged once at WARNING with its detail;
    later ones are only counted. The keys never hold text from the payload,
    so garbage cannot grow ``by_reason`` without bound. Safe to share between
    the threads that deliver messages.

    Parameters
    ----------
    logger : logging.Logger or None
        Where the first reject of each kind is logged; this module's logger by default.

    Attributes
    ----------
    total : int
        Payloads rejected so far.
    by_reason : dict of str to int
        Rejects counted by `DecodeError.key`.
    """

    def __init__(self, logger: logging.Logger | None = None) -> None:
        self.total = 0
        self.by_reason: dict[str, int] = {}
        self._logger = logging.getLogger(__name__) if logger is None else logger
        self._lock = threading.Lock()

    def decode(self, data: bytes, expected: type | None = None) -> object | None:
        """Decode ``data`` like `decode`; on a `DecodeError` count it and return None.

        Parameters
        ----------
        data : bytes
            The msgpack payload.
        expected : message type or None
            When given, the payload must carry this type's schema.

        Returns
        -------
        message dataclass or None
            The message, or None when the payload was rejected.
        """
        try:
            return decode(data, expected)
        except DecodeError as error:
            with self._lock:
                self.total += 1
                first = error.key not in self.by_reason
                self.by_reason[error.key] = self.by_reason.get(error.key, 0) + 1
            if first:
                self._logger.warning("rejected a message (%s): %s", error.reason, error)
            return None
