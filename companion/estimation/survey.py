"""The slope survey (issue 18): a short pattern above the landing point, its rangefinder rays, the verdict.

With ``slope.source = "auto"`` the mission flies, between the settle hover and the landing plan, a
rosette above the landing point (the core moves the origin of its position hold along
:func:`pattern_offset_ne`: the lateral hold follows it), collects every rangefinder reading with the
attitude and PX4's position at its time (:class:`SurveyCollector`), fits the plane under the landing
point (:func:`companion.estimation.plane_fit.fit_plane`) and lands on the estimate; or refuses
(:func:`survey_verdict`) when the surface is not planar under the footprint, steeper than
``max_slope_deg``, the fit too uncertain, or the estimate further than ``prior_bound_deg`` from the
slope the user gave (``slope.roll_deg`` / ``pitch_deg``, the prior).

Pattern: ``r(t) = R sin^2(pi t / T)``, ``theta(t) = 2 pi k t / T`` (``R = radius_m``, ``k = turns``,
``T = 2 pi k R / speed_m_s``): it starts and ends at the landing point at rest (r and r' are 0 at
both ends) and spends most of its time near ``R``, where the rays are worth most to the gradient.

Position at a range sample: LOCAL_POSITION_NED is noisy sample to sample (the SITL: 1 cm white per
axis; an EKF output is smoother but the fit must not assume it), so each coordinate is a local
quadratic least-squares fit of the position samples within ``position_window_s`` of the range
sample's PX4 time (evaluated there): the vehicle's path is smooth over that window, the noise
averages down by ~sqrt(window samples / 2.25). The attitude is the nearest ATTITUDE sample (250 Hz).

No I/O, no clock: the mission feeds samples and decides when to fit.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

import numpy as np

from companion.errors import ConfigError
from companion.estimation.estimator import slope_normal_ned
from companion.estimation.plane_fit import (PlaneFit, PlaneFitConfig, RangeRays, fit_plane,
                                            normal_angle_error_rad, sensor_direction_frd)
from companion.types import AttitudeSample, DistanceSample, LocalPositionSample

#: MAV_SENSOR_ORIENTATION values a survey ray can come from: PITCH_270 (down), CUSTOM (quaternion)
_RAY_ORIENTATIONS = (25, 100)


@dataclass(frozen=True)
class SurveyConfig:
    """``[survey]``: the slope survey flown with ``slope.source = "auto"`` (issue 18).

    The defaults fit the paper vehicle (gear radius 0.2 m) hovering 1 m above the landing point
    with a laser rangefinder (5 mm noise, 1 cm DISTANCE_SENSOR resolution) at 50 Hz; the figures
    they give are in the README ("Finding the slope").
    """

    radius_m: float = 0.6              # m, largest distance of the pattern from the landing point (pattern size 2 R);
                                       #    keep it inside the surface you trust: the fit covers ~R + range x tilt
    turns: float = 1.0                 # -, laps of the rosette (more: more samples, longer survey)
    speed_m_s: float = 0.5             # m/s, tangential speed at radius R; duration = 2 pi turns R / speed (7.5 s)
    settle_s: float = 1.5              # s, hover at the landing point after the slope is set (the controller is
                                       #    redesigned for it, continuing from the prior design's filters; the
                                       #    vehicle comes to rest from the pattern); then the plan (mission.plan_lead_s)
    max_slope_deg: float = 30.0        # deg, steeper estimates are refused (the feet's friction angle: atan(mu))
    max_normal_std_rad: float = 0.005  # rad, 1-sigma uncertainty of the fitted normal above which it is refused
                                       #    (the touchdown attitude error adds it; success wants < 50 mrad, the precision
                                       #    target 3 mrad needs several rangefinders: one gives ~4 mrad, README)
    max_residual_rms_m: float = 0.02   # m, planarity: RMS of the inliers' vertical residuals (roughness, small relief)
    inlier_tol_m: float = 0.03         # m, a ray within this of the plane (vertically) is an inlier (~5 x the noise)
    min_inlier_fraction: float = 0.9   # -, fewer inliers (overall or under the footprint): not one plane
    footprint_radius_m: float = 0.35   # m, horizontal radius around the landing point the feet land in (gear radius
                                       #    + margin): every part of it must be on the plane
    prior_bound_deg: float = 5.0       # deg, the estimate's normal must lie within this of the slope given as
                                       #    slope.roll_deg / pitch_deg (the prior: a phone inclinometer, a map)
    position_window_s: float = 0.2     # s, half-width of the local quadratic fit of LOCAL_POSITION_NED at each ray
                                       #    (one rangefinder; with several, the rays of one instant share the
                                       #    nearest position sample and its error is fitted out, position_std_m)
    position_std_m: float = 0.01       # m, LOCAL_POSITION_NED's sample-to-sample noise (down; `companion identify`
                                       #    measures it: estimator.kf_height_std_m); 0: plain least squares
    min_points: int = 60               # -, fewest valid rangefinder readings to fit at all
    rangefinders: tuple[tuple[float, float, float, float], ...] = ()
    # ^ (DISTANCE_SENSOR id, x, y, z in m, body FRD from the CoM) of each rangefinder besides the one
    #   the height estimate uses (estimator.rangefinder_pos_frd_m); a tape measure on the airframe. The
    #   look direction comes from each message (orientation PITCH_270 or CUSTOM + quaternion). Ids not
    #   listed here are not used.

    def __post_init__(self) -> None:
        for name, lo, hi in (("radius_m", 0.0, 5.0), ("turns", 0.25, 10.0), ("speed_m_s", 0.05, 3.0),
                             ("settle_s", 0.0, 30.0), ("max_slope_deg", 0.0, 45.0),
                             ("max_normal_std_rad", 1e-5, 0.5), ("max_residual_rms_m", 1e-4, 1.0),
                             ("inlier_tol_m", 1e-3, 1.0), ("min_inlier_fraction", 0.05, 1.0),
                             ("footprint_radius_m", 0.01, 5.0), ("prior_bound_deg", 0.0, 90.0),
                             ("position_window_s", 0.0, 2.0), ("position_std_m", 0.0, 1.0)):
            v = getattr(self, name)
            if not (math.isfinite(v) and lo <= v <= hi):
                raise ConfigError(f"survey.{name} = {v!r}: allowed range [{lo}, {hi}]")
        if not (3 <= int(self.min_points) <= 100000):
            raise ConfigError(f"survey.min_points = {self.min_points!r}: allowed range [3, 100000]")
        ids = []
        for i, row in enumerate(self.rangefinders):
            if len(row) != 4 or not all(math.isfinite(float(v)) for v in row):
                raise ConfigError(f"survey.rangefinders[{i}] = {row!r}: expected [id, x, y, z] (finite numbers)")
            if not (0 <= row[0] <= 255 and float(row[0]).is_integer()):
                raise ConfigError(f"survey.rangefinders[{i}]: id {row[0]!r}: expected an integer 0..255")
            ids.append(int(row[0]))
        if len(set(ids)) != len(ids):
            raise ConfigError(f"survey.rangefinders: ids must be unique, got {ids}")

    @property
    def duration_s(self) -> float:
        """Time the pattern takes, s (0 with ``radius_m = 0``: a hover over the landing point)."""
        return 2.0 * math.pi * self.turns * self.radius_m / self.speed_m_s


def pattern_offset_ne(t_s: float, cfg: SurveyConfig) -> tuple[float, float]:
    """Offset (north, east, m) of the hold point from the landing point ``t_s`` into the pattern;
    (0, 0) before it and after it ends."""
    T = cfg.duration_s
    if not (T > 0.0 and 0.0 < t_s < T):
        return (0.0, 0.0)
    u = t_s / T
    r = cfg.radius_m * math.sin(math.pi * u) ** 2
    th = 2.0 * math.pi * cfg.turns * u
    return (r * math.cos(th), r * math.sin(th))


def quat_from_euler(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    """ZYX Euler angles -> unit quaternion (w, x, y, z), body FRD -> NED."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)


