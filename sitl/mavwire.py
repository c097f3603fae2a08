"""Fast MAVLink 2 framing for the SITL endpoint, byte-for-byte what pymavlink produces.

pymavlink's generated ``msg.pack(mav)`` and ``MAVLink.parse_buffer`` cost several microseconds per
frame (header objects, per-call struct formats, a CRC object, ``parse_char`` round trips); the SITL
sends ~600 frames and parses ~250 per simulated second. Here:

* :class:`FrameEncoder` -- ``frame(msg, seq)``: the frame ``msg.pack(mav)`` returns for an unsigned
  ``mav`` with our system / component id (MAVLink 2, trailing payload zeros stripped, CRC_EXTRA).
  The payload arguments come from the message class's field metadata; the first frame of every
  class is checked against pymavlink's own ``pack`` and a class that differs (a field stored
  differently) keeps using ``pack`` -- so the bytes are always pymavlink's. ``msg`` is not modified.
* :func:`split_frames` + :class:`FrameDecoder` -- a chunk made only of complete, CRC-valid MAVLink 2
  frames of known messages is decoded to exactly the objects ``MAVLink.decode`` would build (same
  class, fields, ``_header``, ``_msgbuf``, ``_payload``, ``_crc``); anything else (garbage, a partial
  or corrupted frame, MAVLink 1, an unknown id) returns None and the caller uses pymavlink's parser.
"""

from __future__ import annotations

import copy
import struct
from operator import attrgetter
from types import ModuleType
from typing import Any, Callable

from pymavlink.dialects.v20 import common as _common

__all__ = ["FrameEncoder", "FrameDecoder", "split_frames"]

_STX_V2 = 0xFD
_IFLAG_SIGNED = 0x01
_SIG_LEN = 13
_HDR_V2 = struct.Struct("<BBBBBBBHB")
_CRC = struct.Struct("<H")


def _crc_fn(dialect: ModuleType) -> Callable[[Any, int], int]:
    """``crc(data, initial)``: CRC-16/MCRF4XX (MAVLink's X.25) continuing from ``initial``."""
    fast = getattr(dialect, "mcrf4xx", None)
    if fast is not None:
        return fast
    x25 = dialect.x25crc

    def slow(data, initial: int) -> int:
        c = x25()
        c.crc = initial
        c.accumulate(bytes(data))
        return c.crc
    return slow


def _args_getter(cls) -> Callable[[Any], tuple] | None:
    """Function msg -> the positional arguments of ``cls.unpacker.pack`` in the generated ``pack``."""
    names = list(cls.fieldnames)
    types = list(cls.fieldtypes)           # indexed like fieldnames
    alen = list(cls.array_lengths)         # indexed like ordered_fieldnames (wire order)
    parts: list[tuple[str, int]] = []  # (attribute, array length or 0)
    for j, name in enumerate(cls.ordered_fieldnames):
        try:
            i = names.index(name)
        except ValueError:
            return None
        n = alen[j] if j < len(alen) else 0
        if types[i] == "char":
            parts.append(("_" + name + "_raw", -1))   # generated code packs the raw bytes
        else:
            parts.append((name, n))
    if all(n <= 0 for _a, n in parts):
        get = attrgetter(*[a for a, _n in parts])
        if len(parts) == 1:
            return lambda m: (get(m),)
        return get

    def getter(m) -> tuple:
        out: list = []
        for attr, n in parts:
            v = getattr(m, attr)
            if n > 0:
                out.extend(v[k] for k in range(n))
            else:
                out.append(v)
        return tuple(out)
    return getter


class FrameEncoder:
    """Frames pymavlink messages as one unsigned MAVLink 2 sender (see the module docstring)."""

    def __init__(self, srcSystem: int, srcComponent: int, dialect: ModuleType = _common) -> None:
        self.srcSystem = srcSystem
        self.srcComponent = srcComponent
        self._dialect = dialect
        self._crc = _crc_fn(dialect)
        # cls -> (args getter, unpacker.pack, msg id, CRC_EXTRA byte) or None (use msg.pack)
        self._specs: dict[type, tuple | None] = {}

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
    it or build something else (bad CRC, unknown id) -- the caller then takes pymavlink's path."""

    def __init__(self, dialect: ModuleType = _common) -> None:
        self._map = dialect.mavlink_map
        self._header = dialect.MAVLink_header
        self._crc = _crc_fn(dialect)
        self._ignore_crc = bool(getattr(dialect, "MAVLINK_IGNORE_CRC", 0))
        self._specs: dict[int, tuple] = {}

    def _spec(self, msg_id: int) -> tuple | None:
        cls = self._map.get(msg_id)
        if cls is None:
            return None
        order_map, len_map = cls.orders, cls.lengths
        simple = sum(len_map) == len(len_map)
        strings = [i for i, t in enumerate(cls.fieldtypes) if t == "char"]
        spec = (cls, cls.unpacker, cls.unpacker.size, bytes((cls.crc_extra,)), simple,
                tuple(order_map), tuple(len_map), bool(strings))
        self._specs[msg_id] = spec
        return spec

    def decode(self, msgbuf: bytearray):
        mlen = msgbuf[1]
        incompat, compat, seq, src_sys, src_comp = msgbuf[2], msgbuf[3], msgbuf[4], msgbuf[5], msgbuf[6]
        msg_id = msgbuf[7] | (msgbuf[8] << 8) | (msgbuf[9] << 16)
        spec = self._specs.get(msg_id)
        if spec is None:
            spec = self._spec(msg_id)
            if spec is None:
                return None
        cls, unpacker, csize, extra, simple, order_map, len_map, has_str = spec
        sig = _SIG_LEN if incompat & _IFLAG_SIGNED else 0
        end = len(msgbuf) - 2 - sig
        if mlen != end - 10:
            return None
        crc = msgbuf[end] | (msgbuf[end + 1] << 8)
        if crc != self._crc(extra, self._crc(msgbuf[1:end], 0xFFFF)) and not self._ignore_crc:
            return None
        if mlen >= csize:
            t = unpacker.unpack_from(msgbuf, 10)
        else:
            t = unpacker.unpack(bytes(msgbuf[10:end]) + bytes(csize - mlen))
        if simple:
            tlist = [t[o] for o in order_map]
        else:
            tlist = []
            for order in order_map:
                L = len_map[order]
                tip = sum(len_map[:order])
                field = t[tip]
                if L == 1 or isinstance(field, bytes):
                    tlist.append(field)
                else:
                    tlist.append(list(t[tip:tip + L]))
        if has_str:
            for i, elem in enumerate(tlist):
                if isinstance(elem, bytes):
                    tlist[i] = elem.rstrip(b"\x00")
        m = cls(*tlist)
        m._signed = False
        m._msgbuf = msgbuf
        m._payload = msgbuf[6:end]
        m._crc = crc
        m._header = self._header(msg_id, incompat, compat, mlen, seq, src_sys, src_comp)
        return m
