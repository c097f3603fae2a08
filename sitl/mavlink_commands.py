"""COMMAND_LONG / COMMAND_INT of the SITL autopilot: decode, run, acknowledge.

Follows ``MavlinkReceiver::handle_message_command_long`` / ``_command_int`` and the command handling
of ``Commander::handle_command`` (src/modules/mavlink/mavlink_receiver.cpp and
src/modules/commander/Commander.cpp in PX4-Autopilot): every command addressed to us gets one
COMMAND_ACK; NaN params mean "not given"; a reply message (HOME_POSITION, MESSAGE_INTERVAL, a
requested message) goes out before the ACK; an unknown command is UNSUPPORTED.
"""

from __future__ import annotations

import logging
import math
from typing import TYPE_CHECKING

from pymavlink.dialects.v20 import common as mavlink

from sitl.mavlink_telemetry import ORIGIN_ALT_M, geodetic_to_ned
from sitl.px4_modes import FORCE_MAGIC, MavResult

if TYPE_CHECKING:
    from sitl.mavlink_port import Port

__all__ = ["MavlinkCommands"]

log = logging.getLogger("sitl.mavlink_endpoint")  # the endpoint's logger: one name for its records

M = mavlink
#: Onboard-link streams of PX4 (mavlink_main.cpp configure_streams_to_default) that the SITL has no
#: data for: PX4 accepts SET_MESSAGE_INTERVAL for them, so the SITL accepts switching them off
_PX4_STREAMS_WITHOUT_DATA = frozenset({
    M.MAVLINK_MSG_ID_SCALED_PRESSURE, M.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW, M.MAVLINK_MSG_ID_RC_CHANNELS,
    M.MAVLINK_MSG_ID_TIMESYNC, M.MAVLINK_MSG_ID_ESTIMATOR_STATUS, M.MAVLINK_MSG_ID_WIND_COV,
    M.MAVLINK_MSG_ID_VIBRATION,
})
_NAN = math.nan


class MavlinkCommands:
    """Mixin of :class:`sitl.mavlink_endpoint.MavlinkEndpoint`: the command protocol."""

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
            result, reply = self._run_command(port, cmd, p, frame)
        except Exception:
            log.exception("command %d failed", cmd)
            result, reply = MavResult.FAILED, None
        if reply is not None and result == MavResult.ACCEPTED:  # the reply goes out before the ACK
            port.send(reply)
        self._ack(port, m, cmd, result)

    def _run_command(self, port: Port, cmd: int, p: tuple, frame: int | None):
        """Run ``cmd`` with ``p`` = (param1, ..., param7) (COMMAND_INT: x, y, z as param5..7;
        ``frame`` None for COMMAND_LONG) -> (result, the message to send before the ACK or None)."""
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
                n, e, _ = geodetic_to_ned(lat, lon, 0.0)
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
                c.set_home(*geodetic_to_ned(lat, lon, p[6]))
            return MavResult.ACCEPTED, self._home_position()
        if cmd == M.MAV_CMD_GET_HOME_POSITION:
            return MavResult.ACCEPTED, self._home_position()
        if cmd == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            return self._set_message_interval(port, p, given), None
        if cmd == M.MAV_CMD_GET_MESSAGE_INTERVAL:
            if not given[0]:
                return MavResult.DENIED, None
            mid = int(round(p[0]))
            st = port._streams.get(mid)
            iv = st.interval_us if st is not None else (-1 if mid in self._builders else 0)
            return MavResult.ACCEPTED, M.MAVLink_message_interval_message(mid, iv)
        if cmd == M.MAV_CMD_REQUEST_MESSAGE:
            if not given[0]:
                return MavResult.DENIED, None
            mid = int(round(p[0]))
            if mid == M.MAVLINK_MSG_ID_MESSAGE_INTERVAL:
                sub = int(round(p[1])) if given[1] else 0
                st = port._streams.get(sub)
                iv = st.interval_us if st is not None else -1
                return MavResult.ACCEPTED, M.MAVLink_message_interval_message(sub, iv)
            if mid == M.MAVLINK_MSG_ID_PARAM_VALUE:
                return MavResult.DENIED, None
            msg = self.build(mid)
            if msg is None:
                return MavResult.DENIED, None
            return MavResult.ACCEPTED, msg
        if cmd == M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            return MavResult.ACCEPTED, self._autopilot_version()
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
        if mid not in self._builders and mid in _PX4_STREAMS_WITHOUT_DATA and given[1] and p[1] < -1e-5:
            # PX4 has the stream but the SITL publishes no data for it: switching it off is a no-op
            return MavResult.ACCEPTED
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
