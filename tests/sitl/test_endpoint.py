"""Unit and lockstep tests of the SITL autopilot: params, rate loop, allocator, commander, endpoint."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as M

from sitl.commander import Mode, MavResult
from sitl.params import INT32, REAL32, ParamError, ParamStore, UnknownParamError, wire_decode, wire_encode
from sitl.plant import PlantConfig
from sitl.rate_control import (RATE_LOOP_TAU_S, YAW_RATE_LOOP_TAU_S, Allocator, LowPass2p,
                               RateController, rate_loop_period_steps)
from sitl.sim import SimConfig, Simulation
from sitl.vehicle import mismatch_paper, paper_vehicle

NAN = math.nan


class Peer:
    """A companion on the in-memory lockstep port: pymavlink dialect as a sans-I/O codec."""

    def __init__(self, sim: Simulation, sysid: int = 245, compid: int = 190) -> None:
        self.sim = sim
        self.mav = M.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.mav.robust_parsing = True
        self.msgs: list[tuple[float, object]] = []
        self.frames: list[bytes] = []
        self.last: dict[str, object] = {}
        sim.set_receiver(self._rx)

    def _rx(self, frame: bytes) -> None:
        self.frames.append(frame)
        for m in self.mav.parse_buffer(frame) or ():
            self.msgs.append((self.sim.t_s, m))
            self.last[m.get_type()] = m

    def pack(self, msg) -> bytes:
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) & 0xFF
        return buf

    def send(self, msg) -> None:
        self.sim.write(self.pack(msg))

    def of_type(self, name: str, since: float = -1.0) -> list:
        return [m for t, m in self.msgs if m.get_type() == name and t >= since]

    def rates(self, r: float = 0.0, p: float = 0.0, y: float = 0.0, thrust: float = 0.5,
              mask: int = 128, q=(1.0, 0.0, 0.0, 0.0), target=(1, 1)) -> None:
        self.send(M.MAVLink_set_attitude_target_message(0, target[0], target[1], mask, q, r, p, y,
                                                        thrust))

    def command(self, cmd: int, *params: float, target=(1, 1), timeout_s: float = 0.5,
                sp=None) -> int | None:
        p = list(params) + [0.0] * (7 - len(params))
        n0 = len(self.msgs)
        self.send(M.MAVLink_command_long_message(target[0], target[1], cmd, 0, *p))
        end = self.sim.t_s + timeout_s
        while self.sim.t_s < end:
            self.step(sp)
            for _t, m in self.msgs[n0:]:
                if m.get_type() == "COMMAND_ACK" and m.command == cmd:
                    return m.result
        return None

    def step(self, sp=None, every: int = 10) -> None:
        if sp is not None and self.sim._n % every == 0:
            self.rates(*sp)
        self.sim.step()

    def run(self, seconds: float, sp=None, every: int = 10) -> None:
        for _ in range(int(round(seconds / self.sim.dt))):
            self.step(sp, every)


def quiet_plant(**kw) -> PlantConfig:
    kw.setdefault("disturbances", False)
    kw.setdefault("sensor_noise", False)
    return PlantConfig(**kw)


# ---------------------------------------------------------------------------------- params
def test_params_defaults_types_and_hover_from_vehicle():
    veh = paper_vehicle()
    ps = ParamStore(hover_thrust_norm=veh.hover_thrust_norm)
    assert ps["COM_OF_LOSS_T"] == 1.0 and ps.type_of("COM_OF_LOSS_T") == REAL32
    assert ps["COM_OBL_RC_ACT"] == 0 and ps.type_of("COM_OBL_RC_ACT") == INT32
    assert ps["MPC_THR_HOVER"] == pytest.approx(veh.hover_thrust_norm, abs=1e-6)
    assert ps["MC_ROLLRATE_P"] == pytest.approx(0.15) and ps["MC_RR_INT_LIM"] == pytest.approx(0.3)
    assert ps["MPC_MANTHR_MIN"] == pytest.approx(0.08)
    # the land detector parameters of current PX4 main (LNDMC_TRIG_TIME removed by PX4 PR #25251)
    assert {n for n in ps.names() if n.startswith("LNDMC_")} == {
        "LNDMC_ALT_GND", "LNDMC_ROT_MAX", "LNDMC_XY_VEL_MAX", "LNDMC_Z_VEL_MAX"}
    assert ps["LNDMC_Z_VEL_MAX"] == pytest.approx(0.25) and ps["LNDMC_ALT_GND"] == pytest.approx(2.0)
    assert ps.names() == sorted(ps.names()) and len(ps) == len(ps.names())
    assert all(ps.type_of(n) in (INT32, REAL32) and len(n) <= 16 for n in ps.names())


def test_params_bytewise_encoding_and_validation():
    assert wire_encode(102, INT32) == struct.unpack("<f", struct.pack("<i", 102))[0]
    assert wire_decode(wire_encode(-7, INT32), INT32) == -7
    assert wire_decode(wire_encode(0.3, REAL32), REAL32) == pytest.approx(0.3)
    ps = ParamStore()
    v0 = ps.version
    assert ps.set_from_wire("COM_OBL_RC_ACT", wire_encode(4, INT32), INT32) == 4
    assert ps.version > v0
    with pytest.raises(ParamError):
        ps.set_from_wire("COM_OBL_RC_ACT", 4.0, REAL32)  # type mismatch, as PX4
    with pytest.raises(ParamError):
        ps.set("COM_OBL_RC_ACT", 2.5)
    with pytest.raises(ParamError):
        ps.set("COM_OF_LOSS_T", NAN)
    with pytest.raises(UnknownParamError):
        ps.set("NO_SUCH_PARAM", 1)


def test_params_file_loading(tmp_path):
    f = tmp_path / "x.params"
    f.write_text("# Onboard parameters\n1\t1\tCOM_OF_LOSS_T\t0.5\t9\n1\t1\tCOM_OBL_RC_ACT\t5\t6\n"
                 "1\t1\tUNKNOWN_THING\t1\t6\n1\t1\tCOM_DISARM_LAND\t3\t6\n")
    sim = Simulation(SimConfig(plant=quiet_plant(start="ground"), params_file=str(f),
                               param_overrides={"COM_DISARM_PRFLT": 4.0}))
    assert sim.params["COM_OF_LOSS_T"] == 0.5
    assert sim.params["COM_OBL_RC_ACT"] == 5
    assert sim.params["COM_DISARM_LAND"] == 2.0  # row with the wrong type is skipped
    assert sim.params["COM_DISARM_PRFLT"] == 4.0


# ---------------------------------------------------------------------------------- rate loop
def test_lowpass2p_unity_dc_gain_and_attenuation():
    f = LowPass2p(500.0, 40.0)
    y = [f.apply(1.0) for _ in range(500)]
    assert y[-1] == pytest.approx(1.0, abs=1e-9)
    f = LowPass2p(500.0, 40.0)
    t = np.arange(2000) / 500.0
    out = np.array([f.apply(math.sin(2 * math.pi * 160 * ti)) for ti in t])
    assert np.max(np.abs(out[1000:])) < 0.1  # 2 octaves above the cutoff: about -24 dB
    assert rate_loop_period_steps(400, 0.001) == 2 and rate_loop_period_steps(1000, 0.001) == 1


def test_rate_controller_nan_axis_holds_rate_and_integrator_rules():
    ps = ParamStore()
    rc = RateController(ps, 0.002)
    for _ in range(50):
        rc.filter_gyro(0.3, 0.0, 0.0)
    out = rc.update(NAN, 0.0, 0.0, armed=True, landed=False)
    assert abs(out[0]) < 1e-6  # NaN = current rate: zero error, no D at constant rate
    for _ in range(100):
        rc.filter_gyro(0.0, 0.0, 0.0)
        rc.update(1.0, 0.0, 0.0, armed=True, landed=True)
    assert rc.integral[0] == 0.0  # frozen while landed
    for _ in range(100):
        rc.update(1.0, 0.0, 0.0, armed=True, landed=False)
    assert 0 < rc.integral[0] <= ps["MC_RR_INT_LIM"] + 1e-9
    rc.set_saturation([True, False, False], [False, False, False])
    before = rc.integral[0]
    rc.update(1.0, 0.0, 0.0, armed=True, landed=False)
    assert rc.integral[0] == before  # positive saturation: no further positive integration
    rc.update(1.0, 0.0, 0.0, armed=False, landed=False)
    assert rc.integral == [0.0, 0.0, 0.0]  # reset while disarmed


def test_allocator_geometry_and_thrust_priority():
    al = Allocator(paper_vehicle())
    m = al.allocate(0.0, 0.0, 0.0, 0.5)
    assert m == pytest.approx([0.5] * 4)
    m = al.allocate(0.1, 0.0, 0.0, 0.5)  # roll right: left rotor (4) up, right (2) down
    assert m[3] > 0.5 > m[1] and m[0] == pytest.approx(0.5) and m[2] == pytest.approx(0.5)
    m = al.allocate(0.0, 0.1, 0.0, 0.5)  # pitch up: front (1) up
    assert m[0] > 0.5 > m[2]
    m = al.allocate(0.0, 0.0, 0.02, 0.5)  # yaw right: rotors 1, 3 (CCW, +z reaction) up
    assert m[0] > 0.5 and m[2] > 0.5 and m[1] < 0.5
    # full thrust + roll: thrust is reduced (never raised) to make room for roll
    m = al.allocate(0.2, 0.0, 0.0, 1.0)
    assert max(m) <= 1.0 and m[3] - m[1] == pytest.approx(2 * 0.2 * al.mix[3][0], rel=1e-6)
    # roll keeps priority over yaw
    m = al.allocate(0.2, 0.0, 0.5, 0.5)
    assert m[3] - m[1] == pytest.approx(2 * 0.2 * al.mix[3][0], rel=1e-6)
    assert al.sat_pos[2] and not al.sat_pos[0]


@settings(max_examples=200, deadline=None)
@given(st.floats(-3, 3), st.floats(-3, 3), st.floats(-3, 3), st.floats(-0.5, 1.5))
def test_allocator_outputs_always_in_range_and_signs_kept(r, p, y, t):
    al = Allocator(paper_vehicle())
    m = al.allocate(r, p, y, t)
    assert all(0.0 <= v <= 1.0 for v in m)
    assert (m[3] - m[1]) * r >= -1e-9 and (m[0] - m[2]) * p >= -1e-9


def _rate_step(axis: int, amp: float, dur: float) -> tuple[np.ndarray, np.ndarray]:
    sim = Simulation(SimConfig(plant=quiet_plant(start_height_m=3.0)))
    c = sim.commander
    hov = float(sim.params["MPC_THR_HOVER"])
    c.on_attitude_target(sim.t_s, 128, (1, 0, 0, 0), 0.0, 0.0, 0.0, hov)
    assert c.request_mode(Mode.OFFBOARD) == MavResult.ACCEPTED
    sp = [0.0, 0.0, 0.0]
    for i in range(200):
        if i % 10 == 0:
            c.on_attitude_target(sim.t_s, 128, (1, 0, 0, 0), *sp, hov)
        sim.step()
    sp[axis] = amp
    t0, ts, ws = sim.t_s, [], []
    while sim.t_s < t0 + dur:
        if sim._n % 10 == 0:
            c.on_attitude_target(sim.t_s, 128, (1, 0, 0, 0), *sp, hov)
        sim.step()
        ts.append(sim.t_s - t0)
        ws.append(sim.plant.state.omega_frd_rad_s[axis] / amp)
    return np.array(ts), np.array(ws)


def _fit_tau(ts: np.ndarray, ws: np.ndarray) -> float:
    taus = np.linspace(0.01, 0.4, 391)
    err = [np.sum((1 - np.exp(-ts / tau) - ws) ** 2) for tau in taus]
    return float(taus[int(np.argmin(err))])


@pytest.mark.parametrize("axis, tau, dur", [(0, RATE_LOOP_TAU_S, 0.4), (1, RATE_LOOP_TAU_S, 0.4),
                                             (2, YAW_RATE_LOOP_TAU_S, 1.2)])
def test_rate_loop_first_order_tau_is_px4_like_and_documented(axis, tau, dur):
    ts, ws = _rate_step(axis, 0.5, dur)
    fitted = _fit_tau(ts, ws)
    assert fitted == pytest.approx(tau, rel=0.15)
    if axis < 2:
        assert 0.03 <= fitted <= 0.08
    assert ws[-1] == pytest.approx(1.0, abs=0.1)  # integrator: unit steady-state gain


# ---------------------------------------------------------------------------------- hover & determinism
@pytest.mark.parametrize("mismatch", [False, True])
def test_hover_start_holds_position(mismatch):
    nominal = paper_vehicle()
    pc = PlantConfig(start="hover", start_height_m=1.5,
                     true=mismatch_paper(nominal) if mismatch else None)
    sim = Simulation(SimConfig(plant=pc, seed=3))
    p0 = np.array(sim.plant.state.pos_ned_m)
    worst = 0.0
    for _ in range(50):
        sim.run_until(sim.t_s + 0.1)
        worst = max(worst, float(np.linalg.norm(sim.plant.state.pos_ned_m - p0)))
    assert sim.commander.armed and sim.commander.mode is Mode.AUTO_LOITER
    assert worst < 0.1
    assert sim.commander.landed_state == 2


def test_lockstep_is_deterministic_for_a_seed():
    def run(seed: int) -> bytes:
        sim = Simulation(SimConfig(plant=PlantConfig(start="hover"), seed=seed, latency_ms=3.0))
        peer = Peer(sim)
        peer.run(0.3, sp=(0.1, 0.0, 0.0, 0.55))
        peer.command(M.MAV_CMD_DO_SET_MODE, 1, 6, 0, sp=(0.1, 0.0, 0.0, 0.55))
        peer.run(0.5, sp=(0.1, -0.05, 0.0, 0.55))
        return b"".join(peer.frames)

    assert run(7) == run(7)
    assert run(7) != run(8)


def test_latency_delays_delivery():
    sim = Simulation(SimConfig(plant=quiet_plant(start="ground"), latency_ms=20.0))
    peer = Peer(sim)
    peer.run(0.1)
    t_send = sim.t_s
    assert peer.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == MavResult.ACCEPTED
    ack_t = [t for t, m in peer.msgs if m.get_type() == "COMMAND_ACK"][0]
    assert 0.020 - 1e-9 <= ack_t - t_send <= 0.023


# ---------------------------------------------------------------------------------- offboard rules
@pytest.mark.parametrize("mask, q, signal", [
    (128, (0, 0, 0, 0), True),            # MAVSDK: rates + thrust, q zeros
    (128 | 4, (0, 0, 0, 0), True),        # yaw free
    (128 | 1, (0, 0, 0, 0), False),       # roll ignored: no body rates, no attitude
    (128 | 1 | 2, (0, 0, 0, 0), False),   # nothing
    (128 | 64, (0, 0, 0, 0), False),      # throttle ignored without THRUST_BODY_SET (PR #27627)
    (0, (1, 0, 0, 0), True),              # attitude (wins over rates)
    (0, (0, 0, 0, 0), False),             # attitude with an invalid quaternion: rejected
])
def test_set_attitude_target_type_mask_rules(mask, q, signal):
    sim = Simulation(SimConfig(plant=quiet_plant(start="ground")))
    assert sim.commander.on_attitude_target(0.0, mask, q, 0.1, 0.2, 0.3, 0.4) is signal
    assert sim.commander.offboard_signal_fresh(0.0) is signal


def test_setpoint_used_only_in_offboard_clamped_nan_axis_and_held():
    sim = Simulation(SimConfig(plant=quiet_plant(start="hover", start_height_m=3.0)))
    peer = Peer(sim)
    c = sim.commander
    peer.rates(0.2, NAN, 0.0, 1.7)
    peer.run(0.05)
    assert c.mode is Mode.AUTO_LOITER and c.rate_sp[0] != 0.2  # not used outside OFFBOARD
    assert peer.command(M.MAV_CMD_DO_SET_MODE, 1, 6, 0) == MavResult.ACCEPTED
    peer.rates(0.2, NAN, 0.0, 1.7)
    peer.run(0.01)
    assert c.rate_sp[0] == pytest.approx(0.2) and math.isnan(c.rate_sp[1])
    assert c.thrust_sp == 1.0  # clamped
    peer.rates(0.0, 0.0, 0.0, -0.3)
    peer.run(0.01)
    assert c.thrust_sp == 0.0
    peer.rates(0.0, 0.0, 0.0, NAN)  # non-finite thrust: rejected, previous setpoint held
    peer.rates(0.0, 0.0, 0.0, math.inf)
    peer.run(0.3)
    assert c.thrust_sp == 0.0 and c.mode is Mode.OFFBOARD
    assert c.messages_rejected == 2


def test_fwdextsp_off_ignores_setpoints():
    sim = Simulation(SimConfig(plant=quiet_plant(start="hover"), param_overrides={"MAV_FWDEXTSP": 0}))
    peer = Peer(sim)
    peer.run(0.3, sp=(0.0, 0.0, 0.0, 0.5))
    assert peer.command(M.MAV_CMD_DO_SET_MODE, 1, 6, 0) == MavResult.TEMPORARILY_REJECTED
    # and setpoints for another system never count
    sim.params.set("MAV_FWDEXTSP", 1)
    for _ in range(30):
        peer.rates(target=(7, 1))
        peer.run(0.01)
    assert peer.command(M.MAV_CMD_DO_SET_MODE, 1, 6, 0) == MavResult.TEMPORARILY_REJECTED


# ---------------------------------------------------------------------------------- endpoint
def test_streams_default_rates_and_content():
    sim = Simulation(SimConfig(plant=PlantConfig(start="ground")))
    peer = Peer(sim)
    peer.run(2.0)
    counts = {n: len(peer.of_type(n, since=1.0 - 1e-9)) for n in (
        "ATTITUDE", "ATTITUDE_QUATERNION", "HIGHRES_IMU", "LOCAL_POSITION_NED", "DISTANCE_SENSOR",
        "EXTENDED_SYS_STATE", "GLOBAL_POSITION_INT", "ALTITUDE", "ATTITUDE_TARGET", "SYS_STATUS",
        "HEARTBEAT")}
    assert counts == {"ATTITUDE": 101, "ATTITUDE_QUATERNION": 51, "HIGHRES_IMU": 51,
                      "LOCAL_POSITION_NED": 31, "DISTANCE_SENSOR": 11, "EXTENDED_SYS_STATE": 6,
                      "GLOBAL_POSITION_INT": 51, "ALTITUDE": 11, "ATTITUDE_TARGET": 11,
                      "SYS_STATUS": 6, "HEARTBEAT": 2}
    hb = peer.last["HEARTBEAT"]
    assert (hb.type, hb.autopilot, hb.base_mode, hb.system_status) == (2, 12, 1, 3)
    assert hb.custom_mode == 0x03040000  # AUTO_LOITER
    assert peer.last["EXTENDED_SYS_STATE"].landed_state == 1
    ss = peer.last["SYS_STATUS"]
    for bit in (1, 2, 4, 0x20, M.MAV_SYS_STATUS_PREARM_CHECK):
        assert ss.onboard_control_sensors_health & bit
    assert peer.last["HEARTBEAT"].get_srcSystem() == 1 and peer.last["HEARTBEAT"].get_srcComponent() == 1
    # frames are MAVLink 2 with consecutive sequence numbers
    assert all(f[0] == 0xFD for f in peer.frames)
    seqs = [f[4] for f in peer.frames]
    assert all((b - a) % 256 == 1 for a, b in zip(seqs, seqs[1:]))
    gpi = peer.last["GLOBAL_POSITION_INT"]
    assert abs(gpi.relative_alt) < 20 and abs(gpi.lat - 473977420) < 1000
    # stamped with the estimate's sample time (the last 2 ms rate tick), emitted at t = 2.000 s
    assert peer.last["ATTITUDE"].time_boot_ms == 1998


def test_set_message_interval_and_requests():
    sim = Simulation(SimConfig(plant=PlantConfig(start="ground")))
    peer = Peer(sim)
    assert peer.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE, 4000) == 0
    assert peer.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_HIGHRES_IMU, -1) == 0
    t0 = sim.t_s
    peer.run(1.0)
    assert len(peer.of_type("ATTITUDE", since=t0 + 1e-9)) == pytest.approx(250, abs=1)
    assert len(peer.of_type("HIGHRES_IMU", since=t0 + 0.01)) == 0
    assert peer.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_HIGHRES_IMU, 0) == 0
    peer.run(0.5)
    assert len(peer.of_type("HIGHRES_IMU", since=sim.t_s - 0.4)) == pytest.approx(20, abs=1)
    assert peer.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 1e6) == MavResult.FAILED  # HEARTBEAT
    assert peer.command(M.MAV_CMD_REQUEST_MESSAGE, 148) == 0
    av = peer.last["AUTOPILOT_VERSION"]
    assert av.capabilities & M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    assert av.capabilities & M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    n_home = len(peer.of_type("HOME_POSITION"))
    assert peer.command(M.MAV_CMD_REQUEST_MESSAGE, 242) == 0
    assert len(peer.of_type("HOME_POSITION")) == n_home + 1
    assert peer.command(M.MAV_CMD_REQUEST_MESSAGE, 9999) == MavResult.DENIED
    assert peer.command(M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1) == 0
    assert peer.command(M.MAV_CMD_GET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE) == 0
    assert peer.last["MESSAGE_INTERVAL"].interval_us == 4000


def test_extra_heartbeat_on_arm_and_mode_change():
    sim = Simulation(SimConfig(plant=quiet_plant(start="ground")))
    peer = Peer(sim)
    peer.run(0.2)
    n = len(peer.of_type("HEARTBEAT"))
    assert peer.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, NAN, NAN, NAN, NAN, NAN, NAN) == 0
    peer.run(0.01)
    hbs = peer.of_type("HEARTBEAT")
    assert len(hbs) == n + 1 and hbs[-1].base_mode == 129 and hbs[-1].system_status == 4


def test_timesync_and_ping_answered():
    sim = Simulation(SimConfig(plant=quiet_plant(start="ground")))
    peer = Peer(sim)
    peer.run(0.5)
    peer.send(M.MAVLink_timesync_message(0, 123456789))
    peer.send(M.MAVLink_ping_message(42, 7, 0, 0))
    peer.run(0.01)
    ts = peer.last["TIMESYNC"]
    assert ts.ts1 == 123456789 and ts.tc1 == pytest.approx(500e6, abs=2e6)
    assert peer.last["PING"].seq == 7 and peer.last["PING"].target_system == 245


def test_garbage_bad_crc_truncated_and_nan_fields_never_stop_it():
    sim = Simulation(SimConfig(plant=quiet_plant(start="ground")))
    peer = Peer(sim)
    rng = np.random.default_rng(0)
    good = peer.pack(M.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
    bad_crc = bytearray(peer.pack(M.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)))
    bad_crc[-1] ^= 0xFF
    trunc = peer.pack(M.MAVLink_param_request_list_message(1, 1))[:-5]
    noise = bytes(rng.integers(0, 256, 3000, dtype=np.uint8))
    soup = noise[:1000] + bytes(bad_crc) + noise[1000:1500] + b"\xfd\xfd\xfe" + trunc + noise[1500:]
    i = 0
    while i < len(soup):  # arbitrary chunking, including single bytes
        n = int(rng.integers(1, 64))
        sim.write(soup[i:i + n])
        i += n
        sim.step()
    sim.write(b"\x00" * 300)  # flush a frame the parser may still be waiting for
    peer.run(0.1)
    assert not sim.commander.armed  # the bad-CRC arm was not taken
    stats = sim.endpoint.ports["default"].stats
    assert stats["rx_bad"] >= 3
    # NaN / inf fields: NaN params are "not given", NaN/inf setpoints are rejected, nothing raises
    peer.send(M.MAVLink_command_long_message(1, 1, 176, 0, NAN, NAN, NAN, NAN, NAN, NAN, NAN))
    peer.send(M.MAVLink_command_long_message(1, 1, 400, 0, NAN, NAN, NAN, NAN, NAN, NAN, NAN))
    peer.send(M.MAVLink_set_attitude_target_message(0, 1, 1, 128, [NAN] * 4, NAN, math.inf, NAN, NAN))
    peer.send(M.MAVLink_set_attitude_target_message(0, 1, 1, 0, [NAN] * 4, 0, 0, 0, 0.5))
    peer.send(M.MAVLink_param_set_message(1, 1, b"COM_OF_LOSS_T", NAN, 9))
    peer.run(0.1)
    acks = {m.command: m.result for m in peer.of_type("COMMAND_ACK")}
    assert acks == {176: MavResult.ACCEPTED, 400: MavResult.DENIED}  # 176: base mode 0 = no-op
    assert sim.params["COM_OF_LOSS_T"] == 1.0
    assert sim.commander.messages_rejected == 2 and not sim.commander.offboard_signal_fresh()
    assert sim.endpoint.stats["handler_errors"] == 0
    # the same link still works, byte by byte too
    for b in good:
        sim.write(bytes([b]))
        sim.step()
    peer.run(0.05)
    assert sim.commander.armed
    n = len(peer.of_type("ATTITUDE"))
    peer.run(0.1)
    assert len(peer.of_type("ATTITUDE")) > n


def test_preflight_auto_disarm_and_in_air_disarm_denied():
    sim = Simulation(SimConfig(plant=quiet_plant(start="ground"),
                               param_overrides={"COM_DISARM_PRFLT": 1.5}))
    peer = Peer(sim)
    assert peer.command(400, 1) == 0
    t_arm = sim.t_s
    while sim.commander.armed and sim.t_s < t_arm + 3:
        peer.step()
    assert not sim.commander.armed and sim.t_s - t_arm == pytest.approx(1.5, abs=0.03)
    texts = [m.text for m in peer.of_type("STATUSTEXT")]
    assert "Disarmed by auto preflight disarming" in texts
    sim2 = Simulation(SimConfig(plant=quiet_plant(start="hover")))
    peer2 = Peer(sim2)
    assert peer2.command(400, 0) == MavResult.TEMPORARILY_REJECTED and sim2.commander.armed
    assert peer2.command(400, 0, 21196) == MavResult.ACCEPTED and not sim2.commander.armed


def test_takeoff_then_hold_then_rtl_like_land():
    sim = Simulation(SimConfig(plant=quiet_plant(start="ground"),
                               param_overrides={"MIS_TAKEOFF_ALT": 1.5}))
    peer = Peer(sim)
    assert peer.command(400, 1) == 0
    assert peer.command(M.MAV_CMD_NAV_TAKEOFF, *[NAN] * 7) == 0
    assert sim.commander.mode is Mode.AUTO_TAKEOFF
    peer.run(1.2)
    assert peer.last["EXTENDED_SYS_STATE"].landed_state == 3  # TAKEOFF
    peer.run(5.0)
    assert sim.commander.mode is Mode.AUTO_LOITER
    h = sim.commander.home_ned_m[2] - sim.plant.state.pos_ned_m[2]
    assert h == pytest.approx(1.5, abs=0.15)


def test_several_ports_have_own_streams_parsers_and_answers():
    sim = Simulation(SimConfig(plant=PlantConfig(start="ground")))
    api = Peer(sim)
    gcs_port = sim.add_port("gcs", "normal")
    gcs_msgs: list = []
    gcs_mav = M.MAVLink(None, srcSystem=255, srcComponent=190)
    gcs_mav.robust_parsing = True
    gcs_port.set_receiver(lambda f: gcs_msgs.extend(gcs_mav.parse_buffer(f) or ()))
    sim.run_until(1.0)
    n_att_gcs = sum(1 for m in gcs_msgs if m.get_type() == "ATTITUDE")
    assert n_att_gcs == pytest.approx(50, abs=1) and len(api.of_type("ATTITUDE")) == pytest.approx(100, abs=1)
    assert not any(m.get_type() == "HIGHRES_IMU" for m in gcs_msgs)
    # a command on the GCS link is answered there only; the PARAM_VALUE echo and STATUSTEXT go to both
    gcs_port.write(M.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(gcs_mav))
    gcs_port.write(M.MAVLink_param_set_message(1, 1, b"COM_OF_LOSS_T", 0.4, 9).pack(gcs_mav))
    sim.run_until(1.05)
    assert any(m.get_type() == "COMMAND_ACK" and m.command == 400 for m in gcs_msgs)
    assert not api.of_type("COMMAND_ACK")
    assert api.of_type("PARAM_VALUE") and any(m.get_type() == "PARAM_VALUE" for m in gcs_msgs)
    assert "Armed by external command" in [m.text for m in api.of_type("STATUSTEXT")]
    assert sim.commander.armed and sim.params["COM_OF_LOSS_T"] == pytest.approx(0.4)
