"""companion.goaround: the commit point, the per-tick decision, the climb profile (pure)."""

from __future__ import annotations

import math

import pytest

from companion import goaround as ga
from companion.config import load_config
from companion.errors import ConfigError


def test_climb_accel_is_the_collective_headroom_over_hover():
    # hover 0.5, full 1.0, level: twice the weight -> 1 g up
    assert ga.climb_accel_m_s2(1.0, 0.5, 0.0) == pytest.approx(ga.GRAVITY_M_S2)
    # tilted 60 deg: the vertical part of full thrust is exactly the weight -> no climb
    assert ga.climb_accel_m_s2(1.0, 0.5, math.radians(60.0)) == pytest.approx(0.0, abs=1e-12)
    with pytest.raises(ValueError, match="hover_thrust_norm"):
        ga.climb_accel_m_s2(1.0, 0.0, 0.0)


def test_commit_height_is_lag_travel_plus_braking_distance_plus_clearance():
    # 0.4 m/s for 0.05 s = 0.02 m, then 0.16 / (2 * 4) = 0.02 m of braking, + 0.03 + 0.01
    assert ga.commit_height_m(0.4, 0.05, 4.0, 0.03, 0.01) == pytest.approx(0.08)
    # climbing already: only levelling and margin
    assert ga.commit_height_m(-0.3, 0.05, 4.0, 0.03, 0.01) == pytest.approx(0.04)
    # no headroom: no climb-out is safe anywhere
    assert ga.commit_height_m(0.1, 0.05, 0.0, 0.0, 0.0) == math.inf


def test_commit_point_is_the_first_instant_the_climb_out_no_longer_clears():
    # straight descent at 0.5 m/s from 1 m above touchdown, sampled every 0.01 s
    ts = [0.01 * k for k in range(201)]
    h = [1.1 - 0.5 * t for t in ts]
    v = [0.5] * len(ts)
    c = ga.commit_point(ts, h, v, 0.1, lag_s=0.06, accel_m_s2=5.0, levelling_drop_m=0.02, margin_m=0.03)
    need = 0.5 * 0.06 + 0.25 / 10.0 + 0.02 + 0.03          # 0.105 m
    assert c.above_td_m <= need < c.above_td_m + 0.5 * 0.01 + 1e-12
    assert c.t_s == pytest.approx((1.0 - c.above_td_m) / 0.5)
    # a reference that never gets that low: the commit point is the end of the plan
    c2 = ga.commit_point(ts, [2.0] * len(ts), v, 0.1, 0.06, 5.0, 0.02, 0.03)
    assert c2.t_s == ts[-1]
    with pytest.raises(ValueError, match="equal non-empty"):
        ga.commit_point([0.0, 1.0], [1.0], [0.0, 0.0], 0.1, 0.06, 5.0, 0.0, 0.0)


def test_default_config_commit_point_from_the_default_plan_shape():
    """The default vehicle (hover 0.549, thrust_max 0.95, 10 deg slope, thrust lag 60 ms + one tick):
    commit height at the plan's mid-flare sink of 0.41 m/s, as the lockstep demo's plan has it."""
    cfg = load_config()
    g = cfg.goaround
    tilt = math.radians(10.0)
    a = g.climb_accel_fraction * ga.climb_accel_m_s2(cfg.controller.limits.thrust_max_norm,
                                                      cfg.controller.vehicle.hover_thrust_norm, tilt)
    assert 3.0 < a < 3.7                                  # half of 6.9 m/s^2
    lag = cfg.touchdown.thrust_lag_s + 1.0 / cfg.loop.rate_hz
    h = ga.commit_height_m(0.41, lag, a, cfg.gear.radius_m * math.sin(tilt), g.clearance_margin_m)
    assert 0.10 < h < 0.13


def _approach(**kw):
    base = dict(tracking_fault=None, range_age_s=0.02, range_rejects=0, committing=False)
    base.update(kw)
    return ga.Approach(**base)


def test_assess_goes_around_for_each_reason_and_not_for_a_good_approach():
    cfg = ga.GoAroundConfig()
    assert ga.assess(cfg, _approach()) is None
    assert ga.assess(cfg, _approach(committing=True, normal_speed_m_s=0.15, tangential_speed_m_s=0.03,
                                    landing_point_error_m=0.01)) is None
    assert ga.assess(cfg, _approach(tracking_fault="roll 20°")) == "roll 20°"
    assert "no rangefinder sample for 400 ms" in ga.assess(cfg, _approach(range_age_s=0.4))
    assert "6 rangefinder samples rejected" in ga.assess(cfg, _approach(range_rejects=6))
    # the predicted touchdown is judged only on the committing tick
    assert ga.assess(cfg, _approach(normal_speed_m_s=0.6)) is None
    assert "normal speed 0.60" in ga.assess(cfg, _approach(committing=True, normal_speed_m_s=0.6))
    assert "along the slope 0.70" in ga.assess(cfg, _approach(committing=True, tangential_speed_m_s=0.7))
    assert "0.80 m from the landing point" in ga.assess(cfg, _approach(committing=True, landing_point_error_m=0.8))


