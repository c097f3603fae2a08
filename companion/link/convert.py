"""Decoded MAVLink telemetry -> the typed samples of ``companion.types`` (pure functions).

Each function takes any object with the message's fields as attributes: a pymavlink message, or
``types.SimpleNamespace(**fields)`` built from MAVSDK MavlinkDirect JSON. Units follow the
MAVLink XML; conversions are stated per function.
"""

from __future__ import annotations

import math
from typing import Any

from companion.types import AttitudeSample, DistanceSample, ImuSample, LocalPositionSample
from mavcommon.px4 import px4_custom_mode  # noqa: F401 - part of this module's interface

MAV_SENSOR_ROTATION_PITCH_270 = 25   # DISTANCE_SENSOR orientation "facing down"
MAV_SENSOR_ROTATION_CUSTOM = 100     # DISTANCE_SENSOR orientation given by its quaternion
MAV_AUTOPILOT_INVALID = 8
MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1


def quat_to_euler_zyx(w: float, x: float, y: float, z: float) -> tuple[float, float, float]:
    """Scalar-first unit quaternion (NED -> FRD attitude) -> (roll, pitch, yaw) in rad, ZYX intrinsic.

    Pitch is clamped to +-pi/2 when rounding pushes ``2(wy - zx)`` past +-1.
    """
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    s = 2.0 * (w * y - z * x)
    pitch = math.copysign(math.pi / 2.0, s) if abs(s) >= 1.0 else math.asin(s)
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


def attitude_from_attitude(m: Any) -> AttitudeSample:
    """ATTITUDE (#30): time_boot_ms [ms] -> t_boot_s; angles [rad]; rates [rad/s]."""
    return AttitudeSample(m.time_boot_ms / 1e3, m.roll, m.pitch, m.yaw,
                          m.rollspeed, m.pitchspeed, m.yawspeed)


def attitude_from_quaternion(m: Any) -> AttitudeSample:
    """ATTITUDE_QUATERNION (#31): q1..q4 = w, x, y, z -> ZYX Euler; rates [rad/s]."""
    roll, pitch, yaw = quat_to_euler_zyx(m.q1, m.q2, m.q3, m.q4)
    return AttitudeSample(m.time_boot_ms / 1e3, roll, pitch, yaw,
                          m.rollspeed, m.pitchspeed, m.yawspeed)


def imu_from_highres(m: Any) -> ImuSample:
    """HIGHRES_IMU (#105): time_usec [us] -> t_boot_s; specific force [m/s^2], gyro [rad/s], FRD."""
    return ImuSample(m.time_usec / 1e6, (m.xacc, m.yacc, m.zacc), (m.xgyro, m.ygyro, m.zgyro))


def local_position_from(m: Any) -> LocalPositionSample:
    """LOCAL_POSITION_NED (#32): time_boot_ms [ms]; x, y, z [m]; vx, vy, vz [m/s]; NED."""
    return LocalPositionSample(m.time_boot_ms / 1e3, (m.x, m.y, m.z), (m.vx, m.vy, m.vz))


#: a uint16 ``current_distance`` at least this (cm) and above ``max_distance``: a wrapped negative
#: reading (int16 range: -327.68..-0.01 m)
WRAPPED_NEGATIVE_CM = 0x8000


def distance_from(m: Any) -> DistanceSample | None:
    """DISTANCE_SENSOR (#132) facing down (orientation 25) or CUSTOM (100: a tilted one, its look
    direction in ``quaternion``) -> metres, with the sensor's id; None for other orientations. The
    estimator fuses one downward sensor (the slope survey uses all, issue 18).

    ``current_distance`` outside ``[min_distance, max_distance]`` (all in cm) gives NaN.

    A negative reading arrives wrapped: PX4's DISTANCE_SENSOR stream writes the float distance
    (``distance_sensor.current_distance``, m) times 100 into the uint16 field, and SIH's range at the
    CoM reads -1..-3 cm once the vehicle rests on its ground (measured: 65533-65534 in a full
    MAVSDK mission, where the companion took them for 655 m, rejected them as invalid for 1 s
    and stopped the landing with ``range_stale`` on the ground). A value of at least
    :data:`WRAPPED_NEGATIVE_CM` beyond ``max_distance`` is read as ``value - 65536`` cm: below the
    minimum, the surface at (or in) the sensor; with a minimum of 0 that is a range of 0.
    """
    if m.orientation != MAV_SENSOR_ROTATION_PITCH_270 and m.orientation != MAV_SENSOR_ROTATION_CUSTOM:
        return None
    raw = m.current_distance
    if raw >= WRAPPED_NEGATIVE_CM and raw > m.max_distance:
        raw -= 0x10000
    lo, hi, cur = m.min_distance / 100.0, m.max_distance / 100.0, raw / 100.0
    if cur < 0.0 and lo == 0.0:
        cur = 0.0
    dist = cur if lo <= cur <= hi else math.nan
    if m.orientation == MAV_SENSOR_ROTATION_PITCH_270:
        return DistanceSample(m.time_boot_ms / 1e3, dist, lo, hi, cur < lo, int(getattr(m, "id", 0)))
    q = getattr(m, "quaternion", None) or (0.0, 0.0, 0.0, 0.0)
    return DistanceSample(m.time_boot_ms / 1e3, dist, lo, hi, cur < lo, int(getattr(m, "id", 0)), int(m.orientation),
                          tuple(float(v) for v in q))
