"""Shared helpers for the controller tests: small plants simulated finer than the loop rate.

Not a test module (no ``test_`` prefix); imported by the ``test_ctrl_*`` modules, whose directory
pytest puts on ``sys.path``.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable

import numpy as np

from companion.controller.config import ControllerConfig, default_config, paper_vehicle
from companion.controller.models import LinearModel, hold_matrices
from companion.controller.reference import GearGeometry, Slope
from companion.types import RateThrustSetpoint, StateEstimate

DT = 1.0 / 250.0


def gear() -> GearGeometry:
    """Four feet at 0.2 m radius ('x'), 0.15 m below the CoM."""
    return GearGeometry.symmetric(0.2, 0.15)


def config(**kw) -> ControllerConfig:
    """The paper's height + attitude mode: :class:`QuadPlant` has no horizontal motion, so the
    lateral mode (``lateral_enabled``, on by default) is tested in ``test_ctrl_lateral*.py``."""
    kw.setdefault("lateral_enabled", False)
    return default_config(paper_vehicle(), **kw)


def slope_deg(roll_deg: float, pitch_deg: float = 0.0, yaw_rad: float = 0.0) -> Slope:
    return Slope(math.radians(roll_deg), math.radians(pitch_deg), yaw_rad)


class LinearPlant:
    """``x' = A x + B (u + delta(t))`` simulated exactly between sub-samples.

    ``u`` is held over each loop period (ZOH; optionally delayed by whole loop ticks), ``delta``
    is linearly interpolated between sub-samples (``sub`` per loop period).
    """

    def __init__(self, model: LinearModel, x0, dt: float = DT, sub: int = 20, delay_ticks: int = 0) -> None:
        self.model = model
        self.x = np.array(x0, dtype=float)
        self.h = dt / sub
        self.sub = sub
        self.t = 0.0
        self.hm = hold_matrices(model.a, model.b, model.b, self.h)
        self.queue: deque[np.ndarray] = deque([np.zeros(model.p)] * delay_ticks)

    def y(self) -> np.ndarray:
        return self.model.c @ self.x

    def advance(self, u, delta: Callable[[float], float]) -> np.ndarray:
        """Apply ``u`` (after the delay) for one loop period; returns the input the plant got."""
        self.queue.append(np.atleast_1d(np.asarray(u, dtype=float)))
        u_plant = self.queue.popleft()
        for _ in range(self.sub):
            d0 = np.atleast_1d(delta(self.t))
            d1 = np.atleast_1d(delta(self.t + self.h))
            self.x = self.hm.phi @ self.x + self.hm.g_prev @ d0 + self.hm.g_next @ d1 + self.hm.g_zoh @ u_plant
            self.t += self.h
        return u_plant


class FilterSim:
    """Continuous ``(f/(s+f))^d`` driven by a signal, simulated at a fine step with FOH input."""

    def __init__(self, f: float, d: int, h: float) -> None:
        # chain of d first-order lags
        a = np.zeros((d, d))
        for i in range(d):
            a[i, i] = -f
            if i > 0:
                a[i, i - 1] = f
        b = np.zeros((d, 1))
        b[0, 0] = f
        self.hm = hold_matrices(a, b, np.zeros((d, 1)), h)
        self.x = np.zeros(d)

    def warm(self, value: float) -> None:
        self.x[:] = value

    def step(self, w0: float, w1: float) -> float:
        self.x = self.hm.phi @ self.x + self.hm.g_prev[:, 0] * w0 + self.hm.g_next[:, 0] * w1
        return float(self.x[-1])


class QuadPlant:
    """Height + attitude of a quadrotor flown through a PX4-like rate loop (no horizontal motion).

    ``h'' = (T_max/m) thrust cos(roll) cos(pitch) - g + a_dist(t)``; body rates follow the commanded
    rates through a first-order lag ``tau``; ZYX Euler kinematics; setpoints reach the plant after
    ``latency_s``. Integrated with ``sub`` semi-implicit Euler steps per loop period.
    """

    def __init__(self, *, h0: float = 1.0, mass: float = 1.6, hover_true: float = 0.5, tau: float = 0.05,
                 latency_s: float = 0.010, dt: float = DT, sub: int = 8, yaw0: float = 0.0,
                 a_dist: Callable[[float], float] | None = None, g: float = 9.80665) -> None:
        self.h, self.vz = h0, 0.0
        self.att = [0.0, 0.0, yaw0]
        self.w = [0.0, 0.0, 0.0]
        self.k_thrust = g / hover_true
        self.tau, self.g, self.dt, self.sub = tau, g, dt, sub
        self.t = 0.0
        self.lat = latency_s
        self.queue: deque[tuple[float, RateThrustSetpoint]] = deque()
        self.cmd = RateThrustSetpoint(0.0, 0.0, 0.0, hover_true)
        self.a_dist = a_dist

    def estimate(self) -> StateEstimate:
        r, p, y = self.att
        return StateEstimate(self.t, self.h, self.vz, r, p, math.remainder(y, 2 * math.pi), tuple(self.w),
                             (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))

    def advance(self, sp: RateThrustSetpoint) -> None:
        self.queue.append((self.t + self.lat - 1e-9, sp))
        h = self.dt / self.sub
        for _ in range(self.sub):
            while self.queue and self.queue[0][0] <= self.t:
                self.cmd = self.queue.popleft()[1]
            c = self.cmd
            r, p, _ = self.att
            acc = self.k_thrust * c.thrust_norm * math.cos(r) * math.cos(p) - self.g
            if self.a_dist is not None:
                acc += self.a_dist(self.t)
            k = h / self.tau
            self.w = [self.w[0] + k * (c.roll_rate_rad_s - self.w[0]), self.w[1] + k * (c.pitch_rate_rad_s - self.w[1]),
                      self.w[2] + k * (c.yaw_rate_rad_s - self.w[2])]
            pq, qq, rr = self.w
            sr, cr, cp, tp = math.sin(r), math.cos(r), math.cos(p), math.tan(p)
            de = (pq + (qq * sr + rr * cr) * tp, qq * cr - rr * sr, (qq * sr + rr * cr) / cp)
            self.att = [self.att[i] + h * de[i] for i in range(3)]
            self.vz += h * acc
            self.h += h * self.vz
            self.t += h
