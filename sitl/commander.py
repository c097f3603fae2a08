"""PX4 commander stand-in: arming, flight modes, offboard proof-of-life and failsafe, land detector.

What is modeled (PX4 sources named in /work/shared/notes/px4_offboard.md):

* **Arming** (MAV_CMD_COMPONENT_ARM_DISARM): denied (TEMPORARILY_REJECTED, STATUSTEXT) in modes
  that prevent arming (AUTO_LAND, AUTO_RTL, TERMINATION), in OFFBOARD without a fresh offboard
  signal, and in manual modes without manual control; ``param2 = 21196`` forces. Disarming in the
  air is denied unless forced. Home is (re)set on arming while landed.
* **Auto-disarm** (Commander::checkForAutoDisarm): ``COM_DISARM_PRFLT`` s after arming if no
  takeoff was detected since arming, ``COM_DISARM_LAND`` s after landing otherwise (<= 0 disables).
* **Offboard**: the signal ("offboard_control_mode") is refreshed by each *accepted*
  SET_ATTITUDE_TARGET whose type_mask asks for attitude or body rates (see
  :meth:`Commander.on_attitude_target`); it is fresh while ``t < t_last + COM_OF_LOSS_T``. Switching
  to OFFBOARD (and arming in it) needs a fresh signal. The rate setpoint of a message is only used
  while the mode *is* OFFBOARD and is held until the next one. On loss while in OFFBOARD the
  ``COM_OBL_RC_ACT`` action runs and the *intended* mode is rewritten to the fallback, so the vehicle
  does not return to OFFBOARD by itself when the stream resumes.
* **Manual control**: this SITL has no RC. Unless ``COM_RC_IN_MODE = 4`` (stick input disabled) it
  behaves as if a joystick with centred sticks were connected (POSCTL holds position, ALTCTL holds
  altitude, STABILIZED/MANUAL hold level attitude at MPC_THR_HOVER, ACRO holds zero rates). With
  ``COM_RC_IN_MODE = 4`` the manual modes are unavailable and manual fallbacks (COM_OBL_RC_ACT
  0/1/2) become the RC-loss action ``NAV_RCL_ACT`` (PX4 PR #26289).
* **Modes**: OFFBOARD, AUTO_LOITER (Hold), AUTO_TAKEOFF (climb at MPC_TKO_SPEED to MIS_TAKEOFF_ALT
  above home, then Hold), AUTO_LAND (descend at MPC_Z_VEL_MAX_DN above MPC_LAND_ALT1, MPC_LAND_SPEED
  below MPC_LAND_ALT2), AUTO_RTL (climb to RTL_RETURN_ALT, fly home at MPC_XY_CRUISE, land), POSCTL,
  ALTCTL, STABILIZED, MANUAL, ACRO, TERMINATION (motors off).
* **Land detector** (MulticopterLandDetector): three stages, each with a LNDMC_TRIG_TIME / 3
  hysteresis: ground contact (low thrust, |vz|, |vxy|, near ground if the rangefinder is valid,
  commanded descent when climb-rate control is on) -> maybe landed (minimal thrust: MPC_MANTHR_MIN +
  0.01 in rate/attitude modes, MPC_THR_MIN + 10 % of the hover range otherwise; roll/pitch rate
  below LNDMC_ROT_MAX; no free fall) -> landed. In position-controlled modes a grounded vehicle is
  held at MPC_THR_MIN with its integrators reset (PX4 TakeoffHandling).

Not modeled: COM_FAIL_ACT_T (reactions are immediate), RC/data-link loss of a real transmitter,
missions, geofence, battery failsafes, the hysteresis factor of an observable rangefinder.
"""

from __future__ import annotations

import enum
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass

