"""Lateral mode (issue 7): thrust-direction model, coupled discretisation, LTV LQT, planner, hold,
and the closed loop on a small plant with horizontal motion over a slope."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import scipy.linalg
from numpy.testing import assert_allclose

from ctrl_helpers import DT
from lateral_helpers import G, SlopePlant, rot_zyx
from companion.controller.config import ControllerConfig, LateralConfig, default_config, paper_vehicle
from companion.controller.lateral import (
    LateralGeometry,
    _simulate,
    accel_and_slope,
    continuous_coupled,
    discretise_coupled,
    plan_axis,
    plan_lateral,
)
from companion.controller.lqt import (
    stationary_disturbance_law,
    sweep,
    sweep_ltv,
    sweep_ltv_batch,
)
from companion.controller.models import discretize_zoh, rate_interface_models
from companion.controller.pipeline import LATERAL_AXES, LATERAL_DIAG_FIELDS, Controller
from companion.controller.reference import GearGeometry, Slope
from companion.errors import ConfigError
from companion.types import RateThrustSetpoint, StateEstimate

GEAR = GearGeometry(((0.2, 0.0, 0.15), (0.0, 0.2, 0.15), (-0.2, 0.0, 0.15), (0.0, -0.2, 0.15)))


def lateral_config(**lat) -> ControllerConfig:
    """Lateral mode for :class:`SlopePlant`: its rate loop is a plain first-order lag (no dead time)
    and it has no drag unless asked."""
    kw = dict(rate_tau_s=None, rate_delay_s=0.0, drag_1_s=0.0)
    kw.update(lat)
    return default_config(paper_vehicle(), lateral=LateralConfig(**kw))


# ----------------------------------------------------------------------------- config
def test_lateral_config_defaults_validate_and_reject_bad_values() -> None:
    cfg = default_config()
    assert cfg.lateral_enabled is True and isinstance(cfg.lateral, LateralConfig)
    for bad in (dict(q_pos_1_m2_s=-1.0), dict(match_window_s=0.0), dict(rc_order=3), dict(rc_order=True),
                dict(att_rc_f_rad_s=0.0), dict(att_rc_f_rad_s=-30.0),
                dict(rate_tau_s=(0.05,)), dict(max_excursion_m=math.nan), dict(thrust_gain_from_hover=1)):
        with pytest.raises((ConfigError, ValueError)):
            LateralConfig(**bad)
    with pytest.raises(ConfigError):
        default_config(lateral_enabled=1)
    with pytest.raises(ConfigError):
        default_config(lateral="yes")


def test_lateral_switch_from_the_app_config() -> None:
    """``--no-lateral`` maps to ``controller.lateral_enabled=false``; nested keys load from TOML."""
    from companion.config import load_config, to_toml
    cfg = load_config(None, {"controller.lateral_enabled": False, "controller.lateral.max_excursion_m": 0.6})
    assert cfg.controller.lateral_enabled is False
    assert cfg.controller.lateral.max_excursion_m == 0.6
    assert "[controller.lateral]" in to_toml(cfg)


# ----------------------------------------------------------------------------- physics
@pytest.mark.parametrize("roll,pitch", [(0.1, -0.05), (-0.4, 0.2), (0.35, 0.0)])
def test_accel_model_is_the_thrust_direction_at_level_compensation(roll: float, pitch: float) -> None:
    """a_h = G (-z_b,h / z_b,d) at yaw = psi_t, and its angle derivatives (finite differences)."""
    zb = rot_zyx(roll, pitch, 0.0)[:, 2]
    a_r, da_r = accel_and_slope("right", np.array([roll]), np.array([pitch]))
    a_f, da_f = accel_and_slope("forward", np.array([pitch]), np.array([roll]))
    assert a_r[0] == pytest.approx(-zb[1] / zb[2], rel=1e-12)
    assert a_f[0] == pytest.approx(-zb[0] / zb[2], rel=1e-12)
    h = 1e-6
    num_r = (accel_and_slope("right", np.array([roll + h]), np.array([pitch]))[0]
             - accel_and_slope("right", np.array([roll - h]), np.array([pitch]))[0]) / (2 * h)
    num_f = (accel_and_slope("forward", np.array([pitch + h]), np.array([roll]))[0]
             - accel_and_slope("forward", np.array([pitch - h]), np.array([roll]))[0]) / (2 * h)
    assert da_r[0] == pytest.approx(num_r[0], rel=1e-7)
    assert da_f[0] == pytest.approx(num_f[0], rel=1e-7)


@pytest.mark.parametrize("b", [0.0, 9.80665, -3.2, 14.0])
def test_coupled_discretisation_is_exactly_affine_in_the_coupling(b: float) -> None:
    disc = discretise_coupled(DT, 0.05, 0.19)
    a, bb = continuous_coupled(b, 0.05, 0.19)
    m = np.zeros((6, 6))
    m[:5, :5] = a
    m[:5, 5:] = bb
    e = scipy.linalg.expm(m * DT)
    assert_allclose(disc.ad(b), e[:5, :5], rtol=0, atol=1e-14)
    assert_allclose(disc.bd(b), e[:5, 5], rtol=0, atol=1e-14)


def test_touchdown_targets_put_the_com_projection_on_the_point_and_no_along_slope_speed() -> None:
    sl = math.radians(20.0)
    geo = LateralGeometry.from_slope(sl, 0.0, 0.0, 0.12)
    (pf, pr), (vf, vr) = geo.targets(0.12)
    n = np.array(geo.n_up)
    assert pf == pytest.approx(0.0, abs=1e-15) and pr == pytest.approx(0.12 * math.sin(sl))
    # CoM at p* with its normal distance 0.12 projects (along n) onto the landing point
    p = np.array([pf, pr, 0.0]) + 0.12 * np.array([0.0, 0.0, n[2]]) * 0  # horizontal part only
    q = p[:2] - 0.12 * n[:2]
    assert np.hypot(*q) == pytest.approx(0.0, abs=1e-15)
    # velocity along the normal, descending the altitude at 0.12 m/s
    v = -(0.12 / abs(n[2])) * n
    assert (vf, vr) == pytest.approx((v[0], v[1]))
    assert v[2] == pytest.approx(0.12)
    # moving downhill (east on a roll slope) raises the height above the slope
    assert geo.height_offset(np.array([0.0]), np.array([pr + 0.1]), (pf, pr))[0] == pytest.approx(0.1 * math.tan(sl))


# ----------------------------------------------------------------------------- LQT
def test_ltv_sweep_equals_the_paper_sweep_on_a_time_invariant_model() -> None:
    """sweep_ltv with a state reference that is C^+ y_ref, no input reference and the paper's
    weights (Qd = C'Q1C dt, S = C'S1C) is the paper's LQT; the batched version equals both."""
    dm = discretize_zoh(rate_interface_models(paper_vehicle())["roll"], DT)
    n = 400
    y = np.sin(np.arange(n + 1) * DT * 3.0) * 0.2
    plan = sweep(dm, 128.0, 400.0, 1.0, y, 0.0)
    c = dm.c
    xr = (np.linalg.pinv(c) @ y[None]).T
    q = np.repeat((c.T @ c * 128.0 * DT)[None], n, axis=0)
    gains, ff, _ = sweep_ltv(np.repeat(dm.ad[None], n, 0), np.repeat(dm.bd[None], n, 0), q, np.array([[DT]]),
                             c.T @ c * 400.0, xr, np.zeros((n, 1)))
    assert_allclose(gains, plan.gains[1:-1], rtol=1e-10, atol=1e-12)
    assert_allclose(ff, plan.ff[1:-1], rtol=1e-10, atol=1e-12)
    gb, fb = sweep_ltv_batch(np.repeat(dm.ad[None, None], n, 1), np.repeat(dm.bd[None, None, :, 0], n, 1), q[None],
                             np.array([DT]), (c.T @ c * 400.0)[None], xr[None], np.zeros((1, n)), np.zeros((1, n, 2)))
    assert_allclose(gb[0], gains[:, 0], rtol=1e-12, atol=1e-14)
    assert_allclose(fb[0], ff[:, 0], rtol=1e-12, atol=1e-14)


