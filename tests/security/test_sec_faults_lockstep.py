"""Link faults between the companion and the lockstep SITL (both signed): drop, duplicate,
reorder, corrupt, delay, cuts at random phases of the landing, a frozen companion, a dead one.

Whatever happens, the vehicle must end landed, landing (PX4 Land) or holding -- never falling
(SITL truth: not tipped, no touchdown faster than 1 m/s, never disarmed in the air). PX4 settings
as recommended (firmware_params/offboard_failsafe.params: COM_OF_LOSS_T 0.5 s, COM_OBL_RC_ACT 4).
The longer campaign with many seeds is ``fault_campaign.py``.
"""

from __future__ import annotations

import logging

import numpy as np
import pytest

from companion.config import load_config
from harness.faultproxy import FaultInjector, FaultSpec, LockstepFaults
from harness.lockstep import DemoOptions, LockstepRun
from mavcommon.signing import apply_lockstep_signing
from sec_util import FAILSAFE_PARAMS, KEY, PhaseTrigger, finish, run_lockstep, stall_companion

SAFE = {"landed", "landing", "holding", "ground-armed"}


@pytest.fixture(autouse=True)
def _quiet(caplog):
    caplog.set_level(logging.CRITICAL)


def _run(up=FaultSpec(), down=FaultSpec(), seed=0, trigger=None, signed=True):
    faults = LockstepFaults(up, down, rng=np.random.default_rng(seed), then=trigger)
    run = LockstepRun(load_config(None, {}), DemoOptions(seed=seed, max_sim_s=40.0),
                      param_overrides=FAILSAFE_PARAMS, uplink_filter=faults.uplink,
                      downlink_filter=faults.downlink, on_step=faults.on_step)
    if signed:
        apply_lockstep_signing(run, KEY)
    res = run_lockstep(run)
    outcome, truth = finish(run, res)
    return run, res, faults, outcome, truth


@pytest.mark.parametrize("name, spec", [
    ("drop 10%", FaultSpec(drop=0.10)),
    ("duplicate 10%", FaultSpec(duplicate=0.10)),
    ("reorder 5%", FaultSpec(reorder=0.05)),
    ("corrupt 5%", FaultSpec(corrupt=0.05)),
])
def test_lossy_link_still_lands(name, spec):
    run, res, f, outcome, truth = _run(spec, spec, seed=3)
    assert f.up.counters.chunks_in > 1000 and f.down.counters.chunks_in > 3000
    assert res.mission.ok, (name, res.mission.reason)
    assert outcome == "landed", (name, outcome)
    if spec.duplicate or spec.reorder:      # duplicates / reordered frames are replays to a signed link
        assert truth["link"]["default"]["rx_sig_replay"] > 0
        assert run.link.codec.signing.stats.rejected_replay > 0


def test_delayed_link_never_falls():
    # 20-30 ms more each way (on top of the demo's 10 ms): the landing aborts, PX4 holds. (50 ms
    # each way can end in a 1.06 m/s touchdown: see the fault campaign / issue 9 report.)
    spec = FaultSpec(delay_s=0.02, jitter_s=0.01)
    run, res, f, outcome, truth = _run(spec, spec, seed=4)
    assert outcome in SAFE, (outcome, res.mission.reason)


@pytest.mark.parametrize("seed", [11, 12, 13])
def test_link_cut_at_a_random_phase_never_falls(seed):
    rng = np.random.default_rng(seed)
    after, dur = float(rng.uniform(-2.0, 5.0)), float(rng.uniform(0.2, 5.0))
    holder = {}
    trig = PhaseTrigger(after, lambda run: holder["f"].cut(run.sim_ns * 1e-9, dur))
    faults = LockstepFaults(rng=np.random.default_rng(seed), then=trig)   # cuts both directions
    holder["f"] = faults
    run_ = LockstepRun(load_config(None, {}), DemoOptions(seed=seed, max_sim_s=40.0),
                       param_overrides=FAILSAFE_PARAMS, uplink_filter=faults.uplink,
                       downlink_filter=faults.downlink, on_step=faults.on_step)
    apply_lockstep_signing(run_, KEY)
    res = run_lockstep(run_)
    outcome, truth = finish(run_, res)
    assert trig.fired_at is not None or res.mission.ok
    assert outcome in SAFE, (after, dur, outcome, res.mission.reason)
    if trig.fired_at is not None and not res.mission.ok:
        assert "stale" in res.mission.reason or "offboard lost" in res.mission.reason or \
            "link" in res.mission.reason, res.mission.reason


@pytest.mark.parametrize("after, dur", [(1.0, 0.3), (2.5, 2.0)])
def test_frozen_companion_never_lets_the_vehicle_fall(after, dur):
    trig = PhaseTrigger(after, stall_companion(dur))
    run, res, f, outcome, truth = _run(trigger=trig, seed=5)
    assert trig.fired_at is not None
    assert outcome in SAFE, (outcome, res.mission.reason)
    if dur > FAILSAFE_PARAMS["COM_OF_LOSS_T"]:
        # PX4 saw no setpoint for longer than COM_OF_LOSS_T: it took over, the mission aborted
        assert truth["failsafe_events"], "PX4's offboard-loss failsafe must have acted"
        assert not res.mission.ok
    # (a stall shorter than COM_OF_LOSS_T may be ridden through: PX4 holds the last setpoint, and
    # the backlog the companion reads on waking is stamped with its receive time)


def test_dead_companion_px4_lands_the_vehicle():
    holder = {}
    trig = PhaseTrigger(1.5, lambda run: holder["f"].cut(run.sim_ns * 1e-9, 1e6))
    faults = LockstepFaults(rng=np.random.default_rng(6), then=trig)
    holder["f"] = faults
    run = LockstepRun(load_config(None, {}), DemoOptions(seed=6, max_sim_s=40.0),
                      param_overrides=FAILSAFE_PARAMS, uplink_filter=faults.uplink,
                      downlink_filter=faults.downlink, on_step=faults.on_step)
    apply_lockstep_signing(run, KEY)
    res = run_lockstep(run)
    outcome, truth = finish(run, res, extra_s=20.0)
    assert outcome == "landed", (outcome, truth["mode"])
    assert truth["failsafe_events"][0]["reason"] == "offboard signal lost" or truth["failsafe_events"]


def test_fault_injector_is_reproducible_and_keeps_fifo_order_under_jitter():
    spec = FaultSpec(drop=0.2, duplicate=0.2, corrupt=0.2, delay_s=0.01, jitter_s=0.05)
    a = FaultInjector(spec, np.random.default_rng(1))
    b = FaultInjector(spec, np.random.default_rng(1))
    ea = [a.push(bytes([i % 256]) * 4, i * 0.001) for i in range(500)]
    eb = [b.push(bytes([i % 256]) * 4, i * 0.001) for i in range(500)]
    assert ea == eb
    times = [t for ev in ea for t, _ in ev]
    assert times == sorted(times)
    c = a.counters
    assert c.chunks_in == 500 and c.dropped > 50 and c.duplicated > 50 and c.corrupted > 50
