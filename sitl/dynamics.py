"""Rigid-body math for the plant: quaternions, Euler angles, the 6-DOF integrator, foot contact.

Everything here is pure and written on plain Python floats (the plant's hot path runs ~1e5 steps
per second of wall time; numpy on 3-vectors would cost ~1 us per call).

Conventions: quaternions scalar-first (w, x, y, z) mapping body FRD vectors into NED
(``v_ned = R(q) v_frd``); Euler angles ZYX (yaw, then pitch, then roll), ``R = Rz(yaw) Ry(pitch) Rx(roll)``.

Integrator (``rigid_body_step``), one step of length h with forces evaluated at the step start:

* translation, semi-implicit (symplectic) Euler: ``v += a h; p += v h`` -- stable for the stiff
  contact springs as long as their period is >> h (see ``sitl.plant``);
* rotation, a kick-drift splitting of Euler's equations ``I w' = tau - w x I w`` in terms of the
  body angular momentum ``L = I w``: kick ``L += tau h``; drift: rotate the attitude by ``w h``
  (exact exponential map) and the body-frame ``L`` by the inverse of the same rotation, with
  ``w = I^-1 L`` taken at the drift's midpoint (``L - (h/2) w x L``). The drift is the exact
  solution of ``L' = -w x L`` with w frozen, so without torque the world-frame angular momentum
  ``R(q) L`` and ``|L|`` are conserved to round-off; the midpoint rate makes the free precession
  second order (energy drift ~1e-8 over 5 s of a 3 rad/s tumble at h = 1 ms). ``|q|`` is
  renormalised every step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


# ----- quaternions & Euler angles ------------------------------------------------------------------
def quat_from_euler(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    """ZYX Euler angles (rad) -> scalar-first quaternion (body -> NED)."""
    cr, sr = math.cos(0.5 * roll), math.sin(0.5 * roll)
    cp, sp = math.cos(0.5 * pitch), math.sin(0.5 * pitch)
    cy, sy = math.cos(0.5 * yaw), math.sin(0.5 * yaw)
    return (cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy)


def euler_from_quat(qw: float, qx: float, qy: float, qz: float) -> tuple[float, float, float]:
    """Scalar-first quaternion -> ZYX Euler angles (roll, pitch, yaw), rad."""
    roll = math.atan2(2.0 * (qw * qx + qy * qz), 1.0 - 2.0 * (qx * qx + qy * qy))
    sp = 2.0 * (qw * qy - qz * qx)
    pitch = math.asin(max(-1.0, min(1.0, sp)))
    yaw = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
    return roll, pitch, yaw


def rotmat_from_quat(qw: float, qx: float, qy: float, qz: float) -> tuple[float, ...]:
    """Rotation matrix R(q) (body -> NED), row-major 9-tuple (q assumed unit)."""
    xx, yy, zz = qx * qx, qy * qy, qz * qz
    xy, xz, yz = qx * qy, qx * qz, qy * qz
    wx, wy, wz = qw * qx, qw * qy, qw * qz
    return (1.0 - 2.0 * (yy + zz), 2.0 * (xy - wz), 2.0 * (xz + wy),
            2.0 * (xy + wz), 1.0 - 2.0 * (xx + zz), 2.0 * (yz - wx),
            2.0 * (xz - wy), 2.0 * (yz + wx), 1.0 - 2.0 * (xx + yy))


def euler_from_rotmat(r: tuple[float, ...]) -> tuple[float, float, float]:
    """Row-major rotation matrix -> ZYX Euler angles (roll, pitch, yaw), rad."""
    roll = math.atan2(r[7], r[8])
    pitch = -math.asin(max(-1.0, min(1.0, r[6])))
    yaw = math.atan2(r[3], r[0])
    return roll, pitch, yaw


def quat_mul(a: tuple[float, ...], b: tuple[float, ...]) -> tuple[float, float, float, float]:
    """Hamilton product a * b of scalar-first quaternions."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw)


def rotmat_mul_t(a: tuple[float, ...], b: tuple[float, ...]) -> tuple[float, ...]:
    """a^T b for row-major 3x3 matrices."""
    return tuple(sum(a[3 * k + i] * b[3 * k + j] for k in range(3)) for i in range(3) for j in range(3))


def aligned_euler_from_normal(n_up: tuple[float, float, float], yaw: float) -> tuple[float, float, float]:
    """ZYX Euler (roll, pitch, yaw) of the attitude with body z = -n_up (NED unit normal) and the given yaw."""
    nn, ne, nd = n_up
    c, s = math.cos(yaw), math.sin(yaw)
    # -n_up in the yaw-rotated frame equals Ry(pitch) Rx(roll) e3 = (cr sp, -sr, cr cp)
    mx, my, mz = -(c * nn + s * ne), -(-s * nn + c * ne), -nd
    roll = -math.asin(max(-1.0, min(1.0, my)))
    pitch = math.atan2(mx, mz)
    return roll, pitch, yaw


