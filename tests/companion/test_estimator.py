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


def test_a_range_below_the_sensor_minimum_keeps_it_fresh_but_is_not_fused():
    """On the ground a downward sensor reads under its minimum (PX4 SIH: the CoM at ~0): the
    sensor is alive, the plane offset keeps its last value, and range_stale does not fire."""
    est = Estimator(EstimatorConfig(max_range_age_s=1.0, max_attitude_age_s=5.0, max_position_age_s=5.0))
    est.update(AttitudeSample(1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
    est.update(LocalPositionSample(1.0, (0.0, 0.0, -0.1), (0.0, 0.0, 0.0)))
    assert est.update(DistanceSample(1.0, 0.1, 0.05, 8.0))
    c = est.plane_c
    for k in range(1, 30):
        t = 1.0 + 0.1 * k
        est.update(AttitudeSample(t, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
        est.update(LocalPositionSample(t, (0.0, 0.0, -0.02), (0.0, 0.0, 0.0)))
        assert est.update(DistanceSample(t, math.nan, 0.05, 8.0, below_min=True))
    assert est.plane_c == c and est.freshness_fault() is None
    assert est.accepted["range_below_min"] == 29
    # a dead sensor (no sample at all) still goes stale
    est.update(AttitudeSample(5.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
    assert est.freshness_fault() == "range_stale"
    # an invalid reading that is not below the minimum is still rejected
    assert not est.update(DistanceSample(5.0, math.nan, 0.05, 8.0))


def test_distance_sensor_below_min_from_mavlink():
    from types import SimpleNamespace

    from companion.link.convert import distance_from
    m = SimpleNamespace(orientation=25, min_distance=5, max_distance=800, current_distance=0, time_boot_ms=2000)
    s = distance_from(m)
    assert s is not None and math.isnan(s.distance_m) and s.below_min
    m.current_distance = 900
    s = distance_from(m)
    assert math.isnan(s.distance_m) and not s.below_min
