"""Sensor models: what PX4's estimator would publish, built from the plant's ground truth.

``SensorModel.frame(truth, range_true_m)`` turns one truth snapshot into a ``SensorFrame``:

* attitude: the true quaternion times a small random rotation (std ``att_std_rad`` per body axis);
* body rates: true rates + white noise (``gyro_std_rad_s``);
* accelerometer: the true specific force (non-gravitational force / mass, i.e. what an IMU at the
  CoM reads; ``(0, 0, -g)`` in a level hover), in body FRD, + white noise (``accel_std_m_s2``);
* local position / velocity of the CoM, NED, + white noise (``pos_std_m``, ``vel_std_m_s``), as
  an EKF's output would look at this scale (no bias, no drift);
* rangefinder: distance along body +z from its mount to the world surface (ray-plane intersection,
  done by the plant), + white noise (``range_std_m``); NaN outside ``[range_min_m, range_max_m]``.

Latency: ``DelayLine`` keeps recent truth snapshots so ``sense()`` can return the frame of
``latency_s`` ago (``SensorFrame.t_s`` is then that older time). Noise is drawn from the injected
generator in blocks.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from sitl.types import SensorFrame

# Truth snapshot layout (tuple of floats):
# (t, pN, pE, pD, vN, vE, vD, qw, qx, qy, qz, wx, wy, wz, sfN, sfE, sfD)  -- sf = specific force, NED
TRUTH_LEN = 17
_BLOCK = 128


@dataclass(frozen=True)
class SensorNoise:
    """White-noise standard deviations of the reported quantities."""

    att_std_rad: float = 0.002  # rad, attitude error per body axis
    gyro_std_rad_s: float = 0.005  # rad/s, body-rate noise per axis
    accel_std_m_s2: float = 0.05  # m/s^2, specific-force noise per axis
    pos_std_m: float = 0.01  # m, local-position noise per NED axis
    vel_std_m_s: float = 0.02  # m/s, local-velocity noise per NED axis
    range_std_m: float = 0.005  # m, rangefinder noise

    def __post_init__(self) -> None:
        for name, v in vars(self).items():
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name}: expected finite >= 0, got {v!r}")


class DelayLine:
    """Ring buffer of truth snapshots; ``get(t_now)`` returns the newest one at least ``latency_s`` old."""

    def __init__(self, latency_s: float) -> None:
        if not (math.isfinite(latency_s) and latency_s >= 0):
            raise ValueError(f"latency_s: expected finite >= 0, got {latency_s!r}")
        self.latency_s = float(latency_s)
        self._buf: deque[tuple[float, ...]] = deque()

    def clear(self) -> None:
        self._buf.clear()

    def push(self, snap: tuple[float, ...]) -> None:
        self._buf.append(snap)
        # drop what can never be returned again (keep the newest snapshot older than the delay)
        t_cut = snap[0] - self.latency_s
        buf = self._buf
        while len(buf) >= 2 and buf[1][0] <= t_cut:
            buf.popleft()

    def get(self, t_now: float) -> tuple[float, ...]:
        t_cut = t_now - self.latency_s + 1e-12
        best = self._buf[0]
        for snap in self._buf:
            if snap[0] <= t_cut:
                best = snap
            else:
                break
        return best


class SensorModel:
    """Applies ``SensorNoise`` (or none, ``noise=None``) to truth snapshots."""

    def __init__(self, noise: SensorNoise | None, rng: np.random.Generator,
                 range_min_m: float = 0.05, range_max_m: float = 8.0) -> None:
        if not (0.0 <= range_min_m < range_max_m):
            raise ValueError(f"range limits: expected 0 <= min < max, got {range_min_m}, {range_max_m}")
        self.noise = noise
        self.range_min_m = float(range_min_m)
        self.range_max_m = float(range_max_m)
        self._rng = rng
        self._buf: list[list[float]] = []
        self._i = 0

    def frame(self, truth: tuple[float, ...], range_true_m: float) -> SensorFrame:
        """Sensor frame for a truth snapshot (layout ``TRUTH_LEN``) and the true range (m, inf = no hit)."""
        t, q, w, a, p, v, rng_m = self.values(truth, range_true_m)
        return SensorFrame(t_s=t, q_wxyz=np.array(q), rates_frd_rad_s=np.array(w),
                           acc_frd_m_s2=np.array(a), pos_ned_m=np.array(p), vel_ned_m_s=np.array(v),
                           range_m=rng_m)

    def values(self, truth: tuple[float, ...], range_true_m: float,
               r: tuple[float, ...] | None = None) -> tuple:
        """What :meth:`frame` reports, as plain Python floats (no arrays; the SITL's hot path):
        ``(t_s, q_wxyz, rates_frd, acc_frd, pos_ned, vel_ned, range_m)`` with 3- / 4-tuples.

        ``r``: optionally ``sitl.dynamics.rotmat_from_quat`` of the truth's quaternion, if the caller
        has it already (its entries are the same expressions as computed here, so the same floats).
        """
        (t, pn, pe, pd, vn, ve, vd, qw, qx, qy, qz, wx, wy, wz, sn, se, sd) = truth
        # specific force NED -> FRD: R^T sf
        if r is None:
            xx, yy, zz = qx * qx, qy * qy, qz * qz
            xy, xz, yz = qx * qy, qx * qz, qy * qz
            qwx, qwy, qwz = qw * qx, qw * qy, qw * qz
            ax = (1.0 - 2.0 * (yy + zz)) * sn + 2.0 * (xy + qwz) * se + 2.0 * (xz - qwy) * sd
            ay = 2.0 * (xy - qwz) * sn + (1.0 - 2.0 * (xx + zz)) * se + 2.0 * (yz + qwx) * sd
            az = 2.0 * (xz + qwy) * sn + 2.0 * (yz - qwx) * se + (1.0 - 2.0 * (xx + yy)) * sd
        else:
            r11, r12, r13, r21, r22, r23, r31, r32, r33 = r
            ax = r11 * sn + r21 * se + r31 * sd
            ay = r12 * sn + r22 * se + r32 * sd
            az = r13 * sn + r23 * se + r33 * sd
        rng_m = range_true_m
        nz = self.noise
        if nz is not None:
            # next row of the block of normals (drawn _BLOCK rows at a time)
            i = self._i
            buf = self._buf
            if i >= len(buf):
                buf = self._buf = self._rng.standard_normal((_BLOCK, 16)).tolist()
                i = 0
            z = buf[i]
            self._i = i + 1
            # attitude: q * exp(delta / 2), delta ~ N(0, att_std^2) per body axis
            ha = 0.5 * nz.att_std_rad  # (0.5 * std) * z, as before
            hx, hy, hz = ha * z[0], ha * z[1], ha * z[2]
            qw, qx, qy, qz = (qw - qx * hx - qy * hy - qz * hz,
                              qx + qw * hx + qy * hz - qz * hy,
                              qy + qw * hy - qx * hz + qz * hx,
                              qz + qw * hz + qx * hy - qy * hx)
            inv = 1.0 / math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
            qw, qx, qy, qz = qw * inv, qx * inv, qy * inv, qz * inv
            g, a, p, v = nz.gyro_std_rad_s, nz.accel_std_m_s2, nz.pos_std_m, nz.vel_std_m_s
            wx, wy, wz = wx + g * z[3], wy + g * z[4], wz + g * z[5]
            ax, ay, az = ax + a * z[6], ay + a * z[7], az + a * z[8]
            pn, pe, pd = pn + p * z[9], pe + p * z[10], pd + p * z[11]
            vn, ve, vd = vn + v * z[12], ve + v * z[13], vd + v * z[14]
            if math.isfinite(rng_m):
                rng_m += nz.range_std_m * z[15]
        if not (self.range_min_m <= rng_m <= self.range_max_m):
            rng_m = math.nan
        if nz is None:  # values straight from the snapshot: make sure they are floats
            f = float
            return (f(t), (f(qw), f(qx), f(qy), f(qz)), (f(wx), f(wy), f(wz)), (f(ax), f(ay), f(az)),
                    (f(pn), f(pe), f(pd)), (f(vn), f(ve), f(vd)), f(rng_m))
        return (t, (qw, qx, qy, qz), (wx, wy, wz), (ax, ay, az), (pn, pe, pd), (vn, ve, vd), float(rng_m))
