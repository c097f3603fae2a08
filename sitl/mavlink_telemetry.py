"""The SITL autopilot's telemetry: identity, default stream rates and the builders of each stream.

Each builder reads the simulation (``self.ctx``, see :class:`sitl.mavlink_endpoint.MavlinkEndpoint`)
and returns a message, or the constructor arguments of one (``*_args``: framed without building the
message object). Contents follow PX4's stream classes in src/modules/mavlink/streams/ of
PX4-Autopilot (e.g. ATTITUDE.hpp: rates = filtered gyro; GLOBAL_POSITION_INT.hpp: relative altitude
above home); the default rates are those of ``Mavlink::configure_streams_to_default`` in
src/modules/mavlink/mavlink_main.cpp (the *Onboard* link, and the *Normal* link plus PX4 SITL's
extra streams).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from sitl.flight_control import q_conj, q_mul

__all__ = ["SYSID", "COMPID", "ORIGIN_LAT_DEG", "ORIGIN_LON_DEG", "ORIGIN_ALT_M", "EARTH_RADIUS_M",
           "MAX_STREAM_RATE_HZ", "ONBOARD_RATES_HZ", "NORMAL_RATES_HZ", "SOURCE_PERIOD_US", "ned_to_geodetic",
           "geodetic_to_ned", "message_builder", "TelemetryBuilders"]

SYSID = 1
COMPID = 1
#: Geodetic position of the local NED origin (PX4 SITL's default home, Zurich).
ORIGIN_LAT_DEG = 47.397742
ORIGIN_LON_DEG = 8.545594
ORIGIN_ALT_M = 488.0  # m AMSL of local down = 0
EARTH_RADIUS_M = 6371000.0
MAX_STREAM_RATE_HZ = 1000.0
_MAG_NED_GAUSS = (0.21, 0.0, 0.43)

M = mavlink
#: msg id -> default rate in Hz on an (Onboard, Normal) link
_DEFAULT_RATES_HZ: dict[int, tuple[float, float]] = {
    M.MAVLINK_MSG_ID_HEARTBEAT: (1.0, 1.0), M.MAVLINK_MSG_ID_SYS_STATUS: (5.0, 1.0),
    M.MAVLINK_MSG_ID_SYSTEM_TIME: (1.0, 1.0), M.MAVLINK_MSG_ID_GPS_RAW_INT: (5.0, 1.0),
    M.MAVLINK_MSG_ID_ATTITUDE: (100.0, 50.0), M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: (50.0, 50.0),
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: (30.0, 50.0), M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: (50.0, 50.0),
    M.MAVLINK_MSG_ID_ATTITUDE_TARGET: (10.0, 50.0), M.MAVLINK_MSG_ID_VFR_HUD: (10.0, 4.0),
    M.MAVLINK_MSG_ID_HIGHRES_IMU: (50.0, 0.0), M.MAVLINK_MSG_ID_DISTANCE_SENSOR: (10.0, 0.0),
    M.MAVLINK_MSG_ID_ALTITUDE: (10.0, 1.0), M.MAVLINK_MSG_ID_BATTERY_STATUS: (0.5, 0.5),
    M.MAVLINK_MSG_ID_HOME_POSITION: (0.5, 0.5), M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: (5.0, 1.0),
    M.MAVLINK_MSG_ID_ODOMETRY: (30.0, 0.0),
}
#: msg id -> period (us) of the uORB topic the stream sends, as PX4 main SIH publishes it: a PX4
#: stream sends only a sample newer than its last one (``send()`` of ATTITUDE.hpp & co. returns false
#: when ``_att_sub.update()`` has nothing), so the topic rate caps what SET_MESSAGE_INTERVAL gets.
#: Measured on PX4 main SIH (companion link, 10 s windows, ``time_boot_ms`` steps): vehicle_attitude
#: and the IMU at 250 Hz (4 ms stamps), vehicle_local_position / global position at 125 Hz (asked
#: 250 Hz, LOCAL_POSITION_NED came at 124.5 Hz with 8 ms stamps), distance_sensor at 50 Hz (asked
#: 100, got 49.8). Not modelled: PX4 SITL's mavlink thread sometimes runs before EKF2 published a
#: tick's attitude, so ATTITUDE asked at 250 Hz arrived at 200-225 Hz there (HIGHRES_IMU at 246).
SOURCE_PERIOD_US: dict[int, int] = {
    M.MAVLINK_MSG_ID_ATTITUDE: 4000, M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 4000,
    M.MAVLINK_MSG_ID_HIGHRES_IMU: 4000, M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 8000,
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 8000, M.MAVLINK_MSG_ID_ODOMETRY: 8000,
    M.MAVLINK_MSG_ID_DISTANCE_SENSOR: 20000,
}
ONBOARD_RATES_HZ: dict[int, float] = {mid: hz for mid, (hz, _normal) in _DEFAULT_RATES_HZ.items()}
NORMAL_RATES_HZ: dict[int, float] = {mid: hz for mid, (_onboard, hz) in _DEFAULT_RATES_HZ.items()}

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


def geodetic_to_ned(lat: float, lon: float, alt: float) -> tuple[float, float, float]:
    """(lat deg, lon deg, alt m AMSL) -> local NED (m), about the origin."""
    n = math.radians(lat - ORIGIN_LAT_DEG) * EARTH_RADIUS_M
    e = math.radians(lon - ORIGIN_LON_DEG) * EARTH_RADIUS_M * math.cos(math.radians(ORIGIN_LAT_DEG))
    return n, e, ORIGIN_ALT_M - alt


def message_builder(cls: type, args: Callable[[], tuple]) -> Callable[[], Any]:
    """Builder of the message ``cls(*args())``."""
    return lambda: cls(*args())


def _cms(x: float) -> int:
    """m/s -> cm/s, int16 saturated (GLOBAL_POSITION_INT)."""
    return max(-32768, min(32767, int(round(x * 100))))


def _rot_to_body(q, v):
    """R(q)^T v: a NED vector in body FRD."""
    p = q_mul(q_mul(q_conj(q), (0.0, v[0], v[1], v[2])), q)
    return (p[1], p[2], p[3])


class TelemetryBuilders:
    """Mixin of :class:`sitl.mavlink_endpoint.MavlinkEndpoint`: the stream builders."""

    def build(self, msg_id: int):
        b = self._builders.get(msg_id)
        return b() if b is not None else None

    def _tboot_ms(self) -> int:
        return self.ctx.t_us // 1000

    def _sample_ms(self) -> int:
        """time_boot_ms of the current estimate (PX4 stamps with the sample's time)."""
        return self.ctx.est_t_us // 1000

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

    def _extra_distance_sensor_args(self) -> list[tuple]:
        """DISTANCE_SENSOR arguments of the extra rangefinders (issue 18), sent right after id 0's
        in the same stream slot (PX4 sends one message per distance_sensor instance); [] without."""
        plant = getattr(self.ctx, "plant", None)
        readings = getattr(plant, "last_ranges", ())
        if len(readings) < 2:
            return []
        mounts = {m.sensor_id: m for m in plant.cfg.extra_rangefinders}
        lo, hi = self.ctx.range_limits_m
        lo_cm, hi_cm = int(round(lo * 100)), int(round(hi * 100))
        t_ms = self._sample_ms()
        out = []
        for sid, r in readings[1:]:
            m = mounts[sid]
            if r == r and r >= 0:
                cur, quality = max(0, min(65535, int(round(r * 100)))), 100
            else:
                cur, quality = hi_cm + 1, 0
            q = m.quaternion_wxyz if m.orientation == M.MAV_SENSOR_ROTATION_CUSTOM else (0.0, 0.0, 0.0, 0.0)
            out.append((t_ms, lo_cm, hi_cm, cur, M.MAV_DISTANCE_SENSOR_LASER, sid, m.orientation, 0,
                        0.05, 0.05, q, quality))
        return out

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
