"""Sans-I/O MAVLink 2 codec around pymavlink's generated dialect object.

``MavlinkCodec.decode(data)`` takes any bytes (a UDP datagram, a serial read of any size, garbage)
and returns the complete, CRC-valid messages found in it; ``encode(msg)`` packs one message as our
component. Nothing here touches sockets, clocks or asyncio.

Framing is done here, not by pymavlink's ``parse_char``: pymavlink consumes a whole candidate frame
when its CRC fails, so one corrupted length byte can swallow the valid frames after it. Here a bad
candidate only costs its start byte and the scan resumes at the next 0xFD/0xFE; only frames whose
CRC (with the message's CRC_EXTRA) matches are handed to ``MAVLink.decode``. Errors are counted in
:class:`CodecStats`, never raised.

Parameter values (PARAM_VALUE / PARAM_SET ``param_value``) are exposed as their raw 4 payload bytes
so that PX4's byte-wise INT32 encoding round-trips exactly (going through a Python float would
quiet signalling-NaN bit patterns, i.e. corrupt some negative integers).

MAVLink 2 signing (optional, ``signing=`` a :class:`mavcommon.signing.SigningState`): every
frame we encode is signed; every CRC-valid frame we decode is checked (signature, per-stream
timestamp) and dropped unless the state's policy accepts it (counted in
:attr:`CodecStats.rejected_signature` and in the state's own ``stats``). Without ``signing`` a
signed frame is decoded without checking its signature.
"""

from __future__ import annotations

import math
import re
import struct
from dataclasses import dataclass
from types import ModuleType
from typing import Any

from pymavlink.dialects.v20 import common as _common

from mavcommon.params_file import MAV_PARAM_TYPE_REAL32

#: MAVLink 2 / 1 start-of-frame markers
STX_V2 = 0xFD
STX_V1 = 0xFE
_MARKERS = re.compile(b"[\xfd\xfe]")
_IFLAG_SIGNED = 0x01
_SIGNATURE_LEN = 13

# MAV_PARAM_TYPE -> struct format of the value inside the 4-byte param_value field (byte-wise)
_PARAM_FORMATS = {1: "<B", 2: "<b", 3: "<H", 4: "<h", 5: "<I", 6: "<i", 9: "<f"}

_SET_ATTITUDE_TARGET = struct.Struct("<I4fffffBBB")  # wire order of SET_ATTITUDE_TARGET (#82)
_HDR_V2 = struct.Struct("<BBBBBBBHB")
_CRC16 = struct.Struct("<H")


def crc_function(dialect: ModuleType):
    """``crc(data, initial)``: MAVLink's CRC-16/MCRF4XX continuing from ``initial`` (fastcrc when the
    dialect has it, else the dialect's pure-Python ``x25crc``)."""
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


class FrameDecoder:
    """What ``dialect.MAVLink(...).decode(frame)`` returns for one complete frame of a known message
    (our parser never holds a signing key), without its per-call overhead: same message class,
    fields, ``_header``, ``_msgbuf``, ``_payload``, ``_crc``, ``_signed``. Raises ``ValueError`` where
    pymavlink raises ``MAVError`` (length or CRC mismatch)."""

    def __init__(self, dialect: ModuleType) -> None:
        self._map = dialect.mavlink_map
        self._header = dialect.MAVLink_header
        self._crc = crc_function(dialect)
        self._ignore_crc = bool(getattr(dialect, "MAVLINK_IGNORE_CRC", 0))
        self._specs: dict[int, tuple] = {}

    def _spec(self, msg_id: int) -> tuple:
        cls = self._map[msg_id]
        len_map = list(cls.lengths)
        if sum(len_map) == len(len_map):
            plan = None      # no arrays: fields = unpacked values in ``orders``
        else:
            plan = tuple((sum(len_map[:o]), len_map[o]) for o in cls.orders)
        spec = (cls, cls.unpacker, cls.unpacker.size, bytes((cls.crc_extra,)), tuple(cls.orders), plan,
                any(t == "char" for t in cls.fieldtypes))
        self._specs[msg_id] = spec
        return spec

    def decode(self, msgbuf: bytearray, msg_id: int):
        if msgbuf[0] == STX_V1:
            hlen = 6
            mlen, seq, src_sys, src_comp = msgbuf[1], msgbuf[2], msgbuf[3], msgbuf[4]
            incompat = compat = 0
        else:
            hlen = 10
            mlen, incompat, compat, seq, src_sys, src_comp = (msgbuf[1], msgbuf[2], msgbuf[3],
                                                               msgbuf[4], msgbuf[5], msgbuf[6])
        spec = self._specs.get(msg_id)
        if spec is None:
            spec = self._spec(msg_id)
        cls, unpacker, csize, extra, orders, plan, has_str = spec
        end = len(msgbuf) - 2 - (_SIGNATURE_LEN if incompat & _IFLAG_SIGNED else 0)
        if mlen != end - hlen:
            raise ValueError("invalid MAVLink message length")
        crc = msgbuf[end] | (msgbuf[end + 1] << 8)
        if crc != self._crc(extra, self._crc(msgbuf[1:end], 0xFFFF)) and not self._ignore_crc:
            raise ValueError("invalid MAVLink CRC")
        if mlen >= csize:
            t = unpacker.unpack_from(msgbuf, hlen)
        else:
            t = unpacker.unpack(bytes(msgbuf[hlen:end]) + bytes(csize - mlen))
        if plan is None:
            fields = [t[o] for o in orders]
        else:
            fields = []
            for tip, n in plan:
                f = t[tip]
                fields.append(f if n == 1 or isinstance(f, bytes) else list(t[tip:tip + n]))
        if has_str:
            for i, f in enumerate(fields):
                if isinstance(f, bytes):
                    fields[i] = f.rstrip(b"\x00")
        m = cls(*fields)
        m._signed = False
        m._msgbuf = msgbuf
        m._payload = msgbuf[6:end]
        m._crc = crc
        m._header = self._header(msg_id, incompat, compat, mlen, seq, src_sys, src_comp)
        return m


