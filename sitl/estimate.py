"""The autopilot's state estimate as the SITL's commander and MAVLink endpoint read it."""

from __future__ import annotations

import math

from sitl.flight_control import GRAVITY, q_to_euler

__all__ = ["VehicleEstimate"]

_NAN = math.nan


class VehicleEstimate:
    """The autopilot's view of the vehicle at ``t_s`` (what EKF2 / vehicle_angular_velocity give).

    Plain floats, filled from ``sitl.types.SensorFrame`` once per rate-loop tick.
    """

    __slots__ = ("t_s", "q", "gyro", "acc", "pos", "vel", "range_m", "_euler", "_euler_q")

    def __init__(self, t_s: float = 0.0, q=(1.0, 0.0, 0.0, 0.0), gyro=(0.0, 0.0, 0.0),
                 acc=(0.0, 0.0, -GRAVITY), pos=(0.0, 0.0, 0.0), vel=(0.0, 0.0, 0.0),
                 range_m: float = _NAN) -> None:
        self.t_s = t_s
        self.q = q
        self.gyro = gyro
        self.acc = acc
        self.pos = pos
        self.vel = vel
        self.range_m = range_m
        self._euler = None
        self._euler_q = None

    @classmethod
    def from_frame(cls, f) -> VehicleEstimate:
        return cls(float(f.t_s), tuple(f.q_wxyz.tolist()), tuple(f.rates_frd_rad_s.tolist()),
                   tuple(f.acc_frd_m_s2.tolist()), tuple(f.pos_ned_m.tolist()),
                   tuple(f.vel_ned_m_s.tolist()), float(f.range_m))

    @property
    def euler(self) -> tuple[float, float, float]:
        if self._euler_q is not self.q:
            self._euler = q_to_euler(self.q)
            self._euler_q = self.q
        return self._euler  # type: ignore[return-value]

    @property
    def yaw(self) -> float:
        return self.euler[2]