def test_ltv_sweep_follows_a_consistent_reference_exactly() -> None:
    """If (x_ref, u_ref) satisfies the (time-varying, affine) model, the law is u = u_ref - K (x - x_ref)."""
    rng = np.random.default_rng(0)
    disc = discretise_coupled(DT, 0.05, 0.1)
    n = 300
    b = 9.8 + rng.normal(size=n)
    ad = disc.ad0[None] + b[:, None, None] * disc.ad1[None]
    bd = (disc.bd0[None] + b[:, None] * disc.bd1[None])[:, :, None]
    c = rng.normal(size=(n, 5)) * 1e-3
    c[:, 4] = 0.0
    u = rng.normal(size=(n, 1))
    x = np.zeros((n + 1, 5))
    x[0] = rng.normal(size=5)
    for k in range(n):
        x[k + 1] = ad[k] @ x[k] + bd[k] @ u[k] + c[k]
    q = np.repeat(np.diag([4.0, 1.0, 10.0, 0.1, 0.0])[None] * DT, n, 0)
    gains, ff, _ = sweep_ltv(ad, bd, q, np.array([[DT]]), np.diag([100.0, 10.0, 100.0, 1.0, 0.0]), x, u, c)
    assert_allclose(ff[:, 0], u[:, 0] + np.einsum("ki,ki->k", gains[:, 0], x[:-1]), rtol=1e-8, atol=1e-9)


