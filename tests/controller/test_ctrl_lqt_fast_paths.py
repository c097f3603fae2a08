"""Fast paths of the time-varying LQT (plain-float ``sweep_ltv`` for 2 states / 1 input, augmented
``sweep_ltv_batch``) against their numpy oracles, against theory, and on a real landing plan."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg
from numpy.testing import assert_allclose

from ctrl_helpers import DT
from companion.controller import lqt
from companion.controller import planner
from companion.controller.config import default_config, paper_vehicle
from companion.controller.lateral import discretise_coupled
from companion.controller.lqt import stationary_disturbance_law, sweep_ltv, sweep_ltv_batch
from companion.controller.pipeline import Controller
from companion.controller.reference import GearGeometry, Slope
from companion.types import StateEstimate

RTOL = 1e-9


def _close(fast: np.ndarray, ref: np.ndarray) -> None:
    assert_allclose(fast, ref, rtol=RTOL, atol=1e-12 * float(np.max(np.abs(ref))))


def _spd(rng: np.random.Generator, n: int, scale: float) -> np.ndarray:
    a = rng.normal(size=(n, n))
    return scale * (a @ a.T / n + 0.1 * np.eye(n))


def _problem(rng: np.random.Generator, n: int, n_steps: int) -> dict:
    """A well-posed time-varying affine tracking problem: ``A_k`` near the ZOH double-integrator
    chain, time-varying ``B_k``, full SPD ``Q_k``, nonzero ``c_k``, ``x_ref``, ``u_ref``."""
    a0 = np.eye(n) + np.diag(np.full(n - 1, 0.05), 1)
    ad = a0[None] + 0.01 * rng.normal(size=(n_steps, n, n))
    bd = (0.05 * np.ones(n) + 0.02 * rng.normal(size=(n_steps, n)))[:, :, None]
    q = np.stack([_spd(rng, n, 0.05) for _ in range(n_steps)])
    return dict(ad_seq=ad, bd_seq=bd, q_seq=q, r=np.array([[0.02 + 0.01 * rng.random()]]), s=_spd(rng, n, 5.0),
                x_ref=rng.normal(size=(n_steps + 1, n)), u_ref=rng.normal(size=(n_steps, 1)),
                c_seq=0.01 * rng.normal(size=(n_steps, n)))


def _batch(problems: list[dict]) -> tuple[np.ndarray, ...]:
    return (np.stack([p["ad_seq"] for p in problems]), np.stack([p["bd_seq"][:, :, 0] for p in problems]),
            np.stack([p["q_seq"] for p in problems]), np.array([p["r"][0, 0] for p in problems]),
            np.stack([p["s"] for p in problems]), np.stack([p["x_ref"] for p in problems]),
            np.stack([p["u_ref"][:, 0] for p in problems]), np.stack([p["c_seq"] for p in problems]))


# ----------------------------------------------------------------------------- sweep_ltv, 2 x 1
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ltv_float_recursion_equals_the_numpy_loop(seed: int) -> None:
    prob = _problem(np.random.default_rng(seed), 2, 800)
    fast = sweep_ltv(**prob)
    ref = sweep_ltv(**prob, force_numpy=True)
    for f, r in zip(fast, ref):
        _close(f, r)
    assert fast[0].shape == (800, 1, 2) and fast[1].shape == (800, 1) and fast[2].shape == (2, 2)
    gains, ff, _ = sweep_ltv(**{**prob, "c_seq": None})               # no affine term
    gr, fr, _ = sweep_ltv(**{**prob, "c_seq": None}, force_numpy=True)
    _close(gains, gr)
    _close(ff, fr)


def test_ltv_float_recursion_long_horizon_is_the_dare() -> None:
    """Time-invariant model and weights: ``P_0`` and the first gain of a 40 s sweep are scipy's
    DARE solution and its gain (as for :func:`~.lqt.sweep`)."""
    ad = np.array([[1.0, DT], [0.0, 1.0]])
    bd = np.array([[0.5 * DT * DT], [DT]])
    q = np.array([[4.0, 0.5], [0.5, 1.0]]) * DT
    r = np.array([[0.5 * DT]])
    n = 10000
    gains, _, p0 = sweep_ltv(np.repeat(ad[None], n, 0), np.repeat(bd[None], n, 0), np.repeat(q[None], n, 0), r,
                             np.diag([50.0, 5.0]), np.zeros((n + 1, 2)), np.zeros((n, 1)))
    p_dare = scipy.linalg.solve_discrete_are(ad, bd, q, r)
    assert_allclose(p0, p_dare, rtol=1e-8, atol=1e-8 * np.abs(p_dare).max())
    k_dare = np.linalg.solve(r + bd.T @ p_dare @ bd, bd.T @ p_dare @ ad)
    assert_allclose(gains[0], k_dare, rtol=1e-8)


def test_ltv_float_recursion_follows_a_consistent_reference_exactly() -> None:
    """``(x_ref, u_ref)`` satisfying the time-varying affine model: ``u = u_ref - K (x - x_ref)``."""
    rng = np.random.default_rng(5)
    prob = _problem(rng, 2, 600)
    x = prob["x_ref"]
    for k in range(600):
        x[k + 1] = prob["ad_seq"][k] @ x[k] + prob["bd_seq"][k] @ prob["u_ref"][k] + prob["c_seq"][k]
    gains, ff, _ = sweep_ltv(**prob)
    assert_allclose(ff[:, 0], prob["u_ref"][:, 0] + np.einsum("ki,ki->k", gains[:, 0], x[:-1]), rtol=1e-9,
                    atol=1e-10)


# ----------------------------------------------------------------------------- sweep_ltv_batch
@pytest.mark.parametrize("n,seed", [(2, 0), (4, 1), (5, 2)])
def test_batch_augmented_equals_the_reference_loop_and_sweep_ltv(n: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    probs = [_problem(rng, n, 700) for _ in range(3)]
    args = _batch(probs)
    gains, ff = sweep_ltv_batch(*args)
    gr, fr = sweep_ltv_batch(*args, force_reference=True)
    _close(gains, gr)
    _close(ff, fr)
    assert gains.shape == (3, 700, n) and ff.shape == (3, 700)
    for i, prob in enumerate(probs):                     # each problem alone (float path for n = 2)
        g1, f1, _ = sweep_ltv(**prob)
        _close(gains[i], g1[:, 0])
        _close(ff[i], f1[:, 0])


def test_batch_augmented_long_horizon_is_the_stationary_disturbance_law() -> None:
    """The lateral axis model with ``d`` as a state, zero reference: the first gain of a long batched
    sweep is ``(K, K_d)`` of :func:`~.lqt.stationary_disturbance_law` (DARE)."""
    disc = discretise_coupled(DT, 0.05, 0.19)
    ad, bd = disc.ad(9.8), disc.bd(9.8)
    q = np.diag([4.0, 2.0, 10.0, 0.1]) * DT
    k, kd, _ = stationary_disturbance_law(ad[:4, :4], bd[:4].reshape(4, 1), ad[:4, 4:5], q, np.array([[DT]]))
    n = 6000
    qa = np.zeros((5, 5))
    qa[:4, :4] = q
    gains, ff = sweep_ltv_batch(np.repeat(ad[None, None], n, 1), np.repeat(bd[None, None], n, 1),
                                np.repeat(qa[None, None], n, 1), np.array([DT]), np.zeros((1, 5, 5)),
                                np.zeros((1, n + 1, 5)), np.zeros((1, n)), np.zeros((1, n, 5)))
    assert_allclose(gains[0, 0, :4], k[0], rtol=1e-6)
    assert gains[0, 0, 4] == pytest.approx(kd[0, 0], rel=1e-6)
    assert np.all(ff == 0.0)


# ----------------------------------------------------------------------------- real landing plan
FAST = {"ltv": (sweep_ltv, "force_numpy"), "batch": (sweep_ltv_batch, "force_reference")}


def _plan(monkeypatch: pytest.MonkeyPatch, *, oracle: bool, calls: list | None = None):
    """A lateral-mode landing plan (height-rate weight on: the height LQT runs :func:`sweep_ltv`);
    ``oracle`` forces the numpy loops; ``calls`` records the sweeps' inputs."""
    def wrap(name: str):
        fn, flag = FAST[name]

        def run(*a, **kw):
            if calls is not None:
                calls.append((name, a, kw))
            return fn(*a, **kw, **{flag: oracle})
        return run

    monkeypatch.setattr(planner, "sweep_ltv", wrap("ltv"))
    monkeypatch.setattr(lqt, "sweep_ltv_batch", wrap("batch"))     # axis_laws imports it when called
    cfg = default_config(paper_vehicle())
    assert cfg.lateral_enabled and cfg.lateral.height_q_rate > 0.0
    ctrl = Controller(cfg, Slope(math.radians(10)), GearGeometry.symmetric(0.2, 0.15))
    est = StateEstimate(0.0, 1.0, 0.0, 0.01, -0.01, 0.0, (0.0, 0.0, 0.0), (0.1, -0.05, 0.0), (0.02, 0.0, 0.0))
    return ctrl.plan(est, 0.0)


def test_fast_paths_equal_the_oracles_on_a_landing_plan(monkeypatch: pytest.MonkeyPatch) -> None:
    """The height (n = 2) and lateral (2 x 5 states) sweeps of a real plan: fast path = oracle on
    the recorded inputs, and the plans built either way have the same gains and feed-forward."""
    calls: list = []
    fast = _plan(monkeypatch, oracle=False, calls=calls)
    assert sorted(c[0] for c in calls) == ["batch", "ltv"]
    for name, a, kw in calls:
        fn, flag = FAST[name]
        for got, ref in zip(fn(*a, **kw), fn(*a, **kw, **{flag: True})):
            _close(got, ref)
    ref_plan = _plan(monkeypatch, oracle=True)
    _close(fast.lqt[0].gains, ref_plan.lqt[0].gains)                    # height
    _close(fast.lqt[0].ff, ref_plan.lqt[0].ff)
    for law, law_ref in zip(fast.lateral, ref_plan.lateral):
        _close(law.gains, law_ref.gains)
        _close(law.ff, law_ref.ff)
