"""PX4 multicopter attitude and position controllers, on plain floats (no per-call numpy).

Quaternions are scalar-first ``(w, x, y, z)`` and rotate body FRD vectors into NED (PX4's
``vehicle_attitude.q``, MAVLink ATTITUDE_QUATERNION).

* :class:`AttitudeControl` = PX4 ``mc_att_control/AttitudeControl``: reduced attitude (tilt first,
  yaw weighted by MC_YAW_WEIGHT), ``rate_sp = P .* 2 * imag(q^-1 q_sp)`` clamped to MC_*RATE_MAX.
* :class:`PositionControl` = PX4 ``mc_pos_control/PositionControl``: position P (MPC_XY_P,
  MPC_Z_P) -> velocity PID with derivative of the measured velocity (MPC_*_VEL_*_ACC) ->
  acceleration -> body z + collective thrust via MPC_THR_HOVER (``thrust = a_z * hover/g - hover``),
  tilt limit MPC_TILTMAX_AIR, vertical priority with MPC_THR_XY_MARG, integrator anti-windup
  (vertical: stop at the thrust limits; horizontal: tracking anti-windup) -> attitude setpoint.

Not modeled: the jerk-limited trajectory generators of PX4's flight tasks (setpoints step; the
velocity limits MPC_XY_VEL_MAX / MPC_Z_VEL_MAX_* still apply) and the hover thrust estimator (the
vertical velocity integrator absorbs a hover-thrust error instead).
"""

from __future__ import annotations

import math

__all__ = [
    "GRAVITY", "q_mul", "q_conj", "q_normalize", "q_from_two_vectors", "q_from_dcm_cols",
    "q_to_euler", "q_dcm_z", "q_from_euler", "body_z_to_attitude", "AttitudeControl",
    "PositionControl",
]

GRAVITY = 9.80665  # m/s^2
_NAN = math.nan
_FLT_EPS = 1.1920929e-07


def q_mul(a, b):
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw)


def q_conj(q):
    return (q[0], -q[1], -q[2], -q[3])


def q_normalize(q):
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    if not n > 0.0:
        return (1.0, 0.0, 0.0, 0.0)
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


def q_dcm_z(q):
    """Third column of R(q): the body z axis in NED."""
    w, x, y, z = q
    return (2.0 * (w * y + x * z), 2.0 * (y * z - w * x), w * w - x * x - y * y + z * z)


def q_from_two_vectors(src, dst, eps: float = 1e-5):
    """Shortest rotation taking ``src`` to ``dst`` (PX4 ``Quaternion(src, dst)``)."""
    cx = src[1] * dst[2] - src[2] * dst[1]
    cy = src[2] * dst[0] - src[0] * dst[2]
    cz = src[0] * dst[1] - src[1] * dst[0]
    dt = src[0] * dst[0] + src[1] * dst[1] + src[2] * dst[2]
    if math.sqrt(cx * cx + cy * cy + cz * cz) < eps and dt < 0:
        a = (abs(src[0]), abs(src[1]), abs(src[2]))
        if a[0] < a[1]:
            ax = (1.0, 0.0, 0.0) if a[0] < a[2] else (0.0, 0.0, 1.0)
        else:
            ax = (0.0, 1.0, 0.0) if a[1] < a[2] else (0.0, 0.0, 1.0)
        cx = src[1] * ax[2] - src[2] * ax[1]
        cy = src[2] * ax[0] - src[0] * ax[2]
        cz = src[0] * ax[1] - src[1] * ax[0]
        w = 0.0
    else:
        n2 = (src[0] ** 2 + src[1] ** 2 + src[2] ** 2) * (dst[0] ** 2 + dst[1] ** 2 + dst[2] ** 2)
        w = dt + math.sqrt(n2)
    return q_normalize((w, cx, cy, cz))


