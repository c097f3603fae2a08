"""Our SITL against real PX4 (SIH) on the checks that need no flight: the same test, both autopilots.

One instance of each autopilot serves the module's three checks (``flight`` marker: :func:`_checks`
runs boot state, then stream rates, then the arming refusal on it and records what it saw; PX4
boots once), the two autopilots at the same time. What PX4 main SIH did here is the
reference (tests/px4/README.md, ``shared/px4-sitl/README.md``); our SITL must do the same.
"""

from __future__ import annotations

import collections
import time

import pytest

import autopilots
from px4sitl import M, PX4_AUTO_LOITER, PX4_MAIN_AUTO, PX4_MAIN_OFFBOARD

pytestmark = [pytest.mark.slow, pytest.mark.realtime]

MAV_RESULT_ACCEPTED, MAV_RESULT_TEMPORARILY_REJECTED = 0, 1


def _api(ap):
    """A companion's socket on the autopilot's API link (PX4 sends to 14540+N)."""
    from pymavlink import mavutil
    return mavutil.mavlink_connection(f"udpin:0.0.0.0:{ap.api_port}", source_system=1,
                                      source_component=191, dialect="common")


def _rates(ap, api, gcs, seconds: float) -> dict[str, float]:
    """Messages per second of each type on the API link over ``seconds`` (backlog drained first)."""
    while api.recv_match(blocking=False) is not None:
        pass
    counts: collections.Counter = collections.Counter()
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        m = api.recv_match(blocking=True, timeout=0.1)
        gcs.pump(0)
        if m is not None and m.get_srcSystem() == ap.sysid:
            counts[m.get_type()] += 1
    return {k: v / seconds for k, v in counts.items()}


#: PX4's Onboard defaults (mavlink_main.cpp, MAVLINK_MODE_ONBOARD) that a companion reads, Hz, and
#: the band each arrived in: on PX4 main SIH (6-10 s windows, load 3-5 from other jobs)
#: ATTITUDE 87-100, GLOBAL_POSITION_INT 35-43 in the first 20 s after boot and 50 later, the
#: others within 1 %
DEFAULT_HZ = {"ATTITUDE": (100, 0.8, 1.05), "HIGHRES_IMU": (50, 0.9, 1.05),
              "GLOBAL_POSITION_INT": (50, 0.6, 1.05), "LOCAL_POSITION_NED": (30, 0.9, 1.05),
              "ATTITUDE_TARGET": (10, 0.85, 1.1), "DISTANCE_SENSOR": (10, 0.85, 1.1),
              "EXTENDED_SYS_STATE": (5, 0.8, 1.2)}
#: SET_MESSAGE_INTERVAL asked -> delivered band (Hz). PX4 main SIH: ATTITUDE 250 -> 200-225 (its
#: mavlink thread sometimes runs before EKF2 published the tick; our SITL: 250), HIGHRES_IMU 250 ->
#: 246, LOCAL_POSITION_NED 250 -> 124.5 (a 125 Hz topic), DISTANCE_SENSOR 100 -> 49.8 (50 Hz)
ASKED = {30: 250.0, 105: 250.0, 32: 250.0, 132: 100.0}
ASKED_BAND = {"ATTITUDE": (190, 255), "HIGHRES_IMU": (225, 255), "LOCAL_POSITION_NED": (112, 130),
              "DISTANCE_SENSOR": (45, 53)}




def _checks(tmp, autopilot: str, px4_build) -> dict:
    """Boot state, stream rates, then the arming refusal, in that order on one fresh instance of
    ``autopilot``; what each step saw (the tests assert on it)."""
    ap = autopilots.start(autopilot, tmp, px4_build)
    rec: dict = {"kind": ap.kind}
    try:
        gcs = ap.gcs()
        gcs.wait_ready()
        rec["boot"] = (gcs.mode(), gcs.armed)
        api = _api(ap)
        try:
            api.recv_match(blocking=True, timeout=5)
            rec["default_hz"] = _rates(ap, api, gcs, 6.0)
            for mid, hz in ASKED.items():
                api.mav.command_long_send(ap.sysid, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, mid, 1e6 / hz,
                                          0, 0, 0, 0, 0)
            time.sleep(0.5)
            rec["asked_hz"] = _rates(ap, api, gcs, 6.0)
        finally:
            for mid in ASKED:     # back to the defaults (interval 0) for the next check
                api.mav.command_long_send(ap.sysid, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, mid, 0, 0, 0, 0, 0, 0)
            api.close()
        api = _api(ap)
        try:
            rec["arming"] = _arming_in_offboard(ap, gcs, api)
        finally:
            api.close()
    finally:
        ap.stop()
    return rec


