"""The companion against a real PX4 SITL (SIH): PX4's own view (its ULog) beside ours.

Each test's flight (:mod:`flights`; ``flight`` marker, ``tests/conftest.py``) starts its own PX4
instance, runs ``companion fly`` / ``companion params`` as a user would, stops PX4; the test reads
the ULog PX4 wrote for the armed period: ground truth (``vehicle_local_position_groundtruth``,
``vehicle_attitude_groundtruth``), ``vehicle_status`` and ``vehicle_land_detected``. Touchdown
numbers are printed (``pytest -s``) for the README. Each flight has its own instance (one by one
by default; ``SLOPE_TEST_CONCURRENT_FLIGHTS``, tests/px4/README.md).

The scenarios that our SITL must fly the same way (full mission from the ground, takeover with
both backends, a GCS mode switch mid-landing) take the ``autopilot`` parameter: each runs once
against our SITL and once against PX4, asserting on that autopilot's own record
(:mod:`autopilots`: PX4's ULog, our SITL's ``--result``).
"""

from __future__ import annotations

import pytest

import autopilots
import flights
import px4sitl
from px4sitl import NAV_STATE_AUTO_LAND, NAV_STATE_AUTO_LOITER, NAV_STATE_OFFBOARD, PX4_AUTO_LOITER, PX4_MAIN_AUTO, Px4

pytestmark = [pytest.mark.slow, pytest.mark.realtime]
AUTOPILOTS = pytest.mark.parametrize("autopilot", ["sitl", "px4"])
BACKENDS = pytest.mark.parametrize("backend", ["pymavlink", "mavsdk"])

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
    assert autopilots.landed_disarmed(ap), f"{ap.kind}: not landed and disarmed at the end"
    states = autopilots.history(ap)
    assert states[-1][1:] == ("OFFBOARD", False), states[-3:]
    td = autopilots.touchdown(ap)
    print("\n" + td.line(f"{ap.kind} {label}",
                          "PX4 ground truth" if ap.kind == "px4" else "our SITL's plant"))
    assert td.v_down_m_s <= max_down_m_s and td.tilt_mrad <= MAX_TOUCHDOWN_TILT_MRAD, td
    assert td.drift_m <= MAX_DRIFT_M
    return states


@pytest.mark.flight.with_args(flights.takeover)
@BACKENDS
@AUTOPILOTS
def test_takeover_after_our_takeoff_lands_and_disarms(flight, autopilot, backend):
    assert flight.rc == 0, flight.err[-3000:]
    assert "landed and disarmed" in flight.out
    _landing_ok(flight.ap, f"takeover {backend}")


#: issue 20: touchdown sensed, never cut in the air: <= 0.4 m/s down. The full missions from the
#: ground with --backend mavsdk hit at 0.91-1.17 m/s (3 of 3, PX4 ground truth) before the plane
#: offset tracked the EKF's drift (0.09-0.12 m/s off the truth near the ground in those flights:
#: contact was declared 0.14-0.24 s before the truth touchdown); this test would have caught it
MAX_MISSION_TOUCHDOWN_DOWN_M_S = 0.4


@pytest.mark.flight.with_args(flights.full_mission)
@BACKENDS
@AUTOPILOTS
def test_full_mission_from_the_ground(flight, autopilot, backend):
    assert flight.rc == 0, flight.err[-3000:]
    # the mission waited through the landed_state TAKEOFF and the Hold afterwards
    assert "mission: takeoff " in flight.err and "mission: hover_before_takeover " in flight.err
    states = _landing_ok(flight.ap, f"full mission {backend}", max_down_m_s=MAX_MISSION_TOUCHDOWN_DOWN_M_S)
    modes = [m for _, m, _ in states]
    assert modes[0] == "AUTO_LOITER" and "AUTO_TAKEOFF" in modes
    assert modes.index("AUTO_TAKEOFF") < modes.index("OFFBOARD")


@pytest.mark.flight.with_args(flights.params_check_apply)
def test_params_check_and_apply_with_the_shipped_files(flight):
    n = flight.notes
    before, applied, after, hw = n["before"], n["applied"], n["after"], n["hw"]
    assert before.returncode == 1 and "DIFFERENT" in before.stdout      # PX4 defaults differ
    assert "MISSING" not in before.stdout, before.stdout                 # every name exists on PX4
    assert applied.returncode == 0, applied.stdout + applied.stderr
    assert after.returncode == 0 and "0 different/failed, 0 missing" in after.stdout, after.stdout
    # the serial-port file is hardware only: on SITL its names are reported missing, not skipped
    assert hw.returncode == 1 and hw.stdout.count("MISSING on vehicle") == 2, hw.stdout
    # with the applied file PX4 still arms over MAVLink without an RC (COM_RC_IN_MODE): the flight
    # armed (it raises otherwise) and disarmed again
    assert n["disarm"] == 0


