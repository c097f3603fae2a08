"""QGroundControl / PX4 ``.params`` text files: parse, merge and write.

Both ends read these files: the companion's ``params`` command checks / applies them over MAVLink,
the SITL's parameter store loads them at start. Pure: no I/O beyond reading a file in
:func:`parse_params_file` / :func:`load_params_files`.

File format (QGC "Parameter File Format", also written by PX4's ``Tools/process_sensor_caldata.py``)::

    # Onboard parameters for Vehicle 1
    #
    # Vehicle-Id Component-Id Name Value Type
    1	1	COM_OF_LOSS_T	0.5	9
    1	1	MAV_1_CONFIG	102	6

One row per parameter: system id, component id (1 = autopilot), name (at most 16 characters),
value, ``MAV_PARAM_TYPE`` code. Lines whose first non-blank character is ``#`` and blank lines are
ignored. QGC itself only accepts single tabs between columns and no trailing comments; this parser
also accepts runs of spaces/tabs, but :func:`format_params` always writes single tabs so that QGC
can load what it writes.
"""

from __future__ import annotations

import math
import os
import re
import struct
from collections.abc import Iterable
from dataclasses import dataclass

from mavcommon.errors import ConfigError

__all__ = [
    "MAV_PARAM_TYPE_UINT8", "MAV_PARAM_TYPE_INT8", "MAV_PARAM_TYPE_UINT16", "MAV_PARAM_TYPE_INT16",
    "MAV_PARAM_TYPE_UINT32", "MAV_PARAM_TYPE_INT32", "MAV_PARAM_TYPE_UINT64", "MAV_PARAM_TYPE_INT64",
    "MAV_PARAM_TYPE_REAL32", "MAV_PARAM_TYPE_REAL64", "PARAM_TYPE_NAMES", "PARAM_NAME_MAX_LEN",
    "ParamEntry", "ParamFileError", "parse_params_text", "parse_params_file", "load_params_files",
    "format_params", "DEFAULT_HEADER", "INT_TYPES", "FLOAT32_MAX", "to_float32",
]

# MAV_PARAM_TYPE (mavlink common.xml). PX4 only uses INT32 and REAL32.
MAV_PARAM_TYPE_UINT8 = 1
MAV_PARAM_TYPE_INT8 = 2
MAV_PARAM_TYPE_UINT16 = 3
MAV_PARAM_TYPE_INT16 = 4
MAV_PARAM_TYPE_UINT32 = 5
MAV_PARAM_TYPE_INT32 = 6
MAV_PARAM_TYPE_UINT64 = 7
MAV_PARAM_TYPE_INT64 = 8
MAV_PARAM_TYPE_REAL32 = 9
MAV_PARAM_TYPE_REAL64 = 10

PARAM_TYPE_NAMES: dict[int, str] = {
    1: "UINT8", 2: "INT8", 3: "UINT16", 4: "INT16", 5: "UINT32",
    6: "INT32", 7: "UINT64", 8: "INT64", 9: "REAL32", 10: "REAL64",
}

#: MAVLink ``param_id`` is ``char[16]`` (not NUL-terminated when all 16 are used).
PARAM_NAME_MAX_LEN = 16

#: integer types: (min, max, struct code for the byte-wise 4-byte encoding or None if > 4 bytes)
INT_TYPES: dict[int, tuple[int, int, str | None]] = {
    MAV_PARAM_TYPE_UINT8: (0, 2**8 - 1, "<B"),
    MAV_PARAM_TYPE_INT8: (-(2**7), 2**7 - 1, "<b"),
    MAV_PARAM_TYPE_UINT16: (0, 2**16 - 1, "<H"),
    MAV_PARAM_TYPE_INT16: (-(2**15), 2**15 - 1, "<h"),
    MAV_PARAM_TYPE_UINT32: (0, 2**32 - 1, "<I"),
    MAV_PARAM_TYPE_INT32: (-(2**31), 2**31 - 1, "<i"),
    MAV_PARAM_TYPE_UINT64: (0, 2**64 - 1, None),
    MAV_PARAM_TYPE_INT64: (-(2**63), 2**63 - 1, None),
}
FLOAT32_MAX = 3.4028234663852886e38

_NAME_RE = re.compile(r"[A-Za-z][A-Za-z0-9_]*", re.ASCII)
_INT_RE = re.compile(r"[+-]?[0-9]+", re.ASCII)
_FLOAT_RE = re.compile(r"[+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?", re.ASCII)
_SPLIT_RE = re.compile(r"[ \t]+")

DEFAULT_HEADER = "Onboard parameters for Vehicle 1\n\nVehicle-Id Component-Id Name Value Type"


