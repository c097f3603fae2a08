"""PX4-like MAVLink endpoint of the SITL: sans-I/O, on pymavlink's generated ``common`` dialect.

Modelled on PX4-Autopilot's src/modules/mavlink/ (mavlink_main.cpp: links and streams,
mavlink_receiver.cpp: incoming messages, mavlink_sign_control.cpp: signing). This module owns the
ports, dispatch, HEARTBEAT and SYSTEM_TIME; the parts live in :mod:`sitl.mavlink_port` (one link:
queue, parser, schedule), :mod:`sitl.mavlink_telemetry` (stream contents and default rates),
:mod:`sitl.mavlink_commands` (COMMAND_LONG / COMMAND_INT) and :mod:`sitl.mavlink_params`
(parameter protocol).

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
except RADIO_STATUS, ADSB_VEHICLE and COLLISION (PX4's ``unsigned_messages``). Dropped frames are
counted per port (``rx_sig_rejected`` and ``rx_sig_<reason>``). The secret is never logged.
``Port.write(data, source)`` remembers where bytes came from (a datagram: a partial frame at its
end is discarded instead of being joined to the next datagram); ``Port.on_accepted_source`` is called
with the source of every chunk that held at least one accepted frame (the UDP front end follows
only such sources, so a forged sender cannot redirect the telemetry).
"""

from __future__ import annotations

import collections
import logging
import math
from collections.abc import Callable
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from mavcommon.signing import EPOCH_US  # SYSTEM_TIME = this + sim time
from sitl.mavlink_commands import MavlinkCommands
from sitl.mavlink_params import ParamProtocol
from sitl.mavlink_port import MAX_RX_CHUNKS, Port
from sitl.mavlink_telemetry import (COMPID, EARTH_RADIUS_M, MAX_STREAM_RATE_HZ, NORMAL_RATES_HZ,
                                    ONBOARD_RATES_HZ, ORIGIN_ALT_M, ORIGIN_LAT_DEG, ORIGIN_LON_DEG,
                                    SYSID, TelemetryBuilders, message_builder, ned_to_geodetic)

__all__ = ["Port", "MavlinkEndpoint", "ORIGIN_LAT_DEG", "ORIGIN_LON_DEG", "ORIGIN_ALT_M",
           "ned_to_geodetic", "ONBOARD_RATES_HZ", "NORMAL_RATES_HZ", "MAX_STREAM_RATE_HZ",
           "MAX_RX_CHUNKS", "SYSID", "COMPID", "EARTH_RADIUS_M", "EPOCH_US"]

log = logging.getLogger(__name__)

M = mavlink


class MavlinkEndpoint(TelemetryBuilders, MavlinkCommands, ParamProtocol):
    """Autopilot side of every MAVLink port: parses, dispatches, answers, streams.

    ``ctx`` is the simulation (duck-typed): ``t_s``, ``t_us``, ``est`` (VehicleEstimate) and
    ``est_t_us`` (when it was sampled; stamps ATTITUDE & co. as PX4 stamps with the sample time),
    ``commander``, ``params``, ``rate_ctrl``, ``allocator``, ``range_limits_m``.
    """

    def __init__(self, ctx, latency_s: float = 0.0, telemetry_latency_s: float = 0.0) -> None:
        self.ctx = ctx
        self.latency_s = float(latency_s)  #: peer -> autopilot latency of every link, s
        #: autopilot -> peer latency of the Onboard links, us (whole microseconds of sim time)
        self.telemetry_latency_us = int(round(float(telemetry_latency_s) * 1e6))
        self.ports: dict[str, Port] = {}
        self.pending = False  #: some port has queued input
        self.rx_due_s = math.inf  #: earliest delivery time of the queued input (when pending)
        self.stats = collections.Counter()
        self._heartbeat_now = False
        self._signing: tuple | None = None
        self._statustext_queue: list[tuple[int, str]] = []
        self._statustext_id = 0  # id of the last chunked STATUSTEXT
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
        self._builders.update((mid, message_builder(cls, args))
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

        ``key`` is a :class:`mavcommon.signing.SigningKey`; ``now_ticks`` gives the signing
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
                if q[0].due_s < due:  # delivery goes head first: only heads decide when it is due
                    due = q[0].due_s
        self.rx_due_s = due

    def emit(self, now_us: int) -> None:
        """Send what is due now: delayed frames whose telemetry latency has passed, queued
        STATUSTEXTs, an extra HEARTBEAT, streams, PARAM_VALUEs."""
        for p in self.ports.values():
            if p._tx_delayed:
                p._release(now_us)
        if self._statustext_queue:
            q, self._statustext_queue = self._statustext_queue, []
            for sev, text in q:
                for msg in self._statustext_chunks(sev, text):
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

    def _statustext_chunks(self, severity: int, text: str) -> list:
        """STATUSTEXT as PX4's mavlink module sends a long text (MAVLink 2 chunking, as in
        src/modules/mavlink/streams/STATUSTEXT.hpp; PX4 main SIH sent its 51-character "Arming
        denied: Resolve system health failures first" as "...firs" + "t"): 50-byte pieces sharing
        a nonzero ``id``, their ``chunk_seq`` counting up; <= 50 bytes: one message, ``id`` 0."""
        raw = text.encode("ascii", "replace")
        if len(raw) <= 50:
            return [M.MAVLink_statustext_message(severity, raw, 0, 0)]
        self._statustext_id = self._statustext_id % 65535 + 1
        return [M.MAVLink_statustext_message(severity, raw[i:i + 50], self._statustext_id, k)
                for k, i in enumerate(range(0, len(raw), 50))]

    def statustext(self, severity: int, text: str) -> None:
        self._statustext_queue.append((int(severity), str(text)))

    def heartbeat_soon(self) -> None:
        self._heartbeat_now = True

    def broadcast(self, msg) -> None:
        for p in self.ports.values():
            p.send(msg)

    def _heartbeat(self):
        c = self.ctx.commander
        return M.MAVLink_heartbeat_message(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, c.base_mode,
                                           c.custom_mode, c.system_status, 3)

    def _system_time(self):
        return M.MAVLink_system_time_message(EPOCH_US + self.ctx.t_us, self._tboot_ms())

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

    def _on_timesync(self, port: Port, m) -> None:
        if m.tc1 == 0:
            port.send(M.MAVLink_timesync_message(self.ctx.t_us * 1000, m.ts1))

    def _on_ping(self, port: Port, m) -> None:
        if m.target_system == 0 and m.target_component == 0:
            port.send(M.MAVLink_ping_message(m.time_usec, m.seq, m.get_srcSystem(), m.get_srcComponent()))
