"""PX4-like MAVLink endpoint of the SITL: sans-I/O, on pymavlink's generated ``common`` dialect.

Bytes in (:meth:`Port.write`, any chunking) are parsed by a per-port
``pymavlink.dialects.v20.common.MAVLink`` object (``robust_parsing``: garbage, bad CRCs and truncated
frames become counted ``BAD_DATA`` and never raise); frames out are ``msg.pack(mav)`` with our own
sequence counter, one receiver call per frame. Identity: system 1, component 1 (autopilot),
MAVLink 2, HEARTBEAT type 2 (quadrotor), autopilot 12 (PX4).

Streams (per port; defaults of PX4's *Onboard* link, or of the *Normal* GCS link plus PX4 SITL's
extra streams), changed by MAV_CMD_SET_MESSAGE_INTERVAL (511; up to one per physics step):

============================  =======  ======  =========================================
message                       onboard  normal  source
============================  =======  ======  =========================================
HEARTBEAT (0)                 1        1       + one extra at once on every mode/arm change
SYS_STATUS (1)                5        1       health: gyro, accel, mag, baro, GPS, range,
                                               PREARM_CHECK (= arming would pass now)
SYSTEM_TIME (2)               1        1       fixed epoch + sim time (deterministic)
GPS_RAW_INT (24)              5        1
ATTITUDE (30)                 100      50      rates = filtered gyro (vehicle_angular_velocity)
ATTITUDE_QUATERNION (31)      50       50
LOCAL_POSITION_NED (32)       30       50
GLOBAL_POSITION_INT (33)      50       50      home/origin at :data:`ORIGIN_LAT_DEG` ...
ATTITUDE_TARGET (83)          10       50
VFR_HUD (74)                  10       4
HIGHRES_IMU (105)             50       0
DISTANCE_SENSOR (132)         10       0       cm; signal_quality 0 when out of range
ALTITUDE (141)                10       1
BATTERY_STATUS (147)          0.5      0.5
HOME_POSITION (242)           0.5      0.5     and on request
EXTENDED_SYS_STATE (245)      5        1       landed_state 1 / 2 (3 / 4 in takeoff / land)
ODOMETRY (331)                30       0       velocity in body FRD (child frame)
============================  =======  ======  =========================================

Handled: HEARTBEAT (peer bookkeeping), SET_ATTITUDE_TARGET (MAV_FWDEXTSP, target 0 or ours, then
:meth:`sitl.commander.Commander.on_attitude_target`), COMMAND_LONG / COMMAND_INT (176, 400, 21, 22,
20, 185, 192, 179, 410, 511, 510, 512, 520, 245, 246; unknown -> UNSUPPORTED; every command
addressed to us gets a COMMAND_ACK; NaN params = not given), PARAM_REQUEST_LIST / _READ / PARAM_SET
(byte-wise INT32, PARAM_VALUE echo on every port), TIMESYNC (answered, tc1 in ns of sim time), PING.
Messages for another system (or another component of ours) are ignored and counted.

MAVLink 2 signing (:meth:`MavlinkEndpoint.enable_signing`, like PX4's ``MAV_SIGN_CFG``): every port
signs what it sends with its own link id (its index: ``default`` 0, the next port 1, ...) and, when
signing is required, drops every unsigned, wrongly signed or replayed frame before it is handled,
except RADIO_STATUS, ADSB_VEHICLE and COLLISION (PX4's accept-unsigned list). Dropped frames are
counted per port (``rx_sig_rejected`` and ``rx_sig_<reason>``). The secret is never logged.
``Port.write(data, source)`` remembers where bytes came from (a datagram: a partial frame at its
end is discarded instead of being joined to the next datagram); ``Port.on_accepted_source`` is called
with the source of every chunk that held at least one accepted frame (the UDP front end follows
only such sources, so a forged sender cannot redirect the telemetry).
"""

from __future__ import annotations

import collections
import heapq
import logging
import math
from collections.abc import Callable
from operator import attrgetter
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from mavcommon.signing import EPOCH_US  # SYSTEM_TIME = this + sim time
from sitl.commander import FORCE_MAGIC, MavResult
from sitl.flight_control import q_conj, q_mul
from sitl.mavwire import FrameDecoder, FrameEncoder, split_frames

__all__ = ["Port", "MavlinkEndpoint", "ORIGIN_LAT_DEG", "ORIGIN_LON_DEG", "ORIGIN_ALT_M",
           "ned_to_geodetic", "ONBOARD_RATES_HZ", "NORMAL_RATES_HZ", "MAX_STREAM_RATE_HZ"]

log = logging.getLogger(__name__)

SYSID = 1
COMPID = 1
#: Geodetic position of the local NED origin (PX4 SITL's default home, Zurich).
ORIGIN_LAT_DEG = 47.397742
ORIGIN_LON_DEG = 8.545594
ORIGIN_ALT_M = 488.0  # m AMSL of local down = 0
EARTH_RADIUS_M = 6371000.0
MAX_STREAM_RATE_HZ = 1000.0
_MAG_NED_GAUSS = (0.21, 0.0, 0.43)
_PARAMS_PER_STEP = 8  # PARAM_VALUEs sent per physics step while answering PARAM_REQUEST_LIST
MAX_RX_CHUNKS = 8192  # byte chunks queued per port before the oldest are dropped (a flood cannot grow memory)
_DECODER = FrameDecoder(mavlink)  # fast path for chunks of whole, valid frames (pymavlink's result)

