"""The companion against a real PX4 SITL (SIH): PX4's own view (its ULog) beside ours.

Each test starts its own PX4 instance (conftest), runs ``companion fly`` / ``companion params`` as a
user would, stops PX4 and reads the ULog PX4 wrote for the armed period: ground truth
(``vehicle_local_position_groundtruth``, ``vehicle_attitude_groundtruth``), ``vehicle_status``
and ``vehicle_land_detected``. Touchdown numbers are printed (``pytest -s``) for the README.

The scenarios that our SITL must fly the same way (full mission from the ground, takeover with
both backends, a GCS mode switch mid-landing) take the ``autopilot`` fixture: each runs once
against our SITL and once against PX4, asserting on that autopilot's own record
(:mod:`autopilots`: PX4's ULog, our SITL's ``--result``).
"""

from __future__ import annotations

import signal
import socket
import subprocess
import time
from pathlib import Path

import pytest

import autopilots
import px4sitl
from px4sitl import (NAV_STATE_AUTO_LAND, NAV_STATE_AUTO_LOITER, NAV_STATE_OFFBOARD, PX4_AUTO_LOITER,
                     PX4_MAIN_AUTO, Companion, Px4)

pytestmark = [pytest.mark.slow, pytest.mark.realtime]

#: from 12 flights with tests/px4/sih_vehicle.toml (4 each: takeover pymavlink, takeover MAVSDK, full
#: mission; PX4 ground truth, machine at load 2-6), all landed and disarmed: tilt 6.7-20.6 mrad,
#: drift 0.05-0.91 m, down 0.05-0.45 m/s but 0.51-0.78 in four (the companion's height estimate was
#: ~4 cm low when it cut the thrust: tests/px4/README.md). Margins about 1/3 over the worst
MAX_TOUCHDOWN_DOWN_M_S = 1.0
MAX_TOUCHDOWN_TILT_MRAD = 60.0   # a later CI run: 29.5; PX4 SIH's EKF attitude itself is 17-35 mrad off
                                 # the truth at rest (report --ulog), and the companion lands in it
MAX_DRIFT_M = 1.2
ARMING_STATE_STANDBY = 1     # vehicle_status.arming_state: disarmed


def _ulog(px4: Px4):
    logs = px4.ulogs()
    assert logs, "PX4 wrote no ULog:\n" + px4.output()[-2000:]
    return px4sitl.load_ulog(logs[-1])


def _hover(px4: Px4) -> None:
    gcs = px4.gcs()
    try:
        gcs.take_off_to_hover(1.5)
    finally:
        gcs.close()


def _after_offboard(ulog, states: list[tuple[float, int, int]]) -> list[int]:
    t_off = next(t for t, n, _ in states if n == NAV_STATE_OFFBOARD)
    return [n for t, n, _ in states if t >= t_off]


def _landed_disarmed(ulog) -> None:
    states = px4sitl.nav_states(ulog)
    assert states[-1][2] == ARMING_STATE_STANDBY, f"not disarmed at the end: {states}"
    fault = px4sitl.disarm_fault(ulog)
    assert fault is None, fault


def _landing_ok(ap, label: str, max_down_m_s: float = MAX_TOUCHDOWN_DOWN_M_S) -> list[tuple[float, str, bool]]:
    """The autopilot's own record: landed and disarmed at the end, still in OFFBOARD (PX4 stays
    there after an OFFBOARD landing), touchdown within the bounds; returns its mode history."""
    ap.stop()
    assert autopilots.landed_disarmed(ap), f"{ap.kind}: not landed and disarmed at the end"
    states = autopilots.history(ap)
    assert states[-1][1:] == ("OFFBOARD", False), states[-3:]
    td = autopilots.touchdown(ap)
    print("\n" + td.line(f"{ap.kind} {label}",
                          "PX4 ground truth" if ap.kind == "px4" else "our SITL's plant"))
    assert td.v_down_m_s <= max_down_m_s and td.tilt_mrad <= MAX_TOUCHDOWN_TILT_MRAD, td
    assert td.drift_m <= MAX_DRIFT_M
    return states


@pytest.mark.parametrize("backend", ["pymavlink", "mavsdk"])
def test_takeover_after_our_takeoff_lands_and_disarms(autopilot, backend, tmp_path):
    _hover(autopilot)
    comp = Companion(autopilot, "--takeover", *autopilot.companion_args, backend=backend,
                     log=tmp_path / "fly.mcap", config=autopilot.vehicle_config)
    rc, out, err = comp.finish(90.0)
    assert rc == 0, err[-3000:]
    assert "landed and disarmed" in out
    _landing_ok(autopilot, f"takeover {backend}")


