"""Commands of the SITL commander: arming and mode switches as PX4's Commander answers them.

Follows ``Commander::handle_command`` and the arming checks of src/modules/commander/Commander.cpp
(PX4-Autopilot): arming is denied (TEMPORARILY_REJECTED, STATUSTEXT) in modes that prevent arming,
in OFFBOARD without a fresh offboard signal and in manual modes without manual control;
``param2 = 21196`` forces. Disarming in the air is denied unless forced. Home is (re)set on arming
while landed.

Arming in OFFBOARD: ``Commander::arm()`` asks ``HealthAndArmingChecks::canArm(nav_state)``, and the
offboard signal is a *mode requirement* of OFFBOARD (HealthAndArmingChecks/checks/offboardCheck.cpp
sets ``offboard_control_signal_lost``: "This is a mode requirement, no need to report"), so the only
text PX4 sends is the generic one, measured on PX4 main SIH: "Arming denied: Resolve system health
failures first" (TEMPORARILY_REJECTED). With a fresh setpoint stream PX4 arms in OFFBOARD
(measured: ACCEPTED). After an OFFBOARD landing the companion's stream stops and the vehicle stays
in OFFBOARD, disarmed (see :mod:`sitl.commander`), so arming is refused until a mode that can arm
is selected or the stream resumes.
"""

from __future__ import annotations

import math

from sitl.commander_cascade import TakeoffState
from sitl.px4_modes import MANUAL_MODES, PREVENT_ARMING, MODE_BY_CUSTOM, MavResult, Mode

__all__ = ["CommandHandlers", "ARMING_DENIED_HEALTH"]

#: PX4's STATUSTEXT when a mode requirement fails at arming (Commander.cpp / HealthAndArmingChecks)
ARMING_DENIED_HEALTH = "Arming denied: Resolve system health failures first"

_NAN = math.nan


