"""Fast MAVLink 2 framing for the SITL endpoint, byte-for-byte what pymavlink produces.

pymavlink's generated ``msg.pack(mav)`` and ``MAVLink.parse_buffer`` cost several microseconds per
frame (header objects, per-call struct formats, a CRC object, ``parse_char`` round trips); the SITL
sends ~600 frames and parses ~250 per simulated second. Here:

* :class:`FrameEncoder` -- ``frame(msg, seq)``: the frame ``msg.pack(mav)`` returns for an unsigned
  ``mav`` with our system / component id (MAVLink 2, trailing payload zeros stripped, CRC_EXTRA).
  The payload arguments come from the message class's field metadata; the first frame of every
  class is checked against pymavlink's own ``pack`` and a class that differs (a field stored
  differently) keeps using ``pack`` -- so the bytes are always pymavlink's. ``msg`` is not modified.
  ``frame_args(cls, args, seq)`` is the frame of ``cls(*args)`` without building that object (the
  SITL's streams: a pymavlink message costs more to build than to frame), checked the same way.
* :func:`split_frames` + :class:`FrameDecoder` -- a chunk made only of complete, CRC-valid MAVLink 2
  frames of known messages is decoded to exactly the objects ``MAVLink.decode`` would build (same
  class, fields, ``_header``, ``_msgbuf``, ``_payload``, ``_crc``); anything else (garbage, a partial
  or corrupted frame, MAVLink 1, an unknown id) returns None and the caller uses pymavlink's parser.
"""

from __future__ import annotations

import copy
import inspect
import struct
from operator import attrgetter, itemgetter
from types import ModuleType
from typing import Any, Callable

from pymavlink.dialects.v20 import common as _common

from mavcommon.codec import FrameDecoder as _CodecFrameDecoder, crc_function

__all__ = ["FrameEncoder", "FrameDecoder", "split_frames"]

_STX_V2 = 0xFD
_IFLAG_SIGNED = 0x01
_SIG_LEN = 13
_HDR_V2 = struct.Struct("<BBBBBBBHB")
_CRC = struct.Struct("<H")


def _wire_fields(cls) -> list[tuple[int, str, int]] | None:
    """Per field in wire order (``cls.unpacker`` order): (index in ``cls.fieldnames``, name,
    array length or 0, or -1 for a char field); None if the metadata does not line up."""
    names = list(cls.fieldnames)
    types = list(cls.fieldtypes)           # indexed like fieldnames
    alen = list(cls.array_lengths)         # indexed like ordered_fieldnames (wire order)
    out = []
    for j, name in enumerate(cls.ordered_fieldnames):
        try:
            i = names.index(name)
        except ValueError:
            return None
        n = alen[j] if j < len(alen) else 0
        out.append((i, name, -1 if types[i] == "char" else n))
    return out


def _gather(parts: list[tuple[Any, int]], make: Callable[..., Callable[[Any], Any]]
            ) -> Callable[[Any], tuple]:
    """Function x -> tuple of the values of ``parts`` (key, array length or <= 0 for a scalar),
    arrays flattened to their first n items, read with ``make(*keys)`` (attrgetter / itemgetter)."""
    if all(n <= 0 for _k, n in parts):
        get = make(*[k for k, _n in parts])
        if len(parts) == 1:
            return lambda m: (get(m),)
        return get

    # runs of scalars read by one getter (always a tuple: a 1-key run reads as a 1-tuple)
    segs: list[tuple[Callable[[Any], Any], int]] = []  # (getter, array length or 0 = a scalar run)
    run: list[Any] = []
    end = object()
    for key, n in parts + [(end, 1)]:
        if n <= 0:
            run.append(key)
            continue
        if run:
            segs.append((make(*run) if len(run) > 1 else (lambda m, _g=make(run[0]): (_g(m),)), 0))
            run = []
        if key is not end:
            segs.append((make(key), n))

    def getter(m) -> tuple:
        out: list = []
        for get, n in segs:
            v = get(m)
            if n == 0:
                out.extend(v)
            elif (type(v) is list or type(v) is tuple) and len(v) >= n:
                out.extend(v[:n])  # = v[0], ..., v[n - 1]
            else:
                out.extend(v[k] for k in range(n))
        return tuple(out)
    return getter


def _args_getter(cls) -> Callable[[Any], tuple] | None:
    """Function msg -> the positional arguments of ``cls.unpacker.pack`` in the generated ``pack``."""
    fields = _wire_fields(cls)
    if fields is None:
        return None
    # the generated code packs a char field's raw bytes
    return _gather([("_" + name + "_raw", -1) if n < 0 else (name, n) for _i, name, n in fields],
                   attrgetter)


def _ctor_args_getter(cls, nargs: int) -> Callable[[tuple], tuple] | None:
    """Function args -> the arguments of ``cls.unpacker.pack`` for the message ``cls(*args)``:
    the generated ``__init__`` takes the fields in ``fieldnames`` order and stores each unchanged
    (None for classes with a char field). Fewer than all ``nargs``: the rest are the defaults."""
    fields = _wire_fields(cls)
    if fields is None or any(n < 0 for _i, _name, n in fields):
        return None
    try:
        params = list(inspect.signature(cls.__init__).parameters.values())[1:]
    except (TypeError, ValueError):
        return None
    if [p.name for p in params] != list(cls.fieldnames):
        return None
    get = _gather([(i, n) for i, _name, n in fields], itemgetter)
    if nargs >= len(params):
        return get
    tail = tuple(p.default for p in params[nargs:])
    if any(d is inspect.Parameter.empty for d in tail):
        return None
    return lambda args: get(args + tail if len(args) == nargs else args)