def _arming_in_offboard(ap, gcs, api) -> dict:
    """OFFBOARD entered on the ground with a setpoint stream, the stream stopped 2 s, an arm
    request, then Hold and arming again; what each step answered."""
    out: dict = {}
    gcs.arm(timeout_s=30.0)                 # armable in Hold (PX4: once the heading is valid); raises if not
    out["disarm_in_hold"] = gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0)
    gcs.wait(lambda: not gcs.armed, 3.0, "disarmed")

    def stream(seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            api.mav.set_attitude_target_send(0, ap.sysid, 1, 128, [1, 0, 0, 0], 0, 0, 0, 0.0)
            gcs.pump(0.02)
    stream(1.5)
    out["offboard_ack"] = gcs.set_mode(PX4_MAIN_OFFBOARD, 0, retries=3)
    stream(0.3)
    gcs.pump(2.0)                           # the stream stopped 2 s ago (COM_OF_LOSS_T 0.5 s)
    out["after_stream"] = (gcs.mode(), gcs.armed)
    n0 = len(gcs.texts)
    out["arm_ack"] = gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    gcs.pump(0.5)
    out["texts"] = gcs.texts[n0:]
    out["armed_after_refusal"] = gcs.armed
    out["hold_ack"] = gcs.set_mode(PX4_MAIN_AUTO, PX4_AUTO_LOITER, retries=3)
    try:
        gcs.arm(timeout_s=10.0)
        out["armed_in_hold"] = True
        out["disarm_again"] = gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0)
    except TimeoutError as exc:
        out["armed_in_hold"] = str(exc)
    return out


CHECKS = pytest.mark.flight.with_args(_checks)       # one instance per autopilot, its three checks
AUTOPILOTS = pytest.mark.parametrize("autopilot", ["sitl", "px4"])


@CHECKS
@AUTOPILOTS
def test_boot_on_the_ground_is_hold_disarmed(flight, autopilot):
    assert flight["boot"] == ((PX4_MAIN_AUTO, PX4_AUTO_LOITER), False), flight["boot"]


@CHECKS
@AUTOPILOTS
def test_stream_rates_default_and_asked_for(flight, autopilot):
    got = flight["default_hz"]
    print(f"\n{autopilot} default: " + ", ".join(f"{k} {got.get(k, 0):.1f}" for k in DEFAULT_HZ))
    for name, (hz, lo, hi) in DEFAULT_HZ.items():
        assert lo * hz <= got.get(name, 0.0) <= hi * hz, (name, got.get(name))
    assert 0.6 <= got.get("HEARTBEAT", 0.0) <= 1.4
    got = flight["asked_hz"]
    print(f"{autopilot} asked {ASKED}: " + ", ".join(f"{k} {got.get(k, 0):.1f}" for k in ASKED_BAND))
    for name, (lo, hi) in ASKED_BAND.items():
        assert lo <= got.get(name, 0.0) <= hi, (name, got.get(name))


@CHECKS
@AUTOPILOTS
def test_arming_in_offboard_without_a_stream_is_refused_until_hold(flight, autopilot):
    """OFFBOARD entered on the ground with a setpoint stream, the stream stopped: the vehicle stays
    in OFFBOARD disarmed (no failsafe while disarmed), arming is refused with PX4's one generic
    text; selecting Hold makes it armable again (the state an OFFBOARD landing leaves behind)."""
    a = flight["arming"]
    assert a["disarm_in_hold"] == MAV_RESULT_ACCEPTED     # armed in Hold, disarmed again
    assert a["offboard_ack"] == MAV_RESULT_ACCEPTED
    assert a["after_stream"] == ((PX4_MAIN_OFFBOARD, 0), False), a["after_stream"]
    assert a["arm_ack"] == MAV_RESULT_TEMPORARILY_REJECTED
    assert "Arming denied: Resolve system health failures first" in "".join(a["texts"]), a["texts"]
    assert not a["armed_after_refusal"]
    assert a["hold_ack"] == MAV_RESULT_ACCEPTED
    assert a["armed_in_hold"] is True, a["armed_in_hold"]
    assert a["disarm_again"] == MAV_RESULT_ACCEPTED
