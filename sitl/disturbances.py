"""External disturbances: the paper's white-noise forces/torques xi, steady wind and gusts.

All randomness comes from the injected ``np.random.Generator``. The random processes are sampled on a
fixed hold grid (``hold_s``, default 10 ms) and held in between (zero-order hold), so their statistics
do not depend on the physics step the plant is driven with:

* ``xi``: independent Gaussian samples each hold interval -- a world-frame force (std
  ``xi_force_std_n`` per axis) and a body-frame torque (std ``xi_torque_std_nm`` per axis), i.e.
  white noise band-limited to 1 / (2 hold_s) = 50 Hz, as the paper's xi_1..xi_4 (extended to 3 axes).
* gusts: a first-order Gauss-Markov (Dryden-like, low-pass) velocity per NED axis with stationary std
  ``gust_std_m_s`` and correlation time ``gust_tau_s``, sampled exactly:
  ``g <- a g + std sqrt(1 - a^2) N(0, 1)``, ``a = exp(-hold_s / gust_tau_s)``, started from its
  stationary distribution.
* the air velocity is ``wind_ned_m_s + gust``; the plant's linear drag acts on the velocity relative
  to it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

_BLOCK = 256  # hold intervals drawn per call to the generator


@dataclass(frozen=True)
class DisturbanceConfig:
    """Disturbance settings (SI)."""

    wind_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)  # m/s, steady wind (air velocity), NED
    gust_std_m_s: float = 0.0  # m/s, stationary std of the gust velocity per NED axis
    gust_tau_s: float = 1.0  # s, gust correlation time
    xi_force_std_n: float = 0.05  # N, std of the white-noise force per world axis
    xi_torque_std_nm: float = 0.005  # N m, std of the white-noise torque per body axis
    hold_s: float = 0.01  # s, sample-and-hold interval of the random processes

    def __post_init__(self) -> None:
        w = tuple(float(v) for v in self.wind_ned_m_s)
        if len(w) != 3 or not all(map(math.isfinite, w)):
            raise ValueError(f"wind_ned_m_s: expected 3 finite components, got {self.wind_ned_m_s!r}")
        object.__setattr__(self, "wind_ned_m_s", w)
        for name in ("gust_std_m_s", "xi_force_std_n", "xi_torque_std_nm"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name}: expected finite >= 0, got {v!r}")
        for name in ("gust_tau_s", "hold_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name}: expected finite > 0, got {v!r}")

    @property
    def random(self) -> bool:
        """True if any random process is active."""
        return self.gust_std_m_s > 0 or self.xi_force_std_n > 0 or self.xi_torque_std_nm > 0


class Disturbances:
    """Held disturbance samples; call ``advance()`` once per ``cfg.hold_s`` of simulated time.

    After ``advance()``, ``air_ned`` is the air velocity (m/s, NED), ``xi_force_ned`` the random force
    (N, NED) and ``xi_torque_frd`` the random torque (N m, body FRD), each a 3-tuple of floats.
    """

    def __init__(self, cfg: DisturbanceConfig, rng: np.random.Generator) -> None:
        self.cfg = cfg
        self._rng = rng
        self._a = math.exp(-cfg.hold_s / cfg.gust_tau_s)
        self._b = cfg.gust_std_m_s * math.sqrt(1.0 - self._a * self._a)
        self._buf: list[list[float]] = []
        self._i = 0
        if cfg.gust_std_m_s > 0:
            g = rng.standard_normal(3) * cfg.gust_std_m_s
            self._gust = [float(v) for v in g]
        else:
            self._gust = [0.0, 0.0, 0.0]
        self.air_ned: tuple[float, float, float] = tuple(cfg.wind_ned_m_s)  # type: ignore[assignment]
        self.xi_force_ned: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self.xi_torque_frd: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self.advance()

    def advance(self) -> None:
        """Draw the next hold interval's samples."""
        cfg = self.cfg
        if not cfg.random:
            return
        if self._i >= len(self._buf):
            self._buf = self._rng.standard_normal((_BLOCK, 9)).tolist()
            self._i = 0
        z = self._buf[self._i]
        self._i += 1
        sf, st = cfg.xi_force_std_n, cfg.xi_torque_std_nm
        self.xi_force_ned = (sf * z[0], sf * z[1], sf * z[2])
        self.xi_torque_frd = (st * z[3], st * z[4], st * z[5])
        if cfg.gust_std_m_s > 0:
            a, b, g = self._a, self._b, self._gust
            g[0] = a * g[0] + b * z[6]
            g[1] = a * g[1] + b * z[7]
            g[2] = a * g[2] + b * z[8]
            w = cfg.wind_ned_m_s
            self.air_ned = (w[0] + g[0], w[1] + g[1], w[2] + g[2])
