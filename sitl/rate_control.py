"""PX4 multicopter rate controller and control allocator for the '+' or 'x' quad.

Rate controller (PX4 ``mc_rate_control`` / ``lib/rate_control/rate_control.cpp``)::

    torque = K*P * e + int + (-K*D) * ang_acc + FF * rate_sp        e = rate_sp - rate
    int   += K*I * i_factor * e * dt    (not while landed / maybe-landed; reset while disarmed;
                                         clamped to +-MC_xx_INT_LIM; frozen in the direction of
                                         allocator saturation; i_factor = max(0, 1 - (e/400deg/s)^2))

``rate`` is the gyro after PX4's 2nd-order Butterworth low-pass (IMU_GYRO_CUTOFF); ``ang_acc`` is
the derivative of the unfiltered gyro through a second low-pass (IMU_DGYRO_CUTOFF): the D term acts
on the measurement, not on the error. A NaN axis of the rate setpoint means "hold the measured
rate" (zero error). The yaw torque is low-passed (MC_YAW_TQ_CUTOFF).

Allocator (PX4 ``ControlAllocationSequentialDesaturation`` with MC_AIRMODE = 0): normalised torque
(roll, pitch, yaw in about [-1, 1]) and collective thrust (0..1) -> 4 motor commands in [0, 1]
(fraction of each rotor's max thrust, linear since THR_MDL_FAC = 0). Roll and pitch are mixed
with the thrust first; thrust is only ever *reduced* to get a motor back under 1; then roll, then
pitch authority is reduced to desaturate; yaw is added last with a 15 % headroom and reduced first.
So thrust is kept (never raised), roll/pitch have priority over yaw. The per-axis saturation
direction feeds back to the rate integrators (anti-windup).

Normalised -> physical torque
-----------------------------
PX4 normalises its mixer by geometry only, so how fast a given MC_*RATE_* tuning is depends on the
airframe. For this SITL the allocator maps one unit of normalised torque to a fixed angular
acceleration of the *nominal* airframe, ``SIM_TQ_ACC_RP`` (default 120 rad/s^2, roughly PX4's Iris
SITL airframe) for roll/pitch and ``SIM_TQ_ACC_Y`` (30 rad/s^2) for yaw::

    tau_x [N m] = u_roll * SIM_TQ_ACC_RP * I_x,   tau_y = u_pitch * SIM_TQ_ACC_RP * I_y,
    tau_z = u_yaw * SIM_TQ_ACC_Y * I_z

(then motor deltas from the airframe's geometry, :meth:`sitl.vehicle.VehicleParams.torque_matrix`;
'+': tau_x = l (T4 - T2), tau_y = l (T1 - T3), tau_z = (d/b) (T1 - T2 + T3 - T4); 'x' in PX4's
quadrotor X numbering). With PX4's default gains that gives a PX4-like rate loop. PX4 itself
normalises its mix by the airframe's geometry; :func:`sitl.vehicle.px4_torque_acc_per_unit` gives
the angular acceleration per unit that PX4's normalisation gives an airframe, which is what a
vehicle file (``sitl.vehicle_file``) sets ``SIM_TQ_ACC_RP`` / ``SIM_TQ_ACC_Y`` to.

Measured closed rate loop (0.5 rad/s steps of the OFFBOARD rate setpoint on ``sitl.plant`` with
the paper's vehicle hovering, no noise or disturbances, 1 ms physics, 2 ms rate loop, motor tau
25 ms, default MC_* gains; ``tests/sitl/test_endpoint.py`` re-measures it):

* roll / pitch: least-squares first-order fit ``tau = RATE_LOOP_TAU_S = 0.062 s`` (63 % reached at
  71 ms; a first-order + dead-time fit gives tau 0.043 s after 0.022 s), about 8 % overshoot,
  steady-state gain 1;
* yaw: ``tau = YAW_RATE_LOOP_TAU_S = 0.16 s`` (the weak rotor drag torque of this airframe
  saturates the yaw mix early), about 20 % overshoot.

With the paper's mismatch (inertia -15 %, thrust coefficient -10 %) the plant's loop gain changes
by about +6 %, so tau shrinks slightly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = [
    "LowPass2p", "RateGains", "RateController", "Allocator", "RATE_LOOP_TAU_S",
    "YAW_RATE_LOOP_TAU_S", "rate_loop_period_steps",
]

#: Effective first-order time constant of the closed roll/pitch rate loop (s), measured (see above).
RATE_LOOP_TAU_S = 0.062
#: Effective first-order time constant of the closed yaw rate loop (s), measured (see above).
YAW_RATE_LOOP_TAU_S = 0.16

_I_FACTOR_RATE = math.radians(400.0)  # rad/s, PX4's integrator attenuation scale
_MINIMUM_YAW_MARGIN = 0.15  # PX4 ControlAllocationSequentialDesaturation


def rate_loop_period_steps(gyro_rate_max_hz: float, physics_dt_s: float) -> int:
    """Physics steps per rate-loop tick: the multiple of ``physics_dt_s`` nearest 1/rate (>= 1)."""
    if not (gyro_rate_max_hz > 0 and physics_dt_s > 0):
        return 1
    n = (1.0 / gyro_rate_max_hz) / physics_dt_s
    return max(1, int(math.floor(n + 0.5 - 1e-9)))


class LowPass2p:
    """PX4 ``math::LowPassFilter2p``: 2nd-order Butterworth biquad (pass-through if cutoff <= 0)."""

    __slots__ = ("b0", "b1", "b2", "a1", "a2", "d1", "d2", "active")

    def __init__(self, sample_hz: float, cutoff_hz: float) -> None:
        self.d1 = 0.0
        self.d2 = 0.0
        self.set_cutoff(sample_hz, cutoff_hz)

    def set_cutoff(self, sample_hz: float, cutoff_hz: float) -> None:
        if not (cutoff_hz > 0.0 and sample_hz > 0.0) or cutoff_hz >= sample_hz / 2.0:
            self.active = False
            self.b0, self.b1, self.b2, self.a1, self.a2 = 1.0, 0.0, 0.0, 0.0, 0.0
            return
        self.active = True
        fr = sample_hz / cutoff_hz
        ohm = math.tan(math.pi / fr)
        c = 1.0 + 2.0 * math.cos(math.pi / 4.0) * ohm + ohm * ohm
        self.b0 = ohm * ohm / c
        self.b1 = 2.0 * self.b0
        self.b2 = self.b0
        self.a1 = 2.0 * (ohm * ohm - 1.0) / c
        self.a2 = (1.0 - 2.0 * math.cos(math.pi / 4.0) * ohm + ohm * ohm) / c

    def apply(self, x: float) -> float:
        if not self.active:
            return x
        d0 = x - self.d1 * self.a1 - self.d2 * self.a2
        y = d0 * self.b0 + self.d1 * self.b1 + self.d2 * self.b2
        self.d2 = self.d1
        self.d1 = d0
        return y

    def reset(self, x: float) -> float:
        if not self.active:
            return x
        s = self.b0 + self.b1 + self.b2
        d = x / s if s != 0 else x
        self.d1 = d
        self.d2 = d
        return self.apply(x)


@dataclass(frozen=True, slots=True)
class RateGains:
    """Per-axis (roll, pitch, yaw) gains as PX4 applies them: P, I, D already multiplied by K."""

    p: tuple[float, float, float]
    i: tuple[float, float, float]
    d: tuple[float, float, float]
    ff: tuple[float, float, float]
    int_lim: tuple[float, float, float]
    yaw_tq_cutoff_hz: float

    @classmethod
    def from_params(cls, params) -> RateGains:
        k = (params["MC_ROLLRATE_K"], params["MC_PITCHRATE_K"], params["MC_YAWRATE_K"])
        p = (params["MC_ROLLRATE_P"], params["MC_PITCHRATE_P"], params["MC_YAWRATE_P"])
        i = (params["MC_ROLLRATE_I"], params["MC_PITCHRATE_I"], params["MC_YAWRATE_I"])
        d = (params["MC_ROLLRATE_D"], params["MC_PITCHRATE_D"], params["MC_YAWRATE_D"])
        ff = (params["MC_ROLLRATE_FF"], params["MC_PITCHRATE_FF"], params["MC_YAWRATE_FF"])
        lim = (params["MC_RR_INT_LIM"], params["MC_PR_INT_LIM"], params["MC_YR_INT_LIM"])
        return cls(tuple(a * b for a, b in zip(k, p)), tuple(a * b for a, b in zip(k, i)),
                   tuple(a * b for a, b in zip(k, d)), ff, lim, params["MC_YAW_TQ_CUTOFF"])


class RateController:
    """PX4 body-rate PID (see module docstring). Plain floats; one call per rate-loop tick.

    Parameters
    ----------
    params : sitl.params.ParamStore
    dt_s : float
        Rate-loop period (s).
    """

    def __init__(self, params, dt_s: float) -> None:
        self.dt_s = float(dt_s)
        self._params = params
        self._pver = -1
        fs = 1.0 / self.dt_s
        self._lp_gyro = [LowPass2p(fs, 0.0) for _ in range(3)]
        self._lp_dgyro = [LowPass2p(fs, 0.0) for _ in range(3)]
        self._yaw_alpha = 1.0
        self._yaw_out = 0.0
        self.integral = [0.0, 0.0, 0.0]
        self.rate = [0.0, 0.0, 0.0]  #: filtered gyro (rad/s), what PX4 controls and reports
        self.ang_acc = [0.0, 0.0, 0.0]  #: filtered angular acceleration (rad/s^2)
        self.rate_sp = [0.0, 0.0, 0.0]  #: last setpoint used (NaN resolved)
        self.torque = [0.0, 0.0, 0.0]  #: last normalised torque output
        self._raw_prev: list[float] | None = None
        self.sat_pos = [False, False, False]
        self.sat_neg = [False, False, False]
        self._reload()

    def _reload(self) -> None:
        g = RateGains.from_params(self._params)
        self._p, self._i, self._d, self._ff, self._lim = g.p, g.i, g.d, g.ff, g.int_lim
        fs = 1.0 / self.dt_s
        for f in self._lp_gyro:
            f.set_cutoff(fs, float(self._params["IMU_GYRO_CUTOFF"]))
        for f in self._lp_dgyro:
            f.set_cutoff(fs, float(self._params["IMU_DGYRO_CUTOFF"]))
        fc = g.yaw_tq_cutoff_hz
        self._yaw_alpha = (self.dt_s / (self.dt_s + 1.0 / (2.0 * math.pi * fc))) if fc > 0 else 1.0
        self._pver = self._params.version

    def reset_integral(self) -> None:
        self.integral = [0.0, 0.0, 0.0]

    def set_saturation(self, sat_pos, sat_neg) -> None:
        """Allocator saturation per axis (True = more torque in that direction is not available)."""
        self.sat_pos = sat_pos
        self.sat_neg = sat_neg

    def filter_gyro(self, gx: float, gy: float, gz: float) -> None:
        """Run the gyro and angular-acceleration filters on one raw sample (every rate tick)."""
        if self._pver != self._params.version:
            self._reload()
        raw = (gx, gy, gz)
        prev = self._raw_prev
        inv_dt = 1.0 / self.dt_s
        lg, ld, rate, acc = self._lp_gyro, self._lp_dgyro, self.rate, self.ang_acc
        if prev is None:
            for i in range(3):
                rate[i] = lg[i].reset(raw[i])
                acc[i] = ld[i].reset(0.0)
        else:
            # LowPass2p.apply inlined (same operations, same order)
            for i in range(3):
                x = raw[i]
                f = lg[i]
                if f.active:
                    d1, d2 = f.d1, f.d2
                    d0 = x - d1 * f.a1 - d2 * f.a2
                    rate[i] = d0 * f.b0 + d1 * f.b1 + d2 * f.b2
                    f.d2 = d1
                    f.d1 = d0
                else:
                    rate[i] = x
                x = (x - prev[i]) * inv_dt
                f = ld[i]
                if f.active:
                    d1, d2 = f.d1, f.d2
                    d0 = x - d1 * f.a1 - d2 * f.a2
                    acc[i] = d0 * f.b0 + d1 * f.b1 + d2 * f.b2
                    f.d2 = d1
                    f.d1 = d0
                else:
                    acc[i] = x
        self._raw_prev = raw

    def update(self, sp_roll: float, sp_pitch: float, sp_yaw: float, armed: bool,
               landed: bool) -> list[float]:
        """One tick after :meth:`filter_gyro`: setpoint (rad/s, NaN = hold) -> normalised torque."""
        r0, r1, r2 = self.rate
        a0, a1, a2 = self.ang_acc
        # NaN: hold the measured rate
        s0 = sp_roll if sp_roll == sp_roll else r0
        s1 = sp_pitch if sp_pitch == sp_pitch else r1
        s2 = sp_yaw if sp_yaw == sp_yaw else r2
        integ = self.integral
        if not armed:
            integ[0] = integ[1] = integ[2] = 0.0
        e0, e1, e2 = s0 - r0, s1 - r1, s2 - r2
        p, kd, ff = self._p, self._d, self._ff
        # (each axis's output uses its integral before this tick's update, as PX4)
        out = [p[0] * e0 + integ[0] - kd[0] * a0 + ff[0] * s0,
               p[1] * e1 + integ[1] - kd[1] * a1 + ff[1] * s1,
               p[2] * e2 + integ[2] - kd[2] * a2 + ff[2] * s2]
        if armed and not landed:
            ki, lim, dt = self._i, self._lim, self.dt_s
            sat_pos, sat_neg = self.sat_pos, self.sat_neg
            inf = math.inf
            for i, e in enumerate((e0, e1, e2)):
                if sat_pos[i] and e > 0.0:
                    e = 0.0
                elif sat_neg[i] and e < 0.0:
                    e = 0.0
                f = e / _I_FACTOR_RATE
                f = 1.0 - f * f
                if f < 0.0:
                    f = 0.0
                v = integ[i] + f * ki[i] * e * dt
                if v == v and v != inf and v != -inf:
                    li = lim[i]
                    integ[i] = li if v > li else (-li if v < -li else v)
        sp = [s0, s1, s2]
        self._yaw_out += self._yaw_alpha * (out[2] - self._yaw_out)
        if not armed:
            self._yaw_out = 0.0
        out[2] = self._yaw_out
        self.rate_sp = sp
        self.torque = out
        return out


class Allocator:
    """Normalised torque + collective thrust -> 4 motor commands, PX4 sequential desaturation.

    Parameters
    ----------
    vehicle : sitl.vehicle.VehicleParams
        The *nominal* airframe (geometry, rotor thrust and drag coefficients, inertia).
    acc_per_unit_rad_s2 : (3,) floats
        Angular acceleration of the nominal airframe per unit normalised torque (roll, pitch, yaw).
    thr_mdl_fac : float
        PX4 THR_MDL_FAC (0 = linear).
    """

    def __init__(self, vehicle, acc_per_unit_rad_s2=(120.0, 120.0, 30.0),
                 thr_mdl_fac: float = 0.0) -> None:
        # rows: roll torque, pitch torque, yaw torque (N m), collective (norm); columns: rotors with
        # their layout's positions and spin directions (sitl.vehicle)
        b = np.zeros((4, 4))
        b[:3] = vehicle.torque_matrix()
        b[3] = 0.25
        inertia = vehicle.inertia_kg_m2
        self.torque_per_unit_nm = tuple(float(a * j) for a, j in zip(acc_per_unit_rad_s2, inertia))
        scale = np.diag([*self.torque_per_unit_nm, 1.0])
        mix = np.linalg.pinv(b) @ scale  # motor deltas per unit (roll, pitch, yaw, thrust)
        mix[np.abs(mix) < 1e-9] = 0.0
        eff = np.linalg.pinv(mix)  # normalised controls achieved per motor command
        self.mix = tuple(tuple(float(v) for v in row) for row in mix)
        self._eff = tuple(tuple(float(v) for v in row) for row in eff)
        self._eff_rpy = self._eff[:3]  # rows of the roll, pitch and yaw torques achieved
        self._col = [tuple(self.mix[m][a] for m in range(4)) for a in range(4)]
        self.thr_mdl_fac = float(thr_mdl_fac)
        self.motors = [0.0, 0.0, 0.0, 0.0]
        self.sat_pos = [False, False, False]
        self.sat_neg = [False, False, False]
        self.unallocated = [0.0, 0.0, 0.0]

    @staticmethod
    def _gain(vec, sp) -> float:
        k_min = 0.0
        k_max = 0.0
        for i in range(4):
            v = vec[i]
            if -1.1920929e-07 < v < 1.1920929e-07:
                continue
            s = sp[i]
            if s < 0.0:
                k = -s / v
                if k < k_min:
                    k_min = k
                if k > k_max:
                    k_max = k
            if s > 1.0:
                k = (1.0 - s) / v
                if k < k_min:
                    k_min = k
                if k > k_max:
                    k_max = k
        return k_min + k_max

    def _desat(self, sp, vec, reduce_only: bool = False) -> None:
        g = self._gain(vec, sp)
        if reduce_only and g > 0.0:
            return
        for i in range(4):
            sp[i] += g * vec[i]
        g = 0.5 * self._gain(vec, sp)
        for i in range(4):
            sp[i] += g * vec[i]

    def allocate(self, u_roll: float, u_pitch: float, u_yaw: float, thrust: float) -> list[float]:
        """Return the 4 motor commands (0..1) and update the saturation flags."""
        if not (thrust == thrust):
            thrust = 0.0
        thrust = 0.0 if thrust < 0.0 else (1.0 if thrust > 1.0 else thrust)
        m0, m1, m2, m3 = self.mix
        s0 = m0[0] * u_roll + m0[1] * u_pitch + m0[3] * thrust
        s1 = m1[0] * u_roll + m1[1] * u_pitch + m1[3] * thrust
        s2 = m2[0] * u_roll + m2[1] * u_pitch + m2[3] * thrust
        s3 = m3[0] * u_roll + m3[1] * u_pitch + m3[3] * thrust
        if min(s0, s1, s2, s3) < 0.0 or max(s0, s1, s2, s3) > 1.0:
            sp = [s0, s1, s2, s3]
            col = self._col
            self._desat(sp, col[3], reduce_only=True)  # thrust: only ever reduced
            self._desat(sp, col[0])
            self._desat(sp, col[1])
            s0, s1, s2, s3 = sp
        yaw = self._col[2]
        s0 += yaw[0] * u_yaw
        s1 += yaw[1] * u_yaw
        s2 += yaw[2] * u_yaw
        s3 += yaw[3] * u_yaw
        if min(s0, s1, s2, s3) < 0.0 or max(s0, s1, s2, s3) > 1.0:
            # yaw: reduced first, with a headroom above 1 so that some yaw survives at full thrust
            sp = [s0, s1, s2, s3]
            g = self._gain_margin(yaw, sp)
            for i in range(4):
                sp[i] += g * yaw[i]
            g = 0.5 * self._gain_margin(yaw, sp)
            for i in range(4):
                sp[i] += g * yaw[i]
            self._desat(sp, self._col[3], reduce_only=True)
            s0, s1, s2, s3 = sp
        s0 = 0.0 if s0 < 0.0 else (1.0 if s0 > 1.0 else s0)
        s1 = 0.0 if s1 < 0.0 else (1.0 if s1 > 1.0 else s1)
        s2 = 0.0 if s2 < 0.0 else (1.0 if s2 > 1.0 else s2)
        s3 = 0.0 if s3 < 0.0 else (1.0 if s3 > 1.0 else s3)
        sp = [s0, s1, s2, s3]
        # achieved normalised torque -> saturation flags for the rate integrators
        (e00, e01, e02, e03), (e10, e11, e12, e13), (e20, e21, e22, e23) = self._eff_rpy
        un0 = u_roll - (e00 * s0 + e01 * s1 + e02 * s2 + e03 * s3)
        un1 = u_pitch - (e10 * s0 + e11 * s1 + e12 * s2 + e13 * s3)
        un2 = u_yaw - (e20 * s0 + e21 * s1 + e22 * s2 + e23 * s3)
        un_l, sat_pos, sat_neg = self.unallocated, self.sat_pos, self.sat_neg
        un_l[0], un_l[1], un_l[2] = un0, un1, un2
        sat_pos[0], sat_pos[1], sat_pos[2] = un0 > 1e-5, un1 > 1e-5, un2 > 1e-5
        sat_neg[0], sat_neg[1], sat_neg[2] = un0 < -1e-5, un1 < -1e-5, un2 < -1e-5
        f = self.thr_mdl_fac
        if f > 0.0:
            c = 1.0 - f
            for i in range(4):
                sp[i] = (-c + math.sqrt(c * c + 4.0 * f * sp[i])) / (2.0 * f)
        self.motors = sp
        return sp

    def _gain_margin(self, vec, sp) -> float:
        top = 1.0 + _MINIMUM_YAW_MARGIN
        k_min = 0.0
        k_max = 0.0
        for i in range(4):
            v = vec[i]
            if -1.1920929e-07 < v < 1.1920929e-07:
                continue
            s = sp[i]
            if s < 0.0:
                k = -s / v
                k_min = min(k_min, k)
                k_max = max(k_max, k)
            if s > top:
                k = (top - s) / v
                k_min = min(k_min, k)
                k_max = max(k_max, k)
        return k_min + k_max

    def idle(self) -> list[float]:
        """Disarmed output: every motor off, no saturation."""
        self.motors = [0.0, 0.0, 0.0, 0.0]
        self.sat_pos = [False, False, False]
        self.sat_neg = [False, False, False]
        self.unallocated = [0.0, 0.0, 0.0]
        return self.motors
