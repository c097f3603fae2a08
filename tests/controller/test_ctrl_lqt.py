"""Finite-horizon LQ tracking (eqs. 12-14): DARE limit, +yhat tracking (pitfall 1), plan layout."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.integrate
import scipy.linalg
from numpy.testing import assert_allclose

from ctrl_helpers import DT
from companion.controller.config import paper_vehicle
from companion.controller.lqt import hold_plan, predict_outputs, stationary_law, sweep
from companion.controller.models import (
    LinearModel,
    block_diag_models,
    discretize_zoh,
    rate_interface_models,
    torque_models,
)
from companion.controller.reference import sigmoid_profile
from companion.errors import ConfigError, DimensionError

RATE = rate_interface_models(paper_vehicle())
TORQUE = torque_models(paper_vehicle())
CASES = [(RATE["height"], 4.0, 50.0, 5.0), (RATE["roll"], 64.0, 400.0, 1.0), (RATE["yaw"], 16.0, 100.0, 1.0),
         (TORQUE["height"], 10.0, 100.0, 0.01), (TORQUE["roll"], 50.0, 500.0, 1.0)]


@pytest.mark.parametrize("model,q1,s1,r", CASES)
def test_long_horizon_start_equals_dare(model: LinearModel, q1: float, s1: float, r: float) -> None:
    """P_0 of a 40 s sweep is the DARE solution: the Riccati recursion converges geometrically at
    the closed-loop rate (slowest pole ~ -2 rad/s -> e^-160 after 40 s), so only round-off is left;
    1e-8 relative leaves room for the DARE solver's own accuracy."""
    dm = discretize_zoh(model, DT)
    plan = sweep(dm, q1, s1, r, np.zeros(10001), 0.0)
    p_dare = scipy.linalg.solve_discrete_are(dm.ad, dm.bd, dm.c.T @ dm.c * q1 * DT, np.array([[r * DT]]))
    assert_allclose(plan.p_start, p_dare, rtol=1e-8, atol=1e-8 * np.abs(p_dare).max())
    k_dare = np.linalg.solve(r * DT + dm.bd.T @ p_dare @ dm.bd, dm.bd.T @ p_dare @ dm.ad)
    assert_allclose(plan.gains[1], k_dare, rtol=1e-8)
    assert_allclose(plan.stationary.k, k_dare, rtol=1e-8)


@pytest.mark.parametrize("model,q1,s1,r", CASES)
def test_float_recursion_equals_numpy_recursion(model: LinearModel, q1: float, s1: float, r: float) -> None:
    dm = discretize_zoh(model, DT)
    y = sigmoid_profile(np.arange(1001) * DT, 0.0, 4.0, 1.0, 0.2, 2.5)[0]
    fast = sweep(dm, q1, s1, r, y, 0.0)
    ref = sweep(dm, q1, s1, r, y, 0.0, force_numpy=True)
    assert_allclose(fast.gains, ref.gains, rtol=1e-11, atol=1e-13)
    assert_allclose(fast.ff, ref.ff, rtol=1e-11, atol=1e-13)
    assert_allclose(fast.p_start, ref.p_start, rtol=1e-11)


def test_stacked_model_sweep_equals_per_channel_sweeps() -> None:
    """The generic path (any n, p, m) on the block-diagonal 8-state model gives the channel results."""
    names = ("height", "roll")
    models = [RATE[n] for n in names]
    big = block_diag_models(*models)
    q1, s1, r = np.diag([4.0, 64.0]), np.diag([50.0, 400.0]), np.diag([5.0, 1.0])
    t = np.arange(501) * DT
    y = np.stack([sigmoid_profile(t, 0, 2, 1.0, 0.2, 5.0)[0], sigmoid_profile(t, 0.5, 1.8, 0.0, 0.2, 8.0)[0]], axis=1)
    plan = sweep(discretize_zoh(big, DT), q1, s1, r, y, 0.0)
    for i, m in enumerate(models):
        pi = sweep(discretize_zoh(m, DT), q1[i, i], s1[i, i], r[i, i], y[:, i], 0.0)
        assert_allclose(plan.gains[:, i, 2 * i:2 * i + 2], pi.gains[:, 0, :], rtol=1e-9, atol=1e-12)
        assert_allclose(plan.ff[:, i], pi.ff[:, 0], rtol=1e-9, atol=1e-12)
        off = np.delete(plan.gains[:, i, :], [2 * i, 2 * i + 1], axis=1)
        assert_allclose(off, 0.0, atol=1e-12)