# ----- rigid body -----------------------------------------------------------------------------------
def rigid_body_step(x: list[float], f_n: float, f_e: float, f_d: float,
                    tau_x: float, tau_y: float, tau_z: float,
                    mass: float, ix: float, iy: float, iz: float, h: float) -> list[float]:
    """Advance the 13-float state ``[pN pE pD vN vE vD qw qx qy qz wx wy wz]`` by ``h`` seconds.

    ``f_*``: total world-frame force on the CoM incl. gravity (N); ``tau_*``: total body-frame torque
    about the CoM (N m); ``mass`` (kg), ``ix, iy, iz`` principal inertia (kg m^2). See the module
    docstring for the scheme.
    """
    pn, pe, pd, vn, ve, vd, qw, qx, qy, qz, wx, wy, wz = x
    # translation: symplectic Euler
    vn += f_n / mass * h
    ve += f_e / mass * h
    vd += f_d / mass * h
    pn += vn * h
    pe += ve * h
    pd += vd * h
    # rotation: kick
    lx = ix * wx + tau_x * h
    ly = iy * wy + tau_y * h
    lz = iz * wz + tau_z * h
    wx, wy, wz = lx / ix, ly / iy, lz / iz
    # drift rate: w at the drift's midpoint, from L(h/2) ~ L - (h/2) w x L (makes the scheme 2nd order)
    hh = 0.5 * h
    wx, wy, wz = ((lx - hh * (wy * lz - wz * ly)) / ix,
                  (ly - hh * (wz * lx - wx * lz)) / iy,
                  (lz - hh * (wx * ly - wy * lx)) / iz)
    # drift: dq = exp(w h / 2)
    wn = math.sqrt(wx * wx + wy * wy + wz * wz)
    half = 0.5 * wn * h
    if half > 1e-9:
        s = math.sin(half) / wn
        dw = math.cos(half)
    else:
        s = 0.5 * h
        dw = 1.0
    dx, dy, dz = wx * s, wy * s, wz * s
    # q <- q * dq
    nw = qw * dw - qx * dx - qy * dy - qz * dz
    nx = qw * dx + qx * dw + qy * dz - qz * dy
    ny = qw * dy - qx * dz + qy * dw + qz * dx
    nz = qw * dz + qx * dy - qy * dx + qz * dw
    inv = 1.0 / math.sqrt(nw * nw + nx * nx + ny * ny + nz * nz)
    # L <- R(dq)^T L  (rotate by the conjugate: vector part u = -d)
    tx = 2.0 * (dz * ly - dy * lz)  # t = 2 (u x L) with u = -d  ->  -2 (d x L)
    ty = 2.0 * (dx * lz - dz * lx)
    tz = 2.0 * (dy * lx - dx * ly)
    lx2 = lx + dw * tx - (dy * tz - dz * ty)  # + u x t = -(d x t)
    ly2 = ly + dw * ty - (dz * tx - dx * tz)
    lz2 = lz + dw * tz - (dx * ty - dy * tx)
    return [pn, pe, pd, vn, ve, vd, nw * inv, nx * inv, ny * inv, nz * inv, lx2 / ix, ly2 / iy, lz2 / iz]


# ----- contact ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ContactParams:
    """Per-point spring-damper normal force plus elasto-plastic (stick-slip) Coulomb friction.

    Normal: ``Fn = max(0, k pen - c v_n)`` along the surface's upward normal (pen = penetration
    along the normal, v_n = separation speed). Friction: each point in contact keeps an anchor on the
    surface; the tangential force is a stiff spring-damper to it, ``Ft = -k_t s - c_t v_t``, capped
    at ``mu Fn``; when capped the anchor is dragged along (sliding, kinetic friction = mu Fn). Below
    the friction angle the anchor holds, so a resting vehicle does not creep (the static offset is
    ``m g sin(slope) / (n k_t)``, sub-millimetre), above it the feet slide.
    """

    stiffness_n_m: float = 1.0e4  # N/m, normal spring per contact point
    damping_n_s_m: float = 126.0  # N s/m, normal damper per point (~critical for m/4 = 0.4 kg)
    tangential_stiffness_n_m: float = 1.0e4  # N/m, stick spring per point
    tangential_damping_n_s_m: float = 126.0  # N s/m, stick damper per point
    friction_mu: float = 0.6  # -, Coulomb coefficient (static = kinetic)

    def __post_init__(self) -> None:
        for name in ("stiffness_n_m", "damping_n_s_m", "tangential_stiffness_n_m",
                     "tangential_damping_n_s_m", "friction_mu"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name}: expected a finite non-negative number, got {v!r}")
        if self.stiffness_n_m <= 0 or self.tangential_stiffness_n_m <= 0:
            raise ValueError("stiffness_n_m and tangential_stiffness_n_m must be positive")


def contact_force(pen: float, nn: float, ne: float, nd: float,
                  fn_: float, fe: float, fd: float, vn_: float, ve: float, vd: float,
                  anchor: list[float] | None, k: float, c: float, kt: float, ct: float, mu: float
                  ) -> tuple[float, float, float, list[float]]:
    """Force (NED, N) on a contact point at ``(fn_, fe, fd)`` moving at ``(vn_, ve, vd)``.

    ``pen`` > 0 is the penetration along the upward unit normal ``(nn, ne, nd)``; ``anchor`` the
    stick anchor (None on first contact). Returns ``(Fn, Fe, Fd, new_anchor)``.
    """
    vnorm = nn * vn_ + ne * ve + nd * vd  # > 0: separating
    fnorm = k * pen - c * vnorm
    if fnorm < 0.0:
        fnorm = 0.0
    if anchor is None:
        anchor = [fn_, fe, fd]
    sn, se, sd = fn_ - anchor[0], fe - anchor[1], fd - anchor[2]
    sdot = sn * nn + se * ne + sd * nd
    sn -= sdot * nn
    se -= sdot * ne
    sd -= sdot * nd
    tn = -kt * sn - ct * (vn_ - vnorm * nn)
    te = -kt * se - ct * (ve - vnorm * ne)
    td = -kt * sd - ct * (vd - vnorm * nd)
    t2 = tn * tn + te * te + td * td
    lim = mu * fnorm
    if t2 > lim * lim:
        scale = lim / math.sqrt(t2)
        tn *= scale
        te *= scale
        td *= scale
        # re-anchor so that the spring alone gives the capped force: s = -Ft / kt
        anchor = [fn_ + tn / kt, fe + te / kt, fd + td / kt]
    return fnorm * nn + tn, fnorm * ne + te, fnorm * nd + td, anchor
