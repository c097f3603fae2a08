"""The companion mission against the lockstep SITL through real MAVLink bytes: the landing and
every failsafe a flight-software reviewer asks for (each one injected into the real byte path or
the SITL's PX4 logic, never into our own classes)."""

from __future__ import annotations

import asyncio
import math
import struct

import pytest

from companion.config import load_config
from harness.lockstep import DemoOptions, LockstepRun
from sitl.commander import Mode


def _msg_id(frame: bytes) -> int:
    if frame[:1] == b"\xfd" and len(frame) >= 10:
        return frame[7] | frame[8] << 8 | frame[9] << 16
    if frame[:1] == b"\xfe" and len(frame) >= 6:
        return frame[5]
    return -1


def _run(cfg_over=None, opts=None, **kw):
    cfg = load_config(None, cfg_over or {})
    run = LockstepRun(cfg, opts or DemoOptions(max_sim_s=40.0), **kw)
    return run, asyncio.run(asyncio.wait_for(run.run(), timeout=120))


def _after_t0(run, dt: float) -> bool:
    t0 = run.mission.core.t0_s
    return t0 is not None and run.sim_ns * 1e-9 >= t0 + dt


def test_demo_lands_on_a_10deg_slope_with_paper_mismatch_and_disarms():
    run, res = _run(opts=DemoOptions(mismatch="paper", seed=1, max_sim_s=40.0))
    m = res.metrics
    assert res.mission.ok, res.mission.reason
    assert res.truth["armed"] is False and res.truth["px4_landed"] is True   # PX4's land detector + auto-disarm
    assert not res.truth["tipped"]
    assert m["touchdown_attitude_error_rad"] < 0.006
    assert abs(m["height_error_at_tf_m"]) < 0.006
    assert abs(m["touchdown_time_s"] - m["tf_s"]) < 0.06
    assert m["loop_missed_ticks"] == 0
    assert m["loop_ticks"] > 2000


def test_failsafe_offboard_rejected_leaves_the_vehicle_holding():
    # the setpoint stream never reaches PX4 (SET_ATTITUDE_TARGET, id 82, lost on the way):
    # PX4 answers DO_SET_MODE(OFFBOARD) with TEMPORARILY_REJECTED
    run, res = _run(uplink_filter=lambda frame, t: None if _msg_id(frame) == 82 else frame)
    assert not res.mission.ok
    assert res.mission.reason.startswith("offboard rejected"), res.mission.reason
    assert "MAV_RESULT 1" in res.mission.reason
    assert run.sim.commander.mode is Mode.AUTO_LOITER and run.sim.commander.armed
    assert run.mission.core.t0_s is None                      # never started the landing


def test_preflight_refuses_unsafe_px4_parameters_before_touching_the_vehicle():
    run, res = _run(param_overrides={"MAV_FWDEXTSP": 0, "COM_OF_LOSS_T": 5.0})
    assert not res.mission.ok
    assert res.mission.reason.startswith("unsafe PX4 parameters"), res.mission.reason
    assert "MAV_FWDEXTSP" in res.mission.reason and "COM_OF_LOSS_T" in res.mission.reason
    assert run.mission.core.ticks == 0                        # not a single setpoint sent
    assert run.sim.commander.mode is Mode.AUTO_LOITER


def test_failsafe_offboard_lost_when_the_pilot_switches_mode():
    def pilot(run):
        if _after_t0(run, 1.0) and run.sim.commander.mode is Mode.OFFBOARD:
            run.sim.commander.request_mode(Mode.AUTO_LOITER)      # e.g. a GCS / RC mode switch
    run, res = _run(on_step=pilot)
    assert not res.mission.ok
    assert res.mission.reason.startswith("offboard lost"), res.mission.reason
    assert run.sim.commander.mode is Mode.AUTO_LOITER         # we did not fight the pilot
    assert run.sim.plant.state.pos_ned_m[2] < -0.3            # still flying, holding


def test_failsafe_stale_telemetry_hands_over_to_hold():
    def drop_attitude(frame: bytes, t: float):
        return None if (_msg_id(frame) == 30 and t > t_cut[0]) else frame
    t_cut = [math.inf]

    def arm_cut(run):
        if _after_t0(run, 1.5) and t_cut[0] == math.inf:
            t_cut[0] = run.sim_ns * 1e-9
    run, res = _run(downlink_filter=drop_attitude, on_step=arm_cut)
    assert not res.mission.ok
    assert "stale" in res.mission.reason, res.mission.reason
    assert run.sim.commander.mode is Mode.AUTO_LOITER
    assert not res.truth["tipped"]