def _simulate(plan, dm, x0):
    x = np.array(x0, dtype=float)
    ys = []
    for k in range(plan.n_steps):
        ys.append((dm.c @ x)[0])
        x = dm.ad @ x + dm.bd @ (-plan.gains[k + 1] @ x + plan.ff[k + 1])
    ys.append((dm.c @ x)[0])
    return np.array(ys)


@pytest.mark.parametrize("model,q1,s1,r,y0,yd,alpha", [
    (RATE["height"], 4.0, 50.0, 5.0, 1.0, 0.15, 2.5),
    (RATE["roll"], 64.0, 400.0, 1.0, 0.0, math.radians(10), 2.5),
    (TORQUE["roll"], 50.0, 500.0, 1.0, 0.0, math.radians(-20), 2.5),
])
def test_nominal_loop_tracks_plus_yhat(model, q1, s1, r, y0, yd, alpha) -> None:
    dm = discretize_zoh(model, DT)
    t = np.arange(1001) * DT
    yref = sigmoid_profile(t, 0.0, 4.0, y0, yd, alpha)[0]
    y = _simulate(sweep(dm, q1, s1, r, yref, 0.0), dm, [y0, 0.0])
    step = abs(yd - y0)
    assert np.max(np.abs(y - yref)) < 0.02 * step
    assert abs(y[-1] - yd) < 1e-3 * step
    assert np.corrcoef(y, yref)[0, 1] > 0.999


def test_paper_printed_beta_signs_track_minus_yhat() -> None:
    """Pitfall 1: with beta' = ... + Q xh and beta(tf) = -S xh the loop follows -yhat."""
    dm = discretize_zoh(RATE["roll"], DT)
    q1, s1, r = 64.0, 400.0, 1.0
    t = np.arange(1001) * DT
    yref = sigmoid_profile(t, 0.0, 4.0, 0.0, 0.2, 2.5)[0]
    qd, rd, s = q1 * DT, r * DT, s1
    c = dm.c
    pm = c.T @ c * s
    beta = -(c.T * s1)[:, 0] * yref[-1]          # printed terminal sign
    ks, ffs = [], []
    for k in range(1000 - 1, -1, -1):
        mm = rd + dm.bd.T @ pm @ dm.bd
        kk = np.linalg.solve(mm, dm.bd.T @ pm @ dm.ad)
        ks.append(kk)
        ffs.append(np.linalg.solve(mm, dm.bd.T @ beta))
        pm = c.T @ c * qd + dm.ad.T @ pm @ dm.ad - dm.ad.T @ pm @ dm.bd @ kk
        beta = (dm.ad - dm.bd @ kk).T @ beta - (c.T * qd)[:, 0] * yref[k]   # printed +Q xh in beta' (backward: -)
    ks.reverse()
    ffs.reverse()
    x = np.zeros(2)
    for k in range(1000):
        x = dm.ad @ x + dm.bd @ (-ks[k] @ x + ffs[k])
    assert x[0] == pytest.approx(-0.2, rel=1e-2)


def test_discrete_sweep_approaches_continuous_riccati_with_corrected_beta() -> None:
    """Integrate the continuous (14) with the corrected signs backward; u0(t0) matches the discrete law."""
    model = TORQUE["height"]
    a, b, c = model.a, model.b, model.c
    q1, s1, r, tf = 10.0, 100.0, 0.01, 2.0
    yref = lambda t: float(sigmoid_profile(t, 0.0, tf, 1.0, 0.2, 5.0)[0][0])  # noqa: E731
    q = c.T @ c * q1
    rinv = 1.0 / r

    def rhs(t, z):
        p = z[:4].reshape(2, 2)
        beta = z[4:]
        dp = -p @ a - a.T @ p + p @ b @ b.T @ p * rinv - q
        dbeta = -(a - b @ b.T @ p * rinv).T @ beta - (c.T * q1)[:, 0] * yref(t)
        return np.concatenate([dp.ravel(), dbeta])

    zf = np.concatenate([(c.T @ c * s1).ravel(), (c.T * s1)[:, 0] * yref(tf)])
    sol = scipy.integrate.solve_ivp(rhs, (tf, 0.0), zf, rtol=1e-10, atol=1e-12, method="LSODA")
    p0 = sol.y[:4, -1].reshape(2, 2)
    beta0 = sol.y[4:, -1]
    x0 = np.array([1.0, 0.0])
    u_cont = -rinv * b.T @ (p0 @ x0 - beta0)
    dt = 1e-3
    dm = discretize_zoh(model, dt)
    t = np.arange(int(round(tf / dt)) + 1) * dt
    plan = sweep(dm, q1, s1, r, sigmoid_profile(t, 0.0, tf, 1.0, 0.2, 5.0)[0], 0.0)
    u_disc = plan.control(0.0, x0)
    assert_allclose(u_disc, u_cont, rtol=0.02)