def test_stationary_disturbance_feedforward_is_the_long_horizon_limit() -> None:
    """K_d = M^-1 B'(I - (A - BK)')^-1 P E equals the first gain of a long sweep with d as a state."""
    disc = discretise_coupled(DT, 0.05, 0.19)
    ad, bd = disc.ad(G), disc.bd(G)
    q = np.diag([4.0, 2.0, 10.0, 0.1]) * DT
    k, kd, _ = stationary_disturbance_law(ad[:4, :4], bd[:4].reshape(4, 1), ad[:4, 4:5], q, np.array([[DT]]))
    n = 6000
    qa = np.zeros((5, 5))
    qa[:4, :4] = q
    gains, _, _ = sweep_ltv(np.repeat(ad[None], n, 0), np.repeat(bd[None, :, None], n, 0), np.repeat(qa[None], n, 0),
                            np.array([[DT]]), np.zeros((5, 5)), np.zeros((n + 1, 5)), np.zeros((n, 1)))
    assert_allclose(gains[0, 0, :4], k[0], rtol=1e-6)
    assert gains[0, 0, 4] == pytest.approx(kd[0, 0], rel=1e-6)


# ----------------------------------------------------------------------------- planner
@pytest.mark.parametrize("slope_deg", [10.0, 20.0])
def test_plan_meets_touchdown_constraints_on_the_nonlinear_model(slope_deg: float) -> None:
    """Counter-roll, then the slope attitude held over the window, arriving at the point with the
    along-slope speed zero: residual ~0 on the nonlinear model; uphill speed at the match
    ~ g sin(slope) * window (pitfall 13)."""
    sl = math.radians(slope_deg)
    n, dt, win = 1000, DT, 0.15
    geo = LateralGeometry.from_slope(sl, 0.0, 0.0, 0.15)
    disc = discretise_coupled(dt, 0.05, 0.0)
    (_, pr), (_, vr) = geo.targets(0.12)
    km = n - int(round(win / dt))
    pl = plan_axis("right", disc, np.full(n, G), np.zeros(n + 1), [0, 0, 0, 0, 0], sl, pr, vr, km, km - 625,
                   excursion_weight=30.0)
    assert np.max(np.abs(pl.residual[:4])) < 1e-9
    x = pl.x
    assert_allclose(x[km:, 2], sl, atol=1e-9)                 # attitude matched over the window
    assert np.min(x[:, 2]) < -0.1                             # the counter-roll
    assert x[km, 1] == pytest.approx(vr - G * math.tan(sl) * win, rel=0.02)
    x2, _, _ = _simulate(disc, np.full(n, G), "right", np.zeros(n + 1), np.zeros(5), pl.u)
    assert_allclose(x2, x, atol=1e-12)                        # the stored plan is the model's trajectory


