"""Wire format of the messages: msgpack maps with named keys, decoded and checked by msgspec.

A payload is one msgpack map. It holds the header keys ``schema``, ``version``, ``seq``,
``t_ns``, ``sample_t_ns``, ``sender`` and ``wall_ns``, then one key per field of the
message dataclass (``common.messages``), by name. numpy arrays travel as typed binary,
never as lists of numbers::

    {"dtype": "<f8", "shape": [n], "data": <n * 8 bytes, little-endian>}

Every rule comes from the field declarations in ``common.messages`` (``wire(...)``):
`SCHEMAS` turns each message into a msgspec struct that checks kinds, integer and string
bounds while it decodes (a bool is not an int, an int is a valid float, ints fit int64),
and into a short list of the checks msgspec cannot make (floats finite and within their
bounds, typed arrays: exact dtype, one dimension, length, finite values within bounds,
one length for all arrays of a message).

`decode` is strict: a payload that does not match its schema raises `DecodeError`,
whose message names the schema and the field and whose ``reason`` is a fixed code for
counting. Keys the schema does not know are ignored, so a newer sender may add fields
without breaking an older receiver; anything else that changes the meaning of a field
needs a new ``VERSION``. A service wraps `decode` in a `RejectCounter`, which counts and
logs the rejects and keeps the service running. Decoded arrays are read-only views of
the payload bytes.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import operator
import re
import threading
import typing
from types import MappingProxyType
from typing import Annotated, Any

import msgspec
import numpy as np

from common.messages import MESSAGE_TYPES, Header

_INT64 = (-(2**63), 2**63 - 1)
_MAX_REPR_CHARS = 60
_KINDS = {int: "int", float: "float", bool: "bool", str: "str", np.ndarray: "array"}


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
class FieldSpec:
    """One field of a schema: its name, wire kind and rule (``common.messages.wire``)."""

    name: str
    kind: str
    rule: MappingProxyType
    array_dtype: np.dtype | None = None


@dataclasses.dataclass(frozen=True)
class MessageSpec:
    """The schema of one message type: header fields, body fields, and its msgspec decoder."""

    message_type: type
    header_fields: tuple[FieldSpec, ...]
    body_fields: tuple[FieldSpec, ...]
    decoder: msgspec.msgpack.Decoder

    @property
    def schema(self) -> str:
        """Schema name carried on the wire."""
        return self.message_type.SCHEMA

    @property
    def version(self) -> int:
        """Schema version carried on the wire."""
        return self.message_type.VERSION


class _TypedArray(msgspec.Struct):
    """An array on the wire."""

    dtype: str
    shape: list[int]
    data: bytes


def _field_specs(cls: type) -> tuple[FieldSpec, ...]:
    """The wire fields of dataclass ``cls``, from its declarations."""
    hints = typing.get_type_hints(cls)
    specs = []
    for declared in dataclasses.fields(cls):
        rule = declared.metadata.get("wire")
        if rule is None:
            continue  # the header, or a field that is never sent
        kind = _KINDS[hints[declared.name]]
        if (kind == "array") != (rule["dtype"] is not None):
            raise TypeError(f"{cls.__name__}.{declared.name}: a dtype is required for arrays and only for them")
        array_dtype = np.dtype(rule["dtype"]) if rule["dtype"] else None
        specs.append(FieldSpec(declared.name, kind, MappingProxyType(rule), array_dtype))
    return tuple(specs)


def _wire_type(spec: FieldSpec) -> Any:
    """The type msgspec decodes a field as, with the bounds it checks itself."""
    rule = spec.rule
    if spec.kind == "int":
        low = _INT64[0] if rule["lo"] is None else max(int(rule["lo"]), _INT64[0])
        high = _INT64[1] if rule["hi"] is None else min(int(rule["hi"]), _INT64[1])
        return Annotated[int, msgspec.Meta(ge=low, le=high)]
    if spec.kind == "str" and rule["length"] is not None:
        return Annotated[str, msgspec.Meta(min_length=rule["length"][0], max_length=rule["length"][1])]
    if spec.kind == "float":
        return float | None if rule["missing"] else float  # finite and bounds: checked after
    return {"str": str, "bool": bool, "array": _TypedArray}[spec.kind]


_HEADER_FIELDS = _field_specs(Header)


def _message_spec(cls: type) -> MessageSpec:
    body = _field_specs(cls)
    fields = [(spec.name, _wire_type(spec)) for spec in _HEADER_FIELDS + body]
    # the schema is the struct's tag: a payload of another schema is refused while decoding
    struct = msgspec.defstruct(f"{cls.__name__}Wire", [("version", Any), *fields], tag_field="schema",
                               tag=cls.SCHEMA)
    return MessageSpec(cls, _HEADER_FIELDS, body, msgspec.msgpack.Decoder(struct))


SCHEMAS: MappingProxyType[str, MessageSpec] = MappingProxyType(
    {cls.SCHEMA: _message_spec(cls) for cls in MESSAGE_TYPES})
"""Every message schema, by schema name: the one table the codec checks against."""

_SPEC_BY_TYPE: dict[type, MessageSpec] = {spec.message_type: spec for spec in SCHEMAS.values()}
_ANY_MESSAGE = msgspec.msgpack.Decoder(typing.Union[tuple(spec.decoder.type for spec in SCHEMAS.values())])
"""Decodes a payload of any schema: msgspec picks the struct by the ``schema`` tag."""
_PEEK = msgspec.msgpack.Decoder()


# --- encoding -------------------------------------------------------------------------------


def _float_to_wire(spec: FieldSpec, value: object) -> float | None:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise TypeError(f"expected a float, got {type(value).__name__}")
    value = float(value)
    return None if spec.rule["missing"] and math.isnan(value) else value


def _int_to_wire(spec: FieldSpec, value: object) -> int:
    if isinstance(value, (bool, np.bool_)):
        raise TypeError("expected an int, got a bool")
    return operator.index(value)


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
            raise ValueError(f"{array.dtype} values do not fit {spec.rule['dtype']}")
        array = converted
    return {"dtype": spec.rule["dtype"], "shape": [array.shape[0]], "data": array.tobytes()}


_TO_WIRE = {"int": _int_to_wire, "float": _float_to_wire, "bool": _bool_to_wire, "str": _str_to_wire,
            "array": _array_to_wire}
_ENCODER = msgspec.msgpack.Encoder()


def encode(msg: object) -> bytes:
    """Encode a message as a msgpack map with named keys.

    Scalars are converted to their wire kind (numpy scalars become Python numbers) and
    arrays to the schema's dtype when that loses nothing. Bounds are not checked here:
    the receiver's `decode` does that.

    Raises
    ------
    TypeError
        ``msg`` is not a message, or a field has a type that cannot travel as its kind
        (a float in an int field, a bool in a float field, ...).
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
    return _ENCODER.encode(payload)