def q_from_dcm_cols(bx, by, bz):
    """Quaternion of the rotation matrix with columns ``bx, by, bz`` (PX4 ``Quatf(Dcmf)``)."""
    r00, r10, r20 = bx
    r01, r11, r21 = by
    r02, r12, r22 = bz
    tr = r00 + r11 + r22
    if tr > 0.0:
        s = math.sqrt(tr + 1.0)
        w = s * 0.5
        s = 0.5 / s
        q = (w, (r21 - r12) * s, (r02 - r20) * s, (r10 - r01) * s)
    else:
        # find the largest diagonal element
        if r00 >= r11 and r00 >= r22:
            s = math.sqrt(1.0 + r00 - r11 - r22)
            x = s * 0.5
            s = 0.5 / s
            q = ((r21 - r12) * s, x, (r01 + r10) * s, (r02 + r20) * s)
        elif r11 >= r22:
            s = math.sqrt(1.0 + r11 - r00 - r22)
            y = s * 0.5
            s = 0.5 / s
            q = ((r02 - r20) * s, (r01 + r10) * s, y, (r12 + r21) * s)
        else:
            s = math.sqrt(1.0 + r22 - r00 - r11)
            z = s * 0.5
            s = 0.5 / s
            q = ((r10 - r01) * s, (r02 + r20) * s, (r12 + r21) * s, z)
    return q_normalize(q)


def q_to_euler(q):
    """(roll, pitch, yaw) in rad, ZYX intrinsic (MAVLink ATTITUDE)."""
    w, x, y, z = q
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    s = 2.0 * (w * y - z * x)
    pitch = math.asin(1.0 if s > 1.0 else (-1.0 if s < -1.0 else s))
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


def q_from_euler(roll: float, pitch: float, yaw: float):
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)


def body_z_to_attitude(bz, yaw_sp: float):
    """PX4 ``ControlMath::bodyzToAttitude``: desired body z (NED, any length) + yaw -> q."""
    n = math.sqrt(bz[0] ** 2 + bz[1] ** 2 + bz[2] ** 2)
    if n * n < _FLT_EPS:
        bz = (0.0, 0.0, 1.0)
        n = 1.0
    bz = (bz[0] / n, bz[1] / n, bz[2] / n)
    yc = (-math.sin(yaw_sp), math.cos(yaw_sp), 0.0)
    bx = (yc[1] * bz[2] - yc[2] * bz[1], yc[2] * bz[0] - yc[0] * bz[2], yc[0] * bz[1] - yc[1] * bz[0])
    if bz[2] < 0.0:
        bx = (-bx[0], -bx[1], -bx[2])
    if abs(bz[2]) < 1e-6:
        bx = (0.0, 0.0, 1.0)
    nx = math.sqrt(bx[0] ** 2 + bx[1] ** 2 + bx[2] ** 2)
    bx = (bx[0] / nx, bx[1] / nx, bx[2] / nx)
    by = (bz[1] * bx[2] - bz[2] * bx[1], bz[2] * bx[0] - bz[0] * bx[2], bz[0] * bx[1] - bz[1] * bx[0])
    return q_from_dcm_cols(bx, by, bz)


class AttitudeControl:
    """PX4 quaternion attitude controller -> body-rate setpoint (rad/s)."""

    def __init__(self, params) -> None:
        self._params = params
        self._pver = -1
        self._reload()

    def _reload(self) -> None:
        p = self._params
        self.gain = (float(p["MC_ROLL_P"]), float(p["MC_PITCH_P"]), float(p["MC_YAW_P"]))
        self.yaw_w = min(max(float(p["MC_YAW_WEIGHT"]), 0.0), 1.0)
        self.rate_lim = (math.radians(p["MC_ROLLRATE_MAX"]), math.radians(p["MC_PITCHRATE_MAX"]),
                         math.radians(p["MC_YAWRATE_MAX"]))
        self._pver = p.version

    def update(self, q, qd, yawspeed_ff: float = 0.0):
        if self._pver != self._params.version:
            self._reload()
        e_z = q_dcm_z(q)
        e_z_d = q_dcm_z(qd)
        qd_red = q_from_two_vectors(e_z, e_z_d)
        if abs(qd_red[1]) > 1.0 - 1e-5 or abs(qd_red[2]) > 1.0 - 1e-5:
            qd_red = qd
        else:
            qd_red = q_mul(qd_red, q)
        q_mix = q_mul(q_conj(qd_red), qd)
        if q_mix[0] < 0.0:
            q_mix = (-q_mix[0], -q_mix[1], -q_mix[2], -q_mix[3])
        w0 = min(max(q_mix[0], -1.0), 1.0)
        w3 = min(max(q_mix[3], -1.0), 1.0)
        yw = self.yaw_w
        qd = q_mul(qd_red, (math.cos(yw * math.acos(w0)), 0.0, 0.0, math.sin(yw * math.asin(w3))))
        qe = q_mul(q_conj(q), qd)
        if qe[0] < 0.0:
            qe = (-qe[0], -qe[1], -qe[2], -qe[3])
        g, lim = self.gain, self.rate_lim
        out = [2.0 * qe[1] * g[0], 2.0 * qe[2] * g[1], 2.0 * qe[3] * g[2]]
        if yawspeed_ff == yawspeed_ff and yawspeed_ff != 0.0:
            # feed-forward yaw rate about world z, expressed in the body frame (PX4)
            wz = q_dcm_z(q_conj(q))
            out[0] += wz[0] * yawspeed_ff
            out[1] += wz[1] * yawspeed_ff
            out[2] += wz[2] * yawspeed_ff
        for i in range(3):
            out[i] = lim[i] if out[i] > lim[i] else (-lim[i] if out[i] < -lim[i] else out[i])
        return out


