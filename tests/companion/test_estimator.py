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


def test_a_wrapped_negative_distance_from_px4_is_below_the_minimum_not_invalid():
    """PX4 SIH on its ground (range at the CoM): current_distance 65533-65534 (-3/-2 cm written
    into the uint16). Taken for 655 m they were rejected for 1 s and the landing stopped with
    range_stale on the ground; now: min 0 -> a range of 0, min 5 cm -> below the minimum."""
    from types import SimpleNamespace

    from companion.link.convert import distance_from
    m = SimpleNamespace(orientation=25, min_distance=0, max_distance=10000, current_distance=65534,
                        time_boot_ms=20220)
    s = distance_from(m)
    assert s.distance_m == 0.0 and not s.below_min
    m.min_distance = 5
    s = distance_from(m)
    assert math.isnan(s.distance_m) and s.below_min
    est = Estimator(EstimatorConfig())
    assert est.update(s) and est.rejected == {}
    m.current_distance = 12000         # beyond max_distance but not a wrapped negative: invalid
    s = distance_from(m)
    assert math.isnan(s.distance_m) and not s.below_min


def _drifting_descent(est, drift_m_s, t_end=4.0, range_until=None):
    """A 4 s descent (1.30 -> 0.05 m, cosine profile, at rest at the end) as PX4 SIH reported it in
    the full MAVSDK missions: EKF position and velocity running ``drift_m_s`` downward off the truth
    (measured 0.09-0.12 m/s over the last 1.3 s, ``companion report --ulog``), LOCAL_POSITION_NED at
    100 Hz, HIGHRES_IMU (true acceleration) and DISTANCE_SENSOR (true range, PX4's whole
    centimetres) at 50 Hz. Returns ``[(t, truth height, estimated height)]`` at each position sample."""
    from companion.types import ImuSample
    w = math.pi / 4.0
    rows = []
    for k in range(int(t_end / 0.01) + 1):
        t = 0.01 * k
        h = 0.05 + 0.625 * (1 + math.cos(w * t))
        v = -0.625 * w * math.sin(w * t)
        a = -0.625 * w * w * math.cos(w * t)
        est.update(AttitudeSample(t, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
        if k % 2 == 0:
            est.update(ImuSample(t, (0.0, 0.0, -9.80665 - a), (0.0, 0.0, 0.0)))
            if range_until is None or t <= range_until:
                est.update(DistanceSample(t, math.floor(h * 100.0) / 100.0, 0.0, 100.0))
        est.update(LocalPositionSample(t, (0.0, 0.0, -h + drift_m_s * t), (0.0, 0.0, -v + drift_m_s)))
        e = est.estimate()
        if e is not None:
            rows.append((t, h, e.height_m))
    return rows


@pytest.mark.parametrize("drift_m_s", [0.0, 0.12, -0.12])
def test_an_ekf_drifting_against_the_ground_does_not_pull_the_height_below_the_rangefinder(drift_m_s):
    """PX4 SIH, 3 of 3 full missions with --backend mavsdk: the EKF's z drifted 0.09-0.12 m/s off
    the truth; a first-order plane offset (tau 0.3 s) plus the KF fed the EKF's velocity put the
    height 7-10 cm under the truth at touchdown height, contact was declared in the air and the
    vehicle hit at 0.91-1.17 m/s. With the plane rate tracked the error stays within the
    rangefinder's centimetre (it truncates: up to 1 cm low) over the last 1.5 s."""
    rows = _drifting_descent(Estimator(EstimatorConfig(rangefinder_pos_frd_m=(0.0, 0.0, 0.0))), drift_m_s)
    err = np.array([e - h for t, h, e in rows if t >= 2.5])
    assert err.size > 100
    assert err.min() >= -0.02 and err.max() <= 0.01, (err.min(), err.max())


def test_the_plane_rate_is_not_extrapolated_past_a_range_gap():
    """Rangefinder lost at 2 s while the EKF drifts at 0.12 m/s: the plane moves with its rate for
    at most PLANE_EXTRAPOLATE_S (1.2 cm), then holds; after a gap over PLANE_RATE_GAP_S the rate
    restarts from 0 (the drift seen before a gap is not assumed after it)."""
    from companion.estimation.estimator import PLANE_EXTRAPOLATE_S, PLANE_RATE_GAP_S
    est = Estimator(EstimatorConfig(rangefinder_pos_frd_m=(0.0, 0.0, 0.0)))
    _drifting_descent(est, 0.12, t_end=3.0, range_until=2.0)
    assert est.plane_c_rate == pytest.approx(-0.12, abs=0.03)        # c = -(z + r): falls as z grows
    assert est.plane_at(3.0) - est.plane_c == pytest.approx(est.plane_c_rate * PLANE_EXTRAPOLATE_S)
    rate = est.plane_c_rate
    est.update(AttitudeSample(3.01, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
    est.update(LocalPositionSample(3.01, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)))
    est.update(DistanceSample(3.01, 0.05, 0.0, 100.0))
    assert 3.01 - 2.0 > PLANE_RATE_GAP_S and rate != 0.0
    assert est.plane_c_rate == 0.0 and est.plane_c == pytest.approx(-0.05)