def smooth_position(t: np.ndarray, p: np.ndarray, t_query: np.ndarray, half_window_s: float) -> np.ndarray:
    """Position (n, 3) at each ``t_query`` from samples ``(t, p)`` (sorted by t): a local quadratic
    least-squares fit of the samples within ``half_window_s`` (a linear one with fewer than 5, the
    nearest sample with fewer than 3 or a zero window); NaN rows where no sample is within reach."""
    out = np.full((len(t_query), 3), np.nan)
    if len(t) == 0:
        return out
    for k, tq in enumerate(t_query):
        lo = bisect.bisect_left(t, tq - half_window_s)
        hi = bisect.bisect_right(t, tq + half_window_s)
        n = hi - lo
        if n < 3:
            j = min(max(bisect.bisect_left(t, tq), 0), len(t) - 1)
            if j > 0 and abs(t[j - 1] - tq) < abs(t[j] - tq):
                j -= 1
            if abs(t[j] - tq) <= max(half_window_s, 0.05):
                out[k] = p[j]
            continue
        dt = t[lo:hi] - tq
        a = np.column_stack([np.ones(n), dt, dt * dt]) if n >= 5 else np.column_stack([np.ones(n), dt])
        coef, *_ = np.linalg.lstsq(a, p[lo:hi], rcond=None)
        out[k] = coef[0]
    return out


