"""The JSON the logs carry, both ways: Python values to JSON text and back, NaN/±inf included.

JSON has no NaN/Infinity. The recorder writes a non-finite float as ``null``; when a message held
``±inf`` the string field :data:`NONFINITE_KEY` lists where (``"max_m=inf;pos_ned_m.2=-inf"``), so
:func:`restore_nonfinite` can give the reader the exact values back (``null`` alone means NaN).
Bytes become hex, numpy values lists/numbers, enums their value, dataclasses dicts.
"""

from __future__ import annotations

import dataclasses
import enum
import json
import math
from typing import Any

import numpy as np

try:                                   # faster encoding and decoding (declared dependency; json fallback)
    import orjson as _orjson
except ImportError:  # pragma: no cover
    _orjson = None

__all__ = ["NONFINITE_KEY", "K_NUMBER", "K_BOOL", "K_STRING", "K_ARRAY", "K_OBJECT", "kind",
           "default", "dumps", "dumps_fast", "dumps_marking_nonfinite", "loads", "fast_loads",
           "restore_nonfinite", "as_float", "finite_or_none"]

#: the field that lists where a message held ±inf (written as null)
NONFINITE_KEY = "_nonfinite"

K_NUMBER, K_BOOL, K_STRING, K_ARRAY, K_OBJECT = "number", "boolean", "string", "array", "object"


# ----------------------------------------------------------------------------- writing
def kind(v: Any) -> str | None:
    """JSON type of a Python value as it will be written; None for ``None`` (fits any type)."""
    if v is None:
        return None
    if isinstance(v, bool):
        return K_BOOL
    if isinstance(v, (int, float)):
        return K_NUMBER
    if isinstance(v, str):
        return K_STRING
    if isinstance(v, (list, tuple)):
        return K_ARRAY
    if isinstance(v, dict):
        return K_OBJECT
    if isinstance(v, (bytes, bytearray, memoryview)):
        return K_STRING
    if isinstance(v, enum.Enum):
        return kind(v.value)
    tolist = getattr(v, "tolist", None)     # numpy scalars and arrays
    if tolist is not None:
        return kind(tolist())
    return K_STRING


def default(o: Any) -> Any:
    """``json.dumps`` fallback: bytes as hex, numpy via tolist, enums by value, else str."""
    if isinstance(o, (bytes, bytearray, memoryview)):
        return bytes(o).hex()
    if isinstance(o, enum.Enum):
        return o.value
    tolist = getattr(o, "tolist", None)
    if tolist is not None:
        return tolist()
    if dataclasses.is_dataclass(o) and not isinstance(o, type):
        return {f.name: getattr(o, f.name) for f in dataclasses.fields(o)}
    return str(o)


def _sanitize(v: Any, path: str, infs: list[str]) -> Any:
    """Copy of ``v`` with non-finite floats as None (±inf noted in ``infs``), bytes as hex, lists."""
    if isinstance(v, float):
        if math.isfinite(v):
            return v
        if v != v:
            return None
        infs.append(f"{path}={'inf' if v > 0 else '-inf'}")
        return None
    if isinstance(v, (bool, int, str)) or v is None:
        return v
    if isinstance(v, (list, tuple)):
        return [_sanitize(x, f"{path}.{i}", infs) for i, x in enumerate(v)]
    if isinstance(v, dict):
        return {str(k): _sanitize(x, f"{path}.{k}" if path else str(k), infs) for k, x in v.items()}
    if isinstance(v, (bytes, bytearray, memoryview)):
        return bytes(v).hex()
    if isinstance(v, enum.Enum):
        return _sanitize(v.value, path, infs)
    tolist = getattr(v, "tolist", None)
    if tolist is not None:
        return _sanitize(tolist(), path, infs)
    return default(v)


#: compact JSON text; raises ValueError on a non-finite float
dumps = json.JSONEncoder(allow_nan=False, separators=(",", ":"), default=default).encode


def dumps_fast(fields: dict[str, Any]) -> bytes:
    """``dumps(fields).encode()``, through orjson when it can (same values; the float text may
    differ, e.g. ``1e-5`` for ``1e-05``).

    orjson writes NaN and ±inf as ``null`` without a word, so output containing ``null`` goes the
    standard library's way (which raises ValueError on a non-finite float: the caller then uses
    :func:`dumps_marking_nonfinite`). Whatever orjson refuses (non-str keys, ints beyond 64 bits) too.

    Raises
    ------
    ValueError
        A non-finite float (from ``dumps``).
    TypeError
        Not JSON-encodable at all.
    """
    if _orjson is not None:
        try:
            data = _orjson.dumps(fields, default=default)
        except TypeError:              # (orjson.JSONEncodeError is a TypeError)
            data = b"null"
        if b"null" not in data:
            return data
    return dumps(fields).encode()


def dumps_marking_nonfinite(fields: dict[str, Any]) -> str:
    """``dumps(fields)``; if that meets a non-finite float, the copy with them as ``null`` and,
    when there was ±inf, :data:`NONFINITE_KEY` saying where."""
    try:
        return dumps(fields)
    except ValueError:
        pass
    infs: list[str] = []
    clean_out = {str(k): _sanitize(v, str(k), infs) for k, v in fields.items()}
    if infs:
        clean_out[NONFINITE_KEY] = ";".join(infs)
    return dumps(clean_out)


# ----------------------------------------------------------------------------- reading
#: JSON text -> Python for well-formed input (orjson when installed): the batch decoder's fast path
fast_loads = _orjson.loads if _orjson is not None else json.loads


def loads(data: bytes | str) -> Any:
    """JSON text -> Python (orjson when installed; the stdlib for what orjson refuses, e.g. NaN)."""
    if _orjson is not None:
        try:
            return _orjson.loads(data)
        except _orjson.JSONDecodeError:
            pass
    return json.loads(data)


def restore_nonfinite(d: dict[str, Any]) -> dict[str, Any]:
    """Undo the writer's NaN/Inf mapping in place: :data:`NONFINITE_KEY` lists where ``±inf`` was
    (``a=inf;b.2=-inf``)."""
    spec = d.pop(NONFINITE_KEY, None) if isinstance(d, dict) else None
    if not spec:
        return d
    for item in str(spec).split(";"):
        path, _, val = item.partition("=")
        x = math.inf if val == "inf" else (-math.inf if val == "-inf" else math.nan)
        parts = path.split(".")
        node: Any = d
        try:
            for p in parts[:-1]:
                node = node[int(p)] if isinstance(node, list) else node[p]
            last = parts[-1]
            if isinstance(node, list):
                node[int(last)] = x
            else:
                node[last] = x
        except (KeyError, IndexError, ValueError, TypeError):
            continue
    return d


def as_float(v: Any) -> float:
    """A decoded JSON value as a float: numbers and bools as such, anything else (None, text) NaN."""
    if isinstance(v, bool):
        return float(v)
    if isinstance(v, (int, float)):
        return float(v)
    return math.nan


def finite_or_none(v: Any) -> Any:
    """``v`` with every non-finite float as None and numpy scalars as Python numbers (a report's
    ``--json``: plain JSON, where nothing needs restoring)."""
    if isinstance(v, dict):
        return {str(k): finite_or_none(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [finite_or_none(x) for x in v]
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, (np.floating, np.integer)):
        return finite_or_none(v.item())
    return v
