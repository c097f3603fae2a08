"""Robust fit of the landing plane from downward rangefinder hits (issue 18, the fit only; no I/O).

Each rangefinder sample is a ray: the sensor's mount ``m`` (body FRD, m, from the CoM) and unit
direction ``u`` (body FRD), the vehicle's attitude ``R`` (body FRD -> NED, from ATTITUDE) and
position ``p`` (NED, from LOCAL_POSITION_NED), and the measured distance ``r``. The hit point is::

    x = p + R (m + r u)                                           (NED, m)

The surface is modelled as the plane ``down = h + gN (N - N0) + gE (E - E0)`` around the landing
point ``(N0, E0)``: ``h`` (m) is the plane's down coordinate there, ``(gN, gE)`` its gradient. Its
upward unit normal is ``n = (gN, gE, -1) / sqrt(1 + gN^2 + gE^2)`` (NED).

Fit
---
1. Drop samples without a valid reading (NaN, ``r`` outside ``(range_min, range_max)``: PX4 and the
   SITL report out-of-range as max distance + 1 cm or quality 0).
2. RANSAC over 3-point planes (deterministic: the caller's ``numpy.random.Generator``): the plane
   with the most points within ``inlier_tol_m`` (vertically) wins.
3. Least squares on its inliers, then Huber IRLS (``huber_k`` times the robust residual scale)
   re-deciding the inliers from the refined plane, a few rounds.
4. Covariance of ``(h, gN, gE)``: ``sigma^2 (A^T W A)^-1`` with ``sigma`` the inlier residual RMS
   (at least ``noise_floor_m``), so it includes range noise, attitude and position noise as far as
   they show in the residuals. The normal's angle std (rad) is ``sqrt(trace(cov_g)) cos^2(slope)``
   (small-angle: the normal turns by ``d(atan |g|)`` per unit of gradient).
5. With ``RangeRays.group`` and ``PlaneFitConfig.group_std_m > 0`` (rays that share one position
   sample, whose error they share): generalised least squares on the inliers instead
   (:func:`_grouped_ls`), its covariance from the rays' own noise (issue 18's survey: several
   rangefinders per instant, or one rangefinder and a smoothed position).

Verdict
-------
``planar`` is True only if every check passes; ``reason`` says the first that fails:

* ``"too few valid readings"``: fewer than ``min_points`` valid samples;
* ``"not planar under the footprint"``: inlier fraction below ``min_inlier_fraction`` or inlier
  residual RMS above ``max_residual_rms_m`` or, among the samples inside the footprint
  (``footprint_radius_m`` around the landing point, horizontal), an inlier fraction below
  ``min_inlier_fraction``: a step, a ridge or a bump under the legs (a few isolated outliers
  anywhere are tolerated);
* ``"steeper than max"``: slope above ``max_slope_rad``;
* ``"too uncertain"``: normal angle std above ``max_normal_std_rad``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.errors import DimensionError


@dataclass(frozen=True, slots=True)
class RangeRays:
    """A batch of rangefinder samples (n of them), all arrays with a leading axis of n.

    pos_ned_m : (n, 3) vehicle position NED (m), e.g. LOCAL_POSITION_NED at the sample's time
    q_wxyz : (n, 4) attitude body FRD -> NED, scalar first (ATTITUDE_QUATERNION or from ATTITUDE)
    mount_frd_m : (n, 3) sensor position in body FRD relative to the position's origin (m)
    dir_frd : (n, 3) unit sensor direction in body FRD ((0, 0, 1) = straight down)
    range_m : (n,) measured distance (m), NaN if none
    group : (n,) int or None, rays that share one position sample (their position error is one):
        with ``PlaneFitConfig.group_std_m`` the final fit treats it as a nuisance per group (GLS)
    """

    pos_ned_m: np.ndarray
    q_wxyz: np.ndarray
    mount_frd_m: np.ndarray
    dir_frd: np.ndarray
    range_m: np.ndarray
    group: np.ndarray | None = None

    def __post_init__(self) -> None:
        r = np.asarray(self.range_m, dtype=float).reshape(-1)
        n = r.shape[0]
        object.__setattr__(self, "range_m", r)
        for name, width in (("pos_ned_m", 3), ("q_wxyz", 4), ("mount_frd_m", 3), ("dir_frd", 3)):
            a = np.asarray(getattr(self, name), dtype=float)
            if a.ndim == 1 and a.shape == (width,):
                a = np.broadcast_to(a, (n, width))
            if a.shape != (n, width):
                raise DimensionError(f"{name}: expected shape ({n}, {width}), got {a.shape}")
            object.__setattr__(self, name, a)
        if self.group is not None:
            g = np.asarray(self.group).reshape(-1)
            if g.shape != (n,):
                raise DimensionError(f"group: expected shape ({n},), got {g.shape}")
            object.__setattr__(self, "group", g)


@dataclass(frozen=True, slots=True)
class PlaneFitConfig:
    """Thresholds of the fit and the verdict (defaults: the paper vehicle, a laser rangefinder)."""

    landing_point_ne_m: tuple[float, float] = (0.0, 0.0)  # m, where h is reported; the footprint's centre
    range_min_m: float = 0.05  # m, readings at or below are invalid (DISTANCE_SENSOR min_distance)
    range_max_m: float = 8.0  # m, readings at or above are invalid (max_distance; out-of-range = max + 1 cm)
    inlier_tol_m: float = 0.03  # m, RANSAC inlier band (vertical); ~6x the laser's 5 mm noise
    ransac_iterations: int = 200  # -, 3-point hypotheses; P(miss) < 1e-9 at 50 % outliers
    irls_rounds: int = 5  # -, Huber re-weighting rounds after RANSAC
    huber_k: float = 1.5  # -, Huber threshold in units of the robust residual scale
    noise_floor_m: float = 0.002  # m, lower bound of the residual sigma in the covariance
    min_points: int = 12  # -, fewest valid readings to fit at all
    min_inlier_fraction: float = 0.9  # -, below: the surface is not one plane (or the sensor is bad)
    max_residual_rms_m: float = 0.02  # m, inlier residual RMS above which the surface is too rough
    footprint_radius_m: float = 0.35  # m, horizontal radius of the legs' footprint around the landing point
    max_slope_rad: float = math.radians(30.0)  # rad, steeper surfaces are refused
    max_normal_std_rad: float = 0.005  # rad, normal angle std above which the fit is refused
    group_std_m: float = 0.0  # m, vertical std of the error a ray group shares (its position sample's); 0: plain LS

    def __post_init__(self) -> None:
        if not (0.0 <= self.range_min_m < self.range_max_m):
            raise ValueError(f"range_min_m/range_max_m: expected 0 <= min < max, got "
                             f"{self.range_min_m}, {self.range_max_m}")
        for name in ("inlier_tol_m", "huber_k", "noise_floor_m", "max_residual_rms_m",
                     "footprint_radius_m", "max_slope_rad",
                     "max_normal_std_rad"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name}: expected finite > 0, got {v!r}")
        for name in ("ransac_iterations", "min_points"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name}: expected >= 1, got {getattr(self, name)!r}")
        if self.min_points < 3:
            raise ValueError(f"min_points: expected >= 3, got {self.min_points}")
        if not (0.0 < self.min_inlier_fraction <= 1.0):
            raise ValueError(f"min_inlier_fraction: expected in (0, 1], got {self.min_inlier_fraction}")


@dataclass(frozen=True, slots=True)
class PlaneFit:
    """Result of :func:`fit_plane`. NaN fields when there was nothing to fit."""

    normal_ned: np.ndarray  # (3,) upward unit normal, NED
    height_down_m: float  # m, plane's down coordinate at the landing point
    gradient: tuple[float, float]  # (d down / d north, d down / d east)
    cov: np.ndarray  # (3, 3) covariance of (height_down_m, gN, gE)
    normal_std_rad: float  # rad, std of the normal's direction (1-sigma cone)
    height_std_m: float  # m
    slope_rad: float  # rad, angle between the normal and up
    residual_rms_m: float  # m, vertical residual RMS of the inliers
    footprint_inlier_fraction: float  # -, inlier fraction of the valid samples under the footprint (NaN: none)
    inlier_fraction: float  # -, of the valid readings
    n_valid: int
    n_inliers: int
    planar: bool
    reason: str  # "" when planar

    @property
    def normal_std_mrad(self) -> float:
        """:attr:`normal_std_rad` in mrad (the unit the landing's attitude error is quoted in)."""
        return self.normal_std_rad * 1e3

    def to_dict(self) -> dict:
        """JSON-able summary for the log and the report (NaN stays NaN: the writer decides)."""
        roll, pitch = self.slope_roll_pitch_rad if self.n_valid and math.isfinite(self.slope_rad) \
            else (math.nan, math.nan)
        return {"planar": self.planar, "reason": self.reason,
                "normal_ned": [float(v) for v in self.normal_ned], "height_down_m": self.height_down_m,
                "slope_rad": self.slope_rad, "slope_roll_rad": roll, "slope_pitch_rad": pitch,
                "normal_std_mrad": self.normal_std_mrad, "height_std_m": self.height_std_m,
                "residual_rms_m": self.residual_rms_m, "inlier_fraction": self.inlier_fraction,
                "footprint_inlier_fraction": self.footprint_inlier_fraction,
                "n_valid": self.n_valid, "n_inliers": self.n_inliers}

    @property
    def slope_roll_pitch_rad(self) -> tuple[float, float]:
        """The plane as the (roll, pitch) of a vehicle sitting on it at yaw 0 (``sitl.world``'s convention)."""
        nn, ne, nd = (float(v) for v in self.normal_ned)
        roll = math.asin(max(-1.0, min(1.0, ne)))
        pitch = math.atan2(-nn, -nd)
        return roll, pitch


MAV_SENSOR_ROTATION_NONE = 0  # MAV_SENSOR_ORIENTATION: facing forward (body +x)
MAV_SENSOR_ROTATION_PITCH_270 = 25  # facing down (body +z)
MAV_SENSOR_ROTATION_CUSTOM = 100  # given by DISTANCE_SENSOR.quaternion (rotation of body +x)


def sensor_direction_frd(orientation: int, quaternion_wxyz=(0.0, 0.0, 0.0, 0.0)) -> tuple[float, float, float]:
    """Unit look direction (body FRD) of a DISTANCE_SENSOR from its ``orientation`` and ``quaternion``.

    MAVLink: the zero rotation faces body +x; ``CUSTOM`` (100) takes the direction from the
    quaternion (w, x, y, z) applied to +x. Supported: NONE (0), PITCH_270 (25: down), CUSTOM.

    Raises
    ------
    ValueError
        Another orientation, or a CUSTOM quaternion that is not a rotation.
    """
    if orientation == MAV_SENSOR_ROTATION_PITCH_270:
        return (0.0, 0.0, 1.0)
    if orientation == MAV_SENSOR_ROTATION_NONE:
        return (1.0, 0.0, 0.0)
    if orientation != MAV_SENSOR_ROTATION_CUSTOM:
        raise ValueError(f"orientation: expected MAV_SENSOR_ORIENTATION 0, 25 or 100, got {orientation!r}")
    w, x, y, z = (float(v) for v in quaternion_wxyz)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not (math.isfinite(n) and abs(n - 1.0) < 1e-3):
        raise ValueError(f"quaternion: expected a unit quaternion for orientation CUSTOM, got {quaternion_wxyz!r}")
    w, x, y, z = w / n, x / n, y / n, z / n
    return (1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y + w * z), 2.0 * (x * z - w * y))


