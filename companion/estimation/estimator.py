"""Telemetry samples -> :class:`~companion.types.StateEstimate`; pure, no I/O, no clock.

Height above the slope
----------------------
The slope is a plane with a known unit normal ``n`` (pointing up, out of the surface; NED
coordinates) and an unknown offset ``c`` (the plane is ``{x : n·x = c}``). Each valid
rangefinder sample measures along the body +z axis from its mount point ``p_r`` (FRD, relative to
the CoM): the hit point is ``h = p + R (p_r + r e_z)``, so ``c_meas = n·h``. ``c`` is constant for a
fixed surface in a true frame, but it is measured in the EKF's frame, and the EKF's vertical
position drifts: on PX4 SIH (full missions from the ground) it ran 0.09-0.12 m/s off the ground
truth through the last 1.3 s of the landing (``companion report --ulog``; tests/px4/README.md). A
first-order low-pass of ``c`` lags such a ramp by ``rate x tau`` (3.5 cm at 0.3 s) and the height
filter, fed the EKF's velocity, followed the drift by another ~5 cm: the estimate sat 7-10 cm below
the rangefinder at touchdown height and the thrust was cut in the air. So ``c`` is tracked with its
rate ``c_dot`` (a critically damped second-order tracker, natural frequency ``1 / plane_tau_s``: no
steady lag on a ramp); after a range gap of more than ``PLANE_RATE_GAP_S`` ``c`` is re-seeded and ``c_dot``
restarts from 0; ``c_dot`` is extrapolated at most ``PLANE_EXTRAPOLATE_S``. Between range samples the height comes from the
EKF position at its full rate:

    height = (c + c_dot (t - t_c) - n·p) / (n·e_down)     (vertical CoM-to-plane distance, metres)
    vz_up  = (c_dot - n·v) / (n·e_down)                   (d(height)/dt, positive up)

The EKF's position and velocity arrive noisy; the height and its rate are therefore the state of a
two-state Kalman filter ``(height, d height/dt)`` on PX4's clock, predicted with the IMU's
acceleration projected on the slope geometry (``ḧ = -(n·a_ned)/(n·e_down)``, ``a_ned = R f + g``)
and corrected with the height and rate computed from each LOCAL_POSITION_NED sample. Without IMU
samples it runs as a constant-velocity filter with a larger process noise.

Rejection rules (counted per reason in :attr:`Estimator.rejected`, never propagated): a sample with
a non-finite field, a sample whose PX4 timestamp is not newer than the last accepted one of its
kind (duplicate or late/out of order), a rangefinder sample out of its [min, max) range (max: no
return), a range whose plane offset jumps by more than :data:`RANGE_GATE_M` (fewer than
:data:`RANGE_GATE_RUN` in a row: an outlier; accepted but not fused, counted as ``range_outlier``).

Touchdown evidence kept alongside (read by the contact detector, :mod:`companion.touchdown`):
PX4's ``landed_state`` from EXTENDED_SYS_STATE (via :class:`~companion.types.VehicleStatus`), the
rangefinder's range rate over a window (:meth:`Estimator.range_rate`) and the IMU's vertical
acceleration (``acc_up``).
"""

from __future__ import annotations

import math
import operator
from collections import Counter, deque
from dataclasses import dataclass, field

from companion.types import (AttitudeSample, DistanceSample, ImuSample, LocalPositionSample,
                             StateEstimate, VehicleStatus)


#: a range gap longer than this (s, PX4's clock: 10 samples of the 50 Hz DISTANCE_SENSOR) resets the
#: plane rate: a drift rate measured before the gap is not extrapolated across it
PLANE_RATE_GAP_S = 0.2
#: the plane offset is extrapolated with its rate at most this far past the newest range sample (s;
#: 5 range periods): a lost rangefinder freezes the plane instead of ramping it away
PLANE_EXTRAPOLATE_S = 0.1
#: a range reading whose plane offset is further than this (m) from the tracked one is an outlier
#: (a blade of grass, dust: issue 18's rangefinder faults) and not fused, unless RANGE_GATE_RUN
#: readings in a row are: then the surface (or the EKF's frame) really moved. 16x the 5 mm laser
#: noise; between two 50 Hz samples the tracked offset moves by millimetres.
RANGE_GATE_M = 0.08
RANGE_GATE_RUN = 3