class ParamFileError(ConfigError):
    """A ``.params`` file (or a parameter entry) is malformed.

    The message is ``"FILE:LINE: what is wrong"``; ``source``, ``line`` and ``what`` are kept as
    attributes. ``line`` is 1-based (0 = not from a file line).
    """

    def __init__(self, what: str, source: str = "<string>", line: int = 0) -> None:
        self.what = what
        self.source = source
        self.line = line
        super().__init__(f"{source}:{line}: {what}")

    def __reduce__(self):  # keep pickling (multiprocessing, pytest-xdist) working
        return (type(self), (self.what, self.source, self.line))


@dataclass(frozen=True, slots=True)
class ParamEntry:
    """One parameter row.

    Parameters
    ----------
    sysid, compid : int
        MAVLink system / component id, 0..255 (PX4 autopilot: 1 / 1).
    name : str
        ASCII ``[A-Za-z][A-Za-z0-9_]*``, at most 16 characters.
    value : int or float
        ``int`` for the integer types, ``float`` (finite) for REAL32/REAL64; range-checked per type.
    type : int
        ``MAV_PARAM_TYPE`` code 1..10.
    line : int
        1-based line in ``source`` (0 if not read from a file).
    source : str
        File path the entry was read from.

    Raises
    ------
    ParamFileError
        If any field is invalid (message ``source:line: ...``).
    """

    sysid: int
    compid: int
    name: str
    value: int | float
    type: int
    line: int = 0
    source: str = "<string>"

    def __post_init__(self) -> None:
        def fail(what: str) -> None:
            raise ParamFileError(what, self.source, self.line)

        for field, v in (("vehicle id", self.sysid), ("component id", self.compid)):
            if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= 255:
                fail(f"{field} must be an integer 0..255, got {v!r}")
        if not isinstance(self.name, str) or not self.name:
            fail(f"parameter name must be a non-empty string, got {self.name!r}")
        if len(self.name) > PARAM_NAME_MAX_LEN:
            fail(f"parameter name {self.name!r} is {len(self.name)} characters long, "
                 f"at most {PARAM_NAME_MAX_LEN} allowed")
        if not _NAME_RE.fullmatch(self.name):
            fail(f"parameter name {self.name!r} has characters other than A-Z a-z 0-9 _ "
                 "(or does not start with a letter)")
        if isinstance(self.type, bool) or not isinstance(self.type, int) \
                or self.type not in PARAM_TYPE_NAMES:
            fail(f"unknown MAV_PARAM_TYPE {self.type!r} for {self.name} (expected 1..10; PX4 uses "
                 "6 INT32 and 9 REAL32)")
        tname = PARAM_TYPE_NAMES[self.type]
        v = self.value
        if self.type in INT_TYPES:
            lo, hi, _ = INT_TYPES[self.type]
            if isinstance(v, bool) or not isinstance(v, int):
                fail(f"{tname} value of {self.name} must be an integer, got {v!r}")
            if not lo <= v <= hi:
                fail(f"{tname} value of {self.name} out of range {lo}..{hi}: {v}")
        else:
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                fail(f"{tname} value of {self.name} must be a number, got {v!r}")
            fv = float(v)
            if not math.isfinite(fv):
                fail(f"{tname} value of {self.name} is not finite: {v!r}")
            if self.type == MAV_PARAM_TYPE_REAL32 and abs(fv) > FLOAT32_MAX:
                fail(f"REAL32 value of {self.name} does not fit in a float32: {v!r}")
            object.__setattr__(self, "value", fv)

    def same_setting(self, other: ParamEntry) -> bool:
        """True if ``other`` sets the same type and value (REAL32 compared as float32)."""
        if self.type != other.type:
            return False
        if self.type == MAV_PARAM_TYPE_REAL32:
            return to_float32(float(self.value)) == to_float32(float(other.value))
        return self.value == other.value


def to_float32(x: float) -> float:
    """``x`` rounded to the nearest float32 (as a Python float)."""
    return struct.unpack("<f", struct.pack("<f", x))[0]


def _parse_value(text: str, ptype: int, name: str, source: str, line: int) -> int | float:
    tname = PARAM_TYPE_NAMES[ptype]
    if ptype in INT_TYPES:
        if _INT_RE.fullmatch(text):
            return int(text)
        if _FLOAT_RE.fullmatch(text) or text.lower().lstrip("+-") in ("nan", "inf", "infinity"):
            raise ParamFileError(f"{tname} value of {name} is not an integer: {text!r}", source, line)
        raise ParamFileError(f"value of {name} is not a number: {text!r}", source, line)
    if text.lower().lstrip("+-") in ("nan", "inf", "infinity"):
        raise ParamFileError(f"{tname} value of {name} is not finite: {text!r}", source, line)
    if not _FLOAT_RE.fullmatch(text):
        raise ParamFileError(f"value of {name} is not a number: {text!r}", source, line)
    value = float(text)
    if not math.isfinite(value):  # e.g. 1e999
        raise ParamFileError(f"{tname} value of {name} is not finite: {text!r}", source, line)
    return value


