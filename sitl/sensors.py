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


MAV_SENSOR_ROTATION_PITCH_270 = 25  # MAV_SENSOR_ORIENTATION: facing down (body +z)
MAV_SENSOR_ROTATION_CUSTOM = 100  # MAV_SENSOR_ORIENTATION: given by DISTANCE_SENSOR.quaternion


@dataclass(frozen=True)
class RangefinderMount:
    """One extra downward rangefinder (issue 18): where it sits and where it looks.

    The vehicle's own rangefinder (``VehicleParams.rangefinder_pos_frd_m``, straight down) stays
    sensor id 0; these are added. Measure the mount with a ruler from the airframe's geometric
    centre; the direction from the bracket's tilt (a 15 deg outward tilt at azimuth a is
    ``(sin 15 cos a, sin 15 sin a, cos 15)``).
    """

    pos_frd_m: tuple[float, float, float]  # m, sensor position, body FRD, from the geometric centre
    dir_frd: tuple[float, float, float] = (0.0, 0.0, 1.0)  # -, unit look direction, body FRD
    sensor_id: int = 1  # DISTANCE_SENSOR.id (0 is the vehicle's own rangefinder)

    def __post_init__(self) -> None:
        p = tuple(float(v) for v in self.pos_frd_m)
        d = tuple(float(v) for v in self.dir_frd)
        if len(p) != 3 or len(d) != 3 or not all(map(math.isfinite, p + d)):
            raise ValueError(f"pos_frd_m / dir_frd: expected 3 finite components, got {p}, {d}")
        nrm = math.sqrt(d[0] ** 2 + d[1] ** 2 + d[2] ** 2)
        if not nrm > 0.0:
            raise ValueError(f"dir_frd: expected a non-zero vector, got {d}")
        if not (0 < int(self.sensor_id) <= 255):
            raise ValueError(f"sensor_id: expected 1..255 (0 is the vehicle's own), got {self.sensor_id!r}")
        object.__setattr__(self, "pos_frd_m", p)
        object.__setattr__(self, "dir_frd", (d[0] / nrm, d[1] / nrm, d[2] / nrm))

    @property
    def orientation(self) -> int:
        """MAV_SENSOR_ORIENTATION: PITCH_270 when straight down, else CUSTOM (see :attr:`quaternion_wxyz`)."""
        return MAV_SENSOR_ROTATION_PITCH_270 if self.dir_frd == (0.0, 0.0, 1.0) else MAV_SENSOR_ROTATION_CUSTOM

    @property
    def quaternion_wxyz(self) -> tuple[float, float, float, float]:
        """DISTANCE_SENSOR.quaternion: the rotation taking body +x (MAVLink's zero rotation) to the
        look direction (shortest arc), in the body frame."""
        dx, dy, dz = self.dir_frd
        # shortest arc from (1, 0, 0) to d: axis (1,0,0) x d = (0, -dz, dy), w = 1 + dx (normalised)
        w, x, y, z = 1.0 + dx, 0.0, -dz, dy
        n = math.sqrt(w * w + x * x + y * y + z * z)
        if n < 1e-12:  # d = -x: half turn about z
            return (0.0, 0.0, 0.0, 1.0)
        return (w / n, x / n, y / n, z / n)


@dataclass(frozen=True)
class RangeFaults:
    """Rangefinder faults (issue 18), per reading, independent; all off by default.

    A real laser rangefinder loses the return on dark or wet ground and at grazing incidence
    (dropouts), reports its maximum when nothing comes back (out of range), and now and then sees a
    blade of grass, a rotor's shadow or dust (outliers: short readings). Measure the rates on the
    ground with the sensor logging at a fixed height: the fraction of invalid / max / short readings.
    """

    dropout_prob: float = 0.0  # -, reading invalid (NaN: DISTANCE_SENSOR quality 0, max + 1 cm)
    out_of_range_prob: float = 0.0  # -, reading exactly the sensor's max distance
    outlier_prob: float = 0.0  # -, reading uniform between min distance and the true range

    def __post_init__(self) -> None:
        for name, v in vars(self).items():
            if not (math.isfinite(v) and 0.0 <= v <= 1.0):
                raise ValueError(f"{name}: expected a probability in [0, 1], got {v!r}")

    @property
    def any(self) -> bool:
        return self.dropout_prob > 0 or self.out_of_range_prob > 0 or self.outlier_prob > 0


def apply_range_faults(range_m: float, faults: RangeFaults, u: tuple[float, float],
                       range_min_m: float, range_max_m: float) -> float:
    """One reading after faults, from two uniforms ``u`` in [0, 1): ``u[0]`` picks the fault
    (dropout, then out of range, then outlier, by cumulative probability), ``u[1]`` the outlier's value."""
    p = u[0]
    if p < faults.dropout_prob:
        return math.nan
    p -= faults.dropout_prob
    if p < faults.out_of_range_prob:
        return range_max_m
    p -= faults.out_of_range_prob
    if p < faults.outlier_prob:
        hi = range_m if math.isfinite(range_m) else range_max_m
        return range_min_m + u[1] * max(0.0, hi - range_min_m)
    return range_m
