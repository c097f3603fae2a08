"""A small quadrotor plant *with* horizontal motion over a planar slope, for the lateral-mode tests.

Not a test module; imported by ``test_ctrl_lateral.py``. Rigid-body translation with the thrust
along body -z, ZYX Euler attitude driven by the body rates through a first-order rate loop (after
the link latency), linear drag, an optional constant wind acceleration; the slope is the SITL's
plane (``sitl.world``): upward normal ``(-cos(r) sin(p), sin(r), -cos(r) cos(p))`` for slope roll ``r``,
pitch ``p``, through the landing point at the origin. Touchdown = first foot on the plane.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from companion.types import RateThrustSetpoint, StateEstimate

G = 9.80665


def rot_zyx(roll: float, pitch: float, yaw: float) -> np.ndarray:
    cr, sr, cp, sp, cy, sy = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch), math.cos(yaw), \
        math.sin(yaw)
    return np.array([[cp * cy, sr * sp * cy - cr * sy, cr * sp * cy + sr * sy],
                     [cp * sy, sr * sp * sy + cr * cy, cr * sp * sy - sr * cy],
                     [-sp, sr * cp, cr * cp]])


class SlopePlant:
    """Translational + attitude plant over a slope; ``advance(setpoint)`` covers one loop period."""

    def __init__(self, *, slope_roll_deg: float, slope_pitch_deg: float = 0.0, h0: float = 1.0,
                 hover_true: float = 0.5, tau: float = 0.05, latency_s: float = 0.010, dt: float = 0.004,
                 sub: int = 4, drag_1_s: float = 0.0, wind_acc_ne: tuple[float, float] = (0.0, 0.0),
                 feet=((0.2, 0.0, 0.15), (0.0, 0.2, 0.15), (-0.2, 0.0, 0.15), (0.0, -0.2, 0.15))) -> None:
        self.sr, self.sp = math.radians(slope_roll_deg), math.radians(slope_pitch_deg)
        cr, sr, cp, sp = math.cos(self.sr), math.sin(self.sr), math.cos(self.sp), math.sin(self.sp)
        self.n = np.array([-cr * sp, sr, -cr * cp])          # upward normal, NED
        self.grad = (-math.tan(self.sp), math.tan(self.sr) / cp)
        self.k_thrust = G / hover_true
        self.tau, self.dt, self.sub, self.lat = tau, dt, sub, latency_s
        self.drag, self.wind = drag_1_s, np.array([wind_acc_ne[0], wind_acc_ne[1], 0.0])
        self.feet = np.array(feet, dtype=float)
        self.t = 0.0
        self.pos = np.array([0.0, 0.0, self.plane_down(0.0, 0.0) - h0])
        self.vel = np.zeros(3)
        self.att = [0.0, 0.0, 0.0]
        self.w = [0.0, 0.0, 0.0]
        self.queue: deque[tuple[float, RateThrustSetpoint]] = deque()
        self.cmd = RateThrustSetpoint(0.0, 0.0, 0.0, hover_true)
        self.touchdown: dict | None = None

    def plane_down(self, north: float, east: float) -> float:
        return self.grad[0] * north + self.grad[1] * east

    def height(self) -> float:
        return self.plane_down(self.pos[0], self.pos[1]) - self.pos[2]

    def estimate(self) -> StateEstimate:
        n = self.n
        vz_up = -(n @ self.vel) / n[2]
        return StateEstimate(self.t, self.height(), float(vz_up), self.att[0], self.att[1], self.att[2],
                             tuple(self.w), tuple(float(v) for v in self.pos), tuple(float(v) for v in self.vel))

    def _foot_clearance(self) -> float:
        r = rot_zyx(*self.att)
        heights = []
        for f in self.feet:
            p = self.pos + r @ f
            heights.append(-(self.n[2]) * (self.plane_down(p[0], p[1]) - p[2]))
        return min(heights)

    def _record(self) -> None:
        n = self.n
        r = rot_zyx(*self.att)
        zb = r[:, 2]
        att_err = math.acos(max(-1.0, min(1.0, float(-zb @ n))))
        vt = self.vel - (self.vel @ n) * n
        hn = -(n[2]) * (self.plane_down(self.pos[0], self.pos[1]) - self.pos[2])
        q = self.pos - hn * n
        self.touchdown = dict(time_s=self.t, attitude_error_rad=att_err,
                              tangential_speed_mps=float(np.linalg.norm(vt)), normal_speed_mps=float(-(self.vel @ n)),
                              landing_point_error_m=float(math.hypot(q[0], q[1])))

    def advance(self, sp: RateThrustSetpoint) -> None:
        self.queue.append((self.t + self.lat - 1e-9, sp))
        h = self.dt / self.sub
        for _ in range(self.sub):
            while self.queue and self.queue[0][0] <= self.t:
                self.cmd = self.queue.popleft()[1]
            c = self.cmd
            r = rot_zyx(*self.att)
            acc = -self.k_thrust * c.thrust_norm * r[:, 2] + np.array([0.0, 0.0, G]) - self.drag * self.vel + self.wind
            k = h / self.tau
            self.w = [self.w[0] + k * (c.roll_rate_rad_s - self.w[0]), self.w[1] + k * (c.pitch_rate_rad_s - self.w[1]),
                      self.w[2] + k * (c.yaw_rate_rad_s - self.w[2])]
            pq, qq, rr = self.w
            ro, pi = self.att[0], self.att[1]
            sr, cr, cp, tp = math.sin(ro), math.cos(ro), math.cos(pi), math.tan(pi)
            de = (pq + (qq * sr + rr * cr) * tp, qq * cr - rr * sr, (qq * sr + rr * cr) / cp)
            self.att = [self.att[i] + h * de[i] for i in range(3)]
            self.vel = self.vel + h * acc
            self.pos = self.pos + h * self.vel
            self.t += h
            if self.touchdown is None and self._foot_clearance() <= 0.0:
                self._record()