M = mavlink
ONBOARD_RATES_HZ: dict[int, float] = {
    M.MAVLINK_MSG_ID_HEARTBEAT: 1.0, M.MAVLINK_MSG_ID_SYS_STATUS: 5.0,
    M.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0, M.MAVLINK_MSG_ID_GPS_RAW_INT: 5.0,
    M.MAVLINK_MSG_ID_ATTITUDE: 100.0, M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 50.0,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 30.0, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 50.0,
    M.MAVLINK_MSG_ID_ATTITUDE_TARGET: 10.0, M.MAVLINK_MSG_ID_VFR_HUD: 10.0,
    M.MAVLINK_MSG_ID_HIGHRES_IMU: 50.0, M.MAVLINK_MSG_ID_DISTANCE_SENSOR: 10.0,
    M.MAVLINK_MSG_ID_ALTITUDE: 10.0, M.MAVLINK_MSG_ID_BATTERY_STATUS: 0.5,
    M.MAVLINK_MSG_ID_HOME_POSITION: 0.5, M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 5.0,
    M.MAVLINK_MSG_ID_ODOMETRY: 30.0,
}
NORMAL_RATES_HZ: dict[int, float] = {
    M.MAVLINK_MSG_ID_HEARTBEAT: 1.0, M.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    M.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0, M.MAVLINK_MSG_ID_GPS_RAW_INT: 1.0,
    M.MAVLINK_MSG_ID_ATTITUDE: 50.0, M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 50.0,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 50.0, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 50.0,
    M.MAVLINK_MSG_ID_ATTITUDE_TARGET: 50.0, M.MAVLINK_MSG_ID_VFR_HUD: 4.0,
    M.MAVLINK_MSG_ID_HIGHRES_IMU: 0.0, M.MAVLINK_MSG_ID_DISTANCE_SENSOR: 0.0,
    M.MAVLINK_MSG_ID_ALTITUDE: 1.0, M.MAVLINK_MSG_ID_BATTERY_STATUS: 0.5,
    M.MAVLINK_MSG_ID_HOME_POSITION: 0.5, M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
    M.MAVLINK_MSG_ID_ODOMETRY: 0.0,
}

_SENSORS = (M.MAV_SYS_STATUS_SENSOR_3D_GYRO | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL
            | M.MAV_SYS_STATUS_SENSOR_3D_MAG | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
            | M.MAV_SYS_STATUS_SENSOR_GPS | M.MAV_SYS_STATUS_SENSOR_LASER_POSITION
            | M.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL | M.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
            | M.MAV_SYS_STATUS_SENSOR_YAW_POSITION | M.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
            | M.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL | M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
            | M.MAV_SYS_STATUS_AHRS | M.MAV_SYS_STATUS_SENSOR_BATTERY)
_PREARM = M.MAV_SYS_STATUS_PREARM_CHECK
_CAPABILITIES = (M.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT
                 | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                 | M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
                 | M.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2)
_FLIGHT_SW_VERSION = (1 << 24) | (15 << 16) | (0 << 8) | 255  # "v1.15.0 release"
_NAN = math.nan


_EAST_RADIUS_M = EARTH_RADIUS_M * math.cos(math.radians(ORIGIN_LAT_DEG))  # of the origin's parallel


def ned_to_geodetic(n: float, e: float, d: float) -> tuple[float, float, float]:
    """Local NED (m) -> (lat deg, lon deg, alt m AMSL), equirectangular about the origin."""
    lat = ORIGIN_LAT_DEG + math.degrees(n / EARTH_RADIUS_M)
    lon = ORIGIN_LON_DEG + math.degrees(e / _EAST_RADIUS_M)
    return lat, lon, ORIGIN_ALT_M - d


def _geodetic_to_ned(lat: float, lon: float, alt: float) -> tuple[float, float, float]:
    n = math.radians(lat - ORIGIN_LAT_DEG) * EARTH_RADIUS_M
    e = math.radians(lon - ORIGIN_LON_DEG) * EARTH_RADIUS_M * math.cos(math.radians(ORIGIN_LAT_DEG))
    return n, e, ORIGIN_ALT_M - alt


def _message_builder(cls: type, args: Callable[[], tuple]) -> Callable[[], Any]:
    """Builder of the message ``cls(*args())``."""
    return lambda: cls(*args())


def _cms(x: float) -> int:
    """m/s -> cm/s, int16 saturated (GLOBAL_POSITION_INT)."""
    return max(-32768, min(32767, int(round(x * 100))))


def _rot_to_body(q, v):
    """R(q)^T v: a NED vector in body FRD."""
    p = q_mul(q_mul(q_conj(q), (0.0, v[0], v[1], v[2])), q)
    return (p[1], p[2], p[3])


_MSG_ID = attrgetter("msg_id")


class _Stream:
    __slots__ = ("msg_id", "interval_us", "due_us")

    def __init__(self, msg_id: int, interval_us: int, due_us: int) -> None:
        self.msg_id = msg_id
        self.interval_us = interval_us
        self.due_us = due_us