from mavcommon.px4 import ATTITUDE_IGNORE as _ATTITUDE_IGNORE
from mavcommon.px4 import BODY_PITCH_RATE_IGNORE as _BODY_PITCH_RATE_IGNORE
from mavcommon.px4 import BODY_ROLL_RATE_IGNORE as _BODY_ROLL_RATE_IGNORE
from mavcommon.px4 import BODY_YAW_RATE_IGNORE as _BODY_YAW_RATE_IGNORE
from mavcommon.px4 import THROTTLE_IGNORE as _THROTTLE_IGNORE
from mavcommon.px4 import THRUST_BODY_SET as _THRUST_BODY_SET
from sitl.flight_control import (GRAVITY, AttitudeControl, PositionControl, q_from_euler,
                                 q_normalize, q_to_euler)

__all__ = [
    "Mode", "LandedState", "MavResult", "VehicleEstimate", "Hysteresis", "LandDetector",
    "FailsafeEvent", "Commander", "MODE_BY_CUSTOM",
]

log = logging.getLogger(__name__)

_NAN = math.nan

FORCE_MAGIC = 21196  # MAV_CMD_COMPONENT_ARM_DISARM param2 that forces
_HOVER_Z_ACC_DOWN = 100.0  # m/s^2: PX4 "high downwards acceleration so that there is no thrust"
_LAND_PHASE_TIME_S = 2.0  # PX4 LAND_DETECTOR_LAND_PHASE_TIME_US
_DIST_FROM_GROUND_THRESHOLD_M = 1.0
_BRAKE_ACC_M_S2 = 3.0  # deceleration assumed for the Hold stopping point (PX4 MPC_ACC_HOR default)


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
_MANUAL_MODES = frozenset({Mode.MANUAL, Mode.ALTCTL, Mode.POSCTL, Mode.STABILIZED, Mode.ACRO})
_PREVENT_ARMING = frozenset({Mode.AUTO_LAND, Mode.AUTO_RTL, Mode.TERMINATION})
_CLIMB_RATE_MODES = frozenset({Mode.ALTCTL, Mode.POSCTL, Mode.AUTO_TAKEOFF, Mode.AUTO_LOITER,
                               Mode.AUTO_RTL, Mode.AUTO_LAND})
_POSITION_MODES = _CLIMB_RATE_MODES  # modes run through PositionControl
_OFFBOARD_LOSS_ACTIONS = {0: "Position", 1: "Altitude", 2: "Stabilized", 3: "Return", 4: "Land",
                          5: "Hold", 6: "Terminate", 7: "Disarm"}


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


class Hysteresis:
    """PX4 ``systemlib::Hysteresis``: a state that follows requests after per-direction delays."""

    __slots__ = ("state", "delay_to_true", "delay_to_false", "_requested", "_since")

    def __init__(self, state: bool, delay_to_true: float = 0.0, delay_to_false: float = 0.0) -> None:
        self.state = state
        self.delay_to_true = delay_to_true
        self.delay_to_false = delay_to_false
        self._requested = state
        self._since = 0.0

    def update(self, requested: bool, t: float) -> bool:
        if requested == self.state:
            self._requested = requested
            return self.state
        if requested != self._requested:
            self._requested = requested
            self._since = t
        delay = self.delay_to_true if requested else self.delay_to_false
        if t - self._since >= delay - 1e-9:
            self.state = requested
        return self.state

    def force(self, state: bool) -> None:
        self.state = state
        self._requested = state