def rotate_frd_to_ned(q_wxyz: np.ndarray, v_frd: np.ndarray) -> np.ndarray:
    """Rotate (n, 3) body vectors by (n, 4) unit quaternions (scalar first) into NED, (n, 3)."""
    w, x, y, z = (q_wxyz[:, i] for i in range(4))
    vx, vy, vz = (v_frd[:, i] for i in range(3))
    # v + 2 w (q x v) + 2 q x (q x v)
    tx = 2.0 * (y * vz - z * vy)
    ty = 2.0 * (z * vx - x * vz)
    tz = 2.0 * (x * vy - y * vx)
    return np.stack([vx + w * tx + (y * tz - z * ty),
                     vy + w * ty + (z * tx - x * tz),
                     vz + w * tz + (x * ty - y * tx)], axis=1)


def hit_points_ned(rays: RangeRays) -> np.ndarray:
    """Surface points NED (m), (n, 3): ``p + R (mount + r dir)``; NaN rows where ``r`` is NaN."""
    body = rays.mount_frd_m + rays.range_m[:, None] * rays.dir_frd
    return rays.pos_ned_m + rotate_frd_to_ned(rays.q_wxyz, body)


def _design(pts: np.ndarray, lp: tuple[float, float]) -> np.ndarray:
    return np.column_stack([np.ones(len(pts)), pts[:, 0] - lp[0], pts[:, 1] - lp[1]])


