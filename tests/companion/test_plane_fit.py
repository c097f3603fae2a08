"""companion.estimation.plane_fit against synthetic rangefinder data with a known surface.

The synthetic survey: the vehicle hovers 1.5 m above the landing point and at 8 points on a 0.6 m
circle (0.8 m in one case) around it, with small random tilts; 4 rangefinders (one straight down at the centre, three
tilted 15 deg outwards at 120 deg apart, mounted 10 cm off the centre) sample at 50 Hz for 8 s
(400 samples per sensor). Noise as the SITL's defaults: range 5 mm, position 1 cm, attitude 2 mrad
per axis, and 2 % outliers (random ranges) plus 3 % dropouts.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.errors import DimensionError
from companion.estimation.plane_fit import (
    PlaneFitConfig,
    RangeRays,
    fit_plane,
    hit_points_ned,
    normal_angle_error_rad,
    rotate_frd_to_ned,
    sensor_direction_frd,
)


def _quat_from_euler(roll, pitch, yaw):
    cr, sr = np.cos(roll / 2), np.sin(roll / 2)
    cp, sp = np.cos(pitch / 2), np.sin(pitch / 2)
    cy, sy = np.cos(yaw / 2), np.sin(yaw / 2)
    return np.stack([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                     cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy], axis=-1)


def _plane(slope_deg, azimuth_deg, d0=-0.5):
    """Surface down(N, E) of a plane falling by ``slope_deg`` towards azimuth ``azimuth_deg``."""
    g = math.tan(math.radians(slope_deg))
    gn, ge = g * math.cos(math.radians(azimuth_deg)), g * math.sin(math.radians(azimuth_deg))
    normal = np.array([gn, ge, -1.0]) / math.sqrt(1 + g * g)
    return (lambda n, e: d0 + gn * n + ge * e), normal


def _step(height_m=0.1, at_east_m=0.1):
    return lambda n, e: np.where(e > at_east_m, -0.5 + height_m, -0.5)


def _ridge(fold_deg=8.0):
    g = math.tan(math.radians(fold_deg))
    return lambda n, e: -0.5 + g * np.abs(e)


def _cast(surface, origin, direction):
    """Distance along each (unit) ray to the height field ``surface`` (bisection, 1e-7 m)."""
    lo = np.zeros(len(origin))
    hi = np.full(len(origin), 20.0)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        p = origin + mid[:, None] * direction
        below = p[:, 2] >= surface(p[:, 0], p[:, 1])
        hi = np.where(below, mid, hi)
        lo = np.where(below, lo, mid)
    return 0.5 * (lo + hi)


_MOUNTS = np.array([[0.0, 0.0, 0.05]] + [[0.1 * math.cos(a), 0.1 * math.sin(a), 0.05]
                                          for a in np.radians([0, 120, 240])])
_DIRS = np.array([[0.0, 0.0, 1.0]] + [[math.sin(math.radians(15)) * math.cos(a),
                                       math.sin(math.radians(15)) * math.sin(a), math.cos(math.radians(15))]
                                      for a in np.radians([0, 120, 240])])


def _survey(surface, rng, outliers=0.02, dropouts=0.03, range_std=0.005, pos_std=0.01, att_std=0.002,
            radius_m=0.6):
    n_per = 400  # per sensor: 50 Hz x 8 s
    k = np.arange(n_per)
    wp = np.array([[0.0, 0.0]] + [[radius_m * math.cos(a), radius_m * math.sin(a)]
                                  for a in np.radians(np.arange(0, 360, 45))])
    ne = wp[(k * len(wp)) // n_per]
    pos = np.column_stack([ne, surface(ne[:, 0], ne[:, 1]) - 1.5])
    roll, pitch = rng.normal(0, 0.03, n_per), rng.normal(0, 0.03, n_per)
    yaw = rng.uniform(-math.pi, math.pi)
    q_true = _quat_from_euler(roll, pitch, np.full(n_per, yaw))
    rows = []
    for m, u in zip(_MOUNTS, _DIRS):
        mm, uu = np.tile(m, (n_per, 1)), np.tile(u, (n_per, 1))
        origin = pos + rotate_frd_to_ned(q_true, mm)
        r = _cast(surface, origin, rotate_frd_to_ned(q_true, uu)) + rng.normal(0, range_std, n_per)
        bad = rng.random(n_per) < outliers
        r[bad] = rng.uniform(0.1, 1.4, bad.sum())
        r[rng.random(n_per) < dropouts] = math.nan
        # reported attitude / position: truth + noise
        dq = _quat_from_euler(*(rng.normal(0, att_std, (3, n_per))))
        w1, x1, y1, z1 = q_true.T
        w2, x2, y2, z2 = dq.T
        q_rep = np.column_stack([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                                 w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])
        rows.append((pos + rng.normal(0, pos_std, pos.shape), q_rep, mm, uu, r))
    return RangeRays(*(np.concatenate([row[i] for row in rows]) for i in range(5)))


def test_hit_points_exact_without_noise():
    surface, _n = _plane(10.0, 30.0)
    rays = _survey(surface, np.random.default_rng(1), outliers=0, dropouts=0, range_std=0, pos_std=0,
                   att_std=0)
    pts = hit_points_ned(rays)
    assert np.max(np.abs(pts[:, 2] - surface(pts[:, 0], pts[:, 1]))) < 1e-6


def test_exact_plane_recovered():
    surface, n_true = _plane(20.0, 200.0)
    rays = _survey(surface, np.random.default_rng(2), outliers=0, dropouts=0, range_std=0, pos_std=0,
                   att_std=0)
    fit = fit_plane(rays, PlaneFitConfig(), np.random.default_rng(0))
    assert fit.planar, fit.reason
    assert normal_angle_error_rad(fit.normal_ned, n_true) < 1e-6
    assert abs(fit.height_down_m - surface(0.0, 0.0)) < 1e-6
    assert fit.inlier_fraction == 1.0


@pytest.mark.parametrize("radius_m,p95_bound", [(0.6, 2.0e-3), (0.8, 1.5e-3)])
def test_normal_error_vs_predicted_uncertainty_over_slopes_and_azimuths(radius_m, p95_bound):
    """Slopes 0-25 deg, azimuths 0-360 deg, SITL-like noise and outliers: p95 error and calibration.

    Measured p95 (seed 18, 72 planes): 1.57 mrad on the 0.6 m survey circle, 1.35 mrad on 0.8 m
    (the issue's 1.5 mrad target needs the wider survey at 1 cm white position noise).
    """
    errs, ratios, stds = [], [], []
    rng = np.random.default_rng(18)
    for slope in (0.0, 5.0, 10.0, 15.0, 20.0, 25.0):
        for az in range(0, 360, 30):
            surface, n_true = _plane(slope, az)
            fit = fit_plane(_survey(surface, rng, radius_m=radius_m), PlaneFitConfig(), rng)
            assert fit.planar, (slope, az, fit.reason)
            e = normal_angle_error_rad(fit.normal_ned, n_true)
            errs.append(e)
            stds.append(fit.normal_std_rad)
            ratios.append(e / fit.normal_std_rad)
            assert abs(fit.height_down_m - surface(0.0, 0.0)) < 0.005
            assert 0.9 < fit.inlier_fraction <= 1.0
    p95 = float(np.percentile(errs, 95))
    print(f"survey radius {radius_m} m: synthetic normal error p95 {p95 * 1e3:.3f} mrad, max {max(errs) * 1e3:.3f} mrad, "
          f"median predicted std {np.median(stds) * 1e3:.3f} mrad, "
          f"error/std median {np.median(ratios):.2f} p95 {np.percentile(ratios, 95):.2f} (n={len(errs)})")
    assert p95 < p95_bound
    # the predicted std describes the error: for a 2-D isotropic error with 1-sigma cone s, |e| / s
    # has median sqrt(ln 4) / sqrt(2) = 0.83 and p95 1.73
    assert 0.5 < float(np.median(ratios)) < 1.3
    assert float(np.percentile(ratios, 95)) < 2.6


@pytest.mark.parametrize("surface,name", [(_step(), "step"), (_ridge(), "ridge"),
                                          (_step(0.04, -0.05), "low step")])
def test_non_planar_refused(surface, name):
    fit = fit_plane(_survey(surface, np.random.default_rng(5)), PlaneFitConfig(), np.random.default_rng(0))
    assert not fit.planar, name
    assert fit.reason == "not planar under the footprint", (name, fit.reason)


def test_steeper_than_max_refused():
    surface, _n = _plane(25.0, 90.0)
    fit = fit_plane(_survey(surface, np.random.default_rng(3)), PlaneFitConfig(max_slope_rad=math.radians(20)),
                    np.random.default_rng(0))
    assert not fit.planar and fit.reason == "steeper than max"
    assert abs(math.degrees(fit.slope_rad) - 25.0) < 0.2


def test_too_uncertain_refused():
    surface, _n = _plane(5.0, 0.0)
    rays = _survey(surface, np.random.default_rng(4), range_std=0.02)
    fit = fit_plane(rays, PlaneFitConfig(max_normal_std_rad=0.0005, inlier_tol_m=0.08,
                                         max_residual_rms_m=0.05), np.random.default_rng(0))
    assert not fit.planar and fit.reason == "too uncertain"


def test_too_few_readings():
    surface, _n = _plane(5.0, 0.0)
    rays = _survey(surface, np.random.default_rng(4), dropouts=0.999)
    fit = fit_plane(rays, PlaneFitConfig(), np.random.default_rng(0))
    assert not fit.planar and fit.reason == "too few valid readings"
    assert math.isnan(fit.slope_rad)


def test_out_of_range_readings_ignored():
    """A sensor reporting max distance + 1 cm (out of range) does not pull the plane."""
    surface, n_true = _plane(10.0, 45.0)
    rays = _survey(surface, np.random.default_rng(6))
    r = rays.range_m.copy()
    r[::5] = 8.01
    fit = fit_plane(RangeRays(rays.pos_ned_m, rays.q_wxyz, rays.mount_frd_m, rays.dir_frd, r),
                    PlaneFitConfig(), np.random.default_rng(0))
    assert fit.planar and normal_angle_error_rad(fit.normal_ned, n_true) < 3e-3


def test_roll_pitch_convention_matches_sitl_world():
    """The (roll, pitch) of the fitted plane is sitl.world's slope definition."""
    phi, theta = math.radians(10.0), math.radians(-7.0)
    gn, ge = -math.tan(theta), math.tan(phi) / math.cos(theta)
    rays = _survey(lambda n, e: -0.5 + gn * n + ge * e, np.random.default_rng(7), outliers=0, dropouts=0,
                   range_std=0, pos_std=0, att_std=0)
    roll, pitch = fit_plane(rays, PlaneFitConfig(), np.random.default_rng(0)).slope_roll_pitch_rad
    assert roll == pytest.approx(phi, abs=1e-7) and pitch == pytest.approx(theta, abs=1e-7)


def test_bad_shapes_and_config():
    with pytest.raises(DimensionError, match="q_wxyz"):
        RangeRays(np.zeros((3, 3)), np.zeros((2, 4)), np.zeros(3), np.array([0, 0, 1.0]), np.ones(3))
    with pytest.raises(ValueError, match="inlier_tol_m"):
        PlaneFitConfig(inlier_tol_m=0.0)
    with pytest.raises(ValueError, match="min_inlier_fraction"):
        PlaneFitConfig(min_inlier_fraction=1.5)


def test_sensor_direction_from_distance_sensor_fields():
    assert sensor_direction_frd(25) == (0.0, 0.0, 1.0)
    assert sensor_direction_frd(0) == (1.0, 0.0, 0.0)
    # CUSTOM: 90 deg about -y takes +x to +z (down); 20 deg outward tilt towards +x
    h = math.radians(45.0)
    assert np.allclose(sensor_direction_frd(100, (math.cos(h), 0.0, -math.sin(h), 0.0)), (0, 0, 1), atol=1e-12)
    a = math.radians(70.0) / 2  # rotate +x by 70 deg towards +z: 20 deg from straight down
    assert np.allclose(sensor_direction_frd(100, (math.cos(a), 0.0, -math.sin(a), 0.0)),
                       (math.sin(math.radians(20)), 0.0, math.cos(math.radians(20))), atol=1e-12)
    with pytest.raises(ValueError, match="orientation"):
        sensor_direction_frd(24)
    with pytest.raises(ValueError, match="quaternion"):
        sensor_direction_frd(100, (0.0, 0.0, 0.0, 0.0))


def test_fit_summary_is_json_ready():
    import json

    surface, _n = _plane(8.0, 60.0)
    fit = fit_plane(_survey(surface, np.random.default_rng(9)), PlaneFitConfig(), np.random.default_rng(0))
    d = json.loads(json.dumps(fit.to_dict()))
    assert d["planar"] is True and d["normal_std_mrad"] == pytest.approx(fit.normal_std_rad * 1e3)
    assert math.degrees(math.hypot(d["slope_roll_rad"], d["slope_pitch_rad"])) == pytest.approx(8.0, abs=0.3)
    failed = fit_plane(_survey(surface, np.random.default_rng(9), dropouts=1.0), PlaneFitConfig(),
                       np.random.default_rng(0)).to_dict()
    assert failed["planar"] is False and failed["reason"] == "too few valid readings"
