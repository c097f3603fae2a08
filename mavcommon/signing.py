"""MAVLink 2 message signing, sans-I/O: keys, signing outgoing frames, checking incoming ones.

The protocol (MAVLink 2 "Message signing", as the C library's ``mavlink_sign_packet`` /
``mavlink_signature_check`` implement it and PX4 (``MAV_SIGN_CFG``) and ArduPilot use it):

- A signed frame has bit 0 (``MAVLINK_IFLAG_SIGNED``) of ``incompat_flags`` set (covered by the
  CRC) and 13 extra bytes after the CRC: ``link_id`` (1), ``timestamp`` (6, little endian, units of
  10 us since 2015-01-01T00:00:00Z) and ``signature`` (6) = the first 6 bytes of
  ``SHA-256(secret_key + header + payload + CRC + link_id + timestamp)``.
- A receiver keeps one *stream* per ``(sysid, compid, link_id)``: a frame must carry a timestamp
  strictly greater than the last one accepted on its stream (replays and reordered frames are
  rejected); a stream not seen before is accepted only if its timestamp is at most one minute
  behind the receiver's own timestamp, and at most :data:`MAX_STREAMS` streams are kept. The
  receiver's own (outgoing) timestamp is raised to the newest timestamp it accepted.
- The signature is checked *before* any stream state changes, as in the C library. (pymavlink
  2.4.50's ``MAVLink.check_signature`` stores the stream timestamp before comparing the
  signature, so one forged frame with a far-future timestamp blocks the real sender's stream; we
  therefore never hand a secret key to pymavlink and check signatures here.)
- With signing required, unsigned or wrongly signed frames are dropped, except the few message
  ids the autopilot accepts unsigned: PX4's ``MavlinkSignControl::accept_unsigned`` (PX4-Autopilot
  ``src/modules/mavlink/mavlink_sign_control.cpp``) lets RADIO_STATUS (109), ADSB_VEHICLE (246)
  and COLLISION (247) through; HEARTBEAT is *not* in the list. With signing optional
  (``MAV_SIGN_CFG = 0``) everything is accepted and outgoing frames are still signed.

The secret never leaves :class:`SigningKey`: its ``repr``/``str`` show only a key id (a hash
prefix), and no error message, log line or recorded field contains it.
"""

from __future__ import annotations

import enum
import hashlib
import hmac
import logging
import os
import stat
import struct
import time
from collections import OrderedDict
from collections.abc import Callable, Iterable
from dataclasses import dataclass, fields

from mavcommon.errors import ConfigError

__all__ = ["SigningKey", "SigningKeyError", "SigningState", "SigningStats", "Verdict",
           "PX4_UNSIGNED_ALLOWED", "MAX_STREAMS", "NEW_STREAM_WINDOW_TICKS", "SIGNATURE_LEN",
           "EPOCH_2015_UNIX_S", "EPOCH_US", "wall_clock_ticks", "unix_ns_to_ticks", "load_key_file",
           "signing_from_file", "apply_lockstep_signing", "is_signed_frame"]

log = logging.getLogger(__name__)

STX_V2 = 0xFD
IFLAG_SIGNED = 0x01
SIGNATURE_LEN = 13                      # link_id (1) + timestamp (6) + signature (6)
KEY_LEN = 32
EPOCH_2015_UNIX_S = 1_420_070_400       # 2015-01-01T00:00:00Z
TICKS_PER_S = 100_000                   # timestamp unit: 10 us
TIMESTAMP_MAX = (1 << 48) - 1
NEW_STREAM_WINDOW_TICKS = 6_000_000     # 60 s: a new stream may lag our timestamp by this much
MAX_STREAMS = 16                        # MAVLINK_MAX_SIGNING_STREAMS of the C library
MAX_KEY_FILE_BYTES = 1024
#: Unix time (us) of simulated time 0: the SITL's SYSTEM_TIME is this + sim time, and in lockstep
#: both ends take their signing timestamps from it, so signed runs stay deterministic.
EPOCH_US = 1_767_225_600_000_000  # 2026-01-01T00:00:00Z

