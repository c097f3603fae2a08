"""Horizontal position and velocity coupled to roll/pitch: geometry, planner and LQT models (issue 7).

Frames and the thrust-direction model
-------------------------------------
The lateral channels work in the *heading frame* of the touchdown yaw ``psi_t``: axis ``"forward"``
(NED rotated by ``psi_t``; driven by pitch) and axis ``"right"`` (driven by roll). The slope's upward
unit normal in that frame is ``n = -R(0, pitch_s, roll_s) e_z`` (the slope is defined at ``psi_t``),
``n_d < 0``.

The collective thrust keeps the paper's level-referenced tilt compensation, so its vertical part
gives the altitude acceleration ``z'' = G - g`` and the horizontal acceleration is
(:func:`accel_and_slope`)::

    a_h = G (-z_b,h / z_b,d):   a_right = G tan(roll) / cos(pitch),   a_forward = -G tan(pitch)

(pitfall 10: ``~ g roll``). At the matched attitude the along-slope component of the acceleration is
``g sin(slope)`` whatever ``G`` (pitfall 13). The height above the slope (vertical, what the height
channel tracks) is ``h = z - (n_h . p_h) / n_d + const``, so horizontal motion changes it:
``h'' = z'' + c`` with ``c = -(n_h . a_h) / n_d``. The pipeline gives ``c`` (from the measured
attitude and the RC's disturbance estimate) to the height channel as a known input, and the plan's
height reference is the altitude sigmoid plus ``-(n_h . (p_plan - p*)) / n_d``
(:meth:`LateralGeometry.height_offset`): the altitude stays the smooth sigmoid whatever the swoop,
and the thrust never has to produce the slope's rise under a moving vehicle.

Per axis the LQT model is the 5-state ``(p, v, angle, angle_rate, d)``::

    p' = v,   v' = -c_d v + b(t) angle + off(t) + d,   angle' = rate,   rate' = (u - rate)/tau,   d' = 0

with ``b(t) = G(t) da/dangle`` and ``off(t)`` the linearisation of ``a(angle)`` about the planned angle
history (re-linearised at every planner iteration), ``c_d`` the linear drag per unit mass and ``d``
the equivalent disturbance acceleration (wind) estimated by the lateral RC. The ZOH discretisation
is affine in ``b`` (exactly: two couplings through ``b`` never chain), so ``Ad(b) = Ad0 + b Ad1`` is
precomputed once. ``tau`` (and a dead time, compensated by sending the planned rate command early)
model PX4's rate loop.

The plan (final approach designed backward from the touchdown state)
--------------------------------------------------------------------
Targets at ``tf``: the CoM's normal projection on the landing point (``p* = h_n n_h``, ``h_n`` the
gear's normal height) and the velocity along the normal at the altitude profile's sink rate
(``v* = -s_n n_h``: no along-slope speed); the attitude equals the slope attitude from
``tm = tf - match_window`` on (rate command 0 over the window). Over the window only the along-slope
acceleration acts, so the plan must reach ``tm`` moving uphill at about ``g sin(slope) match_window``
after a counter-roll (pitfall 13). The constraints are ``(p, v)`` at ``tf`` and ``(angle, rate)`` at
``tm``; the rate command is piecewise linear over ``[ts, tm]`` and the planner minimises
``int u'^2 + w_p int (p - p*)^2`` (smooth rotor torque against the size of the sideways swoop) on the
nonlinear model: Gauss-Newton, each iteration an equality-constrained least-squares (KKT) solve
(:func:`plan_axis`, residual ~1e-12 m after 6 iterations).

Rotor limits (:func:`plan_lateral`): the manoeuvre length ``tm - ts`` and the excursion weight are
searched so that the planned peak angular acceleration, the collective thrust (with the hover thrust
the height RC has measured) and the swoop stay within their limits. No QP solver: the only inequality
constraints are these three peaks, monotone in the two search parameters, so a short 2-D search
with a closed-form solve per candidate is enough (and deterministic).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.signal

from companion.errors import ConfigError

__all__ = [
    "AXES",
    "LateralGeometry",
    "CoupledDiscretisation",
    "AxisPlan",
    "discretise_coupled",
    "accel_and_slope",
    "plan_axis",
    "plan_lateral",
    "LateralPlanResult",
    "LawWeights",
    "axis_laws",
    "AxisLaw",
    "HoldLaw",
    "hold_law",
    "hold_rows",
    "correction_tilt",
    "correction_scale",
]

AXES: tuple[str, str] = ("forward", "right")   # driven by pitch, by roll


@dataclass(frozen=True, slots=True)
class LateralGeometry:
    """Slope normal and touchdown targets in the heading frame of the touchdown yaw.

    Attributes
    ----------
    yaw_t_rad : float
        Heading of the lateral frame (touchdown yaw), rad.
    n_up : (3,) tuple of float
        Upward unit slope normal (forward, right, down components).
    n_ned : (3,) tuple of float
        The same in NED.
    gear_normal_height_m : float
        CoM distance from the slope along the normal at touchdown, m.
    target_angles_rad : (2,) tuple of float
        (pitch_s, roll_s): matched attitude per axis (forward axis -> pitch, right axis -> roll).
    """

    yaw_t_rad: float
    n_up: tuple[float, float, float]
    n_ned: tuple[float, float, float]
    gear_normal_height_m: float
    target_angles_rad: tuple[float, float]

    @classmethod
    def from_slope(cls, roll_s: float, pitch_s: float, yaw_t: float, gear_normal_height_m: float) -> "LateralGeometry":
        cr, sr = math.cos(roll_s), math.sin(roll_s)
        cp, sp = math.cos(pitch_s), math.sin(pitch_s)
        n = (-cr * sp, sr, -cr * cp)
        cy, sy = math.cos(yaw_t), math.sin(yaw_t)
        n_ned = (cy * n[0] - sy * n[1], sy * n[0] + cy * n[1], n[2])
        return cls(float(yaw_t), n, n_ned, float(gear_normal_height_m), (float(pitch_s), float(roll_s)))

    def to_heading(self, north: float, east: float) -> tuple[float, float]:
        """NED horizontal vector -> (forward, right)."""
        cy, sy = math.cos(self.yaw_t_rad), math.sin(self.yaw_t_rad)
        return cy * north + sy * east, -sy * north + cy * east

    def targets(self, sink_m_s: float) -> tuple[tuple[float, float], tuple[float, float]]:
        """Touchdown position and velocity targets ((p_f, p_r), (v_f, v_r)) for an altitude sink rate.

        ``sink_m_s`` is the descent rate of the altitude profile at ``tf`` (positive down); moving
        along the normal at ``s_n`` descends at ``s_n |n_d|``.
        """
        n = self.n_up
        s_n = max(0.0, float(sink_m_s)) / abs(n[2])
        h = self.gear_normal_height_m
        return (h * n[0], h * n[1]), (-s_n * n[0], -s_n * n[1])

    def height_offset(self, p_f: np.ndarray, p_r: np.ndarray, p_target: tuple[float, float]) -> np.ndarray:
        """Change of the (vertical) height above the slope caused by the horizontal offset from the
        touchdown point at a constant altitude: ``-(n_h . (p - p*)) / n_d``, m."""
        n = self.n_up
        return -(n[0] * (np.asarray(p_f) - p_target[0]) + n[1] * (np.asarray(p_r) - p_target[1])) / n[2]


def accel_and_slope(axis: str, angle: np.ndarray, other: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Horizontal acceleration per unit ``G`` along ``axis`` and its derivative w.r.t. the axis angle.

    The thrust's vertical component gives the altitude acceleration ``G - g``, so the horizontal one
    is ``G (-z_b,h / z_b,d)`` (heading frame, yaw = psi_t): ``G tan(roll)/cos(pitch)`` along
    ``"right"``, ``-G tan(pitch)`` along ``"forward"``.

    Parameters
    ----------
    axis : {"forward", "right"}
        ``"forward"``: ``angle`` is the pitch, ``other`` the roll; ``"right"``: the reverse.
    angle, other : (k,) array_like
        Rad.

    Returns
    -------
    a, da : (k,) ndarray
    """
    angle = np.asarray(angle, dtype=float)
    other = np.asarray(other, dtype=float)
    if axis == "right":
        cp = np.cos(other)
        t = np.tan(angle)
        return t / cp, (1.0 + t * t) / cp
    if axis == "forward":
        t = np.tan(angle)
        return -t, -(1.0 + t * t)
    raise ConfigError(f"lateral axis: expected 'forward' or 'right', got {axis!r}")


