"""PX4 commander stand-in: arming, flight modes, offboard proof of life and failsafe, land detection.

The :class:`Commander` holds the state; its parts follow PX4-Autopilot's sources:

* arming and mode commands (:mod:`sitl.commander_commands`, src/modules/commander/Commander.cpp);
* the offboard setpoint stream and its loss (:mod:`sitl.commander_offboard`,
  src/modules/mavlink/mavlink_receiver.cpp and
  src/modules/commander/HealthAndArmingChecks/checks/offboardCheck.cpp);
* takeoff handling, auto modes and the position/attitude cascade (:mod:`sitl.commander_cascade`,
  src/modules/mc_pos_control/Takeoff/Takeoff.cpp);
* the land detector (:mod:`sitl.land_detector`, src/modules/land_detector/MulticopterLandDetector.cpp);
* modes and results (:mod:`sitl.px4_modes`, src/modules/commander/px4_custom_mode.h).

Modes: OFFBOARD, AUTO_LOITER (Hold), AUTO_TAKEOFF, AUTO_LAND, AUTO_RTL, POSCTL, ALTCTL,
STABILIZED, MANUAL, ACRO, TERMINATION (motors off).

This module runs the periodic part (:meth:`Commander.update`, 100 Hz) and the failsafe reactions:

* **Auto-disarm** (the ``_auto_disarm_landed`` hysteresis of Commander.cpp): ``COM_DISARM_PRFLT``
  s after arming if no takeoff was detected since arming, ``COM_DISARM_LAND`` s after landing
  otherwise (<= 0 disables).
* **Offboard loss**: armed in OFFBOARD without a fresh signal the ``COM_OBL_RC_ACT`` action runs
  (src/modules/commander/failsafe/failsafe.cpp, ``fromOffboardLossActParam``) and the *intended*
  mode is rewritten to the fallback, so the vehicle does not return to OFFBOARD by itself when the
  stream resumes. **Disarmed, no failsafe runs**: ``FailsafeBase::getSelectedAction`` in
  src/modules/commander/failsafe/framework.cpp returns ``Action::None`` when ``!state.armed``. So
  after an OFFBOARD landing (auto-disarm, then the companion stops streaming) the vehicle stays in
  OFFBOARD, disarmed, as PX4 main SIH does (measured: still OFFBOARD 2 s after the stream stopped).
* **Boot**: on the ground the vehicle starts disarmed in Hold (AUTO_LOITER): ``Commander()`` sets
  ``nav_state = _user_mode_intention.get()`` (src/modules/commander/Commander.cpp), whose initial
  value is AUTO_LOITER (src/modules/commander/UserModeIntention.hpp); measured on PX4 main SIH: the
  first HEARTBEAT on the GCS link has custom mode 4/3 (AUTO.LOITER), disarmed.
* **Manual control**: this SITL has no RC. Unless ``COM_RC_IN_MODE = 4`` (stick input disabled) it
  behaves as if a joystick with centred sticks were connected (POSCTL holds position, ALTCTL holds
  altitude, STABILIZED/MANUAL hold level attitude at MPC_THR_HOVER, ACRO holds zero rates). With
  ``COM_RC_IN_MODE = 4`` the manual modes are unavailable and manual fallbacks (COM_OBL_RC_ACT
  0/1/2) become the RC-loss action ``NAV_RCL_ACT`` (PX4 PR #26289).

Not modeled: COM_FAIL_ACT_T (reactions are immediate), RC/data-link loss of a real transmitter,
missions, geofence, battery failsafes, the hysteresis factor of an observable rangefinder.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass

from sitl.commander_cascade import FlightTasks, TakeoffState
from sitl.commander_commands import CommandHandlers
from sitl.commander_offboard import OffboardInput
from sitl.estimate import VehicleEstimate
from sitl.flight_control import AttitudeControl, PositionControl, q_from_euler
from sitl.land_detector import Hysteresis, LandDetector
from sitl.px4_modes import (CLIMB_RATE_MODES, FORCE_MAGIC, MANUAL_MODES, MODE_BY_CUSTOM,
                            OFFBOARD_LOSS_ACTIONS, POSITION_MODES, PREVENT_ARMING, LandedState,
                            MavResult, Mode)

__all__ = [
    "Mode", "LandedState", "MavResult", "VehicleEstimate", "Hysteresis", "LandDetector",
    "FailsafeEvent", "Commander", "MODE_BY_CUSTOM", "FORCE_MAGIC",
]

log = logging.getLogger(__name__)

_NAN = math.nan
_BRAKE_ACC_M_S2 = 3.0  # deceleration assumed for the Hold stopping point (PX4 MPC_ACC_HOR default)


@dataclass(frozen=True, slots=True)


class FailsafeEvent:
    """One failsafe reaction: when, why, what ran, the mode after it and whether still armed."""

    t_s: float
    reason: str
    action: str
    mode_after: str
    armed: bool

    def as_dict(self) -> dict:
        return {"t_s": self.t_s, "reason": self.reason, "action": self.action,
                "mode_after": self.mode_after, "armed": self.armed}


class Commander(OffboardInput, CommandHandlers, FlightTasks):
    """Modes, arming, failsafes, land detection and the position/attitude cascade.

    The simulation calls :meth:`update` at ``commander_dt_s`` (100 Hz), :meth:`position_tick` and
    :meth:`attitude_tick` at their rates, and reads :attr:`rate_sp` (rad/s, NaN = hold) and
    :attr:`thrust_sp` (0..1) in its rate loop. The MAVLink endpoint calls the ``command_*`` methods
    and :meth:`on_attitude_target`.

    Parameters
    ----------
    params : sitl.params.ParamStore
    start : {"ground", "hover"}
    est : VehicleEstimate
        The estimate at t = 0.
    home_ned_m : (3,) floats
        Home (local NED) at start: the ground below the vehicle.
    statustext : callable(severity: int, text: str), optional
    on_change : callable(), optional
        Called on every arm/disarm or mode change (for an immediate HEARTBEAT).
    """

    def __init__(self, params, start: str, est: VehicleEstimate, home_ned_m,
                 statustext: Callable[[int, str], None] | None = None,
                 on_change: Callable[[], None] | None = None) -> None:
        if start not in ("ground", "hover"):
            raise ValueError(f"start: expected 'ground' or 'hover', got {start!r}")
        self.params = params
        self.est = est
        self.t_s = est.t_s
        self._statustext = statustext or (lambda sev, text: None)
        self._on_change = on_change or (lambda: None)
        self.pos_ctl = PositionControl(params)
        self.att_ctl = AttitudeControl(params)
        in_air = start == "hover"
        self.armed = in_air
        self.mode = Mode.AUTO_LOITER
        self.user_intended_mode = Mode.AUTO_LOITER
        self.mode_after_disarm = Mode.AUTO_LOITER   # UserModeIntention's _nav_state_after_disarming
        self.failsafe = False
        self.failsafe_events: list[FailsafeEvent] = []
        self.terminated = False
        self.land_detector = LandDetector(params, landed=not in_air)
        self.home_ned_m = tuple(float(v) for v in home_ned_m)
        self.home_version = 0
        self._armed_t = est.t_s if in_air else None
        self._taken_off_since_arming = in_air
        self._auto_disarm = Hysteresis(False)
        self._takeoff = TakeoffState.FLIGHT if in_air else TakeoffState.DISARMED
        self._spoolup_since: float | None = est.t_s if in_air else None
        self._tko_ramp = 1.0 if in_air else 0.0
        # offboard
        self._ocm_t: float | None = None
        self._of_lost_latched = False
        self._rc_lost_latched = False
        self._of_sp: str | None = None  # the last offboard setpoint's kind: "att" or "rates"
        # outputs of the cascade
        self.rate_sp = [0.0, 0.0, 0.0]
        self.thrust_sp = 0.0
        self.att_sp_q = est.q
        self._att_sp_thrust = 0.0
        self._att_yaw_ff = 0.0
        self._pos_sp = (_NAN, _NAN, _NAN)
        self._vel_ff = (_NAN, _NAN, _NAN)
        self._yaw_sp = est.yaw
        self._xy_vel_limit = _NAN
        self._rtl_phase = ""
        self._tko_alt_d = _NAN
        self._set_hold_setpoint()
        if in_air:
            self.thrust_sp = float(params["MPC_THR_HOVER"])
            self._att_sp_thrust = self.thrust_sp
        # battery
        self.battery_used_mah = 0.0
        self.battery_current_a = 0.0
        self.messages_rejected = 0
        #: (t_s, mode name, armed, estimated NED position m) at the start and at every change: what
        #: PX4's vehicle_status logs, with where it happened
        self.history: list[tuple[float, str, bool, tuple]] = [
            (self.t_s, self.mode.name, self.armed, tuple(self.est.pos))]

    # ------------------------------------------------------------------ state accessors
    @property
    def landed(self) -> bool:
        return self.land_detector.landed.state

    @property
    def landed_state(self) -> LandedState:
        if self.land_detector.landed.state:
            return LandedState.ON_GROUND
        if self.mode is Mode.AUTO_TAKEOFF:
            return LandedState.TAKEOFF
        if self.mode is Mode.AUTO_LAND or (self.mode is Mode.AUTO_RTL and self._rtl_phase == "land"):
            return LandedState.LANDING
        return LandedState.IN_AIR

    @property
    def base_mode(self) -> int:
        return 1 | (128 if self.armed else 0)

    @property
    def system_status(self) -> int:
        if self.terminated:
            return 8  # MAV_STATE_FLIGHT_TERMINATION
        if not self.armed:
            return 3  # STANDBY
        return 5 if self.failsafe else 4  # CRITICAL / ACTIVE

    @property
    def custom_mode(self) -> int:
        return self.mode.custom_mode

    @property
    def manual_control_available(self) -> bool:
        return int(self.params["COM_RC_IN_MODE"]) != 4

    @property
    def climb_rate_enabled(self) -> bool:
        return self.mode in CLIMB_RATE_MODES

    @property
    def armable(self) -> bool:
        """What SYS_STATUS PREARM_CHECK reports: arming would pass the checks in this mode."""
        return self._arm_denial() is None

    # ------------------------------------------------------------------ helpers
    def _text(self, severity: int, text: str) -> None:
        log.info("statustext[%d] %s", severity, text)
        self._statustext(severity, text)

    def _changed(self) -> None:
        h = self.history
        if not h or h[-1][1:3] != (self.mode.name, self.armed):
            h.append((self.t_s, self.mode.name, self.armed, tuple(self.est.pos)))
        self._on_change()

    def _set_mode(self, mode: Mode, intended: bool = True) -> None:
        old = self.mode
        self.mode = mode
        if intended:
            self.user_intended_mode = mode
            # UserModeIntention::_nav_state_after_disarming: modes that do not prevent arming and
            # are not a take-off (and Termination, which is never left)
            if (mode not in PREVENT_ARMING and mode is not Mode.AUTO_TAKEOFF) or mode is Mode.TERMINATION:
                self.mode_after_disarm = mode
        if mode is not old:
            self._enter_mode(mode, old)
            log.info("t=%.3f mode %s -> %s", self.t_s, old.name, mode.name)
            self._changed()

    def _set_hold_setpoint(self) -> None:
        # PX4 Hold/Position brake to a stop, then hold there: hold at the stopping point
        p, v = self.est.pos, self.est.vel
        a = _BRAKE_ACC_M_S2
        self._pos_sp = tuple(p[i] + v[i] * abs(v[i]) / (2.0 * a) for i in range(3))
        self._vel_ff = (_NAN, _NAN, _NAN)
        self._yaw_sp = self.est.yaw
        self._xy_vel_limit = _NAN

    def _enter_mode(self, mode: Mode, old: Mode) -> None:
        p = self.est.pos
        self._yaw_sp = self.est.yaw
        self._xy_vel_limit = _NAN
        if mode in (Mode.AUTO_LOITER, Mode.POSCTL):
            self._set_hold_setpoint()
        elif mode is Mode.ALTCTL:
            self._pos_sp = (_NAN, _NAN, p[2])
            self._vel_ff = (_NAN, _NAN, _NAN)
        elif mode is Mode.AUTO_LAND:
            self._pos_sp = (p[0], p[1], _NAN)
            self._vel_ff = (_NAN, _NAN, self._land_speed())
        elif mode is Mode.AUTO_TAKEOFF:
            if not self._tko_alt_d == self._tko_alt_d:
                self._tko_alt_d = self.home_ned_m[2] - float(self.params["MIS_TAKEOFF_ALT"])
            self._pos_sp = (p[0], p[1], _NAN)
            self._vel_ff = (_NAN, _NAN, 0.0)
        elif mode is Mode.AUTO_RTL:
            self._rtl_phase = "climb"
            self._pos_sp = (p[0], p[1], _NAN)
            self._vel_ff = (_NAN, _NAN, 0.0)
        elif mode in (Mode.STABILIZED, Mode.MANUAL):
            self.att_sp_q = q_from_euler(0.0, 0.0, self._yaw_sp)
        if mode is not Mode.AUTO_TAKEOFF:
            self._tko_alt_d = _NAN
        if mode is Mode.TERMINATION:
            self.terminated = True
        elif not self.armed:
            self.terminated = False
        if mode in POSITION_MODES and old not in POSITION_MODES:
            self.pos_ctl.reset()  # integrators restart from MPC_THR_HOVER

    def _event(self, reason: str, action: str) -> None:
        ev = FailsafeEvent(self.t_s, reason, action, self.mode.name, self.armed)
        self.failsafe_events.append(ev)

    # ------------------------------------------------------------------ periodic logic
    def update(self, t: float, est: VehicleEstimate, rates_filtered, motors_mean: float,
               dt: float) -> None:
        """Commander + land detector + auto-mode sequencing (100 Hz)."""
        self.t_s = t
        self.est = est
        # --- offboard loss failsafe
        if self.armed and self.mode is Mode.OFFBOARD and not self.offboard_signal_fresh(t):
            if not self._of_lost_latched:
                self._offboard_lost()
        # --- manual control unavailable in a manual mode (COM_RC_IN_MODE changed to 4)
        if self.mode in MANUAL_MODES and not self.manual_control_available:
            if not self._rc_lost_latched:
                self._rc_lost_latched = True
                self._apply_action(self._rc_loss_action(), "manual control lost")
        else:
            self._rc_lost_latched = False
        # --- land detector
        vz_sp = self._vel_ff[2]
        self.land_detector.update(t, self.armed, self.thrust_sp if not self.terminated else 0.0,
                                  self.climb_rate_enabled, vz_sp, est,
                                  (rates_filtered[0], rates_filtered[1]))
        landed = self.land_detector.landed.state
        if self.armed and not landed and not self._taken_off_since_arming:
            self._taken_off_since_arming = True
            self._text(6, "Takeoff detected")
        # --- auto disarm
        if self.armed:
            t_land = float(self.params["COM_DISARM_LAND"])
            t_prflt = float(self.params["COM_DISARM_PRFLT"])
            if t_land > 0 and self._taken_off_since_arming:
                self._auto_disarm.delay_to_true = t_land
                self._auto_disarm.update(landed, t)
                if self._auto_disarm.state:
                    self._disarm("Disarmed by landing")
            elif t_prflt > 0 and not self._taken_off_since_arming:
                self._auto_disarm.delay_to_true = t_prflt
                self._auto_disarm.update(True, t)
                if self._auto_disarm.state:
                    self._disarm("Disarmed by auto preflight disarming")
            else:
                self._auto_disarm.force(False)
        # --- takeoff handling (PX4 TakeoffHandling)
        self._update_takeoff_state(t, landed, dt)
        # --- auto-mode sequencing
        if self.mode is Mode.AUTO_TAKEOFF:
            tgt = self._tko_alt_d
            rad = float(self.params["NAV_MC_ALT_RAD"])
            if tgt == tgt and est.pos[2] <= tgt + rad * 0.5 and self._takeoff == TakeoffState.FLIGHT:
                self._set_mode(Mode.AUTO_LOITER)
                self._pos_sp = (self._pos_sp[0], self._pos_sp[1], tgt)
        elif self.mode is Mode.AUTO_LAND:
            self._vel_ff = (_NAN, _NAN, self._land_speed())
        elif self.mode is Mode.AUTO_RTL:
            self._update_rtl(est)
        # --- battery (simple: 0.5 A avionics + 27 A at full collective)
        self.battery_current_a = (0.5 + 27.0 * motors_mean) if self.armed else 0.3
        self.battery_used_mah += self.battery_current_a * dt / 3.6

    def _rc_loss_action(self) -> int:
        """NAV_RCL_ACT -> COM_OBL_RC_ACT-style action code."""
        a = int(self.params["NAV_RCL_ACT"])
        return {1: 5, 2: 3, 3: 4, 5: 6, 6: 7}.get(a, 4)

    def _apply_action(self, action: int, reason: str) -> None:
        name = OFFBOARD_LOSS_ACTIONS.get(action, "Position")
        target = {0: Mode.POSCTL, 1: Mode.ALTCTL, 2: Mode.STABILIZED, 3: Mode.AUTO_RTL,
                  4: Mode.AUTO_LAND, 5: Mode.AUTO_LOITER, 6: Mode.TERMINATION}.get(action)
        if action == 7:
            if self.armed:
                self._disarm("Disarmed by failsafe")
        else:
            if target is None:  # unknown value: PX4's default branch is Position
                target, name = Mode.POSCTL, "Position"
            if target is Mode.TERMINATION:
                self._text(0, "Flight termination active")
            self._set_mode(target)
            self.failsafe = self.armed
        self._event(reason, name)
        if self.armed or action == 7:
            self._text(2, f"Failsafe activated: {reason[:24]} -> {name}")
        else:
            self._text(6, f"{reason[:30]} -> {name}")