def _wls(a: np.ndarray, d: np.ndarray, w: np.ndarray) -> np.ndarray | None:
    aw = a * w[:, None]
    try:
        return np.linalg.solve(aw.T @ a, aw.T @ d)
    except np.linalg.LinAlgError:
        return None


def _failed(reason: str, n_valid: int) -> PlaneFit:
    nan = math.nan
    return PlaneFit(np.full(3, nan), nan, (nan, nan), np.full((3, 3), nan), nan, nan, nan, nan, nan,
                    0.0, n_valid, 0, False, reason)


def fit_plane(rays: RangeRays, cfg: PlaneFitConfig, rng: np.random.Generator) -> PlaneFit:
    """Robust plane through the rangefinder hits, its uncertainty and a planarity verdict.

    Parameters
    ----------
    rays : RangeRays
    cfg : PlaneFitConfig
    rng : numpy.random.Generator
        Draws the RANSAC hypotheses (the only randomness).

    Returns
    -------
    PlaneFit
    """
    r = rays.range_m
    valid = np.isfinite(r) & (r > cfg.range_min_m) & (r < cfg.range_max_m)
    pts = hit_points_ned(rays)[valid]
    fin = np.isfinite(pts).all(axis=1)
    pts = pts[fin]
    groups = rays.group[valid][fin] if rays.group is not None and cfg.group_std_m > 0 else None
    n = len(pts)
    if n < cfg.min_points:
        return _failed("too few valid readings", n)
    lp = (float(cfg.landing_point_ne_m[0]), float(cfg.landing_point_ne_m[1]))
    a = _design(pts, lp)
    d = pts[:, 2]
    # 1. RANSAC on 3-point planes
    best_in = None
    best_count = -1
    idx = rng.integers(0, n, size=(int(cfg.ransac_iterations), 3))
    for i, j, k in idx:
        if i == j or j == k or i == k:
            continue
        sub = a[[i, j, k]]
        if abs(np.linalg.det(sub)) < 1e-9:
            continue
        coef = np.linalg.solve(sub, d[[i, j, k]])
        inl = np.abs(a @ coef - d) <= cfg.inlier_tol_m
        c = int(inl.sum())
        if c > best_count:
            best_count, best_in = c, inl
    if best_in is None or best_count < 3:
        return _failed("too few valid readings", n)
    coef = _wls(a[best_in], d[best_in], np.ones(best_count))
    if coef is None:
        return _failed("too few valid readings", n)
    # 2. Huber IRLS, re-deciding inliers from the refined plane
    inl = best_in
    for _ in range(int(cfg.irls_rounds)):
        res = d - a @ coef
        inl = np.abs(res) <= max(cfg.inlier_tol_m, 3.0 * _mad_sigma(res[inl]))
        if inl.sum() < 3:
            break
        s = max(_mad_sigma(res[inl]), cfg.noise_floor_m)
        u = np.abs(res[inl]) / (cfg.huber_k * s)
        w = np.where(u <= 1.0, 1.0, 1.0 / np.maximum(u, 1e-12))
        new = _wls(a[inl], d[inl], w)
        if new is None:
            break
        coef = new
    res = d - a @ coef
    inl = np.abs(res) <= cfg.inlier_tol_m
    n_in = int(inl.sum())
    if n_in < 3:
        return _failed("not planar under the footprint", n)
    # final plain least squares on the inliers: its covariance is the textbook one
    final = _wls(a[inl], d[inl], np.ones(n_in))
    if final is not None:
        coef = final
    res = d - a @ coef
    rms = float(np.sqrt(np.mean(res[inl] ** 2)))
    dof = max(1, n_in - 3)
    sigma = max(float(np.sqrt(np.sum(res[inl] ** 2) / dof)), cfg.noise_floor_m)
    ai = a[inl]
    if groups is not None:
        gls = _grouped_ls(ai, d[inl], groups[inl], cfg.group_std_m, cfg.noise_floor_m)
        if gls is not None:
            coef, ai, sigma = gls
    try:
        cov = sigma * sigma * np.linalg.inv(ai.T @ ai)
    except np.linalg.LinAlgError:
        cov = np.full((3, 3), math.inf)
    h, gn, ge = (float(v) for v in coef)
    g2 = gn * gn + ge * ge
    nvec = np.array([gn, ge, -1.0]) / math.sqrt(1.0 + g2)
    slope = math.atan(math.sqrt(g2))
    cos2 = 1.0 / (1.0 + g2)
    normal_std = float(math.sqrt(max(0.0, cov[1, 1] + cov[2, 2])) * cos2)
    foot = np.hypot(pts[:, 0] - lp[0], pts[:, 1] - lp[1]) <= cfg.footprint_radius_m
    foot_frac = float(np.mean(inl[foot])) if foot.any() else math.nan
    frac = n_in / n
    reason = ""
    if frac < cfg.min_inlier_fraction or rms > cfg.max_residual_rms_m \
            or foot_frac < cfg.min_inlier_fraction:
        reason = "not planar under the footprint"
    elif slope > cfg.max_slope_rad:
        reason = "steeper than max"
    elif not normal_std <= cfg.max_normal_std_rad:
        reason = "too uncertain"
    return PlaneFit(nvec, h, (gn, ge), cov, normal_std, float(math.sqrt(max(0.0, cov[0, 0]))), slope,
                    rms, foot_frac, frac, n, n_in, reason == "", reason)