@dataclass(frozen=True, slots=True, eq=False)
class CoupledDiscretisation:
    """ZOH discretisation of the 5-state coupled axis model, affine in the coupling ``b``.

    ``Ad(b) = ad0 + b ad1``, ``Bd(b) = bd0 + b bd1`` (exact). States ``(p, v, angle, rate, d)``.
    """

    dt_s: float
    tau_s: float
    drag_1_s: float
    ad0: np.ndarray
    ad1: np.ndarray
    bd0: np.ndarray
    bd1: np.ndarray

    def ad(self, b: float) -> np.ndarray:
        return self.ad0 + b * self.ad1

    def step_response(self, n: int) -> np.ndarray:
        """(angle, rate) ``m`` steps after a unit step of the rate command, ``m = 0..n``: (n + 1, 2)."""
        a23, a33 = float(self.ad0[2, 3]), float(self.ad0[3, 3])
        b2, b3 = float(self.bd0[2]), float(self.bd0[3])
        rate = np.zeros(n + 1)
        rate[1:] = b3 * (1.0 - a33 ** np.arange(1, n + 1)) / (1.0 - a33)
        ang = np.zeros(n + 1)
        ang[1:] = np.cumsum(a23 * rate[:n] + b2)
        return np.column_stack([ang, rate])

    def bd(self, b: float) -> np.ndarray:
        return self.bd0 + b * self.bd1