# --- decoding -------------------------------------------------------------------------------


def _short(value: object) -> str:
    """``repr`` of a value read from a payload, cut so that a log line stays a line."""
    text = repr(value)
    return text if len(text) <= _MAX_REPR_CHARS else text[: _MAX_REPR_CHARS - 3] + "..."


def _bounds_text(rule: MappingProxyType) -> str:
    lo = "-inf" if rule["lo"] is None else f"{rule['lo']:g}"
    hi = "inf" if rule["hi"] is None else f"{rule['hi']:g}"
    return f"[{lo}, {hi}{')' if rule['hi_open'] else ']'}"


def _within(rule: MappingProxyType, low: float, high: float) -> bool:
    """Whether the range [low, high] of a value (or of an array's values) meets the rule's bounds."""
    if rule["lo"] is not None and not low >= rule["lo"]:
        return False
    return rule["hi"] is None or (high < rule["hi"] if rule["hi_open"] else high <= rule["hi"])


def _check_float(schema: str, spec: FieldSpec, value: float | None) -> float:
    if value is None:
        return math.nan  # "not measured" (msgspec let nil through only where the rule allows it)
    if not math.isfinite(value):
        raise DecodeError("non_finite", f"{value!r} is not finite", schema, spec.name)
    if not _within(spec.rule, value, value):
        raise DecodeError("out_of_range", f"{value!r} is outside {_bounds_text(spec.rule)}", schema, spec.name)
    return value