#: Message ids PX4 accepts unsigned even when signing is required (RADIO_STATUS, ADSB_VEHICLE,
#: COLLISION), from ``mavlink_sign_control.cpp``.
PX4_UNSIGNED_ALLOWED = frozenset({109, 246, 247})

_TS = struct.Struct("<Q")


class SigningKeyError(ConfigError):
    """A signing key file is missing, unsafe (permissions) or malformed. Never contains the key."""


def unix_ns_to_ticks(unix_ns: int) -> int:
    """Unix time (ns) -> MAVLink signing timestamp (10 us since 2015-01-01), clamped to 0..2^48-1."""
    t = (int(unix_ns) - EPOCH_2015_UNIX_S * 1_000_000_000) // 10_000
    return 0 if t < 0 else (TIMESTAMP_MAX if t > TIMESTAMP_MAX else t)


def wall_clock_ticks() -> int:
    """The signing timestamp of the wall clock now (``time.time_ns``)."""
    return unix_ns_to_ticks(time.time_ns())


class SigningKey:
    """A 32-byte MAVLink signing secret. ``repr`` shows a key id, never the secret.

    Build with :meth:`from_hex`, :meth:`load` (a key file, permissions checked) or from 32 bytes.
    """

    __slots__ = ("_secret",)

    def __init__(self, secret: bytes) -> None:
        if not isinstance(secret, (bytes, bytearray)) or len(secret) != KEY_LEN:
            raise SigningKeyError(f"a MAVLink signing key is {KEY_LEN} bytes, got "
                                  f"{len(secret) if isinstance(secret, (bytes, bytearray)) else type(secret).__name__}")
        if not any(secret):
            raise SigningKeyError("the all-zero key means 'signing disabled' in MAVLink; use a random key")
        object.__setattr__(self, "_secret", bytes(secret))

    def __setattr__(self, name: str, value: object) -> None:
        raise AttributeError("SigningKey is immutable")

    @classmethod
    def from_hex(cls, text: str, *, source: str = "key") -> SigningKey:
        """64 hex digits (surrounding whitespace ignored)."""
        t = text.strip()
        if len(t) != 2 * KEY_LEN:
            raise SigningKeyError(f"{source}: expected {2 * KEY_LEN} hex digits (a 32-byte secret), "
                                  f"got {len(t)} characters")
        try:
            raw = bytes.fromhex(t)
        except ValueError:
            raise SigningKeyError(f"{source}: expected {2 * KEY_LEN} hex digits [0-9a-f], found "
                                  f"other characters") from None
        return cls(raw)

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> SigningKey:
        """Read a key file: 64 hex digits; refused if group/others may access it (fix: ``chmod 600``)."""
        return load_key_file(path)

    @property
    def secret(self) -> bytes:
        """The raw secret (for signing only; never log it)."""
        return self._secret

    @property
    def key_id(self) -> str:
        """8 hex digits identifying the key (a hash prefix, safe to log)."""
        return hashlib.sha256(b"slope-lander mavlink key id\0" + self._secret).hexdigest()[:8]

    def __repr__(self) -> str:
        return f"SigningKey(id={self.key_id})"

    __str__ = __repr__

    def __eq__(self, other: object) -> bool:
        return isinstance(other, SigningKey) and hmac.compare_digest(self._secret, other._secret)

    def __hash__(self) -> int:
        return hash(self.key_id)

    def __reduce__(self):  # pickling (multiprocessing) keeps working; the secret stays in memory
        return (SigningKey, (self._secret,))


