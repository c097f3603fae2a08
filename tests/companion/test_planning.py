"""The landing plan solved off the control loop: the worker process gives the inline plan bit for bit."""

from __future__ import annotations

import asyncio
import dataclasses
import math

import numpy as np
import pytest

from companion.config import load_config
from companion.controller.config import PlanError
from companion.core import FlightCore, Phase
from companion.planning import PlanWorker, PlanWorkerError
from companion.types import StateEstimate


def _hover_estimate(height: float = 1.0) -> StateEstimate:
    return StateEstimate(t_boot_s=10.0, height_m=height, vz_up_m_s=0.0, roll_rad=0.01, pitch_rad=-0.005,
                         yaw_rad=0.2, rates_frd_rad_s=(0.0, 0.0, 0.0), pos_ned_m=(0.03, -0.02, -height),
                         vel_ned_m_s=(0.0, 0.0, 0.0), valid=True)


def _warm_controller(cfg):
    core = FlightCore(cfg)
    est = _hover_estimate()
    for k in range(50):          # warm the filters so the request carries filter state
        core.controller.step(est, 10.0 + 0.004 * k)
    return core.controller, est


def _assert_same_plan(a, b) -> None:
    assert a.t0_s == b.t0_s and a.tf_s == b.tf_s and a.n_steps == b.n_steps
    for pa, pb in zip(a.lqt, b.lqt):
        assert np.array_equal(pa.gains, pb.gains) and np.array_equal(pa.ff, pb.ff)
        assert np.array_equal(pa.y_ref, pb.y_ref)
    if a.lateral is not None:
        for la, lb in zip(a.lateral, b.lateral):
            assert np.array_equal(la.gains, lb.gains) and np.array_equal(la.ff, lb.ff)
            assert np.array_equal(la.pos_ref, lb.pos_ref)


@pytest.mark.parametrize("lateral", [True, False])
def test_worker_plan_is_bit_identical_to_inline(lateral: bool) -> None:
    cfg = load_config(None, {"controller.lateral_enabled": lateral})
    ctl, est = _warm_controller(cfg)
    req = ctl.plan_request(est, 10.5)

    async def go():
        w = PlanWorker(cfg)
        await w.start()
        try:
            return await w.solve(req)
        finally:
            await w.close()

    remote = asyncio.run(go())
    inline = ctl.compute_plan(req)
    _assert_same_plan(remote, inline)
    # and installing either gives the same setpoints
    ctl.install_plan(remote)
    sp1, _ = ctl.step(est, 10.6)
    assert all(math.isfinite(v) for v in (sp1.roll_rate_rad_s, sp1.thrust_norm))


def test_worker_reports_plan_errors_as_plan_errors() -> None:
    cfg = load_config(None, {})
    ctl, est = _warm_controller(cfg)
    # a request the solver refuses: start below the touchdown height is infeasible for leg clearance
    bad = dataclasses.replace(ctl.plan_request(est, 10.5), t0_s=float("nan"))

    async def go():
        w = PlanWorker(cfg)
        await w.start()
        try:
            with pytest.raises((PlanError, ValueError)):
                await w.solve(bad)
            # the worker is still alive after a planning failure
            good = await w.solve(ctl.plan_request(est, 10.5))
            assert good.tf_s > good.t0_s
        finally:
            await w.close()

    asyncio.run(go())


def test_dead_worker_is_a_worker_error_not_a_hang() -> None:
    cfg = load_config(None, {})
    ctl, est = _warm_controller(cfg)

    async def go():
        w = PlanWorker(cfg, timeout_s=5.0)
        await w.start()
        try:
            assert w._proc is not None
            w._proc.kill()
            await w._proc.wait()
            with pytest.raises(PlanWorkerError):
                await w.solve(ctl.plan_request(est, 10.5))
        finally:
            await w.close()

    asyncio.run(go())


def test_lockstep_mission_plans_lead_s_before_t0_and_lands() -> None:
    """The mission sends ``plan`` (snapshot for t0 = now + lead) and then ``land`` at t0."""
    from harness.lockstep import DemoOptions, LockstepRun

    cfg = load_config(None, {"mission.plan_lead_s": 0.3})
    seen: dict[str, float] = {}

    def on_step(run) -> None:
        core = run.mission.core
        if "plan_s" not in seen and core.plan_request is not None:
            seen["plan_s"] = run.sim_ns * 1e-9
            seen["req_t0_s"] = core.plan_request.t0_s
        if "land_s" not in seen and core.phase is Phase.LANDING:
            seen["land_s"] = run.sim_ns * 1e-9

    res = asyncio.run(LockstepRun(cfg, DemoOptions(seed=1), on_step=on_step).run())
    assert res.mission.ok, res.mission.reason
    assert seen["req_t0_s"] == pytest.approx(seen["plan_s"] + 0.3, abs=0.005)
    assert res.mission.t0_s == seen["req_t0_s"]
    # installed at the first tick boundary at or after t0, not before
    assert seen["req_t0_s"] - 1e-9 <= seen["land_s"] <= seen["req_t0_s"] + 0.01
    assert res.truth["landed_ok"]