@dataclass(slots=True)
class CodecStats:
    """Counters of one codec (monotonic, never reset by the codec itself)."""

    rx_bytes: int = 0
    rx_frames: int = 0          # complete, CRC-valid, decoded frames
    bad_frames: int = 0         # candidate frames rejected: CRC, incompat flags, decode error
    unknown_frames: int = 0     # well-formed frames of a message id the dialect does not know
    truncated_frames: int = 0   # incomplete frames at the end of a datagram
    garbage_bytes: int = 0      # bytes skipped outside valid frames (incl. start bytes of bad frames)
    tx_frames: int = 0
    tx_bytes: int = 0
    rejected_signature: int = 0  # CRC-valid frames dropped by the signing policy (see SigningState.stats)


class MavlinkCodec:
    """Bytes <-> pymavlink messages for one MAVLink component (MAVLink 2 out, 1 and 2 in).

    Parameters
    ----------
    sysid, compid : int
        Our identity in outgoing frames. A PX4 companion uses the autopilot's system id (1) and
        MAV_COMP_ID_ONBOARD_COMPUTER (191).
    dialect : module, optional
        A generated pymavlink v20 dialect module (default ``pymavlink.dialects.v20.common``).
    signing : SigningState, optional
        Sign what we send and check what we receive (see the module docstring).
    """

    def __init__(self, sysid: int = 1, compid: int = 191, *, dialect: ModuleType = _common,
                 signing: Any = None) -> None:
        for name, v in (("sysid", sysid), ("compid", compid)):
            if not 0 <= v <= 255:
                raise ValueError(f"{name} must be in 0..255, got {v}")
        self.dialect = dialect
        self.mav = dialect.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.stats = CodecStats()
        self._map: dict[int, Any] = dialect.mavlink_map
        self._x25crc = dialect.x25crc
        self._crc = crc_function(dialect)
        self._decoder = FrameDecoder(dialect)
        self._buf = bytearray()
        self.signing = signing     # SigningState or None; never given to pymavlink (see signing.py)

    @property
    def sysid(self) -> int:
        return self.mav.srcSystem

    @property
    def compid(self) -> int:
        return self.mav.srcComponent

    # ------------------------------------------------------------------ decoding
    def decode(self, data: bytes | bytearray | memoryview, *, end_of_packet: bool = False) -> list[Any]:
        """Feed bytes; return the messages completed by them, in order.

        Parameters
        ----------
        data : bytes
            Any chunk of the byte stream; partial frames are kept for the next call.
        end_of_packet : bool
            True for datagram transports: a frame cannot continue in the next datagram, so an
            incomplete candidate at the end is counted as truncated and the rest is rescanned.

        Never raises on malformed input.
        """
        st = self.stats
        st.rx_bytes += len(data)
        if self._buf:
            self._buf += data
            buf = self._buf
        else:
            buf = bytearray(data)
        out: list[Any] = []
        pos = 0
        n = len(buf)
        mmap = self._map
        while pos < n:
            b = buf[pos]
            if b != STX_V2 and b != STX_V1:
                m = _MARKERS.search(buf, pos)
                nxt = m.start() if m is not None else n
                st.garbage_bytes += nxt - pos
                pos = nxt
                continue
            avail = n - pos
            if b == STX_V2:
                if avail < 3:
                    flen = -1
                else:
                    iflags = buf[pos + 2]
                    if iflags & ~_IFLAG_SIGNED:
                        st.bad_frames += 1
                        st.garbage_bytes += 1
                        pos += 1
                        continue
                    flen = 12 + buf[pos + 1] + (_SIGNATURE_LEN if iflags & _IFLAG_SIGNED else 0)
            else:
                flen = 8 + buf[pos + 1] if avail >= 2 else -1
            if flen < 0 or avail < flen:
                if not end_of_packet:
                    break                     # wait for more bytes
                st.truncated_frames += 1      # cannot complete in a later datagram: resync
                st.garbage_bytes += 1
                pos += 1
                continue
            if b == STX_V2:
                msg_id = buf[pos + 7] | (buf[pos + 8] << 8) | (buf[pos + 9] << 16)
            else:
                msg_id = buf[pos + 5]
            if msg_id not in mmap:
                # Cannot check the CRC without CRC_EXTRA. Trust the length only if another frame
                # (or the end of the data) follows it and no CRC-valid known frame starts inside
                # it (else a garbage header could swallow real frames), else treat it as noise.
                end = pos + flen
                if (end == n or buf[end] == STX_V2 or buf[end] == STX_V1) and \
                        not self._known_frame_inside(buf, pos + 1, end):
                    st.unknown_frames += 1
                    pos = end
                else:
                    st.garbage_bytes += 1
                    pos += 1
                continue
            try:
                msg = self._decoder.decode(buf[pos:pos + flen], msg_id)  # = self.mav.decode(...)
            except Exception:  # MAVError (CRC, length, signature) or a struct error: count, resync
                st.bad_frames += 1
                st.garbage_bytes += 1
                pos += 1
                continue
            sg = self.signing
            if sg is not None and not sg.accept(buf[pos:pos + flen], msg_id):
                st.rejected_signature += 1    # a complete, CRC-valid frame: skip all of it
                pos += flen
                continue
            st.rx_frames += 1
            out.append(msg)
            pos += flen
        self._buf = buf[pos:] if pos < n else bytearray()
        return out

    def _known_frame_inside(self, buf: bytearray, start: int, end: int) -> bool:
        """Whether a complete, CRC-valid frame of a known message starts in ``buf[start:end]``."""
        n = len(buf)
        m = _MARKERS.search(buf, start, end)
        while m is not None:
            i = m.start()
            if buf[i] == STX_V2:
                ok = i + 10 <= n and not buf[i + 2] & ~_IFLAG_SIGNED
                flen = 12 + buf[i + 1] + (_SIGNATURE_LEN if ok and buf[i + 2] & _IFLAG_SIGNED else 0) if ok else 0
                mid = buf[i + 7] | (buf[i + 8] << 8) | (buf[i + 9] << 16) if ok else -1
            else:
                ok = i + 6 <= n
                flen = 8 + buf[i + 1] if ok else 0
                mid = buf[i + 5] if ok else -1
            if ok and mid in self._map and i + flen <= n:
                try:
                    self.mav.decode(bytearray(buf[i:i + flen]))
                    return True
                except Exception:  # not a frame after all
                    pass
            m = _MARKERS.search(buf, i + 1, end)
        return False

    def reset(self) -> None:
        """Drop any partial frame kept from earlier calls."""
        self._buf = bytearray()

    @property
    def pending_bytes(self) -> int:
        return len(self._buf)

    # ------------------------------------------------------------------ encoding
    def encode(self, msg: Any) -> bytes:
        """Pack a pymavlink message as our component (MAVLink 2); advances the sequence number."""
        frame = msg.pack(self.mav)
        if self.signing is not None:
            frame = self.signing.sign_frame(frame, msg.crc_extra)
        self._sent(len(frame))
        return frame

    def encode_payload(self, msg_id: int, payload: bytes) -> bytes:
        """Frame an already packed payload (wire field order) exactly as given.

        Trailing zero bytes are truncated as MAVLink 2 requires (at least one byte kept).
        """
        cls = self._map.get(msg_id)
        if cls is None:
            raise ValueError(f"message id {msg_id} is not in dialect {self.dialect.__name__}")
        plen = len(payload)
        while plen > 1 and payload[plen - 1] == 0:
            plen -= 1
        mav = self.mav
        sg = self.signing
        body = _HDR_V2.pack(STX_V2, plen, _IFLAG_SIGNED if sg is not None else 0, 0, mav.seq,
                            mav.srcSystem, mav.srcComponent, msg_id & 0xFFFF, msg_id >> 16) + bytes(payload[:plen])
        frame = body + _CRC16.pack(self._crc(bytes((cls.crc_extra,)), self._crc(body[1:], 0xFFFF)))
        if sg is not None:
            frame = sg.append_signature(frame)
        self._sent(len(frame))
        return frame

    def encode_set_attitude_target(self, time_boot_ms: int, target_system: int,
                                   target_component: int, type_mask: int,
                                   q: tuple[float, float, float, float],
                                   roll_rate: float, pitch_rate: float, yaw_rate: float,
                                   thrust: float) -> bytes:
        """Fast path for SET_ATTITUDE_TARGET (#82), byte-identical to pymavlink's ``pack``."""
        payload = _SET_ATTITUDE_TARGET.pack(time_boot_ms & 0xFFFFFFFF, q[0], q[1], q[2], q[3],
                                            roll_rate, pitch_rate, yaw_rate, thrust,
                                            target_system, target_component, type_mask)
        return self.encode_payload(82, payload)

    def _sent(self, nbytes: int) -> None:
        self.mav.seq = (self.mav.seq + 1) % 256
        self.stats.tx_frames += 1
        self.stats.tx_bytes += nbytes


