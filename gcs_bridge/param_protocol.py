"""The MAVLink parameter protocol over the firmware's one parameter table.

Integer parameters travel as PX4 sends them: MAV_PARAM_TYPE_INT32 with the integer's bytes
in the float field (PARAM_ENCODE_BYTEWISE, announced in AUTOPILOT_VERSION). A write is read
by its param_type, as PX4 reads it: INT32 as those bytes, REAL32 as a float, any other type
refused, and so is INT32 for a float parameter (PX4's type mismatch). Writes that carry an
integer parameter as a plain float (a C cast) are recognised: with REAL32 (pymavlink's
param_set_send by default), and with INT32 where the bytes' integer is outside the
parameter's range but the float is an integer. A whole float other than 0 has the bytes of an
integer beyond +-10^9: only SIM_SEED and the CAL_*_ID take such values, and read them bytewise,
as PX4 does.

param_value travels as its four bytes, both ways, never through a Python float: some integers'
bytes are a signalling NaN's (2,139,095,041 to 2,143,289,343, and -8,388,607 to -4,194,305),
which a conversion to float64 would quiet, changing the integer.
"""

from __future__ import annotations

import struct

from firmware_sim.params import ParameterError, ParameterTable, ParamSpec
from gcs_bridge.codec import mavlink

MAV_PARAM_TYPE_INT32 = 6
MAV_PARAM_TYPE_REAL32 = 9
_PARAM_ID_BYTES = 16


def encode_value(spec: ParamSpec, value: float) -> tuple[bytes, int]:
    """A table value -> (PARAM_VALUE.param_value's 4 bytes, param_type)."""
    if spec.is_int:
        return struct.pack("<i", int(value)), MAV_PARAM_TYPE_INT32
    return struct.pack("<f", value), MAV_PARAM_TYPE_REAL32


def decode_value(spec: ParamSpec, value_bytes: bytes, param_type: int) -> float:
    """PARAM_SET.param_value's 4 bytes -> the number meant (bytewise ints, C-cast ints and
    floats); ParameterError for a type PX4 refuses."""
    (as_float,) = struct.unpack("<f", value_bytes)
    if param_type == MAV_PARAM_TYPE_REAL32:
        return as_float
    if param_type != MAV_PARAM_TYPE_INT32:
        raise ParameterError(f"{spec.name}: param type {param_type} unsupported (INT32 6 or REAL32 9)")
    if not spec.is_int:
        raise ParameterError(f"{spec.name}: type mismatch, a float parameter (REAL32 9), not INT32")
    (as_int,) = struct.unpack("<i", value_bytes)
    if spec.min <= as_int <= spec.max or not as_float.is_integer():
        return float(as_int)
    return as_float       # a C cast


class ParamValueMessage(mavlink.MAVLink_param_value_message):
    """PARAM_VALUE packed with param_value's 4 bytes as given (param_value itself, for readers
    of the object, is their float)."""

    def __init__(self, param_id: bytes, value_bytes: bytes, param_type: int, param_count: int,
                 param_index: int) -> None:
        super().__init__(param_id, struct.unpack("<f", value_bytes)[0], param_type, param_count, param_index)
        self._value_bytes = value_bytes

    def pack(self, mav, force_mavlink1: bool = False) -> bytes:
        rest = self.unpacker.pack(0.0, self.param_count, self.param_index, self._param_id_raw, self.param_type)[4:]
        return self._pack(mav, self.crc_extra, self._value_bytes + rest, force_mavlink1=force_mavlink1)


class ParamProtocol:
    """PARAM_VALUE messages for the table, and PARAM_SET applied through the vehicle."""

    def __init__(self, params: ParameterTable, set_parameter) -> None:
        self._params = params
        self._set_parameter = set_parameter       # the vehicle's validating setter
        self._specs = list(params)
        self._index = {spec.name: i for i, spec in enumerate(self._specs)}

    @property
    def count(self) -> int:
        return len(self._specs)

    def index_of(self, param_id: str) -> int | None:
        return self._index.get(_clean_id(param_id))

    def value_message(self, index: int) -> ParamValueMessage:
        spec = self._specs[index]
        value_bytes, param_type = encode_value(spec, self._params[spec.name])
        return ParamValueMessage(spec.name.encode("ascii"), value_bytes, param_type, self.count, index)

    def lookup(self, param_id: str, param_index: int) -> int:
        """PARAM_REQUEST_READ's (id, index) -> index; ParameterError if there is no such parameter."""
        if param_index >= 0:
            if param_index >= self.count:
                raise ParameterError(f"no parameter with index {param_index} (there are {self.count})")
            return param_index
        index = self._index.get(_clean_id(param_id))
        if index is None:
            raise ParameterError(f"unknown parameter {_clean_id(param_id)!r}")
        return index

    def set(self, param_id: str, value_bytes: bytes, param_type: int) -> int:
        """Apply a PARAM_SET (param_value as its 4 bytes); returns the parameter's index. Raises
        ParameterError (with the reason)."""
        name = _clean_id(param_id)
        index = self._index.get(name)
        if index is None:
            raise ParameterError(f"unknown parameter {name!r}")
        spec = self._specs[index]
        self._set_parameter(name, decode_value(spec, value_bytes, param_type))
        return index


def _clean_id(param_id: str | bytes) -> str:
    if isinstance(param_id, bytes):
        param_id = param_id.decode("ascii", errors="replace")
    return param_id[:_PARAM_ID_BYTES].rstrip("\0").strip()