@pytest.mark.parametrize("h0,v0,h1", [(0.3, -0.4, 1.0), (0.9, 0.0, 1.0), (0.2, -0.8, 1.5), (1.0, -0.2, 1.0),
                                      (0.95, 0.6, 1.0)])
def test_climb_profile_is_continuous_bounded_and_ends_at_rest(h0, v0, h1):
    a, vmax = 3.0, 0.4
    c = ga.ClimbProfile.plan(2.0, h0, v0, h1, a, vmax)
    assert c.at(2.0) == pytest.approx((h0, min(v0, vmax)))
    dt = 1e-3
    prev_h, prev_v = c.at(2.0)
    k = 1
    while c.t0_s + k * dt <= c.t0_s + c.t_end_s + 0.01:
        h, v = c.at(c.t0_s + k * dt)
        assert abs(v - prev_v) <= a * dt + 1e-9                 # acceleration bounded
        assert abs(h - prev_h) <= max(abs(v), abs(prev_v)) * dt + 1e-9   # height continuous
        assert v <= max(vmax, v0) + 1e-12
        prev_h, prev_v = h, v
        k += 1
    assert c.done(c.t0_s + c.t_end_s)
    end_h, end_v = c.at(c.t0_s + c.t_end_s + 1.0)
    assert end_v == 0.0
    assert end_h == pytest.approx(prev_h, abs=1e-6)
    if v0 <= 0.0 or h1 - h0 >= v0 * v0 / (2 * a):
        assert end_h == pytest.approx(max(h1, h0), abs=1e-9)    # arrives at the start height
    with pytest.raises(ValueError, match="accel"):
        ga.ClimbProfile.plan(0.0, 0.5, 0.0, 1.0, 0.0, 0.4)


def test_goaround_config_rejects_bad_values_naming_the_key():
    assert ga.GoAroundConfig().retries == 2 and not ga.GoAroundConfig(retries=0).enabled
    with pytest.raises(ConfigError, match="goaround.retries"):
        load_config(None, {"goaround.retries": -1})
    with pytest.raises(ConfigError, match="goaround.retries"):
        load_config(None, {"goaround.retries": 1.5})
    with pytest.raises(ConfigError, match="goaround.climb_accel_fraction"):
        load_config(None, {"goaround.climb_accel_fraction": 0.0})
    with pytest.raises(ConfigError, match="goaround.max_range_gap_s"):
        load_config(None, {"goaround.max_range_gap_s": float("nan")})
    assert load_config(None, {"goaround.retries": 0}).goaround.retries == 0


def _controller():
    from companion.core import FlightCore
    return FlightCore(load_config()).controller


def _est(h: float):
    from companion.types import StateEstimate
    return StateEstimate(1.0, h, 0.0, 0.0, 0.0, 0.0, (0.0, 0.0, 0.0), (0.05, -0.02, -h), (0.0, 0.0, 0.0))


def test_controller_retarget_height_is_the_hold_at_that_height_and_leads_a_moving_target():
    est = _est(1.0)
    a, b, c = _controller(), _controller(), _controller()
    for ctl in (a, b, c):
        ctl.step(est, 0.0)                       # warm start, holding here
    a.hold(est, t_s=0.004)
    a.retarget_height(1.3)
    b.hold(_est(1.3), t_s=0.004)                 # the same hold, built from scratch at 1.3 m
    c.hold(est, t_s=0.004)
    c.retarget_height(1.3, 0.4)                  # climbing at 0.4 m/s through 1.3 m
    sa, da = a.step(est, 0.004)
    sb, db = b.step(est, 0.004)
    sc, _ = c.step(est, 0.004)
    assert da.y_ref[0] == db.y_ref[0] == 1.3
    assert sa == sb
    assert sc.thrust_norm > sa.thrust_norm       # the velocity error (0.4 m/s below the target's) adds thrust
    assert a.lateral_tracking() is None          # holding: no plan to track
    from companion.controller.config import PlanError
    a.plan(est, 0.1)
    with pytest.raises(PlanError, match="only while holding"):
        a.retarget_height(1.0)
    lat = a.lateral_tracking()
    assert set(lat) == {"forward", "right"} and all(len(v) == 4 and all(map(math.isfinite, v)) for v in lat.values())
