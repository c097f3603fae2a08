"""Estimator: height above a slope from rangefinder + EKF position, and rejection of bad samples."""

import math

import numpy as np
import pytest

from companion.estimation.estimator import Estimator, EstimatorConfig, euler_to_dcm, slope_normal_ned
from companion.types import AttitudeSample, DistanceSample, LocalPositionSample


def _range_to_plane(pos, R, mount, n, c):
    """Ray from pos + R mount along body z to the plane n·x = c (closed form)."""
    o = np.asarray(pos) + R @ np.asarray(mount)
    d = R[:, 2]
    return (c - n @ o) / (n @ d)


@pytest.mark.parametrize("slope_deg,roll_deg,pitch_deg", [(0, 0, 0), (10, 0, 0), (20, 5, -3), (-15, 10, 4)])
def test_estimator_height_matches_geometry_on_a_slope(slope_deg, roll_deg, pitch_deg):
    sr = math.radians(slope_deg)
    n = np.asarray(slope_normal_ned(sr, 0.0))
    c = n @ np.array([0.0, 0.0, -0.5])  # plane through (0, 0, -0.5)
    mount = (0.02, -0.01, 0.05)
    est = Estimator(EstimatorConfig(slope_roll_rad=sr, rangefinder_pos_frd_m=mount, plane_tau_s=0.05,
                                    landing_point_ned_m=(0.0, 0.0)))
    p0 = np.array([0.3, -0.2, -1.6])
    v = np.array([0.0, 0.0, 0.1])        # sinking at 0.1 m/s, consistent position and velocity
    r, p, y = math.radians(roll_deg), math.radians(pitch_deg), 0.1
    R = np.array(euler_to_dcm(r, p, y))
    for k in range(100):
        t = 0.02 * (k + 1)
        pos = p0 + v * t
        est.update(AttitudeSample(t, r, p, y, 0.0, 0.0, 0.0))
        est.update(LocalPositionSample(t, tuple(pos), tuple(v)))
        est.update(DistanceSample(t, float(_range_to_plane(pos, R, mount, n, c)), 0.02, 8.0))
    e = est.estimate()
    # truth: vertical distance from the CoM to the plane (exact inputs: the filter has converged;
    # the plane-offset low-pass only sees the rangefinder geometry, which is exact here)
    t_true = (c - n @ pos) / n[2]
    assert e.height_m == pytest.approx(t_true, abs=1e-6)
    assert e.vz_up_m_s == pytest.approx(-(n @ v) / n[2], rel=1e-6)
    assert e.vz_up_m_s == pytest.approx(-0.1, rel=1e-6)  # sinking at 0.1 m/s: vertical rate is -0.1 on any plane
    assert e.valid


def test_slope_normal_is_minus_body_z_at_the_slope_attitude():
    for r, p in [(0.2, 0.0), (0.0, -0.3), (0.15, 0.25)]:
        R = np.array(euler_to_dcm(r, p, 0.0))
        np.testing.assert_allclose(slope_normal_ned(r, p), -R[:, 2], atol=1e-15)


def test_estimator_rejects_nonfinite_duplicate_and_late_samples_and_counts_them():
    est = Estimator(EstimatorConfig())
    assert est.update(AttitudeSample(1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
    assert not est.update(AttitudeSample(1.0, 0.1, 0.0, 0.0, 0.0, 0.0, 0.0))      # duplicate time
    assert not est.update(AttitudeSample(0.9, 0.1, 0.0, 0.0, 0.0, 0.0, 0.0))      # late
    assert not est.update(AttitudeSample(1.1, math.nan, 0.0, 0.0, 0.0, 0.0, 0.0))  # NaN
    assert not est.update(LocalPositionSample(1.0, (0.0, math.inf, 0.0), (0.0, 0.0, 0.0)))
    assert not est.update(DistanceSample(1.0, 12.0, 0.05, 8.0))                    # out of range
    assert est.att.roll_rad == 0.0
    assert est.rejected == {"attitude_not_newer": 2, "attitude_nonfinite": 1,
                            "position_nonfinite": 1, "range_out_of_limits": 1}
    assert est.estimate() is None  # no position and no range yet: no estimate, never a NaN one


def test_estimator_flags_stale_attitude():
    est = Estimator(EstimatorConfig(max_attitude_age_s=0.05))
    est.update(AttitudeSample(1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
    est.update(LocalPositionSample(1.0, (0.0, 0.0, -1.0), (0.0, 0.0, 0.0)))
    est.update(DistanceSample(1.0, 1.0, 0.05, 8.0))
    assert est.freshness_fault() is None
    est.update(LocalPositionSample(1.2, (0.0, 0.0, -1.0), (0.0, 0.0, 0.0)))
    assert est.freshness_fault() == "attitude_stale"
    assert est.estimate().valid is False
