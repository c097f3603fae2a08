"""Go-around against the lockstep SITL through real MAVLink bytes: a landing made to go wrong before
its commit point climbs back to the start height, re-plans and lands; one where every approach goes
wrong ends in PX4's Land after ``goaround.retries`` go-arounds; with ``retries = 0`` the abort is
today's (PX4 Hold). Faults are injected into the SITL's plant (a kick) or the byte path (the
rangefinder's DISTANCE_SENSOR frames dropped), never into our classes."""

from __future__ import annotations

import asyncio
import math

import pytest

from companion.config import load_config
from harness.lockstep import DemoOptions, LockstepRun
from mavcommon.codec import frame_msg_id
from sitl.commander import Mode

DISTANCE_SENSOR = 132

#: four lockstep missions of 5-14 s simulated each: ~30 s together on this machine
pytestmark = pytest.mark.slow


def _run(cfg_over=None, **kw):
    run = LockstepRun(load_config(None, cfg_over or {}), DemoOptions(max_sim_s=40.0), **kw)
    return run, asyncio.run(asyncio.wait_for(run.run(), timeout=120))


class RollKick:
    """``dt_s`` after the first landing's t0: +25 deg of roll and +2 rad/s of roll rate on the true
    state (a strong gust's torque), once."""

    def __init__(self, dt_s: float) -> None:
        self.dt_s, self.at_s, self.t0_s = dt_s, None, None

    def __call__(self, run: LockstepRun) -> None:
        t0 = run.mission.core.t0_s
        if self.at_s is not None or t0 is None or run.sim_ns * 1e-9 < t0 + self.dt_s:
            return
        from sitl.dynamics import euler_from_quat, quat_from_euler
        st = run.sim.plant.state
        r, p, y = euler_from_quat(*(float(v) for v in st.q_wxyz))
        w = [float(v) for v in st.omega_frd_rad_s]
        run.sim.plant.reset_state(q_wxyz=quat_from_euler(r + math.radians(25.0), p, y),
                                  omega_frd_rad_s=[w[0] + 2.0, w[1], w[2]])
        self.at_s, self.t0_s = run.sim_ns * 1e-9, t0


def test_goaround_after_a_kick_before_the_commit_point_climbs_replans_and_lands():
    kick = RollKick(1.5)
    run, res = _run(on_step=kick)
    m = res.metrics
    assert kick.at_s is not None
    assert res.mission.ok, res.mission.reason
    assert m["go_arounds"] == 1 and m["go_around_reasons"].startswith("predicted touchdown error too large: roll")
    assert res.mission.go_around_reasons == run.mission.core.go_around_reasons
    # the landing that touched down is a new plan, started after the climb back to the start height
    assert m["t0_s"] > kick.at_s + 2.0
    tr = res.trace
    climb = tr["phase"] == 3
    assert climb.any()
    assert tr["height"][climb].min() > 0.5                     # never near the ground while climbing out
    assert res.truth["armed"] is False and res.truth["px4_landed"] is True and not res.truth["tipped"]
    assert m["landed_ok"] and m["touchdown_attitude_error_rad"] < 0.01 and m["landing_point_error_m"] < 0.02


def test_goaround_after_a_rangefinder_dropout_lands_on_the_second_approach():
    win: list[float] = []

    def start(run):
        if not win and run.mission.core.t0_s is not None and run.sim_ns * 1e-9 >= run.mission.core.t0_s + 1.0:
            win.append(run.sim_ns * 1e-9)

    def drop(frame: bytes, t: float):
        return None if (win and win[0] <= t < win[0] + 0.5 and frame_msg_id(frame) == DISTANCE_SENSOR) else frame
    run, res = _run(downlink_filter=drop, on_step=start)
    assert res.mission.ok, res.mission.reason
    assert res.metrics["go_arounds"] == 1
    assert res.metrics["go_around_reasons"] == "estimate degraded: no rangefinder sample for 300 ms"
    assert res.metrics["landed_ok"] and res.truth["armed"] is False


def test_goaround_every_approach_failing_ends_in_px4_land_after_the_retries():
    # the rangefinder drops out 1 s into every approach
    wins: dict[float, float] = {}

    def start(run):
        t0 = run.mission.core.t0_s
        if t0 is not None and t0 not in wins and run.sim_ns * 1e-9 >= t0 + 1.0:
            wins[t0] = run.sim_ns * 1e-9

    def drop(frame: bytes, t: float):
        hit = any(a <= t < a + 0.5 for a in wins.values())
        return None if (hit and frame_msg_id(frame) == DISTANCE_SENSOR) else frame
    run, res = _run(downlink_filter=drop, on_step=start)
    assert not res.mission.ok
    assert len(wins) == 3                                      # three approaches flown
    assert res.mission.go_arounds == 2 == res.metrics["go_arounds"]
    assert "no go-around left after 2" in res.mission.reason, res.mission.reason
    assert run.sim.commander.mode is Mode.AUTO_LAND and run.sim.commander.armed   # failsafe.abort_action is hold
    assert run.mission.state == "handed_to_px4"


def test_goaround_disabled_keeps_the_abort_to_px4_hold():
    run, res = _run({"goaround.retries": 0}, on_step=RollKick(1.5))
    assert not res.mission.ok
    assert res.mission.reason.startswith("predicted touchdown error too large: roll"), res.mission.reason
    assert res.mission.go_arounds == 0 and res.metrics["go_arounds"] == 0
    assert run.sim.commander.mode is Mode.AUTO_LOITER and run.sim.commander.armed