def test_plan_on_the_continuous_plant_lands_on_the_spot() -> None:
    """The plan's rate commands flown open loop on the continuous nonlinear model (rate lag, thrust
    along body -z, altitude held) reach the target: the discretisation is not hiding anything."""
    sl = math.radians(10.0)
    n, dt, tau = 1000, DT, 0.05
    geo = LateralGeometry.from_slope(sl, 0.0, 0.0, 0.15)
    disc = discretise_coupled(dt, tau, 0.0)
    (_, pr), (_, vr) = geo.targets(0.0)
    km = n - int(round(0.15 / dt))
    pl = plan_axis("right", disc, np.full(n, G), np.zeros(n + 1), [0, 0, 0, 0, 0], sl, pr, vr, km, km - 625,
                   excursion_weight=30.0)
    sub = 50
    h = dt / sub
    e = v = ang = rate = 0.0
    for k in range(n):
        for _ in range(sub):
            acc = G * math.tan(ang)
            e += h * v + 0.5 * h * h * acc
            v += h * acc
            ang += h * rate
            rate += h * (pl.u[k] - rate) / tau
    assert e == pytest.approx(pr, abs=2e-4)
    assert v == pytest.approx(vr, abs=2e-3)
    assert ang == pytest.approx(sl, abs=1e-4)


def test_rotor_limit_search_lengthens_or_reports() -> None:
    sl = math.radians(10.0)
    geo = LateralGeometry.from_slope(sl, 0.0, 0.0, 0.15)
    discs = {ax: discretise_coupled(DT, 0.05, 0.0) for ax in LATERAL_AXES}
    x0 = {ax: (0.0, 0.0, 0.0, 0.0, 0.0) for ax in LATERAL_AXES}
    kw = dict(dt_s=DT, match_window_s=0.15, thrust_limit=0.87, hover_eff=0.5, g=G, iterations=6, excursion_weight=30.0,
              max_excursion_m=1.0)
    easy = plan_lateral(geo, discs, np.full(1000, G), 0.12, x0, maneuver_s=2.5, max_accel=8.0, **kw)
    assert easy.feasible and easy.peak_accel_rad_s2 <= 8.0 and easy.excursion_m <= 1.0
    hard = plan_lateral(geo, discs, np.full(1000, G), 0.12, x0, maneuver_s=0.6, max_accel=4.0, **kw)
    assert hard.maneuver_s > 0.6                              # lengthened for the rotor limit
    assert hard.feasible == (hard.peak_accel_rad_s2 <= 4.0 and hard.excursion_m <= 1.0)


# ----------------------------------------------------------------------------- controller
def _est(h=1.0, roll=0.0, pitch=0.0, pos=(0.0, 0.0, 0.0), vel=(0.0, 0.0, 0.0), t=0.0) -> StateEstimate:
    return StateEstimate(t, h, 0.0, roll, pitch, 0.0, (0.0, 0.0, 0.0), pos, vel)


def test_paper_mode_ignores_the_horizontal_estimates() -> None:
    """lateral_enabled False: pos/vel never enter (bit-identical setpoints and diagnostics)."""
    rng = np.random.default_rng(3)
    cfg = default_config(paper_vehicle(), lateral_enabled=False)
    a = Controller(cfg, Slope(math.radians(10)), GEAR)
    b = Controller(cfg, Slope(math.radians(10)), GEAR)
    for k in range(400):
        e = _est(h=1.0 - 0.0005 * k, roll=0.001 * math.sin(k * 0.1), t=k * DT)
        e2 = dataclasses.replace(e, pos_ned_m=tuple(rng.normal(size=3)), vel_ned_m_s=tuple(rng.normal(size=3)))
        if k == 50:
            a.plan(e, k * DT)
            b.plan(e2, k * DT)
        sa, da = a.step(e, k * DT)
        sb, db = b.step(e2, k * DT)
        assert sa == sb and da == db
        assert da.lateral is None