#: issue 20: touchdown sensed, never cut in the air: <= 0.4 m/s down. The full missions from the
#: ground with --backend mavsdk hit at 0.91-1.17 m/s (3 of 3, PX4 ground truth) before the plane
#: offset tracked the EKF's drift (0.09-0.12 m/s off the truth near the ground in those flights:
#: contact was declared 0.14-0.24 s before the truth touchdown); this test would have caught it
MAX_MISSION_TOUCHDOWN_DOWN_M_S = 0.4


@pytest.mark.parametrize("backend", ["pymavlink", "mavsdk"])
def test_full_mission_from_the_ground(autopilot, backend, tmp_path):
    comp = Companion(autopilot, *autopilot.companion_args, backend=backend, log=tmp_path / "fly.mcap",
                     config=autopilot.vehicle_config)
    rc, out, err = comp.finish(120.0)
    assert rc == 0, err[-3000:]
    # the mission waited through the landed_state TAKEOFF and the Hold afterwards
    assert "mission: takeoff " in err and "mission: hover_before_takeover " in err
    states = _landing_ok(autopilot, f"full mission {backend}", max_down_m_s=MAX_MISSION_TOUCHDOWN_DOWN_M_S)
    modes = [m for _, m, _ in states]
    assert modes[0] == "AUTO_LOITER" and "AUTO_TAKEOFF" in modes
    assert modes.index("AUTO_TAKEOFF") < modes.index("OFFBOARD")


def _params(px4: Px4, action: str, *files: str) -> subprocess.CompletedProcess:
    return subprocess.run(px4sitl.companion_cmd("params", action, *files, "--connect", px4.url),
                          env=px4sitl.companion_env(), capture_output=True, text=True, timeout=120,
                          cwd=str(px4sitl.REPO))


def test_params_check_and_apply_with_the_shipped_files(px4_defaults):
    all_file = "firmware_params/slope_lander_all.params"
    before = _params(px4_defaults, "check", all_file)
    assert before.returncode == 1 and "DIFFERENT" in before.stdout      # PX4 defaults differ
    assert "MISSING" not in before.stdout, before.stdout                 # every name exists on PX4
    applied = _params(px4_defaults, "apply", all_file)
    assert applied.returncode == 0, applied.stdout + applied.stderr
    after = _params(px4_defaults, "check", all_file)
    assert after.returncode == 0 and "0 different/failed, 0 missing" in after.stdout, after.stdout
    # the serial-port file is hardware only: on SITL its names are reported missing, not skipped
    hw = _params(px4_defaults, "check", "firmware_params/hardware_telem2.params")
    assert hw.returncode == 1 and hw.stdout.count("MISSING on vehicle") == 2, hw.stdout
    # with the applied file PX4 still arms over MAVLink without an RC (COM_RC_IN_MODE)
    gcs = px4_defaults.gcs()
    try:
        gcs.wait_ready()
        gcs.arm(timeout_s=20.0)
        assert gcs.command(400, 0) == 0     # disarm again
    finally:
        gcs.close()


def _fly_until_landing(px4: Px4, tmp_path: Path, *args: str, url: str | None = None,
                       config: Path | None = px4sitl.SIH_VEHICLE) -> Companion:
    _hover(px4)
    comp = Companion(px4, "--takeover", *args, url=url, log=tmp_path / "fly.mcap", config=config)
    comp.wait_state("landing", 40.0)
    return comp


def _wait_px4(px4: Px4, pred, timeout_s: float, what: str) -> None:
    gcs = px4.gcs()
    try:
        gcs.wait(pred(gcs), timeout_s, what)
    finally:
        gcs.close()


def test_companion_killed_mid_landing_px4_offboard_loss_action_lands(px4, tmp_path):
    comp = _fly_until_landing(px4, tmp_path)
    time.sleep(0.5)
    comp.proc.kill()
    comp.finish(10.0)
    _wait_px4(px4, lambda g: lambda: g.hb is not None and not g.armed, 40.0, "PX4 to land and disarm")
    px4.stop()
    ulog = _ulog(px4)
    _landed_disarmed(ulog)
    after = _after_offboard(ulog, px4sitl.nav_states(ulog))
    # COM_OBL_RC_ACT = 4: OFFBOARD -> AUTO_LAND after COM_OF_LOSS_T
    assert after[:2] == [NAV_STATE_OFFBOARD, NAV_STATE_AUTO_LAND], after


def _in_hold_then_land(gcs) -> None:
    """The vehicle is in Hold and still armed; the GCS lands it and PX4 disarms."""
    gcs.pump(1.0)
    assert gcs.mode() == (PX4_MAIN_AUTO, PX4_AUTO_LOITER) and gcs.armed
    gcs.set_mode(PX4_MAIN_AUTO, 6)
    gcs.wait(lambda: not gcs.armed, 40.0, "Land and disarm")


def _offboard_then_hold(ap) -> None:
    """The autopilot's own record: from OFFBOARD straight to Hold."""
    ap.stop()
    after = autopilots.after(autopilots.history(ap), "OFFBOARD")
    assert after[:2] == ["OFFBOARD", "AUTO_LOITER"], after


