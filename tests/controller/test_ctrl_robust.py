"""Robust compensator (eqs. 16-30): MFD, discretisation (pitfall 5), disturbance estimate, latency (pitfall 9)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.signal
from numpy.testing import assert_allclose

from ctrl_helpers import DT, FilterSim, LinearPlant
from companion.controller.config import paper_vehicle
from companion.controller.lqt import stationary_law
from companion.controller.models import (
    LinearModel,
    block_diag_models,
    discretize_zoh,
    hold_matrices,
    rate_interface_models,
    torque_models,
)
from companion.controller.robust import (
    delay_taps,
    design_rc,
    mfd_siso,
    rc_continuous_response,
    rc_frequency_response,
    rc_output,
    rc_step,
    rc_warm_state,
)
from companion.errors import ConfigError

V = paper_vehicle()
RATE = rate_interface_models(V)
TORQUE = torque_models(V)
ALL = [("rate", n, RATE[n]) for n in ("height", "roll", "yaw")] + [("torque", n, TORQUE[n]) for n in ("height", "roll")]


def test_mfd_double_integrator_and_rate_interface() -> None:
    m = mfd_siso(TORQUE["roll"])
    assert_allclose(m.num, [0.28 / 0.0387])
    assert_allclose(m.den, [1.0, 0.0, 0.0], atol=1e-12)
    assert m.relative_degree == 2
    tau = V.rate_tau_s[0]
    m = mfd_siso(RATE["roll"])
    assert_allclose(m.num, [1.0 / tau])
    assert_allclose(m.den, [1.0, 1.0 / tau, 0.0], atol=1e-12)
    assert m.relative_degree == 2
    m = mfd_siso(RATE["height"])
    assert_allclose(m.num, [V.thrust_gain_m_s2])
    assert m.relative_degree == 2


def test_mfd_cancels_hidden_modes() -> None:
    """A channel with an extra mode invisible at the output (e.g. a coupled state) keeps d = 2."""
    base = RATE["roll"]
    extra = LinearModel([[-3.0]], [[1.0]], [[0.0]])
    big = block_diag_models(base, extra)
    m = LinearModel(big.a, big.b[:, :1] + big.b[:, 1:], big.c[:1])
    mfd = mfd_siso(m)
    assert mfd.relative_degree == 2
    assert_allclose(mfd.den, [1.0, 20.0, 0.0], atol=1e-6)
    rc = design_rc(m, 30.0, DT)
    assert rc.order == 2


def test_rc_rejects_non_minimum_phase_and_bad_f() -> None:
    # N(s) = s - 1 (zero in the right half plane), D(s) = s^2 (s + 2)
    a = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, -2.0]])
    nmp = LinearModel(a, [[0.0], [0.0], [1.0]], [[-1.0, 1.0, 0.0]])
    with pytest.raises(ConfigError, match="minimum phase"):
        design_rc(nmp, 20.0, DT)
    with pytest.raises(ConfigError, match="rc_f_rad_s"):
        design_rc(RATE["roll"], 0.0, DT)
    with pytest.raises(ConfigError, match="rc_f_rad_s"):
        design_rc(RATE["roll"], -5.0, DT)
    with pytest.raises(ConfigError, match="SISO"):
        design_rc(block_diag_models(RATE["roll"], RATE["pitch"]), 20.0, DT)


@pytest.mark.parametrize("fam,name,model", ALL)
@pytest.mark.parametrize("f", [10.0, 30.0])
def test_rc_continuous_realisation_is_minus_f_d_over_n(fam, name, model, f) -> None:
    rc = design_rc(model, f, DT)
    w = np.logspace(-1, 2.5, 30)
    gy, gu = rc_continuous_response(rc, w)
    s = 1j * w
    ss_y = np.array([rc.c @ np.linalg.solve(si * np.eye(rc.order) - rc.a, rc.b_y) + rc.d_y for si in s])
    ss_u = np.array([rc.c @ np.linalg.solve(si * np.eye(rc.order) - rc.a, rc.b_u) for si in s])
    assert_allclose(ss_y, gy, rtol=1e-9)
    assert_allclose(ss_u, gu, rtol=1e-9)
    assert_allclose(np.abs(gu[:3]), 1.0, rtol=1e-2)  # F(0) = 1


@pytest.mark.parametrize("fam,name,model", ALL)
@pytest.mark.parametrize("f", [12.0, 30.0])
def test_rc_discrete_frequency_response_matches_continuous(fam, name, model, f) -> None:
    """y path (FOH): within 1 % of -F D/N up to 2 f (O((w dt)^2), 0.4 % at 100 rad/s).
    u path (ZOH): equal to the ZOH equivalent of F (1e-9) and within 1 % of F e^{-j w dt/2} up to 2 f."""
    rc = design_rc(model, f, DT)
    w = np.linspace(0.1, 2 * f, 60)
    hy, hu = rc_frequency_response(rc, w)
    gy, gu = rc_continuous_response(rc, w)
    assert np.max(np.abs(hy - gy) / np.abs(gy)) < 0.01
    assert np.max(np.abs(hu - gu * np.exp(-0.5j * w * DT)) / np.abs(gu)) < 0.01
    # against scipy's own ZOH / FOH (triangle hold) discretisations of the two paths
    dz = scipy.signal.cont2discrete((rc.a, rc.b_u[:, None], rc.c[None, :], [[0.0]]), DT, method="zoh")
    df = scipy.signal.cont2discrete((rc.a, rc.b_y[:, None], rc.c[None, :], [[rc.d_y]]), DT, method="foh")
    assert_allclose(hu, _dresp(dz, w), rtol=1e-9)
    assert_allclose(hy, _dresp(df, w), rtol=1e-8)


def _dresp(sys_d, w):
    ad, bd, cd, dd = (np.asarray(m, dtype=float) for m in sys_d[:4])
    z = np.exp(1j * w * DT)
    return np.array([(cd @ np.linalg.solve(zi * np.eye(ad.shape[0]) - ad, bd) + dd)[0, 0] for zi in z])


def test_zoh_on_y_is_wrong_by_order_one() -> None:
    """Pitfall 5: a zero-order hold on the y path of a double-integrator RC errs by O(1) at low frequency."""
    rc = design_rc(TORQUE["height"], 12.0, DT)
    hm = hold_matrices(rc.a, rc.b_y[:, None], rc.b_u[:, None], DT)
    g = (hm.g_prev + hm.g_next)[:, 0]
    w = np.array([0.1, 0.2, 0.4])
    hz = np.array([rc.c @ np.linalg.solve(np.exp(1j * wi * DT) * np.eye(2) - rc.phi, g) + rc.d_y for wi in w])
    gy, _ = rc_continuous_response(rc, w)
    assert np.all(np.abs(hz - gy) / np.abs(gy) > 0.5)
    hy, _ = rc_frequency_response(rc, w)
    assert np.all(np.abs(hy - gy) / np.abs(gy) < 1e-3)


def test_rc_warm_state_is_steady() -> None:
    for model in (RATE["roll"], RATE["height"], TORQUE["yaw"]):
        rc = design_rc(model, 25.0, DT)
        x = rc_warm_state(rc, 0.7, 0.0)
        assert abs(rc_output(rc, x, 0.7)) < 1e-12
        for _ in range(100):
            x, v = rc_step(rc, x, 0.0, 0.7, 0.7)
        assert abs(v) < 1e-12
        # with a constant input u the steady RC output is F(0) u = u (delta_hat = -u for an integrator)
        x = rc_warm_state(rc, 0.7, 0.3)
        assert rc_output(rc, x, 0.7) == pytest.approx(0.3, abs=1e-12)


def _closed_loop_delta(model, f, delta, *, plant_delay=0, rc_delay=0, frac=0.0, n=1500, rc_on=True):
    """LQR-stabilised linear plant with an injected input disturbance delta(t); returns (t, v, -F delta)."""
    dm = discretize_zoh(model, DT)
    k = stationary_law(dm, 10.0, 1.0).k
    rc = design_rc(model, f, DT)
    sub = 20
    plant = LinearPlant(model, [0.0, 0.0], sub=sub, delay_ticks=plant_delay)
    filt = FilterSim(f, rc.mfd.relative_degree, DT / sub)  # delta starts at t = 0 for both (RC: delta_hat = 0)
    y_prev = plant.y()[0]
    z = rc_warm_state(rc, y_prev, 0.0)
    hist = [0.0] * (rc_delay + 2)
    v = 0.0
    out_t, out_v, out_ref = [], [], []
    for i in range(n):
        u = float(-(k @ plant.x)[0]) + (v if rc_on else 0.0)
        plant.advance([u], delta)
        for j in range(sub):
            t0 = (i * sub + j) * DT / sub
            fd = filt.step(delta(t0), delta(t0 + DT / sub))
        hist.append(u)
        u_rc = (1.0 - frac) * hist[-1 - rc_delay] + frac * hist[-2 - rc_delay]  # input over the last period
        y = plant.y()[0]
        z, v = rc_step(rc, z, u_rc, y_prev, y)
        y_prev = y
        out_t.append((i + 1) * DT)
        out_v.append(v)
        out_ref.append(-fd)
    return np.array(out_t), np.array(out_v), np.array(out_ref)


@pytest.mark.parametrize("fam,name,model", ALL)
def test_rc_output_is_minus_f_delta_constant(fam, name, model) -> None:
    amp = 0.3
    t, v, ref = _closed_loop_delta(model, 25.0, lambda t: amp, n=500)
    assert np.max(np.abs(v - ref)) < 0.005 * amp  # measured ~0.07 %
    assert v[-1] == pytest.approx(-amp, rel=1e-3)


@pytest.mark.parametrize("fam,name,model", ALL)
@pytest.mark.parametrize("w", [1.0, 5.0])
def test_rc_output_is_minus_f_delta_sinusoid(fam, name, model, w) -> None:
    amp = 0.3
    t, v, ref = _closed_loop_delta(model, 25.0, lambda t: amp * math.sin(w * t) + 0.1, n=1500)
    assert np.max(np.abs(v - ref)) < 0.005 * amp  # measured ~0.04 % (pitfall 5: FOH on y)


def test_rc_needs_the_delayed_input() -> None:
    """Pitfall 9: the plant gets u 3 ticks late; feeding the RC the delayed input keeps v = -F delta."""
    model = RATE["roll"]
    delta = lambda t: 0.3 * math.sin(3.0 * t)  # noqa: E731
    _, v_ok, ref = _closed_loop_delta(model, 25.0, delta, plant_delay=3, rc_delay=3, n=1000)
    _, v_bad, ref_b = _closed_loop_delta(model, 25.0, delta, plant_delay=3, rc_delay=0, n=1000)
    err_ok = np.max(np.abs(v_ok - ref)[250:])
    err_bad = np.max(np.abs(v_bad - ref_b)[250:])
    assert err_ok < 0.02 * 0.3
    assert err_bad > 5 * err_ok


def test_delay_taps() -> None:
    assert delay_taps(0.0, DT) == (0, 0.0)
    assert delay_taps(0.010, DT) == (2, pytest.approx(0.5))
    assert delay_taps(0.008, DT) == (2, 0.0)
    with pytest.raises(ConfigError, match="latency_s"):
        delay_taps(-0.001, DT)