def test_lateral_hold_keeps_the_landing_point_and_leans_into_wind() -> None:
    """Before a plan: stationary position hold at the landing point; a constant wind acceleration is
    estimated by the lateral RC and fed forward (the vehicle leans into it and stays put)."""
    cfg = lateral_config()
    ctrl = Controller(cfg, Slope(math.radians(10)), GEAR)
    plant = SlopePlant(slope_roll_deg=10.0, hover_true=0.5, wind_acc_ne=(0.3, -0.2))
    for k in range(2500):
        sp, d = ctrl.step(plant.estimate(), k * DT)
        plant.advance(sp)
    assert np.hypot(plant.pos[0], plant.pos[1]) < 0.01
    assert plant.att[1] == pytest.approx(math.atan(0.3 / G), abs=3e-3)       # nose up against the northward push
    assert plant.att[0] == pytest.approx(math.atan(0.2 / G), abs=3e-3)       # roll against the westward push
    flat = d.as_dict()
    assert flat["lateral.forward.dist_acc"] == pytest.approx(0.3, abs=0.02)
    assert flat["lateral.right.dist_acc"] == pytest.approx(-0.2, abs=0.02)
    assert set(f"lateral.{ax}.{nm}" for ax in LATERAL_AXES for nm in LATERAL_DIAG_FIELDS) <= set(flat)


def _land(cfg: ControllerConfig, plant: SlopePlant, slope: Slope, n_hover: int = 500):
    ctrl = Controller(cfg, slope, GEAR)
    sps = []
    for k in range(n_hover):
        sp, _ = ctrl.step(plant.estimate(), k * DT)
        plant.advance(sp)
    plan = ctrl.plan(plant.estimate(), n_hover * DT)
    k = n_hover
    while plant.touchdown is None and k < n_hover + 1200:
        sp, _ = ctrl.step(plant.estimate(), k * DT)
        sps.append(sp)
        plant.advance(sp)
        k += 1
    return ctrl, plan, sps


@pytest.mark.parametrize("slope_deg", [10.0, 20.0])
def test_lateral_closed_loop_lands_on_the_spot_still_and_aligned(slope_deg: float) -> None:
    """10 % hover-thrust error, 10 ms latency, first-order rate loop: the planned counter-roll
    approach touches down on the landing point, still along the slope, gear parallel, at tf."""
    slope = Slope(math.radians(slope_deg))
    plant = SlopePlant(slope_roll_deg=slope_deg, hover_true=0.55)
    ctrl, plan, sps = _land(lateral_config(), plant, slope)
    td = plant.touchdown
    assert td is not None
    assert plan.lateral_plan.feasible or slope_deg > 15.0     # 20 deg: at the rotor/excursion limits
    assert abs(td["time_s"] - plan.tf_s) < 0.02
    assert td["landing_point_error_m"] < 0.005
    assert td["tangential_speed_mps"] < 0.05
    assert td["attitude_error_rad"] < 3e-3
    assert td["normal_speed_mps"] < 0.3
    assert plan.reference.evaluate(plan.t0_s)[0][0, 0] == pytest.approx(1.0, abs=0.01)   # starts where it is
    assert plan.clearance.min_before_match_m >= ctrl.config.clearance_margin_m
    lim = ctrl.config.limits
    assert all(sp.is_finite() and lim.thrust_min_norm <= sp.thrust_norm <= lim.thrust_max_norm for sp in sps)


def test_lateral_mode_beats_the_paper_mode_on_the_same_plant() -> None:
    slope = Slope(math.radians(10.0))
    out = {}
    for lateral in (True, False):
        plant = SlopePlant(slope_roll_deg=10.0, hover_true=0.55)
        cfg = lateral_config() if lateral else default_config(paper_vehicle(), lateral_enabled=False)
        _land(cfg, plant, slope)
        out[lateral] = plant.touchdown
    assert out[True]["landing_point_error_m"] < 0.1 * out[False]["landing_point_error_m"]
    assert out[True]["tangential_speed_mps"] < 0.2 * out[False]["tangential_speed_mps"]


