"""MAVLink parameter value encoding (PX4 byte-wise) and the ``.params`` file names the companion uses.

Parameter values on the wire (``PARAM_SET.param_value`` / ``PARAM_VALUE.param_value``, a float32):
PX4 uses *byte-wise* encoding (``MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE``): the 4 bytes of an
INT32 are copied into the float unchanged, so 102 travels as the denormal float 1.43e-43, not as
102.0. See :func:`encode_param_float` / :func:`decode_param_float`.

The ``.params`` file format itself is :mod:`mavcommon.params_file` (the SITL reads it too); its
names are re-exported here so the companion has one module for parameters.
"""

from __future__ import annotations

import math
import struct

from companion.errors import ConfigError
from mavcommon.params_file import (DEFAULT_HEADER, FLOAT32_MAX, INT_TYPES, MAV_PARAM_TYPE_INT8,
                                   MAV_PARAM_TYPE_INT16, MAV_PARAM_TYPE_INT32, MAV_PARAM_TYPE_INT64,
                                   MAV_PARAM_TYPE_REAL32, MAV_PARAM_TYPE_REAL64,
                                   MAV_PARAM_TYPE_UINT8, MAV_PARAM_TYPE_UINT16,
                                   MAV_PARAM_TYPE_UINT32, MAV_PARAM_TYPE_UINT64, PARAM_NAME_MAX_LEN,
                                   PARAM_TYPE_NAMES, ParamEntry, ParamFileError, format_params,
                                   load_params_files, parse_params_file, parse_params_text,
                                   to_float32)

__all__ = [
    "MAV_PARAM_TYPE_UINT8", "MAV_PARAM_TYPE_INT8", "MAV_PARAM_TYPE_UINT16", "MAV_PARAM_TYPE_INT16",
    "MAV_PARAM_TYPE_UINT32", "MAV_PARAM_TYPE_INT32", "MAV_PARAM_TYPE_UINT64", "MAV_PARAM_TYPE_INT64",
    "MAV_PARAM_TYPE_REAL32", "MAV_PARAM_TYPE_REAL64", "PARAM_TYPE_NAMES", "PARAM_NAME_MAX_LEN",
    "ParamEntry", "ParamFileError", "parse_params_text", "parse_params_file", "load_params_files",
    "format_params", "encode_param_float", "decode_param_float", "DEFAULT_HEADER",
]


def _check_type(ptype: int) -> None:
    if isinstance(ptype, bool) or ptype not in PARAM_TYPE_NAMES:
        raise ConfigError(f"unknown MAV_PARAM_TYPE {ptype!r} (expected 1..10)")


def encode_param_float(value: int | float, type: int) -> float:  # noqa: A002 - MAVLink's name
    """Value for ``PARAM_SET.param_value`` / ``PARAM_VALUE.param_value`` (byte-wise, as PX4).

    Integer types: the little-endian bytes of the value are copied into the float32 (zero padded
    for 8/16-bit types), e.g. INT32 102 -> 1.43e-43. REAL32: the value rounded to float32.

    Parameters
    ----------
    value : int or float
    type : int
        ``MAV_PARAM_TYPE``.

    Returns
    -------
    float
        A Python float that is exactly a float32.

    Raises
    ------
    ConfigError
        Unknown type; 64-bit types (do not fit the 4-byte field); integer out of range or not an
        integer; non-finite or float32-overflowing REAL32; or an integer whose bit pattern is a
        *signalling* NaN (INT32 2139095041..2143289343 and -8388607..-4194305): a Python float
        (hence pymavlink) cannot carry those bits unchanged, the FPU quietens them.
    """
    _check_type(type)
    tname = PARAM_TYPE_NAMES[type]
    if type in (MAV_PARAM_TYPE_UINT64, MAV_PARAM_TYPE_INT64, MAV_PARAM_TYPE_REAL64):
        raise ConfigError(f"{tname} does not fit the 4-byte MAVLink param_value")
    if type == MAV_PARAM_TYPE_REAL32:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"REAL32 value must be a number, got {value!r}")
        fv = float(value)
        if not math.isfinite(fv) or abs(fv) > FLOAT32_MAX:
            raise ConfigError(f"REAL32 value must be finite and fit in a float32, got {value!r}")
        return to_float32(fv)
    lo, hi, code = INT_TYPES[type]
    if isinstance(value, float) and value.is_integer():
        value = int(value)
    if isinstance(value, bool) or not isinstance(value, int):
        raise ConfigError(f"{tname} value must be an integer, got {value!r}")
    if not lo <= value <= hi:
        raise ConfigError(f"{tname} value out of range {lo}..{hi}: {value}")
    assert code is not None
    raw = struct.pack(code, value).ljust(4, b"\x00")
    bits = struct.unpack("<I", raw)[0]
    if (bits & 0x7FC00000) == 0x7F800000 and (bits & 0x003FFFFF):
        raise ConfigError(f"{tname} value {value} (0x{bits:08X}) is a signalling-NaN bit pattern "
                          "that a Python float cannot carry byte-wise")
    return struct.unpack("<f", raw)[0]


def decode_param_float(f: float, type: int) -> int | float:  # noqa: A002 - MAVLink's name
    """Inverse of :func:`encode_param_float`: ``param_value`` as received -> parameter value.

    Integer types: reinterpret the float32's bytes (8/16-bit types use the low bytes). REAL32:
    ``float(f)`` rounded to float32.

    Raises
    ------
    ConfigError
        Unknown type or a 64-bit type.
    """
    _check_type(type)
    tname = PARAM_TYPE_NAMES[type]
    if type in (MAV_PARAM_TYPE_UINT64, MAV_PARAM_TYPE_INT64, MAV_PARAM_TYPE_REAL64):
        raise ConfigError(f"{tname} does not fit the 4-byte MAVLink param_value")
    try:
        raw = struct.pack("<f", float(f))
    except OverflowError:
        raise ConfigError(f"param_value {f!r} does not fit in a float32") from None
    if type == MAV_PARAM_TYPE_REAL32:
        return struct.unpack("<f", raw)[0]
    _, _, code = INT_TYPES[type]
    assert code is not None
    size = struct.calcsize(code)
    return struct.unpack(code, raw[:size])[0]
