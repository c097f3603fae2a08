"""Boundary dataclasses shared by link, estimator, controller, loop and recorder.

Conventions: SI units in names; NED world frame, FRD body frame; quaternions scalar-first
``(w, x, y, z)`` as MAVLink sends them; times in seconds on PX4's clock (``t_boot_s``) unless the
name says ``_ns`` (companion clock, integer nanoseconds).
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class AttitudeSample:
    """ATTITUDE (#30) or ATTITUDE_QUATERNION (#31)."""

    t_boot_s: float
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    rollspeed_rad_s: float
    pitchspeed_rad_s: float
    yawspeed_rad_s: float


@dataclass(frozen=True, slots=True)
class ImuSample:
    """HIGHRES_IMU (#105): specific force and gyro in FRD."""

    t_boot_s: float
    acc_frd_m_s2: tuple[float, float, float]
    gyro_frd_rad_s: tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class LocalPositionSample:
    """LOCAL_POSITION_NED (#32)."""

    t_boot_s: float
    pos_ned_m: tuple[float, float, float]
    vel_ned_m_s: tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class DistanceSample:
    """DISTANCE_SENSOR (#132), converted to metres; ``distance_m`` is NaN when out of range, and
    ``below_min`` says the reading was under the sensor's minimum (the surface closer than it
    measures: alive, not a fault)."""

    t_boot_s: float
    distance_m: float
    min_m: float
    max_m: float
    below_min: bool = False
    sensor_id: int = 0              # DISTANCE_SENSOR.id (several rangefinders: issue 18)
    orientation: int = 25           # MAV_SENSOR_ORIENTATION: 25 PITCH_270 (down), 100 CUSTOM (see quaternion_wxyz)
    quaternion_wxyz: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)  # CUSTOM: body +x -> look direction


@dataclass(frozen=True, slots=True)
class VehicleStatus:
    """HEARTBEAT + EXTENDED_SYS_STATE as last seen."""

    t_rx_ns: int
    armed: bool
    custom_mode: int
    system_status: int
    landed_state: int  # MAV_LANDED_STATE: 0 undefined, 1 on ground, 2 in air, 3 takeoff, 4 landing

    @property
    def main_mode(self) -> int:
        return (self.custom_mode >> 16) & 0xFF

    @property
    def sub_mode(self) -> int:
        return (self.custom_mode >> 24) & 0xFF


@dataclass(frozen=True, slots=True)
class StateEstimate:
    """What the controller consumes at one tick.

    ``height_m`` is the vertical (world-down axis) distance from the vehicle's centre of mass to
    the slope surface directly below it; ``vz_up_m_s`` its rate (positive up). Attitude is ZYX
    Euler of body FRD w.r.t. NED. ``pos_ned_m``/``vel_ned_m_s`` are relative to the landing point.
    """

    t_boot_s: float
    height_m: float
    vz_up_m_s: float
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    rates_frd_rad_s: tuple[float, float, float]
    pos_ned_m: tuple[float, float, float]
    vel_ned_m_s: tuple[float, float, float]
    valid: bool = True

    def is_finite(self) -> bool:
        # 0*x is 0 for every finite x and NaN for inf/NaN: one isfinite for all 15 (exact, no overflow)
        r, p, v = self.rates_frd_rad_s, self.pos_ned_m, self.vel_ned_m_s
        return math.isfinite(
            0.0 * self.t_boot_s + 0.0 * self.height_m + 0.0 * self.vz_up_m_s + 0.0 * self.roll_rad
            + 0.0 * self.pitch_rad + 0.0 * self.yaw_rad + 0.0 * r[0] + 0.0 * r[1] + 0.0 * r[2]
            + 0.0 * p[0] + 0.0 * p[1] + 0.0 * p[2] + 0.0 * v[0] + 0.0 * v[1] + 0.0 * v[2])


@dataclass(frozen=True, slots=True)
class RateThrustSetpoint:
    """SET_ATTITUDE_TARGET content with type_mask ATTITUDE_IGNORE (128): body rates + collective thrust."""

    roll_rate_rad_s: float
    pitch_rate_rad_s: float
    yaw_rate_rad_s: float
    thrust_norm: float  # collective, normalised 0..1 along body -z

    def is_finite(self) -> bool:
        return math.isfinite(0.0 * self.roll_rate_rad_s + 0.0 * self.pitch_rate_rad_s
                             + 0.0 * self.yaw_rate_rad_s + 0.0 * self.thrust_norm)