def test_lateral_step_is_deterministic_and_survives_bad_estimates() -> None:
    runs = []
    for _ in range(2):
        rng = np.random.default_rng(7)
        ctrl = Controller(lateral_config(), Slope(math.radians(15)), GEAR)
        plant = SlopePlant(slope_roll_deg=15.0, hover_true=0.52, wind_acc_ne=(0.2, 0.0))
        sps, diags = [], []
        for k in range(1100):
            e = plant.estimate()
            u = rng.random()
            if u < 0.05:
                e = dataclasses.replace(e, pos_ned_m=(math.nan, 0.0, 0.0))
            elif u < 0.08:
                e = dataclasses.replace(e, valid=False)
            if k == 250:
                ctrl.plan(plant.estimate(), k * DT)
            sp, d = ctrl.step(e, k * DT)
            assert sp.is_finite()
            assert all(math.isfinite(v) for v in d.lateral)
            sps.append(sp)
            diags.append(d)
            plant.advance(sp)
        runs.append((sps, diags))
    assert runs[0][0] == runs[1][0]
    assert runs[0][1] == runs[1][1]


def test_predictions_after_planning_are_near_the_targets() -> None:
    ctrl = Controller(lateral_config(), Slope(math.radians(10)), GEAR)
    plant = SlopePlant(slope_roll_deg=10.0, hover_true=0.5)
    for k in range(100):
        sp, _ = ctrl.step(plant.estimate(), k * DT)
        plant.advance(sp)
    ctrl.plan(plant.estimate(), 100 * DT)
    ctrl.step(plant.estimate(), 100 * DT)
    err = ctrl.predicted_touchdown_error()
    lat = ctrl.lateral_touchdown_prediction()
    assert err is not None and abs(err[1]) < 5e-3
    assert lat is not None and all(abs(p) < 5e-3 and abs(v) < 0.05 for p, v in lat.values())


# ----------------------------------------------------------------------------- building blocks
def test_rc_of_higher_filter_order_matches_its_continuous_filter() -> None:
    """The lateral RC (velocity channel v' = -c v + u + delta, filter (f/(s+f))^2): the discrete
    realisation matches G_vy = -F (s + c), G_vu = F at low frequency, and it is strictly proper in y
    (white velocity noise is not passed at full gain)."""
    from companion.controller.models import LinearModel
    from companion.controller.robust import design_rc, rc_continuous_response, rc_frequency_response
    model = LinearModel(np.array([[-0.19]]), np.array([[1.0]]), np.array([[1.0]]))
    rc = design_rc(model, 3.0, DT, order=2)
    assert rc.order == 2 and rc.d_y == 0.0
    w = np.array([0.3, 1.0, 3.0])
    hy, hu = rc_frequency_response(rc, w)
    cy, cu = rc_continuous_response(rc, w)
    assert_allclose(hy, cy, rtol=2e-3)
    assert_allclose(hu, cu, rtol=2e-2)          # ZOH on u: half a period of delay (w dt / 2)
    with pytest.raises(ConfigError):
        design_rc(rate_interface_models(paper_vehicle())["roll"], 30.0, DT, order=1)


def test_sampled_and_offset_segments_evaluate_their_parts() -> None:
    from companion.controller.reference import OffsetSegment, SampledSegment, SigmoidSegment
    t = 1.0 + DT * np.arange(501)
    vals = 0.3 * np.sin(2.0 * (t - 1.0))
    seg = SampledSegment(1.0, DT, vals)
    y, dy, ddy = seg.evaluate(np.array([0.5, 1.5, 3.5]))
    assert y[0] == vals[0] and y[2] == vals[-1] and dy[0] == 0.0 and dy[2] == 0.0
    assert y[1] == pytest.approx(0.3 * math.sin(1.0), abs=1e-9)
    assert dy[1] == pytest.approx(0.6 * math.cos(1.0), rel=1e-4)
    assert ddy[1] == pytest.approx(-1.2 * math.sin(1.0), rel=1e-3)
    base = SigmoidSegment(1.0, 0.2, 1.0, 3.0, 5.0, 0.0)
    off = OffsetSegment(base, seg)
    assert off.y0 == pytest.approx(1.0 + vals[0]) and off.yd == pytest.approx(0.2 + vals[-1])
    yo, _, _ = off.evaluate(np.array([2.0]))
    assert yo[0] == pytest.approx(base.evaluate(2.0)[0][0] + seg.evaluate(2.0)[0][0])
    with pytest.raises(ConfigError):
        SampledSegment(0.0, DT, np.array([1.0, math.nan]))