@pytest.mark.flight.with_args(flights.killed_mid_landing)
def test_companion_killed_mid_landing_px4_offboard_loss_action_lands(flight):
    ulog = _ulog(flight.ap)
    _landed_disarmed(ulog)
    after = _after_offboard(ulog, px4sitl.nav_states(ulog))
    # COM_OBL_RC_ACT = 4: OFFBOARD -> AUTO_LAND after COM_OF_LOSS_T
    assert after[:2] == [NAV_STATE_OFFBOARD, NAV_STATE_AUTO_LAND], after


def _held_then_landed(flight) -> None:
    """1 s after the companion stood down the vehicle was in Hold and still armed (the flight then
    had the GCS land it, and PX4 disarmed)."""
    hold = flight.notes["hold"]
    assert hold["mode"] == (PX4_MAIN_AUTO, PX4_AUTO_LOITER) and hold["armed"], hold


def _offboard_then_hold(ap) -> None:
    """The autopilot's own record: from OFFBOARD straight to Hold."""
    after = autopilots.after(autopilots.history(ap), "OFFBOARD")
    assert after[:2] == ["OFFBOARD", "AUTO_LOITER"], after


@pytest.mark.flight.with_args(flights.gcs_mode_switch)
@AUTOPILOTS
def test_gcs_mode_switch_mid_landing_companion_stands_down(flight, autopilot):
    assert flight.notes["ack"] == 0
    assert flight.rc == 1, flight.err[-2000:]
    assert "offboard lost" in flight.err
    _held_then_landed(flight)                   # nobody fought the GCS
    _offboard_then_hold(flight.ap)


@pytest.mark.flight.with_args(flights.ctrl_c_mid_landing)
def test_ctrl_c_mid_landing_hands_the_vehicle_to_hold(flight):
    assert flight.rc == 1, flight.err[-2000:]
    assert "user abort" in flight.err and "handed_to_px4" in flight.err
    _held_then_landed(flight)
    _offboard_then_hold(flight.ap)


@pytest.mark.flight.with_args(flights.stale_telemetry_mid_landing)
def test_stale_telemetry_mid_landing_companion_stops_px4_lands(flight):
    """A 1.5 s cut of the link (harness.faultproxy between PX4 and the companion), 1 s into the
    landing: the companion's stale-telemetry failsafe stops it, PX4's offboard loss lands."""
    assert flight.rc == 1, flight.err[-2000:]
    assert "stale telemetry" in flight.err, flight.err[-2000:]
    ulog = _ulog(flight.ap)
    _landed_disarmed(ulog)
    after = _after_offboard(ulog, px4sitl.nav_states(ulog))
    assert after[1] in (NAV_STATE_AUTO_LAND, NAV_STATE_AUTO_LOITER), after


@pytest.mark.flight.with_args(flights.signing_frames)
def test_this_px4_build_signs_its_frames_with_signing_configured_off(flight):
    """What this build does about MAVLink 2 signing: ``MAV_SIGN_CFG`` exists and is 0 (incoming
    signatures not required: the companion's unsigned commands are accepted, see the flights
    above), yet every frame PX4 sends carries the SIGNED flag and a 13-byte signature (link id 255)
    with a key of its own (``<workdir>/mavlink/mavlink-signing-key.bin`` is empty at the start; an
    all-zero key does not verify it). A companion without a key takes the frames as they are."""
    value, flags, link_ids = flight.notes["value"], flight.notes["flags"], flight.notes["link_ids"]
    assert value is not None, "no MAV_SIGN_CFG on this build"
    assert value == 0.0           # INT32 0 has the same bytes as float 0
    assert len(flags) >= 50 and all(flags), f"{flags.count(False)} of {len(flags)} frames unsigned"
    assert link_ids == {255}
    print(f"\nsigning: MAV_SIGN_CFG = 0, {len(flags)} of {len(flags)} frames signed, link id {link_ids}")