class FrameEncoder:
    """Frames pymavlink messages as one unsigned MAVLink 2 sender (see the module docstring)."""

    def __init__(self, srcSystem: int, srcComponent: int, dialect: ModuleType = _common) -> None:
        self.srcSystem = srcSystem
        self.srcComponent = srcComponent
        self._dialect = dialect
        self._crc = crc_function(dialect)
        # cls -> (args getter, unpacker.pack, msg id, CRC_EXTRA byte) or None (use msg.pack)
        self._specs: dict[type, tuple | None] = {}
        # the same for frame_args (getter of the constructor arguments) or None (build the message)
        self._arg_specs: dict[type, tuple | None] = {}

    def _spec(self, msg) -> tuple | None:
        cls = type(msg)
        spec = None
        get = _args_getter(cls) if isinstance(getattr(cls, "unpacker", None), struct.Struct) else None
        if get is not None:
            spec = (get, cls.unpacker.pack, cls.id, bytes((cls.crc_extra,)))
            try:
                ref = self._dialect.MAVLink(None, srcSystem=self.srcSystem, srcComponent=self.srcComponent)
                ref.seq = 7
                if copy.copy(msg).pack(ref) != self._build(spec, msg, 7):
                    spec = None
            except Exception:
                spec = None
        self._specs[cls] = spec
        return spec

    def _build(self, spec: tuple, msg, seq: int) -> bytes:
        get, pack, mid, extra = spec
        payload = pack(*get(msg))
        p = payload.rstrip(b"\x00")
        if not p:
            p = payload[:1]
        body = _HDR_V2.pack(_STX_V2, len(p), 0, 0, seq, self.srcSystem, self.srcComponent,
                            mid & 0xFFFF, mid >> 16) + p
        return body + _CRC.pack(self._crc(extra, self._crc(body[1:], 0xFFFF)))

    def _arg_spec(self, cls, args: tuple) -> tuple | None:
        spec = None
        get = _ctor_args_getter(cls, len(args)) if isinstance(getattr(cls, "unpacker", None),
                                                              struct.Struct) else None
        if get is not None:
            spec = (get, cls.unpacker.pack, cls.id, bytes((cls.crc_extra,)))
            try:
                ref = self._dialect.MAVLink(None, srcSystem=self.srcSystem, srcComponent=self.srcComponent)
                ref.seq = 7
                if cls(*args).pack(ref) != self._build(spec, args, 7):
                    spec = None
            except Exception:
                spec = None
        self._arg_specs[cls] = spec
        return spec

    def frame_args(self, cls, args: tuple, seq: int, fallback_mav=None) -> bytes:
        """``frame(cls(*args), seq, fallback_mav)`` without building the message object (``args``:
        the constructor's positional arguments, the fields in ``fieldnames`` order; omitted trailing
        ones take the constructor's defaults). Checked like :meth:`frame`: the first frame of every
        class against pymavlink's ``pack``; a class that differs builds the message."""
        try:
            spec = self._arg_specs[cls]
        except KeyError:
            spec = self._arg_spec(cls, args)
        if spec is not None:
            try:
                return self._build(spec, args, seq)
            except IndexError:  # fewer arguments than the class was checked with
                pass
        return self.frame(cls(*args), seq, fallback_mav)

    def frame(self, msg, seq: int, fallback_mav=None) -> bytes:
        """The frame of ``msg`` with sequence number ``seq`` (``fallback_mav.pack`` path if needed)."""
        try:
            spec = self._specs[type(msg)]
        except KeyError:
            spec = self._spec(msg)
        if spec is None:
            mav = fallback_mav
            if mav is None:
                mav = self._dialect.MAVLink(None, srcSystem=self.srcSystem, srcComponent=self.srcComponent)
            mav.seq = seq
            return msg.pack(mav)
        return self._build(spec, msg, seq)


def split_frames(data) -> list[tuple[int, int]] | None:
    """(start, length) of each frame if ``data`` is only complete MAVLink 2 frames, else None."""
    n = len(data)
    pos = 0
    out = []
    while pos < n:
        if data[pos] != _STX_V2 or n - pos < 12:
            return None
        iflags = data[pos + 2]
        if iflags & ~_IFLAG_SIGNED:
            return None
        flen = 12 + data[pos + 1] + (_SIG_LEN if iflags & _IFLAG_SIGNED else 0)
        if n - pos < flen:
            return None
        out.append((pos, flen))
        pos += flen
    return out


class FrameDecoder:
    """``decode(frame)``: what ``dialect.MAVLink(...).decode(frame)`` returns for one complete MAVLink 2
    frame of a known message (parser without a signing key), or None when pymavlink would reject
    it or build something else (bad CRC, unknown id) -- the caller then takes pymavlink's path.

    The shared codec's decoder (:class:`mavcommon.codec.FrameDecoder`) does the work; this
    only reads the id from the frame and turns its ValueError into None.
    """

    def __init__(self, dialect: ModuleType = _common) -> None:
        self._map = dialect.mavlink_map
        self._dec = _CodecFrameDecoder(dialect)

    def decode(self, msgbuf: bytearray):
        msg_id = msgbuf[7] | (msgbuf[8] << 8) | (msgbuf[9] << 16)
        if msg_id not in self._map:
            return None
        try:
            return self._dec.decode(msgbuf, msg_id)
        except ValueError:                  # length or CRC mismatch
            return None