class SurveyCollector:
    """Keeps what the survey needs from the telemetry stream (attitude, position, every rangefinder).

    Parameters
    ----------
    mounts_frd_m : dict
        DISTANCE_SENSOR id -> mount (x, y, z) m, body FRD from the CoM. A reading of an id not in
        it is counted in :attr:`unknown_ids` and not used.
    """

    def __init__(self, mounts_frd_m: dict[int, tuple[float, float, float]]) -> None:
        self.mounts = dict(mounts_frd_m)
        self._att_t: list[float] = []
        self._att_q: list[tuple[float, float, float, float]] = []
        self._pos_t: list[float] = []
        self._pos: list[tuple[float, float, float]] = []
        self._rays: list[tuple[float, int, tuple[float, float, float], float]] = []
        self.unknown_ids: dict[int, int] = {}

    def add(self, s: object) -> None:
        """Offer one telemetry sample (others than attitude, position and range are ignored)."""
        if isinstance(s, AttitudeSample):
            if not self._att_t or s.t_boot_s > self._att_t[-1]:
                self._att_t.append(s.t_boot_s)
                self._att_q.append(quat_from_euler(s.roll_rad, s.pitch_rad, s.yaw_rad))
        elif isinstance(s, LocalPositionSample):
            if not self._pos_t or s.t_boot_s > self._pos_t[-1]:
                self._pos_t.append(s.t_boot_s)
                self._pos.append(s.pos_ned_m)
        elif isinstance(s, DistanceSample):
            orient = getattr(s, "orientation", 25)
            if orient not in _RAY_ORIENTATIONS or s.below_min:
                return
            sid = int(getattr(s, "sensor_id", 0))
            if sid not in self.mounts:
                self.unknown_ids[sid] = self.unknown_ids.get(sid, 0) + 1
                return
            try:
                d = sensor_direction_frd(orient, getattr(s, "quaternion_wxyz", (0.0, 0.0, 0.0, 0.0)))
            except ValueError:
                self.unknown_ids[sid] = self.unknown_ids.get(sid, 0) + 1
                return
            self._rays.append((s.t_boot_s, sid, d, s.distance_m))

    @property
    def n_readings(self) -> int:
        return len(self._rays)

    def group_std_m(self, cfg: SurveyConfig) -> float:
        """Std (m) of the position error the rays of one group share (see :meth:`rays`): the raw
        sample's (``position_std_m``) with several rangefinders; with one, the smoothed position's,
        ``1.5 position_std_m / sqrt(samples per window)`` (a quadratic fit's centre value)."""
        if len({r[1] for r in self._rays}) > 1 or cfg.position_window_s <= 0 or len(self._pos_t) < 2:
            return cfg.position_std_m
        rate = (len(self._pos_t) - 1) / max(1e-9, self._pos_t[-1] - self._pos_t[0])
        return 1.5 * cfg.position_std_m / math.sqrt(max(1.0, 2.0 * cfg.position_window_s * rate))

    def rays(self, position_window_s: float) -> RangeRays:
        """Every reading so far as a :class:`RangeRays`, attitude nearest. With one rangefinder the
        position is smoothed over ``position_window_s``; with several, each ray takes the nearest
        position sample and ``group`` says which rays share it (the fit removes its error)."""
        n = len(self._rays)
        if n == 0 or not self._att_t or not self._pos_t:
            z = np.zeros((0, 3))
            return RangeRays(z, np.zeros((0, 4)), z, z, np.zeros(0))
        t = np.array([r[0] for r in self._rays])
        at = np.asarray(self._att_t)
        ia = np.clip(np.searchsorted(at, t), 1, len(at) - 1) if len(at) > 1 else np.zeros(n, dtype=int)
        if len(at) > 1:
            ia = np.where(np.abs(at[ia - 1] - t) < np.abs(at[ia] - t), ia - 1, ia)
        q = np.asarray(self._att_q)[ia]
        pt = np.asarray(self._pos_t)
        multi = len({r[1] for r in self._rays}) > 1
        group = None
        if multi:
            ip = np.clip(np.searchsorted(pt, t), 1, len(pt) - 1) if len(pt) > 1 else np.zeros(n, dtype=int)
            if len(pt) > 1:
                ip = np.where(np.abs(pt[ip - 1] - t) < np.abs(pt[ip] - t), ip - 1, ip)
            pos = np.asarray(self._pos, dtype=float)[ip]
            pos = np.where((np.abs(pt[ip] - t) <= 0.05)[:, None], pos, np.nan)
            group = ip
        else:
            pos = smooth_position(pt, np.asarray(self._pos, dtype=float), t, position_window_s)
            if position_window_s > 0:
                # the smoothed position's error is shared by the rays of one window: fitted as a
                # group (blocks of the window's length), its std from the window's sample count
                group = np.floor((t - t[0]) / (2.0 * position_window_s)).astype(int)
        mounts = np.array([self.mounts[r[1]] for r in self._rays], dtype=float)
        dirs = np.array([r[2] for r in self._rays], dtype=float)
        rng = np.array([r[3] for r in self._rays], dtype=float)
        rng = np.where(np.isfinite(pos).all(axis=1), rng, np.nan)
        pos = np.where(np.isfinite(pos), pos, 0.0)
        return RangeRays(pos, q, mounts, dirs, rng, group)