def _check_array(schema: str, spec: FieldSpec, value: _TypedArray) -> np.ndarray:
    rule = spec.rule
    if value.dtype != rule["dtype"]:
        raise DecodeError("wrong_dtype", f"dtype {_short(value.dtype)}, expected {rule['dtype']!r}", schema,
                          spec.name)
    if len(value.shape) != 1:
        raise DecodeError("wrong_shape", f"shape {_short(value.shape)}, expected [length]", schema, spec.name)
    length = value.shape[0]
    low, high = rule["length"]
    if not low <= length <= high:
        raise DecodeError("out_of_range", f"length {length} is outside [{low}, {high}]", schema, spec.name)
    size_bytes = length * spec.array_dtype.itemsize
    if len(value.data) != size_bytes:
        detail = f"data is {len(value.data)} bytes, shape [{length}] needs {size_bytes} bytes"
        raise DecodeError("wrong_shape", detail, schema, spec.name)
    array = np.frombuffer(value.data, dtype=spec.array_dtype)
    if length:
        low_value, high_value = np.minimum.reduce(array), np.maximum.reduce(array)
        # np.minimum and np.maximum carry a NaN through, and an infinity is an extreme
        if not _within(rule, low_value, high_value) or (
                array.dtype.kind == "f" and not (np.isfinite(low_value) and np.isfinite(high_value))):
            raise _array_value_error(schema, spec, array)
    return array


def _array_value_error(schema: str, spec: FieldSpec, array: np.ndarray) -> DecodeError:
    """The `DecodeError` that explains why an array's values were refused."""
    if array.dtype.kind == "f" and not np.isfinite(array).all():
        index = int(np.flatnonzero(~np.isfinite(array))[0])
        return DecodeError("non_finite", f"element {index} is {array[index].item()!r}", schema, spec.name)
    low = spec.rule["lo"]
    worst = array.min() if low is not None and array.min() < low else array.max()
    return DecodeError("out_of_range", f"{worst.item()!r} is outside {_bounds_text(spec.rule)}", schema, spec.name)


_AT = re.compile(r" - at `\$\.?([A-Za-z0-9_]*)")


def _from_validation(error: msgspec.ValidationError, spec: MessageSpec) -> DecodeError:
    """Our reason code and field for what msgspec refused."""
    text = str(error)
    located = _AT.search(text)
    path = located[1] if located else ""
    missing = re.match(r"Object missing required field `(\w+)`", text)
    kinds = {f.name: f.kind for f in spec.header_fields + spec.body_fields}
    if missing and not path:
        return DecodeError("missing_field", "missing field", spec.schema, missing[1])
    if path in kinds and kinds[path] == "array":
        got = re.match(r"Expected `object`, got `(\w+)`", text)
        if got:
            return DecodeError("wrong_type", f"expected a typed-array map {{dtype, shape, data}}, got {got[1]}",
                               spec.schema, path)
        return DecodeError("wrong_dtype" if ".dtype" in text else "wrong_shape", _plain(text), spec.schema, path)
    if path == "version":
        return DecodeError("wrong_version", f"version {_plain(text)}, expected {spec.version}", spec.schema, path)
    if text.startswith("Expected `object`"):
        return DecodeError("not_a_map", f"expected a msgpack map ({_plain(text)})", spec.schema)
    reason = "wrong_type" if re.match(r"Expected `\w+( \| \w+)*`, got", text) else "out_of_range"
    return DecodeError(reason, _plain(text), spec.schema, path)


