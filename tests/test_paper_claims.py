"""The paper's claims, checked on the nonlinear SITL through the real companion and real MAVLink
bytes (lockstep): PX4 rate interface with its inner loop, 10 ms link latency, the paper's noise ξ,
mismatch "paper" (mass +20 %, inertia -15 %, thrust coefficient -10 %, 5 mm CoM offset), from 1 m
onto a 10° slope over tf - t0 = 4 s.

The same table, printed: ``companion demo --compare --mismatch paper --seeds 10``.
"""

from __future__ import annotations

import asyncio
import dataclasses

import numpy as np
import pytest

from companion.config import load_config
from companion.controller.models import discretize_zoh
from harness.lockstep import DemoOptions, LockstepRun, run_seeds
from harness.metrics import summarize

# the paper's method: height and attitude only (no lateral channels)
PAPER = {"controller.lateral_enabled": False}
RELAXED = {**PAPER, "failsafe.max_height_error_m": 5.0, "failsafe.max_attitude_error_deg": 90.0}


@pytest.mark.slow
def test_rc_table_ten_seeds_touchdown_errors_and_ratio_without_rc():
    opts = DemoOptions(mismatch="paper", latency_ms=10.0, max_sim_s=30.0)
    on = summarize(run_seeds(load_config(None, PAPER), opts, range(10)))
    off = summarize(run_seeds(load_config(None, RELAXED), dataclasses.replace(opts, rc=False), range(10)))
    # with RC: the paper's experiment reached 2.6 mrad at touchdown; the issue asks <= 3 mrad, <= 3 mm
    assert on["touchdown_roll_error_rad_mean_abs"] <= 3e-3
    assert on["height_error_at_tf_m_mean_abs"] <= 3e-3
    assert on["touchdown_time_error_s_mean_abs"] <= 0.05
    assert on["mission_ok"] == 1.0
    # without RC: markedly worse (the paper measured 35x in roll at touchdown): the heavy vehicle
    # sinks early and touches down level
    assert off["touchdown_roll_error_rad_mean_abs"] >= 10 * on["touchdown_roll_error_rad_mean_abs"]
    assert off["touchdown_time_error_s_mean_abs"] >= 10 * on["touchdown_time_error_s_mean_abs"]
    assert off["roll_rmse_rad"] >= 3 * on["roll_rmse_rad"]


def _deviation_from_nominal(f_roll: float | None, seed: int = 0) -> float:
    """RMSE over [t0, tf] of roll(t) - roll_N(t): Theorem 1's quantity, y_N from the nominal closed
    loop (the LQT plan's gains on the controller's own linear model) from the same x(t0)."""
    over = {} if f_roll is None else {"controller.roll.rc_f_rad_s": f_roll}
    cfg = load_config(None, {**over, **RELAXED})
    run = LockstepRun(cfg, DemoOptions(mismatch="paper", seed=seed, rc=f_roll is not None, max_sim_s=30.0))
    res = asyncio.run(run.run())
    ctrl = run.mission.core.controller
    plan = ctrl.current_plan.lqt[1]                       # roll channel
    dm = discretize_zoh(ctrl.models["roll"], cfg.controller.dt_s)
    t, roll = res.trace["t"], res.trace["roll"]
    k0 = int(np.searchsorted(t, plan.t0_s))
    dt = cfg.controller.dt_s
    x = np.array([roll[k0], (roll[k0 + 1] - roll[k0 - 1]) / (2 * dt)])
    y_n = []
    for i in range(1, plan.n_steps + 1):
        y_n.append(float((dm.c @ x)[0]))
        x = dm.ad @ x + dm.bd @ (-plan.gains[i] @ x + plan.ff[i])
    y = roll[k0:k0 + len(y_n)]
    return float(np.sqrt(np.mean((y - np.array(y_n)[: len(y)]) ** 2)))


@pytest.mark.slow
def test_theorem1_deviation_from_the_nominal_loop_falls_as_f_grows():
    devs = {f: _deviation_from_nominal(f) for f in (5.0, 10.0, 20.0, 40.0)}
    no_rc = _deviation_from_nominal(None)
    # falls as f grows over the range where noise and saturation do not dominate yet
    assert devs[5.0] > devs[10.0] > devs[20.0]
    assert devs[40.0] < devs[5.0]
    # and without the RC it is larger than with any f of the sweep
    assert no_rc > max(devs.values())
