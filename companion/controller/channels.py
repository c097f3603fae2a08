"""Plain-float hot path of the controller: per-channel observer + RC + LQT law state, the input
delay line, and the per-tick measurement conversions.

The numpy designs of :mod:`.observer` and :mod:`.robust` are copied into tuples of floats once, so
a tick is a few dozen float multiplications per channel (CPython is far slower on 2x2 numpy
arrays than on floats). The coefficient tuples are unpacked by position in the update methods, in
the order they are built here. Float operations are written in a fixed order: the same inputs give
bit-identical outputs (replay).
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from companion.controller.actuation import euler_rates_from_body
from companion.controller.design import DelayTap
from companion.controller.lateral import AxisLaw
from companion.controller.lqt import LqtPlan
from companion.controller.observer import Observer
from companion.controller.plan import AxisState
from companion.controller.robust import RobustCompensator, rc_warm_state
from companion.types import StateEstimate

__all__ = ["Channel", "LateralAxis", "TickInputs", "axis_states_from_estimate", "delayed", "delayed_by_path", "propagate",
           "euler_rates", "lateral_measurement",
           "slope_rise", "warm_channels"]

#: Columns of a coupled law's gains (:class:`~.lateral.AxisLaw`): the state order of :class:`AxisState`.
_POS, _VEL, _ANGLE, _RATE, _DIST = range(len(AxisState._fields))

#: One delay-line entry: the virtual input applied at a tick per channel (what the RC compares the
#: plant with), then the nominal input (``applied - v``: what the observer's model got), each in the
#: order of :data:`~.config.CHANNELS`.
TickInputs = tuple[float, float, float, float, float, float, float, float]


def delayed(hist: deque[TickInputs], tap: DelayTap) -> TickInputs:
    """The inputs the plant got over the last period through a path of latency ``tap``: the entry
    ``tap.ticks`` back, interpolated with the one before it by ``tap.frac`` (:func:`~.robust.delay_taps`)."""
    a = hist[-1 - tap.ticks]
    fr = tap.frac
    if not fr:
        return a
    a0, a1, a2, a3, a4, a5, a6, a7 = a
    b0, b1, b2, b3, b4, b5, b6, b7 = hist[-2 - tap.ticks]
    g = 1.0 - fr
    return (g * a0 + fr * b0, g * a1 + fr * b1, g * a2 + fr * b2, g * a3 + fr * b3,
            g * a4 + fr * b4, g * a5 + fr * b5, g * a6 + fr * b6, g * a7 + fr * b7)


def delayed_by_path(hist: deque[TickInputs], tap_yaw: DelayTap, tap_att: DelayTap, tap_z: DelayTap) -> TickInputs:
    """:func:`delayed` with a latency per path (lateral mode): yaw, roll and pitch (the rate loop's
    dead time), height (the motors' lag)."""
    k, fr = tap_yaw.ticks, tap_yaw.frac
    _, _, _, a_y, _, _, _, o_y = hist[-1 - k]
    if fr:
        _, _, _, b_y, _, _, _, q_y = hist[-2 - k]
        g = 1.0 - fr
        a_y, o_y = g * a_y + fr * b_y, g * o_y + fr * q_y
    k, fr = tap_att.ticks, tap_att.frac
    _, a_r, a_p, _, _, o_r, o_p, _ = hist[-1 - k]
    if fr:
        _, b_r, b_p, _, _, q_r, q_p, _ = hist[-2 - k]
        g = 1.0 - fr
        a_r, a_p, o_r, o_p = g * a_r + fr * b_r, g * a_p + fr * b_p, g * o_r + fr * q_r, g * o_p + fr * q_p
    k, fr = tap_z.ticks, tap_z.frac
    a_h, _, _, _, o_h, _, _, _ = hist[-1 - k]
    if fr:
        b_h, _, _, _, q_h, _, _, _ = hist[-2 - k]
        g = 1.0 - fr
        a_h, o_h = g * a_h + fr * b_h, g * o_h + fr * q_h
    return a_h, a_r, a_p, a_y, o_h, o_r, o_p, o_y


def propagate(pred_c: tuple[float, ...], x1: float, x2: float, hist: deque[TickInputs], first_back: int,
              steps: int, col: int) -> tuple[float, float]:
    """A channel's ``(x1, x2)`` ``steps`` periods ahead on its model (``Channel.pred_c``: Ad, Bd), fed
    the inputs in transit: ``hist[-first_back]``, ``hist[-first_back + 1]``, ... (column ``col``),
    the entries after the one the observer last used (``first_back`` = its tap's whole ticks)."""
    a00, a01, a10, a11, b0, b1 = pred_c
    for j in range(steps):
        u = hist[-first_back + j][col]
        x1, x2 = a00 * x1 + a01 * x2 + b0 * u, a10 * x1 + a11 * x2 + b1 * u
    return x1, x2


def euler_rates(p: float, q: float, r: float, roll: float, pitch: float) -> tuple[float, float, float]:
    """Body rates FRD -> ZYX Euler rates (``cos(pitch)`` bounded away from 0 by 1e-3), rad/s.

    The controller's own rounding order (``w sin(pitch) / cos(pitch)``), which
    :func:`~.actuation.euler_rates_from_body` does not share bit for bit."""
    sr, cr = math.sin(roll), math.cos(roll)
    cp = math.cos(pitch)
    if -1e-3 < cp < 1e-3:
        cp = 1e-3 if cp >= 0.0 else -1e-3
    w = q * sr + r * cr
    return p + w * math.sin(pitch) / cp, q * cr - r * sr, w / cp


def lateral_measurement(est: StateEstimate, heading_cs: tuple[float, float], g_acc: float
                        ) -> tuple[float, float, float, float, float, float]:
    """Heading-frame ``(p_f, p_r, v_f, v_r, a_f, a_r)``: position, velocity and the thrust
    direction's horizontal acceleration ``G (-z_b,h / z_b,d)`` at ``G = g_acc`` for the measured
    attitude (see :mod:`.lateral`); ``heading_cs`` is ``(cos, sin)`` of the heading."""
    cy, sy = heading_cs
    pn, pe = est.pos_ned_m[0], est.pos_ned_m[1]
    vn, ve = est.vel_ned_m_s[0], est.vel_ned_m_s[1]
    roll, pitch, yaw = est.roll_rad, est.pitch_rad, est.yaw_rad
    sr, cr = math.sin(roll), math.cos(roll)
    sp, cp = math.sin(pitch), math.cos(pitch)
    syw, cyw = math.sin(yaw), math.cos(yaw)
    zn = cr * sp * cyw + sr * syw
    ze = cr * sp * syw - sr * cyw
    zd = cr * cp
    k = -g_acc / (zd if zd > 1e-3 else 1e-3)
    return (cy * pn + sy * pe, -sy * pn + cy * pe, cy * vn + sy * ve, -sy * vn + cy * ve,
            k * (cy * zn + sy * ze), k * (-sy * zn + cy * ze))


def slope_rise(axes: list[LateralAxis], lat_m: tuple[float, ...] | None, use_d: bool,
               n_up: tuple[float, float, float], gain_z: float) -> float:
    """Lateral mode: the change ``c = -(n_h . a_tot) / n_d`` of the height above the slope that the
    horizontal acceleration causes, in height-input units: a known input of the height channel (its
    observer, RC and law work on ``h'' = gain u + c``).

    ``a_tot`` is the measured thrust-direction acceleration of :func:`lateral_measurement` (the
    previous one without a valid measurement ``lat_m``), plus the RC's disturbance estimate when
    ``use_d``, minus the drag."""
    lf, lr = axes
    if lat_m is not None:
        _, _, _, _, af, ar = lat_m
    else:
        af, ar = lf.w_prev, lr.w_prev
    if use_d:
        af -= lf.vr
        ar -= lr.vr
    cdrag = lf.drag
    if cdrag:
        af -= cdrag * lf.x2
        ar -= cdrag * lr.x2
    nf, nr, nd = n_up
    return -(nf * af + nr * ar) / (nd * gain_z)


def warm_channels(chs: list[Channel], est: StateEstimate, axes: list[LateralAxis] | None = None,
                  heading_cs: tuple[float, float] = (1.0, 0.0), g: float = 0.0) -> None:
    """Warm-start every channel (and the lateral axes, if given, with the heading ``(cos, sin)`` and
    gravity ``g``) at the estimate: observers at the measured state, RCs at their steady state with
    ``delta_hat = 0``."""
    roll, pitch = est.roll_rad, est.pitch_rad
    rd = est.rates_frd_rad_s
    droll, dpitch, dyaw = euler_rates(rd[0], rd[1], rd[2], roll, pitch)
    chs[0].warm(est.height_m, est.vz_up_m_s, est.height_m)
    chs[1].warm(roll, droll, roll)
    chs[2].warm(pitch, dpitch, pitch)
    chs[3].warm(est.yaw_rad, dyaw, est.yaw_rad)
    if axes is not None:
        pf, pr, vf, vr, af, ar = lateral_measurement(est, heading_cs, g)
        axes[0].warm(pf, vf, af)
        axes[1].warm(pr, vr, ar)


def axis_states_from_estimate(est: StateEstimate, heading_cs: tuple[float, float]) -> dict[str, AxisState]:
    """``(p, v, angle, rate, 0)`` per lateral axis from an estimate alone (before the filters run)."""
    cy, sy = heading_cs
    pn, pe = est.pos_ned_m[0], est.pos_ned_m[1]
    vn, ve = est.vel_ned_m_s[0], est.vel_ned_m_s[1]
    dr, dp, _ = euler_rates_from_body(*est.rates_frd_rad_s, est.roll_rad, est.pitch_rad)
    return {"forward": AxisState(cy * pn + sy * pe, cy * vn + sy * ve, est.pitch_rad, dp, 0.0),
            "right": AxisState(-sy * pn + cy * pe, -sy * vn + cy * ve, est.roll_rad, dr, 0.0)}


class Channel:
    """Plain-float observer + RC + LQT law of one 2-state SISO channel (hot path).

    State: ``x1, x2`` the observer's estimate, ``z1, z2`` the RC's state and ``vr`` its output
    (``-F delta_hat``), ``m0, m1, yp`` the previous tick's measurements and output. Law rows
    (from :meth:`load`): ``u0[i] = ff[i] - k1[i] x1 - k2[i] x2``, reference ``yr[i]``.
    """

    __slots__ = ("obs_c", "pred_c", "rc_c", "x1", "x2", "z1", "z2", "m0", "m1", "yp", "vr",
                 "k1", "k2", "ff", "yr", "obs", "rc")

    def __init__(self, obs: Observer, rc: RobustCompensator) -> None:
        self.obs = obs
        self.rc = rc
        q = obs.c_meas.shape[0]
        gp = np.zeros((2, 2))
        gn = np.zeros((2, 2))
        gp[:, :q] = obs.g_prev
        gn[:, :q] = obs.g_next
        f = float
        self.obs_c = (f(obs.phi[0, 0]), f(obs.phi[0, 1]), f(obs.phi[1, 0]), f(obs.phi[1, 1]),
                      f(obs.g_u[0, 0]), f(obs.g_u[1, 0]),
                      f(gp[0, 0]), f(gp[0, 1]), f(gp[1, 0]), f(gp[1, 1]),
                      f(gn[0, 0]), f(gn[0, 1]), f(gn[1, 0]), f(gn[1, 1]))
        self.pred_c = (f(obs.ad[0, 0]), f(obs.ad[0, 1]), f(obs.ad[1, 0]), f(obs.ad[1, 1]),
                       f(obs.bd[0, 0]), f(obs.bd[1, 0]))
        self.rc_c = (f(rc.phi[0, 0]), f(rc.phi[0, 1]), f(rc.phi[1, 0]), f(rc.phi[1, 1]),
                     f(rc.g_prev[0]), f(rc.g_prev[1]), f(rc.g_next[0]), f(rc.g_next[1]),
                     f(rc.g_u[0]), f(rc.g_u[1]), f(rc.c[0]), f(rc.c[1]), f(rc.d_y))
        self.x1 = self.x2 = self.z1 = self.z2 = self.m0 = self.m1 = self.yp = self.vr = 0.0
        self.k1: list[float] = []
        self.k2: list[float] = []
        self.ff: list[float] = []
        self.yr: list[float] = []

    def load(self, plan: LqtPlan) -> None:
        self.k1 = plan.gains[:, 0, 0].tolist()
        self.k2 = plan.gains[:, 0, 1].tolist()
        self.ff = plan.ff[:, 0].tolist()
        self.yr = plan.y_ref[:, 0].tolist()

    def load_coupled(self, law: AxisLaw) -> None:
        """The angle / rate half of a coupled axis law (lateral mode: replaces the channel's LQT)."""
        self.k1 = law.gains[:, _ANGLE].tolist()
        self.k2 = law.gains[:, _RATE].tolist()
        self.ff = law.ff.tolist()
        self.yr = law.angle_ref.tolist()

    def warm(self, m0: float, m1: float, y: float) -> None:
        q = self.obs.c_meas.shape[0]
        x = self.obs.pinv_c @ np.array([m0, m1][:q])
        z = rc_warm_state(self.rc, y, 0.0)
        self.x1, self.x2 = float(x[0]), float(x[1])
        self.z1, self.z2 = float(z[0]), float(z[1])
        self.m0, self.m1, self.yp = m0, m1, y
        *_, c1, c2, dy = self.rc_c
        self.vr = c1 * self.z1 + c2 * self.z2 + dy * y

    def update(self, m0: float, m1: float, y: float, u_obs: float, u_app: float) -> None:
        o11, o12, o21, o22, ou1, ou2, p11, p12, p21, p22, n11, n12, n21, n22 = self.obs_c
        x1, x2, q0, q1 = self.x1, self.x2, self.m0, self.m1
        self.x1 = o11 * x1 + o12 * x2 + ou1 * u_obs + p11 * q0 + p12 * q1 + n11 * m0 + n12 * m1
        self.x2 = o21 * x1 + o22 * x2 + ou2 * u_obs + p21 * q0 + p22 * q1 + n21 * m0 + n22 * m1
        r11, r12, r21, r22, rp1, rp2, rn1, rn2, ru1, ru2, c1, c2, dy = self.rc_c
        z1, z2, yp = self.z1, self.z2, self.yp
        z1, z2 = (r11 * z1 + r12 * z2 + rp1 * yp + rn1 * y + ru1 * u_app,
                  r21 * z1 + r22 * z2 + rp2 * yp + rn2 * y + ru2 * u_app)
        self.z1, self.z2 = z1, z2
        self.vr = c1 * z1 + c2 * z2 + dy * y
        self.m0, self.m1, self.yp = m0, m1, y

    def predict(self, u_obs: float) -> None:
        a11, a12, a21, a22, b1, b2 = self.pred_c
        x1, x2 = self.x1, self.x2
        self.x1 = a11 * x1 + a12 * x2 + b1 * u_obs
        self.x2 = a21 * x1 + a22 * x2 + b2 * u_obs

    def predict_terminal(self, i: int) -> float:
        """Nominal closed-loop output at tf from the current xbar, starting at plan row ``i``."""
        a11, a12, a21, a22, b1, b2 = self.pred_c
        x1, x2 = self.x1, self.x2
        k1, k2, ff = self.k1, self.k2, self.ff
        for j in range(max(i, 1), len(k1) - 1):
            u = ff[j] - k1[j] * x1 - k2[j] * x2
            x1, x2 = a11 * x1 + a12 * x2 + b1 * u, a21 * x1 + a22 * x2 + b2 * u
        return x1


class LateralAxis:
    """Plain-float (position, velocity) observer + lateral RC + the extra gains of one coupled axis.

    Observer: ``p' = v``, ``v' = -c v + a``, measuring (p, v), input ``a`` = thrust-direction
    acceleration + the RC's disturbance estimate. RC (paper eqs. 16-30 on the velocity channel
    ``v' = -c v + (a + delta)``, filter order 1 or 2): input the thrust-direction acceleration,
    output ``v_rc = -F delta_hat``; ``d_hat = -v_rc`` is the disturbance acceleration (wind) the
    LQT feeds forward through its ``d`` gain.

    State as :class:`Channel`, plus ``w_prev`` (the previous tick's thrust-direction acceleration).
    Law rows (from :meth:`load`): the coupled law's position, velocity and disturbance gains
    ``kp, kv, kd``, the thrust acceleration ``g``, the planned position ``pr`` and velocity ``pv``,
    and the tilt the law spends per unit position / velocity deviation ``tp, tv``
    (:func:`~.lateral.correction_tilt`; empty without them); ``op, ov`` the deviation the tilt
    budget has accepted (:meth:`bounded_correction`).
    """

    __slots__ = ("obs_c", "pred_c", "rc_c", "x1", "x2", "z1", "z2", "m0", "m1", "yp", "vr", "w_prev",
                 "kp", "kv", "kd", "g", "pr", "pv", "tp", "tv", "op", "ov", "obs", "rc", "drag")

    def __init__(self, obs: Observer, rc: RobustCompensator, drag: float) -> None:
        self.obs, self.rc, self.drag = obs, rc, float(drag)
        f = float
        self.obs_c = (f(obs.phi[0, 0]), f(obs.phi[0, 1]), f(obs.phi[1, 0]), f(obs.phi[1, 1]),
                      f(obs.g_u[0, 0]), f(obs.g_u[1, 0]),
                      f(obs.g_prev[0, 0]), f(obs.g_prev[0, 1]), f(obs.g_prev[1, 0]), f(obs.g_prev[1, 1]),
                      f(obs.g_next[0, 0]), f(obs.g_next[0, 1]), f(obs.g_next[1, 0]), f(obs.g_next[1, 1]))
        self.pred_c = (f(obs.ad[0, 0]), f(obs.ad[0, 1]), f(obs.ad[1, 0]), f(obs.ad[1, 1]),
                       f(obs.bd[0, 0]), f(obs.bd[1, 0]))
        r = rc.order
        phi = np.zeros((2, 2))
        phi[:r, :r] = rc.phi
        gp, gn, gu, cc = (np.zeros(2) for _ in range(4))
        gp[:r], gn[:r], gu[:r], cc[:r] = rc.g_prev, rc.g_next, rc.g_u, rc.c
        self.rc_c = (f(phi[0, 0]), f(phi[0, 1]), f(phi[1, 0]), f(phi[1, 1]), f(gp[0]), f(gp[1]), f(gn[0]), f(gn[1]),
                     f(gu[0]), f(gu[1]), f(cc[0]), f(cc[1]), f(rc.d_y))
        self.x1 = self.x2 = self.z1 = self.z2 = self.m0 = self.m1 = self.yp = self.vr = self.w_prev = 0.0
        self.kp: list[float] = []
        self.kv: list[float] = []
        self.kd: list[float] = []
        self.g: list[float] = []
        self.pr: list[float] = []
        self.pv: list[float] = []
        self.tp: list[float] = []
        self.tv: list[float] = []
        self.op = self.ov = 0.0      # deviation accepted by the tilt budget (m, m/s): bounded_correction

    def load(self, law_gains: np.ndarray, g_acc: np.ndarray, pos_ref: np.ndarray,
             vel_ref: np.ndarray | None = None, tilt_per_pos: np.ndarray | None = None,
             tilt_per_vel: np.ndarray | None = None) -> None:
        """Rows of a coupled law: ``law_gains`` (rows, 5) over the state ``(p, v, angle, rate, d)``;
        with ``vel_ref`` and the tilt rows (:class:`~.lateral.AxisLaw`) the correction can be bounded."""
        self.kp = law_gains[:, _POS].tolist()
        self.kv = law_gains[:, _VEL].tolist()
        self.kd = law_gains[:, _DIST].tolist()
        self.g = np.asarray(g_acc, dtype=float).tolist()
        self.pr = np.asarray(pos_ref, dtype=float).tolist()
        ok = vel_ref is not None and tilt_per_pos is not None and tilt_per_vel is not None
        self.pv = np.asarray(vel_ref, dtype=float).tolist() if ok else []
        self.tp = np.asarray(tilt_per_pos, dtype=float).tolist() if ok else []
        self.tv = np.asarray(tilt_per_vel, dtype=float).tolist() if ok else []
        self.op = self.ov = 0.0

    def bounded_correction(self, i: int, budget_rad: float, dt_s: float) -> float:
        """Rate command (rad/s) to add to row ``i``'s law so that the correction it commands stays
        within ``budget_rad`` of tilt: a reference governor on the plan.

        The law acts on the deviation from the plan *less an accepted offset* ``(op, ov)``. When the
        tilt the law would spend on that deviation (:func:`~.lateral.correction_tilt`, the peak of
        its own closed loop) exceeds the budget, the excess (the fraction ``1 - s``,
        :func:`~.lateral.correction_scale`) moves into the offset, which from then on coasts as
        the vehicle would without attitude change (``op' = ov``, ``ov' = -drag ov``): the law never
        sees it again, so the attitude it commands for the part it corrects stays within the
        budget (on the linear model) however long the deviation persists. The landing point and
        the along-slope speed give way by the offset. 0.0 while nothing was accepted (bit for bit
        the plain law) or without tilt rows.
        """
        if not self.tp:
            return 0.0
        op, ov = self.op, self.ov
        if op or ov:
            decay = math.exp(-self.drag * dt_s)
            op += ov * (dt_s if self.drag == 0.0 else (1.0 - decay) / self.drag)
            ov *= decay
        e_p = self.x1 - self.pr[i] - op
        e_v = self.x2 - self.pv[i] - ov
        need = self.tp[i] * abs(e_p) + self.tv[i] * abs(e_v)
        if need > budget_rad:
            f = 1.0 - budget_rad / need
            op += f * e_p
            ov += f * e_v
        self.op, self.ov = op, ov
        if not (op or ov):
            return 0.0
        return self.kp[i] * op + self.kv[i] * ov

    def warm(self, p: float, v: float, w: float) -> None:
        self.x1, self.x2 = p, v
        self.op = self.ov = 0.0
        r = self.rc.order
        z = np.zeros(2)
        z[:r] = rc_warm_state(self.rc, v, self.drag * v)     # steady state with delta_hat = 0
        self.z1, self.z2 = float(z[0]), float(z[1])
        self.m0, self.m1, self.yp, self.w_prev = p, v, v, w
        *_, c1, c2, dy = self.rc_c
        self.vr = c1 * self.z1 + c2 * self.z2 + dy * v

    def update(self, p: float, v: float, w: float, use_d: bool) -> None:
        a = 0.5 * (self.w_prev + w)          # thrust-direction acceleration over the last period
        u_obs = a - self.vr if use_d else a
        o11, o12, o21, o22, ou1, ou2, p11, p12, p21, p22, n11, n12, n21, n22 = self.obs_c
        x1, x2, q0, q1 = self.x1, self.x2, self.m0, self.m1
        self.x1 = o11 * x1 + o12 * x2 + ou1 * u_obs + p11 * q0 + p12 * q1 + n11 * p + n12 * v
        self.x2 = o21 * x1 + o22 * x2 + ou2 * u_obs + p21 * q0 + p22 * q1 + n21 * p + n22 * v
        r11, r12, r21, r22, rp1, rp2, rn1, rn2, ru1, ru2, c1, c2, dy = self.rc_c
        z1, z2, yp = self.z1, self.z2, self.yp
        z1, z2 = (r11 * z1 + r12 * z2 + rp1 * yp + rn1 * v + ru1 * a,
                  r21 * z1 + r22 * z2 + rp2 * yp + rn2 * v + ru2 * a)
        self.z1, self.z2 = z1, z2
        self.vr = c1 * z1 + c2 * z2 + dy * v
        self.m0, self.m1, self.yp, self.w_prev = p, v, v, w

    def predict(self, use_d: bool) -> None:
        a11, a12, a21, a22, b1, b2 = self.pred_c
        x1, x2 = self.x1, self.x2
        u = self.w_prev - self.vr if use_d else self.w_prev
        self.x1 = a11 * x1 + a12 * x2 + b1 * u
        self.x2 = a21 * x1 + a22 * x2 + b2 * u

