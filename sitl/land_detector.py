"""PX4's multicopter land detector and the boolean hysteresis it is built from.

Follows src/modules/land_detector/MulticopterLandDetector.cpp and src/lib/hysteresis/hysteresis.cpp
of PX4-Autopilot. Three stages, each with a 1/3 s hysteresis: ground contact (low thrust, |vz|,
|vxy|, near ground if the rangefinder is valid, commanded descent when climb-rate control is on)
-> maybe landed (minimal thrust: MPC_MANTHR_MIN + 0.01 in rate/attitude modes, MPC_THR_MIN + 10 %
of the hover range otherwise; roll/pitch rate below LNDMC_ROT_MAX; no free fall) -> landed. The
thresholds are re-read when a parameter changes.

Parameters as on current PX4 main (src/modules/land_detector/land_detector_params_mc.yaml; the
SIH build's ``param show LNDMC*`` lists exactly LNDMC_ALT_GND 2.0, LNDMC_ROT_MAX 20,
LNDMC_XY_VEL_MAX 1.5, LNDMC_Z_VEL_MAX 0.25): ``LNDMC_TRIG_TIME`` was removed by PX4 PR #25251
("Land detector: Remove LNDMC_TRIG_TIME parameter", a refactor otherwise), so the stages keep its
1 s default as a constant; free fall is a specific force below 2 m/s^2 for 300 ms
(``_get_freefall_state``, ``FREEFALL_TRIGGER_TIME_US``), no parameter. ``_update_params`` lowers
LNDMC_Z_VEL_MAX to MPC_LAND_SPEED when it is above it; so does this class.
"""

from __future__ import annotations

import math

from sitl.estimate import VehicleEstimate

__all__ = ["Hysteresis", "LandDetector"]

_LAND_PHASE_TIME_S = 2.0  # PX4 LAND_DETECTOR_LAND_PHASE_TIME_US
_TRIGGER_TIME_S = 1.0     # the three stages together (LNDMC_TRIG_TIME's default before PR #25251)
_FREEFALL_ACC_M_S2 = 2.0  # _get_freefall_state(): |specific force| below this
_FREEFALL_TRIGGER_S = 0.3  # FREEFALL_TRIGGER_TIME_US
_DIST_FROM_GROUND_THRESHOLD_M = 1.0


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
        self._third = _TRIGGER_TIME_S / 3.0
        self._ffall_ttri = _FREEFALL_TRIGGER_S
        self._hover = float(p["MPC_THR_HOVER"])
        self._thr_min = float(p["MPC_THR_MIN"])
        self._ffall_thr = _FREEFALL_ACC_M_S2
        self._land_speed_thr = 0.9 * max(float(p["MPC_LAND_SPEED"]), 0.1)
        self._z_vel_max = min(float(p["LNDMC_Z_VEL_MAX"]), float(p["MPC_LAND_SPEED"]))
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
        # free fall: specific force below 2 m/s^2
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
