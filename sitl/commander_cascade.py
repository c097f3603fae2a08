"""Flight tasks and control cascade of the SITL commander: takeoff handling, auto modes, setpoints.

Takeoff handling follows src/modules/mc_pos_control/Takeoff/Takeoff.cpp and
src/modules/mc_pos_control/MulticopterPositionControl.cpp (PX4-Autopilot): a grounded vehicle in a
position-controlled mode is held at MPC_THR_MIN with its integrators reset; takeoff ramps the
climb rate over MPC_TKO_RAMP_T. AUTO_TAKEOFF climbs at MPC_TKO_SPEED to its target,
AUTO_LAND descends at MPC_Z_VEL_MAX_DN above MPC_LAND_ALT1 and MPC_LAND_SPEED below MPC_LAND_ALT2,
AUTO_RTL climbs to RTL_RETURN_ALT, flies home at MPC_XY_CRUISE and lands.
"""

from __future__ import annotations

import enum
import math

from sitl.estimate import VehicleEstimate
from sitl.flight_control import q_from_euler
from sitl.px4_modes import POSITION_MODES, Mode

__all__ = ["TakeoffState", "FlightTasks"]

_NAN = math.nan


class TakeoffState(enum.IntEnum):  # PX4 TakeoffHandling
    DISARMED = 0
    SPOOLUP = 1
    READY = 2
    RAMPUP = 3
    FLIGHT = 4


class FlightTasks:
    """Mixin of :class:`sitl.commander.Commander`: auto-mode sequencing and the position/attitude
    controllers that turn the mode's setpoints into :attr:`rate_sp` and :attr:`thrust_sp`."""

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

    def _update_takeoff_state(self, t: float, landed: bool, dt: float) -> None:
        if not self.armed:
            self._takeoff = TakeoffState.DISARMED
            self._spoolup_since = None
            return
        if self.mode not in POSITION_MODES:
            # PX4 updates the takeoff state with skip_takeoff outside position control: armed in
            # OFFBOARD / manual modes counts as flying (back to READY once landed in Hold etc.)
            self._takeoff = TakeoffState.FLIGHT
            return
        s = self._takeoff
        if s == TakeoffState.DISARMED:
            s = TakeoffState.SPOOLUP
            self._spoolup_since = t
        if s == TakeoffState.SPOOLUP:
            since = t if self._spoolup_since is None else self._spoolup_since
            if t - since >= 1.0:  # MPC_SPOOLUP_TIME
                s = TakeoffState.READY
        if s == TakeoffState.READY:
            if self._want_takeoff():
                s = TakeoffState.RAMPUP
                self._tko_ramp = 0.0
        if s == TakeoffState.RAMPUP:
            ramp_t = float(self.params["MPC_TKO_RAMP_T"])
            self._tko_ramp = 1.0 if ramp_t <= 0 else min(1.0, self._tko_ramp + dt / ramp_t)
            if self._tko_ramp >= 1.0:
                s = TakeoffState.FLIGHT
        elif s == TakeoffState.FLIGHT:
            if landed:
                s = TakeoffState.READY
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

    def position_tick(self, dt: float) -> None:
        """Position controller (100 Hz) in position/altitude/auto modes -> attitude setpoint."""
        if self.mode not in POSITION_MODES:
            return
        est = self.est
        s = self._takeoff
        grounded = (not self.armed) or s in (TakeoffState.DISARMED, TakeoffState.SPOOLUP,
                                               TakeoffState.READY)
        if s == TakeoffState.FLIGHT and self.land_detector.ground_contact.state and \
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
        if s == TakeoffState.RAMPUP or self.mode is Mode.AUTO_TAKEOFF:
            vz = -float(self.params["MPC_TKO_SPEED"])
            if s == TakeoffState.RAMPUP:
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
            if self._of_sp == "att":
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