class PositionControl:
    """PX4 multicopter position/velocity controller (see module docstring).

    ``update`` takes the setpoint as ``pos_sp`` and ``vel_ff`` 3-tuples whose entries may be NaN
    (NaN position = that axis is velocity-controlled; NaN velocity too = no control on that axis,
    i.e. zero acceleration demand) and returns ``(q_sp, thrust_norm)``.
    """

    def __init__(self, params) -> None:
        self._params = params
        self._pver = -1
        self.vel_int = [0.0, 0.0, 0.0]  # m/s^2
        self._vel_prev: tuple[float, float, float] | None = None
        self.vel_dot = [0.0, 0.0, 0.0]
        self.thr_sp = (0.0, 0.0, 0.0)
        self.vel_sp = (0.0, 0.0, 0.0)
        self.acc_sp = (0.0, 0.0, 0.0)
        self._reload()

    def _reload(self) -> None:
        p = self._params
        self.pos_p = (p["MPC_XY_P"], p["MPC_XY_P"], p["MPC_Z_P"])
        self.vel_p = (p["MPC_XY_VEL_P_ACC"], p["MPC_XY_VEL_P_ACC"], p["MPC_Z_VEL_P_ACC"])
        self.vel_i = (p["MPC_XY_VEL_I_ACC"], p["MPC_XY_VEL_I_ACC"], p["MPC_Z_VEL_I_ACC"])
        self.vel_d = (p["MPC_XY_VEL_D_ACC"], p["MPC_XY_VEL_D_ACC"], p["MPC_Z_VEL_D_ACC"])
        self.lim_vel_xy = float(p["MPC_XY_VEL_MAX"])
        self.lim_vel_up = float(p["MPC_Z_VEL_MAX_UP"])
        self.lim_vel_dn = float(p["MPC_Z_VEL_MAX_DN"])
        self.lim_thr_min = float(p["MPC_THR_MIN"])
        self.lim_thr_max = float(p["MPC_THR_MAX"])
        self.lim_thr_xy_margin = float(p["MPC_THR_XY_MARG"])
        self.lim_tilt = math.radians(p["MPC_TILTMAX_AIR"])
        self.hover = float(p["MPC_THR_HOVER"])
        self.veld_lp_hz = float(p["MPC_VELD_LP"])
        self._pver = p.version

    def reset(self) -> None:
        """Integrators and derivative state to zero (PX4 ``resetIntegral`` + filter reset)."""
        self.vel_int = [0.0, 0.0, 0.0]
        self._vel_prev = None
        self.vel_dot = [0.0, 0.0, 0.0]

    def update(self, dt: float, pos, vel, pos_sp, vel_ff, yaw_sp: float, xy_vel_limit: float = _NAN):
        if self._pver != self._params.version:
            self._reload()
        # velocity derivative, low-passed (PX4 MPC_VELD_LP)
        if self._vel_prev is None:
            self.vel_dot = [0.0, 0.0, 0.0]
        else:
            fc = self.veld_lp_hz
            a = dt / (dt + 1.0 / (2.0 * math.pi * fc)) if fc > 0 else 1.0
            for i in range(3):
                raw = (vel[i] - self._vel_prev[i]) / dt
                self.vel_dot[i] += a * (raw - self.vel_dot[i])
        self._vel_prev = (vel[0], vel[1], vel[2])

        # --- position control: vel_sp = vel_ff + P (pos_sp - pos); NaN terms have no influence
        vsp = [0.0, 0.0, 0.0]
        vsp_pos = [0.0, 0.0, 0.0]
        valid = [False, False, False]
        for i in range(3):
            ff = vel_ff[i]
            ps = pos_sp[i]
            v = 0.0
            ok = False
            if ff == ff:
                v += ff
                ok = True
            if ps == ps:
                vp = (ps - pos[i]) * self.pos_p[i]
                vsp_pos[i] = vp
                v += vp
                ok = True
            vsp[i] = v if ok else _NAN
            valid[i] = ok
        lim_xy = self.lim_vel_xy if not (xy_vel_limit == xy_vel_limit) else min(self.lim_vel_xy,
                                                                                 xy_vel_limit)
        if valid[0] and valid[1]:
            n = math.hypot(vsp[0], vsp[1])
            if n > lim_xy:
                vsp[0] *= lim_xy / n
                vsp[1] *= lim_xy / n
        if valid[2]:
            vsp[2] = min(max(vsp[2], -self.lim_vel_up), self.lim_vel_dn)
        self.vel_sp = tuple(vsp)

        # --- velocity control
        vi = self.vel_int
        vi[2] = min(max(vi[2], -GRAVITY), GRAVITY)
        acc = [0.0, 0.0, 0.0]
        err = [0.0, 0.0, 0.0]
        for i in range(3):
            if valid[i]:
                e = vsp[i] - vel[i]
                err[i] = e
                acc[i] = e * self.vel_p[i] + vi[i] - self.vel_dot[i] * self.vel_d[i]
        # --- acceleration -> thrust vector
        hover = self.hover
        z_specific_force = -GRAVITY + acc[2]
        bz = [-acc[0], -acc[1], -z_specific_force]
        n = math.sqrt(bz[0] ** 2 + bz[1] ** 2 + bz[2] ** 2)
        bz = [bz[0] / n, bz[1] / n, bz[2] / n] if n > 0 else [0.0, 0.0, 1.0]
        # limit tilt against world up (0, 0, 1)
        dot = bz[2]
        ang = math.acos(min(max(dot, -1.0), 1.0))
        if ang > self.lim_tilt:
            rej = [bz[0], bz[1], 0.0]
            rn = math.hypot(rej[0], rej[1])
            if rn * rn < _FLT_EPS:
                rej, rn = [1.0, 0.0, 0.0], 1.0
            s, c = math.sin(self.lim_tilt), math.cos(self.lim_tilt)
            bz = [s * rej[0] / rn, s * rej[1] / rn, c]
        thrust_ned_z = acc[2] * (hover / GRAVITY) - hover
        cos_ned_body = bz[2]
        coll = min(thrust_ned_z / cos_ned_body, -self.lim_thr_min) if cos_ned_body > 1e-6 else \
            -self.lim_thr_min
        thr = [bz[0] * coll, bz[1] * coll, bz[2] * coll]
        # vertical anti-windup
        if (thr[2] >= -self.lim_thr_min and err[2] >= 0.0) or \
                (thr[2] <= -self.lim_thr_max and err[2] <= 0.0):
            err[2] = 0.0
        # vertical priority with a horizontal margin
        thr_xy = math.hypot(thr[0], thr[1])
        tmax2 = self.lim_thr_max ** 2
        alloc_h = min(thr_xy, self.lim_thr_xy_margin)
        tz_max2 = tmax2 - alloc_h * alloc_h
        thr[2] = max(thr[2], -math.sqrt(max(tz_max2, 0.0)))
        txy_max2 = tmax2 - thr[2] * thr[2]
        txy_max = math.sqrt(txy_max2) if txy_max2 > 0 else 0.0
        if thr_xy > txy_max and thr_xy > 0:
            thr[0] *= txy_max / thr_xy
            thr[1] *= txy_max / thr_xy
        # horizontal tracking anti-windup
        if self.vel_p[0] > 0:
            prod = (thr[0] * GRAVITY / hover, thr[1] * GRAVITY / hover)
            arw = 2.0 / self.vel_p[0]
            if acc[0] ** 2 + acc[1] ** 2 > prod[0] ** 2 + prod[1] ** 2:
                lim_acc = prod
            else:
                lim_acc = (acc[0], acc[1])
            err[0] -= arw * (acc[0] - lim_acc[0])
            err[1] -= arw * (acc[1] - lim_acc[1])
        for i in range(3):
            e = err[i]
            if valid[i] and e == e:
                vi[i] += e * self.vel_i[i] * dt
        self.acc_sp = tuple(acc)
        self.thr_sp = tuple(thr)
        # --- thrust vector -> attitude setpoint
        q_sp = body_z_to_attitude((-thr[0], -thr[1], -thr[2]), yaw_sp)
        return q_sp, math.sqrt(thr[0] ** 2 + thr[1] ** 2 + thr[2] ** 2)