class Port:
    """One MAVLink link of the autopilot (like one PX4 ``mavlink`` instance).

    ``write(bytes)`` hands it bytes from the peer (delivered after the simulation's link latency);
    ``set_receiver(fn)`` registers the callable that gets every frame the autopilot emits on this
    link, one call per frame, as it is emitted.
    """

    def __init__(self, endpoint: MavlinkEndpoint, name: str, mode: str, link_id: int = 0) -> None:
        if mode not in ("onboard", "normal"):
            raise ValueError(f"port mode: expected 'onboard' or 'normal', got {mode!r}")
        self.name = name
        self.mode = mode
        self.link_id = link_id
        self.signing = None  # companion.link.signing.SigningState when signing is on
        self.on_accepted_source: Callable[[Any], None] | None = None
        self._ep = endpoint
        self._rx = mavlink.MAVLink(None, srcSystem=SYSID, srcComponent=COMPID)
        self._rx.robust_parsing = True
        self._tx = mavlink.MAVLink(None, srcSystem=SYSID, srcComponent=COMPID)
        self._enc = FrameEncoder(SYSID, COMPID, mavlink)  # = msg.pack(self._tx), faster
        self._receiver: Callable[[bytes], None] | None = None
        self._queue: collections.deque[tuple[float, bytes, Any]] = collections.deque()
        defaults = ONBOARD_RATES_HZ if mode == "onboard" else NORMAL_RATES_HZ
        self.default_rates_hz = dict(defaults)
        self._streams: dict[int, _Stream] = {}
        self._active: list[_Stream] = []
        # heap of (due_us, msg_id, stream) over _active: _emit visits only the streams that are due
        self._schedule: list[tuple[int, int, _Stream]] = []
        self._next_due_us = 0
        for mid, hz in defaults.items():
            self._configure(mid, hz, 0)
        self._param_queue: collections.deque[int] = collections.deque()
        self.peer: tuple[int, int] | None = None  # (sysid, compid) of the last HEARTBEAT seen
        self.stats = collections.Counter()

    # --- public API --------------------------------------------------------------------------
    def write(self, data: bytes, source: Any = None) -> None:
        """Bytes from the peer; ``source`` (e.g. a UDP address) is reported back through
        :attr:`on_accepted_source` once a frame in them has been accepted."""
        if not data:
            return
        q = self._queue
        if len(q) >= MAX_RX_CHUNKS:
            q.popleft()
            self.stats["rx_dropped_overflow"] += 1
        ep = self._ep
        due = ep.now_s() + ep.latency_s
        q.append((due, bytes(data), source))
        if not ep.pending or due < ep.rx_due_s:  # (a lower bound if it is not the head: harmless)
            ep.rx_due_s = due
        ep.pending = True

    def set_receiver(self, fn: Callable[[bytes], None] | None) -> None:
        self._receiver = fn

    def stream_rate_hz(self, msg_id: int) -> float:
        st = self._streams.get(msg_id)
        return 0.0 if st is None or st.interval_us <= 0 else 1e6 / st.interval_us

    # --- internals -----------------------------------------------------------------------------
    def _configure(self, msg_id: int, hz: float, now_us: int) -> None:
        if hz <= 0:
            self._streams.pop(msg_id, None)
        else:
            hz = min(hz, MAX_STREAM_RATE_HZ)
            self._streams[msg_id] = _Stream(msg_id, max(1, int(round(1e6 / hz))), now_us)
        self._active = sorted(self._streams.values(), key=_MSG_ID)
        self._rebuild_schedule()
        self._next_due_us = now_us

    def _rebuild_schedule(self) -> None:
        sched = [(st.due_us, st.msg_id, st) for st in self._active]
        heapq.heapify(sched)
        self._schedule = sched

    def send(self, msg) -> None:
        fn = self._receiver
        if fn is None:
            return
        tx = self._tx
        buf = self._enc.frame(msg, tx.seq, tx)
        tx.seq = (tx.seq + 1) & 0xFF
        if self.signing is not None:
            buf = self.signing.sign_frame(buf, msg.crc_extra)
        self._transmit(fn, buf)

    def send_args(self, cls: type, args: tuple) -> None:
        """``send(cls(*args))`` without building the message object (same bytes)."""
        fn = self._receiver
        if fn is None:
            return
        tx = self._tx
        buf = self._enc.frame_args(cls, args, tx.seq, tx)
        tx.seq = (tx.seq + 1) & 0xFF
        if self.signing is not None:
            buf = self.signing.sign_frame(buf, cls.crc_extra)
        self._transmit(fn, buf)

    def _transmit(self, fn: Callable[[bytes], None], buf: bytes) -> None:
        self.stats["tx"] += 1
        try:
            fn(buf)
        except Exception:  # a broken receiver must not stop the autopilot
            self.stats["receiver_errors"] += 1
            log.exception("port %s: receiver raised", self.name)

    def _deliver(self, t_s: float) -> None:
        q = self._queue
        n = len(q)  # bytes written while we dispatch (a synchronous reply) wait for the next step
        while n and q[0][0] <= t_s + 1e-9:
            n -= 1
            _, data, source = q.popleft()
            self.stats["rx_bytes"] += len(data)
            msgs = self._fast_parse(data)
            try:
                if msgs is None:
                    msgs = self._rx.parse_buffer(data)
            except Exception as exc:  # robust_parsing should prevent this; never let it through
                self.stats["rx_parse_errors"] += 1
                log.warning("port %s: parser error %s", self.name, exc)
                self._new_parser()
                continue
            if source is not None and self._rx.buf_len():
                # a datagram (source given) holds whole frames: a partial one at its end must not
                # swallow the next datagram (a forger could otherwise null every genuine frame)
                self.stats["rx_truncated_datagrams"] += 1
                self._new_parser()
            if msgs:
                accepted = False
                sg = self.signing
                for m in msgs:
                    if sg is not None and m.get_msgId() >= 0 and not self._signature_ok(sg, m):
                        continue
                    accepted = accepted or m.get_msgId() >= 0
                    self._ep.handle(self, m)
                if accepted and source is not None and self.on_accepted_source is not None:
                    self.on_accepted_source(source)

    def _fast_parse(self, data: bytes) -> list | None:
        """The messages of a chunk of whole, valid frames (as ``parse_buffer`` would return them),
        or None: the parser holds a partial frame, or the chunk has anything else in it."""
        if self._rx.buf_len():
            return None
        spans = split_frames(data)
        if spans is None:
            return None
        out = []
        dec = _DECODER.decode
        for start, flen in spans:
            try:
                m = dec(bytearray(data[start:start + flen]))
            except Exception:  # pymavlink reports it (BAD_DATA)
                return None
            if m is None:
                return None
            out.append(m)
        return out

    def _new_parser(self) -> None:
        self._rx = mavlink.MAVLink(None, srcSystem=SYSID, srcComponent=COMPID)
        self._rx.robust_parsing = True

    def _signature_ok(self, sg, m) -> bool:
        try:
            raw = m.get_msgbuf()
        except Exception:  # a message object without its frame: cannot be verified
            raw = b""
        if sg.accept(raw, m.get_msgId()):
            return True
        v = sg.last_reject[0].name.lower() if sg.last_reject else "unknown"
        self.stats["rx_sig_rejected"] += 1
        self.stats[f"rx_sig_{v}"] += 1
        self._ep.stats["rx_sig_rejected"] += 1
        return False

    def _emit(self, now_us: int) -> None:
        if now_us < self._next_due_us:
            return
        # the due streams, sent in message-id order (as a walk over _active would send them)
        sched = self._schedule
        heappop, heappush = heapq.heappop, heapq.heappush
        due = []
        while sched and sched[0][0] <= now_us:
            due.append(heappop(sched)[2])
        if len(due) > 1:
            due.sort(key=_MSG_ID)
        ep = self._ep
        builders, arg_builders = ep._builders, ep._arg_builders
        for st in due:
            mid = st.msg_id
            if self._receiver is not None:
                ab = arg_builders.get(mid)
                if ab is not None:
                    self.send_args(ab[0], ab[1]())
                else:
                    b = builders.get(mid)
                    msg = b() if b is not None else None
                    if msg is not None:
                        self.send(msg)
            st.due_us += st.interval_us
            if st.due_us <= now_us:
                st.due_us = now_us + st.interval_us
            heappush(sched, (st.due_us, mid, st))
        if self._schedule is not sched:  # streams reconfigured from inside a receiver
            self._rebuild_schedule()
            sched = self._schedule
        nxt = now_us + 10_000_000
        if sched and sched[0][0] < nxt:
            nxt = sched[0][0]
        self._next_due_us = nxt

    def _emit_params(self) -> None:
        pq = self._param_queue
        ep = self._ep
        for _ in range(min(_PARAMS_PER_STEP, len(pq))):
            self.send(ep.param_value_msg(ep.params.name_at(pq.popleft())))


