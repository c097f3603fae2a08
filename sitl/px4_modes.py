"""PX4 flight modes, landed states and command results as this SITL reports them on MAVLink.

``Mode`` values are PX4's (main_mode, sub_mode) pairs of ``px4_custom_mode``
(src/modules/commander/px4_custom_mode.h in PX4-Autopilot); the mode sets say which modes need
manual control, prevent arming, or run through the position controller.
"""

from __future__ import annotations

import enum

__all__ = ["MavResult", "LandedState", "Mode", "MODE_BY_CUSTOM", "FORCE_MAGIC", "MANUAL_MODES",
           "PREVENT_ARMING", "CLIMB_RATE_MODES", "POSITION_MODES", "OFFBOARD_LOSS_ACTIONS"]

FORCE_MAGIC = 21196  # MAV_CMD_COMPONENT_ARM_DISARM param2 that forces


class MavResult(enum.IntEnum):
    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4
    IN_PROGRESS = 5


class LandedState(enum.IntEnum):
    """MAV_LANDED_STATE."""

    UNDEFINED = 0
    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


class Mode(enum.Enum):
    """PX4 navigation states that this SITL implements; value = (main_mode, sub_mode)."""

    MANUAL = (1, 0)
    ALTCTL = (2, 0)
    POSCTL = (3, 0)
    AUTO_TAKEOFF = (4, 2)
    AUTO_LOITER = (4, 3)
    AUTO_RTL = (4, 5)
    AUTO_LAND = (4, 6)
    ACRO = (5, 0)
    OFFBOARD = (6, 0)
    STABILIZED = (7, 0)
    TERMINATION = (1, 0, "termination")  # PX4 reports main mode MANUAL for flight termination

    @property
    def main(self) -> int:
        return self.value[0]

    @property
    def sub(self) -> int:
        return self.value[1]

    @property
    def custom_mode(self) -> int:
        """HEARTBEAT.custom_mode: main << 16 | sub << 24 (px4_custom_mode.h)."""
        return (self.value[0] << 16) | (self.value[1] << 24)


MODE_BY_CUSTOM: dict[tuple[int, int], Mode] = {
    (1, 0): Mode.MANUAL, (2, 0): Mode.ALTCTL, (3, 0): Mode.POSCTL, (3, 2): Mode.POSCTL,
    (4, 2): Mode.AUTO_TAKEOFF, (4, 3): Mode.AUTO_LOITER, (4, 5): Mode.AUTO_RTL,
    (4, 6): Mode.AUTO_LAND, (5, 0): Mode.ACRO, (6, 0): Mode.OFFBOARD, (7, 0): Mode.STABILIZED,
}
MANUAL_MODES = frozenset({Mode.MANUAL, Mode.ALTCTL, Mode.POSCTL, Mode.STABILIZED, Mode.ACRO})
PREVENT_ARMING = frozenset({Mode.AUTO_LAND, Mode.AUTO_RTL, Mode.TERMINATION})
CLIMB_RATE_MODES = frozenset({Mode.ALTCTL, Mode.POSCTL, Mode.AUTO_TAKEOFF, Mode.AUTO_LOITER,
                              Mode.AUTO_RTL, Mode.AUTO_LAND})
POSITION_MODES = CLIMB_RATE_MODES  # modes run through PositionControl
#: COM_OBL_RC_ACT value -> the action's name in PX4's failsafe messages
OFFBOARD_LOSS_ACTIONS = {0: "Position", 1: "Altitude", 2: "Stabilized", 3: "Return", 4: "Land",
                         5: "Hold", 6: "Terminate", 7: "Disarm"}