def test_failsafe_nan_telemetry_is_rejected_counted_and_ends_in_hold():
    """ATTITUDE frames rewritten with NaN roll (valid CRC): never propagated, counted, then stale."""
    from pymavlink.dialects.v20 import common as mavlink
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    mav.robust_parsing = True

    def nan_attitude(frame: bytes, t: float):
        if _msg_id(frame) == 30 and _after_t0(run_ref[0], 1.0):
            msgs = mav.parse_buffer(frame) or []
            for m in msgs:
                out = mavlink.MAVLink_attitude_message(m.time_boot_ms, float("nan"), m.pitch, m.yaw,
                                                       m.rollspeed, m.pitchspeed, m.yawspeed)
                return out.pack(mav)
        return frame
    cfg = load_config(None, {})
    run = LockstepRun(cfg, DemoOptions(max_sim_s=40.0), downlink_filter=nan_attitude)
    run_ref = [run]
    res = asyncio.run(asyncio.wait_for(run.run(), timeout=120))
    assert not res.mission.ok and "stale" in res.mission.reason, res.mission.reason
    assert run.mission.core.estimator.rejected["attitude_nonfinite"] > 5
    assert run.sim.commander.mode is Mode.AUTO_LOITER


def test_failsafe_link_loss_px4_offboard_loss_action_takes_over():
    cut = [False]

    def cutter(run):
        if _after_t0(run, 1.0):
            cut[0] = True
    flt = (lambda frame, t: None if cut[0] else frame)
    run, res = _run({"failsafe.abort_action": "hold"}, param_overrides={"COM_OBL_RC_ACT": 4},
                    uplink_filter=flt, downlink_filter=flt, on_step=cutter,
                    opts=DemoOptions(max_sim_s=45.0))
    assert not res.mission.ok
    assert "stale" in res.mission.reason or "link" in res.mission.reason, res.mission.reason
    ev = res.truth["failsafe_events"]
    assert ev, "PX4's offboard-loss failsafe must have fired"
    # COM_OBL_RC_ACT = 4 (Land): PX4 lands the vehicle by itself; it must not fall
    assert run.sim.commander.mode in (Mode.AUTO_LAND, Mode.AUTO_LOITER)
    assert not res.truth["tipped"]


def test_failsafe_tracking_error_too_large_aborts_before_touchdown():
    # no RC and a heavy vehicle: the height falls away from the reference
    run, res = _run({"failsafe.max_height_error_m": 0.05},
                    opts=DemoOptions(mismatch="paper", rc=False, max_sim_s=40.0))
    assert not res.mission.ok
    assert res.mission.reason.startswith("predicted touchdown error too large"), res.mission.reason
    assert run.sim.commander.mode is Mode.AUTO_LOITER


def test_failsafe_user_abort_first_ctrl_c_hands_over_to_hold():
    def ctrl_c(run):
        if _after_t0(run, 2.0):
            run.mission.stop.set()
    run, res = _run(on_step=ctrl_c)
    assert not res.mission.ok and res.mission.reason.startswith("user abort"), res.mission.reason
    assert run.sim.commander.mode is Mode.AUTO_LOITER and run.sim.commander.armed
    assert run.sim.plant.state.pos_ned_m[2] < -0.3


def test_ctrl_c_after_touchdown_stops_at_once_and_px4_disarms_on_the_ground():
    seen = {}

    def ctrl_c(run):
        if run.mission.state == "touchdown" and "t" not in seen:
            seen["t"] = run.sim_ns * 1e-9
            run.mission.stop.set()
    run, res = _run(on_step=ctrl_c)
    assert "t" in seen
    assert not res.mission.ok and res.mission.reason.startswith("user abort (Ctrl-C) after touchdown")
    assert run.mission.state == "touchdown"          # nothing sent: no hand-over on the ground
    # the mission stopped within a poll (50 ms), not after the 6 s disarm wait
    assert run.sim_ns * 1e-9 - seen["t"] < 1.0
    run.sim.run_until(run.sim.t_s + 15.0)           # no setpoints: offboard loss, then the land detector
    truth = run.sim.result()
    assert not run.sim.commander.armed
    assert truth["landed_ok"] and not truth["tipped"], truth


def test_full_mission_from_the_ground_takeoff_reposition_land_disarm():
    run, res = _run(opts=DemoOptions(start="ground", max_sim_s=60.0))
    assert res.mission.ok, res.mission.reason
    assert run.mission.state == "disarmed"
    assert res.truth["on_patch"] and not res.truth["tipped"]
    assert res.metrics["touchdown_attitude_error_rad"] < 0.01
    assert res.truth["armed"] is False
