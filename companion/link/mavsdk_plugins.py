"""Samples and vehicle status from MAVSDK's Telemetry plugin streams (``telemetry="plugins"``).

The streams used are attitude_euler + attitude_angular_velocity_body, position_velocity_ned,
imu, distance_sensor and armed / flight_mode / landed_state. They carry no autopilot timestamp
for position and distance, so those samples get the newest attitude/imu ``t_boot_s`` seen;
``VehicleStatus.custom_mode`` is rebuilt from FlightMode (``system_status`` is then 0). The
handlers run on the event loop: MAVSDK's threads only post them there.
"""

from __future__ import annotations

import math
from typing import Any, Callable

from companion.link import convert
from companion.link.base import Sample
from companion.types import (AttitudeSample, DistanceSample, ImuSample, LocalPositionSample,
                             VehicleStatus)

# FlightMode (mavsdk.plugins.telemetry) name -> PX4 (main, sub)
FLIGHT_MODE_TO_PX4: dict[str, tuple[int, int]] = {
    "UNKNOWN": (0, 0), "MANUAL": (1, 0), "ALTCTL": (2, 0), "POSCTL": (3, 0), "READY": (4, 1),
    "TAKEOFF": (4, 2), "HOLD": (4, 3), "MISSION": (4, 4), "RETURN_TO_LAUNCH": (4, 5), "LAND": (4, 6),
    "FOLLOW_ME": (4, 8), "ACRO": (5, 0), "OFFBOARD": (6, 0), "STABILIZED": (7, 0), "RATTITUDE": (8, 0),
}


class PluginTelemetry:
    """Turns Telemetry plugin updates into samples (``emit``) and statuses (``set_status``)."""

    def __init__(self, emit: Callable[[Sample, int], None],
                 set_status: Callable[[VehicleStatus], None]) -> None:
        self._emit = emit
        self._set_status = set_status
        self._last_euler: Any = None
        self._last_t_boot_s = math.nan
        self._armed: bool | None = None
        self._flight_mode: str | None = None
        self._landed_state = 0

    def subscribe(self, tel: Any, post: Callable[[tuple[Any, ...]], None], now: Callable[[], int]) -> None:
        """Subscribe to ``tel``'s streams; each update is posted with its receive time ``now()``."""
        tel.subscribe_attitude_euler(lambda e, ud: post((self._p_euler, e, now())))
        tel.subscribe_attitude_angular_velocity_body(lambda a, ud: post((self._p_rates, a, now())))
        tel.subscribe_position_velocity_ned(lambda p, ud: post((self._p_posvel, p, now())))
        tel.subscribe_imu(lambda i, ud: post((self._p_imu, i, now())))
        tel.subscribe_distance_sensor(lambda d, ud: post((self._p_distance, d, now())))
        tel.subscribe_armed(lambda a, ud: post((self._p_armed, a, now())))
        tel.subscribe_flight_mode(lambda f, ud: post((self._p_mode, f, now())))
        tel.subscribe_landed_state(lambda s, ud: post((self._p_landed, s, now())))

    def _p_euler(self, e: Any, t_ns: int) -> None:
        self._last_euler = e
        if e.timestamp_us:
            self._last_t_boot_s = e.timestamp_us / 1e6

    def _p_rates(self, a: Any, t_ns: int) -> None:
        e = self._last_euler   # MAVSDK delivers euler before the rates of the same ATTITUDE
        if e is None:
            return
        self._emit(AttitudeSample(e.timestamp_us / 1e6, math.radians(e.roll_deg), math.radians(e.pitch_deg),
                                  math.radians(e.yaw_deg), a.roll_rad_s, a.pitch_rad_s, a.yaw_rad_s), t_ns)

    def _p_posvel(self, p: Any, t_ns: int) -> None:
        self._emit(LocalPositionSample(self._last_t_boot_s,
                                       (p.position.north_m, p.position.east_m, p.position.down_m),
                                       (p.velocity.north_m_s, p.velocity.east_m_s, p.velocity.down_m_s)), t_ns)

    def _p_imu(self, i: Any, t_ns: int) -> None:
        if i.timestamp_us:
            self._last_t_boot_s = i.timestamp_us / 1e6
        a, g = i.acceleration_frd, i.angular_velocity_frd
        self._emit(ImuSample(i.timestamp_us / 1e6, (a.forward_m_s2, a.right_m_s2, a.down_m_s2),
                             (g.forward_rad_s, g.right_rad_s, g.down_rad_s)), t_ns)

    def _p_distance(self, d: Any, t_ns: int) -> None:
        pitch = d.orientation.pitch_deg            # MAVSDK reports PITCH_270 as pitch_deg = 270
        if math.isfinite(pitch) and abs((pitch + 180.0) % 360.0 - 180.0 + 90.0) > 1.0:
            return                                 # keep downward-facing sensors only
        lo, hi, cur = d.minimum_distance_m, d.maximum_distance_m, d.current_distance_m
        self._emit(DistanceSample(self._last_t_boot_s, cur if lo <= cur <= hi else math.nan, lo, hi,
                                  bool(cur < lo)), t_ns)

    def _p_status(self, t_ns: int) -> None:
        if self._armed is None or self._flight_mode is None:
            return                  # both come from HEARTBEAT; wait until MAVSDK reported each once
        main, sub = FLIGHT_MODE_TO_PX4.get(self._flight_mode, (0, 0))
        self._set_status(VehicleStatus(t_ns, self._armed, convert.px4_custom_mode(main, sub), 0,
                                       self._landed_state))

    def _p_armed(self, armed: bool, t_ns: int) -> None:
        self._armed = bool(armed)
        self._p_status(t_ns)

    def _p_mode(self, mode: Any, t_ns: int) -> None:
        self._flight_mode = getattr(mode, "name", str(mode))
        self._p_status(t_ns)

    def _p_landed(self, state: Any, t_ns: int) -> None:
        self._landed_state = int(state)
        self._p_status(t_ns)