def load_key_file(path: str | os.PathLike[str]) -> SigningKey:
    """Load a signing key file (64 hex digits, optional trailing newline).

    Refused when it is not a regular file, is accessible by group or others (any of mode 077:
    readable leaks the key, writable lets others replace it), belongs to another user (not root),
    or does not hold exactly one 32-byte hex key.

    Raises
    ------
    SigningKeyError
        With a message that names the file and the fix, never the key.
    """
    p = os.fspath(path)
    flags = os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)
    try:
        fd = os.open(p, flags)
    except FileNotFoundError:
        raise SigningKeyError(f"signing key file {p} not found") from None
    except OSError as exc:
        if getattr(os, "O_NOFOLLOW", 0) and exc.errno in (40,):  # ELOOP: a symlink
            raise SigningKeyError(f"signing key file {p} is a symbolic link; point to the file itself") from None
        raise SigningKeyError(f"cannot open signing key file {p}: {exc.strerror}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise SigningKeyError(f"signing key file {p} is not a regular file")
        mode = stat.S_IMODE(st.st_mode)
        if mode & 0o077:
            who = "group/others" if (mode & 0o070 and mode & 0o007) else ("group" if mode & 0o070 else "others")
            raise SigningKeyError(f"signing key file {p} is accessible by {who} (mode {mode:04o}); "
                                  f"restrict it with: chmod 600 {p}")
        euid = os.geteuid() if hasattr(os, "geteuid") else st.st_uid
        if st.st_uid not in (euid, 0):
            raise SigningKeyError(f"signing key file {p} belongs to uid {st.st_uid}, not to this user "
                                  f"(uid {euid}); fix: chown $(id -u) {p} && chmod 600 {p}")
        data = os.read(fd, MAX_KEY_FILE_BYTES + 1)
    finally:
        os.close(fd)
    if len(data) > MAX_KEY_FILE_BYTES:
        raise SigningKeyError(f"signing key file {p} is larger than {MAX_KEY_FILE_BYTES} bytes: not a key file")
    try:
        text = data.decode("ascii")
    except UnicodeDecodeError:
        raise SigningKeyError(f"signing key file {p}: expected {2 * KEY_LEN} hex digits, found non-ASCII bytes") from None
    return SigningKey.from_hex(text, source=f"signing key file {p}")


class Verdict(enum.Enum):
    """What :meth:`SigningState.check` decided about one incoming frame."""

    OK = "signed, valid"
    UNSIGNED = "unsigned"
    BAD_SIGNATURE = "wrong signature"
    REPLAY = "timestamp not newer than the last one on its stream (replay or reordered)"
    OLD_STREAM = "new stream with a timestamp more than 60 s old"
    TOO_MANY_STREAMS = "too many signing streams"
    MALFORMED = "not a complete MAVLink 2 frame"


@dataclass(slots=True)
class SigningStats:
    """Counters of one :class:`SigningState` (monotonic)."""

    tx_signed: int = 0
    rx_signed_ok: int = 0
    rx_accepted_unsigned: int = 0     # accepted although not validly signed (allow-list / optional mode)
    rx_rejected: int = 0              # dropped: the sum of the rejected_* counters
    rejected_unsigned: int = 0
    rejected_bad_signature: int = 0
    rejected_replay: int = 0
    rejected_old_stream: int = 0
    rejected_too_many_streams: int = 0
    rejected_malformed: int = 0

    def as_dict(self) -> dict[str, int]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


_REJECT_FIELD = {Verdict.UNSIGNED: "rejected_unsigned", Verdict.BAD_SIGNATURE: "rejected_bad_signature",
                 Verdict.REPLAY: "rejected_replay", Verdict.OLD_STREAM: "rejected_old_stream",
                 Verdict.TOO_MANY_STREAMS: "rejected_too_many_streams",
                 Verdict.MALFORMED: "rejected_malformed"}


def is_signed_frame(frame: bytes | bytearray | memoryview) -> bool:
    return len(frame) >= 3 and frame[0] == STX_V2 and bool(frame[2] & IFLAG_SIGNED)


class SigningState:
    """Signing state of one MAVLink channel (link): our outgoing timestamp and the peers' streams.

    Parameters
    ----------
    key : SigningKey
    link_id : int
        0..255, written into every frame we sign (PX4 uses the MAVLink instance number).
    require : bool
        True: drop unsigned / wrongly signed / replayed frames except ``allow_unsigned`` (PX4
        ``MAV_SIGN_CFG`` 1/2 on a non-USB link). False: accept everything (``MAV_SIGN_CFG`` 0),
        still signing what we send.
    allow_unsigned : iterable of int
        Message ids accepted without a valid signature even when required.
    now_ticks : callable, optional
        Current time as a signing timestamp (default :func:`wall_clock_ticks`); the lockstep
        simulation passes a function of simulated time so that runs stay deterministic.
    """

    def __init__(self, key: SigningKey, link_id: int = 0, *, require: bool = True,
                 allow_unsigned: Iterable[int] = PX4_UNSIGNED_ALLOWED,
                 now_ticks: Callable[[], int] | None = None) -> None:
        if not isinstance(key, SigningKey):
            raise TypeError(f"key: expected a SigningKey, got {type(key).__name__}")
        if not 0 <= int(link_id) <= 255:
            raise ValueError(f"link_id must be in 0..255, got {link_id}")
        self.key = key
        self._secret = key.secret
        self.link_id = int(link_id)
        self.require = bool(require)
        self.allow_unsigned = frozenset(int(m) for m in allow_unsigned)
        self._now_ticks = now_ticks or wall_clock_ticks
        self.timestamp = max(0, min(TIMESTAMP_MAX, int(self._now_ticks())))  # last used / newest seen
        self.streams: OrderedDict[tuple[int, int, int], int] = OrderedDict()
        self.stats = SigningStats()
        self.last_reject: tuple[Verdict, int, int, int] | None = None   # verdict, sysid, compid, msgid
        #: ``fn(sysid, compid)`` after every frame whose signature and timestamp were valid
        #: (Verdict.OK); the link uses it to lock a ``udpin`` peer to an authenticated sender.
        self.on_valid: Callable[[int, int], None] | None = None

    def __repr__(self) -> str:
        return (f"SigningState({self.key!r}, link_id={self.link_id}, require={self.require}, "
                f"streams={len(self.streams)})")

    # ------------------------------------------------------------------ outgoing
    def next_timestamp(self) -> int:
        """A timestamp newer than every one we used or accepted, and not behind our clock."""
        t = self._now_ticks()
        t = t if t > self.timestamp else self.timestamp + 1
        if t > TIMESTAMP_MAX:
            t = TIMESTAMP_MAX
        self.timestamp = t
        return t

    def append_signature(self, frame_with_flag: bytes | bytearray) -> bytes:
        """``frame_with_flag`` is a complete MAVLink 2 frame whose incompat flag bit 0 is already set
        (and covered by its CRC); returns it with link id, timestamp and signature appended."""
        body = bytes(frame_with_flag) + bytes((self.link_id,)) + _TS.pack(self.next_timestamp())[:6]
        self.stats.tx_signed += 1
        return body + hashlib.sha256(self._secret + body).digest()[:6]

    def sign_frame(self, frame: bytes | bytearray, crc_extra: int) -> bytes:
        """Sign a complete, unsigned MAVLink 2 frame (sets the flag, recomputes the CRC).

        Raises ValueError for a MAVLink 1 frame (cannot be signed) or a malformed one.
        """
        if len(frame) < 12 or frame[0] != STX_V2 or len(frame) != 12 + frame[1] + (
                SIGNATURE_LEN if frame[2] & IFLAG_SIGNED else 0):
            raise ValueError("sign_frame: expected one complete MAVLink 2 frame")
        if frame[2] & IFLAG_SIGNED:          # already signed: re-sign with our state
            frame = frame[:-SIGNATURE_LEN]
        n = 10 + frame[1]
        head = bytearray(frame[:n])
        head[2] |= IFLAG_SIGNED
        head += _crc(head, crc_extra)
        return self.append_signature(head)

    # ------------------------------------------------------------------ incoming
    def check(self, frame: bytes | bytearray | memoryview) -> Verdict:
        """Check one complete, CRC-valid frame (v1 or v2); updates the stream state only if valid."""
        n = len(frame)
        if n < 1 or frame[0] != STX_V2 or n < 3 or not frame[2] & IFLAG_SIGNED:
            return Verdict.UNSIGNED
        if n < 12 + SIGNATURE_LEN or n != 12 + frame[1] + SIGNATURE_LEN:
            return Verdict.MALFORMED
        body = bytes(frame[:n - 6])
        sig = hashlib.sha256(self._secret + body).digest()[:6]
        if not hmac.compare_digest(sig, bytes(frame[n - 6:n])):
            return Verdict.BAD_SIGNATURE
        link_id = frame[n - SIGNATURE_LEN]
        ts = _TS.unpack(bytes(frame[n - 12:n - 6]) + b"\0\0")[0]
        key = (frame[5], frame[6], link_id)
        last = self.streams.get(key)
        if last is None:
            if len(self.streams) >= MAX_STREAMS:
                return Verdict.TOO_MANY_STREAMS
            if ts + NEW_STREAM_WINDOW_TICKS < self.timestamp:
                return Verdict.OLD_STREAM
        elif ts <= last:
            return Verdict.REPLAY
        self.streams[key] = ts
        if ts > self.timestamp:
            self.timestamp = ts
        return Verdict.OK

    def accept(self, frame: bytes | bytearray | memoryview, msg_id: int) -> bool:
        """Policy decision for one complete, CRC-valid frame; counts the outcome."""
        v = self.check(frame)
        st = self.stats
        if v is Verdict.OK:
            st.rx_signed_ok += 1
            cb = self.on_valid
            if cb is not None:
                cb(frame[5], frame[6])
            return True
        if not self.require or msg_id in self.allow_unsigned:
            st.rx_accepted_unsigned += 1
            return True
        st.rx_rejected += 1
        setattr(st, _REJECT_FIELD[v], getattr(st, _REJECT_FIELD[v]) + 1)
        sysid = frame[5] if len(frame) > 6 and frame[0] == STX_V2 else (frame[3] if len(frame) > 4 else -1)
        compid = frame[6] if len(frame) > 6 and frame[0] == STX_V2 else (frame[4] if len(frame) > 4 else -1)
        self.last_reject = (v, sysid, compid, msg_id)
        if st.rx_rejected == 1 or st.rx_rejected % 1000 == 0:
            log.warning("MAVLink signing (link %d): dropped a frame from %s/%s, msg %d: %s "
                        "(%d dropped so far)", self.link_id, sysid, compid, msg_id, v.value, st.rx_rejected)
        return False


def _crc(head: bytes | bytearray, crc_extra: int) -> bytes:
    from pymavlink.dialects.v20 import common as _common  # the fast C CRC when available
    c = _common.x25crc(bytes(head[1:]))
    c.accumulate(bytes((crc_extra & 0xFF,)))
    return struct.pack("<H", c.crc)


# ---------------------------------------------------------------------- wiring helpers
def signing_from_file(path: str | os.PathLike[str], *, require: bool = True, link_id: int = 0,
                      backend: str = "pymavlink") -> SigningState:
    """The companion's signing state from ``--signing-key FILE`` (wall-clock timestamps).

    Raises SigningKeyError for an unsafe/malformed key file, or when the backend cannot sign.
    """
    if backend != "pymavlink":
        raise SigningKeyError(f"MAVLink signing needs the pymavlink link backend (got {backend!r}); "
                              f"use --backend pymavlink")
    key = load_key_file(path)
    log.info("MAVLink signing on (key id %s, link id %d, %s)", key.key_id, link_id,
             "unsigned input rejected" if require else "unsigned input accepted")
    return SigningState(key, link_id, require=require)


def apply_lockstep_signing(run, key: SigningKey, *, require: bool = True, link_id: int = 0,
                           sim_require: bool | None = None) -> None:
    """Sign both ends of a lockstep run (``harness.lockstep.LockstepRun`` or any object with ``.sim``
    (a ``sitl.sim.Simulation``) and ``.link`` (a ``PymavlinkLink``) and ``.clock``) before it runs.

    Both ends take their timestamps from simulated time (the SITL's SYSTEM_TIME epoch plus the
    simulation / companion clock), so a run stays deterministic.
    """
    base = unix_ns_to_ticks(EPOCH_US * 1000)
    clock = run.clock
    run.sim.enable_signing(key, require=require if sim_require is None else sim_require,
                           clock="sim")
    run.link.enable_signing(SigningState(key, link_id, require=require,
                                         now_ticks=lambda: base + clock.now_ns() // 10_000))