def test_plan_index_and_end_laws() -> None:
    dm = discretize_zoh(RATE["roll"], DT)
    y = np.linspace(0.0, 0.2, 101)
    plan = sweep(dm, 64.0, 400.0, 1.0, y, 10.0)
    assert plan.n_steps == 100
    assert plan.tf_s == pytest.approx(10.4)
    assert plan.index(0.0) == 0
    assert plan.index(10.0 - 0.6 * DT) == 0
    assert plan.index(10.0) == 1
    assert plan.index(10.0 + 5 * DT + 0.4 * DT) == 6
    assert plan.index(10.4) == 101
    assert plan.index(1e6) == 101
    assert_allclose(plan.gains[0], plan.stationary.k)
    assert_allclose(plan.gains[-1], plan.stationary.k)
    assert plan.y_ref[0, 0] == 0.0 and plan.y_ref[-1, 0] == 0.2
    # the post law holds yd: simulate it for a long time
    x = np.zeros(2)
    for _ in range(5000):
        x = dm.ad @ x + dm.bd @ plan.control(20.0, x)
    assert_allclose(x, [0.2, 0.0], atol=1e-9)
    assert_allclose(predict_outputs(plan, dm, np.zeros(2), 10.0),
                    _simulate(plan, dm, [0.0, 0.0])[-1], rtol=1e-12)


def test_hold_plan_holds_reference() -> None:
    dm = discretize_zoh(RATE["height"], DT)
    plan = hold_plan(dm, 4.0, 5.0, [1.3], 0.0)
    x = np.array([1.0, 0.2])
    for k in range(3000):
        x = dm.ad @ x + dm.bd @ plan.control(k * DT, x)
    assert_allclose(x, [1.3, 0.0], atol=1e-9)


def test_sweep_rejects_bad_inputs() -> None:
    dm = discretize_zoh(RATE["roll"], DT)
    y = np.zeros(11)
    with pytest.raises(DimensionError, match="lqt.q1"):
        sweep(dm, np.eye(2), 1.0, 1.0, y, 0.0)
    with pytest.raises(ConfigError, match="lqt.r"):
        sweep(dm, 1.0, 1.0, 0.0, y, 0.0)
    with pytest.raises(ConfigError, match="lqt.s1"):
        sweep(dm, 1.0, -1.0, 1.0, y, 0.0)
    with pytest.raises(DimensionError, match="lqt.y_ref"):
        sweep(dm, 1.0, 1.0, 1.0, np.zeros((11, 2)), 0.0)
    with pytest.raises(ConfigError, match="lqt.y_ref"):
        sweep(dm, 1.0, 1.0, 1.0, np.full(11, math.nan), 0.0)
    unctrl = LinearModel(np.array([[0.0, 1.0], [0.0, 0.0]]), np.array([[1.0], [0.0]]), np.array([[1.0, 0.0]]))
    with pytest.raises(ConfigError, match="not controllable"):
        stationary_law(discretize_zoh(unctrl, DT), 1.0, 1.0)
    unobs = LinearModel(np.array([[0.0, 1.0], [0.0, 0.0]]), np.array([[0.0], [1.0]]), np.array([[0.0, 1.0]]))
    with pytest.raises(ConfigError, match="not observable"):
        stationary_law(discretize_zoh(unobs, DT), 1.0, 1.0)
