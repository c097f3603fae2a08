"""PX4 protocol numbers used by both ends: custom modes, SET_ATTITUDE_TARGET mask bits, landed state.

Custom mode (``px4_custom_mode.h``): HEARTBEAT ``custom_mode`` = ``main << 16 | sub << 24``; the AUTO
sub modes below only mean something with main mode AUTO.
"""

from __future__ import annotations

__all__ = [
    "PX4_MAIN_MANUAL", "PX4_MAIN_ALTCTL", "PX4_MAIN_POSCTL", "PX4_MAIN_AUTO", "PX4_MAIN_ACRO",
    "PX4_MAIN_OFFBOARD", "PX4_MAIN_STABILIZED", "PX4_AUTO_TAKEOFF", "PX4_AUTO_LOITER", "PX4_AUTO_RTL",
    "PX4_AUTO_LAND", "px4_custom_mode",
    "BODY_ROLL_RATE_IGNORE", "BODY_PITCH_RATE_IGNORE", "BODY_YAW_RATE_IGNORE", "THRUST_BODY_SET",
    "THROTTLE_IGNORE", "ATTITUDE_IGNORE",
    "MAV_LANDED_STATE_UNDEFINED", "MAV_LANDED_STATE_ON_GROUND", "MAV_LANDED_STATE_IN_AIR",
    "MAV_LANDED_STATE_TAKEOFF", "MAV_LANDED_STATE_LANDING",
]

# PX4 main modes
PX4_MAIN_MANUAL = 1
PX4_MAIN_ALTCTL = 2
PX4_MAIN_POSCTL = 3
PX4_MAIN_AUTO = 4
PX4_MAIN_ACRO = 5
PX4_MAIN_OFFBOARD = 6
PX4_MAIN_STABILIZED = 7
# AUTO sub modes
PX4_AUTO_TAKEOFF = 2
PX4_AUTO_LOITER = 3
PX4_AUTO_RTL = 5
PX4_AUTO_LAND = 6


def px4_custom_mode(main_mode: int, sub_mode: int = 0) -> int:
    """HEARTBEAT.custom_mode of a PX4 (main, sub) mode: main << 16 | sub << 24."""
    return ((main_mode & 0xFF) << 16) | ((sub_mode & 0xFF) << 24)


# SET_ATTITUDE_TARGET.type_mask bits (ATTITUDE_TARGET_TYPEMASK)
BODY_ROLL_RATE_IGNORE = 1
BODY_PITCH_RATE_IGNORE = 2
BODY_YAW_RATE_IGNORE = 4
THRUST_BODY_SET = 32
THROTTLE_IGNORE = 64
ATTITUDE_IGNORE = 128

# MAV_LANDED_STATE
MAV_LANDED_STATE_UNDEFINED = 0
MAV_LANDED_STATE_ON_GROUND = 1
MAV_LANDED_STATE_IN_AIR = 2
MAV_LANDED_STATE_TAKEOFF = 3
MAV_LANDED_STATE_LANDING = 4