class LandDetector:
    """PX4 MulticopterLandDetector (see module docstring)."""

    def __init__(self, params, landed: bool) -> None:
        self._params = params
        self.freefall = Hysteresis(False)
        self.ground_contact = Hysteresis(landed)
        self.maybe_landed = Hysteresis(landed)
        self.landed = Hysteresis(landed)
        self.in_descend = False
        self._landed_time: float | None = 0.0 if landed else None
        self.has_low_throttle = landed
        self.has_minimal_thrust = landed
        self._pver = -1  # params.version of the cached values below

    def _load_params(self) -> None:
        p = self._params
        self._third = float(p["LNDMC_TRIG_TIME"]) / 3.0
        self._ffall_ttri = float(p["LNDMC_FFALL_TTRI"])
        self._hover = float(p["MPC_THR_HOVER"])
        self._thr_min = float(p["MPC_THR_MIN"])
        self._ffall_thr = float(p["LNDMC_FFALL_THR"])
        self._land_speed_thr = 0.9 * max(float(p["MPC_LAND_SPEED"]), 0.1)
        self._z_vel_max = float(p["LNDMC_Z_VEL_MAX"])
        self._xy_vel_max = float(p["LNDMC_XY_VEL_MAX"])
        self._manthr_min = float(p["MPC_MANTHR_MIN"])
        self._rot_max = math.radians(float(p["LNDMC_ROT_MAX"]))
        self._pver = p.version

    def update(self, t: float, armed: bool, thrust: float, climb_rate_enabled: bool,
               vz_sp: float, est: VehicleEstimate, rates_xy: tuple[float, float]) -> None:
        if self._pver != self._params.version:
            self._load_params()
        third = self._third
        for h in (self.ground_contact, self.maybe_landed, self.landed):
            h.delay_to_true = third
        self.freefall.delay_to_true = self._ffall_ttri
        hover = self._hover
        thr_min = self._thr_min
        vel = est.vel
        # free fall: specific force below LNDMC_FFALL_THR
        a = est.acc
        ffall_thr = self._ffall_thr
        ff = ffall_thr >= 0.1 and math.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2]) < ffall_thr
        # ground contact
        land_speed_thr = self._land_speed_thr
        max_climb = min(land_speed_thr * 0.5, self._z_vel_max)
        if self._landed_time is not None and t - self._landed_time < _LAND_PHASE_TIME_S:
            max_climb = self._z_vel_max * 2.5
        vertical_movement = abs(vel[2]) > max_climb
        horizontal_movement = math.hypot(vel[0], vel[1]) > self._xy_vel_max
        sys_low_throttle = thr_min + (hover - thr_min) * 0.3
        self.has_low_throttle = thrust <= sys_low_throttle
        gc = self.has_low_throttle
        if climb_rate_enabled:
            self.in_descend = vz_sp == vz_sp and vz_sp >= land_speed_thr
            if not self.maybe_landed.state and not self.landed.state:
                gc = gc and self.in_descend
        else:
            self.in_descend = False
        rng = est.range_m
        close = (rng < _DIST_FROM_GROUND_THRESHOLD_M) if rng == rng else True
        gc_req = True if not armed else (gc and not horizontal_movement and not vertical_movement
                                         and close)
        # maybe landed
        if not armed:
            ml_req = True
        else:
            if climb_rate_enabled:
                min_thr = thr_min + (hover - thr_min) * 0.1
            else:
                min_thr = self._manthr_min + 0.01
            self.has_minimal_thrust = thrust <= min_thr
            rot_max = self._rot_max
            if self.landed.state:
                rot_max *= 2.5
            rotating = math.hypot(rates_xy[0], rates_xy[1]) > rot_max
            ml_req = (self.ground_contact.state and self.has_minimal_thrust and not rotating
                      and not self.freefall.state)
        ld_req = True if not armed else self.maybe_landed.state
        was_landed = self.landed.state
        self.freefall.update(ff, t)
        self.ground_contact.update(gc_req, t)
        self.maybe_landed.update(ml_req, t)
        self.landed.update(ld_req, t)
        if self.landed.state and not was_landed:
            self._landed_time = t
        elif not self.maybe_landed.state:
            self._landed_time = None


@dataclass(frozen=True, slots=True)
class FailsafeEvent:
    t_s: float
    reason: str
    action: str
    mode_after: str
    armed: bool

    def as_dict(self) -> dict:
        return {"t_s": self.t_s, "reason": self.reason, "action": self.action,
                "mode_after": self.mode_after, "armed": self.armed}