class MavlinkEndpoint:
    """Autopilot side of every MAVLink port: parses, dispatches, answers, streams.

    ``ctx`` is the simulation (duck-typed): ``t_s``, ``t_us``, ``est`` (VehicleEstimate) and
    ``est_t_us`` (when it was sampled; stamps ATTITUDE & co. as PX4 stamps with the sample time),
    ``commander``, ``params``, ``rate_ctrl``, ``allocator``, ``range_limits_m``.
    """

    def __init__(self, ctx, latency_s: float = 0.0) -> None:
        self.ctx = ctx
        self.latency_s = float(latency_s)
        self.ports: dict[str, Port] = {}
        self.pending = False  #: some port has queued input
        self.rx_due_s = math.inf  #: earliest delivery time of the queued input (when pending)
        self.stats = collections.Counter()
        self._heartbeat_now = False
        self._signing: tuple | None = None
        self._statustext_queue: list[tuple[int, str]] = []
        # streams built as constructor arguments: msg id -> (message class, args builder). The
        # stream path frames the arguments directly (Port.send_args); build() makes the message.
        self._arg_builders: dict[int, tuple[type, Callable[[], tuple]]] = {
            M.MAVLINK_MSG_ID_SYS_STATUS: (M.MAVLink_sys_status_message, self._sys_status_args),
            M.MAVLINK_MSG_ID_GPS_RAW_INT: (M.MAVLink_gps_raw_int_message, self._gps_raw_int_args),
            M.MAVLINK_MSG_ID_ATTITUDE: (M.MAVLink_attitude_message, self._attitude_args),
            M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: (M.MAVLink_attitude_quaternion_message,
                                                   self._attitude_quaternion_args),
            M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: (M.MAVLink_local_position_ned_message,
                                                  self._local_position_ned_args),
            M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: (M.MAVLink_global_position_int_message,
                                                   self._global_position_int_args),
            M.MAVLINK_MSG_ID_ATTITUDE_TARGET: (M.MAVLink_attitude_target_message, self._attitude_target_args),
            M.MAVLINK_MSG_ID_VFR_HUD: (M.MAVLink_vfr_hud_message, self._vfr_hud_args),
            M.MAVLINK_MSG_ID_HIGHRES_IMU: (M.MAVLink_highres_imu_message, self._highres_imu_args),
            M.MAVLINK_MSG_ID_DISTANCE_SENSOR: (M.MAVLink_distance_sensor_message, self._distance_sensor_args),
            M.MAVLINK_MSG_ID_ALTITUDE: (M.MAVLink_altitude_message, self._altitude_args),
            M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: (M.MAVLink_extended_sys_state_message,
                                                  self._extended_sys_state_args),
            M.MAVLINK_MSG_ID_ODOMETRY: (M.MAVLink_odometry_message, self._odometry_args),
        }
        self._builders: dict[int, Callable[[], Any]] = {
            M.MAVLINK_MSG_ID_HEARTBEAT: self._heartbeat,
            M.MAVLINK_MSG_ID_SYSTEM_TIME: self._system_time,
            M.MAVLINK_MSG_ID_BATTERY_STATUS: self._battery_status,
            M.MAVLINK_MSG_ID_HOME_POSITION: self._home_position,
            M.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self._autopilot_version,
        }
        self._builders.update((mid, _message_builder(cls, args))
                              for mid, (cls, args) in self._arg_builders.items())
        self._handlers: dict[int, Callable[[Port, Any], None]] = {
            M.MAVLINK_MSG_ID_HEARTBEAT: self._on_heartbeat,
            M.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET: self._on_set_attitude_target,
            M.MAVLINK_MSG_ID_COMMAND_LONG: self._on_command_long,
            M.MAVLINK_MSG_ID_COMMAND_INT: self._on_command_int,
            M.MAVLINK_MSG_ID_PARAM_REQUEST_LIST: self._on_param_request_list,
            M.MAVLINK_MSG_ID_PARAM_REQUEST_READ: self._on_param_request_read,
            M.MAVLINK_MSG_ID_PARAM_SET: self._on_param_set,
            M.MAVLINK_MSG_ID_TIMESYNC: self._on_timesync,
            M.MAVLINK_MSG_ID_PING: self._on_ping,
        }

    # ------------------------------------------------------------------ ports & time
    def now_s(self) -> float:
        return self.ctx.t_s

    @property
    def params(self):
        return self.ctx.params

    def add_port(self, name: str, mode: str = "onboard") -> Port:
        if name in self.ports:
            raise ValueError(f"port {name!r} exists already")
        p = Port(self, name, mode, link_id=len(self.ports))
        self.ports[name] = p
        if self._signing is not None:
            p.signing = self._new_signing_state(p.link_id)
        return p

    def enable_signing(self, key, *, require: bool = True, now_ticks: Callable[[], int] | None = None) -> None:
        """MAVLink 2 signing on every port (present and future), like PX4 with a key and
        ``MAV_SIGN_CFG`` = 2 (``require``) or 0 (sign outgoing only, accept everything).

        ``key`` is a :class:`companion.link.signing.SigningKey`; ``now_ticks`` gives the signing
        timestamp (default: the wall clock).
        """
        from mavcommon.signing import PX4_UNSIGNED_ALLOWED, SigningState  # only signing needs it

        self._signing = (key, bool(require), now_ticks, SigningState, PX4_UNSIGNED_ALLOWED)
        for p in self.ports.values():
            p.signing = self._new_signing_state(p.link_id)
        log.info("MAVLink signing on (key id %s, %s)", key.key_id,
                 "unsigned input rejected except RADIO_STATUS/ADSB_VEHICLE/COLLISION" if require
                 else "unsigned input accepted (MAV_SIGN_CFG 0)")

    def _new_signing_state(self, link_id: int):
        key, require, now_ticks, cls, allowed = self._signing
        return cls(key, link_id, require=require, allow_unsigned=allowed, now_ticks=now_ticks)

    @property
    def signing_enabled(self) -> bool:
        return self._signing is not None

    def deliver(self, t_s: float) -> None:
        """Hand every due incoming byte chunk to its port's parser and dispatch the messages."""
        self.pending = False
        due = math.inf
        for p in self.ports.values():
            p._deliver(t_s)
            q = p._queue
            if q:
                self.pending = True
                if q[0][0] < due:  # delivery goes head first: only heads decide when it is due
                    due = q[0][0]
        self.rx_due_s = due

    def emit(self, now_us: int) -> None:
        """Send what is due now: queued STATUSTEXTs, an extra HEARTBEAT, streams, PARAM_VALUEs."""
        if self._statustext_queue:
            q, self._statustext_queue = self._statustext_queue, []
            for sev, text in q:
                msg = M.MAVLink_statustext_message(sev, text.encode("ascii", "replace")[:50])
                for p in self.ports.values():
                    p.send(msg)
        if self._heartbeat_now:
            self._heartbeat_now = False
            msg = self._heartbeat()
            for p in self.ports.values():
                p.send(msg)
        for p in self.ports.values():
            if now_us >= p._next_due_us:
                p._emit(now_us)
            if p._param_queue:
                p._emit_params()

    def statustext(self, severity: int, text: str) -> None:
        self._statustext_queue.append((int(severity), str(text)))

    def heartbeat_soon(self) -> None:
        self._heartbeat_now = True

    def broadcast(self, msg) -> None:
        for p in self.ports.values():
            p.send(msg)

    # ------------------------------------------------------------------ stream builders
    def build(self, msg_id: int):
        b = self._builders.get(msg_id)
        return b() if b is not None else None

    def _tboot_ms(self) -> int:
        return self.ctx.t_us // 1000

    def _sample_ms(self) -> int:
        """time_boot_ms of the current estimate (PX4 stamps with the sample's time)."""
        return self.ctx.est_t_us // 1000

    def _heartbeat(self):
        c = self.ctx.commander
        return M.MAVLink_heartbeat_message(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, c.base_mode,
                                           c.custom_mode, c.system_status, 3)

    def _sys_status_args(self) -> tuple:
        c = self.ctx.commander
        health = _SENSORS | (_PREARM if c.armable else 0)
        v_mv, cur_ca, rem = self._battery()
        return (_SENSORS | _PREARM, _SENSORS | _PREARM, health, 250, v_mv, cur_ca, rem, 0, 0, 0, 0, 0, 0,
                0, 0, 0)  # (the extended sensor bits: the constructor's defaults)

    def _battery(self) -> tuple[int, int, int]:
        p, c = self.ctx.params, self.ctx.commander
        cap = float(p["BAT1_CAPACITY"])
        soc = 1.0 - c.battery_used_mah / cap if cap > 0 else 1.0
        soc = min(max(soc, 0.0), 1.0)
        cells = max(1, int(p["BAT1_N_CELLS"]))
        v_cell = float(p["BAT1_V_EMPTY"]) + (float(p["BAT1_V_CHARGED"]) - float(p["BAT1_V_EMPTY"])) * soc
        v = cells * v_cell - 0.01 * cells * c.battery_current_a
        return int(v * 1000), int(c.battery_current_a * 100), int(round(soc * 100))

    def _system_time(self):
        return M.MAVLink_system_time_message(EPOCH_US + self.ctx.t_us, self._tboot_ms())

    def _gps_raw_int_args(self) -> tuple:
        e = self.ctx.est
        lat, lon, alt = ned_to_geodetic(*e.pos)
        vn, ve = e.vel[0], e.vel[1]
        cog = int(math.degrees(math.atan2(ve, vn)) % 360.0 * 100) % 36000
        return (self.ctx.est_t_us, 3, int(lat * 1e7), int(lon * 1e7), int(alt * 1000), 70, 100,
                int(math.hypot(vn, ve) * 100), cog, 14, int(alt * 1000), 500, 800, 200, 0, 0)

    def _attitude_args(self) -> tuple:
        e = self.ctx.est
        r, p, y = e.euler
        w = self.ctx.rate_ctrl.rate
        return (self._sample_ms(), r, p, y, w[0], w[1], w[2])

    def _attitude_quaternion_args(self) -> tuple:
        q = self.ctx.est.q
        w = self.ctx.rate_ctrl.rate
        return (self._sample_ms(), q[0], q[1], q[2], q[3], w[0], w[1], w[2], (0, 0, 0, 0))

    def _local_position_ned_args(self) -> tuple:
        e = self.ctx.est
        p, v = e.pos, e.vel
        return (self._sample_ms(), p[0], p[1], p[2], v[0], v[1], v[2])

    def _global_position_int_args(self) -> tuple:
        e = self.ctx.est
        p, v = e.pos, e.vel
        lat, lon, alt = ned_to_geodetic(*p)
        home_d = self.ctx.commander.home_ned_m[2]
        hdg = int(math.degrees(e.yaw) % 360.0 * 100) % 36000
        return (self._sample_ms(), int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)),
                int(round((home_d - p[2]) * 1000)), _cms(v[0]), _cms(v[1]), _cms(v[2]), hdg)

    def _attitude_target_args(self) -> tuple:
        c = self.ctx.commander
        q = c.att_sp_q
        sp = self.ctx.rate_ctrl.rate_sp
        return (self._tboot_ms(), 0, q, sp[0], sp[1], sp[2], c.thrust_sp)

    def _vfr_hud_args(self) -> tuple:
        e, c = self.ctx.est, self.ctx.commander
        hdg = int(math.degrees(e.yaw) % 360.0) % 360
        gs = math.hypot(e.vel[0], e.vel[1])
        return (gs, gs, hdg, int(round(c.thrust_sp * 100)), ORIGIN_ALT_M - e.pos[2], -e.vel[2])

    def _highres_imu_args(self) -> tuple:
        e = self.ctx.est
        a, g = e.acc, e.gyro
        mag = _rot_to_body(e.q, _MAG_NED_GAUSS)
        alt = ORIGIN_ALT_M - e.pos[2]
        press = 1013.25 * (1.0 - 2.25577e-5 * alt) ** 5.25588
        return (self.ctx.est_t_us, a[0], a[1], a[2], g[0], g[1], g[2], mag[0], mag[1], mag[2], press,
                0.0, alt, 25.0, 0x1FFF, 0)

    def _distance_sensor_args(self) -> tuple:
        e = self.ctx.est
        lo, hi = self.ctx.range_limits_m
        lo_cm, hi_cm = int(round(lo * 100)), int(round(hi * 100))
        r = e.range_m
        if r == r and r >= 0:
            cur, quality = max(0, min(65535, int(round(r * 100)))), 100
        else:
            cur, quality = hi_cm + 1, 0
        return (self._sample_ms(), lo_cm, hi_cm, cur, M.MAV_DISTANCE_SENSOR_LASER, 0,
                M.MAV_SENSOR_ROTATION_PITCH_270, 0, 0.05, 0.05, (0.0, 0.0, 0.0, 0.0), quality)

    def _altitude_args(self) -> tuple:
        e, c = self.ctx.est, self.ctx.commander
        amsl = ORIGIN_ALT_M - e.pos[2]
        r = e.range_m
        terrain = amsl - r if r == r else _NAN
        return (self.ctx.est_t_us, amsl, amsl, -e.pos[2], c.home_ned_m[2] - e.pos[2], terrain, r)

    def _battery_status(self):
        v_mv, cur_ca, rem = self._battery()
        cells = max(1, int(self.ctx.params["BAT1_N_CELLS"]))
        cell_mv = v_mv // cells
        volts = [cell_mv if i < cells else 65535 for i in range(10)]
        return M.MAVLink_battery_status_message(0, M.MAV_BATTERY_FUNCTION_ALL, M.MAV_BATTERY_TYPE_LIPO,
                                                32767, volts, cur_ca,
                                                int(self.ctx.commander.battery_used_mah), -1, rem, 0,
                                                M.MAV_BATTERY_CHARGE_STATE_OK, (0, 0, 0, 0), 0, 0)

    def _home_position(self):
        h = self.ctx.commander.home_ned_m
        lat, lon, alt = ned_to_geodetic(*h)
        return M.MAVLink_home_position_message(int(round(lat * 1e7)), int(round(lon * 1e7)),
                                               int(round(alt * 1000)), h[0], h[1], h[2],
                                               (1.0, 0.0, 0.0, 0.0), 0.0, 0.0, 0.0, self.ctx.t_us)

    def _extended_sys_state_args(self) -> tuple:
        return (M.MAV_VTOL_STATE_UNDEFINED, int(self.ctx.commander.landed_state))

    def _odometry_args(self) -> tuple:
        e = self.ctx.est
        p, q = e.pos, e.q
        vb = _rot_to_body(q, e.vel)
        w = self.ctx.rate_ctrl.rate
        cov = [_NAN] + [0.0] * 20
        return (self.ctx.est_t_us, M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_BODY_FRD,
                p[0], p[1], p[2], q, vb[0], vb[1], vb[2], w[0], w[1], w[2],
                cov, cov, 0, M.MAV_ESTIMATOR_TYPE_AUTOPILOT, 100)

    def _autopilot_version(self):
        return M.MAVLink_autopilot_version_message(_CAPABILITIES, _FLIGHT_SW_VERSION,
                                                   _FLIGHT_SW_VERSION, 0, 0, [0] * 8, [0] * 8, [0] * 8,
                                                   0, 0, 0x5349544C, [0] * 18)

    def param_value_msg(self, name: str):
        ps = self.ctx.params
        return M.MAVLink_param_value_message(name.encode("ascii"), ps.wire_value(name),
                                             ps.type_of(name), len(ps), ps.index_of(name))

    # ------------------------------------------------------------------ incoming
    def handle(self, port: Port, msg) -> None:
        mid = msg.get_msgId()
        if mid < 0:  # BAD_DATA (garbage, bad CRC, truncated)
            port.stats["rx_bad"] += 1
            self.stats["rx_bad"] += 1
            n = port.stats["rx_bad"]
            if n == 1 or n % 1000 == 0:  # rate-limited: noise can produce thousands
                log.warning("port %s: %d bad frame(s)/garbage so far (last: %s)", port.name, n,
                            getattr(msg, "reason", ""))
            else:
                log.debug("port %s: bad data (%s)", port.name, getattr(msg, "reason", ""))
            return
        port.stats["rx_msgs"] += 1
        h = self._handlers.get(mid)
        if h is None:
            port.stats["rx_unhandled"] += 1
            return
        try:
            h(port, msg)
        except Exception:
            self.stats["handler_errors"] += 1
            log.exception("port %s: error handling %s", port.name, msg.get_type())

    @staticmethod
    def _for_us(target_system: Any, target_component: Any) -> bool:
        return target_system in (0, SYSID) and target_component in (0, COMPID)

    def _on_heartbeat(self, port: Port, m) -> None:
        port.peer = (m.get_srcSystem(), m.get_srcComponent())

    def _on_set_attitude_target(self, port: Port, m) -> None:
        if not self._for_us(m.target_system, m.target_component):
            self.stats["ignored_other_target"] += 1
            return
        if int(self.ctx.params["MAV_FWDEXTSP"]) != 1:
            self.stats["setpoints_ignored_fwdextsp"] += 1
            return
        ok = self.ctx.commander.on_attitude_target(self.ctx.t_s, int(m.type_mask), tuple(m.q),
                                                   float(m.body_roll_rate), float(m.body_pitch_rate),
                                                   float(m.body_yaw_rate), float(m.thrust))
        self.stats["setpoints_accepted" if ok else "setpoints_not_signal"] += 1

    def _ack(self, port: Port, m, command: int, result: int) -> None:
        port.send(M.MAVLink_command_ack_message(command, int(result), 0, 0, m.get_srcSystem(),
                                                m.get_srcComponent()))

    def _on_command_long(self, port: Port, m) -> None:
        if not self._for_us(m.target_system, m.target_component):
            self.stats["ignored_other_target"] += 1
            return
        p = (m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7)
        self._command(port, m, int(m.command), p, frame=None)

    def _on_command_int(self, port: Port, m) -> None:
        if not self._for_us(m.target_system, m.target_component):
            self.stats["ignored_other_target"] += 1
            return
        p = (m.param1, m.param2, m.param3, m.param4, m.x, m.y, m.z)
        self._command(port, m, int(m.command), p, frame=int(m.frame))

    def _command(self, port: Port, m, cmd: int, p: tuple, frame: int | None) -> None:
        self.stats["commands"] += 1
        try:
            result, after = self._run_command(port, cmd, p, frame)
        except Exception:
            log.exception("command %d failed", cmd)
            result, after = MavResult.FAILED, None
        if after is not None and result == MavResult.ACCEPTED and after[0] == "before_ack":
            port.send(after[1])
        self._ack(port, m, cmd, result)

    def _run_command(self, port: Port, cmd: int, p: tuple, frame: int | None):
        c = self.ctx.commander
        p = tuple(float(x) if isinstance(x, (int, float)) else _NAN for x in p)
        given = [x == x for x in p]
        if cmd == M.MAV_CMD_DO_SET_MODE:
            return c.command_set_mode(p[0], p[1], p[2]), None
        if cmd == M.MAV_CMD_COMPONENT_ARM_DISARM:
            action = int(round(p[0])) if given[0] and abs(p[0]) < 1e6 else -1  # PX4: lroundf
            if action not in (0, 1):
                self.statustext(2, f"Unsupported ARM_DISARM param: {p[0]:.3f}")
                return MavResult.DENIED, None
            force = given[1] and abs(p[1]) < 1e6 and int(round(p[1])) == FORCE_MAGIC
            return c.command_arm(action == 1, force), None
        if cmd == M.MAV_CMD_NAV_LAND:
            return c.command_land(), None
        if cmd == M.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return c.command_rtl(), None
        if cmd == M.MAV_CMD_NAV_TAKEOFF:
            alt = p[6]
            home_alt = ORIGIN_ALT_M - c.home_ned_m[2]
            return c.command_takeoff(alt, home_alt), None
        if cmd == M.MAV_CMD_DO_FLIGHTTERMINATION:
            if given[0] and p[0] > 0.5:
                return c.command_terminate(), None
            return MavResult.ACCEPTED, None
        if cmd == M.MAV_CMD_DO_REPOSITION:
            if frame is not None:  # COMMAND_INT: x/y are degE7
                lat = p[4] / 1e7 if given[4] and p[4] != 0 else _NAN
                lon = p[5] / 1e7 if given[5] and p[5] != 0 else _NAN
            else:
                lat, lon = p[4], p[5]
            n = e = d = _NAN
            if lat == lat and lon == lon:
                n, e, _ = _geodetic_to_ned(lat, lon, 0.0)
            if given[6]:
                d = ORIGIN_ALT_M - p[6]
            return c.command_reposition(n, e, d), None
        if cmd == M.MAV_CMD_DO_SET_HOME:
            use_current = (given[0] and p[0] >= 0.5) or not (given[4] and given[5] and given[6])
            if use_current:
                pos = self.ctx.est.pos
                c.set_home(pos[0], pos[1], pos[2])
            else:
                lat = p[4] / 1e7 if frame is not None else p[4]
                lon = p[5] / 1e7 if frame is not None else p[5]
                c.set_home(*_geodetic_to_ned(lat, lon, p[6]))
            return MavResult.ACCEPTED, ("before_ack", self._home_position())
        if cmd == M.MAV_CMD_GET_HOME_POSITION:
            return MavResult.ACCEPTED, ("before_ack", self._home_position())
        if cmd == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            return self._set_message_interval(port, p, given), None
        if cmd == M.MAV_CMD_GET_MESSAGE_INTERVAL:
            if not given[0]:
                return MavResult.DENIED, None
            mid = int(round(p[0]))
            st = port._streams.get(mid)
            iv = st.interval_us if st is not None else (-1 if mid in self._builders else 0)
            return MavResult.ACCEPTED, ("before_ack", M.MAVLink_message_interval_message(mid, iv))
        if cmd == M.MAV_CMD_REQUEST_MESSAGE:
            if not given[0]:
                return MavResult.DENIED, None
            mid = int(round(p[0]))
            if mid == M.MAVLINK_MSG_ID_MESSAGE_INTERVAL:
                sub = int(round(p[1])) if given[1] else 0
                st = port._streams.get(sub)
                iv = st.interval_us if st is not None else -1
                return MavResult.ACCEPTED, ("before_ack", M.MAVLink_message_interval_message(sub, iv))
            if mid == M.MAVLINK_MSG_ID_PARAM_VALUE:
                return MavResult.DENIED, None
            msg = self.build(mid)
            if msg is None:
                return MavResult.DENIED, None
            return MavResult.ACCEPTED, ("before_ack", msg)
        if cmd == M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            return MavResult.ACCEPTED, ("before_ack", self._autopilot_version())
        if cmd == M.MAV_CMD_PREFLIGHT_STORAGE:
            return MavResult.ACCEPTED, None
        if cmd == M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN:
            if c.armed:
                return MavResult.DENIED, None
            self.statustext(4, "SITL: reboot request ignored (parameters apply at once)")
            return MavResult.ACCEPTED, None
        log.info("unsupported command %d", cmd)
        return MavResult.UNSUPPORTED, None

    def _set_message_interval(self, port: Port, p: tuple, given: list) -> MavResult:
        if not given[0]:
            return MavResult.FAILED
        mid = int(round(p[0]))
        if mid == M.MAVLINK_MSG_ID_HEARTBEAT or mid not in self._builders or \
                mid == M.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return MavResult.FAILED
        for i in (2, 3, 6):  # param3/4/7 (response target) must be 0 or unset (PX4)
            if given[i] and int(p[i] + 0.5) != 0:
                return MavResult.FAILED
        iv = p[1] if given[1] else 0.0
        if iv < -1e-5:
            hz = 0.0
        elif iv > 1e-5:
            hz = 1e6 / iv
        else:
            hz = port.default_rates_hz.get(mid, 0.0)
        port._configure(mid, hz, self.ctx.t_us)
        log.info("port %s: message %d at %.3g Hz", port.name, mid, port.stream_rate_hz(mid))
        return MavResult.ACCEPTED

    def _param_name(self, raw: Any) -> str:
        if isinstance(raw, bytes):
            raw = raw.split(b"\x00", 1)[0].decode("ascii", "replace")
        return str(raw).split("\x00", 1)[0]

    def _on_param_request_list(self, port: Port, m) -> None:
        if not self._for_us(m.target_system, m.target_component):
            self.stats["ignored_other_target"] += 1
            return
        port._param_queue.clear()
        port._param_queue.extend(range(len(self.ctx.params)))

    def _on_param_request_read(self, port: Port, m) -> None:
        if not self._for_us(m.target_system, m.target_component):
            self.stats["ignored_other_target"] += 1
            return
        ps = self.ctx.params
        idx = int(m.param_index)
        if idx >= 0:
            if idx >= len(ps):
                self.statustext(6, f"[pm] unknown param index: {idx}")
                return
            name = ps.name_at(idx)
        else:
            name = self._param_name(m.param_id)
            if name not in ps:
                self.statustext(6, f"[pm] unknown param: {name}"[:50])
                return
        port.send(self.param_value_msg(name))

    def _on_param_set(self, port: Port, m) -> None:
        if not self._for_us(m.target_system, m.target_component):
            self.stats["ignored_other_target"] += 1
            return
        ps = self.ctx.params
        name = self._param_name(m.param_id)
        if name not in ps:
            self.statustext(6, f"[pm] unknown param: {name}"[:50])
            return
        if int(m.param_type) != ps.type_of(name):
            self.statustext(6, f"[pm] param types mismatch param: {name}"[:50])
            return
        try:
            ps.set_from_wire(name, float(m.param_value), int(m.param_type))
        except ValueError as exc:
            self.statustext(4, f"[pm] rejected {name}"[:50])
            log.warning("PARAM_SET %s rejected: %s", name, exc)
        self.broadcast(self.param_value_msg(name))

    def _on_timesync(self, port: Port, m) -> None:
        if m.tc1 == 0:
            port.send(M.MAVLink_timesync_message(self.ctx.t_us * 1000, m.ts1))

    def _on_ping(self, port: Port, m) -> None:
        if m.target_system == 0 and m.target_component == 0:
            port.send(M.MAVLink_ping_message(m.time_usec, m.seq, m.get_srcSystem(), m.get_srcComponent()))