def parse_params_text(text: str, source: str = "<string>") -> list[ParamEntry]:
    """Parse the text of a ``.params`` file.

    Parameters
    ----------
    text : str
        File contents. ``\\n`` or ``\\r\\n`` line ends.
    source : str
        Name used in error messages and stored in each entry.

    Returns
    -------
    list of ParamEntry
        In file order.

    Raises
    ------
    ParamFileError
        ``"source:line: ..."`` for a row without exactly 5 columns, non-numeric ids or value, an
        unknown type code, an integer-typed value that is not an integer or out of range, a
        non-finite value, a bad or too long name, or a name given twice in the file.
    """
    entries: list[ParamEntry] = []
    seen: dict[str, int] = {}
    for lineno, raw in enumerate(text.split("\n"), start=1):
        line = raw.strip(" \t\r")
        if not line or line.startswith("#"):
            continue
        cols = _SPLIT_RE.split(line)
        if len(cols) != 5:
            raise ParamFileError(
                f"expected 5 columns (vehicle-id component-id name value type), got {len(cols)}: "
                f"{line[:80]!r}", source, lineno)
        sys_t, comp_t, name, value_t, type_t = cols
        ids = []
        for what, t in (("vehicle id", sys_t), ("component id", comp_t)):
            if not _INT_RE.fullmatch(t):
                raise ParamFileError(f"{what} is not an integer: {t!r}", source, lineno)
            ids.append(int(t))
        if not _INT_RE.fullmatch(type_t):
            raise ParamFileError(f"type of {name} is not an integer MAV_PARAM_TYPE: {type_t!r}",
                                 source, lineno)
        ptype = int(type_t)
        if ptype not in PARAM_TYPE_NAMES:
            raise ParamFileError(f"unknown MAV_PARAM_TYPE {ptype} for {name} (expected 1..10; PX4 "
                                 "uses 6 INT32 and 9 REAL32)", source, lineno)
        value = _parse_value(value_t, ptype, name, source, lineno)
        entry = ParamEntry(ids[0], ids[1], name, value, ptype, lineno, source)
        if name in seen:
            raise ParamFileError(f"duplicate parameter {name} (first at line {seen[name]})",
                                 source, lineno)
        seen[name] = lineno
        entries.append(entry)
    return entries


def parse_params_file(path: str | os.PathLike[str]) -> list[ParamEntry]:
    """Read and parse one ``.params`` file (UTF-8, optional BOM).

    Raises
    ------
    ParamFileError
        Malformed content, or bytes that are not UTF-8 (line of the first bad byte).
    OSError
        The file cannot be read.
    """
    source = os.fspath(path)
    with open(source, "rb") as f:
        data = f.read()
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = data[:exc.start].count(b"\n") + 1
        raise ParamFileError(f"not UTF-8 text ({exc.reason} at byte {exc.start})", source,
                             line) from None
    return parse_params_text(text, source)


def load_params_files(paths: Iterable[str | os.PathLike[str]] | str | os.PathLike[str]
                      ) -> dict[str, ParamEntry]:
    """Parse several files and merge them by parameter name (first file's order first).

    A name set in several files is fine if type and value agree (REAL32 compared as float32); the
    first entry is kept.

    Raises
    ------
    ParamFileError
        A file is malformed, or two files set one name differently (the message names both
        ``file:line`` places).
    """
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    merged: dict[str, ParamEntry] = {}
    for path in paths:
        for e in parse_params_file(path):
            prev = merged.get(e.name)
            if prev is None:
                merged[e.name] = e
            elif not prev.same_setting(e):
                raise ParamFileError(
                    f"{e.name} = {_fmt_value(e)} (type {e.type}) conflicts with {prev.source}:"
                    f"{prev.line}: {prev.name} = {_fmt_value(prev)} (type {prev.type})",
                    e.source, e.line)
    return merged


def _fmt_value(e: ParamEntry) -> str:
    if e.type in INT_TYPES:
        return str(int(e.value))
    return repr(float(e.value))  # shortest text that parses back to the same double


def format_params(entries: Iterable[ParamEntry], header: str = DEFAULT_HEADER) -> str:
    """Write entries in the QGC format (single tabs, ``\\n`` line ends, trailing newline).

    ``header`` lines are written as ``# line`` comments (empty line -> ``#``); ``""`` = no header.
    ``parse_params_text(format_params(e))`` gives back the same sysid/compid/name/value/type.
    """
    out: list[str] = []
    if header:
        for h in header.split("\n"):
            out.append(f"# {h}".rstrip() if h.strip() else "#")
    for e in entries:
        out.append(f"{e.sysid}\t{e.compid}\t{e.name}\t{_fmt_value(e)}\t{e.type}")
    return "\n".join(out) + "\n"