class _TakeoffState(enum.IntEnum):  # PX4 TakeoffHandling
    DISARMED = 0
    SPOOLUP = 1
    READY = 2
    RAMPUP = 3
    FLIGHT = 4


class Commander:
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
        self.failsafe = False
        self.failsafe_events: list[FailsafeEvent] = []
        self.terminated = False
        self.land_detector = LandDetector(params, landed=not in_air)
        self.home_ned_m = tuple(float(v) for v in home_ned_m)
        self.home_version = 0
        self._armed_t = est.t_s if in_air else None
        self._taken_off_since_arming = in_air
        self._auto_disarm = Hysteresis(False)
        self._takeoff = _TakeoffState.FLIGHT if in_air else _TakeoffState.DISARMED
        self._spoolup_since: float | None = est.t_s if in_air else None
        self._tko_ramp = 1.0 if in_air else 0.0
        # offboard
        self._ocm_t: float | None = None
        self._of_lost_latched = False
        self._rc_lost_latched = False
        self._of_sp = None  # (roll, pitch, yaw rates (NaN = hold), thrust, q or None, yaw_ff)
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

    def offboard_signal_fresh(self, t: float | None = None) -> bool:
        t = self.t_s if t is None else t
        return self._ocm_t is not None and t < self._ocm_t + float(self.params["COM_OF_LOSS_T"])

    @property
    def manual_control_available(self) -> bool:
        return int(self.params["COM_RC_IN_MODE"]) != 4

    @property
    def climb_rate_enabled(self) -> bool:
        return self.mode in _CLIMB_RATE_MODES

    @property
    def armable(self) -> bool:
        """What SYS_STATUS PREARM_CHECK reports: arming would pass the checks in this mode."""
        return self._arm_denial() is None

    # ------------------------------------------------------------------ helpers
    def _text(self, severity: int, text: str) -> None:
        log.info("statustext[%d] %s", severity, text)
        self._statustext(severity, text)

    def _changed(self) -> None:
        self._on_change()

    def _set_mode(self, mode: Mode, intended: bool = True) -> None:
        old = self.mode
        self.mode = mode
        if intended:
            self.user_intended_mode = mode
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
        if mode in _POSITION_MODES and old not in _POSITION_MODES:
            self.pos_ctl.reset()  # integrators restart from MPC_THR_HOVER

    def _height_above_ground(self) -> float:
        rng = self.est.range_m
        if rng == rng:
            return rng
        return self.home_ned_m[2] - self.est.pos[2]

    def _land_speed(self) -> float:
        p = self.params
        v_land = float(p["MPC_LAND_SPEED"])
        v_max = float(p["MPC_Z_VEL_MAX_DN"])
        alt1, alt2 = float(p["MPC_LAND_ALT1"]), float(p["MPC_LAND_ALT2"])
        h = self._height_above_ground()
        if h >= alt1 or alt1 <= alt2:
            return v_max if h >= alt1 else v_land
        if h <= alt2:
            return v_land
        return v_land + (v_max - v_land) * (h - alt2) / (alt1 - alt2)

    def _event(self, reason: str, action: str) -> None:
        ev = FailsafeEvent(self.t_s, reason, action, self.mode.name, self.armed)
        self.failsafe_events.append(ev)

    # ------------------------------------------------------------------ arming
    def _arm_denial(self) -> str | None:
        if self.mode in _PREVENT_ARMING:
            return f"Arming denied: not available in {self.mode.name}"
        if self.mode is Mode.OFFBOARD and not self.offboard_signal_fresh():
            return "Arming denied: no offboard signal"
        if self.mode in _MANUAL_MODES and not self.manual_control_available:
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
        self._takeoff = _TakeoffState.DISARMED
        self._text(6, why)
        self._changed()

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
        if mode is self.mode:
            self.user_intended_mode = mode
            return MavResult.ACCEPTED
        if mode is Mode.OFFBOARD and not self.offboard_signal_fresh():
            self._text(2, "Switching to Offboard is currently not available")
            return MavResult.TEMPORARILY_REJECTED
        if mode in _MANUAL_MODES and not self.manual_control_available:
            self._text(2, f"Switching to {mode.name} is currently not available: no manual control")
            return MavResult.TEMPORARILY_REJECTED
        if self.terminated and self.armed:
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

    # ------------------------------------------------------------------ offboard input
    def on_attitude_target(self, t: float, type_mask: int, q, roll_rate: float, pitch_rate: float,
                           yaw_rate: float, thrust: float) -> bool:
        """A SET_ATTITUDE_TARGET addressed to us (target ids and MAV_FWDEXTSP already checked).

        Returns True if it was accepted as an offboard signal. Rules (mavlink_receiver.cpp):
        attitude = !(mask & 128); body_rates = !(mask & 1) && !(mask & 2); a message with neither
        is no signal; with THROTTLE_IGNORE (64) and no THRUST_BODY_SET (32) it is no signal either
        (PX4 PR #27627). The setpoint is used only while in OFFBOARD. Non-finite thrust, an
        infinite rate, or (attitude) a non-unit quaternion reject the message.
        """
        use_att = not (type_mask & _ATTITUDE_IGNORE)
        use_rates = not (type_mask & _BODY_ROLL_RATE_IGNORE) and not (type_mask & _BODY_PITCH_RATE_IGNORE)
        if not (use_att or use_rates):
            return False
        if (type_mask & _THROTTLE_IGNORE) and not (type_mask & _THRUST_BODY_SET):
            return False
        if type_mask & _THROTTLE_IGNORE:
            thr = 0.0
        else:
            if not math.isfinite(thrust):
                self.messages_rejected += 1
                log.warning("SET_ATTITUDE_TARGET rejected: thrust %r", thrust)
                return False
            thr = 0.0 if thrust < 0.0 else (1.0 if thrust > 1.0 else thrust)
        rates = [roll_rate, pitch_rate, yaw_rate]
        for i, bit in enumerate((_BODY_ROLL_RATE_IGNORE, _BODY_PITCH_RATE_IGNORE,
                                 _BODY_YAW_RATE_IGNORE)):
            r = rates[i]
            if type_mask & bit:
                rates[i] = _NAN
            elif r in (math.inf, -math.inf):
                self.messages_rejected += 1
                log.warning("SET_ATTITUDE_TARGET rejected: infinite body rate")
                return False
        qq = None
        if use_att:
            if type(q) is tuple and len(q) == 4:  # the endpoint's case: the line below, unrolled
                c0, c1, c2, c3 = q  # (as sum() adds them on CPython 3.11: in order, from int 0)
                isfinite = math.isfinite
                n2 = (0 + c0 * c0 + c1 * c1 + c2 * c2 + c3 * c3
                      if isfinite(c0) and isfinite(c1) and isfinite(c2) and isfinite(c3) else -1.0)
            else:
                n2 = sum(c * c for c in q) if all(math.isfinite(c) for c in q) else -1.0
            if not (0.81 < n2 < 1.21):
                self.messages_rejected += 1
                log.warning("SET_ATTITUDE_TARGET rejected: quaternion %r not unit", q)
                return False
            qq = q_normalize(tuple(q))
        self._ocm_t = t
        self._of_lost_latched = False
        if self.mode is Mode.OFFBOARD:
            if qq is not None:
                self.att_sp_q = qq
                self._att_sp_thrust = thr
                self._att_yaw_ff = rates[2] if rates[2] == rates[2] else 0.0
                self._of_sp = ("att",)
            else:
                self.rate_sp = rates
                self.thrust_sp = thr
                self._of_sp = ("rates",)
        return True

    # ------------------------------------------------------------------ periodic logic
    def update(self, t: float, est: VehicleEstimate, rates_filtered, motors_mean: float,
               dt: float) -> None:
        """Commander + land detector + auto-mode sequencing (100 Hz)."""
        self.t_s = t
        self.est = est
        # --- offboard loss failsafe
        if self.mode is Mode.OFFBOARD and not self.offboard_signal_fresh(t):
            if not self._of_lost_latched:
                self._offboard_lost()
        # --- manual control unavailable in a manual mode (COM_RC_IN_MODE changed to 4)
        if self.mode in _MANUAL_MODES and not self.manual_control_available:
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
            if tgt == tgt and est.pos[2] <= tgt + rad * 0.5 and self._takeoff == _TakeoffState.FLIGHT:
                self._set_mode(Mode.AUTO_LOITER)
                self._pos_sp = (self._pos_sp[0], self._pos_sp[1], tgt)
        elif self.mode is Mode.AUTO_LAND:
            self._vel_ff = (_NAN, _NAN, self._land_speed())
        elif self.mode is Mode.AUTO_RTL:
            self._update_rtl(est)
        # --- battery (simple: 0.5 A avionics + 27 A at full collective)
        self.battery_current_a = (0.5 + 27.0 * motors_mean) if self.armed else 0.3
        self.battery_used_mah += self.battery_current_a * dt / 3.6

    def _update_takeoff_state(self, t: float, landed: bool, dt: float) -> None:
        if not self.armed:
            self._takeoff = _TakeoffState.DISARMED
            self._spoolup_since = None
            return
        if self.mode not in _POSITION_MODES:
            # PX4 updates the takeoff state with skip_takeoff outside position control: armed in
            # OFFBOARD / manual modes counts as flying (back to READY once landed in Hold etc.)
            self._takeoff = _TakeoffState.FLIGHT
            return
        s = self._takeoff
        if s == _TakeoffState.DISARMED:
            s = _TakeoffState.SPOOLUP
            self._spoolup_since = t
        if s == _TakeoffState.SPOOLUP:
            since = t if self._spoolup_since is None else self._spoolup_since
            if t - since >= 1.0:  # MPC_SPOOLUP_TIME
                s = _TakeoffState.READY
        if s == _TakeoffState.READY:
            if self._want_takeoff():
                s = _TakeoffState.RAMPUP
                self._tko_ramp = 0.0
        if s == _TakeoffState.RAMPUP:
            ramp_t = float(self.params["MPC_TKO_RAMP_T"])
            self._tko_ramp = 1.0 if ramp_t <= 0 else min(1.0, self._tko_ramp + dt / ramp_t)
            if self._tko_ramp >= 1.0:
                s = _TakeoffState.FLIGHT
        elif s == _TakeoffState.FLIGHT:
            if landed:
                s = _TakeoffState.READY
        self._takeoff = s

    def _want_takeoff(self) -> bool:
        if self.mode is Mode.AUTO_TAKEOFF:
            return True
        if self.mode is Mode.AUTO_RTL:
            return self._rtl_phase != "land"
        return False

    def _update_rtl(self, est: VehicleEstimate) -> None:
        p = self.params
        home = self.home_ned_m
        ret_d = home[2] - float(p["RTL_RETURN_ALT"])
        if self._rtl_phase == "climb":
            if est.pos[2] <= ret_d + 0.5:
                self._rtl_phase = "return"
                self._pos_sp = (home[0], home[1], min(est.pos[2], ret_d))
                self._vel_ff = (_NAN, _NAN, _NAN)
                self._xy_vel_limit = float(p["MPC_XY_CRUISE"])
            else:
                self._vel_ff = (_NAN, _NAN, -float(p["MPC_Z_VEL_MAX_UP"]))
        elif self._rtl_phase == "return":
            if math.hypot(est.pos[0] - home[0], est.pos[1] - home[1]) < 1.0:
                self._rtl_phase = "land"
                self._pos_sp = (home[0], home[1], _NAN)
                self._xy_vel_limit = _NAN
        if self._rtl_phase == "land":
            self._vel_ff = (_NAN, _NAN, self._land_speed())

    def _rc_loss_action(self) -> int:
        """NAV_RCL_ACT -> COM_OBL_RC_ACT-style action code."""
        a = int(self.params["NAV_RCL_ACT"])
        return {1: 5, 2: 3, 3: 4, 5: 6, 6: 7}.get(a, 4)

    def _offboard_lost(self) -> None:
        self._of_lost_latched = True
        action = int(self.params["COM_OBL_RC_ACT"])
        if action in (0, 1, 2) and not self.manual_control_available:
            action = self._rc_loss_action()
        self._apply_action(action, "offboard signal lost")

    def _apply_action(self, action: int, reason: str) -> None:
        name = _OFFBOARD_LOSS_ACTIONS.get(action, "Position")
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

    # ------------------------------------------------------------------ control cascade
    def position_tick(self, dt: float) -> None:
        """Position controller (100 Hz) in position/altitude/auto modes -> attitude setpoint."""
        if self.mode not in _POSITION_MODES:
            return
        est = self.est
        s = self._takeoff
        grounded = (not self.armed) or s in (_TakeoffState.DISARMED, _TakeoffState.SPOOLUP,
                                               _TakeoffState.READY)
        if s == _TakeoffState.FLIGHT and self.land_detector.ground_contact.state and \
                self._vel_ff[2] == self._vel_ff[2] and self._vel_ff[2] > 0:
            grounded = True  # flying but ground contact during a descent: cut to minimum
        if grounded:
            # PX4: acceleration setpoint (0, 0, +100) -> level attitude, thrust = MPC_THR_MIN,
            # integrators reset
            self.pos_ctl.reset()
            self.att_sp_q = q_from_euler(0.0, 0.0, self._yaw_sp)
            self._att_sp_thrust = float(self.params["MPC_THR_MIN"])
            return
        pos_sp, vel_ff = self._pos_sp, self._vel_ff
        if s == _TakeoffState.RAMPUP or self.mode is Mode.AUTO_TAKEOFF:
            vz = -float(self.params["MPC_TKO_SPEED"])
            if s == _TakeoffState.RAMPUP:
                vz *= self._tko_ramp
            tgt = self._tko_alt_d
            if self.mode is Mode.AUTO_TAKEOFF and tgt == tgt:  # slow down into the target
                vz = max(vz, min(0.0, (tgt - est.pos[2]) * float(self.params["MPC_Z_P"])))
            pos_sp = (pos_sp[0], pos_sp[1], _NAN)
            vel_ff = (vel_ff[0], vel_ff[1], vz)
        q_sp, thr = self.pos_ctl.update(dt, est.pos, est.vel, pos_sp, vel_ff, self._yaw_sp,
                                        self._xy_vel_limit)
        self.att_sp_q = q_sp
        self._att_sp_thrust = thr

    def attitude_tick(self) -> None:
        """Attitude controller (250 Hz) -> rate setpoint, in every mode that controls attitude."""
        mode = self.mode
        if mode is Mode.OFFBOARD:
            if self._of_sp is not None and self._of_sp[0] == "att":
                self.rate_sp = self.att_ctl.update(self.est.q, self.att_sp_q, self._att_yaw_ff)
                self.thrust_sp = self._att_sp_thrust
            return
        if mode is Mode.TERMINATION:
            self.rate_sp = [0.0, 0.0, 0.0]
            self.thrust_sp = 0.0
            return
        if mode is Mode.ACRO:
            self.rate_sp = [0.0, 0.0, 0.0]
            self.thrust_sp = float(self.params["MPC_THR_HOVER"])
            return
        if mode in (Mode.STABILIZED, Mode.MANUAL):
            self.att_sp_q = q_from_euler(0.0, 0.0, self._yaw_sp)
            self._att_sp_thrust = float(self.params["MPC_THR_HOVER"])
        self.rate_sp = self.att_ctl.update(self.est.q, self.att_sp_q, 0.0)
        self.thrust_sp = self._att_sp_thrust
