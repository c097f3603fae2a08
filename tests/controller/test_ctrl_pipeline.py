"""The composed controller: closed loop on a small nonlinear plant, warm start, determinism, robustness."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from ctrl_helpers import DT, QuadPlant, config, gear, slope_deg
from companion.controller.actuation import euler_rates_from_body
from companion.controller.config import PlanError
from companion.controller.observer import observer_step
from companion.controller.pipeline import PHASE_AFTER, PHASE_BEFORE, PHASE_TRACKING, Controller
from companion.controller.robust import rc_step
from companion.types import StateEstimate


def _fly(ctrl: Controller, plant: QuadPlant, n_hover: int = 500, n_land: int = 1001, *, t_start: float = 0.0):
    diags = []
    sps = []
    for k in range(n_hover):
        sp, d = ctrl.step(plant.estimate(), t_start + k * DT)
        plant.advance(sp)
    plan = ctrl.plan(plant.estimate(), t_start + n_hover * DT)
    for k in range(n_hover, n_hover + n_land):
        sp, d = ctrl.step(plant.estimate(), t_start + k * DT)
        diags.append(d)
        sps.append(sp)
        plant.advance(sp)
    return plan, diags, sps


@pytest.mark.parametrize("roll_deg", [10.0, 20.0])
def test_closed_loop_lands_on_slope_and_rc_removes_hover_thrust_error(roll_deg: float) -> None:
    """10 % hover-thrust error (the vehicle is heavier than configured): the RC, warm-started during
    2 s of hover, removes it; without the RC the touchdown height error is centimetres."""
    s = slope_deg(roll_deg)
    errs = {}
    for rc_on in (True, False):
        base = config(rc_enabled=rc_on)
        # this test is about the RC, not the reference shape: it pins the slower attitude window
        # [0.45 T, 0.85 T] it was written with (the default flare is later and faster)
        att = {ch: dataclasses.replace(getattr(base, ch), ref_start_fraction=0.45, ref_end_fraction=0.85,
                                       ref_alpha_1_s=10.0 / (0.4 * base.duration_s), q1=64.0)
               for ch in ("roll", "pitch")}
        ctrl = Controller(dataclasses.replace(base, **att), s, gear())
        plant = QuadPlant(hover_true=0.55)
        plan, diags, sps = _fly(ctrl, plant)
        d = diags[-1]
        assert d.phase == PHASE_AFTER
        assert d.y_ref == pytest.approx((ctrl.touchdown_height_m, s.roll_rad, 0.0, 0.0))
        errs[rc_on] = np.array(d.y) - np.array(d.y_ref)
        assert all(sp.is_finite() for sp in sps)
        if rc_on:
            # delta_hat of the height channel converged during the hover: plant gain 10 % low
            # -> equivalent input disturbance -(hover + u) * 0.1/1.1 ~ -0.05 at hover
            assert d.delta_hat[0] == pytest.approx(-0.05, abs=2e-3)
            y = np.array([dd.y for dd in diags])
            yr = np.array([dd.y_ref for dd in diags])
            assert np.max(np.abs(y[:, 0] - yr[:, 0])) < 0.02      # height tracking, m
            assert np.max(np.abs(y[:, 1] - yr[:, 1])) < 0.02      # roll tracking, rad
    assert abs(errs[True][0]) < 2e-3
    assert abs(errs[True][1]) < 2e-3
    assert abs(errs[False][0]) > 5 * abs(errs[True][0])
    assert abs(errs[False][0]) > 5e-3


def test_rc_disabled_still_estimates_but_does_not_act() -> None:
    ctrl = Controller(config(), slope_deg(10), gear())
    ctrl.rc_enabled = False
    plant = QuadPlant(hover_true=0.55)
    for k in range(300):
        sp, d = ctrl.step(plant.estimate(), k * DT)
        plant.advance(sp)
    assert d.v == (0.0, 0.0, 0.0, 0.0)
    assert d.u_cmd == d.u0
    assert d.delta_hat[0] < -0.01
    assert not d.rc_enabled


def test_step_is_deterministic() -> None:
    runs = []
    for _ in range(2):
        ctrl = Controller(config(), slope_deg(15), gear())
        plant = QuadPlant(hover_true=0.52, a_dist=lambda t: 0.3 * math.sin(3 * t))
        _, diags, sps = _fly(ctrl, plant, n_hover=100, n_land=300)
        runs.append((sps, diags))
    assert runs[0][0] == runs[1][0]          # bit-identical setpoints
    assert runs[0][1] == runs[1][1]          # and diagnostics


def test_fast_kernel_equals_numpy_components() -> None:
    """Re-run the observer and RC with the numpy reference functions on the recorded inputs."""
    cfg = config(latency_s=0.010)
    ctrl = Controller(cfg, slope_deg(10), gear())
    plant = QuadPlant(hover_true=0.53, latency_s=0.010, a_dist=lambda t: 0.2 * math.sin(2 * t))
    ests, diags = [], []
    for k in range(400):
        e = plant.estimate()
        if k == 100:
            ctrl.plan(e, k * DT)
        sp, d = ctrl.step(e, k * DT)
        ests.append(e)
        diags.append(d)
        plant.advance(sp)
    ticks, frac = 2, 0.5
    for ci, name in enumerate(("height", "roll", "pitch", "yaw")):
        obs = ctrl.observers[name]
        rc = ctrl.compensators[name]

        def meas(e: StateEstimate, d) -> tuple[float, float, float]:
            rates = euler_rates_from_body(*e.rates_frd_rad_s, e.roll_rad, e.pitch_rad)
            if ci == 0:
                return e.height_m, e.vz_up_m_s, e.height_m
            pos = d.y[ci]
            return pos, rates[ci - 1], pos

        m0, m1, y0 = meas(ests[0], diags[0])
        x = np.array([m0, m1])
        z = -np.linalg.solve(rc.a, rc.b_y * y0)
        app = [0.0] * (ticks + 2) + [d.u_applied[ci] for d in diags]
        uobs = [0.0] * (ticks + 2) + [d.u_applied[ci] - d.v[ci] for d in diags]
        prev = (m0, m1, y0)
        for k in range(1, 400):
            cur = meas(ests[k], diags[k])
            j = k - 1 + ticks + 2  # index of u[k-1] in the padded lists
            ua = (1 - frac) * app[j - ticks] + frac * app[j - ticks - 1]
            uo = (1 - frac) * uobs[j - ticks] + frac * uobs[j - ticks - 1]
            x = observer_step(obs, x, [uo], [prev[0], prev[1]], [cur[0], cur[1]])
            z, v = rc_step(rc, z, ua, prev[2], cur[2])
            prev = cur
            d = diags[k]
            assert_allclose(x, d.x_bar[2 * ci:2 * ci + 2], rtol=1e-10, atol=1e-12)
            assert v == pytest.approx(-d.delta_hat[ci], rel=1e-9, abs=1e-12)
            i = d.plan_index
            plan = ctrl.current_plan.lqt[ci] if k >= 100 else None
            if plan is not None:
                u0 = float(plan.ff[i, 0] - plan.gains[i, 0] @ x)
                assert u0 == pytest.approx(d.u0[ci], rel=1e-9, abs=1e-12)


def test_hold_before_plan_and_future_t0() -> None:
    ctrl = Controller(config(), slope_deg(10), gear())
    plant = QuadPlant(h0=1.2, yaw0=0.4)
    sp, d = ctrl.step(plant.estimate(), 0.0)
    assert d.phase == PHASE_BEFORE
    assert d.y_ref == pytest.approx((1.2, 0.0, 0.0, 0.4))
    assert ctrl.current_plan is None
    assert ctrl.predicted_touchdown_error() is None
    plant.advance(sp)
    plan = ctrl.plan(plant.estimate(), 1.0)       # transition starts 1 s from now
    assert plan.t0_s == 1.0 and plan.tf_s == pytest.approx(5.0)
    assert plan.clearance.min_clearance_m > 0.0
    for k in range(1, 240):
        sp, d = ctrl.step(plant.estimate(), k * DT)
        plant.advance(sp)
        assert d.phase == PHASE_BEFORE
        assert d.y_ref == plan.reference.y0
    sp, d = ctrl.step(plant.estimate(), 1.0)
    assert d.phase == PHASE_TRACKING and d.plan_index == 1
    sp, d = ctrl.step(plant.estimate(), 100.0)
    assert d.phase == PHASE_AFTER and d.y_ref == plan.reference.yd


def test_invalid_estimates_never_give_nan() -> None:
    ctrl = Controller(config(), slope_deg(10), gear())
    lim = ctrl.config.limits
    bad = StateEstimate(0.0, math.nan, 0.0, 0.0, 0.0, 0.0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    sp, d = ctrl.step(bad, 0.0)             # nothing valid yet: hover thrust, zero rates
    assert sp.is_finite() and not d.estimate_ok and not ctrl.initialised
    assert sp.thrust_norm == pytest.approx(ctrl.config.vehicle.hover_thrust)
    plant = QuadPlant(hover_true=0.55)
    rng = np.random.default_rng(0)
    for k in range(1, 800):
        e = plant.estimate()
        if rng.random() < 0.2:
            e = dataclasses.replace(e, roll_rad=math.inf) if rng.random() < 0.5 else dataclasses.replace(e, valid=False)
        if k == 200:
            ctrl.plan(plant.estimate(), k * DT)
        sp, d = ctrl.step(e, k * DT if k != 300 else math.nan)
        assert sp.is_finite()
        assert lim.thrust_min_norm <= sp.thrust_norm <= lim.thrust_max_norm
        assert all(math.isfinite(v) for v in d.x_bar + d.u0 + d.u_applied)
        plant.advance(sp)
    with pytest.raises(PlanError):
        ctrl.plan(bad, 0.0)


def test_yaw_wraps_continuously_and_turns_to_target() -> None:
    s = slope_deg(10, 0.0, yaw_rad=math.pi - 0.05)
    ctrl = Controller(config(), s, gear())
    plant = QuadPlant(yaw0=-math.pi + 0.05)   # 0.1 rad away across the +-pi cut
    plan, diags, _ = _fly(ctrl, plant, n_hover=50)
    assert plan.reference.yd[3] == pytest.approx(-math.pi - 0.05)
    yaw = np.array([d.y[3] for d in diags])
    assert np.max(np.abs(np.diff(yaw))) < 0.01
    assert yaw[-1] == pytest.approx(-math.pi - 0.05, abs=2e-3)


def test_predicted_touchdown_error_and_diagnostics_dict() -> None:
    ctrl = Controller(config(), slope_deg(10), gear())
    plant = QuadPlant()
    for k in range(10):
        sp, d = ctrl.step(plant.estimate(), k * DT)
        plant.advance(sp)
    ctrl.plan(plant.estimate(), 10 * DT)
    sp, d = ctrl.step(plant.estimate(), 10 * DT)
    err = ctrl.predicted_touchdown_error()
    assert err is not None
    assert np.max(np.abs(err)) < 1e-3
    flat = d.as_dict()
    assert flat["u0.roll"] == d.u0[1]
    assert flat["x_bar.height.1"] == d.x_bar[1]
    assert flat["saturated.thrust"] in (0.0, 1.0)
    assert all(isinstance(v, float) for v in flat.values())
    assert len(flat) == 5 + 7 * 4 + 8 + 4
    # the cached-layout build equals the name-by-name one, also in lateral mode and for the recorder
    lat = dataclasses.replace(d, lateral=tuple(float(i) for i in range(10)))
    for diag in (d, lat):
        assert list(diag.as_dict().items()) == list(diag._as_dict_any_shape().items())
        assert list(diag.as_flat_dict().items()) == [(k.replace(".", "_"), v) for k, v in diag.as_dict().items()]
    assert lat.as_dict()["lateral.right.pos_ref"] == 8.0 and len(lat.as_dict()) == len(flat) + 10
    odd = dataclasses.replace(d, y=(1.0, 2.0))              # another shape: built name by name
    assert odd.as_dict() == odd._as_dict_any_shape() and "y.pitch" not in odd.as_dict()


def test_latency_setting_matters_for_the_rc() -> None:
    """The plant gets setpoints 20 ms late; configuring that latency keeps the RC estimate clean."""
    results = {}
    for lat in (0.0, 0.020):
        ctrl = Controller(config(latency_s=lat), slope_deg(10), gear())
        plant = QuadPlant(latency_s=0.020, hover_true=0.55)
        plan, diags, _ = _fly(ctrl, plant, n_hover=250)
        y = np.array([d.y for d in diags])
        yr = np.array([d.y_ref for d in diags])
        results[lat] = np.sqrt(np.mean((y - yr) ** 2, axis=0))
    assert results[0.020][1] < results[0.0][1]
    assert results[0.020][0] < 0.02


def test_reset_forgets_state() -> None:
    ctrl = Controller(config(), slope_deg(10), gear())
    plant = QuadPlant()
    ctrl.step(plant.estimate(), 0.0)
    ctrl.plan(plant.estimate(), 0.0)
    ctrl.reset()
    assert not ctrl.initialised and ctrl.current_plan is None