def _plain(text: str) -> str:
    """msgspec's message without its path and backticks."""
    return _AT.sub("", text).replace("`", "").split(" - at ")[0]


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
        The payload is not a msgpack map, names an unknown or unexpected schema or
        another version, lacks a field, or a field has the wrong type, dtype or shape,
        a non-finite number or a value out of range.
    TypeError
        ``expected`` is not a message type (a bug in the caller, not bad input).
    """
    if expected is not None and expected not in _SPEC_BY_TYPE:
        raise TypeError(f"not a message type: {expected!r}")
    expected_schema = "" if expected is None else expected.SCHEMA
    try:
        wire = (_ANY_MESSAGE if expected is None else _SPEC_BY_TYPE[expected].decoder).decode(data)
    except msgspec.ValidationError as error:
        raise _from_validation(error, _spec_of(data, expected_schema)) from None
    except msgspec.DecodeError as error:
        raise DecodeError("not_msgpack", f"not a msgpack payload ({error})", expected_schema) from None
    spec = SCHEMAS[type(wire).__struct_config__.tag]
    if type(wire.version) is not int or wire.version != spec.version:
        raise DecodeError("wrong_version", f"version {_short(wire.version)}, expected {spec.version}", spec.schema,
                          "version")
    return spec.message_type(header=Header(**_values(wire, spec.schema, spec.header_fields)),
                             **_values(wire, spec.schema, spec.body_fields))


def _spec_of(data: bytes, expected_schema: str) -> MessageSpec:
    """The spec of a payload msgspec refused: the one its ``schema`` names (and the caller
    expects); a `DecodeError` if the payload names none, or another."""
    try:
        payload = _PEEK.decode(data)
    except msgspec.DecodeError as error:  # msgspec refused a value before it reached the garbage
        raise DecodeError("not_msgpack", f"not a msgpack payload ({error})", expected_schema) from None
    if type(payload) is not dict:
        raise DecodeError("not_a_map", f"expected a msgpack map, got {type(payload).__name__}", expected_schema)
    schema = payload.get("schema")
    if type(schema) is not str:
        raise DecodeError("wrong_type", f"expected a str, got {type(schema).__name__}", expected_schema, "schema")
    if expected_schema and schema != expected_schema:
        detail = f"got schema {_short(schema)}, expected {expected_schema!r}"
        raise DecodeError("unexpected_schema", detail, expected_schema, "schema")
    if schema not in SCHEMAS:
        raise DecodeError("unknown_schema", f"unknown schema {_short(schema)}", field="schema")
    return SCHEMAS[schema]


def _values(wire: msgspec.Struct, schema: str, fields: tuple[FieldSpec, ...]) -> dict[str, object]:
    """The checked field values of a decoded struct, for the message dataclass."""
    values: dict[str, object] = {}
    first_array: tuple[str, int] | None = None
    for spec in fields:
        value = getattr(wire, spec.name)
        if spec.kind == "float":
            value = _check_float(schema, spec, value)
        elif spec.kind == "array":
            value = _check_array(schema, spec, value)
            if first_array is None:
                first_array = (spec.name, value.shape[0])
            elif value.shape[0] != first_array[1]:
                detail = f"length {value.shape[0]} differs from {first_array[0]} length {first_array[1]}"
                raise DecodeError("length_mismatch", detail, schema, spec.name)
        values[spec.name] = value
    return values


class RejectCounter:
    """`decode` for a service: bad payloads are counted and logged, never raised.

    Each distinct reject (`DecodeError.key`: schema, field and reason, e.g.
    ``"frame.rpm: out_of_range"``) is logged once at WARNING with its detail;
    later ones are only counted. The keys never hold text from the payload,
    so garbage cannot grow ``by_reason`` without bound. Safe to share between
    the threads that deliver messages.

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
        """Decode ``data`` like `decode`; on a `DecodeError` count it and return None."""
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