def slope_normal_ned(slope_roll_rad: float, slope_pitch_rad: float) -> tuple[float, float, float]:
    """Upward unit normal of a slope, NED.

    Definition (shared with the SITL): the normal equals ``-(body z axis)`` of a vehicle at attitude
    roll = slope_roll, pitch = slope_pitch, yaw = 0 (ZYX Euler). Body z in NED is the third column
    of R = Rz(ψ) Ry(θ) Rx(φ): (cφ sθ cψ + sφ sψ, cφ sθ sψ − sφ cψ, cφ cθ) with ψ = 0.
    """
    cr, sr = math.cos(slope_roll_rad), math.sin(slope_roll_rad)
    cp, sp = math.cos(slope_pitch_rad), math.sin(slope_pitch_rad)
    zb = (cr * sp, -sr, cr * cp)
    return (-zb[0], -zb[1], -zb[2])


def euler_to_dcm(roll: float, pitch: float, yaw: float) -> tuple[tuple[float, float, float], ...]:
    """Rotation matrix FRD -> NED for ZYX Euler angles, as a tuple of rows."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    return ((cp * cy, sr * sp * cy - cr * sy, cr * sp * cy + sr * sy),
            (cp * sy, sr * sp * sy + cr * cy, cr * sp * sy - sr * cy),
            (-sp, sr * cp, cr * cp))


def plane_track(c: float, c_rate: float, c_meas: float, dt: float, tau_s: float) -> tuple[float, float]:
    """One step of the plane-offset tracker: ``(c, c_rate)`` after a measurement ``c_meas`` that
    came ``dt`` seconds after the previous one. Critically damped second order, natural frequency
    ``w = 1 / tau_s``: ``c' = c_rate + 2 w r``, ``c_rate' = w^2 r`` with ``r = c_meas - c``
    (predicted to now), Euler steps; a constant-rate drift is followed without lag, a step settles
    within ~``5 tau_s``. Gains clipped at 1 for a long ``dt``."""
    w = 1.0 / tau_s
    c_pred = c + c_rate * dt
    r = c_meas - c_pred
    return c_pred + min(1.0, 2.0 * w * dt) * r, c_rate + min(1.0 / max(dt, 1e-9), w * w * dt) * r


@dataclass(frozen=True, slots=True)
class EstimatorConfig:
    slope_roll_rad: float = 0.0
    slope_pitch_rad: float = 0.0
    rangefinder_pos_frd_m: tuple[float, float, float] = (0.0, 0.0, 0.05)
    plane_tau_s: float = 0.3          # plane-offset tracker: 1 / natural frequency (s)
    landing_point_ned_m: tuple[float, float] | None = None   # None: set by the mission at takeover
    max_attitude_age_s: float = 0.05  # staleness limits on PX4's clock, relative to the newest sample
    max_position_age_s: float = 0.2
    max_range_age_s: float = 1.0
    kf_accel_std_m_s2: float = 0.5    # process noise: unmodelled vertical acceleration (with IMU)
    kf_accel_std_no_imu_m_s2: float = 3.0
    kf_height_std_m: float = 0.01     # measurement noise of the height from LOCAL_POSITION_NED
    kf_vel_std_m_s: float = 0.03      # ... and of its rate
    rangefinder_id: int = -1          # DISTANCE_SENSOR id fused for the height (the one at rangefinder_pos_frd_m,
                                      # facing down); -1: the first downward one that reports. With several
                                      # rangefinders (issue 18) the others serve the slope survey only.

    def __post_init__(self) -> None:
        from companion.errors import ConfigError
        for name in ("slope_roll_rad", "slope_pitch_rad"):
            v = getattr(self, name)
            if not math.isfinite(v) or abs(v) > math.radians(45):
                raise ConfigError(f"estimator.{name} = {v!r}: expected a finite angle within ±45°")
        for name in ("plane_tau_s", "max_attitude_age_s", "max_position_age_s", "max_range_age_s",
                     "kf_accel_std_m_s2", "kf_accel_std_no_imu_m_s2", "kf_height_std_m", "kf_vel_std_m_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"estimator.{name} = {v!r}: expected a finite value > 0")
        if len(self.rangefinder_pos_frd_m) != 3 or not all(math.isfinite(v) for v in self.rangefinder_pos_frd_m):
            raise ConfigError("estimator.rangefinder_pos_frd_m: expected 3 finite numbers")
        if not (-1 <= self.rangefinder_id <= 255):
            raise ConfigError(f"estimator.rangefinder_id = {self.rangefinder_id!r}: expected -1 (the first) or 0..255")


@dataclass(slots=True)
class Estimator:
    """Keeps the newest accepted sample of each kind and fuses them on demand."""

    cfg: EstimatorConfig
    att: AttitudeSample | None = None
    pos: LocalPositionSample | None = None
    rng: DistanceSample | None = None
    imu: ImuSample | None = None
    plane_c: float | None = None
    plane_c_rate: float = 0.0         # d(plane_c)/dt (m/s): the EKF's vertical drift against the ground
    plane_c_t: float = math.nan       # PX4 time of plane_c (the newest fused range sample)
    landing_point_ne: tuple[float, float] | None = None
    rejected: Counter = field(default_factory=Counter)
    accepted: Counter = field(default_factory=Counter)
    _n: tuple[float, float, float] = (0.0, 0.0, -1.0)
    # Kalman filter of (height, rate): state, covariance (p11, p12, p22), time on PX4's clock
    kf_h: float = math.nan
    kf_v: float = math.nan
    kf_p: tuple[float, float, float] = (1.0, 0.0, 1.0)
    kf_t: float | None = None
    acc_up: float | None = None
    landed_state: int = 0             # MAV_LANDED_STATE from the newest VehicleStatus (0: unknown)
    range_below_min_t: float = -math.inf  # newest reading under the sensor's minimum (PX4's clock)
    _rng_hist: deque = field(default_factory=lambda: deque(maxlen=64))   # (t_boot_s, distance_m)
    # (t_boot_s, measured vertical velocity, integral of acc_up up to then): the velocity impulse
    _vel_hist: deque = field(default_factory=lambda: deque(maxlen=32))
    _est_key: tuple = ()
    _est: StateEstimate | None = None
    #: the plane offset is not updated from the rangefinder while True (the slope survey flies over a
    #: surface whose normal is not known yet: the height stays relative to the prior plane)
    freeze_plane: bool = False
    range_id: int | None = None       # DISTANCE_SENSOR id being fused (cfg.rangefinder_id, or the first seen)
    _gate_run: int = 0                # range readings in a row outside RANGE_GATE_M

    def __post_init__(self) -> None:
        self.set_slope(self.cfg.slope_roll_rad, self.cfg.slope_pitch_rad)
        if self.cfg.landing_point_ned_m is not None:
            self.landing_point_ne = tuple(self.cfg.landing_point_ned_m)  # type: ignore[assignment]

    def set_slope(self, roll_rad: float, pitch_rad: float, offset_m: float | None = None) -> None:
        """Use the slope ``(roll, pitch)`` from now on. ``offset_m``: the plane's offset ``c`` (m,
        ``n . x`` on the plane, the EKF's frame; the slope survey's fit): the plane and the height
        filter restart from it at once (in flight: the estimate stays ready, and no single range
        sample, which may be an outlier, decides it); without, they wait for the next range sample."""
        self._n = slope_normal_ned(roll_rad, pitch_rad)
        self.plane_c = None
        self.plane_c_rate, self.plane_c_t = 0.0, math.nan
        if offset_m is not None and self.rng is not None and self.pos is not None:
            self.plane_c, self.plane_c_t = float(offset_m), self.rng.t_boot_s
            self.kf_h = self.kf_v = math.nan
            self.kf_t = None
            self._kf_position(self.pos)

    # ------------------------------------------------------------------ inputs
    def _reject(self, reason: str) -> bool:
        self.rejected[reason] += 1
        return False

    def update(self, s: object) -> bool:
        """Offer one sample; returns True if accepted."""
        if isinstance(s, AttitudeSample):
            if not math.isfinite(0.0 * s.t_boot_s + 0.0 * s.roll_rad + 0.0 * s.pitch_rad + 0.0 * s.yaw_rad
                                 + 0.0 * s.rollspeed_rad_s + 0.0 * s.pitchspeed_rad_s
                                 + 0.0 * s.yawspeed_rad_s):   # 0*x: 0 if finite, NaN if inf/NaN
                return self._reject("attitude_nonfinite")
            if self.att is not None and s.t_boot_s <= self.att.t_boot_s:
                return self._reject("attitude_not_newer")
            self.att = s
        elif isinstance(s, LocalPositionSample):
            p, v = s.pos_ned_m, s.vel_ned_m_s
            if not math.isfinite(0.0 * s.t_boot_s + 0.0 * p[0] + 0.0 * p[1] + 0.0 * p[2]
                                 + 0.0 * v[0] + 0.0 * v[1] + 0.0 * v[2]):
                return self._reject("position_nonfinite")
            if self.pos is not None and s.t_boot_s <= self.pos.t_boot_s:
                return self._reject("position_not_newer")
            self.pos = s
            self._kf_position(s)
        elif isinstance(s, DistanceSample):
            if s.orientation != 25:
                return False        # a tilted rangefinder: the slope survey's, not the height's
            sid = self.range_id
            if sid is None:
                sid = self.range_id = s.sensor_id if self.cfg.rangefinder_id < 0 else self.cfg.rangefinder_id
            if s.sensor_id != sid:
                return False        # another downward rangefinder (its mount is not rangefinder_pos_frd_m)
            if s.below_min and math.isfinite(s.t_boot_s) and math.isnan(s.distance_m):
                # the surface is closer than the sensor measures (on the ground, or about to be):
                # the sensor is alive, the plane keeps its last offset
                self.range_below_min_t = max(self.range_below_min_t, s.t_boot_s)
                self.accepted["range_below_min"] += 1
                return True
            if not (math.isfinite(s.t_boot_s) and math.isfinite(s.distance_m)):
                return self._reject("range_invalid")
            if not (s.min_m <= s.distance_m < s.max_m):    # max distance: PX4's "no return"
                return self._reject("range_out_of_limits")
            if self.rng is not None and s.t_boot_s <= self.rng.t_boot_s:
                return self._reject("range_not_newer")
            prev_t = self.rng.t_boot_s if self.rng is not None else None
            self.rng = s
            self._rng_hist.append((s.t_boot_s, s.distance_m))
            if not self.freeze_plane:
                self._fuse_range(s, prev_t)
        elif isinstance(s, ImuSample):
            a, g = s.acc_frd_m_s2, s.gyro_frd_rad_s
            if not math.isfinite(0.0 * s.t_boot_s + 0.0 * a[0] + 0.0 * a[1] + 0.0 * a[2]
                                 + 0.0 * g[0] + 0.0 * g[1] + 0.0 * g[2]):
                return self._reject("imu_nonfinite")
            if self.imu is not None and s.t_boot_s <= self.imu.t_boot_s:
                return self._reject("imu_not_newer")
            self.imu = s
            self._imu_accel(s)
        elif isinstance(s, VehicleStatus):
            self.landed_state = int(s.landed_state)
        else:
            return False
        self.accepted[type(s).__name__] += 1
        return True

    def _fuse_range(self, s: DistanceSample, prev_t: float | None) -> None:
        """Update the plane offset from a range sample, using attitude and position at that time."""
        if self.att is None or self.pos is None:
            return
        R = euler_to_dcm(self.att.roll_rad, self.att.pitch_rad, self.att.yaw_rad)
        px, py, pz = self.cfg.rangefinder_pos_frd_m
        pz += s.distance_m
        h = [self.pos.pos_ned_m[i] + R[i][0] * px + R[i][1] * py + R[i][2] * pz for i in range(3)]
        n = self._n
        c_meas = n[0] * h[0] + n[1] * h[1] + n[2] * h[2]
        if self.plane_c is None:
            self.plane_c, self.plane_c_rate, self.plane_c_t = c_meas, 0.0, s.t_boot_s
            self._kf_position(self.pos)   # start the height filter from the position we have
            return
        dt = 0.1 if prev_t is None else s.t_boot_s - prev_t
        if (dt <= PLANE_RATE_GAP_S and abs(c_meas - self.plane_at(s.t_boot_s)) > RANGE_GATE_M
                and self._gate_run < RANGE_GATE_RUN - 1):   # (after a gap the offset is taken as it comes)
            self._gate_run += 1
            self.rejected["range_outlier"] += 1
            return
        self._gate_run = 0
        if dt > PLANE_RATE_GAP_S:   # after a gap: the offset only, the rate restarts from 0
            self.plane_c += min(1.0, 2.0 * dt / self.cfg.plane_tau_s) * (c_meas - self.plane_c)
            self.plane_c_rate = 0.0
        else:
            self.plane_c, self.plane_c_rate = plane_track(self.plane_c, self.plane_c_rate, c_meas, dt,
                                                          self.cfg.plane_tau_s)
        self.plane_c_t = s.t_boot_s

    def plane_at(self, t_boot_s: float) -> float:
        """The plane offset at PX4 time ``t_boot_s``: ``c`` extrapolated with its rate, at most
        :data:`PLANE_EXTRAPOLATE_S` past the newest range sample (never back before it)."""
        assert self.plane_c is not None
        dt = t_boot_s - self.plane_c_t
        if not math.isfinite(dt):
            return self.plane_c
        return self.plane_c + self.plane_c_rate * min(max(dt, 0.0), PLANE_EXTRAPOLATE_S)

    # ------------------------------------------------------------ height filter
    def _imu_accel(self, s: ImuSample) -> None:
        if self.att is None:
            return
        R = euler_to_dcm(self.att.roll_rad, self.att.pitch_rad, self.att.yaw_rad)
        f = s.acc_frd_m_s2
        a = [R[i][0] * f[0] + R[i][1] * f[1] + R[i][2] * f[2] for i in range(3)]
        a[2] += 9.80665
        n = self._n
        self.acc_up = -(n[0] * a[0] + n[1] * a[1] + n[2] * a[2]) / n[2]

    def _kf_position(self, s: LocalPositionSample) -> None:
        if self.plane_c is None:
            return
        n = self._n
        p, v = s.pos_ned_m, s.vel_ned_m_s
        h_meas = (self.plane_at(s.t_boot_s) - (n[0] * p[0] + n[1] * p[1] + n[2] * p[2])) / n[2]
        v_meas = (self.plane_c_rate - (n[0] * v[0] + n[1] * v[1] + n[2] * v[2])) / n[2]
        self._track_impulse(s.t_boot_s, v_meas)
        cfg = self.cfg
        if self.kf_t is None or not math.isfinite(self.kf_h):
            self.kf_h, self.kf_v, self.kf_t = h_meas, v_meas, s.t_boot_s
            self.kf_p = (cfg.kf_height_std_m ** 2, 0.0, cfg.kf_vel_std_m_s ** 2)
            return
        dt = s.t_boot_s - self.kf_t
        if dt > 0:
            a = self.acc_up if self.acc_up is not None else 0.0
            qa = (cfg.kf_accel_std_m_s2 if self.acc_up is not None else cfg.kf_accel_std_no_imu_m_s2) ** 2
            h = self.kf_h + self.kf_v * dt + 0.5 * a * dt * dt
            vv = self.kf_v + a * dt
            p11, p12, p22 = self.kf_p
            p11, p12, p22 = (p11 + 2 * dt * p12 + dt * dt * p22 + qa * dt ** 4 / 4,
                             p12 + dt * p22 + qa * dt ** 3 / 2,
                             p22 + qa * dt * dt)
            self.kf_h, self.kf_v, self.kf_t = h, vv, s.t_boot_s
        else:
            p11, p12, p22 = self.kf_p
        # sequential scalar updates: height, then rate
        r = cfg.kf_height_std_m ** 2
        k1, k2 = p11 / (p11 + r), p12 / (p11 + r)
        e = h_meas - self.kf_h
        self.kf_h += k1 * e
        self.kf_v += k2 * e
        p11, p12, p22 = (1 - k1) * p11, (1 - k1) * p12, p22 - k2 * p12
        r = cfg.kf_vel_std_m_s ** 2
        k1, k2 = p12 / (p22 + r), p22 / (p22 + r)
        e = v_meas - self.kf_v
        self.kf_h += k1 * e
        self.kf_v += k2 * e
        p11, p12, p22 = p11 - k1 * p12, (1 - k2) * p12, (1 - k2) * p22
        self.kf_p = (p11, p12, p22)

    def _track_impulse(self, t_s: float, v_meas: float) -> None:
        """Keep the measured vertical velocity and the running integral of the IMU's vertical
        acceleration (held between samples) at each position sample."""
        hist = self._vel_hist
        a = self.acc_up if self.acc_up is not None else math.nan
        if not hist:
            hist.append((t_s, v_meas, 0.0))
            return
        t0, _v0, i0 = hist[-1]
        if t_s > t0:
            hist.append((t_s, v_meas, i0 + a * (t_s - t0)))

    # ----------------------------------------------------------------- outputs
    def velocity_impulse(self, window_s: float, lag: int = 0) -> float:
        """Vertical velocity change (m/s, up positive) over ``window_s`` the IMU did not see:
        measured ``v(t) - v(t - window)`` minus the integral of ``acc_up`` between; ``lag`` position
        samples back from the newest. Thrust, drag and gusts are forces the IMU feels, so in the air
        this is noise (~sqrt(2) x the velocity noise); a gear stopping the vehicle between the
        50 Hz IMU samples shows as the stopped sink speed. NaN without such a pair."""
        hist = self._vel_hist
        if len(hist) < 2 + lag:
            return math.nan
        t1, v1, i1 = hist[-1 - lag]
        for k in range(len(hist) - 2 - lag, -1, -1):
            t0, v0, i0 = hist[k]
            if t1 - t0 >= window_s - 1e-6:
                return (v1 - v0) - (i1 - i0)
        return math.nan

    def range_rate(self, window_s: float) -> float:
        """Range rate (m/s, positive = range growing) from the newest accepted rangefinder sample
        and the newest one at least ``window_s`` older; NaN without such a pair."""
        hist = self._rng_hist
        if len(hist) < 2:
            return math.nan
        t1, d1 = hist[-1]
        for t0, d0 in reversed(hist):
            if t1 - t0 >= window_s:
                return (d1 - d0) / (t1 - t0)
        return math.nan

    def ready(self) -> bool:
        return (self.att is not None and self.pos is not None and self.plane_c is not None
                and math.isfinite(self.kf_h))

    def freshness_fault(self) -> str | None:
        """Name of the first stale input (on PX4's clock, relative to the newest sample), or None."""
        if not self.ready():
            return "no_estimate_yet"
        assert self.att is not None and self.pos is not None and self.rng is not None
        newest = max(self.att.t_boot_s, self.pos.t_boot_s, self.rng.t_boot_s)
        if newest - self.att.t_boot_s > self.cfg.max_attitude_age_s:
            return "attitude_stale"
        if newest - self.pos.t_boot_s > self.cfg.max_position_age_s:
            return "position_stale"
        if newest - max(self.rng.t_boot_s, self.range_below_min_t) > self.cfg.max_range_age_s:
            return "range_stale"
        return None

    def estimate(self) -> StateEstimate | None:
        """The newest estimate (rebuilt only when an input changed: the loop asks every tick)."""
        key = (self.att, self.pos, self.rng, self.plane_c, self.kf_h, self.kf_v, self.landing_point_ne)
        old = self._est_key
        # the same objects: nothing changed (identity, not ==: a new sample compared field by field
        # costs more than the rebuild it would save)
        if old and all(map(operator.is_, key, old)):
            return self._est
        est = self._build_estimate()
        self._est_key, self._est = key, est
        return est

    def _build_estimate(self) -> StateEstimate | None:
        if not self.ready():
            return None
        a, p = self.att, self.pos
        assert a is not None and p is not None and self.plane_c is not None
        # height above the slope and its rate: the Kalman filter on LOCAL_POSITION_NED times (the
        # plane offset c from the rangefinder enters through h_meas = (c - n·p)/n_d)
        height = self.kf_h
        vz_up = self.kf_v
        lp = self.landing_point_ne or (0.0, 0.0)
        return StateEstimate(
            t_boot_s=max(a.t_boot_s, p.t_boot_s),
            height_m=height, vz_up_m_s=vz_up,
            roll_rad=a.roll_rad, pitch_rad=a.pitch_rad, yaw_rad=a.yaw_rad,
            rates_frd_rad_s=(a.rollspeed_rad_s, a.pitchspeed_rad_s, a.yawspeed_rad_s),
            pos_ned_m=(p.pos_ned_m[0] - lp[0], p.pos_ned_m[1] - lp[1], p.pos_ned_m[2]),
            vel_ned_m_s=p.vel_ned_m_s,
            valid=self.freshness_fault() is None,
        )