# ---------------------------------------------------------------------- helpers (pure)
def raw_payload(msg: Any) -> bytes:
    """The payload bytes of a packed/decoded message, zero-padded to the full wire length."""
    buf = msg.get_msgbuf()
    start = 10 if buf[0] == STX_V2 else 6
    p = bytes(buf[start:start + buf[1]])
    size = msg.unpacker.size
    return p + bytes(size - len(p)) if len(p) < size else p


def frame_msg_id(frame: bytes) -> int:
    """Message id from a raw frame (v1 or v2)."""
    if frame[0] == STX_V2:
        return frame[7] | (frame[8] << 8) | (frame[9] << 16)
    return frame[5]


def param_bytes_to_value(raw4: bytes, param_type: int) -> float | int:
    """Byte-wise decode of a 4-byte ``param_value`` field (PX4, MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE)."""
    fmt = _PARAM_FORMATS.get(param_type)
    if fmt is None:
        raise ValueError(f"MAV_PARAM_TYPE {param_type} does not fit the 4-byte param_value field")
    return struct.unpack_from(fmt, bytes(raw4).ljust(4, b"\0"))[0]


def param_value_to_bytes(value: float | int, param_type: int) -> bytes:
    """Byte-wise encode ``value`` into the 4-byte ``param_value`` field; integers must be exact."""
    fmt = _PARAM_FORMATS.get(param_type)
    if fmt is None:
        raise ValueError(f"MAV_PARAM_TYPE {param_type} does not fit the 4-byte param_value field")
    if param_type == MAV_PARAM_TYPE_REAL32:
        return struct.pack("<f", float(value))
    if isinstance(value, float):
        if not math.isfinite(value) or value != int(value):
            raise ValueError(f"integer parameter type {param_type} needs an integer value, got {value!r}")
        value = int(value)
    try:
        return struct.pack(fmt, value).ljust(4, b"\0")
    except struct.error as exc:
        raise ValueError(f"value {value} out of range for MAV_PARAM_TYPE {param_type}") from exc


def param_id_str(param_id: Any) -> str:
    """PARAM_* ``param_id`` as a str (pymavlink gives bytes or str depending on version)."""
    if isinstance(param_id, (bytes, bytearray)):
        param_id = param_id.decode("ascii", errors="replace")
    return param_id.rstrip("\x00")


def encode_param_set(codec: MavlinkCodec, target_system: int, target_component: int, name: str,
                     value: float | int, param_type: int) -> bytes:
    """PARAM_SET (#23) with an exact byte-wise ``param_value``."""
    nb = name.encode("ascii")
    if len(nb) > 16:
        raise ValueError(f"parameter name {name!r} longer than 16 characters")
    payload = (param_value_to_bytes(value, param_type)
               + struct.pack("<BB16sB", target_system, target_component, nb, param_type))
    return codec.encode_payload(23, payload)


def param_value_raw(msg: Any) -> bytes:
    """The 4 raw bytes of PARAM_VALUE.param_value (first field on the wire)."""
    return raw_payload(msg)[:4]