def _grouped_ls(a: np.ndarray, d: np.ndarray, groups: np.ndarray, group_std_m: float,
                floor_m: float) -> tuple[np.ndarray, np.ndarray, float] | None:
    """Generalised least squares for rays whose groups share one error of std ``group_std_m`` on
    top of their own (std ``sigma_r``, estimated from the spread within the groups): each group of
    ``k`` is whitened by ``x - gamma mean(x)``, ``gamma = 1 - sqrt(sr^2 / (sr^2 + k sg^2))``, then
    ordinary least squares. Returns (coef, whitened design, sigma_r), or None without groups of 2+."""
    _, inv, counts = np.unique(groups, return_inverse=True, return_counts=True)
    k = counts[inv].astype(float)
    if not (k >= 2).any():
        return None
    ng = len(counts)

    def gmean(x: np.ndarray) -> np.ndarray:
        s = np.zeros((ng,) + x.shape[1:])
        np.add.at(s, inv, x)
        return (s / counts.reshape((-1,) + (1,) * (x.ndim - 1)))[inv]

    # within-group residuals of the plain fit: the rays' own noise, free of the shared error
    coef0 = _wls(a, d, np.ones(len(d)))
    if coef0 is None:
        return None
    r = d - a @ coef0
    rw = r - gmean(r)
    multi = k >= 2
    sr = max(float(np.sqrt(np.sum(rw[multi] ** 2) / max(1.0, float(np.sum(1.0 - 1.0 / k[multi]))))), floor_m)
    gamma = 1.0 - np.sqrt(sr * sr / (sr * sr + k * group_std_m * group_std_m))
    a2 = a - gamma[:, None] * gmean(a)
    d2 = d - gamma * gmean(d)
    coef = _wls(a2, d2, np.ones(len(d)))
    if coef is None:
        return None
    return coef, a2, sr


def _mad_sigma(res: np.ndarray) -> float:
    """Robust std of residuals: 1.4826 median |res - median|."""
    if len(res) == 0:
        return 0.0
    return float(1.4826 * np.median(np.abs(res - np.median(res))))


def normal_angle_error_rad(n_est, n_true) -> float:
    """Angle between two unit normals (rad)."""
    a = np.asarray(n_est, dtype=float)
    b = np.asarray(n_true, dtype=float)
    c = float(np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b)))
    return math.acos(max(-1.0, min(1.0, c)))