def test_rewarm_restarts_filters_wound_up_by_ignored_setpoints() -> None:
    """Before OFFBOARD PX4 flies and ignores the setpoints: in wind the lateral hold keeps asking for
    attitude and the attitude RC winds up (to the rate limit). rewarm() restarts the filters from the
    plant as it is (delta_hat = 0, plan/hold kept): the hold then brakes and returns with a smaller
    attitude excursion than with the wound-up RC, and the wind estimate converges again."""
    out = {}
    for rewarm in (True, False):
        # the channels' RC bandwidth (30 rad/s): a faster attitude RC unwinds by itself sooner, which
        # hides what rewarm() is for (the comparison below)
        ctrl = Controller(lateral_config(att_rc_f_rad_s=None), Slope(math.radians(10)), GEAR)
        plant = SlopePlant(slope_roll_deg=10.0, hover_true=0.5, wind_acc_ne=(0.3, 0.0))
        hover = RateThrustSetpoint(0.0, 0.0, 0.0, 0.5)
        for k in range(400):                     # "PX4" flies: the plant gets a fixed level hover
            _, d = ctrl.step(plant.estimate(), k * DT)
            plant.advance(hover)
        assert abs(d.delta_hat[2]) > 1.0         # pitch RC wound up against an unresponsive plant
        if rewarm:
            ctrl.rewarm(plant.estimate())
            _, d0 = ctrl.step(plant.estimate(), 400 * DT)
            assert abs(d0.delta_hat[2]) < 0.05 and abs(d0.lateral[2]) < 0.05
        pitch_max = 0.0
        for k in range(401, 1600):
            sp, d = ctrl.step(plant.estimate(), k * DT)
            plant.advance(sp)
            pitch_max = max(pitch_max, abs(plant.att[1]))
        assert np.hypot(plant.pos[0], plant.pos[1]) < 0.01
        assert d.lateral[2] == pytest.approx(0.3, abs=0.03)
        out[rewarm] = pitch_max
    assert out[True] < 0.75 * out[False]
    with pytest.raises(ValueError):
        ctrl.rewarm(dataclasses.replace(plant.estimate(), valid=False))


# ----------------------------------------------------------------------------- correction tilt budget
def _closed_loop_peak(m: np.ndarray, k: int, e: np.ndarray) -> float:
    """Largest |angle| after a deviation ``e`` at step ``k`` under ``x' = m[j] x`` (brute force)."""
    x, peak = e.copy(), 0.0
    for j in range(k, m.shape[0]):
        x = m[j] @ x
        peak = max(peak, abs(x[2]))
    return peak


def test_correction_tilt_is_the_laws_own_closed_loop_peak() -> None:
    """On a landing plan's law: the tilt per unit position / velocity deviation equals the peak of
    the linearised closed loop from that step (exact at the block starts, interpolated between),
    and it grows toward the correction deadline (what makes late corrections steep)."""
    from companion.controller.lateral import correction_tilt
    ctrl = Controller(lateral_config(), Slope(math.radians(10)), GEAR)
    plant = SlopePlant(slope_roll_deg=10.0, hover_true=0.5)
    for k in range(100):
        sp, _ = ctrl.step(plant.estimate(), k * DT)
        plant.advance(sp)
    plan = ctrl.plan(plant.estimate(), 100 * DT)
    law = plan.lateral[1]                      # the right axis (roll)
    ap = law.plan
    disc = ctrl.lateral_discrete["right"]
    gains = law.gains[1:-1]
    ad = disc.ad0[None] + ap.b[:, None, None] * disc.ad1[None]
    bd = disc.bd0[None] + ap.b[:, None] * disc.bd1[None]
    m = ad[:, :4, :4] - bd[:, :4, None] * gains[:, None, :4]
    tp, tv = correction_tilt(ad[None], bd[None], gains[None])
    assert_allclose(tp[0], law.tilt_per_pos[1:-1])
    assert_allclose(tv[0], law.tilt_per_vel[1:-1])
    for k in (0, 250, 500, 700, 800):         # block starts (every 5 steps)
        assert tp[0, k] == pytest.approx(_closed_loop_peak(m, k, np.array([1.0, 0, 0, 0])), rel=1e-9)
        assert tv[0, k] == pytest.approx(_closed_loop_peak(m, k, np.array([0, 1.0, 0, 0])), rel=1e-9)
    k_corr = ap.k_match - int(round(ctrl.config.lateral.correction_deadline_s / DT))
    assert tp[0, k_corr - 50] > 5 * tp[0, 0]   # 0.2 s before the deadline: several times the start's
    assert np.all(tp[0, ap.k_match:] < 1e-6)   # no position weight after the match: nothing to correct
    assert law.tilt_per_pos[0] == 0.0 and law.tilt_per_pos[-1] == 0.0