@dataclass(frozen=True)
class SurveyResult:
    """The fit and the mission's verdict on it."""

    fit: PlaneFit
    ok: bool
    reason: str                          # "" when ok
    roll_rad: float                      # the estimate as a slope (roll, pitch at yaw 0), NaN without a fit
    pitch_rad: float
    prior_error_rad: float               # angle between the estimate's normal and the prior's
    n_readings: int
    offset_m: float = math.nan           # the plane as the estimator holds it: n . x on it (m, EKF frame)

    def to_dict(self) -> dict:
        """The ``/slope/estimate`` record and the mission result's ``slope_estimate``."""
        return {**self.fit.to_dict(), "ok": self.ok, "refused_reason": self.reason,
                "roll_rad": self.roll_rad, "pitch_rad": self.pitch_rad,
                "prior_error_rad": self.prior_error_rad, "n_readings": self.n_readings,
                "offset_m": self.offset_m}


def fit_config(cfg: SurveyConfig, landing_point_ne_m: tuple[float, float], range_min_m: float,
               range_max_m: float, group_std_m: float | None = None) -> PlaneFitConfig:
    """The plane fit's thresholds from ``[survey]`` (range limits from the sensor's messages;
    ``group_std_m`` default ``position_std_m``, see :meth:`SurveyCollector.group_std_m`)."""
    return PlaneFitConfig(landing_point_ne_m=(float(landing_point_ne_m[0]), float(landing_point_ne_m[1])),
                          range_min_m=range_min_m, range_max_m=range_max_m, inlier_tol_m=cfg.inlier_tol_m,
                          min_points=int(cfg.min_points), min_inlier_fraction=cfg.min_inlier_fraction,
                          max_residual_rms_m=cfg.max_residual_rms_m, footprint_radius_m=cfg.footprint_radius_m,
                          max_slope_rad=math.radians(cfg.max_slope_deg),
                          max_normal_std_rad=cfg.max_normal_std_rad,
                          group_std_m=cfg.position_std_m if group_std_m is None else group_std_m)


def survey_verdict(rays: RangeRays, cfg: SurveyConfig, landing_point_ne_m: tuple[float, float],
                   prior_normal_ned: tuple[float, float, float], rng: np.random.Generator,
                   range_limits_m: tuple[float, float] = (0.05, 8.0),
                   group_std_m: float | None = None) -> SurveyResult:
    """Fit the plane and judge it: the fit's own verdict (planar, steepness, uncertainty), then the
    prior bound. ``range_limits_m``: the sensors' (min, max) distance (DISTANCE_SENSOR)."""
    fit = fit_plane(rays, fit_config(cfg, landing_point_ne_m, *range_limits_m, group_std_m), rng)
    nan = math.nan
    if not math.isfinite(fit.slope_rad):
        return SurveyResult(fit, False, fit.reason or "no fit", nan, nan, nan, len(rays.range_m))
    roll, pitch = fit.slope_roll_pitch_rad
    prior_err = normal_angle_error_rad(fit.normal_ned, prior_normal_ned)
    reason = fit.reason
    if not reason and prior_err > math.radians(cfg.prior_bound_deg):
        reason = (f"outside the prior bound: {math.degrees(prior_err):.1f}° from the given slope "
                  f"(survey.prior_bound_deg {cfg.prior_bound_deg:g})")
    elif reason == "steeper than max":
        reason = f"steeper than max: {math.degrees(fit.slope_rad):.1f}° > survey.max_slope_deg {cfg.max_slope_deg:g}"
    elif reason == "too uncertain":
        reason = (f"too uncertain: normal std {fit.normal_std_rad * 1e3:.2f} mrad > survey.max_normal_std_rad "
                  f"{cfg.max_normal_std_rad * 1e3:.2f} mrad")
    elif reason == "not planar under the footprint":
        reason = (f"not planar under the footprint: inliers {fit.inlier_fraction:.2f} (footprint "
                  f"{fit.footprint_inlier_fraction:.2f}), residual RMS {fit.residual_rms_m * 1e3:.1f} mm")
    # the estimator's plane {x : n . x = c} with n from (roll, pitch): through the fitted point
    n = slope_normal_ned(roll, pitch)
    lp = landing_point_ne_m
    offset = n[0] * float(lp[0]) + n[1] * float(lp[1]) + n[2] * fit.height_down_m
    return SurveyResult(fit, reason == "", reason, roll, pitch, prior_err, len(rays.range_m), offset)