def continuous_coupled(b: float, tau_s: float, drag_1_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Continuous ``(A, B)`` of the coupled axis at coupling ``b`` (states p, v, angle, rate, d)."""
    a = np.zeros((5, 5))
    a[0, 1] = 1.0
    a[1, 1] = -drag_1_s
    a[1, 2] = b
    a[1, 4] = 1.0
    a[2, 3] = 1.0
    a[3, 3] = -1.0 / tau_s
    bb = np.zeros((5, 1))
    bb[3, 0] = 1.0 / tau_s
    return a, bb


def discretise_coupled(dt_s: float, tau_s: float, drag_1_s: float) -> CoupledDiscretisation:
    """Exact ZOH of :func:`continuous_coupled` at ``b = 0`` and ``b = 1`` (affine in ``b``)."""
    if not (math.isfinite(dt_s) and dt_s > 0 and math.isfinite(tau_s) and tau_s > 0):
        raise ConfigError(f"lateral: expected dt_s, tau_s > 0, got {dt_s!r}, {tau_s!r}")
    out = []
    for b in (0.0, 1.0):
        a, bb = continuous_coupled(b, tau_s, drag_1_s)
        m = np.zeros((6, 6))
        m[:5, :5] = a
        m[:5, 5:] = bb
        e = scipy.linalg.expm(m * dt_s)
        out.append((e[:5, :5], e[:5, 5]))
    (a0, b0), (a1, b1) = out
    return CoupledDiscretisation(float(dt_s), float(tau_s), float(drag_1_s), a0, a1 - a0, b0, b1 - b0)


@dataclass(frozen=True, slots=True, eq=False)
class AxisPlan:
    """Nominal trajectory of one lateral axis on the loop grid ``t0 + k dt``, ``k = 0..N``.

    Attributes
    ----------
    axis : str
    x : (N + 1, 5) ndarray
        ``(p, v, angle, rate, d)``.
    u : (N,) ndarray
        Rate command (Euler rate, rad/s).
    b : (N,) ndarray
        Coupling ``G da/dangle`` at the nominal angle (m/s^2/rad).
    off : (N,) ndarray
        Affine acceleration term of the linearisation, m/s^2.
    k_start, k_match : int
        Manoeuvre start and attitude-match indices.
    peak_accel_rad_s2 : float
        Largest planned ``|angle''|``.
    residual : (5,) ndarray
        Constraint residual (p, v at tf; angle, rate, u at tm).
    """

    axis: str
    x: np.ndarray
    u: np.ndarray
    b: np.ndarray
    off: np.ndarray
    k_start: int
    k_match: int
    peak_accel_rad_s2: float
    residual: np.ndarray


def _simulate(disc: CoupledDiscretisation, g_arr: np.ndarray, axis: str, other: np.ndarray,
              x0: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nonlinear discrete propagation: each step linearised about its starting angle."""
    n = u.shape[0]
    a0, a1, b1 = disc.ad0, disc.ad1, disc.bd1
    # attitude part (rows 2, 3) is linear and independent of b:
    #   rate[k+1] = a33 rate[k] + b3 u[k],   angle[k+1] = angle[k] + a23 rate[k] + b2 u[k]
    a23, a33 = float(a0[2, 3]), float(a0[3, 3])
    b2, b3 = float(disc.bd0[2]), float(disc.bd0[3])
    rate = np.empty(n + 1)
    rate[0] = float(x0[3])
    rate[1:], _ = scipy.signal.lfilter([b3], [1.0, -a33], u, zi=[a33 * float(x0[3])])
    ang = np.empty(n + 1)
    ang[0] = float(x0[2])
    ang[1:] = float(x0[2]) + np.cumsum(a23 * rate[:n] + b2 * u)
    acc, dacc = accel_and_slope(axis, ang[:n], other[:n])
    b = g_arr * dacc
    off = g_arr * acc - b * ang[:n]
    # (p, v) with the b-dependent couplings (rows 0, 1 of ad1 / bd1) and the d column
    d = float(x0[4])
    inc_p = b * (a1[0, 2] * ang[:n] + a1[0, 3] * rate[:n] + b1[0] * u) + a0[0, 4] * (off + d)
    inc_v = b * (a1[1, 2] * ang[:n] + a1[1, 3] * rate[:n] + b1[1] * u) + a0[1, 4] * (off + d)
    m12, m22 = float(a0[0, 1]), float(a0[1, 1])
    v = np.empty(n + 1)
    v[0] = float(x0[1])
    v[1:], _ = scipy.signal.lfilter([1.0], [1.0, -m22], inc_v, zi=[m22 * float(x0[1])])
    p = np.empty(n + 1)
    p[0] = float(x0[0])
    p[1:] = float(x0[0]) + np.cumsum(m12 * v[:n] + inc_p)
    x = np.column_stack([p, v, ang, rate, np.full(n + 1, d)])
    return x, b, off


def _attitude_responses(disc: CoupledDiscretisation, u: np.ndarray) -> tuple[np.ndarray, ...]:
    """The coupling-free part of :func:`_linear_responses` (the same for every Gauss-Newton iteration).

    Returns
    -------
    ang, rate : (m, N + 1) ndarray
        Responses of angle and rate on ``k = 0..N`` to the input histories ``u`` (m, N), zero start.
    e_p, e_v : (m, N) ndarray
        ``(p, v)`` increments per unit coupling ``b``.
    """
    a0, a1, b1 = disc.ad0, disc.ad1, disc.bd1
    a23, a33 = float(a0[2, 3]), float(a0[3, 3])
    b2, b3 = float(disc.bd0[2]), float(disc.bd0[3])
    m, n = u.shape
    z = np.zeros((m, 1))
    rate = np.concatenate([z, scipy.signal.lfilter([b3], [1.0, -a33], u, axis=1)], axis=1)
    ang = np.concatenate([z, np.cumsum(a23 * rate[:, :n] + b2 * u, axis=1)], axis=1)
    e_p = a1[0, 2] * ang[:, :n] + a1[0, 3] * rate[:, :n] + b1[0] * u
    e_v = a1[1, 2] * ang[:, :n] + a1[1, 3] * rate[:, :n] + b1[1] * u
    return ang, rate, e_p, e_v


def _linear_responses(disc: CoupledDiscretisation, b: np.ndarray, u: np.ndarray,
                      att: tuple[np.ndarray, ...] | None = None) -> tuple[np.ndarray, ...]:
    """Responses of (p, v, angle, rate) on ``k = 0..N`` to input histories ``u`` (m, N), zero start,
    couplings ``b`` (N,) frozen (the Gauss-Newton linearisation of :func:`_simulate`).

    ``att`` is :func:`_attitude_responses` of ``u`` if already computed (it does not depend on ``b``).
    """
    ang, rate, e_p, e_v = _attitude_responses(disc, u) if att is None else att
    a0 = disc.ad0
    m, n = u.shape
    z = np.zeros((m, 1))
    inc_p = b * e_p
    inc_v = b * e_v
    m12, m22 = float(a0[0, 1]), float(a0[1, 1])
    v = np.concatenate([z, scipy.signal.lfilter([1.0], [1.0, -m22], inc_v, axis=1)], axis=1)
    p = np.concatenate([z, np.cumsum(m12 * v[:, :n] + inc_p, axis=1)], axis=1)
    return p, v, ang, rate


def plan_axis(axis: str, disc: CoupledDiscretisation, g_arr: np.ndarray, other: np.ndarray,
              x0, target_angle: float, p_target: float, v_target: float, k_match: int, k_start: int,
              *, iterations: int = 6, u_init: float = 0.0, excursion_weight: float = 0.0,
              knot_steps: int = 10, jerk_weight_s2: float = 0.0) -> AxisPlan:
    """Smoothest rate-command history (with an excursion penalty) meeting the touchdown constraints.

    The rate command is piecewise linear on knots every ``knot_steps`` periods over
    ``[k_start, k_match]``, equal to ``u_init`` at ``k_start`` and 0 from ``k_match`` on; the cost is
    ``int u'^2 dt + excursion_weight int_{t_start}^{tf} (p - p_target)^2 dt`` and the constraints
    are ``(p, v)`` at ``tf`` and ``(angle, rate)`` at ``tm``. Gauss-Newton on the nonlinear model: each
    iteration re-linearises the thrust direction about the last iterate and solves the
    equality-constrained least-squares problem (KKT system) for the knots.

    Parameters
    ----------
    axis : {"forward", "right"}
    disc : CoupledDiscretisation
    g_arr : (N,) ndarray
        ``G = g + z''`` at each step, m/s^2.
    other : (N + 1,) ndarray
        The other axis' angle history (rad), for the coupling of the thrust direction.
    x0 : (5,) array_like
        ``(p, v, angle, rate, d)`` at ``t0``.
    target_angle, p_target, v_target : float
        Matched angle (rad, from ``k_match`` on), position (m) and velocity (m/s) at ``tf``.
    k_match, k_start : int
        ``0 <= k_start < k_match <= N``.
    iterations : int
        Gauss-Newton iterations.
    u_init : float
        Rate command before ``k_start``.
    excursion_weight : float
        ``w_p``, (rad/s^2)^2 per m^2: how much a sideways swoop costs against rotor-torque smoothness.
    knot_steps : int
        Knot spacing, loop periods.
    jerk_weight_s2 : float
        Adds ``jerk_weight int u''^2 dt`` (s^2): smoother changes of the rate command, which PX4's rate
        loop (tens of ms of lag) follows with less torque.
    """
    g_arr = np.asarray(g_arr, dtype=float)
    n = g_arr.shape[0]
    if not 0 <= k_start < k_match <= n:
        raise ConfigError(f"lateral plan: expected 0 <= k_start < k_match <= N, got {k_start}, {k_match}, {n}")
    x0 = np.asarray(x0, dtype=float)
    dt = disc.dt_s
    nw = k_match - k_start
    n_seg = max(2, int(math.ceil(nw / max(1, int(knot_steps)))))
    knots = k_start + np.round(np.arange(n_seg + 1) * nw / n_seg).astype(int)
    k = np.arange(n, dtype=float)
    # hat functions of the knots (u = sum_j c_j hat_j), j = 0 (fixed u_init) .. n_seg (fixed 0)
    kn = knots.astype(float)
    eye = np.eye(n_seg + 1)
    hats = np.stack([np.interp(k, kn, eye[j], left=1.0 if j == 0 else 0.0, right=0.0) for j in range(n_seg + 1)])
    free = hats[1:n_seg]
    u_fix = float(u_init) * hats[0]
    d_free = np.diff(free, axis=1)
    hs = (d_free @ d_free.T) / dt
    d2_free = None
    if jerk_weight_s2 > 0.0:
        d2_free = np.diff(free, n=2, axis=1)
        hs = hs + jerk_weight_s2 * (d2_free @ d2_free.T) / dt ** 3
    w_p = float(excursion_weight) * dt
    # the free hats are 0 before k_start, so are their responses: they are computed on k_start..N only
    free_w = free[:, k_start:]
    att = _attitude_responses(disc, free_w)
    i_tf, i_tm = n - k_start, k_match - k_start   # tf, tm in the window
    c = np.zeros(n_seg - 1)
    resid = np.zeros(5)
    for it in range(iterations + 1):
        u = u_fix + c @ free
        x, b, off = _simulate(disc, g_arr, axis, other, x0, u)
        resid = np.array([x[n, 0] - p_target, x[n, 1] - v_target, x[k_match, 2] - target_angle,
                          x[k_match, 3], u[k_match] if k_match < n else 0.0])
        if it == iterations or float(np.max(np.abs(resid[:4]))) < 1e-10:
            break
        rp, rv, ra, rr = _linear_responses(disc, b[k_start:], free_w, att)
        amat = np.vstack([rp[:, i_tf], rv[:, i_tf], ra[:, i_tm], rr[:, i_tm]])
        res4 = resid[:4]
        scale = 1.0 / np.maximum(np.abs(amat).max(axis=1), 1e-12)
        amat = amat * scale[:, None]
        res4 = res4 * scale
        hmat = hs + w_p * (rp @ rp.T)
        grad = (d_free @ (np.diff(u))) / dt + w_p * (rp @ (x[k_start:, 0] - p_target))
        if d2_free is not None:
            grad = grad + jerk_weight_s2 * (d2_free @ np.diff(u, n=2)) / dt ** 3
        m = hmat.shape[0]
        kkt = np.zeros((m + 4, m + 4))
        kkt[:m, :m] = hmat
        kkt[:m, m:] = amat.T
        kkt[m:, :m] = amat
        rhs = np.concatenate([-grad, -res4])
        delta = np.linalg.solve(kkt, rhs)[:m]
        c = c + delta
    tau = disc.tau_s
    accel = (u - x[:n, 3]) / tau
    return AxisPlan(axis, x, u, b, off, int(k_start), int(k_match), float(np.max(np.abs(accel))), resid)


# --------------------------------------------------------------------------- laws
@dataclass(frozen=True, slots=True, eq=False)
class AxisLaw:
    """Per-row LQT law of one lateral axis, in the layout of :class:`~.lqt.LqtPlan` (row 0 pre,
    rows ``1..N`` the steps, row ``N + 1`` post).

    ``u = ff - gains @ (p, v, angle, rate, d)``.

    Attributes
    ----------
    gains : (N + 2, 5) ndarray
    ff : (N + 2,) ndarray
    angle_ref, pos_ref, vel_ref : (N + 2,) ndarray
        Nominal angle (rad), position (m), velocity (m/s) per row.
    g_acc : (N + 2,) ndarray
        ``G = g + h''_ref`` per row (scales the thrust-direction acceleration), m/s^2.
    b : (N + 2,) ndarray
        Coupling of the nominal linearisation per row, m/s^2/rad.
    plan : AxisPlan or None
    tilt_per_pos, tilt_per_vel : (N + 2,) ndarray or None
        Largest attitude deviation from the plan (rad) that the law commands, over the rest of the
        horizon, to correct a unit position (per m) or velocity (per m/s) deviation found at that
        row (:func:`correction_tilt`; 0 in the pre and post rows, which do not correct toward the
        touchdown point).
    """

    gains: np.ndarray
    ff: np.ndarray
    angle_ref: np.ndarray
    pos_ref: np.ndarray
    vel_ref: np.ndarray
    g_acc: np.ndarray
    b: np.ndarray
    plan: AxisPlan | None = None
    tilt_per_pos: np.ndarray | None = None
    tilt_per_vel: np.ndarray | None = None

    @property
    def n_steps(self) -> int:
        return self.ff.shape[0] - 2


@dataclass(frozen=True, slots=True, eq=False)
class HoldLaw:
    """Stationary position hold of one axis: ``u = -k @ (p - p_hold, v, angle, rate) - k_d d``."""

    k: np.ndarray      # (4,)
    k_d: float
    b: float


def hold_law(disc: CoupledDiscretisation, b: float, q: tuple[float, float, float, float], r: float) -> HoldLaw:
    """Stationary LQR of the 4-state ``(p, v, angle, rate)`` at coupling ``b`` with the disturbance
    feed-forward (:func:`~.lqt.stationary_disturbance_law`). ``q``, ``r`` are densities (per s)."""
    from companion.controller.lqt import stationary_disturbance_law  # noqa: PLC0415 (cycle-free)
    dt = disc.dt_s
    ad = disc.ad(b)
    bd = disc.bd(b)
    k, k_d, _ = stationary_disturbance_law(ad[:4, :4], bd[:4].reshape(4, 1), ad[:4, 4:5],
                                           np.diag(q) * dt, np.array([[r * dt]]))
    return HoldLaw(k[0].copy(), float(k_d[0, 0]), float(b))


def hold_rows(law: HoldLaw, p_hold: float, g: float, angle_hold: float = 0.0) -> tuple[np.ndarray, float]:
    """(gains (5,), ff) of the hold law at ``p_hold`` (level hold: angle reference 0)."""
    gains = np.array([law.k[0], law.k[1], law.k[2], law.k[3], law.k_d])
    ff = float(law.k[0] * p_hold + law.k[2] * angle_hold)
    return gains, ff


@dataclass(frozen=True, slots=True)
class LawWeights:
    """Weights of :func:`axis_laws` (densities per s; terminal weights plain).

    Attributes
    ----------
    q : (4,) tuple
        Running (pos, vel, angle before the correction deadline, rate).
    q_att_matched : float
        Angle weight from the correction deadline on.
    r : float
        Rate-command density.
    s : (4,) tuple
        Terminal (pos, vel, angle, rate). Position and velocity are weighed ``deadline_steps``
        before the attitude match (after it the running weights on them are dropped) and, times
        ``s_tf_fraction``, at ``tf``; attitude and rate at ``tf``.
    s_tf_fraction : float
    deadline_steps : int
        The lateral correction deadline, loop periods before the match: from there on the
        attitude has the matched weight, so the last corrections do not cost attitude at touchdown.
    lead_steps : float
        Link latency + rate-loop dead time in loop periods: the planned rate command is sent this
        much earlier, ``ff_k = u_ref(k + lead) + K_k x_ref,k``.
    """

    q: tuple[float, float, float, float]
    q_att_matched: float
    r: float
    s: tuple[float, float, float, float]
    s_tf_fraction: float = 0.0
    deadline_steps: int = 0
    lead_steps: float = 0.0


def correction_tilt(ad: np.ndarray, bd: np.ndarray, gains: np.ndarray, *,
                    block: int = 5) -> tuple[np.ndarray, np.ndarray]:
    """Tilt the law spends on a position or velocity deviation: the largest ``|angle - plan|`` over
    the rest of the horizon after a unit deviation of ``p`` (or ``v``) at step ``k``, on the
    linearised closed loop ``dx_{k+1} = (A_k - B_k K_k) dx_k`` (no disturbance deviation).

    The law is linear, so a deviation ``(e_p, e_v)`` at step ``k`` makes the attitude leave its plan
    by at most ``tilt_p[k] |e_p| + tilt_v[k] |e_v|``. Late in the landing a small deviation costs a
    large tilt (the terminal weights demand it gone by the correction deadline): what
    :func:`correction_scale` bounds.

    Exact for deviations starting every ``block`` steps (each propagated block by block through
    the products of the block's transition matrices: O(N^2 / block) work, ~30 ms for 1000 steps),
    linearly interpolated in between.

    Parameters
    ----------
    ad : (nb, N, 5, 5) ndarray
    bd : (nb, N, 5) ndarray
    gains : (nb, N, 5) ndarray
        The law ``u = ff - gains @ x`` per step.
    block : int
        Start spacing, steps (>= 1).

    Returns
    -------
    tilt_p, tilt_v : (nb, N) ndarray
        rad per m, rad per m/s.
    """
    nb, n = gains.shape[:2]
    m = ad[:, :, :4, :4] - bd[:, :, :4, None] * gains[:, :, None, :4]
    nblk = -(-n // block)
    pad = nblk * block - n
    if pad:
        m = np.concatenate([m, np.broadcast_to(np.eye(4), (nb, pad, 4, 4))], axis=1)
    mb = m.reshape(nb, nblk, block, 4, 4)
    # products within each block: prod[:, b, i] = M_{bB+i} ... M_{bB} (the block's first i + 1 steps)
    prod = np.empty_like(mb)
    prod[:, :, 0] = mb[:, :, 0]
    for i in range(1, block):
        prod[:, :, i] = mb[:, :, i] @ prod[:, :, i - 1]
    ang_rows = np.swapaxes(prod[:, :, :, 2, :], 2, 3)    # (nb, nblk, 4, block): angle after i + 1 steps
    step = np.swapaxes(prod[:, :, -1], 2, 3)             # the whole block, for row-vector states
    s = np.zeros((nb, 2 * nblk, 4))                      # unit p, unit v deviations at each block start
    peak = np.zeros((nb, 2 * nblk))
    for b in range(nblk):
        s[:, 2 * b, 0] = 1.0
        s[:, 2 * b + 1, 1] = 1.0
        act = s[:, :2 * b + 2]
        np.maximum(peak[:, :2 * b + 2], np.abs(act @ ang_rows[:, b]).max(axis=2), out=peak[:, :2 * b + 2])
        np.matmul(act, step[:, b], out=act)
    k = np.arange(n, dtype=float)
    kb = np.arange(nblk, dtype=float) * block
    tilt_p = np.stack([np.interp(k, kb, peak[i, 0::2]) for i in range(nb)])
    tilt_v = np.stack([np.interp(k, kb, peak[i, 1::2]) for i in range(nb)])
    return tilt_p, tilt_v


def correction_scale(tilt_p: float, tilt_v: float, e_p: float, e_v: float, budget_rad: float) -> float:
    """Fraction of the position/velocity deviation ``(e_p, e_v)`` the law may act on so that the
    attitude it commands for the correction stays within ``budget_rad`` of the plan
    (:func:`correction_tilt`): 1 while ``tilt_p |e_p| + tilt_v |e_v| <= budget``, else
    ``budget / that``. The deviation beyond it is left where it is: the landing point and
    along-slope speed give way, the attitude at touchdown and the tracking margin do not."""
    need = tilt_p * abs(e_p) + tilt_v * abs(e_v)
    return 1.0 if need <= budget_rad else budget_rad / need


def axis_laws(plans: list, discs: list, g_arr: np.ndarray, w: LawWeights, pre: list, post: list,
              post_angle: list) -> list:
    """Finite-horizon LQT about each plan (5 states, :func:`~.lqt.sweep_ltv_batch` on the
    linearisation along the plan; the axes are swept together).

    Parameters
    ----------
    plans : list of AxisPlan
    discs : list of CoupledDiscretisation
    g_arr : (N,) ndarray
    w : LawWeights
    pre, post : list of (gains (5,), ff)
        Rows 0 and N + 1 per axis.
    post_angle : list of float
        Angle reference of the post row (diagnostics).

    Returns
    -------
    list of AxisLaw
    """
    from companion.controller.lqt import sweep_ltv_batch  # noqa: PLC0415
    nb = len(plans)
    n = plans[0].u.shape[0]
    dt = discs[0].dt_s
    ad = np.empty((nb, n, 5, 5))
    bd = np.empty((nb, n, 5))
    cs = np.zeros((nb, n, 5))
    for i, (plan, disc) in enumerate(zip(plans, discs)):
        b = plan.b
        ad[i] = disc.ad0[None] + b[:, None, None] * disc.ad1[None]
        bd[i] = disc.bd0[None] + b[:, None] * disc.bd1[None]
        cs[i, :, :4] = disc.ad0[None, :4, 4] * plan.off[:, None]   # the affine term enters like d
    qd = np.zeros((nb, n, 5, 5))
    km = [max(p.k_match - int(w.deadline_steps), 1) for p in plans]
    for i in range(nb):
        qd[i, :, 0, 0] = w.q[0] * dt
        qd[i, :, 1, 1] = w.q[1] * dt
        qd[i, :, 2, 2] = w.q[2] * dt
        qd[i, :, 3, 3] = w.q[3] * dt
        qd[i, km[i]:, 2, 2] = w.q_att_matched * dt
        qd[i, km[i]:, 0, 0] = 0.0
        qd[i, km[i]:, 1, 1] = 0.0
        qd[i, km[i], 0, 0] += w.s[0]
        qd[i, km[i], 1, 1] += w.s[1]
    sd = np.diag([w.s[0] * w.s_tf_fraction, w.s[1] * w.s_tf_fraction, w.s[2], w.s[3], 0.0])
    gains, ff = sweep_ltv_batch(ad, bd, qd, np.full(nb, w.r * dt), np.repeat(sd[None], nb, axis=0),
                                np.stack([p.x for p in plans]), np.stack([p.u for p in plans]), cs)
    tilt_p, tilt_v = correction_tilt(ad, bd, gains)
    out = []
    k = np.arange(n, dtype=float)
    z1 = np.zeros(1)
    for i, plan in enumerate(plans):
        f = ff[i].copy()
        if w.lead_steps > 0.0:
            f += np.interp(k + w.lead_steps, k, plan.u) - plan.u
        x = plan.x
        b = plan.b
        out.append(AxisLaw(np.concatenate([pre[i][0][None], gains[i], post[i][0][None]], axis=0),
                           np.concatenate([[pre[i][1]], f, [post[i][1]]]),
                           np.concatenate([x[:1, 2], x[:-1, 2], [post_angle[i]]]),
                           np.concatenate([x[:1, 0], x[:-1, 0], x[-1:, 0]]),
                           np.concatenate([x[:1, 1], x[:-1, 1], x[-1:, 1]]),
                           np.concatenate([[g_arr[0]], g_arr, [g_arr[-1]]]),
                           np.concatenate([[b[0]], b, [b[-1]]]), plan,
                           np.concatenate([z1, tilt_p[i], z1]), np.concatenate([z1, tilt_v[i], z1])))
    return out


# --------------------------------------------------------------------------- two-axis planner
@dataclass(frozen=True, slots=True, eq=False)
class LateralPlanResult:
    """Both axes' nominal trajectories and what the feasibility search found.

    Attributes
    ----------
    plans : dict[str, AxisPlan]
        Keyed by :data:`AXES`.
    maneuver_s : float
        Length of the manoeuvre before the match that was accepted, s.
    feasible : bool
        The rotor limits held (else the longest manoeuvre was taken anyway).
    peak_accel_rad_s2 : float
    peak_thrust_norm : float
        At the measured hover thrust.
    k_match : int
    excursion_m : float
        Largest planned distance from the touchdown point along either axis, m.
    excursion_weight : float
        The weight that was used.
    """

    plans: dict
    maneuver_s: float
    feasible: bool
    peak_accel_rad_s2: float
    peak_thrust_norm: float
    k_match: int
    excursion_m: float = 0.0
    excursion_weight: float = 0.0


def planned_thrust(plans: dict, g_arr: np.ndarray, hover_eff: float, g: float) -> np.ndarray:
    """Collective thrust_norm the plan needs, ``hover (G/g) / (cos roll cos pitch)`` (N,)."""
    pitch = plans["forward"].x[:-1, 2]
    roll = plans["right"].x[:-1, 2]
    return hover_eff * (g_arr / g) / (np.cos(roll) * np.cos(pitch))


def plan_lateral(geo: LateralGeometry, discs: dict, g_arr: np.ndarray, sink_m_s: float, x0: dict,
                 *, dt_s: float, match_window_s: float, maneuver_s: float, max_accel: float,
                 thrust_limit: float, hover_eff: float, g: float, iterations: int,
                 excursion_weight: float = 0.0, max_excursion_m: float = math.inf,
                 jerk_weight_s2: float = 0.0) -> LateralPlanResult:
    """Plan both axes and search the manoeuvre length / excursion weight that keeps the limits.

    Candidates, in order: excursion weight ``w, 4 w, 16 w`` (until the swoop stays within
    ``max_excursion_m`` of the touchdown point), and for each the manoeuvre length ``maneuver_s``,
    x1.25, ... up to the whole horizon (until the peak angular acceleration and the collective
    thrust are within their limits). The first candidate meeting all three is taken; if none does,
    the one with the smallest normalised violation (``feasible`` False).

    Parameters
    ----------
    geo : LateralGeometry
    discs : dict[str, CoupledDiscretisation]
    g_arr : (N,) ndarray
        ``g + z''`` of the altitude profile.
    sink_m_s : float
        Descent rate of the altitude profile at ``tf``.
    x0 : dict[str, (5,) array_like]
        Initial ``(p, v, angle, rate, d)`` per axis.
    thrust_limit : float
        ``thrust_max_norm - reserve``.
    hover_eff : float
        Hover thrust_norm including the height RC's correction.
    excursion_weight, max_excursion_m : float
        See :func:`plan_axis`; the excursion is measured from the touchdown point per axis.
    """
    n = g_arr.shape[0]
    km = n - max(1, int(round(match_window_s / dt_s)))
    km = max(km, 2)
    (pf, pr), (vf, vr) = geo.targets(sink_m_s)
    tgt = {"forward": (geo.target_angles_rad[0], pf, vf), "right": (geo.target_angles_rad[1], pr, vr)}
    starts = []
    length = maneuver_s
    while True:
        ks = km - int(round(length / dt_s))
        if ks <= 0:
            starts.append(0)
            break
        starts.append(ks)
        length *= 1.25
    weights = [excursion_weight * f for f in (1.0, 4.0, 16.0)] if excursion_weight > 0 else [0.0]
    best, best_viol = None, math.inf
    for w in weights:
        exc_ok_any = False
        for ks in starts:
            plans = _plan_pair(discs, g_arr, x0, tgt, km, ks, iterations, w, jerk_weight_s2)
            acc = max(plans["forward"].peak_accel_rad_s2, plans["right"].peak_accel_rad_s2)
            thr = float(np.max(planned_thrust(plans, g_arr, hover_eff, g)))
            exc = max(float(np.max(np.abs(plans[ax].x[:, 0] - tgt[ax][1]))) for ax in AXES)
            viol = max(acc / max_accel, thr / thrust_limit, exc / max_excursion_m)
            res = LateralPlanResult(plans, (km - ks) * dt_s, viol <= 1.0, acc, thr, km, exc, w)
            if viol < best_viol:
                best, best_viol = res, viol
            if viol <= 1.0:
                return res
            exc_ok_any = exc_ok_any or exc <= max_excursion_m
            if exc > max_excursion_m and acc <= max_accel:
                break               # longer only swoops further: raise the excursion weight
        if exc_ok_any and w > 0 and best is not None and best.excursion_m <= max_excursion_m:
            break                   # the swoop fits; only the rotor limits fail: more weight won't help
    assert best is not None
    return best


def _plan_pair(discs: dict, g_arr: np.ndarray, x0: dict, tgt: dict, km: int, ks: int, iterations: int,
               w: float, jerk: float = 0.0) -> dict:
    """Both axes, each with the other's latest angle history (right, forward; right again if the
    pitch history is not negligible: the thrust direction couples them at second order)."""
    n = g_arr.shape[0]
    other = {"forward": np.full(n + 1, float(x0["right"][2])), "right": np.full(n + 1, float(x0["forward"][2]))}
    plans: dict = {}
    order = ["right", "forward"]
    for i, axis in enumerate(order):
        oth = "forward" if axis == "right" else "right"
        ang_s, p_t, v_t = tgt[axis]
        pl = plan_axis(axis, discs[axis], g_arr, other[axis], x0[axis], ang_s, p_t, v_t, km, ks,
                       iterations=iterations, excursion_weight=w, jerk_weight_s2=jerk)
        plans[axis] = pl
        other[oth] = pl.x[:, 2]
        if i == 1 and np.max(np.abs(pl.x[:, 2])) > 0.02:
            order.append("right")
    if len(order) == 3:
        ang_s, p_t, v_t = tgt["right"]
        plans["right"] = plan_axis("right", discs["right"], g_arr, other["right"], x0["right"], ang_s, p_t, v_t,
                                   km, ks, iterations=iterations, excursion_weight=w, jerk_weight_s2=jerk)
    return plans