def test_correction_scale_keeps_the_commanded_tilt_within_the_budget() -> None:
    from companion.controller.lateral import correction_scale
    assert correction_scale(2.0, 1.0, 0.01, 0.01, 0.07) == 1.0
    s = correction_scale(2.0, 1.0, -0.3, 0.2, 0.07)
    assert s == pytest.approx(0.07 / 0.8)
    assert s * (2.0 * 0.3 + 1.0 * 0.2) == pytest.approx(0.07)


def test_lateral_config_tilt_budget_validates() -> None:
    assert LateralConfig().max_correction_tilt_rad == pytest.approx(0.07)
    assert LateralConfig(max_correction_tilt_rad=math.inf).max_correction_tilt_rad == math.inf
    for bad in (0.0, -0.1, math.nan, "x", True):
        with pytest.raises(ConfigError, match="max_correction_tilt_rad"):
            LateralConfig(max_correction_tilt_rad=bad)


def _land_with_position_jump(budget: float, jump_m: float, t_jump_s: float):
    """The closed loop of :func:`_land` on 10 deg, the estimated position jumping ``jump_m`` to the
    right at ``t0 + t_jump_s`` (PX4's EKF re-converging on its GNSS position): the largest roll
    deviation from the reference over the landing and the touchdown."""
    slope = Slope(math.radians(10.0))
    plant = SlopePlant(slope_roll_deg=10.0, hover_true=0.55)
    ctrl = Controller(lateral_config(max_correction_tilt_rad=budget), slope, GEAR)
    for k in range(500):
        sp, _ = ctrl.step(plant.estimate(), k * DT)
        plant.advance(sp)
    plan = ctrl.plan(plant.estimate(), 500 * DT)
    worst, k = 0.0, 500
    while plant.touchdown is None and k < 1700:
        e = plant.estimate()
        if k * DT >= plan.t0_s + t_jump_s:
            n_, e_, d_ = e.pos_ned_m
            e = dataclasses.replace(e, pos_ned_m=(n_, e_ + jump_m, d_))
        sp, d = ctrl.step(e, k * DT)
        worst = max(worst, abs(d.y[1] - d.y_ref[1]))
        plant.advance(sp)
        k += 1
    return worst, plant.touchdown


def test_tilt_budget_bounds_the_chase_of_a_late_position_error() -> None:
    """A 0.3 m jump of the position estimate 1.2 s before tf: unbounded, the terminal weights chase
    it with 10.6 deg of roll off the reference (0.185 rad); within the 4 deg budget the roll stays
    at it (the governor accepts the rest of the deviation: the landing point gives way), and the
    touchdown is better aligned (5 vs 19 mrad) and as soft."""
    free, td_free = _land_with_position_jump(math.inf, 0.3, 2.8)
    bounded, td = _land_with_position_jump(0.07, 0.3, 2.8)
    assert free > 0.15
    assert bounded < 0.07 + 0.01                         # the budget + the plan's own tracking error
    assert td is not None and td_free is not None
    assert td["attitude_error_rad"] < 0.01 and td["normal_speed_mps"] < 0.3
    assert td["attitude_error_rad"] < td_free["attitude_error_rad"]
    # without a late jump the budget never binds: the same landing bit for bit
    assert _land_with_position_jump(0.07, 0.0, 3.2) == _land_with_position_jump(math.inf, 0.0, 3.2)