def test_gcs_mode_switch_mid_landing_companion_stands_down(autopilot, tmp_path):
    comp = _fly_until_landing(autopilot, tmp_path, *autopilot.companion_args,
                              config=autopilot.vehicle_config)
    time.sleep(0.5)
    gcs = autopilot.gcs()
    try:
        gcs.wait_ready()
        assert gcs.set_mode(PX4_MAIN_AUTO, PX4_AUTO_LOITER, retries=3) == 0
        rc, out, err = comp.finish(20.0)
        assert rc == 1, err[-2000:]
        assert "offboard lost" in err
        _in_hold_then_land(gcs)                   # nobody fought the GCS
    finally:
        gcs.close()
        comp.finish(5.0)        # never leave the companion (and its pipes) behind on a failure
    _offboard_then_hold(autopilot)


def test_ctrl_c_mid_landing_hands_the_vehicle_to_hold(px4, tmp_path):
    comp = _fly_until_landing(px4, tmp_path)
    time.sleep(0.5)
    comp.proc.send_signal(signal.SIGINT)
    rc, out, err = comp.finish(20.0)
    assert rc == 1, err[-2000:]
    assert "user abort" in err and "handed_to_px4" in err
    gcs = px4.gcs()
    try:
        gcs.wait(lambda: gcs.hb is not None, 5.0, "HEARTBEAT")
        _in_hold_then_land(gcs)
    finally:
        gcs.close()
        comp.finish(5.0)        # never leave the companion (and its pipes) behind on a failure
    _offboard_then_hold(px4)


def _free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def test_stale_telemetry_mid_landing_companion_stops_px4_lands(px4, tmp_path):
    """A 1.5 s cut of the link (harness.faultproxy between PX4 and the companion), 1 s into the
    landing: the companion's stale-telemetry failsafe stops it, PX4's offboard loss lands."""
    port = _free_udp_port()
    # settle_s (2 s) + 1 s after OFFBOARD: inside the landing
    proxy = subprocess.Popen([px4sitl.PY, "-m", "harness.faultproxy", "--listen", str(px4.api_port),
                              "--sitl", str(14580 + px4.instance), "--companion", str(port),
                              "--cut-after-offboard", "3.0:1.5"],
                             env=px4sitl.companion_env(), stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL)
    try:
        comp = _fly_until_landing(px4, tmp_path, url=f"udpin://127.0.0.1:{port}")
        rc, out, err = comp.finish(30.0)
        assert rc == 1, err[-2000:]
        assert "stale telemetry" in err, err[-2000:]
        _wait_px4(px4, lambda g: lambda: g.hb is not None and not g.armed, 40.0, "PX4 to land and disarm")
    finally:
        proxy.terminate()
        proxy.wait(10)
    px4.stop()
    ulog = _ulog(px4)
    _landed_disarmed(ulog)
    after = _after_offboard(ulog, px4sitl.nav_states(ulog))
    assert after[1] in (NAV_STATE_AUTO_LAND, NAV_STATE_AUTO_LOITER), after


def test_this_px4_build_signs_its_frames_with_signing_configured_off(px4):
    """What this build does about MAVLink 2 signing: ``MAV_SIGN_CFG`` exists and is 0 (incoming
    signatures not required: the companion's unsigned commands are accepted, see the flights
    above), yet every frame PX4 sends carries the SIGNED flag and a 13-byte signature (link id 255)
    with a key of its own (``<workdir>/mavlink/mavlink-signing-key.bin`` is empty at the start; an
    all-zero key does not verify it). A companion without a key takes the frames as they are."""
    gcs = px4.gcs()
    gcs.wait_ready()
    gcs.conn.mav.param_request_read_send(px4.sysid, 1, b"MAV_SIGN_CFG", -1)
    end, value, flags, link_ids = time.monotonic() + 5.0, None, [], set()
    while time.monotonic() < end and (value is None or len(flags) < 50):
        m = gcs.conn.recv_match(blocking=True, timeout=0.2)
        if m is None or m.get_srcSystem() != px4.sysid:
            continue
        buf = m.get_msgbuf()
        flags.append(bool(m.get_header().incompat_flags & 1))      # MAVLINK_IFLAG_SIGNED
        if flags[-1]:
            link_ids.add(buf[-13])
        if m.get_type() == "PARAM_VALUE" and m.param_id == "MAV_SIGN_CFG":
            value = m.param_value
    assert value is not None, "no MAV_SIGN_CFG on this build"
    assert value == 0.0           # INT32 0 has the same bytes as float 0
    assert len(flags) >= 50 and all(flags), f"{flags.count(False)} of {len(flags)} frames unsigned"
    assert link_ids == {255}
    print(f"\nsigning: MAV_SIGN_CFG = 0, {len(flags)} of {len(flags)} frames signed, link id {link_ids}")
