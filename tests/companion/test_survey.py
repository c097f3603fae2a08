"""companion.estimation.survey: the survey pattern, the position smoothing, the collector, the verdict
(issue 18); the lockstep flights are in tests/test_survey_sitl.py."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.config import load_config
from companion.errors import ConfigError
from companion.estimation.estimator import Estimator, EstimatorConfig, slope_normal_ned
from companion.estimation.plane_fit import RangeRays
from companion.estimation.survey import (SurveyCollector, SurveyConfig, pattern_offset_ne, quat_from_euler,
                                         smooth_position, survey_verdict)
from companion.types import AttitudeSample, DistanceSample, LocalPositionSample


def test_pattern_starts_and_ends_at_the_landing_point_and_reaches_the_radius():
    cfg = SurveyConfig(radius_m=0.6, turns=1.0, speed_m_s=0.5)
    assert cfg.duration_s == pytest.approx(2 * math.pi * 0.6 / 0.5)
    t = np.linspace(-1.0, cfg.duration_s + 1.0, 4001)
    p = np.array([pattern_offset_ne(x, cfg) for x in t])
    r = np.hypot(p[:, 0], p[:, 1])
    assert r[0] == 0.0 and r[-1] == 0.0
    assert r.max() == pytest.approx(0.6, abs=1e-4)
    # at rest at both ends (r and r' vanish): the first / last 0.1 s move < 1 cm
    assert r[(t > 0) & (t < 0.1)].max() < 0.01 and r[(t < cfg.duration_s) & (t > cfg.duration_s - 0.1)].max() < 0.01
    speed = np.hypot(*np.diff(p, axis=0).T) / np.diff(t)
    assert speed.max() < 0.5 * 1.2        # the tangential speed at R plus the radial part
    assert pattern_offset_ne(1.0, SurveyConfig(radius_m=0.0)) == (0.0, 0.0)


def test_smooth_position_averages_white_noise_on_a_smooth_path():
    rng = np.random.default_rng(1)
    t = np.arange(0.0, 6.0, 0.01)                         # 100 Hz LOCAL_POSITION_NED
    truth = np.column_stack([0.5 * np.sin(t), 0.3 * np.cos(0.7 * t), -1.0 + 0.02 * t])
    meas = truth + 0.01 * rng.standard_normal(truth.shape)
    tq = np.arange(0.3, 5.7, 0.02)
    est = smooth_position(t, meas, tq, 0.2)
    true_q = np.column_stack([0.5 * np.sin(tq), 0.3 * np.cos(0.7 * tq), -1.0 + 0.02 * tq])
    rms = float(np.sqrt(np.mean((est - true_q) ** 2)))
    assert rms < 0.004, rms                               # 1 cm white noise: ~2.4 mm expected (41 samples)
    # nothing within reach: NaN
    assert np.isnan(smooth_position(t, meas, np.array([20.0]), 0.2)).all()


def _flat_survey(tilt_deg: float = 10.0, n: int = 400, rng=None) -> tuple[SurveyCollector, np.ndarray]:
    """A collector fed a synthetic survey over a roll slope (straight-down id 0, unknown id 7)."""
    rng = rng or np.random.default_rng(0)
    g = math.tan(math.radians(tilt_deg))          # down = -0.5 + g * east (falls towards east)
    col = SurveyCollector({0: (0.0, 0.0, 0.05)})
    for k in range(n):
        t = 0.02 * k
        ne = (0.5 * math.cos(0.8 * t), 0.5 * math.sin(0.8 * t))
        col.add(LocalPositionSample(t, (ne[0], ne[1], -1.5), (0.0, 0.0, 0.0)))
        col.add(AttitudeSample(t, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
        surf = -0.5 + g * ne[1]
        r = surf - (-1.5 + 0.05) + 0.003 * rng.standard_normal()
        col.add(DistanceSample(t, r, 0.05, 8.0, False, 0, 25))
        col.add(DistanceSample(t, r, 0.05, 8.0, False, 7, 25))
        col.add(DistanceSample(t, math.nan, 0.05, 8.0, True, 0, 25))    # below its minimum: skipped
    n_true = np.array([0.0, g, -1.0]) / math.hypot(g, 1.0)
    return col, n_true


def test_collector_and_verdict_fit_a_synthetic_plane_and_skip_unknown_ids():
    col, n_true = _flat_survey()
    assert col.n_readings == 400 and col.unknown_ids == {7: 400}
    rays = col.rays(0.2)
    cfg = SurveyConfig(prior_bound_deg=5.0, position_std_m=0.0)      # exact positions here
    assert col.group_std_m(cfg) == 0.0 and col.group_std_m(SurveyConfig()) == pytest.approx(
        1.5 * 0.01 / math.sqrt(0.4 * 50), rel=1e-3)                   # 50 Hz positions, +-0.2 s
    res = survey_verdict(rays, cfg, (0.0, 0.0), slope_normal_ned(math.radians(10.0), 0.0),
                         np.random.default_rng(0), group_std_m=col.group_std_m(cfg))
    assert res.ok, res.reason
    err = math.acos(min(1.0, float(np.dot(res.fit.normal_ned, n_true))))
    assert err < 2e-3
    assert res.roll_rad == pytest.approx(math.radians(10.0), abs=2e-3)
    assert abs(res.pitch_rad) < 2e-3
    d = res.to_dict()
    assert d["ok"] and d["refused_reason"] == "" and d["n_readings"] == 400


def test_verdict_refuses_outside_the_prior_bound_steeper_and_uncertain():
    col, _ = _flat_survey(12.0)
    rays = col.rays(0.2)
    level = slope_normal_ned(0.0, 0.0)
    res = survey_verdict(rays, SurveyConfig(prior_bound_deg=5.0, position_std_m=0.0), (0.0, 0.0), level,
                         np.random.default_rng(0))
    assert not res.ok and res.reason.startswith("outside the prior bound: 12.0°")
    res = survey_verdict(rays, SurveyConfig(prior_bound_deg=20.0, max_slope_deg=10.0, position_std_m=0.0),
                         (0.0, 0.0), level, np.random.default_rng(0))
    assert not res.ok and res.reason.startswith("steeper than max: 12.0°")
    res = survey_verdict(rays, SurveyConfig(prior_bound_deg=20.0, max_normal_std_rad=1e-5), (0.0, 0.0), level,
                         np.random.default_rng(0))
    assert not res.ok and res.reason.startswith("too uncertain")
    empty = RangeRays(np.zeros((0, 3)), np.zeros((0, 4)), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0))
    res = survey_verdict(empty, SurveyConfig(), (0.0, 0.0), level, np.random.default_rng(0))
    assert not res.ok and res.reason == "too few valid readings"


def test_quat_from_euler_matches_the_estimators_dcm():
    from companion.estimation.estimator import euler_to_dcm
    from companion.estimation.plane_fit import rotate_frd_to_ned
    r, p, y = 0.3, -0.2, 1.1
    q = np.array([quat_from_euler(r, p, y)])
    dcm = np.array(euler_to_dcm(r, p, y))
    for v in np.eye(3):
        assert np.allclose(rotate_frd_to_ned(q, v[None, :])[0], dcm @ v, atol=1e-12)


def test_estimator_fuses_one_downward_rangefinder_and_restarts_on_the_surveyed_plane():
    est = Estimator(EstimatorConfig())
    est.update(AttitudeSample(1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
    est.update(LocalPositionSample(1.0, (0.0, 0.0, -1.0), (0.0, 0.0, 0.0)))
    assert est.update(DistanceSample(1.0, 0.95, 0.05, 8.0, False, 3, 25))
    assert est.range_id == 3
    assert not est.update(DistanceSample(1.01, 0.50, 0.05, 8.0, False, 4, 25))      # another id
    assert not est.update(DistanceSample(1.02, 0.50, 0.05, 8.0, False, 3, 100, (1.0, 0.0, 0.0, 0.0)))
    assert est.rng.distance_m == 0.95 and sum(est.rejected.values()) == 0
    assert est.ready() and est.estimate().height_m == pytest.approx(1.0)
    est.freeze_plane = True
    assert est.update(DistanceSample(1.1, 0.60, 0.05, 8.0, False, 3, 25))          # accepted, not fused
    assert est.plane_c == pytest.approx(0.0)
    # the survey's plane through (0, 0, 0) (n . x = 0): ready at once, the last (0.60 m) reading
    # does not decide it
    est.set_slope(math.radians(10.0), 0.0, offset_m=0.0)
    assert est.ready()
    assert est.estimate().height_m == pytest.approx(1.0, abs=1e-9)


def test_config_slope_source_and_survey_keys_are_validated():
    assert load_config().slope.source == "given"
    assert load_config(None, {"slope.source": "auto"}).slope.source == "auto"
    with pytest.raises(ConfigError, match="slope.source"):
        load_config(None, {"slope.source": "measured"})
    with pytest.raises(ConfigError, match="survey.radius_m"):
        load_config(None, {"survey.radius_m": -1.0})
    cfg = load_config(None, {"survey.rangefinders": [[1, 0.1, 0.0, 0.05], [2, -0.1, 0.0, 0.05]]})
    assert cfg.survey.rangefinders == ((1.0, 0.1, 0.0, 0.05), (2.0, -0.1, 0.0, 0.05))
    with pytest.raises(ConfigError, match="ids must be unique"):
        load_config(None, {"survey.rangefinders": [[1, 0.1, 0.0, 0.05], [1, -0.1, 0.0, 0.05]]})
    with pytest.raises(ConfigError, match="survey.rangefinders"):
        load_config(None, {"survey.rangefinders": [[1.5, 0.1, 0.0, 0.05]]})
    with pytest.raises(ConfigError, match="estimator.rangefinder_id"):
        load_config(None, {"estimator.rangefinder_id": 300})


def test_fly_and_demo_take_slope_auto():
    from companion.cli import build_parser, load_cfg
    ap = build_parser()
    for cmd in (["fly"], ["demo"]):
        args = ap.parse_args(cmd + ["--slope", "auto", "--slope-roll-deg", "12"])
        cfg = load_cfg(args)
        assert cfg.slope.source == "auto" and cfg.slope.roll_deg == 12.0
        assert load_cfg(ap.parse_args(cmd)).slope.source == "given"