class CommandHandlers:
    """Mixin of :class:`sitl.commander.Commander`: the ``command_*`` entry points of the endpoint."""

    def _arm_denial(self) -> str | None:
        if self.mode in PREVENT_ARMING:
            return f"Arming denied: not available in {self.mode.name}"
        if self.mode is Mode.OFFBOARD and not self.offboard_signal_fresh():
            return ARMING_DENIED_HEALTH
        if self.mode in MANUAL_MODES and not self.manual_control_available:
            return "Arming denied: manual control lost"
        return None

    def command_arm(self, arm: bool, force: bool = False) -> MavResult:
        """MAV_CMD_COMPONENT_ARM_DISARM."""
        if arm:
            if self.armed:
                return MavResult.ACCEPTED
            reason = None if force else self._arm_denial()
            if reason is not None:
                self._text(2, reason)
                return MavResult.TEMPORARILY_REJECTED
            self._arm("Armed by external command")
            return MavResult.ACCEPTED
        if not self.armed:
            return MavResult.ACCEPTED
        if not force and not self.land_detector.landed.state:
            self._text(2, "Disarming denied: not landed")
            return MavResult.TEMPORARILY_REJECTED
        self._disarm("Disarmed by external command")
        return MavResult.ACCEPTED

    def _arm(self, why: str) -> None:
        self.armed = True
        self.terminated = False
        self._armed_t = self.t_s
        self._taken_off_since_arming = False
        self._auto_disarm.force(False)
        if self.land_detector.landed.state:
            p = self.est.pos
            self.home_ned_m = (p[0], p[1], p[2])
            self.home_version += 1
            self._set_hold_setpoint()
        self._text(6, why)
        self._changed()

    def _disarm(self, why: str) -> None:
        self.armed = False
        self.failsafe = False
        self._armed_t = None
        self._takeoff = TakeoffState.DISARMED
        self._text(6, why)
        self._changed()
        # UserModeIntention::onDisarm(): back to the last user-selected mode that can arm (after a
        # Land or RTL: the mode before it; after an OFFBOARD landing: OFFBOARD)
        if self.mode is not self.mode_after_disarm:
            self._set_mode(self.mode_after_disarm)

    # ------------------------------------------------------------------ modes
    def command_set_mode(self, base_mode: float, main: float, sub: float) -> MavResult:
        """MAV_CMD_DO_SET_MODE as PX4's Commander: param1 base mode, param2/param3 main/sub mode.

        The params are cast to uint8 (so NaN -> 0 and a packed 32-bit custom_mode -> 0). An
        unknown main mode changes nothing and is ACCEPTED (PX4: TRANSITION_NOT_CHANGED); a known
        mode that cannot run now is TEMPORARILY_REJECTED.
        """
        def u8(x: float) -> int:
            return (int(x) & 0xFF) if x == x and abs(x) < 2 ** 31 else 0

        b, mm, sm = u8(base_mode), u8(main), u8(sub)
        if b & 1:  # MAV_MODE_FLAG_CUSTOM_MODE_ENABLED: PX4 custom main/sub mode
            if mm == 4 and sm == 0:
                sm = 3  # AUTO without a sub mode; there is no mission here -> Hold
            if mm not in (3, 4):
                sm = 0
            if mm not in {m.main for m in MODE_BY_CUSTOM.values()}:
                return MavResult.ACCEPTED
            mode = MODE_BY_CUSTOM.get((mm, sm))
            if mode is None:  # e.g. POSCTL/ORBIT, AUTO/MISSION: not available here
                self._text(2, f"Switching to mode {mm}/{sm} is currently not available")
                return MavResult.TEMPORARILY_REJECTED
        elif b & 4:  # AUTO_ENABLED -> Mission; without a mission: Hold
            mode = Mode.AUTO_LOITER
        elif b & 64:  # MANUAL_INPUT_ENABLED
            mode = Mode.POSCTL if b & 8 else (Mode.STABILIZED if b & 16 else Mode.MANUAL)
        else:
            return MavResult.ACCEPTED
        return self.request_mode(mode)

    def request_mode(self, mode: Mode) -> MavResult:
        """A user's mode change, as ``UserModeIntention::change()`` (src/modules/commander/
        UserModeIntention.cpp): "Always allow mode change while disarmed"; armed, only a mode that
        can run now (OFFBOARD needs a fresh offboard signal, the manual modes manual control)."""
        if mode is self.mode:
            self.user_intended_mode = mode
            return MavResult.ACCEPTED
        if self.armed:
            if mode is Mode.OFFBOARD and not self.offboard_signal_fresh():
                self._text(2, "Switching to Offboard is currently not available")
                return MavResult.TEMPORARILY_REJECTED
            if mode in MANUAL_MODES and not self.manual_control_available:
                self._text(2, f"Switching to {mode.name} is currently not available: no manual control")
                return MavResult.TEMPORARILY_REJECTED
            if self.terminated:
                return MavResult.TEMPORARILY_REJECTED
        self.failsafe = False
        self._of_lost_latched = False
        self._set_mode(mode)
        return MavResult.ACCEPTED

    def command_land(self) -> MavResult:
        return self.request_mode(Mode.AUTO_LAND)

    def command_rtl(self) -> MavResult:
        return self.request_mode(Mode.AUTO_RTL)

    def command_takeoff(self, alt_amsl_m: float, home_alt_amsl_m: float) -> MavResult:
        """MAV_CMD_NAV_TAKEOFF; ``alt_amsl_m`` NaN = MIS_TAKEOFF_ALT above home."""
        if alt_amsl_m == alt_amsl_m:
            self._tko_alt_d = self.home_ned_m[2] - (alt_amsl_m - home_alt_amsl_m)
        else:
            self._tko_alt_d = self.home_ned_m[2] - float(self.params["MIS_TAKEOFF_ALT"])
        tko = self._tko_alt_d
        res = self.request_mode(Mode.AUTO_TAKEOFF)
        self._tko_alt_d = tko if self.mode is Mode.AUTO_TAKEOFF else _NAN
        return res

    def command_reposition(self, n: float, e: float, d: float) -> MavResult:
        """MAV_CMD_DO_REPOSITION: hold at a local NED point (NaN components = keep current)."""
        if self.mode is not Mode.AUTO_LOITER:
            res = self.request_mode(Mode.AUTO_LOITER)
            if res != MavResult.ACCEPTED:
                return res
        cur = self._pos_sp
        self._pos_sp = (n if n == n else cur[0], e if e == e else cur[1], d if d == d else cur[2])
        return MavResult.ACCEPTED

    def command_terminate(self) -> MavResult:
        self._text(0, "Flight termination active")
        self._set_mode(Mode.TERMINATION)
        self.failsafe = True
        self._changed()
        return MavResult.ACCEPTED

    def set_home(self, n: float, e: float, d: float) -> None:
        self.home_ned_m = (n, e, d)
        self.home_version += 1
